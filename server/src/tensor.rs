//! `stance.v1.Tensor`: raw little-endian bytes with a dtype and shape (see the proto).
//! Decoding checks dtype, shape and byte length against what the call expects *before*
//! touching the data, so an enormous declared shape costs nothing.

use crate::status::Refusal;
use stance_proto::v1::{Dtype, Tensor};

fn tensor(dtype: Dtype, shape: &[usize], data: Vec<u8>) -> Tensor {
    Tensor {
        dtype: dtype as i32,
        shape: shape.iter().map(|&d| d as u64).collect(),
        data,
    }
}

/// A float32 tensor. Refuses non-finite values: nothing non-finite leaves the server.
pub fn from_f32(field: &str, shape: &[usize], values: &[f32]) -> Result<Tensor, Refusal> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(non_finite(field, i));
    }
    Ok(tensor(
        Dtype::Float32,
        shape,
        little_endian(values, f32::to_le_bytes),
    ))
}

/// A float64 tensor. Refuses non-finite values.
pub fn from_f64(field: &str, shape: &[usize], values: &[f64]) -> Result<Tensor, Refusal> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(non_finite(field, i));
    }
    Ok(tensor(
        Dtype::Float64,
        shape,
        little_endian(values, f64::to_le_bytes),
    ))
}

/// The little-endian bytes of `values`: one copy on little-endian machines.
fn little_endian<T: bytemuck::Pod, const B: usize>(
    values: &[T],
    to_le: fn(T) -> [u8; B],
) -> Vec<u8> {
    if cfg!(target_endian = "little") {
        bytemuck::cast_slice(values).to_vec()
    } else {
        let mut data = Vec::with_capacity(values.len() * B);
        for &v in values {
            data.extend_from_slice(&to_le(v));
        }
        data
    }
}

/// A bool tensor (one byte per element).
pub fn from_bool(shape: &[usize], values: impl Iterator<Item = bool>) -> Tensor {
    tensor(Dtype::Bool, shape, values.map(u8::from).collect())
}

fn non_finite(field: &str, index: usize) -> Refusal {
    Refusal::Internal(format!(
        "{field}[{index}] is not finite; the server refused to send it (a bug: please report it)"
    ))
}

/// `shape`, a client's, as an error repeats it: whole when it prints within the
/// [`ECHO_CHARS`](crate::status::ECHO_CHARS) an error may echo (a request may carry
/// millions of dimensions), else the dimensions that fit and the rank.
fn shape_echo(shape: &[u64]) -> String {
    let limit = crate::status::ECHO_CHARS;
    let mut echo = String::from("[");
    for (i, dim) in shape.iter().enumerate() {
        let next = if i == 0 {
            dim.to_string()
        } else {
            format!(", {dim}")
        };
        if echo.len() + next.len() + 1 > limit {
            return format!("{echo}, ...] (rank {})", shape.len());
        }
        echo.push_str(&next);
    }
    echo.push(']');
    echo
}

/// Checks `t` has `dtype` and exactly `shape`, and returns its bytes.
fn checked<'a>(
    field: &str,
    t: &'a Tensor,
    dtype: Dtype,
    shape: &[usize],
) -> Result<&'a [u8], Refusal> {
    if t.dtype != dtype as i32 {
        let got = Dtype::try_from(t.dtype).map_or_else(
            |_| format!("unknown dtype {}", t.dtype),
            |d| d.as_str_name().to_string(),
        );
        return Err(Refusal::field(
            field,
            format!("dtype is {got}, expected {}", dtype.as_str_name()),
        ));
    }
    if t.shape.len() != shape.len() || t.shape.iter().zip(shape).any(|(&a, &b)| a != b as u64) {
        return Err(Refusal::field(
            field,
            format!("shape is {}, expected {shape:?}", shape_echo(&t.shape)),
        ));
    }
    let itemsize = match dtype {
        Dtype::Float64 | Dtype::Uint64 => 8,
        Dtype::Float32 => 4,
        Dtype::Bool => 1,
        Dtype::Unspecified => 0,
    };
    let expected: usize = shape.iter().product::<usize>() * itemsize;
    if t.data.len() != expected {
        return Err(Refusal::field(
            field,
            format!(
                "data holds {} bytes, shape {shape:?} of {} needs {expected}",
                t.data.len(),
                dtype.as_str_name()
            ),
        ));
    }
    Ok(&t.data)
}

