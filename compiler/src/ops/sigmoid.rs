//! `Sigmoid`: `1 / (1 + e^-x)`, in the form that does not overflow for large \|x\| elementwise (f32 computed in f32, f64 in f64).

use super::common::{FLOATS, infer_unary, numel_u64, tensor, unary_float};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Sigmoid;

impl ParseOp for Sigmoid {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Sigmoid)
    }
}

impl Operator for Sigmoid {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, FLOATS)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        Ok(vec![unary_float(x, sigmoid_f32, sigmoid_f64)?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

macro_rules! sigmoid_fn {
    ($name:ident, $t:ty) => {
        fn $name(x: $t) -> $t {
            if x >= 0.0 {
                1.0 / (1.0 + (-x).exp())
            } else {
                let e = x.exp();
                e / (1.0 + e)
            }
        }
    };
}

sigmoid_fn!(sigmoid_f32, f32);
sigmoid_fn!(sigmoid_f64, f64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saturates_without_nan() {
        let x = Tensor::from_vec(vec![4], vec![-1000.0f32, 0.0, 1000.0, f32::NAN]).unwrap();
        let out = Sigmoid.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        let v = out[0].view::<f32>().unwrap();
        assert_eq!(&v[..3], &[0.0, 0.5, 1.0]);
        assert!(v[3].is_nan());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
    use crate::ops::{OpResult};
    impl Lower for super::Sigmoid {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_unary(cx, quote!(Sigmoid))
        }
    }
}
