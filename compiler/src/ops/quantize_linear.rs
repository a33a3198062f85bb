//! `QuantizeLinear`: `y = saturate(round(x / y_scale) + y_zero_point)`, rounding half to even,
//! saturating to the range of `y`'s type (uint8 or int8; uint8 when no zero point and no
//! `output_dtype` says otherwise). The division is done in f32 for f32 `x` (as onnxruntime and
//! the ONNX reference do) and in f64 for int32 `x`. NaN quantizes to the zero point.
//!
//! `y_scale` (and `y_zero_point`, same shape) is a scalar or a 1-element tensor (per tensor), or
//! from opset 13 a 1-D tensor with one entry per index of `x`'s dimension `axis` (per axis,
//! `axis` defaults to 1). Blocked quantization (`block_size` > 0, opset 21) is refused.
//!
//! This file also holds what `DequantizeLinear`, `MatMulInteger` and the fused int8 path share:
//! [`QLayout`] (the `[outer, channels, inner]` view of a per-tensor or per-axis quantization)
//! and [`quantize_one`].

use super::common::{check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType};

/// How a per-tensor or per-axis scale indexes a tensor: viewed as `[outer, channels, inner]`,
/// element `(o, c, i)` uses scale `c`. Per tensor: `[1, 1, numel]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QLayout {
    pub outer: usize,
    pub channels: usize,
    pub inner: usize,
    /// The normalised axis for a per-axis scale, `None` per tensor.
    pub axis: Option<usize>,
}

impl QLayout {
    /// The layout of a scale of shape `scale` over a tensor of shape `x`. `what` names the scale
    /// input in errors.
    pub fn new(x: &[usize], scale: &[usize], axis: i64, what: &str) -> OpResult<QLayout> {
        let n: usize = scale.iter().product();
        let numel: usize = x.iter().product();
        if scale.len() > 1 {
            return Err(OpError::new(format!(
                "input '{what}' has shape {}; it must be a scalar or 1-D (blocked quantization is not supported)",
                ShapeDisplay(scale)
            )));
        }
        if n == 1 {
            return Ok(QLayout {
                outer: 1,
                channels: 1,
                inner: numel,
                axis: None,
            });
        }
        let a = super::common::norm_axis(axis, x.len())
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        if x[a] != n {
            return Err(OpError::new(format!(
                "input '{what}' has {n} elements but axis {axis} of the input (shape {}) has {}",
                ShapeDisplay(x),
                x[a]
            )));
        }
        Ok(QLayout {
            outer: x[..a].iter().product(),
            channels: n,
            inner: x[a + 1..].iter().product(),
            axis: Some(a),
        })
    }

    /// The scale index of flat element `idx`.
    pub fn channel(&self, idx: usize) -> usize {
        (idx / self.inner.max(1)) % self.channels.max(1)
    }
}

/// Checks that a zero point matches its scale's shape and has one of `types`.
pub(crate) fn check_zero_point(
    zp: Option<Fact>,
    scale: &TensorType,
    types: &[DType],
    what: &str,
) -> OpResult<Option<DType>> {
    let Some(zp) = zp else { return Ok(None) };
    check_dtype(zp.ty.dtype, types, what)?;
    let n: usize = zp.ty.shape.iter().product();
    if zp.ty.shape.len() > 1 || n != scale.numel() {
        return Err(OpError::new(format!(
            "input '{what}' has shape {} but the scale has shape {}",
            ShapeDisplay(&zp.ty.shape),
            ShapeDisplay(&scale.shape)
        )));
    }
    Ok(Some(zp.ty.dtype))
}

/// The integer range of a quantized type.
pub(crate) fn qrange(d: DType) -> (i32, i32) {
    match d {
        DType::I8 => (-128, 127),
        _ => (0, 255),
    }
}

/// `saturate(round_half_even(q) + zero_point)` into `[lo, hi]`; NaN gives the zero point.
pub fn quantize_one(q: f64, zero_point: i32, (lo, hi): (i32, i32)) -> i32 {
    if q.is_nan() {
        return zero_point.clamp(lo, hi);
    }
    // Clamped before the conversion so that huge values saturate instead of wrapping.
    (q.round_ties_even() + zero_point as f64).clamp(lo as f64, hi as f64) as i32
}

