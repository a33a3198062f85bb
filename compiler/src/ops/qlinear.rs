//! `QLinear` (internal, made by `quant::quantize` from a calibrated [`Linear`](super::linear)):
//! `act(dequant(quant(x) · Wq) + b) + r`, an int8 GEMM with int32 accumulation whose
//! dequantisation, bias, activation and residual run in the epilogue; output f32.
//!
//! Inputs (slots are fixed; optional ones may be absent):
//!
//! | slot | name | type | meaning |
//! |---|---|---|---|
//! | 0 | `x` | f32 `[.., K]` | the activation, quantised per tensor on entry |
//! | 1 | `w` | i8 `[K, N]`, constant | the weight, symmetric per output channel (values in -127..=127 from our quantizer; -128 is accepted) |
//! | 2 | `w_scale` | f32 `[N]` (or `[1]`: one scale for all channels), constant | `W ≈ w · w_scale[n]` |
//! | 3 | `x_scale` | f32 `[]` or `[1]`, constant, > 0 | `x ≈ (q - x_zero_point) · x_scale` |
//! | 4 | `x_zero_point` | i8 `[]` or `[1]`, constant, optional (absent = 0) | set by our quantizer for asymmetric activations (absent when symmetric); a uint8 QDQ activation maps to this by subtracting 128 from both `q` and the zero point |
//! | 5 | `b` | f32 `[N]`, constant, optional | bias, added after dequantisation |
//! | 6 | `r` | f32, the output's shape, optional | residual, added after the activation |
//! | 7 | `x_channel_scale` | f32 `[K]`, constant, > 0, optional | per-channel activation scales: column `k` of `x` is quantised with `x_scale · x_channel_scale[k]` (the f32 product); `w` then holds the weight with row `k` multiplied by `x_channel_scale[k]` (SmoothQuant-style smoothing, made by our quantizer) |
//!
//! The attribute [`QLinear::act`] is the epilogue activation (applied after the bias).
//!
//! Arithmetic, exactly as `blind_runtime::qgemm` computes it (so generated code matches this
//! reference bit for bit):
//!
//! 1. `q = clamp(round_half_even(clamp(x / x_scale, -256, 256)) + zp, -128, 127)` (a NaN
//!    becomes `-256` in the inner clamp); with `x_channel_scale`, column `k` divides by
//!    `x_scale · x_channel_scale[k]` instead;
//! 2. `acc[m, n] = Σ_k (q[m, k] - zp) · w[k, n]` in i32 (exact: `K` ≤ [`MAX_K`]);
//! 3. `y = (acc as f32) · s[n]` with `s[n] = x_scale · w_scale[n]` (one f32 product);
//! 4. `y = y + b[n]`, then `y = act(y)` (the runtime's activation functions), then `y = y + r`.

use super::common::{fact, opt_fact, opt_tensor, tensor};
use super::linear::Act;
use super::{EvalCtx, Fact, OpError, OpResult, Operator};
use crate::ir::{DType, Tensor, TensorType};

/// The largest reduction length: `255 · 128 · MAX_K` stays inside i32.
pub const MAX_K: usize = 65_536;

/// Input slots (see the module docs).
pub const X: usize = 0;
pub const W: usize = 1;
pub const W_SCALE: usize = 2;
pub const X_SCALE: usize = 3;
pub const X_ZERO_POINT: usize = 4;
pub const BIAS: usize = 5;
pub const RESIDUAL: usize = 6;
pub const X_CHANNEL_SCALE: usize = 7;
/// The number of input slots.
pub const SLOTS: usize = 8;

#[derive(Clone, Debug, PartialEq)]
pub struct QLinear {
    /// The epilogue activation, applied after the bias.
    pub act: Act,
    /// How the activation's quantisation parameters are found.
    pub rows: RowQuant,
}

