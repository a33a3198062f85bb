//! `ReduceMean`: TODO (being implemented).

use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct ReduceMean;

impl ParseOp for ReduceMean {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Err(OpError::new("not implemented yet"))
    }
}

impl Operator for ReduceMean {
    fn infer(&self, _inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        Err(OpError::new("not implemented yet"))
    }

    fn eval(&self, _inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        Err(OpError::new("not implemented yet"))
    }
}
