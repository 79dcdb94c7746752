//! 32-bit request fields checked on the wire: a varint that does not fit its field is
//! refused, not truncated.
//!
//! Protobuf encodes `uint32`, `int32` and enum fields as varints of up to 64 bits, and a
//! decoder keeps the low 32 bits of a wider one (protobuf's C++ cast), so a client that
//! sends `num_envs` = 2³² + 1 would create a batch of one environment, and `env_index`
//! = 2³² + 1 would read environment 1, without an error. [`check`] walks an encoded request
//! against the table `build.rs` writes from the proto (every message's 32-bit and message
//! fields), and answers INVALID_ARGUMENT naming the field when a value does not fit:
//! `uint32` above 2³² − 1; `int32` and enums outside `[−2³¹, 2³¹)` read as the 64-bit
//! integer a negative `int32` is encoded as (the contract has no `sint32`: `build.rs`
//! refuses one). Packed repeated values are checked one by one. Like [`crate::repeated`], the walk
//! ends at the first malformed byte (prost refuses the request after) and steps over the
//! bytes of every other field by their length.

use std::any::TypeId;

use tonic::Status;

use crate::repeated::{Fields, Value};

/// How a field is checked.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Width {
    /// `int32` or an enum: a sign-extended 64-bit varint.
    Signed32,
    /// `uint32`.
    Unsigned32,
    /// A message, by its index in [`MESSAGES`].
    Message(usize),
}

include!(concat!(env!("OUT_DIR"), "/widths_table.rs"));

/// Messages nest at most this deep in a checked request (the contract's nest four deep;
/// prost's own limit is 100).
const MAX_DEPTH: usize = 16;

/// Refuses, INVALID_ARGUMENT naming the field, an encoded request `R` with a 32-bit field
/// whose varint does not fit it (see the module docs). Messages other than the service's
/// requests pass unchecked.
pub fn check<R: 'static>(encoded: &[u8]) -> Result<(), Status> {
    match request_index(TypeId::of::<R>()) {
        Some(index) => walk(encoded, index, &mut Vec::new()),
        None => Ok(()),
    }
}

fn walk(message: &[u8], index: usize, path: &mut Vec<&'static str>) -> Result<(), Status> {
    if path.len() >= MAX_DEPTH {
        return Ok(());
    }
    for (number, value) in Fields::new(message) {
        let Some(&(_, name, width, repeated)) = MESSAGES[index].iter().find(|f| f.0 == number)
        else {
            continue;
        };
        match (width, value) {
            (Width::Message(inner), Value::Delimited(bytes)) => {
                path.push(name);
                walk(bytes, inner, path)?;
                path.pop();
            }
            (Width::Message(_), _) => {}
            (_, Value::Varint(v)) => fits(width, v, path, name)?,
            (_, Value::Delimited(run)) if repeated => {
                // A packed repeated field: its values, as far as they parse.
                let mut values = Fields::new(run);
                while let Some(v) = values.varint() {
                    fits(width, v, path, name)?;
                }
            }
            // Another wire type than the field's: prost refuses the request.
            (_, Value::Delimited(_) | Value::Other) => {}
        }
    }
    Ok(())
}