/// Static (calibrated) or dynamic per-row activation quantisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RowQuant {
    /// The constant `x_scale` (and zero point, channel scales) for every row.
    #[default]
    Static,
    /// Each row of `x` gets its own scale and zero point at run time from its own range
    /// ([`blind_runtime::qgemm::row_params`]); `x_scale`, `x_zero_point` and
    /// `x_channel_scale` are absent, step 1 multiplies by the row's reciprocal,
    /// `x · (1 / s_row)`, in place of the division, and step 3 is
    /// `y = (acc as f32) · (s_row · w_scale[n])` with `acc = Σ_k (q[m, k] - zp_row) · w[k, n]`.
    Dynamic { asymmetric: bool },
    /// Each row quantised to 16 bits at run time, symmetric
    /// ([`blind_runtime::qgemm::qgemm_dynamic16`]): `s_row = max |x| / 32767` over the row's
    /// finite elements, `q = clamp(round_half_even(x · (1 / s_row)), -32767, 32767)` (a NaN
    /// becomes -32767), `acc = Σ_k q[m, k] · w[k, n]` (`K` ≤ [`MAX_K16`]), then step 3 as
    /// for [`RowQuant::Dynamic`]. The activation constants are absent.
    Dynamic16,
}

/// The largest reduction length of [`RowQuant::Dynamic16`]: `32767 · 128 · MAX_K16` stays
/// inside i32.
pub const MAX_K16: usize = blind_runtime::qgemm::MAX_K16;

/// The activation's runtime counterpart (the reference applies the same functions).
pub(crate) fn runtime_act(a: Act) -> blind_runtime::gemm::Act {
    use blind_runtime::gemm::Act as R;
    match a {
        Act::None => R::None,
        Act::Relu => R::Relu,
        Act::Gelu => R::Gelu,
        Act::GeluTanh => R::GeluTanh,
        Act::Sigmoid => R::Sigmoid,
        Act::Tanh => R::Tanh,
    }
}

/// Quantises one value (step 1 of the module docs).
pub fn quantize_value(x: f32, scale: f32, zp: i8) -> i8 {
    round_scaled(x / scale, zp)
}

/// The steps of [`quantize_value`] after the division: `v = x / scale`, or `x · (1 / s_row)`
/// for dynamic rows.
fn round_scaled(v: f32, zp: i8) -> i8 {
    // 1.5 · 2^23: adding and subtracting it rounds an |v| ≤ 2^22 to the nearest integer, ties
    // to even, in the default rounding mode.
    const MAGIC: f32 = 12_582_912.0;
    // Not `clamp`: that keeps a NaN, this maps it to -256.
    #[allow(clippy::manual_clamp)]
    let v = v.max(-256.0).min(256.0);
    let r = (v + MAGIC) - MAGIC;
    (r as i32 + zp as i32).clamp(-128, 127) as i8
}

fn scalar_of<T: crate::ir::Elem>(t: &Tensor, what: &str) -> OpResult<T> {
    match t.view::<T>() {
        Ok([v]) => Ok(*v),
        Ok(_) => Err(OpError::new(format!(
            "{what} must hold one value, found {}",
            t.ty()
        ))),
        Err(e) => Err(OpError::new(format!("{what}: {e}"))),
    }
}

/// The quantisation divisor of each input column `x_scale · x_channel_scale[k]` (step 1 with
/// per-channel scales), as the lowering stores them.
pub fn channel_divisors(x_scale: f32, channel: &[f32]) -> Vec<f32> {
    channel.iter().map(|&c| x_scale * c).collect()
}

/// The per-channel output scales `x_scale · w_scale[n]` (step 3), as the lowering stores them.
pub fn out_scales(x_scale: f32, w_scale: &[f32], n: usize) -> Vec<f32> {
    (0..n)
        .map(|j| x_scale * w_scale.get(j).or(w_scale.first()).copied().unwrap_or(0.0))
        .collect()
}

