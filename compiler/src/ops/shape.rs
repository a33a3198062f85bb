//! `Shape`: the input's dimensions as an i64 vector (opset 15 adds `start`/`end`). Always
//! known at compile time, since every shape is static: this is what folds the legacy exporter's
//! shape subgraphs away.

use super::common::{fact, tensor};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Shape {
    pub start: i64,
    pub end: Option<i64>,
}

impl ParseOp for Shape {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Shape {
            start: ctx.attrs.int_or("start", 0)?,
            end: ctx.attrs.int("end")?,
        })
    }
}

impl Shape {
    /// The selected dims, with ONNX's clamping of `start` and `end`.
    fn dims(&self, shape: &[usize]) -> Vec<i64> {
        let r = shape.len() as i64;
        let clamp = |v: i64| if v < 0 { (v + r).max(0) } else { v.min(r) };
        let s = clamp(self.start);
        let e = clamp(self.end.unwrap_or(r));
        if s >= e {
            return vec![];
        }
        shape[s as usize..e as usize].iter().map(|&d| d as i64).collect()
    }
}

impl Operator for Shape {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        Ok(vec![TensorType::new(DType::I64, vec![self.dims(&x.ty.shape).len()])?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let d = self.dims(x.shape());
        Ok(vec![Tensor::from_vec(vec![d.len()], d)?])
    }

    fn fold(&self, inputs: &[Option<Fact>]) -> Option<OpResult<Vec<Tensor>>> {
        let x = fact(inputs, 0, "data").ok()?;
        let d = self.dims(&x.ty.shape);
        Some(Tensor::from_vec(vec![d.len()], d).map(|t| vec![t]).map_err(Into::into))
    }
}

/// Always folded: every input is known at compile time once shapes are static.
impl crate::codegen::Lower for Shape {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_and_end_clamp() {
        let s = Shape { start: -2, end: None };
        assert_eq!(s.dims(&[1, 37, 64]), vec![37, 64]);
        let s = Shape { start: 1, end: Some(-1) };
        assert_eq!(s.dims(&[1, 37, 64]), vec![37]);
        let s = Shape { start: 5, end: Some(9) };
        assert_eq!(s.dims(&[1, 2]), Vec::<i64>::new());
    }
}
