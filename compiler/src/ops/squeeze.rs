//! `Squeeze`: removes size-1 dims: those at `axes` (each must be 1), or every 1-dim when no axes
//! are given. `axes` is an attribute before opset 13 and an optional constant input from 13.

use super::common::{const_ints, fact, opt_fact, opt_tensor, tensor};
use super::index::norm_axes;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{ShapeDisplay, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Squeeze {
    /// Opset < 13: the `axes` attribute. From 13 the axes are input 1.
    pub axes_attr: Option<Vec<i64>>,
}

impl ParseOp for Squeeze {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let axes_attr = if ctx.opset < 13 {
            ctx.attrs.ints("axes")?
        } else {
            None
        };
        Ok(Squeeze { axes_attr })
    }
}

/// The output shape of squeezing `shape` (all 1-dims when `axes` is `None`).
pub(crate) fn squeezed(shape: &[usize], axes: Option<&[i64]>) -> OpResult<Vec<usize>> {
    let Some(axes) = axes else {
        return Ok(shape.iter().copied().filter(|&d| d != 1).collect());
    };
    let axes = norm_axes(axes, shape.len(), "'axes'")?;
    for &a in &axes {
        if shape[a] != 1 {
            return Err(OpError::new(format!(
                "cannot squeeze axis {a} of shape {}: its size is {}, not 1",
                ShapeDisplay(shape),
                shape[a]
            )));
        }
    }
    Ok(shape
        .iter()
        .enumerate()
        .filter(|(a, _)| !axes.contains(a))
        .map(|(_, &d)| d)
        .collect())
}

impl Operator for Squeeze {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        let given = match (&self.axes_attr, opt_fact(inputs, 1)) {
            (None, Some(f)) => Some(const_ints(f, "axes")?),
            (a, _) => a.clone(),
        };
        let shape = squeezed(&x.ty.shape, given.as_deref())?;
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let given = match (&self.axes_attr, opt_tensor(inputs, 1)) {
            (None, Some(t)) => Some(
                t.to_i64_vec()
                    .map_err(|e| OpError::new(format!("input 'axes': {e}")))?,
            ),
            (a, _) => a.clone(),
        };
        let shape = squeezed(x.shape(), given.as_deref())?;
        Ok(vec![x.clone().reshaped(shape)?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_ones_or_given_axes() {
        assert_eq!(squeezed(&[1, 3, 1, 4], None).unwrap(), vec![3, 4]);
        assert_eq!(squeezed(&[1, 3, 1, 4], Some(&[-2])).unwrap(), vec![1, 3, 4]);
        assert_eq!(squeezed(&[1], Some(&[0])).unwrap(), Vec::<usize>::new());
        let err = squeezed(&[1, 3], Some(&[1])).unwrap_err();
        assert_eq!(
            err.0,
            "cannot squeeze axis 1 of shape [1,3]: its size is 3, not 1"
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lower_alias};
    use crate::ops::{OpResult};
    impl Lower for super::Squeeze {
        fn rule(&self, _n: &NodeView) -> Rule {
            Rule::Alias
        }
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_alias(cx)
        }
    }
}
