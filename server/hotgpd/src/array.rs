//! `pb::Array` (raw little-endian bytes + shape + dtype) to and from f64 buffers, with the
//! checks that turn a malformed array into a typed error instead of a panic.

use faer::Mat;

use crate::error::ServiceError;
use crate::pb::{self, DType, ErrorCode};

const F64_SIZE: usize = std::mem::size_of::<f64>();

/// A validated f64 array: its shape and its raw little-endian bytes.
#[derive(Clone, Copy, Debug)]
pub struct ArrayView<'a> {
    pub rows: usize,
    pub cols: usize,
    pub data: &'a [u8],
}

impl ArrayView<'_> {
    pub fn to_f64s(&self) -> Vec<f64> {
        le_bytes_to_f64s(self.data)
    }
}

/// `prod(shape)` as usize, or a DIMENSION error on overflow.
fn element_count(shape: &[usize], name: &str) -> Result<usize, ServiceError> {
    shape
        .iter()
        .try_fold(1usize, |acc, &s| acc.checked_mul(s))
        .ok_or_else(|| ServiceError::dimension(format!("{name}: shape {shape:?} overflows")))
}

/// Checks dtype and byte length; returns the shape. Unknown dtype numbers are DECODE
/// errors (prost would silently read them as the default).
fn checked<'a>(a: Option<&'a pb::Array>, name: &str) -> Result<(Vec<usize>, &'a [u8]), ServiceError> {
    let a = a.ok_or_else(|| ServiceError::dimension(format!("{name}: missing")))?;
    match DType::try_from(a.dtype) {
        Err(_) => {
            return Err(ServiceError::decode(format!(
                "{name}: unknown dtype number {}",
                a.dtype
            )))
        }
        Ok(DType::Float64) => {}
        Ok(other) => {
            return Err(ServiceError::dimension(format!(
                "{name}: dtype {} is not supported (send FLOAT64)",
                other.as_str_name()
            )))
        }
    }
    let shape = a
        .shape
        .iter()
        .map(|&s| usize::try_from(s))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| ServiceError::dimension(format!("{name}: shape {:?} too large", a.shape)))?;
    let expected = element_count(&shape, name)?
        .checked_mul(F64_SIZE)
        .ok_or_else(|| ServiceError::dimension(format!("{name}: shape {shape:?} overflows")))?;
    if a.data.len() != expected {
        return Err(ServiceError::dimension(format!(
            "{name}: {} bytes for shape {shape:?} (expected {expected} = prod(shape) * 8)",
            a.data.len()
        )));
    }
    Ok((shape, &a.data))
}

/// An `n × k` matrix (rank 2).
pub fn matrix<'a>(a: Option<&'a pb::Array>, name: &str) -> Result<ArrayView<'a>, ServiceError> {
    let (shape, data) = checked(a, name)?;
    match shape[..] {
        [rows, cols] => Ok(ArrayView { rows, cols, data }),
        _ => Err(ServiceError::dimension(format!(
            "{name}: shape {shape:?} must have rank 2 (rows x columns)"
        ))),
    }
}

/// A length-`n` vector, given as rank 1 or as an `n × 1` column.
pub fn vector<'a>(a: Option<&'a pb::Array>, name: &str) -> Result<ArrayView<'a>, ServiceError> {
    let (shape, data) = checked(a, name)?;
    match shape[..] {
        [rows] | [rows, 1] => Ok(ArrayView { rows, cols: 1, data }),
        _ => Err(ServiceError::dimension(format!(
            "{name}: shape {shape:?} must be (n,) or (n, 1)"
        ))),
    }
}

/// Decodes little-endian f64s; `bytes.len()` is a multiple of 8 (checked by [`matrix`]).
pub fn le_bytes_to_f64s(bytes: &[u8]) -> Vec<f64> {
    bytes
        .chunks_exact(F64_SIZE)
        .map(|c| {
            let mut b = [0u8; F64_SIZE];
            b.copy_from_slice(c);
            f64::from_le_bytes(b)
        })
        .collect()
}

pub fn f64s_to_le_bytes(values: &[f64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * F64_SIZE);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// NON_FINITE error naming the first NaN/Inf.
pub fn check_finite(values: &[f64], name: &str) -> Result<(), ServiceError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ServiceError::new(
            ErrorCode::NonFinite,
            format!("{name}: non-finite value {} at flat index {i}", values[i]),
        )),
    }
}

