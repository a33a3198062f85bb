//! `Gemm`: `Y = alpha * op(A) @ op(B) + beta * C` with `op` an optional transpose of a 2-D
//! operand and `C` unidirectionally broadcast to `[M, N]`. `C` is optional from opset 11; before
//! opset 7 it broadcasts only when the `broadcast` attribute is set.

use super::common::{broadcast_index, check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::matmul::{Dot, Float, MATMUL_TYPES, for_each_dot};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType, numel};

#[derive(Clone, Debug, PartialEq)]
pub struct Gemm {
    pub alpha: f32,
    pub beta: f32,
    pub trans_a: bool,
    pub trans_b: bool,
    /// Whether `C` may broadcast (always from opset 7; the `broadcast` attribute before).
    pub broadcast: bool,
    /// Whether `C` is required (before opset 11).
    pub c_required: bool,
}

impl ParseOp for Gemm {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let a = ctx.attrs;
        let broadcast = if ctx.opset < 7 {
            a.int_or("broadcast", 0)? != 0
        } else {
            true
        };
        Ok(Gemm {
            alpha: a.float_or("alpha", 1.0)?,
            beta: a.float_or("beta", 1.0)?,
            trans_a: a.int_or("transA", 0)? != 0,
            trans_b: a.int_or("transB", 0)? != 0,
            broadcast,
            c_required: ctx.opset < 11,
        })
    }
}

/// `(M, K, N)` of `op(A) @ op(B)`.
fn dims(g: &Gemm, a: &[usize], b: &[usize]) -> OpResult<(usize, usize, usize)> {
    let (&[a0, a1], &[b0, b1]) = (a, b) else {
        return Err(OpError::new(format!(
            "A and B must be 2-D, got shapes {} and {}",
            ShapeDisplay(a),
            ShapeDisplay(b)
        )));
    };
    let (m, ka) = if g.trans_a { (a1, a0) } else { (a0, a1) };
    let (kb, n) = if g.trans_b { (b1, b0) } else { (b0, b1) };
    if ka != kb {
        return Err(OpError::new(format!(
            "op(A) is {m}x{ka} and op(B) is {kb}x{n}: inner dimensions differ (transA={}, transB={})",
            g.trans_a as u8, g.trans_b as u8
        )));
    }
    Ok((m, ka, n))
}

/// Checks that `C` broadcasts unidirectionally to `[m, n]`.
fn check_c(g: &Gemm, c: &[usize], m: usize, n: usize) -> OpResult<()> {
    let ok = if g.broadcast {
        c.len() <= 2
            && c.iter()
                .rev()
                .zip([n, m])
                .all(|(&d, want)| d == 1 || d == want)
    } else {
        c == [m, n]
    };
    if ok {
        Ok(())
    } else {
        Err(OpError::new(format!(
            "C has shape {}, which does not broadcast to [{m},{n}]",
            ShapeDisplay(c)
        )))
    }
}

impl Gemm {
    fn compute<T: Dot>(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: Option<&Tensor>,
        wide: bool,
        combine: impl Fn(T, Option<T>) -> T,
    ) -> OpResult<Tensor> {
        let (m, k, n) = dims(self, a.shape(), b.shape())?;
        let av = a.view::<T>()?;
        let bv = b.view::<T>()?;
        let cv = match c {
            Some(c) => {
                check_c(self, c.shape(), m, n)?;
                Some((c.view::<T>()?, broadcast_index(c.shape(), &[m, n])))
            }
            None => None,
        };
        let (ta, tb) = (self.trans_a, self.trans_b);
        let mut out = Vec::with_capacity(numel(&[m, n])?);
        for i in 0..m {
            for j in 0..n {
                let d = T::dot(k, wide, |p| {
                    let x = if ta { av[p * m + i] } else { av[i * k + p] };
                    let y = if tb { bv[j * k + p] } else { bv[p * n + j] };
                    (x, y)
                });
                let cij = cv.as_ref().map(|(v, idx)| v[idx[i * n + j]]);
                out.push(combine(d, cij));
            }
        }
        Ok(Tensor::from_vec(vec![m, n], out)?)
    }

    fn compute_float<T: Float>(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: Option<&Tensor>,
        wide: bool,
    ) -> OpResult<Tensor> {
        let alpha = T::from_f64(self.alpha as f64);
        let beta = T::from_f64(self.beta as f64);
        let use_c = self.beta != 0.0;
        self.compute::<T>(a, b, c, wide, |d, c| match c {
            Some(c) if use_c => d * alpha + c * beta,
            _ => d * alpha,
        })
    }

