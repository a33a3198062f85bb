//! `MatMul`: matrix product with numpy semantics. A 1-D first operand gets a leading 1 (removed
//! again from the result), a 1-D second operand a trailing 1; the leading (batch) dimensions
//! broadcast. Integer products wrap.
//!
//! This file also holds the numeric helpers the other dense ops (`Gemm`, `Attention`, `GRU`,
//! `Softmax`, `LayerNormalization`) share: `Dot` (dot products accumulated in the element type,
//! or in f64 when [`EvalCtx::accumulate_f64`] asks for it) and `Float`.

use super::common::{broadcast_index, broadcast_shapes, check_dtype, fact, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Elem, ShapeDisplay, Tensor, TensorType, numel};

/// An element type whose dot products the dense ops compute.
pub(crate) trait Dot: Elem {
    /// `sum_i a_i * b_i` over `f(0..n)`, summed sequentially in index order. Floats accumulate
    /// in f64 when `wide` (products too), else in their own type; integers wrap.
    fn dot(n: usize, wide: bool, f: impl FnMut(usize) -> (Self, Self)) -> Self;
}

impl Dot for f32 {
    fn dot(n: usize, wide: bool, mut f: impl FnMut(usize) -> (f32, f32)) -> f32 {
        if wide {
            let mut s = 0f64;
            for i in 0..n {
                let (a, b) = f(i);
                s += a as f64 * b as f64;
            }
            s as f32
        } else {
            let mut s = 0f32;
            for i in 0..n {
                let (a, b) = f(i);
                s += a * b;
            }
            s
        }
    }
}

impl Dot for f64 {
    fn dot(n: usize, _wide: bool, mut f: impl FnMut(usize) -> (f64, f64)) -> f64 {
        let mut s = 0f64;
        for i in 0..n {
            let (a, b) = f(i);
            s += a * b;
        }
        s
    }
}

macro_rules! dot_int {
    ($t:ty) => {
        impl Dot for $t {
            fn dot(n: usize, _wide: bool, mut f: impl FnMut(usize) -> ($t, $t)) -> $t {
                let mut s: $t = 0;
                for i in 0..n {
                    let (a, b) = f(i);
                    s = s.wrapping_add(a.wrapping_mul(b));
                }
                s
            }
        }
    };
}

dot_int!(i32);
dot_int!(i64);

/// The float element types, with the functions the dense ops need.
pub(crate) trait Float:
    Dot
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    const NEG_INF: Self;
    fn exp(self) -> Self;
    fn tanh(self) -> Self;
    fn is_nan(self) -> bool;
}

macro_rules! float_impl {
    ($t:ty) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            const NEG_INF: Self = <$t>::NEG_INFINITY;
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            fn is_nan(self) -> bool {
                <$t>::is_nan(self)
            }
        }
    };
}

float_impl!(f32);
float_impl!(f64);

/// `sum_i f(i)` for `i` in `0..n`, sequentially; in f64 when `wide`.
pub(crate) fn sum<T: Float>(n: usize, wide: bool, mut f: impl FnMut(usize) -> T) -> T {
    if wide {
        let mut s = 0f64;
        for i in 0..n {
            s += f(i).to_f64();
        }
        T::from_f64(s)
    } else {
        let mut s = T::ZERO;
        for i in 0..n {
            s = s + f(i);
        }
        s
    }
}

/// Element types `MatMul` evaluates.
pub(crate) const MATMUL_TYPES: &[DType] = &[DType::F32, DType::F64, DType::I32, DType::I64];

/// Runs `$body` with `$T` bound to the [`Dot`] type of `$dtype`.
macro_rules! for_each_dot {
    ($dtype:expr, $what:expr, $T:ident => $body:expr) => {
        match $dtype {
            DType::F32 => {
                type $T = f32;
                $body
            }
            DType::F64 => {
                type $T = f64;
                $body
            }
            DType::I32 => {
                type $T = i32;
                $body
            }
            DType::I64 => {
                type $T = i64;
                $body
            }
            other => Err(OpError::new(format!(
                "input '{}' has type {other}; supported: f32, f64, i32, i64",
                $what
            ))),
        }
    };
}
pub(crate) use for_each_dot;

/// The geometry of a (batched) matrix product.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct MatShape {
    pub a_batch: Vec<usize>,
    pub b_batch: Vec<usize>,
    pub batch: Vec<usize>,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub out: Vec<usize>,
}

