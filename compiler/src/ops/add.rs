//! `Add`: elementwise sum with numpy broadcasting.

use super::common::{Num, binary_map, infer_binary, numel_u64, tensor};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Add;

impl ParseOp for Add {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Add)
    }
}

impl Operator for Add {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_binary(inputs, None)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_map::<T, T>(a, b, |x, y| x.add(y))?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        numel_u64(&outputs[0])
    }
}

impl Lower for Add {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<proc_macro2::TokenStream> {
        lower_binary(cx, quote::quote!(Add))
    }
}
