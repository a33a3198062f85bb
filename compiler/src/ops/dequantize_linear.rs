//! `DequantizeLinear`: `y = (x - x_zero_point) * x_scale` in f32, with `x` int8, uint8 or int32
//! (int32 is how quantizers store biases). As in the ONNX reference, `x` and the zero point are
//! converted to f32 before the subtraction (exact for 8-bit `x`).
//!
//! Scales and zero points are per tensor or per axis exactly as for `QuantizeLinear`
//! ([`QLayout`]); blocked quantization (`block_size` > 0, opset 21) is refused, and
//! `output_dtype` (opset 23) may only say f32.

use super::common::{check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::quantize_linear::{QLayout, check_zero_point, int_values, refuse_blocks, zero_points};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct DequantizeLinear {
    pub axis: i64,
}

impl ParseOp for DequantizeLinear {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let axis = if ctx.opset >= 13 {
            ctx.attrs.int_or("axis", 1)?
        } else {
            1
        };
        refuse_blocks(ctx)?;
        if ctx.opset >= 23 {
            let d = ctx.attrs.int_or("output_dtype", 0)?;
            if d != 0 && d != 1 {
                let name = i32::try_from(d).map_or("unknown", crate::ir::onnx_type_name);
                op_bail!("attribute 'output_dtype'={d} ({name}) is not supported (only FLOAT, 1)");
            }
        }
        Ok(DequantizeLinear { axis })
    }
}

impl Operator for DequantizeLinear {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        let s = fact(inputs, 1, "x_scale")?;
        check_dtype(x.ty.dtype, &[DType::I8, DType::U8, DType::I32], "x")?;
        check_dtype(s.ty.dtype, &[DType::F32], "x_scale")?;
        QLayout::new(&x.ty.shape, &s.ty.shape, self.axis, "x_scale")?;
        if let Some(z) = check_zero_point(opt_fact(inputs, 2), s.ty, &[x.ty.dtype], "x_zero_point")?
            && z != x.ty.dtype
        {
            return Err(OpError::new(format!(
                "input 'x_zero_point' has type {z} but 'x' has {}",
                x.ty.dtype
            )));
        }
        Ok(vec![TensorType::new(DType::F32, x.ty.shape.clone())?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "x")?;
        let s = tensor(inputs, 1, "x_scale")?;
        let l = QLayout::new(x.shape(), s.shape(), self.axis, "x_scale")?;
        let scale = s.view::<f32>()?;
        let zps = zero_points(opt_tensor(inputs, 2), l.channels)?;
        let y: Vec<f32> = int_values(x)?
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let c = l.channel(i);
                (v as f32 - zps[c] as f32) * scale[c]
            })
            .collect();
        Ok(vec![Tensor::from_vec(x.shape().to_vec(), y)?])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        // A subtraction and a multiplication per element.
        outputs.first().map_or(0, |t| 2 * t.numel() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, parse_test};

    fn dq(axis: i64, x: Tensor, s: Tensor, zp: Option<Tensor>) -> OpResult<Vec<f32>> {
        let y = DequantizeLinear { axis }
            .eval(&[Some(&x), Some(&s), zp.as_ref()], &EvalCtx::default())?
            .remove(0);
        Ok(y.view::<f32>()?.to_vec())
    }

    /// A weight `[K=2, N=3]` dequantized per output column (axis 1) and a `[N=3, K=2]` one per
    /// row (axis 0): every channel gets its own scale and zero point. Using channel 0's scale for
    /// all channels (a bug tract shipped) would give `[2, 4, 6, ...]` here.
    #[test]
    fn per_axis_uses_each_channels_scale() {
        let w = Tensor::from_vec(vec![2, 3], vec![2i8, 4, 6, -2, -4, -6]).unwrap();
        let s = Tensor::from_vec(vec![3], vec![1.0f32, 0.5, 0.25]).unwrap();
        let zp = Tensor::from_vec(vec![3], vec![0i8, 2, -2]).unwrap();
        assert_eq!(
            dq(1, w.clone(), s.clone(), Some(zp.clone())).unwrap(),
            &[2.0, 1.0, 2.0, -2.0, -3.0, -1.0]
        );
        let wt = Tensor::from_vec(vec![3, 2], vec![2i8, -2, 4, -4, 6, -6]).unwrap();
        assert_eq!(
            dq(0, wt, s, Some(zp)).unwrap(),
            &[2.0, -2.0, 1.0, -3.0, 2.0, -1.0]
        );
    }

    #[test]
    fn int32_bias_and_uint8() {
        let b = Tensor::from_vec(vec![2], vec![1000i32, -3]).unwrap();
        let s = Tensor::from_vec(vec![2], vec![0.001f32, 2.0]).unwrap();
        assert_eq!(dq(0, b, s, None).unwrap(), &[1000.0 * 0.001f32, -6.0]);
        let x = Tensor::from_vec(vec![3], vec![0u8, 128, 255]).unwrap();
        let y = dq(1, x, Tensor::scalar(0.5f32), Some(Tensor::scalar(128u8))).unwrap();
        assert_eq!(y, &[-64.0, 0.0, 63.5]);
    }

    #[test]
    fn bad_inputs_are_named() {
        let x = TensorType::new(DType::I8, vec![2, 3]).unwrap();
        let s = TensorType::new(DType::F32, vec![3]).unwrap();
        let z = TensorType::new(DType::U8, vec![3]).unwrap();
        let f = |ty| Some(Fact { ty, value: None });
        let e = DequantizeLinear { axis: 1 }
            .infer(&[f(&x), f(&s), f(&z)])
            .unwrap_err();
        assert!(e.0.contains("'x_zero_point' has type u8"), "{e}");
        let e = DequantizeLinear { axis: 0 }
            .infer(&[f(&x), f(&s)])
            .unwrap_err();
        assert!(e.0.contains("axis 0"), "{e}");
        let r = parse_test::<DequantizeLinear>(23, 3, 1, &[("output_dtype", Attr::Int(10))]);
        assert!(r.unwrap_err().0.contains("FLOAT16"));
    }
}

/// Lowering to `blind-runtime`'s `quant::dequantize_linear`.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::QLayout;
    use crate::codegen::lower::{Lower, LowerCx, lit};
    use crate::ops::OpResult;

    impl Lower for super::DequantizeLinear {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            let s = cx.view.in_ty(1)?.clone();
            let l = QLayout::new(&x.shape, &s.shape, self.axis, "x_scale")?;
            let (o, c, i) = (lit(l.outer), lit(l.channels), lit(l.inner));
            let xi = cx.input(0)?;
            let si = cx.input(1)?;
            let zi = cx.opt_input(2)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::quant::dequantize_linear(#xi, #si, #zi, #out, #o, #c, #i)))
        }
    }
}