/// A row-major buffer as a faer matrix.
pub fn to_mat(rows: usize, cols: usize, values: &[f64]) -> Mat<f64> {
    Mat::from_fn(rows, cols, |i, j| values[i * cols + j])
}

/// An f64 array with the given shape.
pub fn encode(values: &[f64], shape: &[usize]) -> pb::Array {
    pb::Array {
        data: f64s_to_le_bytes(values),
        shape: shape.iter().map(|&s| s as u64).collect(),
        dtype: DType::Float64 as i32,
    }
}

/// A faer matrix as an `rows × cols` array (row-major).
pub fn encode_mat(m: &Mat<f64>) -> pb::Array {
    let (r, c) = (m.nrows(), m.ncols());
    let mut data = Vec::with_capacity(r * c * F64_SIZE);
    for i in 0..r {
        for j in 0..c {
            data.extend_from_slice(&m[(i, j)].to_le_bytes());
        }
    }
    pb::Array {
        data,
        shape: vec![r as u64, c as u64],
        dtype: DType::Float64 as i32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr(values: &[f64], shape: &[u64]) -> pb::Array {
        pb::Array {
            data: f64s_to_le_bytes(values),
            shape: shape.to_vec(),
            dtype: DType::Float64 as i32,
        }
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let values = [0.1, -0.0, f64::MIN_POSITIVE, 1e300, -3.5, 7.0];
        let a = encode(&values, &[2, 3]);
        let v = matrix(Some(&a), "x").unwrap();
        assert_eq!((v.rows, v.cols), (2, 3));
        let back = v.to_f64s();
        assert_eq!(
            back.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            values.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        let m = to_mat(2, 3, &back);
        assert_eq!(encode_mat(&m), a);
    }

    #[test]
    fn little_endian_on_the_wire() {
        assert_eq!(f64s_to_le_bytes(&[1.0]), vec![0, 0, 0, 0, 0, 0, 0xf0, 0x3f]);
    }

    #[test]
    fn rejects_bad_arrays() {
        let code = |r: Result<ArrayView<'_>, ServiceError>| r.unwrap_err().code;
        assert_eq!(code(matrix(None, "x")), ErrorCode::Dimension);
        assert_eq!(code(matrix(Some(&arr(&[1.0; 6], &[6])), "x")), ErrorCode::Dimension);
        assert_eq!(
            code(matrix(Some(&arr(&[1.0; 6], &[2, 3, 1])), "x")),
            ErrorCode::Dimension
        );
        assert_eq!(code(matrix(Some(&arr(&[1.0; 5], &[2, 3])), "x")), ErrorCode::Dimension);
        let mut short = arr(&[1.0; 6], &[2, 3]);
        short.data.pop();
        assert_eq!(code(matrix(Some(&short), "x")), ErrorCode::Dimension);
        let mut f32s = arr(&[1.0; 3], &[2, 3]);
        f32s.dtype = DType::Float32 as i32;
        assert_eq!(code(matrix(Some(&f32s), "x")), ErrorCode::Dimension);
        let mut unspecified = arr(&[1.0; 6], &[2, 3]);
        unspecified.dtype = DType::DtypeUnspecified as i32;
        assert_eq!(code(matrix(Some(&unspecified), "x")), ErrorCode::Dimension);
        let mut unknown = arr(&[1.0; 6], &[2, 3]);
        unknown.dtype = 42;
        assert_eq!(code(matrix(Some(&unknown), "x")), ErrorCode::Decode);
        let huge = arr(&[], &[u64::MAX, u64::MAX]);
        assert_eq!(code(matrix(Some(&huge), "x")), ErrorCode::Dimension);
        assert_eq!(code(vector(Some(&arr(&[1.0; 6], &[3, 2])), "r")), ErrorCode::Dimension);
        assert_eq!(vector(Some(&arr(&[1.0; 3], &[3, 1])), "r").unwrap().rows, 3);
        assert_eq!(vector(Some(&arr(&[1.0; 3], &[3])), "r").unwrap().rows, 3);
    }

    #[test]
    fn finds_non_finite() {
        assert!(check_finite(&[1.0, 2.0], "x").is_ok());
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert_eq!(check_finite(&[1.0, bad], "x").unwrap_err().code, ErrorCode::NonFinite);
        }
    }
}
