//! Bounds on the repeated fields of requests, checked on the wire before decoding.
//!
//! Decoding expands a repeated field well past its wire size: a packed `uint64` element of
//! one byte becomes eight in memory, an empty `Command` of two bytes becomes sixteen, and
//! the vector holding them may have twice that capacity. Within `--max-message-bytes` a
//! request could so cost the server about nine times its size before any handler saw it.
//! Every repeated field a client sends has a bound set by the contract: a tensor's `shape`
//! has at most [`MAX_TENSOR_DIMS`] entries (none of the API's tensors has more than two
//! dimensions), and `commands` and `env_indices` at most one entry per environment a batch
//! may have. [`check`] counts them on the wire, without allocating, and refuses a request
//! over a bound before prost decodes it.
//!
//! The count follows protobuf's merge rules: a repeated field's occurrences add up, packed
//! or not, and so do those of a repeated field inside a message field that occurs several
//! times (prost merges them). Values of another wire type than their field's are not
//! counted, and the count ends at the first malformed byte: prost refuses such a request.

use std::any::TypeId;
use std::sync::atomic::{AtomicUsize, Ordering};

use tonic::Status;

use crate::v1 as pb;

/// The most entries a request's tensor `shape` may have.
pub const MAX_TENSOR_DIMS: usize = 8;

/// The most entries a per-environment field (`commands`, `env_indices`) may have: the
/// largest `--max-envs-per-batch` of any server started in this process (0: none yet, and
/// then `num_envs`' own bound, `u32::MAX`).
static MAX_ENVS_PER_BATCH: AtomicUsize = AtomicUsize::new(0);

/// Bounds per-environment fields by `max_envs_per_batch`, a server's `--max-envs-per-batch`.
/// With several servers in one process the largest bound holds for all of them: a request
/// between it and a server's own limit is still refused, by that server's handler.
pub fn bound_per_env_fields(max_envs_per_batch: usize) {
    MAX_ENVS_PER_BATCH.fetch_max(max_envs_per_batch, Ordering::Relaxed);
}

fn max_envs_per_batch() -> usize {
    match MAX_ENVS_PER_BATCH.load(Ordering::Relaxed) {
        0 => u32::MAX as usize,
        bound => bound,
    }
}

/// What a bounded field's elements are on the wire.
#[derive(Clone, Copy)]
enum Elements {
    /// Varint scalars, packed (one length-delimited run) or not (one per occurrence).
    Varints,
    /// Messages, one per occurrence.
    Messages,
}

/// The most elements a field may hold.
#[derive(Clone, Copy)]
enum Bound {
    TensorDims,
    PerEnv,
}

/// A bounded repeated field: its path of field numbers from the request, its name as an
/// error gives it, and its bound.
struct Bounded {
    path: &'static [u32],
    name: &'static str,
    elements: Elements,
    bound: Bound,
}

/// The `shape` (field 2 of `Tensor`) of the tensor at `path`.
const fn shape(path: &'static [u32], name: &'static str) -> Bounded {
    Bounded {
        path,
        name,
        elements: Elements::Varints,
        bound: Bound::TensorDims,
    }
}

const RESET: &[Bounded] = &[
    shape(&[2, 2], "mask.shape"),
    shape(&[4, 2], "seeds.shape"),
    Bounded {
        path: &[5],
        name: "commands",
        elements: Elements::Messages,
        bound: Bound::PerEnv,
    },
];
const STEP: &[Bounded] = &[shape(&[2, 2], "actions.shape")];
const BASELINE_STEP: &[Bounded] = &[
    shape(&[2, 2], "mask.shape"),
    shape(&[3, 2], "actions.shape"),
];
const EPISODE_STATS: &[Bounded] = &[Bounded {
    path: &[2],
    name: "env_indices",
    elements: Elements::Varints,
    bound: Bound::PerEnv,
}];

/// The bounded fields of request type `R`; none for any other message.
fn bounded_fields<R: 'static>() -> &'static [Bounded] {
    let request = TypeId::of::<R>();
    if request == TypeId::of::<pb::ResetRequest>() {
        RESET
    } else if request == TypeId::of::<pb::StepRequest>()
        || request == TypeId::of::<pb::StepStreamRequest>()
    {
        STEP
    } else if request == TypeId::of::<pb::BaselineStepRequest>() {
        BASELINE_STEP
    } else if request == TypeId::of::<pb::GetEpisodeStatsRequest>() {
        EPISODE_STATS
    } else {
        &[]
    }
}

