//! Typed tensors with static shapes: the constants and run-time values of the IR.

use std::fmt;

/// Element types the IR supports. Anything else is rejected at import with the tensor's name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    F32,
    F64,
    I8,
    U8,
    I32,
    I64,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64)
    }

    pub fn is_int(self) -> bool {
        matches!(self, DType::I8 | DType::U8 | DType::I32 | DType::I64)
    }

    /// The ONNX `TensorProto.DataType` code.
    pub fn onnx_code(self) -> i32 {
        match self {
            DType::F32 => 1,
            DType::U8 => 2,
            DType::I8 => 3,
            DType::I32 => 6,
            DType::I64 => 7,
            DType::Bool => 9,
            DType::F64 => 11,
        }
    }

    /// Maps an ONNX `TensorProto.DataType` code; `Err` carries the ONNX name of the type.
    pub fn from_onnx_code(code: i32) -> Result<DType, String> {
        Ok(match code {
            1 => DType::F32,
            2 => DType::U8,
            3 => DType::I8,
            6 => DType::I32,
            7 => DType::I64,
            9 => DType::Bool,
            11 => DType::F64,
            other => return Err(onnx_type_name(other).to_string()),
        })
    }
}

/// The ONNX name of a `TensorProto.DataType` code, for error messages.
pub fn onnx_type_name(code: i32) -> &'static str {
    match code {
        0 => "UNDEFINED",
        1 => "FLOAT",
        2 => "UINT8",
        3 => "INT8",
        4 => "UINT16",
        5 => "INT16",
        6 => "INT32",
        7 => "INT64",
        8 => "STRING",
        9 => "BOOL",
        10 => "FLOAT16",
        11 => "DOUBLE",
        12 => "UINT32",
        13 => "UINT64",
        14 => "COMPLEX64",
        15 => "COMPLEX128",
        16 => "BFLOAT16",
        17..=20 => "FLOAT8",
        21 => "UINT4",
        22 => "INT4",
        23 => "FLOAT4E2M1",
        _ => "unknown data type",
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::I8 => "i8",
            DType::U8 => "u8",
            DType::I32 => "i32",
            DType::I64 => "i64",
            DType::Bool => "bool",
        };
        f.write_str(s)
    }
}

/// The largest tensor (in elements) the compiler accepts anywhere: a claimed shape beyond this is
/// rejected before anything is allocated for it.
pub const MAX_ELEMENTS: usize = 1 << 24;

/// Dtype and fully static shape of a value.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct TensorType {
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl TensorType {
    /// Checks the element count against [`MAX_ELEMENTS`].
    pub fn new(dtype: DType, shape: Vec<usize>) -> Result<TensorType, String> {
        numel(&shape)?;
        Ok(TensorType { dtype, shape })
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    pub fn bytes(&self) -> usize {
        self.numel() * self.dtype.size()
    }
}

impl fmt::Display for TensorType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}{}", self.dtype, ShapeDisplay(&self.shape))
    }
}

/// Formats a shape as `[1,12]`.
pub struct ShapeDisplay<'a>(pub &'a [usize]);

impl fmt::Display for ShapeDisplay<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str("]")
    }
}

/// Element count of a shape, refusing overflow and anything above [`MAX_ELEMENTS`].
pub fn numel(shape: &[usize]) -> Result<usize, String> {
    let mut n: usize = 1;
    for &d in shape {
        n = n
            .checked_mul(d)
            .filter(|&n| n <= MAX_ELEMENTS)
            .ok_or_else(|| {
                format!(
                    "shape {} has more than {MAX_ELEMENTS} elements",
                    ShapeDisplay(shape)
                )
            })?;
    }
    Ok(n)
}

