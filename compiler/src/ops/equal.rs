//! `Equal`: `A == B` (IEEE: NaN equals nothing, -0 equals 0) elementwise with numpy broadcasting; a bool output.

use super::common::{ALL, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Equal;

impl ParseOp for Equal {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Equal)
    }
}

impl Operator for Equal {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, Some(DType::Bool))?;
        if let Some(a) = inputs.first().copied().flatten() {
            check_dtype(a.ty.dtype, ALL, "A")?;
        }
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_dtype!(a.dtype(), T => Ok(vec![binary_checked::<T, bool>(a, b, |x, y| x == y)?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_and_bools() {
        let a = Tensor::from_vec(vec![3], vec![f32::NAN, -0.0, 1.0]).unwrap();
        let b = Tensor::from_vec(vec![3], vec![f32::NAN, 0.0, 2.0]).unwrap();
        let out = Equal
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<bool>().unwrap(), &[false, true, false]);
        let a = Tensor::from_vec(vec![2], vec![true, false]).unwrap();
        let b = Tensor::scalar(true);
        let out = Equal
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<bool>().unwrap(), &[true, false]);
        let t = a.ty();
        let ty = Equal
            .infer(&[
                Some(Fact {
                    ty: &t,
                    value: None,
                }),
                Some(Fact {
                    ty: &t,
                    value: None,
                }),
            ])
            .unwrap();
        assert_eq!(ty[0], TensorType::new(DType::Bool, vec![2]).unwrap());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lower_compare};
    use crate::ops::{OpResult};
    impl Lower for super::Equal {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_compare(cx, quote!(Equal))
        }
    }
}