/// Refuses, INVALID_ARGUMENT naming the field, an encoded `R` whose repeated fields hold
/// more entries than the contract allows (see the module docs). Costs one pass over the
/// fields on each field's path, not over the bytes of the others.
pub fn check<R: 'static>(encoded: &[u8]) -> Result<(), Status> {
    for field in bounded_fields::<R>() {
        let (max, why) = match field.bound {
            Bound::TensorDims => (
                MAX_TENSOR_DIMS,
                "no tensor of this API has more than two dimensions",
            ),
            Bound::PerEnv => (
                max_envs_per_batch(),
                "one per environment, and no batch may have more (--max-envs-per-batch)",
            ),
        };
        // A malformed encoding counts as far as it parses; prost refuses it after.
        let count = count(encoded, field.path, field.elements);
        if count > max {
            return Err(Status::invalid_argument(format!(
                "{}: {count} entries, more than {max}: {why}",
                field.name
            )));
        }
    }
    Ok(())
}

/// The elements at `path` in `message`, summed over every occurrence of each field on the
/// path, as far as the encoding parses.
fn count(message: &[u8], path: &[u32], elements: Elements) -> usize {
    let Some((&number, rest)) = path.split_first() else {
        return 0;
    };
    let mut total = 0usize;
    for (field, value) in Fields::new(message) {
        if field != number {
            continue;
        }
        let here = match (rest.is_empty(), value, elements) {
            (false, Value::Delimited(inner), _) => count(inner, rest, elements),
            (true, Value::Delimited(run), Elements::Varints) => {
                run.iter().filter(|&&byte| byte & 0x80 == 0).count()
            }
            (true, Value::Varint(_), Elements::Varints)
            | (true, Value::Delimited(_), Elements::Messages) => 1,
            // Another wire type than the field's: prost refuses the request.
            _ => 0,
        };
        total = total.saturating_add(here);
    }
    total
}

/// A field's value as far as the checks need it.
#[derive(Clone, Copy)]
pub(crate) enum Value<'a> {
    Varint(u64),
    Delimited(&'a [u8]),
    Other,
}

/// The top-level fields of an encoded message, as (field number, value). Groups (wire types
/// 3 and 4, which no field of the contract uses) are stepped over with what they hold. It
/// ends at the first malformed byte.
pub(crate) struct Fields<'a> {
    rest: &'a [u8],
}

impl<'a> Fields<'a> {
    pub(crate) fn new(message: &'a [u8]) -> Self {
        Self { rest: message }
    }

    /// The next varint; None where prost's decoder refuses one (more than ten bytes, or a
    /// tenth byte with bits past the 64th).
    pub(crate) fn varint(&mut self) -> Option<u64> {
        let mut value = 0u64;
        for (i, &byte) in self.rest.iter().enumerate().take(10) {
            if i == 9 && byte > 1 {
                return None;
            }
            value |= u64::from(byte & 0x7f) << (7 * i);
            if byte & 0x80 == 0 {
                self.rest = &self.rest[i + 1..];
                return Some(value);
            }
        }
        None
    }

    fn skip(&mut self, bytes: usize) -> Option<&'a [u8]> {
        if bytes > self.rest.len() {
            return None;
        }
        let (skipped, rest) = self.rest.split_at(bytes);
        self.rest = rest;
        Some(skipped)
    }

    /// The next field at any group depth, as (field number, wire type, value).
    fn next_any(&mut self) -> Option<(u32, u64, Value<'a>)> {
        let key = self.varint()?;
        let number = u32::try_from(key >> 3).ok()?;
        let value = match key & 7 {
            0 => self.varint().map(Value::Varint)?,
            1 => self.skip(8).map(|_| Value::Other)?,
            2 => {
                let len = usize::try_from(self.varint()?).ok()?;
                Value::Delimited(self.skip(len)?)
            }
            3 | 4 => Value::Other,
            5 => self.skip(4).map(|_| Value::Other)?,
            _ => return None,
        };
        Some((number, key & 7, value))
    }
}

