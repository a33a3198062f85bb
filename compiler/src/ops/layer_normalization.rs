//! `LayerNormalization` (opset 17): normalises over all dimensions from `axis` on, then scales
//! and shifts: `Y = (X - mean) * InvStdDev * Scale + B` with `InvStdDev = 1 / sqrt(var +
//! epsilon)` (population variance). `Scale` and `B` broadcast unidirectionally to `X`. The
//! statistics are computed in the stash type (only 1, f32, is supported) and output as `Mean`
//! and `InvStdDev` of shape `[d0, ..., d(axis-1), 1, ..., 1]`.

use super::common::{
    FLOATS, broadcast_index, check_dtype, fact, norm_axis, opt_fact, opt_tensor, tensor,
};
use super::matmul::{Float, sum};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct LayerNormalization {
    pub axis: i64,
    pub epsilon: f32,
}

impl ParseOp for LayerNormalization {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 17 {
            return Err(OpError::new(format!(
                "LayerNormalization needs opset >= 17 (the model imports opset {})",
                ctx.opset
            )));
        }
        let stash = ctx.attrs.int_or("stash_type", 1)?;
        if stash != 1 {
            return Err(OpError::new(format!(
                "attribute 'stash_type'={stash} is not supported (only 1, FLOAT)"
            )));
        }
        Ok(LayerNormalization {
            axis: ctx.attrs.int_or("axis", -1)?,
            epsilon: ctx.attrs.float_or("epsilon", 1e-5)?,
        })
    }
}

/// Checks that `what` of shape `s` broadcasts unidirectionally to `x`.
fn check_unidirectional(s: &[usize], x: &[usize], what: &str) -> OpResult<()> {
    let ok = s.len() <= x.len()
        && s.iter()
            .rev()
            .zip(x.iter().rev())
            .all(|(&d, &w)| d == 1 || d == w);
    if ok {
        Ok(())
    } else {
        Err(OpError::new(format!(
            "input '{what}' has shape {}, which does not broadcast to X's shape {}",
            ShapeDisplay(s),
            ShapeDisplay(x)
        )))
    }
}

impl LayerNormalization {
    /// The normalisation axis and the shape of `Mean` / `InvStdDev`.
    fn stats_shape(&self, x: &[usize]) -> OpResult<(usize, Vec<usize>)> {
        let axis = norm_axis(self.axis, x.len())?;
        let mut s = x[..axis].to_vec();
        s.resize(x.len(), 1);
        Ok((axis, s))
    }

    fn compute<T: Float>(
        &self,
        x: &Tensor,
        scale: &Tensor,
        b: Option<&Tensor>,
        wide: bool,
    ) -> OpResult<Vec<Tensor>> {
        let shape = x.shape();
        let (axis, stats_shape) = self.stats_shape(shape)?;
        check_unidirectional(scale.shape(), shape, "Scale")?;
        if let Some(b) = b {
            check_unidirectional(b.shape(), shape, "B")?;
        }
        let xv = x.view::<T>()?;
        let sv = scale.view::<T>()?;
        let s_idx = broadcast_index(scale.shape(), shape);
        let bv = match b {
            Some(b) => Some((b.view::<T>()?, broadcast_index(b.shape(), shape))),
            None => None,
        };
        let rows: usize = shape[..axis].iter().product();
        let cols: usize = shape[axis..].iter().product();
        if xv.len() != rows * cols {
            return Err(OpError::new("input 'X' data does not match its shape"));
        }
        let eps = self.epsilon;
        let n = cols as f32;
        let mut y = Vec::with_capacity(xv.len());
        let mut means = Vec::with_capacity(rows);
        let mut invs = Vec::with_capacity(rows);
        let mut diff = vec![0f32; cols];
        for r in 0..rows {
            let row = &xv[r * cols..(r + 1) * cols];
            // Stage one in the stash type (f32).
            let mean = sum(cols, wide, |j| row[j].to_f64() as f32) / n;
            for (d, &v) in diff.iter_mut().zip(row) {
                *d = v.to_f64() as f32 - mean;
            }
            let var = sum(cols, wide, |j| diff[j] * diff[j]) / n;
            let inv = 1.0 / (var + eps).sqrt();
            means.push(mean);
            invs.push(inv);
            for (j, &d) in diff.iter().enumerate() {
                let at = r * cols + j;
                let normalized = T::from_f64((d * inv) as f64);
                let mut v = normalized * sv[s_idx[at]];
                if let Some((bv, b_idx)) = &bv {
                    v = v + bv[b_idx[at]];
                }
                y.push(v);
            }
        }
        Ok(vec![
            Tensor::from_vec(shape.to_vec(), y)?,
            Tensor::from_vec(stats_shape.clone(), means)?,
            Tensor::from_vec(stats_shape, invs)?,
        ])
    }
}

