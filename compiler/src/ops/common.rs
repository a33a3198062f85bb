//! Helpers shared by the op files: operand access, axes, broadcasting, numeric element traits.

use super::{Fact, OpError, OpResult};
use crate::ir::{DType, Elem, ShapeDisplay, Tensor, TensorType, strides};

/// Required input `i` of shape inference.
pub fn fact<'a>(inputs: &[Option<Fact<'a>>], i: usize, what: &str) -> OpResult<Fact<'a>> {
    inputs
        .get(i)
        .copied()
        .flatten()
        .ok_or_else(|| OpError::new(format!("missing required input {i} ('{what}')")))
}

/// Optional input `i` of shape inference.
pub fn opt_fact<'a>(inputs: &[Option<Fact<'a>>], i: usize) -> Option<Fact<'a>> {
    inputs.get(i).copied().flatten()
}

/// Required input `i` of evaluation.
pub fn tensor<'a>(inputs: &[Option<&'a Tensor>], i: usize, what: &str) -> OpResult<&'a Tensor> {
    inputs
        .get(i)
        .copied()
        .flatten()
        .ok_or_else(|| OpError::new(format!("missing required input {i} ('{what}')")))
}

/// Optional input `i` of evaluation.
pub fn opt_tensor<'a>(inputs: &[Option<&'a Tensor>], i: usize) -> Option<&'a Tensor> {
    inputs.get(i).copied().flatten()
}

/// The integer contents of an input that must be known at compile time (shapes, axes, ...).
pub fn const_ints(f: Fact, what: &str) -> OpResult<Vec<i64>> {
    let t = f.value.ok_or_else(|| {
        OpError::new(format!(
            "input '{what}' must be a constant once shapes are fixed (it is computed at run time)"
        ))
    })?;
    t.to_i64_vec()
        .map_err(|e| OpError::new(format!("input '{what}': {e}")))
}

/// Normalises an axis in `[-rank, rank)` to `[0, rank)`.
pub fn norm_axis(axis: i64, rank: usize) -> OpResult<usize> {
    let r = rank as i64;
    if axis < -r || axis >= r {
        op_bail_axis(axis, rank)
    } else if axis < 0 {
        Ok((axis + r) as usize)
    } else {
        Ok(axis as usize)
    }
}

fn op_bail_axis(axis: i64, rank: usize) -> OpResult<usize> {
    Err(OpError::new(format!(
        "axis {axis} is out of range for a rank-{rank} tensor"
    )))
}

/// Numpy-style multidirectional broadcast of several shapes.
pub fn broadcast_shapes(shapes: &[&[usize]]) -> OpResult<Vec<usize>> {
    let rank = shapes.iter().map(|s| s.len()).max().unwrap_or(0);
    let mut out = vec![1usize; rank];
    for s in shapes {
        let off = rank - s.len();
        for (i, &d) in s.iter().enumerate() {
            let o = &mut out[off + i];
            if *o == 1 {
                *o = d;
            } else if d != 1 && d != *o {
                let list: Vec<String> =
                    shapes.iter().map(|s| ShapeDisplay(s).to_string()).collect();
                return Err(OpError::new(format!(
                    "shapes {} cannot be broadcast together",
                    list.join(" and ")
                )));
            }
        }
    }
    // A zero-sized dimension broadcasts with 1 to 0.
    for s in shapes {
        let off = rank - s.len();
        for (i, &d) in s.iter().enumerate() {
            if d == 0 {
                out[off + i] = 0;
            }
        }
    }
    crate::ir::numel(&out)?;
    Ok(out)
}