impl MatShape {
    /// Numpy `matmul` shapes; fails on scalars, on a contraction mismatch and on batch
    /// dimensions that do not broadcast.
    pub(crate) fn new(a: &[usize], b: &[usize]) -> OpResult<MatShape> {
        if a.is_empty() || b.is_empty() {
            return Err(OpError::new(format!(
                "operands must have rank >= 1, got shapes {} and {}",
                ShapeDisplay(a),
                ShapeDisplay(b)
            )));
        }
        let (a_batch, m, ka) = match a.len() {
            1 => (&a[..0], 1, a[0]),
            r => (&a[..r - 2], a[r - 2], a[r - 1]),
        };
        let (b_batch, kb, n) = match b.len() {
            1 => (&b[..0], b[0], 1),
            r => (&b[..r - 2], b[r - 2], b[r - 1]),
        };
        if ka != kb {
            return Err(OpError::new(format!(
                "cannot multiply shapes {} and {}: inner dimensions {ka} and {kb} differ",
                ShapeDisplay(a),
                ShapeDisplay(b)
            )));
        }
        let batch = broadcast_shapes(&[a_batch, b_batch]).map_err(|_| {
            OpError::new(format!(
                "cannot multiply shapes {} and {}: batch dimensions do not broadcast",
                ShapeDisplay(a),
                ShapeDisplay(b)
            ))
        })?;
        let mut out = batch.clone();
        if a.len() > 1 {
            out.push(m);
        }
        if b.len() > 1 {
            out.push(n);
        }
        numel(&out)?;
        Ok(MatShape {
            a_batch: a_batch.to_vec(),
            b_batch: b_batch.to_vec(),
            batch,
            m,
            k: ka,
            n,
            out,
        })
    }

    /// Multiply-adds of the product, times 2.
    pub(crate) fn flops(&self) -> u64 {
        let batch: u64 = self.batch.iter().map(|&d| d as u64).product();
        2u64.saturating_mul(batch)
            .saturating_mul(self.m as u64)
            .saturating_mul(self.n as u64)
            .saturating_mul(self.k as u64)
    }

