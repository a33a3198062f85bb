//! `Identity`: the input unchanged (the passes reroute its readers to the input).

use super::common::{ALL, infer_unary, tensor};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Identity;

impl ParseOp for Identity {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Identity)
    }
}

impl Operator for Identity {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, ALL)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        Ok(vec![tensor(inputs, 0, "input")?.clone()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_any_type() {
        let x = Tensor::from_vec(vec![2], vec![true, false]).unwrap();
        let out = Identity.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0], x);
        assert!(Identity.eval(&[], &EvalCtx::default()).is_err());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lower_alias};
    use crate::ops::{OpResult};
    impl Lower for super::Identity {
        fn rule(&self, _n: &NodeView) -> Rule {
            Rule::Alias
        }
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_alias(cx)
        }
    }
}
