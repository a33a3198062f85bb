//! `MatMulInteger`: `(A - a_zero_point) · (B - b_zero_point)` with numpy `MatMul` shapes, int8 or
//! uint8 operands and an int32 result (sums wrap, as int32 arithmetic does).
//!
//! Zero points as the spec allows: `a_zero_point` is a scalar (or 1 element) or 1-D with one
//! entry per row of `A` (its `M` dimension); `b_zero_point` a scalar or 1-D with one entry per
//! column of `B` (its `N` dimension). Each has its operand's type.

use super::common::{check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::matmul::MatShape;
use super::quantize_linear::int_values;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct MatMulInteger;

impl ParseOp for MatMulInteger {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(MatMulInteger)
    }
}

/// How a zero point applies: `Some(len)` per row/column of that length, `None` per tensor.
fn zp_len(zp: &[usize], want: usize, what: &str, per: &str) -> OpResult<Option<usize>> {
    let n: usize = zp.iter().product();
    if n == 1 && zp.len() <= 1 {
        return Ok(None);
    }
    if zp.len() == 1 && n == want {
        return Ok(Some(n));
    }
    Err(OpError::new(format!(
        "input '{what}' has shape {}; it must be a scalar or 1-D with one entry per {per} ({want})",
        ShapeDisplay(zp)
    )))
}

impl Operator for MatMulInteger {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let a = fact(inputs, 0, "A")?;
        let b = fact(inputs, 1, "B")?;
        check_dtype(a.ty.dtype, &[DType::I8, DType::U8], "A")?;
        check_dtype(b.ty.dtype, &[DType::I8, DType::U8], "B")?;
        let s = MatShape::new(&a.ty.shape, &b.ty.shape)?;
        for (k, op, what, want, per) in [
            (2, a, "a_zero_point", s.m, "row of A"),
            (3, b, "b_zero_point", s.n, "column of B"),
        ] {
            if let Some(z) = opt_fact(inputs, k) {
                if z.ty.dtype != op.ty.dtype {
                    return Err(OpError::new(format!(
                        "input '{what}' has type {} but its operand has {}",
                        z.ty.dtype, op.ty.dtype
                    )));
                }
                zp_len(&z.ty.shape, want, what, per)?;
            }
        }
        Ok(vec![TensorType::new(DType::I32, s.out)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        let s = MatShape::new(a.shape(), b.shape())?;
        let mut av = int_values(a)?;
        let mut bv = int_values(b)?;
        if let Some(z) = opt_tensor(inputs, 2) {
            let zv = int_values(z)?;
            let per_row = zp_len(z.shape(), s.m, "a_zero_point", "row of A")?.is_some();
            // Element p of A is in row (p / K) % M.
            for (p, v) in av.iter_mut().enumerate() {
                *v -= zv[if per_row { (p / s.k.max(1)) % s.m } else { 0 }];
            }
        }
        if let Some(z) = opt_tensor(inputs, 3) {
            let zv = int_values(z)?;
            let per_col = zp_len(z.shape(), s.n, "b_zero_point", "column of B")?.is_some();
            for (p, v) in bv.iter_mut().enumerate() {
                *v -= zv[if per_col { p % s.n } else { 0 }];
            }
        }
        let out = s.compute::<i32>(&av, &bv, ctx.accumulate_f64)?;
        Ok(vec![Tensor::from_vec(s.out.clone(), out)?])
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

    fn run(a: Tensor, b: Tensor, az: Option<Tensor>, bz: Option<Tensor>) -> OpResult<Vec<i32>> {
        let y = MatMulInteger
            .eval(
                &[Some(&a), Some(&b), az.as_ref(), bz.as_ref()],
                &EvalCtx::default(),
            )?
            .remove(0);
        Ok(y.view::<i32>()?.to_vec())
    }

    #[test]
    fn zero_points_per_row_and_per_column() {
        // A [2,2] uint8 with a per-row zero point, B [2,3] int8 with a per-column one.
        let a = Tensor::from_vec(vec![2, 2], vec![11u8, 12, 20, 21]).unwrap();
        let az = Tensor::from_vec(vec![2], vec![10u8, 20]).unwrap();
        let b = Tensor::from_vec(vec![2, 3], vec![1i8, 2, 3, 4, 5, 6]).unwrap();
        let bz = Tensor::from_vec(vec![3], vec![0i8, 1, 2]).unwrap();
        // (A - az) = [[1,2],[0,1]], (B - bz) = [[1,1,1],[4,4,4]].
        assert_eq!(
            run(a.clone(), b.clone(), Some(az), Some(bz)).unwrap(),
            &[9, 9, 9, 4, 4, 4]
        );
        let az = Tensor::scalar(10u8);
        assert_eq!(run(a, b, Some(az), None).unwrap(), &[9, 12, 15, 54, 75, 96]);
    }

    #[test]
    fn bad_zero_points() {
        let a = TensorType::new(DType::U8, vec![2, 4]).unwrap();
        let b = TensorType::new(DType::I8, vec![4, 3]).unwrap();
        let z = TensorType::new(DType::I8, vec![4]).unwrap();
        let f = |ty| Some(Fact { ty, value: None });
        let e = MatMulInteger
            .infer(&[f(&a), f(&b), None, f(&z)])
            .unwrap_err();
        assert!(e.0.contains("one entry per column of B (3)"), "{e}");
        let e = MatMulInteger.infer(&[f(&a), f(&b), f(&z)]).unwrap_err();
        assert!(e.0.contains("'a_zero_point' has type i8"), "{e}");
    }
}

/// Lowering to `blind-runtime`'s `quant::matmul_integer` (a rank-2 `B`, as dynamic quantization
/// of a linear layer gives).
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, lit};
    use crate::ops::{OpError, OpResult};

    impl Lower for super::MatMulInteger {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let a = cx.view.in_ty(0)?.clone();
            let b = cx.view.in_ty(1)?.clone();
            if a.rank() < 1 || b.rank() != 2 {
                return Err(OpError::new(
                    "only a rank-2 B is lowered (batched B runs in the reference interpreter only)",
                ));
            }
            let (k, n) = (b.shape[0], b.shape[1]);
            let rows = a.numel() / k.max(1);
            let m = if a.rank() >= 2 {
                a.shape[a.rank() - 2]
            } else {
                1
            };
            if cx.view.in_ty(2).is_ok_and(|z| z.numel() != 1) && m != rows {
                return Err(OpError::new(
                    "a per-row a_zero_point with a batched A is not lowered",
                ));
            }
            let (rows, k, n) = (lit(rows), lit(k), lit(n));
            let ai = cx.input(0)?;
            let az = cx.opt_input(2)?;
            let bi = cx.input(1)?;
            let bz = cx.opt_input(3)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::quant::matmul_integer(#ai, #az, #bi, #bz, #o, #rows, #k, #n)))
        }
    }
}