/// The element storage of a tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Data {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I8(Vec<i8>),
    U8(Vec<u8>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl Data {
    pub fn dtype(&self) -> DType {
        match self {
            Data::F32(_) => DType::F32,
            Data::F64(_) => DType::F64,
            Data::I8(_) => DType::I8,
            Data::U8(_) => DType::U8,
            Data::I32(_) => DType::I32,
            Data::I64(_) => DType::I64,
            Data::Bool(_) => DType::Bool,
        }
    }

    pub fn len(&self) -> usize {
        match self {
            Data::F32(v) => v.len(),
            Data::F64(v) => v.len(),
            Data::I8(v) => v.len(),
            Data::U8(v) => v.len(),
            Data::I32(v) => v.len(),
            Data::I64(v) => v.len(),
            Data::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as little-endian bytes (booleans as 0/1).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            Data::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Data::I8(v) => v.iter().map(|&x| x as u8).collect(),
            Data::U8(v) => v.clone(),
            Data::Bool(v) => v.iter().map(|&x| x as u8).collect(),
        }
    }

    /// Elements of `dtype` from little-endian bytes.
    pub fn from_le_bytes(dtype: DType, raw: &[u8]) -> Result<Data, String> {
        fn chunks<const N: usize, T>(raw: &[u8], f: fn([u8; N]) -> T) -> Vec<T> {
            raw.chunks_exact(N)
                .map(|c| {
                    let mut a = [0u8; N];
                    a.copy_from_slice(c);
                    f(a)
                })
                .collect()
        }
        if !raw.len().is_multiple_of(dtype.size()) {
            return Err(format!(
                "{} data bytes is not a whole number of {dtype} elements",
                raw.len()
            ));
        }
        Ok(match dtype {
            DType::F32 => Data::F32(chunks(raw, f32::from_le_bytes)),
            DType::F64 => Data::F64(chunks(raw, f64::from_le_bytes)),
            DType::I64 => Data::I64(chunks(raw, i64::from_le_bytes)),
            DType::I32 => Data::I32(chunks(raw, i32::from_le_bytes)),
            DType::I8 => Data::I8(raw.iter().map(|&b| b as i8).collect()),
            DType::U8 => Data::U8(raw.to_vec()),
            DType::Bool => Data::Bool(raw.iter().map(|&b| b != 0).collect()),
        })
    }
}

/// A Rust element type that a [`Data`] variant stores.
pub trait Elem:
    Copy + Default + PartialEq + PartialOrd + fmt::Debug + Send + Sync + 'static
{
    const DTYPE: DType;
    fn slice(data: &Data) -> Option<&[Self]>;
    fn wrap(values: Vec<Self>) -> Data;
    /// Lossless-where-possible conversion used by `Cast` and by shape/index inputs.
    fn to_f64(self) -> f64;
    /// ONNX `Cast` semantics from f64 (truncation toward zero for integers, saturating here).
    fn from_f64(v: f64) -> Self;
    fn to_i64(self) -> i64;
    fn from_i64(v: i64) -> Self;
}

macro_rules! elem {
    ($t:ty, $variant:ident, $from_f64:expr, $from_i64:expr, $to_f64:expr, $to_i64:expr) => {
        impl Elem for $t {
            const DTYPE: DType = DType::$variant;
            fn slice(data: &Data) -> Option<&[Self]> {
                match data {
                    Data::$variant(v) => Some(v),
                    _ => None,
                }
            }
            fn wrap(values: Vec<Self>) -> Data {
                Data::$variant(values)
            }
            fn to_f64(self) -> f64 {
                let f: fn($t) -> f64 = $to_f64;
                f(self)
            }
            fn from_f64(v: f64) -> Self {
                let f: fn(f64) -> $t = $from_f64;
                f(v)
            }
            fn to_i64(self) -> i64 {
                let f: fn($t) -> i64 = $to_i64;
                f(self)
            }
            fn from_i64(v: i64) -> Self {
                let f: fn(i64) -> $t = $from_i64;
                f(v)
            }
        }
    };
}

elem!(f32, F32, |v| v as f32, |v| v as f32, |v| v as f64, |v| v
    as i64);
elem!(f64, F64, |v| v, |v| v as f64, |v| v, |v| v as i64);
elem!(i8, I8, |v| v as i8, |v| v as i8, |v| v as f64, |v| v as i64);
elem!(u8, U8, |v| v as u8, |v| v as u8, |v| v as f64, |v| v as i64);
elem!(i32, I32, |v| v as i32, |v| v as i32, |v| v as f64, |v| v
    as i64);
elem!(i64, I64, |v| v as i64, |v| v, |v| v as f64, |v| v);
elem!(
    bool,
    Bool,
    |v| v != 0.0,
    |v| v != 0,
    |v| if v { 1.0 } else { 0.0 },
    |v| v as i64
);

/// Runs `$body` with `$T` bound to the Rust element type of `$dtype`.
#[macro_export]
macro_rules! for_each_dtype {
    ($dtype:expr, $T:ident => $body:expr) => {
        match $dtype {
            $crate::ir::DType::F32 => {
                type $T = f32;
                $body
            }
            $crate::ir::DType::F64 => {
                type $T = f64;
                $body
            }
            $crate::ir::DType::I8 => {
                type $T = i8;
                $body
            }
            $crate::ir::DType::U8 => {
                type $T = u8;
                $body
            }
            $crate::ir::DType::I32 => {
                type $T = i32;
                $body
            }
            $crate::ir::DType::I64 => {
                type $T = i64;
                $body
            }
            $crate::ir::DType::Bool => {
                type $T = bool;
                $body
            }
        }
    };
}

/// A tensor: static shape plus row-major data.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Data,
}