/// Zero points as i32, one per channel (zeros when absent).
pub(crate) fn zero_points(zp: Option<&Tensor>, channels: usize) -> OpResult<Vec<i32>> {
    match zp {
        None => Ok(vec![0; channels]),
        Some(t) => {
            let v = int_values(t)?;
            if v.len() == 1 {
                Ok(vec![v[0]; channels])
            } else {
                Ok(v)
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct QuantizeLinear {
    pub axis: i64,
    /// `output_dtype` (opset 21), when given.
    pub output_dtype: Option<DType>,
}

/// Reads `block_size` (opset 21) and refuses blocked quantization.
pub(crate) fn refuse_blocks(ctx: &ParseCtx) -> OpResult<()> {
    if ctx.opset >= 21 {
        let b = ctx.attrs.int_or("block_size", 0)?;
        if b != 0 {
            op_bail!(
                "attribute 'block_size'={b}: blocked quantization is not supported (only per-tensor and per-axis scales)"
            );
        }
    }
    Ok(())
}

impl ParseOp for QuantizeLinear {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let axis = if ctx.opset >= 13 {
            ctx.attrs.int_or("axis", 1)?
        } else {
            1
        };
        if ctx.opset >= 19 {
            // `saturate` only changes float8 outputs, which the IR does not have.
            let s = ctx.attrs.int_or("saturate", 1)?;
            if s != 0 && s != 1 {
                op_bail!("attribute 'saturate'={s} is not supported (must be 0 or 1)");
            }
        }
        refuse_blocks(ctx)?;
        let mut output_dtype = None;
        if ctx.opset >= 21 {
            output_dtype = match ctx.attrs.int_or("output_dtype", 0)? {
                0 => None,
                2 => Some(DType::U8),
                3 => Some(DType::I8),
                code => {
                    let name = i32::try_from(code).map_or("unknown", crate::ir::onnx_type_name);
                    op_bail!(
                        "attribute 'output_dtype'={code} ({name}) is not supported (uint8 or int8)"
                    )
                }
            };
        }
        if ctx.opset >= 23 {
            let p = ctx.attrs.int_or("precision", 0)?;
            if p != 0 && p != 1 {
                op_bail!("attribute 'precision'={p} is not supported (only FLOAT, 1)");
            }
        }
        Ok(QuantizeLinear { axis, output_dtype })
    }
}

impl QuantizeLinear {
    fn out_dtype(&self, zp: Option<DType>) -> OpResult<DType> {
        match (zp, self.output_dtype) {
            (Some(z), Some(o)) if z != o => Err(OpError::new(format!(
                "attribute 'output_dtype' ({o}) differs from the zero point's type ({z})"
            ))),
            (Some(z), _) => Ok(z),
            (None, Some(o)) => Ok(o),
            (None, None) => Ok(DType::U8),
        }
    }
}

impl Operator for QuantizeLinear {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        let s = fact(inputs, 1, "y_scale")?;
        check_dtype(x.ty.dtype, &[DType::F32, DType::I32], "x")?;
        check_dtype(s.ty.dtype, &[DType::F32], "y_scale")?;
        QLayout::new(&x.ty.shape, &s.ty.shape, self.axis, "y_scale")?;
        let zp = check_zero_point(
            opt_fact(inputs, 2),
            s.ty,
            &[DType::I8, DType::U8],
            "y_zero_point",
        )?;
        Ok(vec![TensorType::new(
            self.out_dtype(zp)?,
            x.ty.shape.clone(),
        )?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "x")?;
        let s = tensor(inputs, 1, "y_scale")?;
        let zp = opt_tensor(inputs, 2);
        let l = QLayout::new(x.shape(), s.shape(), self.axis, "y_scale")?;
        let out = self.out_dtype(zp.map(|z| z.dtype()))?;
        let scale = s.view::<f32>()?;
        let zps = zero_points(zp, l.channels)?;
        let range = qrange(out);
        let q: Vec<i32> = match x.dtype() {
            DType::F32 => x
                .view::<f32>()?
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    let c = l.channel(i);
                    quantize_one((v / scale[c]) as f64, zps[c], range)
                })
                .collect(),
            DType::I32 => x
                .view::<i32>()?
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    let c = l.channel(i);
                    quantize_one(v as f64 / scale[c] as f64, zps[c], range)
                })
                .collect(),
            other => op_bail!("input 'x' has type {other}; supported: f32, i32"),
        };
        let shape = x.shape().to_vec();
        let t = match out {
            DType::I8 => Tensor::from_vec(shape, q.iter().map(|&v| v as i8).collect())?,
            _ => Tensor::from_vec(shape, q.iter().map(|&v| v as u8).collect())?,
        };
        Ok(vec![t])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        // A division and an addition per element.
        outputs.first().map_or(0, |t| 2 * t.numel() as u64)
    }
}

