//! `Mul`: elementwise product with numpy broadcasting.

use super::common::{NUMERIC, Num, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Mul;

impl ParseOp for Mul {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Mul)
    }
}

impl Operator for Mul {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, None)?;
        check_dtype(out[0].dtype, NUMERIC, "A")?;
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_checked::<T, T>(a, b, |x, y| x.mul(y))?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcasts_and_wraps() {
        let a = Tensor::from_vec(vec![2, 1], vec![100i8, 2]).unwrap();
        let b = Tensor::from_vec(vec![2], vec![2i8, 3]).unwrap();
        let out = Mul
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].shape(), &[2, 2]);
        assert_eq!(out[0].view::<i8>().unwrap(), &[-56, 44, 4, 6]);
        let c = Tensor::from_vec(vec![2], vec![2i64, 3]).unwrap();
        let err = Mul
            .eval(&[Some(&a), Some(&c)], &EvalCtx::default())
            .unwrap_err();
        assert!(err.0.contains("expected a i8 tensor, found i64"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ops::{OpResult};
    impl Lower for super::Mul {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_binary(cx, quote!(Mul))
        }
    }
}
