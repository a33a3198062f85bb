//! `Cos`: cosine elementwise (f32 computed in f32, f64 in f64).

use super::common::{FLOATS, infer_unary, numel_u64, tensor, unary_float};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Cos;

impl ParseOp for Cos {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Cos)
    }
}

impl Operator for Cos {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, FLOATS)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        Ok(vec![unary_float(x, f32::cos, f64::cos)?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
    use crate::ops::{OpResult};
    impl Lower for super::Cos {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_unary(cx, quote!(Cos))
        }
    }
}
