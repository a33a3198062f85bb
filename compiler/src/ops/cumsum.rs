//! `CumSum`: running sum along the axis given by the scalar `axis` input. `exclusive` leaves
//! the current element out, `reverse` sums from the end. The output shape is the input's, so the
//! axis need not be constant for inference (it is checked when it is).

use super::common::{NUMERIC, Num, check_dtype, fact, norm_axis, numel_u64, tensor};
use super::index::around_axis;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct CumSum {
    pub exclusive: bool,
    pub reverse: bool,
}

impl ParseOp for CumSum {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(CumSum {
            exclusive: ctx.attrs.int_or("exclusive", 0)? != 0,
            reverse: ctx.attrs.int_or("reverse", 0)? != 0,
        })
    }
}

/// The axis from the `axis` input's value.
fn axis_of(t: &Tensor, rank: usize) -> OpResult<usize> {
    let v = t
        .to_i64_vec()
        .map_err(|e| OpError::new(format!("input 'axis': {e}")))?;
    match v.as_slice() {
        [a] => norm_axis(*a, rank).map_err(|e| OpError::new(format!("input 'axis': {e}"))),
        _ => Err(OpError::new(format!(
            "input 'axis' must hold one value, found {}",
            v.len()
        ))),
    }
}

fn cumsum<T: Num>(x: &Tensor, axis: usize, op: &CumSum, ctx: &EvalCtx) -> OpResult<Tensor> {
    let src = x.view::<T>()?;
    let (outer, n, inner) = around_axis(x.shape(), axis)?;
    let mut out = vec![T::zero(); src.len()];
    let wide = ctx.accumulate_f64 && T::DTYPE.is_float();
    for o in 0..outer {
        for i in 0..inner {
            let mut acc = T::zero();
            let mut acc64 = 0.0f64;
            for k in 0..n {
                let k = if op.reverse { n - 1 - k } else { k };
                let p = (o * n + k) * inner + i;
                let v = *src
                    .get(p)
                    .ok_or_else(|| OpError::new("input 'x' is smaller than its shape claims"))?;
                if op.exclusive {
                    out[p] = if wide { T::from_f64(acc64) } else { acc };
                }
                if wide {
                    acc64 += v.to_f64();
                } else {
                    acc = acc.add(v);
                }
                if !op.exclusive {
                    out[p] = if wide { T::from_f64(acc64) } else { acc };
                }
            }
        }
    }
    Ok(Tensor::from_vec(x.shape().to_vec(), out)?)
}

impl Operator for CumSum {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        let axis = fact(inputs, 1, "axis")?;
        check_dtype(x.ty.dtype, NUMERIC, "x")?;
        check_dtype(axis.ty.dtype, &[DType::I32, DType::I64], "axis")?;
        if x.ty.rank() == 0 {
            return Err(OpError::new(
                "input 'x' must have rank >= 1, found a scalar",
            ));
        }
        if axis.ty.numel() != 1 {
            return Err(OpError::new(format!(
                "input 'axis' must be a scalar, found {}",
                axis.ty
            )));
        }
        if let Some(a) = axis.value {
            axis_of(a, x.ty.rank())?;
        }
        Ok(vec![x.ty.clone()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "x")?;
        let axis = axis_of(tensor(inputs, 1, "axis")?, x.rank())?;
        for_each_num!(x.dtype(), "x", T => Ok(vec![cumsum::<T>(x, axis, self, ctx)?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exclusive_reverse_on_axis_1() {
        let x = Tensor::from_vec(vec![2, 3], vec![1i32, 2, 3, 4, 5, 6]).unwrap();
        let axis = Tensor::scalar(-1i64);
        let run = |exclusive, reverse| {
            let op = CumSum { exclusive, reverse };
            op.eval(&[Some(&x), Some(&axis)], &EvalCtx::default())
                .unwrap()[0]
                .view::<i32>()
                .unwrap()
                .to_vec()
        };
        assert_eq!(run(false, false), vec![1, 3, 6, 4, 9, 15]);
        assert_eq!(run(true, true), vec![5, 3, 0, 11, 6, 0]);
        let bad = Tensor::scalar(2i32);
        let op = CumSum {
            exclusive: false,
            reverse: false,
        };
        let err = op
            .eval(&[Some(&x), Some(&bad)], &EvalCtx::default())
            .unwrap_err();
        assert!(
            err.0.contains("input 'axis': axis 2 is out of range"),
            "{err}"
        );
    }
}

/// Lowering: the axis must be a constant.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, around, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::CumSum {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            if x.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            let axis = cx
                .view
                .const_input(1)
                .ok_or_else(|| OpError::new("input 'axis' must be a constant"))?;
            let axis = super::axis_of(axis, x.rank())?;
            let (o, a, i) = around(&x.shape, axis);
            let (o, a, i) = (lit(o), lit(a), lit(i));
            let (ex, rev) = (self.exclusive, self.reverse);
            let xi = cx.input(0)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::reduce::cumsum(#xi, #out, #o, #a, #i, #ex, #rev)))
        }
    }
}
