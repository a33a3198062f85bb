//! `Relu`: `max(x, 0)`.

use super::common::{FLOATS, infer_unary, numel_u64, tensor, unary_float};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Relu;

impl ParseOp for Relu {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Relu)
    }
}

impl Operator for Relu {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, FLOATS)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        Ok(vec![unary_float(x, |v| v.max(0.0), |v| v.max(0.0))?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        numel_u64(&outputs[0])
    }
}

impl Lower for Relu {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<proc_macro2::TokenStream> {
        lower_unary(cx, quote::quote!(Relu))
    }
}
