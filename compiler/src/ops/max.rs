//! `Max`: elementwise maximum of one or more inputs with numpy broadcasting (from opset 8;
//! opset 7 requires equal shapes). A NaN operand gives NaN, as `numpy.maximum`.
//!
//! Also holds what `Min` shares with it.

use super::common::{NUMERIC, check_dtype, numel_u64};
use super::where_op::{broadcast_checked, nary_map};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Elem, ShapeDisplay, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Max {
    /// Opset >= 8: multidirectional broadcasting (before: equal shapes).
    pub broadcast: bool,
}

impl ParseOp for Max {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Max {
            broadcast: ctx.opset >= 8,
        })
    }
}

/// Every input of a variadic op, all present.
fn all_present<T: Copy>(inputs: &[Option<T>]) -> OpResult<Vec<T>> {
    if inputs.is_empty() {
        op_bail!("at least one input is required");
    }
    inputs
        .iter()
        .enumerate()
        .map(|(i, x)| x.ok_or_else(|| OpError::new(format!("input {i} is missing"))))
        .collect()
}

/// Output type of `Max` / `Min`: one numeric dtype, shapes broadcast (or equal).
pub(crate) fn infer_variadic(
    inputs: &[Option<Fact>],
    broadcast: bool,
) -> OpResult<Vec<TensorType>> {
    let facts = all_present(inputs)?;
    let first = facts[0].ty;
    check_dtype(first.dtype, NUMERIC, "data_0")?;
    for (i, f) in facts.iter().enumerate().skip(1) {
        if f.ty.dtype != first.dtype {
            op_bail!("input {i} has type {}, input 0 has {}", f.ty, first);
        }
        if !broadcast && f.ty.shape != first.shape {
            op_bail!(
                "input {i} has shape {}, input 0 has {} (broadcasting needs opset 8)",
                ShapeDisplay(&f.ty.shape),
                ShapeDisplay(&first.shape)
            );
        }
    }
    let shapes: Vec<&[usize]> = facts.iter().map(|f| f.ty.shape.as_slice()).collect();
    Ok(vec![TensorType::new(
        first.dtype,
        broadcast_checked(&shapes)?,
    )?])
}

/// Evaluates `Max` (`max = true`) or `Min`.
pub(crate) fn eval_variadic(
    inputs: &[Option<&Tensor>],
    broadcast: bool,
    max: bool,
) -> OpResult<Vec<Tensor>> {
    let ts = all_present(inputs)?;
    if !broadcast && ts.iter().any(|t| t.shape() != ts[0].shape()) {
        op_bail!("the inputs' shapes differ (broadcasting needs opset 8)");
    }
    for_each_num!(ts[0].dtype(), "data_0", T => Ok(vec![nary_map::<T>(&ts, |a, b| pick(a, b, max))?]))
}

/// The larger (`max`) or smaller of two values; NaN if either is NaN.
fn pick<T: Elem>(a: T, b: T, max: bool) -> T {
    #[allow(clippy::eq_op)]
    let (a_nan, b_nan) = (a != a, b != b);
    if a_nan {
        a
    } else if b_nan || (max && b > a) || (!max && b < a) {
        b
    } else {
        a
    }
}

/// `(n - 1)` comparisons per output element.
pub(crate) fn flops_variadic(inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
    let n = inputs.len().saturating_sub(1) as u64;
    outputs
        .first()
        .map_or(0, |t| numel_u64(t).saturating_mul(n))
}

impl Operator for Max {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_variadic(inputs, self.broadcast)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        eval_variadic(inputs, self.broadcast, true)
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        flops_variadic(inputs, outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_propagates_and_broadcasts() {
        let a = Tensor::from_vec(vec![3], vec![1.0f32, f32::NAN, 3.0]).unwrap();
        let b = Tensor::from_vec(vec![2, 1], vec![f32::NAN, 2.0]).unwrap();
        let out = Max { broadcast: true }
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].shape(), &[2, 3]);
        let v = out[0].view::<f32>().unwrap();
        assert!(v[..3].iter().all(|x| x.is_nan()) && v[4].is_nan());
        assert_eq!((v[3], v[5]), (2.0, 3.0));
        let out = eval_variadic(&[Some(&a), Some(&b)], true, false).unwrap();
        let v = out[0].view::<f32>().unwrap();
        assert_eq!((v[3], v[5]), (1.0, 2.0));
        assert!(v[4].is_nan());
    }

    #[test]
    fn errors() {
        let a = TensorType::new(crate::ir::DType::I32, vec![3]).unwrap();
        let b = TensorType::new(crate::ir::DType::I32, vec![1]).unwrap();
        let f = |t| Some(Fact { ty: t, value: None });
        let err = Max { broadcast: false }.infer(&[f(&a), f(&b)]).unwrap_err();
        assert_eq!(
            err.0,
            "input 1 has shape [1], input 0 has [3] (broadcasting needs opset 8)"
        );
        assert!(Max { broadcast: true }.infer(&[f(&a), f(&b)]).is_ok());
        assert_eq!(
            Max { broadcast: true }.infer(&[]).unwrap_err().0,
            "at least one input is required"
        );
        assert_eq!(
            Max { broadcast: true }.infer(&[f(&a), None]).unwrap_err().0,
            "input 1 is missing"
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ops::{OpError, OpResult};
    impl Lower for super::Max {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if cx.view.inputs.len() != 2 {
                return Err(OpError::new("only the two-operand form is lowered"));
            }
            lower_binary(cx, quote!(Max))
        }
    }
}
