//! `Less`: `A < B` (false when either is NaN) elementwise with numpy broadcasting; a bool output.

use super::common::{NUMERIC, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Less;

impl ParseOp for Less {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Less)
    }
}

impl Operator for Less {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, Some(DType::Bool))?;
        if let Some(a) = inputs.first().copied().flatten() {
            check_dtype(a.ty.dtype, NUMERIC, "A")?;
        }
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_checked::<T, bool>(a, b, |x, y| x < y)?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compares_and_rejects_bool() {
        let a = Tensor::from_vec(vec![3], vec![f32::NAN, 1.0, 1.0]).unwrap();
        let b = Tensor::from_vec(vec![3], vec![1.0, f32::NAN, 2.0]).unwrap();
        let out = Less
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<bool>().unwrap(), &[false, false, true]);
        let t = TensorType::new(DType::Bool, vec![2]).unwrap();
        let f = Some(Fact {
            ty: &t,
            value: None,
        });
        let err = Less.infer(&[f, f]).unwrap_err();
        assert!(err.0.starts_with("input 'A' has type bool"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lower_compare};
    use crate::ops::{OpResult};
    impl Lower for super::Less {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_compare(cx, quote!(Less))
        }
    }
}
