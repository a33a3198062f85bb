//! `Cast`: converts to the dtype `to` with ONNX's rules ([`Tensor::cast`]: floats to integers
//! truncate toward zero, saturating, NaN to 0; integers to narrower integers wrap; anything
//! nonzero (NaN included) to `true`).
//!
//! `saturate` (opset 19) and `round_mode` (opset 24) only change casts to float8 types, which
//! the IR does not have: they are checked and otherwise have no effect.

use super::common::{ALL, fact, infer_unary, numel_u64, tensor};
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType, onnx_type_name};

#[derive(Clone, Debug, PartialEq)]
pub struct Cast {
    pub to: DType,
}

impl ParseOp for Cast {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let code = ctx.attrs.required("to", super::Attrs::int)?;
        let to = i32::try_from(code)
            .ok()
            .and_then(|c| DType::from_onnx_code(c).ok())
            .ok_or_else(|| {
                let name = i32::try_from(code).map_or("unknown data type", onnx_type_name);
                super::OpError::new(format!(
                    "attribute 'to'={code} ({name}) is not supported by the IR"
                ))
            })?;
        if ctx.opset >= 19 {
            let s = ctx.attrs.int_or("saturate", 1)?;
            if s != 0 && s != 1 {
                op_bail!("attribute 'saturate'={s} is not supported (must be 0 or 1)");
            }
        }
        if ctx.opset >= 24 {
            let m = ctx.attrs.string_or("round_mode", "up".into())?;
            if !matches!(m.as_str(), "up" | "down" | "nearest") {
                op_bail!(
                    "attribute 'round_mode'='{m}' is not supported (expected 'up', 'down' or 'nearest')"
                );
            }
        }
        Ok(Cast { to })
    }
}

impl Operator for Cast {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        infer_unary(inputs, ALL)?;
        let x = fact(inputs, 0, "input")?;
        Ok(vec![TensorType::new(self.to, x.ty.shape.clone())?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        Ok(vec![tensor(inputs, 0, "input")?.cast(self.to)])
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

    fn parse(opset: i64, attrs: &[(&str, Attr)]) -> (OpResult<Cast>, Vec<String>) {
        let map = attrs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect::<BTreeMap<_, _>>();
        let attrs = Attrs::new(map);
        let r = Cast::parse(&ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 1,
            n_outputs: 1,
        });
        (r, attrs.unread())
    }

    #[test]
    fn parsing_by_opset() {
        let (r, unread) = parse(13, &[("to", Attr::Int(7))]);
        assert_eq!(r.unwrap().to, DType::I64);
        assert!(unread.is_empty());
        // `saturate` is only read from opset 19 on, so the importer rejects it before.
        let (_, unread) = parse(13, &[("to", Attr::Int(1)), ("saturate", Attr::Int(0))]);
        assert_eq!(unread, vec!["saturate".to_string()]);
        let (r, unread) = parse(19, &[("to", Attr::Int(1)), ("saturate", Attr::Int(0))]);
        assert!(r.is_ok() && unread.is_empty());
        let (r, _) = parse(19, &[("to", Attr::Int(10))]);
        assert_eq!(
            r.unwrap_err().0,
            "attribute 'to'=10 (FLOAT16) is not supported by the IR"
        );
        let (r, _) = parse(13, &[]);
        assert_eq!(r.unwrap_err().0, "missing attribute 'to'");
        let (r, _) = parse(
            24,
            &[
                ("to", Attr::Int(1)),
                ("round_mode", Attr::String("x".into())),
            ],
        );
        assert!(r.unwrap_err().0.contains("'round_mode'='x'"));
    }

    #[test]
    fn edge_values() {
        let x = Tensor::from_vec(
            vec![6],
            vec![f32::NAN, f32::INFINITY, -1e10, 300.7, -0.9, 1e40f64 as f32],
        )
        .unwrap();
        let c = Cast { to: DType::I32 };
        let out = c.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(
            out[0].view::<i32>().unwrap(),
            &[0, i32::MAX, i32::MIN, 300, 0, i32::MAX]
        );
        let c = Cast { to: DType::Bool };
        let out = c.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].view::<bool>().unwrap(), &[true; 6]);
        let x = Tensor::from_vec(vec![2], vec![200i32, -1]).unwrap();
        let c = Cast { to: DType::I8 };
        let out = c.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].view::<i8>().unwrap(), &[-56, -1]);
        let x = Tensor::from_vec(vec![2], vec![1e300f64, -1e-300]).unwrap();
        let c = Cast { to: DType::F32 };
        let out = c.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        let v = out[0].view::<f32>().unwrap();
        assert!(v[0] == f32::INFINITY && v[1] == 0.0 && v[1].is_sign_negative());
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx};
    use crate::ops::{OpResult};
    impl Lower for super::Cast {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.input(0)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::elementwise::cast(#x, #o)))
        }
    }
}
