//! `DynamicQuantizeLinear`: quantizes f32 `x` to uint8 with a scale and zero point computed from
//! `x` itself, with the spec's formula (all in f32, rounding half to even):
//!
//! ```text
//! min = min(0, min(x)), max = max(0, max(x))
//! y_scale = (max == min ? 1 : max - min) / 255
//! y_zero_point = round(clamp(0 - min / y_scale, 0, 255))
//! y = clamp(round(x / y_scale) + y_zero_point, 0, 255)
//! ```
//!
//! NaN elements of `x` are ignored by the min/max and quantize to the zero point.
//! [`dynamic_qparams`] is shared with the runtime tests' expectations.

use super::common::{check_dtype, fact, numel_u64, tensor};
use super::quantize_linear::quantize_one;
use super::{EvalCtx, Fact, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct DynamicQuantizeLinear;

impl ParseOp for DynamicQuantizeLinear {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(DynamicQuantizeLinear)
    }
}

/// `(y_scale, y_zero_point)` of `x` by the spec's formula.
pub fn dynamic_qparams(x: &[f32]) -> (f32, u8) {
    let (mut lo, mut hi) = (0f32, 0f32);
    for &v in x {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    let scale = if hi == lo { 1.0 } else { hi - lo } / 255.0;
    let zp = (0.0 - lo / scale).clamp(0.0, 255.0).round_ties_even();
    (scale, zp as u8)
}

impl Operator for DynamicQuantizeLinear {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        check_dtype(x.ty.dtype, &[DType::F32], "x")?;
        Ok(vec![
            TensorType::new(DType::U8, x.ty.shape.clone())?,
            TensorType::new(DType::F32, vec![])?,
            TensorType::new(DType::U8, vec![])?,
        ])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "x")?;
        let xv = x.view::<f32>()?;
        let (scale, zp) = dynamic_qparams(xv);
        let y: Vec<u8> = xv
            .iter()
            .map(|&v| quantize_one((v / scale) as f64, zp as i32, (0, 255)) as u8)
            .collect();
        Ok(vec![
            Tensor::from_vec(x.shape().to_vec(), y)?,
            Tensor::scalar(scale),
            Tensor::scalar(zp),
        ])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        // min, max, division and addition per element.
        outputs.first().map_or(0, |t| 4 * numel_u64(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_formula() {
        // The ONNX spec's example: x = [0, 2, -3, -2.5, 1.34, 0.5].
        let x = Tensor::from_vec(vec![6], vec![0.0f32, 2.0, -3.0, -2.5, 1.34, 0.5]).unwrap();
        let out = DynamicQuantizeLinear
            .eval(&[Some(&x)], &EvalCtx::default())
            .unwrap();
        let scale = 5.0f32 / 255.0;
        assert_eq!(out[1].view::<f32>().unwrap(), &[scale]);
        assert_eq!(out[2].view::<u8>().unwrap(), &[153]);
        assert_eq!(out[0].view::<u8>().unwrap(), &[153, 255, 0, 26, 221, 179]);
        // All zeros: scale 1/255, zero point 0.
        assert_eq!(dynamic_qparams(&[0.0, 0.0]), (1.0 / 255.0, 0));
        // Only positive values: min is clamped to 0, so the zero point is 0.
        assert_eq!(dynamic_qparams(&[1.0, 2.55]).1, 0);
    }
}

/// Lowering to `blind-runtime`'s `quant::dynamic_quantize_linear`.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx};
    use crate::ops::{OpError, OpResult};

    impl Lower for super::DynamicQuantizeLinear {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if !(cx.view.has_output(1) && cx.view.has_output(2)) {
                return Err(OpError::new(
                    "DynamicQuantizeLinear is lowered only with all three outputs used",
                ));
            }
            let x = cx.input(0)?;
            let y = cx.output(0)?;
            let s = cx.output(1)?;
            let z = cx.output(2)?;
            Ok(quote!(rt::quant::dynamic_quantize_linear(#x, #y, #s, #z)))
        }
    }
}
