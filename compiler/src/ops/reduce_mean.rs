//! `ReduceMean`: the mean over `axes` (attribute before opset 18, optional constant input from
//! 18), with `keepdims` and `noop_with_empty_axes`; shares the reduction of `ReduceSum`.

use super::reduce_sum::Reduce;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct ReduceMean(pub Reduce);

impl ParseOp for ReduceMean {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(ReduceMean(Reduce::parse(ctx, 18)?))
    }
}

impl Operator for ReduceMean {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        self.0.infer(inputs)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        self.0.eval(inputs, ctx, true)
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let n = |t: Option<&TensorType>| t.map_or(0, super::common::numel_u64);
        n(inputs.first().copied().flatten()) + n(outputs.first())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};

    #[test]
    fn axes_attribute_until_17_and_integer_means() {
        let attrs = Attrs::new(
            [("axes".to_string(), Attr::Ints(vec![1]))]
                .into_iter()
                .collect(),
        );
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 17,
            n_inputs: 1,
            n_outputs: 1,
        };
        let op = ReduceMean::parse(&ctx).unwrap();
        let x = Tensor::from_vec(vec![2, 2], vec![1i32, 2, -3, -6]).unwrap();
        let out = op.eval(&[Some(&x)], &EvalCtx::default()).unwrap().remove(0);
        assert_eq!(out.shape(), &[2, 1]);
        assert_eq!(out.view::<i32>().unwrap(), &[1, -4]);
        let f = Tensor::from_vec(vec![2, 2], vec![1.0f64, 2.0, 3.0, 5.0]).unwrap();
        let out = op.eval(&[Some(&f)], &EvalCtx::default()).unwrap().remove(0);
        assert_eq!(out.view::<f64>().unwrap(), &[1.5, 4.0]);
        // From 18 the attribute is not read (the importer rejects it) and axes is input 1.
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 18,
            n_inputs: 2,
            n_outputs: 1,
        };
        assert_eq!(ReduceMean::parse(&ctx).unwrap().0.axes_attr, None);
    }
}

/// Lowering: see `reduce_sum.rs`.
mod lower {
    use proc_macro2::TokenStream;

    use crate::codegen::lower::{Lower, LowerCx, ident};
    use crate::ops::OpResult;
    use crate::ops::reduce_sum::lower::lower_reduce;

    impl Lower for super::ReduceMean {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_reduce(&self.0, cx, ident("reduce_mean"))
        }
    }
}
