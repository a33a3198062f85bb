//! `Div`: elementwise quotient (integers truncate toward zero; integer division by zero gives 0) with numpy broadcasting.

use super::common::{NUMERIC, Num, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Div;

impl ParseOp for Div {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Div)
    }
}

impl Operator for Div {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, None)?;
        check_dtype(out[0].dtype, NUMERIC, "A")?;
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_checked::<T, T>(a, b, |x, y| x.div(y))?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_division() {
        let a = Tensor::from_vec(vec![4], vec![-7i32, 7, i32::MIN, 3]).unwrap();
        let b = Tensor::from_vec(vec![4], vec![2i32, -2, -1, 0]).unwrap();
        let out = Div
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<i32>().unwrap(), &[-3, -3, i32::MIN, 0]);
        let a = Tensor::from_vec(vec![2], vec![1.0f32, -1.0]).unwrap();
        let b = Tensor::scalar(0.0f32);
        let out = Div
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(
            out[0].view::<f32>().unwrap(),
            &[f32::INFINITY, f32::NEG_INFINITY]
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ops::{OpResult};
    impl Lower for super::Div {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_binary(cx, quote!(Div))
        }
    }
}
