//! `Neg`: `-x` elementwise (integers wrap: `-MIN = MIN`).

use super::common::{Num, infer_unary, numel_u64, tensor};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{DType, Tensor, TensorType};

/// The signed types of the spec (no unsigned ones).
const SIGNED: &[DType] = &[DType::F32, DType::F64, DType::I8, DType::I32, DType::I64];

#[derive(Clone, Debug, PartialEq)]
pub struct Neg;

impl ParseOp for Neg {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Neg)
    }
}

impl Operator for Neg {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, SIGNED)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        super::common::check_dtype(x.dtype(), SIGNED, "X")?;
        for_each_num!(x.dtype(), "X", T => {
            let v: Vec<T> = x.view::<T>()?.iter().map(|&v| v.neg()).collect();
            Ok(vec![Tensor::from_vec(x.shape().to_vec(), v)?])
        })
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_and_rejects_unsigned() {
        let x = Tensor::from_vec(vec![2], vec![i8::MIN, 5]).unwrap();
        let out = Neg.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].view::<i8>().unwrap(), &[i8::MIN, -5]);
        let x = Tensor::scalar(1u8);
        let err = Neg.eval(&[Some(&x)], &EvalCtx::default()).unwrap_err();
        assert_eq!(
            err.0,
            "input 'X' has type u8; supported: f32, f64, i8, i32, i64"
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
    use crate::ops::{OpResult};
    impl Lower for super::Neg {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_unary(cx, quote!(Neg))
        }
    }
}
