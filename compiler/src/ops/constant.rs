//! `Constant`: a value given as an attribute. Always folded into a constant.

use super::{Attr, EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Constant {
    pub value: Tensor,
}

impl ParseOp for Constant {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        const KINDS: [&str; 6] = [
            "value",
            "value_float",
            "value_floats",
            "value_int",
            "value_ints",
            "sparse_value",
        ];
        let mut found = Vec::new();
        for k in KINDS {
            if let Some(a) = ctx.attrs.raw(k) {
                found.push((k, a.clone()));
            }
        }
        if ctx.attrs.raw("value_string").is_some() || ctx.attrs.raw("value_strings").is_some() {
            return Err(OpError::new("string constants are not supported"));
        }
        if found.len() != 1 {
            return Err(OpError::new(format!(
                "exactly one value attribute is required, found {}",
                found.len()
            )));
        }
        let (k, a) = found.remove(0);
        let value = match (k, a) {
            ("value", Attr::Tensor(t)) => t,
            ("value_float", Attr::Float(v)) => Tensor::scalar(v),
            ("value_floats", Attr::Floats(v)) => Tensor::from_vec(vec![v.len()], v)?,
            ("value_int", Attr::Int(v)) => Tensor::scalar(v),
            ("value_ints", Attr::Ints(v)) => Tensor::from_vec(vec![v.len()], v)?,
            ("sparse_value", _) => return Err(OpError::new("sparse constants are not supported")),
            (k, a) => return Err(OpError::new(format!("attribute '{k}' has the wrong type: {a:?}"))),
        };
        Ok(Constant { value })
    }
}

impl Operator for Constant {
    fn infer(&self, _inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        Ok(vec![self.value.ty()])
    }

    fn eval(&self, _inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        Ok(vec![self.value.clone()])
    }
}

/// Always folded: every input is known at compile time once shapes are static.
impl crate::codegen::Lower for Constant {}