    /// The product of row-major `a` and `b` laid out as this shape says.
    pub(crate) fn compute<T: Dot>(&self, a: &[T], b: &[T], wide: bool) -> OpResult<Vec<T>> {
        let (m, k, n) = (self.m, self.k, self.n);
        let a_mat = m * k;
        let b_mat = k * n;
        let a_count: usize = self.a_batch.iter().product();
        let b_count: usize = self.b_batch.iter().product();
        if a.len() != a_count * a_mat || b.len() != b_count * b_mat {
            return Err(OpError::new(
                "operand data does not match the shapes inferred for MatMul",
            ));
        }
        let ia = broadcast_index(&self.a_batch, &self.batch);
        let ib = broadcast_index(&self.b_batch, &self.batch);
        let mut out = Vec::with_capacity(numel(&self.out)?);
        for (&pa, &pb) in ia.iter().zip(&ib) {
            let am = &a[pa * a_mat..(pa + 1) * a_mat];
            let bm = &b[pb * b_mat..(pb + 1) * b_mat];
            for i in 0..m {
                let row = &am[i * k..(i + 1) * k];
                for j in 0..n {
                    out.push(T::dot(k, wide, |p| (row[p], bm[p * n + j])));
                }
            }
        }
        Ok(out)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MatMul;

impl ParseOp for MatMul {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(MatMul)
    }
}

impl Operator for MatMul {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let a = fact(inputs, 0, "A")?;
        let b = fact(inputs, 1, "B")?;
        check_dtype(a.ty.dtype, MATMUL_TYPES, "A")?;
        if a.ty.dtype != b.ty.dtype {
            return Err(OpError::new(format!(
                "operands have different types: {} and {}",
                a.ty, b.ty
            )));
        }
        let s = MatShape::new(&a.ty.shape, &b.ty.shape)?;
        Ok(vec![TensorType::new(a.ty.dtype, s.out)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        let s = MatShape::new(a.shape(), b.shape())?;
        for_each_dot!(a.dtype(), "A", T => {
            let out = s.compute::<T>(a.view::<T>()?, b.view::<T>()?, ctx.accumulate_f64)?;
            Ok(vec![Tensor::from_vec(s.out.clone(), out)?])
        })
    }

    fn flops(&self, inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        match (
            inputs.first().copied().flatten(),
            inputs.get(1).copied().flatten(),
        ) {
            (Some(a), Some(b)) => MatShape::new(&a.shape, &b.shape).map_or(0, |s| s.flops()),
            _ => 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(a: Tensor, b: Tensor) -> OpResult<Tensor> {
        Ok(MatMul
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())?
            .remove(0))
    }

    #[test]
    fn one_d_operands_and_broadcast() {
        let s = MatShape::new(&[3], &[2, 3, 4]).unwrap();
        assert_eq!(s.out, vec![2, 4]);
        let s = MatShape::new(&[2, 1, 3, 4], &[5, 4, 2]).unwrap();
        assert_eq!(s.out, vec![2, 5, 3, 2]);
        assert_eq!(s.flops(), 2 * 10 * 3 * 2 * 4);
        assert_eq!(MatShape::new(&[4], &[4]).unwrap().out, Vec::<usize>::new());
        let e = MatShape::new(&[2, 3], &[4, 2]).unwrap_err();
        assert!(e.0.contains("inner dimensions 3 and 4"), "{e}");
        assert!(MatShape::new(&[], &[2]).is_err());
        assert!(MatShape::new(&[2, 2, 3], &[3, 3, 1]).is_err());
    }

    #[test]
    fn values_and_integer_wrap() {
        let a = Tensor::from_vec(vec![2, 2], vec![1.0f32, 2.0, 3.0, 4.0]).unwrap();
        let b = Tensor::from_vec(vec![2], vec![1.0f32, -1.0]).unwrap();
        assert_eq!(run(a, b).unwrap().view::<f32>().unwrap(), &[-1.0, -1.0]);
        let a = Tensor::from_vec(vec![1, 2], vec![i32::MAX, 1]).unwrap();
        let b = Tensor::from_vec(vec![2, 1], vec![2, 2]).unwrap();
        assert_eq!(run(a, b).unwrap().view::<i32>().unwrap(), &[0]);
        let a = Tensor::from_vec(vec![2], vec![1u8, 2]).unwrap();
        assert!(run(a.clone(), a).is_err());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lit, usizes};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    /// The numpy matmul batch layout: operand batch strides over the broadcast batch shape.
    fn batch_strides(shape: &[usize], batch: &[usize]) -> Vec<usize> {
        let r = shape.len();
        let own = if r >= 2 { &shape[..r - 2] } else { &[][..] };
        let mat: usize = if r >= 2 { shape[r - 2] * shape[r - 1] } else { shape.iter().product() };
        let s: Vec<usize> = crate::ir::strides(own).iter().map(|x| x * mat).collect();
        let off = batch.len().saturating_sub(own.len());
        (0..batch.len())
            .map(|a| if a < off || own[a - off] == 1 { 0 } else { s[a - off] })
            .collect()
    }

    impl Lower for super::MatMul {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let a = cx.view.in_ty(0)?.clone();
            let b = cx.view.in_ty(1)?.clone();
            let out = cx.view.out_ty(0)?.clone();
            if a.dtype != DType::F32 || a.rank() < 2 || b.rank() < 2 {
                return Err(OpError::new("only f32 operands of rank >= 2 are lowered"));
            }
            let (m, k) = (a.shape[a.rank() - 2], a.shape[a.rank() - 1]);
            let n = b.shape[b.rank() - 1];
            if b.rank() == 2 {
                // A constant or shared right operand: one GEMM over all rows of A.
                let rows = lit(a.numel() / k.max(1));
                let (k, n) = (lit(k), lit(n));
                let x = cx.input(0)?;
                let w = cx.input(1)?;
                let o = cx.output(0)?;
                return Ok(quote!(rt::linalg::gemm(#x, #w, None, #o, #rows, #k, #n)));
            }
            let batch = out.shape[..out.rank() - 2].to_vec();
            let sa = usizes(&batch_strides(&a.shape, &batch));
            let sb = usizes(&batch_strides(&b.shape, &batch));
            let bs = usizes(&batch);
            let (m, k, n) = (lit(m), lit(k), lit(n));
            let x = cx.input(0)?;
            let y = cx.input(1)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::linalg::matmul(#x, #sa, #y, #sb, #o, #bs, #m, #k, #n)))
        }
    }
}
