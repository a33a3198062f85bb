//! `ArgMax`: i64 index of the largest element along `axis`. Ties give the first index, or the
//! last with `select_last_index` (opset 12+). `keepdims` keeps the reduced axis as size 1. NaN
//! counts as larger than every number (the first NaN wins).

use super::common::{fact, norm_axis, tensor};
use super::index::{around_axis, total_cmp};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{DType, Elem, Tensor, TensorType};
use std::cmp::Ordering;

#[derive(Clone, Debug, PartialEq)]
pub struct ArgMax {
    pub axis: i64,
    pub keepdims: bool,
    pub select_last_index: bool,
}

impl ParseOp for ArgMax {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(ArgMax {
            axis: ctx.attrs.int_or("axis", 0)?,
            keepdims: ctx.attrs.int_or("keepdims", 1)? != 0,
            select_last_index: if ctx.opset >= 12 {
                ctx.attrs.int_or("select_last_index", 0)? != 0
            } else {
                false
            },
        })
    }
}

impl ArgMax {
    /// The normalised axis and the output shape.
    fn plan(&self, shape: &[usize]) -> OpResult<(usize, Vec<usize>)> {
        let axis = norm_axis(self.axis, shape.len())
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        if shape[axis] == 0 {
            return Err(OpError::new(format!(
                "axis {axis} has size 0: ArgMax of an empty set is undefined"
            )));
        }
        let mut out = shape.to_vec();
        if self.keepdims {
            out[axis] = 1;
        } else {
            out.remove(axis);
        }
        Ok((axis, out))
    }
}

fn argmax<T: Elem>(x: &Tensor, axis: usize, last: bool) -> OpResult<Vec<i64>> {
    let src = x.view::<T>()?;
    let (outer, n, inner) = around_axis(x.shape(), axis)?;
    let mut out = Vec::with_capacity(outer * inner);
    let get = |p: usize| {
        src.get(p)
            .ok_or_else(|| OpError::new("input 'data' is smaller than its shape claims"))
    };
    for o in 0..outer {
        for i in 0..inner {
            let mut best = 0usize;
            let mut best_v = get(o * n * inner + i)?;
            for k in 1..n {
                let v = get((o * n + k) * inner + i)?;
                let c = total_cmp(v, best_v);
                if c == Ordering::Greater || (last && c == Ordering::Equal) {
                    best = k;
                    best_v = v;
                }
            }
            out.push(best as i64);
        }
    }
    Ok(out)
}

impl Operator for ArgMax {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        if x.ty.dtype == DType::Bool {
            return Err(OpError::new(
                "input 'data' has type bool; a numeric type is required",
            ));
        }
        Ok(vec![TensorType::new(
            DType::I64,
            self.plan(&x.ty.shape)?.1,
        )?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let (axis, shape) = self.plan(x.shape())?;
        let v =
            for_each_num!(x.dtype(), "data", T => argmax::<T>(x, axis, self.select_last_index)?);
        Ok(vec![Tensor::from_vec(shape, v)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_and_select_last_index() {
        let x =
            Tensor::from_vec(vec![2, 3], vec![1.0f32, 5.0, 5.0, f32::NAN, 2.0, f32::NAN]).unwrap();
        let run = |axis, keepdims, select_last_index| {
            let op = ArgMax {
                axis,
                keepdims,
                select_last_index,
            };
            let t = op.eval(&[Some(&x)], &EvalCtx::default()).unwrap().remove(0);
            (t.shape().to_vec(), t.view::<i64>().unwrap().to_vec())
        };
        assert_eq!(run(1, true, false), (vec![2, 1], vec![1, 0]));
        assert_eq!(run(-1, false, true), (vec![2], vec![2, 2]));
        assert_eq!(run(0, false, false), (vec![3], vec![1, 0, 1]));
        let e = Tensor::from_vec(vec![0, 2], Vec::<f32>::new()).unwrap();
        let op = ArgMax {
            axis: 0,
            keepdims: true,
            select_last_index: false,
        };
        assert!(
            op.eval(&[Some(&e)], &EvalCtx::default())
                .unwrap_err()
                .0
                .contains("size 0")
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lit, around};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    use crate::ops::common::norm_axis;
    impl Lower for super::ArgMax {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let ty = cx.view.in_ty(0)?.clone();
            if ty.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            let axis = norm_axis(self.axis, ty.rank())?;
            let (o, a, i) = around(&ty.shape, axis);
            let (o, a, i) = (lit(o), lit(a), lit(i));
            let last = self.select_last_index;
            let x = cx.input(0)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::reduce::argmax(#x, #out, #o, #a, #i, #last)))
        }
    }
}
