//! `MatMul`: TODO (being implemented).

use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct MatMul;

impl ParseOp for MatMul {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Err(OpError::new("not implemented yet"))
    }
}

impl Operator for MatMul {
    fn infer(&self, _inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        Err(OpError::new("not implemented yet"))
    }

    fn eval(&self, _inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        Err(OpError::new("not implemented yet"))
    }
}