/// For every element of `out_shape` (row-major), the flat index of the element of a tensor of
/// `in_shape` that broadcasting maps to it.
pub fn broadcast_index(in_shape: &[usize], out_shape: &[usize]) -> Vec<usize> {
    let n: usize = out_shape.iter().product();
    let rank = out_shape.len();
    let off = rank - in_shape.len();
    let in_strides = strides(in_shape);
    // Stride per output axis: 0 where the input broadcasts.
    let eff: Vec<usize> = (0..rank)
        .map(|a| {
            if a < off || in_shape[a - off] == 1 {
                0
            } else {
                in_strides[a - off]
            }
        })
        .collect();
    let mut idx = vec![0usize; rank];
    let mut out = Vec::with_capacity(n);
    let mut flat = 0usize;
    for _ in 0..n {
        out.push(flat);
        for a in (0..rank).rev() {
            idx[a] += 1;
            flat += eff[a];
            if idx[a] < out_shape[a] {
                break;
            }
            flat -= eff[a] * idx[a];
            idx[a] = 0;
        }
    }
    out
}

/// Applies `f` elementwise over two broadcast operands of the same element type.
pub fn binary_map<A: Elem, O: Elem>(
    a: &Tensor,
    b: &Tensor,
    f: impl Fn(A, A) -> O,
) -> OpResult<Tensor> {
    let shape = broadcast_shapes(&[a.shape(), b.shape()])?;
    let av = a.view::<A>()?;
    let bv = b.view::<A>()?;
    let ia = broadcast_index(a.shape(), &shape);
    let ib = broadcast_index(b.shape(), &shape);
    let out: Vec<O> = ia.iter().zip(&ib).map(|(&i, &j)| f(av[i], bv[j])).collect();
    Ok(Tensor::from_vec(shape, out)?)
}

/// Output type of a broadcasting binary op whose operands must share one dtype.
pub fn infer_binary(
    inputs: &[Option<Fact>],
    out_dtype: Option<DType>,
) -> OpResult<Vec<TensorType>> {
    let a = fact(inputs, 0, "A")?;
    let b = fact(inputs, 1, "B")?;
    if a.ty.dtype != b.ty.dtype {
        return Err(OpError::new(format!(
            "operands have different types: {} and {}",
            a.ty, b.ty
        )));
    }
    let shape = broadcast_shapes(&[&a.ty.shape, &b.ty.shape])?;
    Ok(vec![TensorType::new(
        out_dtype.unwrap_or(a.ty.dtype),
        shape,
    )?])
}

/// Output type of a unary op: the input's type, after checking the dtype is one of `allowed`.
pub fn infer_unary(inputs: &[Option<Fact>], allowed: &[DType]) -> OpResult<Vec<TensorType>> {
    let x = fact(inputs, 0, "X")?;
    check_dtype(x.ty.dtype, allowed, "X")?;
    Ok(vec![x.ty.clone()])
}

/// Rejects a dtype outside `allowed`.
pub fn check_dtype(dtype: DType, allowed: &[DType], what: &str) -> OpResult<()> {
    if allowed.contains(&dtype) {
        Ok(())
    } else {
        let list: Vec<String> = allowed.iter().map(|d| d.to_string()).collect();
        Err(OpError::new(format!(
            "input '{what}' has type {dtype}; supported: {}",
            list.join(", ")
        )))
    }
}

pub const FLOATS: &[DType] = &[DType::F32, DType::F64];
pub const NUMERIC: &[DType] = &[
    DType::F32,
    DType::F64,
    DType::I8,
    DType::U8,
    DType::I32,
    DType::I64,
];
pub const ALL: &[DType] = &[
    DType::F32,
    DType::F64,
    DType::I8,
    DType::U8,
    DType::I32,
    DType::I64,
    DType::Bool,
];

/// Applies a float function elementwise (f32 computed in f32, f64 in f64).
pub fn unary_float(
    x: &Tensor,
    f32_fn: impl Fn(f32) -> f32,
    f64_fn: impl Fn(f64) -> f64,
) -> OpResult<Tensor> {
    let shape = x.shape().to_vec();
    match x.dtype() {
        DType::F32 => Ok(Tensor::from_vec(
            shape,
            x.view::<f32>()?.iter().map(|&v| f32_fn(v)).collect(),
        )?),
        DType::F64 => Ok(Tensor::from_vec(
            shape,
            x.view::<f64>()?.iter().map(|&v| f64_fn(v)).collect(),
        )?),
        other => Err(OpError::new(format!(
            "input 'X' has type {other}; supported: f32, f64"
        ))),
    }
}

