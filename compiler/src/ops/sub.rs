//! `Sub`: elementwise difference `A - B` with numpy broadcasting.

use super::common::{NUMERIC, Num, check_dtype, infer_binary, numel_u64, tensor};
use super::where_op::binary_checked;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Sub;

impl ParseOp for Sub {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Sub)
    }
}

impl Operator for Sub {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let out = infer_binary(inputs, None)?;
        check_dtype(out[0].dtype, NUMERIC, "A")?;
        Ok(out)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        for_each_num!(a.dtype(), "A", T => Ok(vec![binary_checked::<T, T>(a, b, |x, y| x.sub(y))?]))
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ir::DType;

    #[test]
    fn wraps_and_checks_types() {
        let a = Tensor::from_vec(vec![2], vec![0u8, 5]).unwrap();
        let b = Tensor::scalar(1u8);
        let out = Sub
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<u8>().unwrap(), &[255, 4]);
        let t = TensorType::new(DType::Bool, vec![2]).unwrap();
        let f = Some(Fact {
            ty: &t,
            value: None,
        });
        let err = Sub.infer(&[f, f]).unwrap_err();
        assert!(err.0.starts_with("input 'A' has type bool"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_binary};
    use crate::ops::{OpResult};
    impl Lower for super::Sub {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_binary(cx, quote!(Sub))
        }
    }
}