    fn compute_int<T: Dot>(&self, a: &Tensor, b: &Tensor, c: Option<&Tensor>) -> OpResult<Tensor> {
        let (alpha, beta) = (self.alpha as f64, self.beta as f64);
        let exact = alpha == 1.0 && (beta == 1.0 || beta == 0.0);
        self.compute::<T>(a, b, c, false, |d, c| match c {
            Some(c) if beta != 0.0 => {
                if exact {
                    T::from_i64(d.to_i64().wrapping_add(c.to_i64()))
                } else {
                    T::from_f64(d.to_f64() * alpha + c.to_f64() * beta)
                }
            }
            _ if exact => d,
            _ => T::from_f64(d.to_f64() * alpha),
        })
    }
}

impl Operator for Gemm {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let a = fact(inputs, 0, "A")?;
        let b = fact(inputs, 1, "B")?;
        check_dtype(a.ty.dtype, MATMUL_TYPES, "A")?;
        if b.ty.dtype != a.ty.dtype {
            return Err(OpError::new(format!(
                "A and B have different types: {} and {}",
                a.ty, b.ty
            )));
        }
        let (m, _, n) = dims(self, &a.ty.shape, &b.ty.shape)?;
        match opt_fact(inputs, 2) {
            Some(c) => {
                if c.ty.dtype != a.ty.dtype {
                    return Err(OpError::new(format!(
                        "C has type {}, A has {}",
                        c.ty.dtype, a.ty.dtype
                    )));
                }
                check_c(self, &c.ty.shape, m, n)?;
            }
            None if self.c_required => {
                return Err(OpError::new("input 'C' is required before opset 11"));
            }
            None => {}
        }
        Ok(vec![TensorType::new(a.ty.dtype, vec![m, n])?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let a = tensor(inputs, 0, "A")?;
        let b = tensor(inputs, 1, "B")?;
        let c = opt_tensor(inputs, 2);
        let wide = ctx.accumulate_f64;
        let y = match a.dtype() {
            DType::F32 => self.compute_float::<f32>(a, b, c, wide)?,
            DType::F64 => self.compute_float::<f64>(a, b, c, wide)?,
            other => for_each_dot!(other, "A", T => self.compute_int::<T>(a, b, c))?,
        };
        Ok(vec![y])
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let Some(a) = inputs.first().copied().flatten() else {
            return 0;
        };
        let Some(y) = outputs.first() else {
            return 0;
        };
        let k = if self.trans_a {
            a.shape.first()
        } else {
            a.shape.get(1)
        };
        let mn = y.numel() as u64;
        let k = k.copied().unwrap_or(0) as u64;
        // 2 per multiply-add, plus the alpha scaling and the bias term per output element.
        let extra = if inputs.get(2).copied().flatten().is_some() {
            3
        } else {
            1
        };
        mn.saturating_mul(2u64.saturating_mul(k).saturating_add(extra))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Attrs;
    use std::collections::BTreeMap;

    fn parse(opset: i64) -> Gemm {
        let attrs = Attrs::new(BTreeMap::new());
        let ctx = ParseCtx {
            attrs: &attrs,
            opset,
            n_inputs: 2,
            n_outputs: 1,
        };
        Gemm::parse(&ctx).unwrap()
    }

    #[test]
    fn c_is_optional_from_opset_11() {
        let a = TensorType::new(DType::F32, vec![2, 3]).unwrap();
        let b = TensorType::new(DType::F32, vec![3, 4]).unwrap();
        let f = |t| Some(Fact { ty: t, value: None });
        let e = parse(9).infer(&[f(&a), f(&b)]).unwrap_err();
        assert!(e.0.contains("required before opset 11"), "{e}");
        let y = parse(13).infer(&[f(&a), f(&b)]).unwrap();
        assert_eq!(y[0].shape, vec![2, 4]);
        let c = TensorType::new(DType::F32, vec![2, 1]).unwrap();
        assert!(parse(13).infer(&[f(&a), f(&b), f(&c)]).is_ok());
        let e = parse(6).infer(&[f(&a), f(&b), f(&c)]).unwrap_err();
        assert!(e.0.contains("does not broadcast"), "{e}");
        let c = TensorType::new(DType::F32, vec![3]).unwrap();
        assert!(parse(13).infer(&[f(&a), f(&b), f(&c)]).is_err());
    }

    #[test]
    fn integer_gemm_with_alpha() {
        let mut g = parse(13);
        g.alpha = 0.5;
        let a = Tensor::from_vec(vec![1, 2], vec![3i64, 4]).unwrap();
        let b = Tensor::from_vec(vec![2, 1], vec![1i64, 1]).unwrap();
        let c = Tensor::scalar(10i64);
        let y = g
            .eval(&[Some(&a), Some(&b), Some(&c)], &EvalCtx::default())
            .unwrap();
        assert_eq!(y[0].view::<i64>().unwrap(), &[13]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, broadcast_strides, lit, usizes, expanded, transposed, scaled};
    use crate::ir::{DType, TensorType};
    use crate::ops::{OpError, OpResult};
    impl Lower for super::Gemm {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let a = cx.view.in_ty(0)?.clone();
            let out: TensorType = cx.view.out_ty(0)?.clone();
            if a.dtype != DType::F32 {
                return Err(OpError::new("only f32 operands are lowered"));
            }
            if self.trans_a {
                return Err(OpError::new("transA=1 with a run-time A is not lowered"));
            }
            let (m, n) = (out.shape[0], out.shape[1]);
            let k = a.shape[1];
            let (ml, kl, nl) = (lit(m), lit(k), lit(n));
            // beta·C: folded into the GEMM's bias when it is a constant row, else added after.
            let c_const = cx.view.const_input(2).cloned();
            let c_row = match &c_const {
                Some(c) if c.numel() == n || c.numel() == 1 => {
                    let row = expanded(&c.clone().reshaped(vec![c.numel()])?, &[n])?;
                    Some(if self.beta != 1.0 { scaled(&row, self.beta)? } else { row })
                }
                _ => None,
            };
            let x = cx.input(0)?;
            let product = match cx.view.const_input(1) {
                Some(b) => {
                    // The weight is packed [k][n] with alpha folded in.
                    let mut bp = if self.trans_b { transposed(b)? } else { b.clone() };
                    if self.alpha != 1.0 {
                        bp = scaled(&bp, self.alpha)?;
                    }
                    let w = cx.weight(&bp);
                    let bias = match &c_row {
                        Some(t) => {
                            let b = cx.weight(t);
                            quote!(Some(#b))
                        }
                        None => quote!(None),
                    };
                    let o = cx.output(0)?;
                    quote!(rt::linalg::gemm(#x, #w, #bias, #o, #ml, #kl, #nl))
                }
                None => {
                    if self.alpha != 1.0 {
                        return Err(OpError::new("alpha != 1 with a run-time B is not lowered"));
                    }
                    let y = cx.input(1)?;
                    let o = cx.output(0)?;
                    let mm = if self.trans_b {
                        quote!(rt::linalg::matmul_bt(#x, &[], #y, &[], #o, &[], #ml, #kl, #nl))
                    } else {
                        quote!(rt::linalg::matmul(#x, &[], #y, &[], #o, &[], #ml, #kl, #nl))
                    };
                    if let Some(row) = &c_row {
                        let w = cx.weight(row);
                        let sh = usizes(&[m, n]);
                        return Ok(quote!({
                            #mm;
                            rt::elementwise::binary_inplace(rt::elementwise::BinOp::Add, #o, #w, &[0, 1], #sh, true)
                        }));
                    }
                    mm
                }
            };
            if !cx.view.has_input(2) || (c_row.is_some() && cx.view.const_input(1).is_some()) {
                return Ok(product);
            }
            // A full [m,n] (or run-time) C, added after the product.
            let c_ty = cx.view.in_ty(2)?.clone();
            let c = match c_const {
                Some(c) => {
                    let t = if self.beta != 1.0 { scaled(&c, self.beta)? } else { c };
                    cx.weight(&t)
                }
                None if self.beta == 1.0 => cx.input(2)?,
                None => return Err(OpError::new("beta != 1 with a run-time C is not lowered")),
            };
            let o = cx.output(0)?;
            let sc = usizes(&broadcast_strides(&c_ty.shape, &[m, n]));
            let sh = usizes(&[m, n]);
            Ok(quote!({
                #product;
                rt::elementwise::binary_inplace(rt::elementwise::BinOp::Add, #o, #c, #sc, #sh, true)
            }))
        }
    }
}
