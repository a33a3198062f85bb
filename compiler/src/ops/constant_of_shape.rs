//! `ConstantOfShape`: a tensor of the shape given by the constant i64 input, filled with the
//! one-element `value` attribute (default: f32 0). Absurd shapes are refused before anything is
//! allocated.

use super::common::{const_ints, fact, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct ConstantOfShape {
    /// The fill value, as a one-element tensor.
    pub value: Tensor,
}

impl ParseOp for ConstantOfShape {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let value = match ctx.attrs.tensor("value")? {
            Some(v) => v,
            None => Tensor::scalar(0.0f32),
        };
        if value.numel() != 1 {
            return Err(OpError::new(format!(
                "attribute 'value' must hold one element, found {} (shape {:?})",
                value.numel(),
                value.shape()
            )));
        }
        Ok(ConstantOfShape { value })
    }
}

impl ConstantOfShape {
    fn out_type(&self, spec: &[i64]) -> OpResult<TensorType> {
        let shape = spec
            .iter()
            .map(|&d| {
                usize::try_from(d)
                    .map_err(|_| OpError::new(format!("input 'input'={spec:?} has a negative dim")))
            })
            .collect::<OpResult<Vec<usize>>>()?;
        TensorType::new(self.value.dtype(), shape)
            .map_err(|e| OpError::new(format!("input 'input': {e}")))
    }
}

impl Operator for ConstantOfShape {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let spec = const_ints(fact(inputs, 0, "input")?, "input")?;
        Ok(vec![self.out_type(&spec)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let spec = tensor(inputs, 0, "input")?
            .to_i64_vec()
            .map_err(|e| OpError::new(format!("input 'input': {e}")))?;
        let ty = self.out_type(&spec)?;
        let n = ty.numel();
        let out = for_each_dtype!(ty.dtype, T => {
            let v = *self
                .value
                .view::<T>()?
                .first()
                .ok_or_else(|| OpError::new("attribute 'value' is empty"))?;
            Tensor::from_vec(ty.shape, vec![v; n])?
        });
        Ok(vec![out])
    }
}

/// Always folded: every input is known at compile time once shapes are static.
impl crate::codegen::Lower for ConstantOfShape {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};

    #[test]
    fn default_value_and_absurd_shapes() {
        let empty = Attrs::default();
        let ctx = ParseCtx {
            attrs: &empty,
            opset: 20,
            n_inputs: 1,
            n_outputs: 1,
        };
        let op = ConstantOfShape::parse(&ctx).unwrap();
        let s = Tensor::from_vec(vec![2], vec![2i64, 3]).unwrap();
        let out = op.eval(&[Some(&s)], &EvalCtx::default()).unwrap().remove(0);
        assert_eq!(out, Tensor::from_vec(vec![2, 3], vec![0.0f32; 6]).unwrap());
        let huge = Tensor::from_vec(vec![3], vec![1i64 << 30, 1 << 30, 1 << 30]).unwrap();
        let err = op.eval(&[Some(&huge)], &EvalCtx::default()).unwrap_err();
        assert!(err.0.contains("more than"), "{err}");
        let neg = Tensor::from_vec(vec![1], vec![-1i64]).unwrap();
        assert!(
            op.eval(&[Some(&neg)], &EvalCtx::default())
                .unwrap_err()
                .0
                .contains("negative")
        );

        let two = Tensor::from_vec(vec![2], vec![1i32, 2]).unwrap();
        let attrs = Attrs::new(
            [("value".to_string(), Attr::Tensor(two))]
                .into_iter()
                .collect(),
        );
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 20,
            n_inputs: 1,
            n_outputs: 1,
        };
        assert!(
            ConstantOfShape::parse(&ctx)
                .unwrap_err()
                .0
                .contains("one element")
        );
    }
}