impl Operator for QLinear {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, X, "x")?;
        let w = fact(inputs, W, "w")?;
        let ws = fact(inputs, W_SCALE, "w_scale")?;
        if self.rows != RowQuant::Static {
            for (slot, what) in [
                (X_SCALE, "x_scale"),
                (X_ZERO_POINT, "x_zero_point"),
                (X_CHANNEL_SCALE, "x_channel_scale"),
            ] {
                if opt_fact(inputs, slot).is_some() {
                    return Err(OpError::new(format!(
                        "{what} must be absent with dynamic per-row quantisation"
                    )));
                }
            }
        }
        if x.ty.dtype != DType::F32 {
            return Err(OpError::new(format!("x must be f32, found {}", x.ty)));
        }
        if w.ty.dtype != DType::I8 {
            return Err(OpError::new(format!("w must be i8, found {}", w.ty)));
        }
        let (&k, rows) = x
            .ty
            .shape
            .split_last()
            .ok_or_else(|| OpError::new("x must have rank >= 1"))?;
        let [wk, n] = w.ty.shape[..] else {
            return Err(OpError::new(format!("w must be [K, N], found {}", w.ty)));
        };
        if wk != k {
            return Err(OpError::new(format!("x is {} but w is {}", x.ty, w.ty)));
        }
        if k > MAX_K {
            return Err(OpError::new(format!("K = {k} exceeds {MAX_K}")));
        }
        if self.rows == RowQuant::Dynamic16 && k > MAX_K16 {
            return Err(OpError::new(format!(
                "K = {k} exceeds {MAX_K16}, the longest product of 16-bit rows"
            )));
        }
        if ws.ty.dtype != DType::F32 || (ws.ty.numel() != n && ws.ty.numel() != 1) {
            return Err(OpError::new(format!(
                "w_scale must be f32 [N = {n}] or [1], found {}",
                ws.ty
            )));
        }
        if self.rows == RowQuant::Static {
            let xs = fact(inputs, X_SCALE, "x_scale")?;
            if xs.ty.dtype != DType::F32 || xs.ty.numel() != 1 {
                return Err(OpError::new(format!(
                    "x_scale must be one f32, found {}",
                    xs.ty
                )));
            }
            if let Some(v) = xs.value
                && !scalar_of::<f32>(v, "x_scale").is_ok_and(|s| s > 0.0 && s.is_finite())
            {
                return Err(OpError::new("x_scale must be finite and > 0"));
            }
        }
        if let Some(z) = opt_fact(inputs, X_ZERO_POINT)
            && (z.ty.dtype != DType::I8 || z.ty.numel() != 1)
        {
            return Err(OpError::new(format!(
                "x_zero_point must be one i8, found {}",
                z.ty
            )));
        }
        if let Some(c) = opt_fact(inputs, X_CHANNEL_SCALE) {
            if c.ty.dtype != DType::F32 || c.ty.numel() != k {
                return Err(OpError::new(format!(
                    "x_channel_scale must be f32 [K = {k}], found {}",
                    c.ty
                )));
            }
            if let Some(v) = c.value
                && !v
                    .view::<f32>()
                    .is_ok_and(|v| v.iter().all(|s| *s > 0.0 && s.is_finite()))
            {
                return Err(OpError::new("x_channel_scale must be finite and > 0"));
            }
        }
        if let Some(b) = opt_fact(inputs, BIAS)
            && (b.ty.dtype != DType::F32 || b.ty.numel() != n)
        {
            return Err(OpError::new(format!("bias {} does not match N = {n}", b.ty)));
        }
        let mut shape = rows.to_vec();
        shape.push(n);
        let out = TensorType::new(DType::F32, shape)?;
        if let Some(r) = opt_fact(inputs, RESIDUAL)
            && *r.ty != out
        {
            return Err(OpError::new(format!(
                "residual {} does not match the output {out}",
                r.ty
            )));
        }
        Ok(vec![out])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, X, "x")?;
        let w = tensor(inputs, W, "w")?;
        let xs: f32 = match self.rows {
            RowQuant::Static => scalar_of(tensor(inputs, X_SCALE, "x_scale")?, "x_scale")?,
            RowQuant::Dynamic { .. } | RowQuant::Dynamic16 => 1.0,
        };
        let zp: i8 = match opt_tensor(inputs, X_ZERO_POINT) {
            Some(z) => scalar_of(z, "x_zero_point")?,
            None => 0,
        };
        let ws = tensor(inputs, W_SCALE, "w_scale")?.view::<f32>()?;
        let xv = x.view::<f32>()?;
        let wv = w.view::<i8>()?;
        let [k, n] = w.shape()[..] else {
            return Err(OpError::new("w must be [K, N]"));
        };
        if k == 0 || xv.len() % k != 0 || wv.len() != k * n {
            return Err(OpError::new("x and w do not agree on K"));
        }
        let m = xv.len() / k;
        let scales = out_scales(xs, ws, n);
        let bias = opt_tensor(inputs, BIAS).map(|b| b.view::<f32>()).transpose()?;
        let residual = opt_tensor(inputs, RESIDUAL)
            .map(|r| r.view::<f32>())
            .transpose()?;
        let div = match opt_tensor(inputs, X_CHANNEL_SCALE) {
            Some(c) => {
                let c = c.view::<f32>()?;
                if c.len() != k {
                    return Err(OpError::new("x_channel_scale does not match K"));
                }
                channel_divisors(xs, c)
            }
            None => vec![xs; k],
        };
        // Per row: the quantised row (minus its zero point) and the row's scale (1 when
        // static: `scales` then holds x_scale · w_scale).
        let mut q = vec![0i32; m * k];
        let mut row_scale = vec![1.0f32; m];
        for (i, (row, qr)) in xv.chunks_exact(k).zip(q.chunks_exact_mut(k)).enumerate() {
            let zp = match self.rows {
                RowQuant::Static => zp,
                RowQuant::Dynamic { asymmetric } => {
                    let (s, z) = blind_runtime::qgemm::row_params(row, asymmetric);
                    row_scale[i] = s;
                    z
                }
                RowQuant::Dynamic16 => {
                    row_scale[i] = blind_runtime::qgemm::row_scale16(row);
                    0
                }
            };
            let inv = 1.0 / row_scale[i];
            for (kk, (o, &v)) in qr.iter_mut().zip(row).enumerate() {
                *o = match self.rows {
                    RowQuant::Static => quantize_value(v, div[kk], zp) as i32 - zp as i32,
                    RowQuant::Dynamic { .. } => round_scaled(v * inv, zp) as i32 - zp as i32,
                    RowQuant::Dynamic16 => blind_runtime::qgemm::quantize16(v, inv) as i32,
                };
            }
        }
        let scales = match self.rows {
            RowQuant::Static => scales,
            RowQuant::Dynamic { .. } | RowQuant::Dynamic16 => out_scales(1.0, ws, n),
        };
        let mut y = vec![0.0f32; m * n];
        let mut acc = vec![0i32; n];
        for i in 0..m {
            // Row by row over k: wrapping i32 sums do not depend on the order.
            acc.fill(0);
            for (kk, &qv) in q[i * k..(i + 1) * k].iter().enumerate() {
                for (a, &wj) in acc.iter_mut().zip(&wv[kk * n..(kk + 1) * n]) {
                    *a = a.wrapping_add(qv.wrapping_mul(wj as i32));
                }
            }
            let row = &mut y[i * n..(i + 1) * n];
            for (j, out) in row.iter_mut().enumerate() {
                let mut v = match self.rows {
                    RowQuant::Static => acc[j] as f32 * scales[j],
                    RowQuant::Dynamic { .. } | RowQuant::Dynamic16 => {
                        acc[j] as f32 * (row_scale[i] * scales[j])
                    }
                };
                if let Some(b) = bias {
                    v += b[j];
                }
                *out = v;
            }
            runtime_act(self.act).apply_slice(row);
            if let Some(r) = residual {
                for (o, &rv) in row.iter_mut().zip(&r[i * n..(i + 1) * n]) {
                    *o += rv;
                }
            }
        }
        let mut shape = x.shape().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = n;
        }
        Ok(vec![Tensor::from_vec(shape, y)?])
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let (Some(Some(x)), Some(o)) = (inputs.first(), outputs.first()) else {
            return 0;
        };
        let k = x.shape.last().copied().unwrap_or(0) as u64;
        let mn = o.numel() as u64;
        let extra = 1
            + inputs.get(BIAS).is_some_and(|b| b.is_some()) as u64
            + (self.act != Act::None) as u64
            + inputs.get(RESIDUAL).is_some_and(|r| r.is_some()) as u64;
        2 * mn * k + extra * mn
    }
}

