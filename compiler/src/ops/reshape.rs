//! `Reshape`: same data, new static shape. `0` copies the input dim (unless `allowzero`), `-1`
//! is inferred. The target shape must be constant once input shapes are fixed.

use super::common::{const_ints, fact, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{ShapeDisplay, Tensor, TensorType, numel};

#[derive(Clone, Debug, PartialEq)]
pub struct Reshape {
    pub allowzero: bool,
}

impl ParseOp for Reshape {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Reshape {
            allowzero: ctx.attrs.int_or("allowzero", 0)? != 0,
        })
    }
}

impl Reshape {
    fn target(&self, input: &[usize], spec: &[i64]) -> OpResult<Vec<usize>> {
        let n = numel(input)?;
        let mut out = Vec::with_capacity(spec.len());
        let mut infer_at = None;
        for (i, &d) in spec.iter().enumerate() {
            match d {
                -1 if infer_at.is_none() => {
                    infer_at = Some(i);
                    out.push(1);
                }
                -1 => return Err(OpError::new("shape has more than one -1")),
                0 if !self.allowzero => {
                    let v = input.get(i).copied().ok_or_else(|| {
                        OpError::new(format!(
                            "shape entry {i} is 0 but the input has rank {}",
                            input.len()
                        ))
                    })?;
                    out.push(v);
                }
                d if d < 0 => return Err(OpError::new(format!("shape entry {i} is {d}"))),
                d => out.push(d as usize),
            }
        }
        let known = numel(&out)?;
        if let Some(i) = infer_at {
            if known == 0 || n % known != 0 {
                return Err(OpError::new(format!(
                    "cannot reshape {} into {spec:?}",
                    ShapeDisplay(input)
                )));
            }
            out[i] = n / known;
        } else if known != n {
            return Err(OpError::new(format!(
                "cannot reshape {} ({n} elements) into {}",
                ShapeDisplay(input),
                ShapeDisplay(&out)
            )));
        }
        Ok(out)
    }
}

impl Operator for Reshape {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        let spec = const_ints(fact(inputs, 1, "shape")?, "shape")?;
        Ok(vec![TensorType::new(x.ty.dtype, self.target(&x.ty.shape, &spec)?)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let spec = tensor(inputs, 1, "shape")?.to_i64_vec()?;
        let shape = self.target(x.shape(), &spec)?;
        Ok(vec![x.clone().reshaped(shape)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_and_minus_one() {
        let r = Reshape { allowzero: false };
        assert_eq!(r.target(&[2, 3, 4], &[0, -1]).unwrap(), vec![2, 12]);
        assert!(r.target(&[2, 3], &[-1, -1]).is_err());
        assert!(r.target(&[2, 3], &[4, 2]).is_err());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lower_alias};
    use crate::ops::{OpResult};
    impl Lower for super::Reshape {
        fn rule(&self, _n: &NodeView) -> Rule {
            Rule::Alias
        }
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_alias(cx)
        }
    }
}