/// Whether varint `v` fits a field of `width`; the error names the field by its path.
fn fits(width: Width, v: u64, path: &[&str], name: &str) -> Result<(), Status> {
    let (fits, shown, range) = match width {
        Width::Unsigned32 => (
            u32::try_from(v).is_ok(),
            v.to_string(),
            "a uint32, [0, 4294967295]",
        ),
        Width::Signed32 => (
            i32::try_from(v as i64).is_ok(),
            (v as i64).to_string(),
            "an int32 or enum, [-2147483648, 2147483647]",
        ),
        Width::Message(_) => return Ok(()),
    };
    if fits {
        return Ok(());
    }
    let field = path
        .iter()
        .copied()
        .chain([name])
        .collect::<Vec<_>>()
        .join(".");
    Err(Status::invalid_argument(format!(
        "{field}: {shown} does not fit its field, {range}: protobuf would keep its low 32 bits"
    )))
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;
    use crate::v1 as pb;

    /// `message` with field `number` appended as the varint `value` (a later occurrence of a
    /// scalar replaces an earlier one, as prost merges).
    fn with_varint(message: Vec<u8>, number: u32, value: u64) -> Vec<u8> {
        let mut bytes = message;
        prost::encoding::encode_key(number, prost::encoding::WireType::Varint, &mut bytes);
        prost::encoding::encode_varint(value, &mut bytes);
        bytes
    }

    fn refusal<R: 'static>(encoded: &[u8]) -> String {
        check::<R>(encoded).unwrap_err().message().to_string()
    }

    #[test]
    fn a_uint32_past_32_bits_is_refused_where_prost_would_truncate_it() {
        let request = with_varint(Vec::new(), 2, (1 << 32) + 1);
        // What the check prevents: prost reads 2^32 + 1 as 1.
        assert_eq!(
            pb::CreateBatchRequest::decode(request.as_slice())
                .unwrap()
                .num_envs,
            1
        );
        let message = refusal::<pb::CreateBatchRequest>(&request);
        assert!(
            message.starts_with("num_envs: 4294967297 does not fit its field, a uint32"),
            "{message}"
        );
        assert!(
            check::<pb::CreateBatchRequest>(&with_varint(Vec::new(), 2, u32::MAX.into())).is_ok()
        );
    }

    #[test]
    fn enums_take_negative_int32s_and_refuse_what_int32_cannot_hold() {
        for (value, ok) in [
            (u64::MAX, true),                 // -1
            ((i32::MIN as i64) as u64, true), // -2^31
            (i32::MAX as u64, true),          // 2^31 - 1
            (1 << 31, false),                 // 2^31
            ((1 << 32) + 1, false),           // 2^32 + 1, read as hopper (1)
            (((i32::MIN as i64) - 1) as u64, false),
        ] {
            let request = with_varint(Vec::new(), 1, value);
            assert_eq!(
                check::<pb::CreateBatchRequest>(&request).is_ok(),
                ok,
                "{value}"
            );
        }
        let message = refusal::<pb::CreateBatchRequest>(&with_varint(Vec::new(), 1, 1 << 31));
        assert!(
            message.starts_with("robot: 2147483648 does not fit"),
            "{message}"
        );
    }

    #[test]
    fn nested_and_packed_fields_are_named_by_their_path() {
        // config.task.episode_steps = 2^32 (EnvConfig field 5 is Task, Task field 4).
        let task = with_varint(Vec::new(), 4, 1 << 32);
        let mut config = Vec::new();
        prost::encoding::bytes::encode(5, &task, &mut config);
        let mut request = Vec::new();
        prost::encoding::bytes::encode(3, &config, &mut request);
        let message = refusal::<pb::CreateBatchRequest>(&request);
        assert!(
            message.starts_with("config.task.episode_steps: 4294967296"),
            "{message}"
        );
        // env_indices, packed: the second value is past 32 bits.
        let mut run = Vec::new();
        for v in [3u64, 1 << 40] {
            prost::encoding::encode_varint(v, &mut run);
        }
        let mut stats = Vec::new();
        prost::encoding::bytes::encode(2, &run, &mut stats);
        let message = refusal::<pb::GetEpisodeStatsRequest>(&stats);
        assert!(
            message.starts_with("env_indices: 1099511627776"),
            "{message}"
        );
    }

    #[test]
    fn requests_that_fit_pass_and_other_messages_are_not_checked() {
        let request = pb::CreateBatchRequest {
            robot: pb::Robot::Biped as i32,
            num_envs: u32::MAX,
            ..Default::default()
        }
        .encode_to_vec();
        assert!(check::<pb::CreateBatchRequest>(&request).is_ok());
        let wide = with_varint(Vec::new(), 2, 1 << 40);
        assert!(check::<pb::CreateBatchResponse>(&wide).is_ok());
        // A malformed tail ends the walk: prost refuses it after.
        assert!(check::<pb::CreateBatchRequest>(&[0x10, 0xff]).is_ok());
    }

    #[test]
    fn what_prost_refuses_as_malformed_is_left_to_it() {
        // num_envs as a length-delimited run (a scalar field is not packed), and as a
        // ten-byte varint with bits past the 64th: malformed, not too wide.
        let mut run = Vec::new();
        prost::encoding::encode_varint((1 << 32) + 1, &mut run);
        let mut delimited = Vec::new();
        prost::encoding::bytes::encode(2, &run, &mut delimited);
        let overlong = [
            0x10, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f,
        ];
        for malformed in [delimited.as_slice(), &overlong] {
            assert!(check::<pb::CreateBatchRequest>(malformed).is_ok());
            assert!(pb::CreateBatchRequest::decode(malformed).is_err());
        }
    }
}
