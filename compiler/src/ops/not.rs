//! `Not`: logical negation of a bool tensor.

use super::common::{infer_unary, numel_u64, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Not;

impl ParseOp for Not {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Not)
    }
}

impl Operator for Not {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, &[DType::Bool])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let v = x
            .view::<bool>()
            .map_err(|e| OpError::new(format!("input 'X': {e}")))?;
        let out: Vec<bool> = v.iter().map(|&b| !b).collect();
        Ok(vec![Tensor::from_vec(x.shape().to_vec(), out)?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_non_bool() {
        let t = TensorType::new(DType::I32, vec![2]).unwrap();
        let err = Not
            .infer(&[Some(Fact {
                ty: &t,
                value: None,
            })])
            .unwrap_err();
        assert_eq!(err.0, "input 'X' has type i32; supported: bool");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx};
    use crate::ops::{OpResult};
    impl Lower for super::Not {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.input(0)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::elementwise::not(#x, #o)))
        }
    }
}