/// Reads a float32 tensor of exactly `shape`. Values are returned as sent (finiteness is
/// the simulator's check, which names the offending index).
pub fn to_f32(field: &str, t: &Tensor, shape: &[usize]) -> Result<Vec<f32>, Refusal> {
    let data = checked(field, t, Dtype::Float32, shape)?;
    Ok(data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// Reads a uint64 tensor of exactly `shape`.
pub fn to_u64(field: &str, t: &Tensor, shape: &[usize]) -> Result<Vec<u64>, Refusal> {
    let data = checked(field, t, Dtype::Uint64, shape)?;
    Ok(data
        .chunks_exact(8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("chunks of 8")))
        .collect())
}

/// Reads a bool tensor of exactly `shape`; bytes other than 0 and 1 are refused.
pub fn to_bool(field: &str, t: &Tensor, shape: &[usize]) -> Result<Vec<bool>, Refusal> {
    let data = checked(field, t, Dtype::Bool, shape)?;
    data.iter()
        .enumerate()
        .map(|(i, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(Refusal::field(
                format!("{field}[{i}]"),
                format!("bool bytes must be 0 or 1, got {b}"),
            )),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_little_endian() {
        let t = from_f32("x", &[2, 2], &[1.0, -2.5, 3.25, 0.0]).unwrap();
        assert_eq!(&t.data[..4], &1.0f32.to_le_bytes());
        assert_eq!(to_f32("x", &t, &[2, 2]).unwrap(), [1.0, -2.5, 3.25, 0.0]);
        let b = from_bool(&[3], [true, false, true].into_iter());
        assert_eq!(b.data, [1, 0, 1]);
        assert_eq!(to_bool("m", &b, &[3]).unwrap(), [true, false, true]);
    }

    #[test]
    fn a_refused_shape_of_a_million_dimensions_is_echoed_in_a_line() {
        let t = Tensor {
            dtype: Dtype::Float32 as i32,
            shape: vec![1; 1_000_000],
            data: vec![0; 4],
        };
        let err = to_f32("actions", &t, &[1, 1])
            .map_err(tonic::Status::from)
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.message().len() < 200, "{} bytes", err.message().len());
        assert!(
            err.message().contains("shape is [1, 1, 1, ")
                && err.message().contains("(rank 1000000)"),
            "{}",
            err.message()
        );
        let wide = shape_echo(&[u64::MAX; 8]);
        assert!(
            wide.len() < 130 && wide.ends_with("...] (rank 8)"),
            "{wide}"
        );
        assert_eq!(shape_echo(&[2, 16]), "[2, 16]");
    }

    #[test]
    fn refuses_wrong_dtype_shape_length_and_non_finite() {
        let t = from_f32("x", &[4], &[0.0; 4]).unwrap();
        let err = to_f32("actions", &t, &[2, 4])
            .map_err(tonic::Status::from)
            .unwrap_err();
        assert!(
            err.message().contains("actions: shape"),
            "{}",
            err.message()
        );
        assert!(
            to_bool("mask", &t, &[4])
                .map_err(tonic::Status::from)
                .unwrap_err()
                .message()
                .contains("dtype")
        );
        let mut short = t.clone();
        short.data.pop();
        assert!(
            to_f32("a", &short, &[4])
                .map_err(tonic::Status::from)
                .unwrap_err()
                .message()
                .contains("bytes")
        );
        let huge = Tensor {
            shape: vec![u64::MAX, u64::MAX],
            ..t
        };
        assert!(to_f32("a", &huge, &[1, 4]).is_err());
        assert_eq!(
            from_f64("r", &[1], &[f64::NAN])
                .map_err(tonic::Status::from)
                .unwrap_err()
                .code(),
            tonic::Code::Internal
        );
        let bad_bool = Tensor {
            dtype: Dtype::Bool as i32,
            shape: vec![1],
            data: vec![2],
        };
        assert!(
            to_bool("mask", &bad_bool, &[1])
                .map_err(tonic::Status::from)
                .unwrap_err()
                .message()
                .contains("mask[0]")
        );
    }
}

/// Bounded fuzzing of the decoding path (property tests; a fixed number of cases in CI).
#[cfg(test)]
mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn any_tensor() -> impl Strategy<Value = Tensor> {
        let dims = prop_oneof![0u64..6, Just(u64::MAX), Just(1u64 << 62), any::<u64>()];
        (
            -2i32..8,
            prop::collection::vec(dims, 0..4),
            prop::collection::vec(any::<u8>(), 0..96),
        )
            .prop_map(|(dtype, shape, data)| Tensor { dtype, shape, data })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn decoding_never_panics_and_accepts_only_consistent_tensors(t in any_tensor(), n in 0usize..5, d in 0usize..5) {
            if let Ok(values) = to_f32("x", &t, &[n, d]) {
                prop_assert_eq!(values.len(), n * d);
                prop_assert_eq!(t.data.len(), n * d * 4);
            }
            if let Ok(mask) = to_bool("m", &t, &[n]) {
                prop_assert_eq!(mask.len(), n);
            }
            if let Ok(seeds) = to_u64("s", &t, &[n]) {
                prop_assert_eq!(seeds.len(), n);
            }
        }
    }
}