/// Lowering: one `rt::qgemm::qgemm` call (`qgemm_channels` with per-channel scales,
/// `qgemm_dynamic` with dynamic rows, `qgemm_dynamic16` with 16-bit ones). The weight is
/// packed at compile time (`rt::qgemm::pack_b`), with its zero-point correction (dynamic: its
/// column sums; 16-bit rows: none) and the combined output scales (dynamic: the weight's)
/// stored next to it; the activation's quantised rows go to a u8 scratch buffer (16-bit rows:
/// two bytes each; dynamic: each row's parameters to an f32 one).
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::{
        Act, BIAS, RESIDUAL, RowQuant, W, W_SCALE, X, X_CHANNEL_SCALE, X_SCALE, X_ZERO_POINT,
        channel_divisors, out_scales, scalar_of,
    };
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, f32_lit, lit};
    use crate::ir::{DType, Tensor};
    use crate::ops::{OpError, OpResult};
    use blind_runtime::qgemm;

    fn dims(n: &NodeView) -> OpResult<(usize, usize, usize)> {
        let w = n.in_ty(W)?;
        let (k, nn) = (w.shape[0], w.shape[1]);
        let m = n.out_ty(0)?.numel() / nn.max(1);
        Ok((m, k, nn))
    }

    impl Lower for super::QLinear {
        fn rule(&self, n: &NodeView) -> Rule {
            if n.has_input(RESIDUAL) && n.const_input(RESIDUAL).is_none() {
                Rule::InPlace(RESIDUAL)
            } else {
                Rule::Kernel
            }
        }

        fn scratch(&self, n: &NodeView) -> Vec<(DType, usize)> {
            match (dims(n), self.rows) {
                (Ok((m, k, _)), RowQuant::Static) => vec![(DType::U8, qgemm::scratch_len(m, k))],
                (Ok((m, k, _)), RowQuant::Dynamic { .. }) => vec![
                    (DType::U8, qgemm::scratch_len(m, k)),
                    (DType::F32, qgemm::row_params_len(m)),
                ],
                (Ok((m, k, _)), RowQuant::Dynamic16) => vec![
                    (DType::U8, qgemm::scratch16_len(m, k)),
                    (DType::F32, qgemm::row_params_len(m)),
                ],
                (Err(_), _) => Vec::new(),
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let konst = |cx: &LowerCx, i: usize, what: &str| {
                cx.view
                    .const_input(i)
                    .cloned()
                    .ok_or_else(|| OpError::new(format!("{what} must be a constant")))
            };
            let w = konst(cx, W, "w")?;
            let ws = konst(cx, W_SCALE, "w_scale")?;
            let xs: f32 = match self.rows {
                RowQuant::Static => scalar_of(&konst(cx, X_SCALE, "x_scale")?, "x_scale")?,
                RowQuant::Dynamic { .. } | RowQuant::Dynamic16 => 1.0,
            };
            let zp: i8 = match cx.view.has_input(X_ZERO_POINT) {
                true => scalar_of(&konst(cx, X_ZERO_POINT, "x_zero_point")?, "x_zero_point")?,
                false => 0,
            };
            if cx.view.has_input(BIAS) && cx.view.const_input(BIAS).is_none() {
                return Err(OpError::new("bias must be a constant"));
            }
            let (m, k, n) = dims(&cx.view)?;
            let mut packed = vec![0i8; qgemm::packed_len(k, n)];
            qgemm::pack_b(w.view::<i8>()?, k, n, &mut packed);
            // The zero-point correction (dynamic rows: the column sums); symmetric 16-bit rows
            // have no zero point to correct.
            let wv = w.view::<i8>()?;
            let corr = (self.rows != RowQuant::Dynamic16).then(|| {
                let mut c = vec![0i32; qgemm::corr_len(n)];
                match self.rows {
                    RowQuant::Static => qgemm::zero_point_correction(wv, k, n, zp, &mut c),
                    _ => qgemm::column_sums(wv, k, n, &mut c),
                }
                c
            });
            let mut scales = out_scales(xs, ws.view::<f32>()?, n);
            scales.resize(qgemm::corr_len(n), 0.0);
            let packed = Tensor::from_vec(vec![packed.len()], packed)?;
            let corr = corr.map(|c| Tensor::from_vec(vec![c.len()], c)).transpose()?;
            let scales = Tensor::from_vec(vec![scales.len()], scales)?;
            let x = cx.input(X)?;
            let wp = cx.weight(&packed);
            let wc = corr.map(|c| cx.weight(&c));
            let sc = cx.weight(&scales);
            let bias = cx.opt_input(BIAS)?;
            let act = match self.act {
                Act::None => quote!(None),
                Act::Relu => quote!(Relu),
                Act::Gelu => quote!(Gelu),
                Act::GeluTanh => quote!(GeluTanh),
                Act::Sigmoid => quote!(Sigmoid),
                Act::Tanh => quote!(Tanh),
            };
            let (residual, accumulate) = match cx.inplace() {
                Some(RESIDUAL) => (quote!(None), true),
                _ => (cx.opt_input(RESIDUAL)?, false),
            };
            let ep = quote!(rt::qgemm::QEpilogue {
                scale: #sc,
                bias: #bias,
                act: rt::gemm::Act::#act,
                residual: #residual,
                accumulate: #accumulate,
            });
            let (ml, kl, nl) = (lit(m), lit(k), lit(n));
            if self.rows != RowQuant::Static {
                let s = cx.scratch(0)?;
                let rows = cx.scratch(1)?;
                let o = cx.output(0)?;
                return Ok(match (self.rows, wc) {
                    (RowQuant::Dynamic { asymmetric }, Some(wc)) => quote!(rt::qgemm::qgemm_dynamic(
                        #x, #ml, #kl, #asymmetric, #wp, #wc, #nl,
                        #ep,
                        #s,
                        #rows,
                        #o
                    )),
                    _ => quote!(rt::qgemm::qgemm_dynamic16(
                        #x, #ml, #kl, #wp, #nl,
                        #ep,
                        #s,
                        #rows,
                        #o
                    )),
                });
            }
            let wc = wc.ok_or_else(|| OpError::new("static rows need a zero-point correction"))?;
            // Per-channel divisors go to the weight blob; one scale is a literal.
            let (kernel, xsl) = match cx.view.has_input(X_CHANNEL_SCALE) {
                true => {
                    let c = konst(cx, X_CHANNEL_SCALE, "x_channel_scale")?;
                    let d = channel_divisors(xs, c.view::<f32>()?);
                    let d = Tensor::from_vec(vec![d.len()], d)?;
                    (quote!(qgemm_channels), cx.weight(&d))
                }
                false => (quote!(qgemm), f32_lit(xs)),
            };
            let s = cx.scratch(0)?;
            let o = cx.output(0)?;
            let zpl = proc_macro2::Literal::i8_suffixed(zp);
            Ok(quote!(rt::qgemm::#kernel(
                #x, #ml, #kl, #xsl, #zpl, #wp, #wc, #nl,
                #ep,
                #s,
                #o
            )))
        }
    }
}