impl Operator for LayerNormalization {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "X")?;
        check_dtype(x.ty.dtype, FLOATS, "X")?;
        let scale = fact(inputs, 1, "Scale")?;
        let mut operands = vec![("Scale", scale)];
        if let Some(b) = opt_fact(inputs, 2) {
            operands.push(("B", b));
        }
        for (what, f) in operands {
            if f.ty.dtype != x.ty.dtype {
                return Err(OpError::new(format!(
                    "input '{what}' has type {}, X has {}",
                    f.ty.dtype, x.ty.dtype
                )));
            }
            check_unidirectional(&f.ty.shape, &x.ty.shape, what)?;
        }
        let (_, stats) = self.stats_shape(&x.ty.shape)?;
        Ok(vec![
            x.ty.clone(),
            TensorType::new(DType::F32, stats.clone())?,
            TensorType::new(DType::F32, stats)?,
        ])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let scale = tensor(inputs, 1, "Scale")?;
        let b = opt_tensor(inputs, 2);
        match x.dtype() {
            DType::F32 => self.compute::<f32>(x, scale, b, ctx.accumulate_f64),
            DType::F64 => self.compute::<f64>(x, scale, b, ctx.accumulate_f64),
            other => Err(OpError::new(format!(
                "input 'X' has type {other}; supported: f32, f64"
            ))),
        }
    }

    /// Mean, deviation, square-and-sum, normalise, scale (and shift) per element.
    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let per = if inputs.get(2).copied().flatten().is_some() {
            7
        } else {
            6
        };
        outputs.first().map_or(0, |y| per * y.numel() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Attr;

    fn parse(opset: i64, attrs: &[(&str, Attr)]) -> OpResult<LayerNormalization> {
        crate::ops::parse_test(opset, 2, 3, attrs)
    }

    #[test]
    fn parse_rejects_unsupported() {
        let e = parse(17, &[("stash_type", Attr::Int(16))]).unwrap_err();
        assert!(e.0.contains("'stash_type'=16"), "{e}");
        assert!(parse(16, &[]).is_err());
    }

    #[test]
    fn broadcast_scale_and_stats() {
        let op = parse(17, &[("axis", Attr::Int(1)), ("epsilon", Attr::Float(0.0))]).unwrap();
        let x = Tensor::from_vec(vec![2, 2], vec![1.0f32, 3.0, 2.0, 4.0]).unwrap();
        let s = Tensor::scalar(2.0f32);
        let y = op.eval(&[Some(&x), Some(&s)], &EvalCtx::default()).unwrap();
        assert_eq!(y[0].view::<f32>().unwrap(), &[-2.0, 2.0, -2.0, 2.0]);
        assert_eq!(y[1].shape(), &[2, 1]);
        assert_eq!(y[1].view::<f32>().unwrap(), &[2.0, 3.0]);
        assert_eq!(y[2].view::<f32>().unwrap()[0], 1.0);
        let bad = Tensor::from_vec(vec![3], vec![1.0f32; 3]).unwrap();
        assert!(
            op.eval(&[Some(&x), Some(&bad)], &EvalCtx::default())
                .is_err()
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, f32_lit, lit, expanded};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    use crate::ops::common::norm_axis;
    impl Lower for super::LayerNormalization {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let ty = cx.view.in_ty(0)?.clone();
            if ty.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            if cx.view.has_output(1) || cx.view.has_output(2) {
                return Err(OpError::new("the Mean and InvStdDev outputs are not lowered"));
            }
            let axis = norm_axis(self.axis, ty.rank())?;
            let rows: usize = ty.shape[..axis].iter().product();
            let cols: usize = ty.shape[axis..].iter().product();
            let trailing = ty.shape[axis..].to_vec();
            let operand = |cx: &mut LowerCx, i: usize| -> OpResult<TokenStream> {
                if !cx.view.has_input(i) {
                    return Ok(quote!(None));
                }
                match cx.view.const_input(i) {
                    Some(t) => {
                        let t = expanded(t, &trailing)?;
                        let w = cx.weight(&t);
                        Ok(quote!(Some(#w)))
                    }
                    None if cx.view.in_ty(i)?.numel() == cols => {
                        let x = cx.input(i)?;
                        Ok(quote!(Some(#x)))
                    }
                    None => Err(OpError::new(format!(
                        "input {i} must be a constant or have the normalised shape"
                    ))),
                }
            };
            let scale = operand(cx, 1)?;
            let bias = operand(cx, 2)?;
            let x = cx.input(0)?;
            let o = cx.output(0)?;
            let (rows, cols) = (lit(rows), lit(cols));
            let eps = f32_lit(self.epsilon);
            Ok(quote!(rt::norm::layer_norm(#x, #scale, #bias, #o, #rows, #cols, #eps)))
        }
    }
}
