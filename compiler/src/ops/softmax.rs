//! `Softmax`: `exp(x - max) / sum(exp(x - max))`. From opset 13 it normalises along `axis`
//! (default -1); before, the input is coerced to 2-D at `axis` (default 1) and each row of the
//! flattened trailing part is normalised.

use super::common::{FLOATS, check_dtype, fact, norm_axis, tensor};
use super::matmul::{Float, sum};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Softmax {
    pub axis: i64,
    /// Opset < 13: normalise over all dimensions from `axis` on.
    pub flatten: bool,
}

impl ParseOp for Softmax {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let flatten = ctx.opset < 13;
        let default = if flatten { 1 } else { -1 };
        Ok(Softmax {
            axis: ctx.attrs.int_or("axis", default)?,
            flatten,
        })
    }
}

/// The maximum, propagating NaN like numpy.
pub(crate) fn nan_max<T: Float>(values: impl Iterator<Item = T>) -> T {
    let mut m = T::NEG_INF;
    for v in values {
        if m.is_nan() {
            break;
        }
        if v.is_nan() || v > m {
            m = v;
        }
    }
    m
}

impl Softmax {
    /// `(outer, n, inner)`: `outer * inner` lanes of `n` elements with stride `inner`.
    fn lanes(&self, shape: &[usize]) -> OpResult<(usize, usize, usize)> {
        if shape.is_empty() {
            return Err(OpError::new("input 'input' must have rank >= 1"));
        }
        let axis = norm_axis(self.axis, shape.len())?;
        let outer: usize = shape[..axis].iter().product();
        if self.flatten {
            Ok((outer, shape[axis..].iter().product(), 1))
        } else {
            Ok((outer, shape[axis], shape[axis + 1..].iter().product()))
        }
    }

    fn compute<T: Float>(&self, x: &Tensor, wide: bool) -> OpResult<Tensor> {
        let (outer, n, inner) = self.lanes(x.shape())?;
        let v = x.view::<T>()?;
        if v.len() != outer * n * inner {
            return Err(OpError::new("input data does not match its shape"));
        }
        let mut out = vec![T::ZERO; v.len()];
        for o in 0..outer {
            for i in 0..inner {
                let at = |j: usize| o * n * inner + j * inner + i;
                let m = nan_max((0..n).map(|j| v[at(j)]));
                for j in 0..n {
                    out[at(j)] = (v[at(j)] - m).exp();
                }
                let s = sum(n, wide, |j| out[at(j)]);
                for j in 0..n {
                    out[at(j)] = out[at(j)] / s;
                }
            }
        }
        Ok(Tensor::from_vec(x.shape().to_vec(), out)?)
    }
}

impl Operator for Softmax {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "input")?;
        check_dtype(x.ty.dtype, FLOATS, "input")?;
        self.lanes(&x.ty.shape)?;
        Ok(vec![x.ty.clone()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "input")?;
        let y = match x.dtype() {
            DType::F32 => self.compute::<f32>(x, ctx.accumulate_f64)?,
            DType::F64 => self.compute::<f64>(x, ctx.accumulate_f64)?,
            other => {
                return Err(OpError::new(format!(
                    "input 'input' has type {other}; supported: f32, f64"
                )));
            }
        };
        Ok(vec![y])
    }

    /// Subtract, exp, add and divide per element.
    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, |y| 4 * y.numel() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Attrs;
    use std::collections::BTreeMap;

    fn run(opset: i64, x: &Tensor) -> Vec<f32> {
        let attrs = Attrs::new(BTreeMap::new());
        let ctx = ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 1,
            n_outputs: 1,
        };
        let op = Softmax::parse(&ctx).unwrap();
        let y = op.eval(&[Some(x)], &EvalCtx::default()).unwrap();
        y[0].view::<f32>().unwrap().to_vec()
    }

    #[test]
    fn opset_decides_the_normalised_dims() {
        let x = Tensor::from_vec(vec![1, 2, 2], vec![0.0f32, 0.0, 0.0, 0.0]).unwrap();
        // Opset 11: axis 1, the trailing 2x2 block is one row.
        assert_eq!(run(11, &x), vec![0.25; 4]);
        // Opset 13: axis -1.
        assert_eq!(run(13, &x), vec![0.5; 4]);
        let big = Tensor::from_vec(vec![2], vec![1000.0f32, 1000.0]).unwrap();
        assert_eq!(run(13, &big), vec![0.5, 0.5]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lit, around};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    use crate::ops::common::norm_axis;
    impl Lower for super::Softmax {
        fn rule(&self, _n: &NodeView) -> Rule {
            Rule::InPlace(0)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let ty = cx.view.in_ty(0)?.clone();
            if ty.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            let axis = norm_axis(self.axis, ty.rank())?;
            let (o, a, i) = if self.flatten {
                let outer: usize = ty.shape[..axis].iter().product();
                (outer, ty.numel() / outer.max(1), 1)
            } else {
                around(&ty.shape, axis)
            };
            let (o, a, i) = (lit(o), lit(a), lit(i));
            if cx.inplace() == Some(0) {
                let out = cx.output(0)?;
                Ok(quote!(rt::norm::softmax_inplace(#out, #o, #a, #i)))
            } else {
                let x = cx.input(0)?;
                let out = cx.output(0)?;
                Ok(quote!(rt::norm::softmax(#x, #out, #o, #a, #i)))
            }
        }
    }
}