impl<'a> Iterator for Fields<'a> {
    type Item = (u32, Value<'a>);

    fn next(&mut self) -> Option<Self::Item> {
        let mut depth = 0usize;
        loop {
            let (number, wire_type, value) = self.next_any()?;
            match (wire_type, depth) {
                (3, _) => depth += 1,
                (4, 0) => return None,
                (4, _) => depth -= 1,
                (_, 0) => return Some((number, value)),
                _ => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;

    fn tensor(dims: usize) -> pb::Tensor {
        pb::Tensor {
            dtype: pb::Dtype::Float32 as i32,
            shape: vec![1; dims],
            data: vec![0; 16],
        }
    }

    fn step(dims: usize) -> Vec<u8> {
        pb::StepRequest {
            batch_id: "b".into(),
            actions: Some(tensor(dims)),
        }
        .encode_to_vec()
    }

    fn refusal<R: 'static>(encoded: &[u8]) -> String {
        check::<R>(encoded).unwrap_err().message().to_string()
    }

    #[test]
    fn a_shape_within_the_bound_passes_and_one_over_it_is_refused_naming_it() {
        assert!(check::<pb::StepRequest>(&step(MAX_TENSOR_DIMS)).is_ok());
        let message = refusal::<pb::StepRequest>(&step(MAX_TENSOR_DIMS + 1));
        assert!(
            message.starts_with("actions.shape: 9 entries, more than 8"),
            "{message}"
        );
        // The same bytes are no StepRequest's concern for a message without bounds.
        assert!(check::<pb::CreateBatchRequest>(&step(MAX_TENSOR_DIMS + 1)).is_ok());
    }

    #[test]
    fn occurrences_add_up_packed_or_not_and_across_merged_messages() {
        // Two occurrences of `actions`, each with a packed shape of 5: prost merges them
        // into one tensor of 10 dimensions.
        let twice = [step(5), step(5)].concat();
        assert_eq!(
            pb::StepRequest::decode(twice.as_slice())
                .unwrap()
                .actions
                .unwrap()
                .shape
                .len(),
            10
        );
        assert!(refusal::<pb::StepRequest>(&twice).contains(": 10 entries"));
        // Unpacked: each dimension its own field 2 (key 0x10), inside actions (key 0x12).
        let unpacked: Vec<u8> = [0x12, 18].into_iter().chain([0x10, 1].repeat(9)).collect();
        assert_eq!(
            pb::StepRequest::decode(unpacked.as_slice())
                .unwrap()
                .actions
                .unwrap()
                .shape
                .len(),
            9
        );
        assert!(refusal::<pb::StepRequest>(&unpacked).contains(": 9 entries"));
    }

    #[test]
    fn per_env_fields_are_bounded_by_the_largest_envs_per_batch() {
        bound_per_env_fields(3);
        let reset = |n: usize| {
            pb::ResetRequest {
                commands: vec![pb::Command::default(); n],
                ..Default::default()
            }
            .encode_to_vec()
        };
        let stats = |n: u32| {
            pb::GetEpisodeStatsRequest {
                env_indices: (0..n).collect(),
                ..Default::default()
            }
            .encode_to_vec()
        };
        // A smaller bound set after it does not lower it (no other test here sets one).
        bound_per_env_fields(2);
        assert!(check::<pb::ResetRequest>(&reset(3)).is_ok());
        assert!(check::<pb::GetEpisodeStatsRequest>(&stats(3)).is_ok());
        assert!(
            refusal::<pb::ResetRequest>(&reset(4)).starts_with("commands: 4 entries, more than 3")
        );
        assert!(
            refusal::<pb::GetEpisodeStatsRequest>(&stats(4)).starts_with("env_indices: 4 entries")
        );
    }

    #[test]
    fn groups_are_stepped_over_and_malformed_bytes_end_the_count() {
        // An unknown group (field 9) holding a field 2 of its own, then 9 shape entries.
        let mut grouped = vec![0x4b, 0x12, 2, 0x10, 1, 0x4c];
        grouped.extend_from_slice(&step(MAX_TENSOR_DIMS + 1));
        assert!(refusal::<pb::StepRequest>(&grouped).contains(": 9 entries"));
        // Nine shape entries as fixed64 (wire type 1), not varints: not counted, and prost
        // refuses the request as malformed.
        let fixed: Vec<u8> = [0x12, 81]
            .into_iter()
            .chain([0x11, 1, 0, 0, 0, 0, 0, 0, 0].repeat(9))
            .collect();
        assert!(check::<pb::StepRequest>(&fixed).is_ok());
        assert!(pb::StepRequest::decode(fixed.as_slice()).is_err());
        // Truncated: the count stops where the bytes do; prost refuses the message.
        let whole = step(MAX_TENSOR_DIMS + 1);
        let truncated = &whole[..whole.len() - 1];
        assert!(check::<pb::StepRequest>(truncated).is_ok());
        assert!(pb::StepRequest::decode(truncated).is_err());
    }
}
