//! `Erf`: the error function (`libm`'s `erff` / `erf`) elementwise (f32 computed in f32, f64 in f64).

use super::common::{FLOATS, infer_unary, numel_u64, tensor, unary_float};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Erf;

impl ParseOp for Erf {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 9 {
            op_bail!(
                "Erf does not exist before opset 9 (model has opset {})",
                ctx.opset
            );
        }
        Ok(Erf)
    }
}

impl Operator for Erf {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, FLOATS)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        Ok(vec![unary_float(x, libm::erff, libm::erf)?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_and_types() {
        let x = Tensor::from_vec(vec![3], vec![0.0f64, 0.5, -3.0]).unwrap();
        let out = Erf.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        let v = out[0].view::<f64>().unwrap();
        // math.erf(0.5), math.erf(-3.0)
        assert_eq!(v[0], 0.0);
        assert!((v[1] - 0.520_499_877_813_046_5).abs() < 1e-15);
        assert!((v[2] - -0.999_977_909_503_001_4).abs() < 1e-15);
        let t = TensorType::new(crate::ir::DType::I32, vec![2]).unwrap();
        let err = Erf
            .infer(&[Some(Fact {
                ty: &t,
                value: None,
            })])
            .unwrap_err();
        assert_eq!(err.0, "input 'X' has type i32; supported: f32, f64");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
    use crate::ops::{OpResult};
    impl Lower for super::Erf {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            lower_unary(cx, quote!(Erf))
        }
    }
}