impl Tensor {
    /// Builds a tensor; fails when the data length does not match the shape.
    pub fn new(shape: Vec<usize>, data: Data) -> Result<Tensor, String> {
        let n = numel(&shape)?;
        if n != data.len() {
            return Err(format!(
                "shape {} needs {n} elements, data has {}",
                ShapeDisplay(&shape),
                data.len()
            ));
        }
        Ok(Tensor { shape, data })
    }

    /// Builds a tensor from a typed vector; fails when the length does not match the shape.
    pub fn from_vec<T: Elem>(shape: Vec<usize>, values: Vec<T>) -> Result<Tensor, String> {
        Tensor::new(shape, T::wrap(values))
    }

    /// A rank-0 tensor.
    pub fn scalar<T: Elem>(v: T) -> Tensor {
        Tensor {
            shape: vec![],
            data: T::wrap(vec![v]),
        }
    }

    /// A tensor of `shape` filled with `T::default()` (zero / false).
    pub fn zeros(dtype: DType, shape: Vec<usize>) -> Result<Tensor, String> {
        let n = numel(&shape)?;
        let data = for_each_dtype!(dtype, T => T::wrap(vec![T::default(); n]));
        Ok(Tensor { shape, data })
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }

    pub fn ty(&self) -> TensorType {
        TensorType {
            dtype: self.dtype(),
            shape: self.shape.clone(),
        }
    }

    pub fn data(&self) -> &Data {
        &self.data
    }

    pub fn into_data(self) -> Data {
        self.data
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// The elements as `&[T]`; fails with a message naming both dtypes on a mismatch.
    pub fn view<T: Elem>(&self) -> Result<&[T], String> {
        T::slice(&self.data).ok_or_else(|| {
            format!(
                "expected a {} tensor, found {}",
                T::DTYPE,
                self.data.dtype()
            )
        })
    }

    /// The same data under another shape with the same element count.
    pub fn reshaped(self, shape: Vec<usize>) -> Result<Tensor, String> {
        Tensor::new(shape, self.data)
    }

    /// Integer contents (i32 or i64) as `i64`, for shape, axes and index operands.
    pub fn to_i64_vec(&self) -> Result<Vec<i64>, String> {
        match &self.data {
            Data::I64(v) => Ok(v.clone()),
            Data::I32(v) => Ok(v.iter().map(|&x| x as i64).collect()),
            other => Err(format!(
                "expected an integer (i32/i64) tensor, found {}",
                other.dtype()
            )),
        }
    }

    /// Converts every element to f64 (for comparisons and reports).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        for_each_dtype!(self.dtype(), T => T::slice(&self.data)
            .map(|v| v.iter().map(|x| x.to_f64()).collect())
            .unwrap_or_default())
    }

    /// Converts to another dtype with ONNX `Cast` semantics.
    pub fn cast(&self, to: DType) -> Tensor {
        if to == self.dtype() {
            return self.clone();
        }
        let data = for_each_dtype!(self.dtype(), S => {
            let src = S::slice(&self.data).unwrap_or(&[]);
            for_each_dtype!(to, D => {
                let out: Vec<D> = if S::DTYPE.is_float() || D::DTYPE.is_float() {
                    src.iter().map(|x| D::from_f64(x.to_f64())).collect()
                } else {
                    src.iter().map(|x| D::from_i64(x.to_i64())).collect()
                };
                D::wrap(out)
            })
        });
        Tensor {
            shape: self.shape.clone(),
            data,
        }
    }
}

/// Row-major strides of a shape, in elements.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_length_against_shape() {
        let err = Tensor::from_vec(vec![2, 3], vec![1.0f32; 5]).unwrap_err();
        assert_eq!(err, "shape [2,3] needs 6 elements, data has 5");
    }

    #[test]
    fn absurd_shapes_are_refused_before_allocation() {
        let err = Tensor::zeros(DType::F32, vec![1 << 20, 1 << 20]).unwrap_err();
        assert!(err.contains("more than"), "{err}");
        let err = numel(&[usize::MAX, 2]).unwrap_err();
        assert!(err.contains("more than"), "{err}");
    }

    #[test]
    fn cast_follows_onnx_rules() {
        let t = Tensor::from_vec(vec![3], vec![-1.7f32, 0.0, 2.9]).unwrap();
        assert_eq!(t.cast(DType::I64).view::<i64>().unwrap(), &[-1, 0, 2]);
        assert_eq!(
            t.cast(DType::Bool).view::<bool>().unwrap(),
            &[true, false, true]
        );
        let b = Tensor::from_vec(vec![2], vec![true, false]).unwrap();
        assert_eq!(b.cast(DType::F32).view::<f32>().unwrap(), &[1.0, 0.0]);
    }

    #[test]
    fn strides_are_row_major() {
        assert_eq!(strides(&[2, 3, 4]), vec![12, 4, 1]);
        assert_eq!(strides(&[]), Vec::<usize>::new());
    }
}