/// Arithmetic on the numeric element types. Integer arithmetic wraps (ONNX leaves overflow
/// undefined; the reference must not panic) and integer division by zero gives 0.
pub trait Num: Elem {
    fn zero() -> Self;
    fn one() -> Self;
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn mul(self, o: Self) -> Self;
    fn div(self, o: Self) -> Self;
    fn neg(self) -> Self;
    fn min_value() -> Self;
    fn max_value() -> Self;
}

macro_rules! num_float {
    ($t:ty) => {
        impl Num for $t {
            fn zero() -> Self {
                0.0
            }
            fn one() -> Self {
                1.0
            }
            fn add(self, o: Self) -> Self {
                self + o
            }
            fn sub(self, o: Self) -> Self {
                self - o
            }
            fn mul(self, o: Self) -> Self {
                self * o
            }
            fn div(self, o: Self) -> Self {
                self / o
            }
            fn neg(self) -> Self {
                -self
            }
            fn min_value() -> Self {
                <$t>::NEG_INFINITY
            }
            fn max_value() -> Self {
                <$t>::INFINITY
            }
        }
    };
}

macro_rules! num_int {
    ($t:ty) => {
        impl Num for $t {
            fn zero() -> Self {
                0
            }
            fn one() -> Self {
                1
            }
            fn add(self, o: Self) -> Self {
                self.wrapping_add(o)
            }
            fn sub(self, o: Self) -> Self {
                self.wrapping_sub(o)
            }
            fn mul(self, o: Self) -> Self {
                self.wrapping_mul(o)
            }
            fn div(self, o: Self) -> Self {
                if o == 0 { 0 } else { self.wrapping_div(o) }
            }
            fn neg(self) -> Self {
                self.wrapping_neg()
            }
            fn min_value() -> Self {
                <$t>::MIN
            }
            fn max_value() -> Self {
                <$t>::MAX
            }
        }
    };
}

num_float!(f32);
num_float!(f64);
num_int!(i8);
num_int!(u8);
num_int!(i32);
num_int!(i64);

/// Runs `$body` with `$T` bound to the numeric element type of `$dtype`; `bool` returns an
/// error naming the operand `$what`.
#[macro_export]
macro_rules! for_each_num {
    ($dtype:expr, $what:expr, $T:ident => $body:expr) => {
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
                return Err($crate::ops::OpError::new(format!(
                    "input '{}' has type bool; a numeric type is required",
                    $what
                )))
            }
        }
    };
}

/// Element count of a type as `u64`, for FLOP counts.
pub fn numel_u64(t: &TensorType) -> u64 {
    t.numel() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_shapes_follow_numpy() {
        assert_eq!(
            broadcast_shapes(&[&[2, 1, 3], &[4, 1]]).unwrap(),
            vec![2, 4, 3]
        );
        assert_eq!(broadcast_shapes(&[&[], &[5]]).unwrap(), vec![5]);
        let err = broadcast_shapes(&[&[2, 3], &[4]]).unwrap_err();
        assert_eq!(err.0, "shapes [2,3] and [4] cannot be broadcast together");
    }

    #[test]
    fn broadcast_index_maps_output_to_input() {
        assert_eq!(broadcast_index(&[3], &[2, 3]), vec![0, 1, 2, 0, 1, 2]);
        assert_eq!(broadcast_index(&[2, 1], &[2, 3]), vec![0, 0, 0, 1, 1, 1]);
        assert_eq!(broadcast_index(&[], &[2]), vec![0, 0]);
    }

    #[test]
    fn norm_axis_range() {
        assert_eq!(norm_axis(-1, 3).unwrap(), 2);
        assert!(norm_axis(3, 3).is_err());
        assert!(norm_axis(-4, 3).is_err());
    }
}
