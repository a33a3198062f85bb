//! `Min`: elementwise minimum of one or more inputs with numpy broadcasting (from opset 8;
//! opset 7 requires equal shapes). A NaN operand gives NaN, as `numpy.minimum`. The shared
//! code lives in `max.rs`.

use super::max::{eval_variadic, flops_variadic, infer_variadic};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Min {
    /// Opset >= 8: multidirectional broadcasting (before: equal shapes).
    pub broadcast: bool,
}

impl ParseOp for Min {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Min {
            broadcast: ctx.opset >= 8,
        })
    }
}

impl Operator for Min {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_variadic(inputs, self.broadcast)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        eval_variadic(inputs, self.broadcast, false)
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        flops_variadic(inputs, outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_inputs() {
        let a = Tensor::from_vec(vec![3], vec![3u8, 2, 1]).unwrap();
        let b = Tensor::from_vec(vec![3], vec![1u8, 4, 4]).unwrap();
        let c = Tensor::scalar(2u8);
        let out = Min { broadcast: true }
            .eval(&[Some(&a), Some(&b), Some(&c)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<u8>().unwrap(), &[1, 2, 1]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ops::{OpError, OpResult};
    impl Lower for super::Min {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if cx.view.inputs.len() != 2 {
                return Err(OpError::new("only the two-operand form is lowered"));
            }
            lower_binary(cx, quote!(Min))
        }
    }
}
