//! `Gelu` (opset 20): `0.5 x (1 + erf(x / sqrt 2))`, or with `approximate = "tanh"`
//! `0.5 x (1 + tanh(sqrt(2 / pi) (x + 0.044715 x^3)))`. f32 is computed in f32, f64 in f64.

use super::common::{FLOATS, infer_unary, numel_u64, tensor, unary_float};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Approximate {
    None,
    Tanh,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gelu {
    pub approximate: Approximate,
}

impl ParseOp for Gelu {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 20 {
            op_bail!(
                "Gelu does not exist before opset 20 (model has opset {})",
                ctx.opset
            );
        }
        let approximate = match ctx.attrs.string_or("approximate", "none".into())?.as_str() {
            "none" => Approximate::None,
            "tanh" => Approximate::Tanh,
            other => op_bail!(
                "attribute 'approximate'='{other}' is not supported (expected 'none' or 'tanh')"
            ),
        };
        Ok(Gelu { approximate })
    }
}

macro_rules! gelu_fns {
    ($exact:ident, $tanh:ident, $t:ident, $erf:path) => {
        fn $exact(x: $t) -> $t {
            0.5 * x * (1.0 + $erf(x * std::$t::consts::FRAC_1_SQRT_2))
        }

        fn $tanh(x: $t) -> $t {
            // sqrt(2 / pi)
            let k: $t = std::$t::consts::FRAC_2_SQRT_PI * std::$t::consts::FRAC_1_SQRT_2;
            0.5 * x * (1.0 + (k * (x + 0.044715 * x * x * x)).tanh())
        }
    };
}

gelu_fns!(gelu_f32, gelu_tanh_f32, f32, libm::erff);
gelu_fns!(gelu_f64, gelu_tanh_f64, f64, libm::erf);

impl Operator for Gelu {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, FLOATS)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let out = match self.approximate {
            Approximate::None => unary_float(x, gelu_f32, gelu_f64)?,
            Approximate::Tanh => unary_float(x, gelu_tanh_f32, gelu_tanh_f64)?,
        };
        Ok(vec![out])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, numel_u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, Attrs};
    use std::collections::BTreeMap;

    fn parse(opset: i64, approximate: Option<&str>) -> OpResult<Gelu> {
        let mut map = BTreeMap::new();
        if let Some(v) = approximate {
            map.insert("approximate".to_string(), Attr::String(v.to_string()));
        }
        let attrs = Attrs::new(map);
        Gelu::parse(&ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 1,
            n_outputs: 1,
        })
    }

    #[test]
    fn parsing() {
        assert_eq!(parse(20, None).unwrap().approximate, Approximate::None);
        assert_eq!(
            parse(20, Some("tanh")).unwrap().approximate,
            Approximate::Tanh
        );
        assert_eq!(
            parse(20, Some("erf")).unwrap_err().0,
            "attribute 'approximate'='erf' is not supported (expected 'none' or 'tanh')"
        );
        assert!(parse(18, None).unwrap_err().0.contains("opset 20"));
    }

    #[test]
    fn values() {
        // torch.nn.functional.gelu(torch.tensor(1.0)) and with approximate='tanh'.
        assert!((gelu_f64(1.0) - 0.841_344_746_068_542_9).abs() < 1e-12);
        assert!((gelu_tanh_f64(1.0) - 0.841_191_990_607_477_2).abs() < 1e-12);
        assert!((gelu_f32(-3.0) - -0.004_049_7).abs() < 1e-6);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, elementwise_rule, lower_unary};
    use crate::ops::{OpResult};
    impl Lower for super::Gelu {
        fn rule(&self, n: &NodeView) -> Rule {
            elementwise_rule(n)
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            match self.approximate {
                super::Approximate::None => lower_unary(cx, quote!(Gelu)),
                super::Approximate::Tanh => lower_unary(cx, quote!(GeluTanh)),
            }
        }
    }
}
