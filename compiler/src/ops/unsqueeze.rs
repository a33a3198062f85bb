//! `Unsqueeze`: inserts size-1 dims at `axes` (positions in the output, in `[-r, r)` with `r`
//! the output rank). `axes` is an attribute before opset 13 and a constant input from 13.

use super::common::{const_ints, fact, opt_fact, opt_tensor, tensor};
use super::index::norm_axes;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Unsqueeze {
    /// The `axes` attribute (opset < 13); `None` means input 1.
    pub axes: Option<Vec<i64>>,
}

impl ParseOp for Unsqueeze {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let axes = if ctx.opset < 13 {
            Some(ctx.attrs.required("axes", |a, n| a.ints(n))?)
        } else {
            None
        };
        Ok(Unsqueeze { axes })
    }
}

/// The output shape of unsqueezing `shape` at `axes`.
pub(crate) fn unsqueezed(shape: &[usize], axes: &[i64]) -> OpResult<Vec<usize>> {
    let rank = shape
        .len()
        .checked_add(axes.len())
        .ok_or_else(|| OpError::new("too many axes"))?;
    let axes = norm_axes(axes, rank, "'axes'")?;
    let mut src = shape.iter();
    let mut out = Vec::with_capacity(rank);
    for a in 0..rank {
        if axes.contains(&a) {
            out.push(1);
        } else {
            out.push(
                *src.next()
                    .ok_or_else(|| OpError::new("internal: rank mismatch"))?,
            );
        }
    }
    Ok(out)
}

impl Unsqueeze {
    fn axes_or<'a>(&'a self, input: Option<&'a [i64]>) -> OpResult<&'a [i64]> {
        match (&self.axes, input) {
            (Some(a), _) => Ok(a),
            (None, Some(a)) => Ok(a),
            (None, None) => Err(OpError::new("missing required input 1 ('axes')")),
        }
    }
}

impl Operator for Unsqueeze {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        let given = match (&self.axes, opt_fact(inputs, 1)) {
            (None, Some(f)) => Some(const_ints(f, "axes")?),
            _ => None,
        };
        let shape = unsqueezed(&x.ty.shape, self.axes_or(given.as_deref())?)?;
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let given = match (&self.axes, opt_tensor(inputs, 1)) {
            (None, Some(t)) => Some(
                t.to_i64_vec()
                    .map_err(|e| OpError::new(format!("input 'axes': {e}")))?,
            ),
            _ => None,
        };
        let shape = unsqueezed(x.shape(), self.axes_or(given.as_deref())?)?;
        Ok(vec![x.clone().reshaped(shape)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};

    #[test]
    fn axes_are_output_positions() {
        assert_eq!(unsqueezed(&[3, 4], &[0, -1]).unwrap(), vec![1, 3, 4, 1]);
        assert_eq!(unsqueezed(&[3, 4], &[3, 1]).unwrap(), vec![3, 1, 4, 1]);
        assert!(
            unsqueezed(&[3], &[0, 0])
                .unwrap_err()
                .0
                .contains("more than once")
        );
        assert!(
            unsqueezed(&[3], &[2])
                .unwrap_err()
                .0
                .contains("out of range")
        );
    }

    #[test]
    fn attribute_before_13() {
        let attrs = Attrs::new(
            [("axes".to_string(), Attr::Ints(vec![0]))]
                .into_iter()
                .collect(),
        );
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 11,
            n_inputs: 1,
            n_outputs: 1,
        };
        assert_eq!(Unsqueeze::parse(&ctx).unwrap().axes, Some(vec![0]));
        let empty = Attrs::default();
        let ctx = ParseCtx {
            attrs: &empty,
            opset: 11,
            n_inputs: 1,
            n_outputs: 1,
        };
        assert!(
            Unsqueeze::parse(&ctx)
                .unwrap_err()
                .0
                .contains("missing attribute 'axes'")
        );
        let ctx = ParseCtx {
            attrs: &empty,
            opset: 13,
            n_inputs: 2,
            n_outputs: 1,
        };
        let u = Unsqueeze::parse(&ctx).unwrap();
        let x = Tensor::from_vec(vec![2], vec![true, false]).unwrap();
        let err = u.eval(&[Some(&x)], &EvalCtx::default()).unwrap_err();
        assert!(err.0.contains("'axes'"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lower_alias};
    use crate::ops::{OpResult};
    impl Lower for super::Unsqueeze {
        fn rule(&self, _n: &NodeView) -> Rule {
            Rule::Alias
        }
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_alias(cx)
        }
    }
}