/// Values of a quantized constant as i32 (`i8`, `u8` or `i32` tensors).
pub(crate) fn int_values(t: &Tensor) -> OpResult<Vec<i32>> {
    Ok(match t.dtype() {
        DType::I8 => t.view::<i8>()?.iter().map(|&x| x as i32).collect(),
        DType::U8 => t.view::<u8>()?.iter().map(|&x| x as i32).collect(),
        DType::I32 => t.view::<i32>()?.to_vec(),
        other => op_bail!("expected an int8, uint8 or int32 tensor, found {other}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Attr, parse_test};

    fn q(op: &QuantizeLinear, x: Tensor, s: Tensor, zp: Option<Tensor>) -> OpResult<Tensor> {
        Ok(op
            .eval(&[Some(&x), Some(&s), zp.as_ref()], &EvalCtx::default())?
            .remove(0))
    }

    #[test]
    fn rounds_half_to_even_and_saturates() {
        let op = QuantizeLinear {
            axis: 1,
            output_dtype: None,
        };
        let x = Tensor::from_vec(
            vec![8],
            vec![0.5f32, 1.5, 2.5, -0.5, -1.5, 1000.0, -1000.0, f32::NAN],
        )
        .unwrap();
        let s = Tensor::scalar(1.0f32);
        let y = q(&op, x.clone(), s.clone(), Some(Tensor::scalar(0i8))).unwrap();
        assert_eq!(y.view::<i8>().unwrap(), &[0, 2, 2, 0, -2, 127, -128, 0]);
        let y = q(&op, x, s, Some(Tensor::scalar(128u8))).unwrap();
        assert_eq!(
            y.view::<u8>().unwrap(),
            &[128, 130, 130, 128, 126, 255, 0, 128]
        );
    }

    /// Each channel must use its own scale and zero point (not channel 0's).
    #[test]
    fn per_axis_uses_each_channels_scale() {
        let op = QuantizeLinear {
            axis: 1,
            output_dtype: None,
        };
        let x = Tensor::from_vec(vec![2, 3], vec![1.0f32, 1.0, 1.0, -2.0, -2.0, -2.0]).unwrap();
        let s = Tensor::from_vec(vec![3], vec![1.0f32, 0.5, 0.25]).unwrap();
        let zp = Tensor::from_vec(vec![3], vec![0i8, 1, -1]).unwrap();
        let y = q(&op, x, s, Some(zp)).unwrap();
        assert_eq!(y.view::<i8>().unwrap(), &[1, 3, 3, -2, -3, -9]);
    }

    #[test]
    fn parsing_and_shapes() {
        let r = parse_test::<QuantizeLinear>(21, 3, 1, &[("block_size", Attr::Int(2))]);
        assert!(
            r.unwrap_err()
                .0
                .contains("blocked quantization is not supported")
        );
        let r = parse_test::<QuantizeLinear>(21, 2, 1, &[("output_dtype", Attr::Int(3))]);
        assert_eq!(r.unwrap().output_dtype, Some(DType::I8));
        let e = QLayout::new(&[2, 3], &[2], 1, "y_scale").unwrap_err();
        assert!(e.0.contains("has 2 elements but axis 1"), "{e}");
        let e = QLayout::new(&[2, 3], &[2, 3], 1, "y_scale").unwrap_err();
        assert!(e.0.contains("scalar or 1-D"), "{e}");
        let l = QLayout::new(&[2, 3, 4], &[3], -2, "s").unwrap();
        assert_eq!((l.outer, l.channels, l.inner), (2, 3, 4));
        assert_eq!(l.channel(4), 1);
        assert_eq!(l.channel(12), 0);
    }
}

/// Lowering to `blind-runtime`'s `quant::quantize_linear`.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::QLayout;
    use crate::codegen::lower::{Lower, LowerCx, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::QuantizeLinear {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            let s = cx.view.in_ty(1)?.clone();
            if x.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            let l = QLayout::new(&x.shape, &s.shape, self.axis, "y_scale")?;
            let (o, c, i) = (lit(l.outer), lit(l.channels), lit(l.inner));
            let xi = cx.input(0)?;
            let si = cx.input(1)?;
            let zi = cx.opt_input(2)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::quant::quantize_linear(#xi, #si, #zi, #out, #o, #c, #i)))
        }
    }
}
