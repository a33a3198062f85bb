//! `Attention` (opsets 23 to 25): scaled dot-product attention, following the ONNX reference
//! implementation (`onnx/reference/ops/op_attention.py`).
//!
//! `Q`, `K`, `V` are 4-D `[batch, heads, seq, head_size]`, or 3-D `[batch, seq, heads *
//! head_size]` with the `q_num_heads` / `kv_num_heads` attributes. Grouped-query attention: `K`
//! and `V` have `kv_num_heads` heads, a divisor of `q_num_heads`; query head `h` reads kv head
//! `h / (q_num_heads / kv_num_heads)`. `past_key` / `past_value` are concatenated in front of
//! `K` / `V` along the sequence axis and returned as `present_key` / `present_value`.
//!
//! Per query row the additive bias is built from `attn_mask` (bool: false gives -inf; float:
//! added; a last dimension shorter than the total kv length is padded with -inf), then the
//! causal frontier (`is_causal`: key `j` is visible to query `i` iff `j <= i + offset`, with
//! `offset` the past length, `nonpad_kv_seqlen[b] - q_len` for an external cache, or 0), then
//! the sliding window (opset 25), then the padding of `nonpad_kv_seqlen` (opset 24). Scores are
//! `(Q * sqrt(scale)) @ (K * sqrt(scale))ᵀ`, soft-capped (`softcap * tanh(x / softcap)`) before
//! the bias is added; the softmax (in `softmax_precision` when given) maps an all `-inf` row to
//! zeros, and rows whose bias is entirely `-inf` are zeroed. Output 3 (`qk_matmul_output`) is
//! the raw product (mode 0), after the softcap (1), after the bias (2) or the probabilities (3).

use super::common::{FLOATS, broadcast_index, check_dtype, fact, opt_fact, opt_tensor, tensor};
use super::matmul::Float;
use super::softmax::nan_max;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::ir::{DType, Elem, ShapeDisplay, Tensor, TensorType, numel};

/// K and V match Q's batch, or (the compiler's extension, which the `broadcast` rewrite makes;
/// ONNX models never have it) both have a batch of 1 that every query batch entry reads, when
/// there is no past key/value.
fn kv_batch_ok(batch: usize, kb: usize, vb: usize, past: bool) -> bool {
    (kb == batch && vb == batch) || (kb == 1 && vb == 1 && !past)
}

/// `t` [1, ...] repeated `batch` times along axis 0.
fn repeat_batch(t: &Tensor, batch: usize) -> OpResult<Tensor> {
    let mut shape = t.shape().to_vec();
    shape[0] = batch;
    let raw = t.data().to_le_bytes();
    let data = crate::ir::Data::from_le_bytes(t.dtype(), &raw.repeat(batch))?;
    Ok(Tensor::new(shape, data)?)
}

#[derive(Clone, Debug, PartialEq)]
pub struct Attention {
    pub is_causal: bool,
    pub scale: Option<f32>,
    pub q_num_heads: Option<usize>,
    pub kv_num_heads: Option<usize>,
    /// The softmax's element type when `softmax_precision` is given.
    pub softmax_precision: Option<DType>,
    pub softcap: f32,
    pub qk_matmul_output_mode: u8,
    /// -1: unbounded (opset 25).
    pub left_window_size: i64,
    pub right_window_size: i64,
    /// Opset >= 25 forbids the head-count attributes with 4-D inputs.
    pub strict_heads: bool,
    /// Not ONNX (set by the `qkv` rewrite): Q, K and V are the column blocks `[Eq | Ek | Ev]`
    /// of input 0, a 3-D `[B, L, Eq + Ek + Ev]` tensor (one merged projection); inputs 1 and 2
    /// are absent. Every rule below reads the three blocks as the Q, K and V it describes.
    pub packed_qkv: Option<[usize; 3]>,
}

fn positive(ctx: &ParseCtx, name: &str) -> OpResult<Option<usize>> {
    match ctx.attrs.int(name)? {
        None => Ok(None),
        Some(v) if v > 0 => Ok(Some(v as usize)),
        Some(v) => Err(OpError::new(format!(
            "attribute '{name}'={v} must be positive"
        ))),
    }
}

impl ParseOp for Attention {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let a = ctx.attrs;
        if ctx.opset < 23 {
            return Err(OpError::new(format!(
                "Attention needs opset >= 23 (the model imports opset {})",
                ctx.opset
            )));
        }
        if ctx.opset < 24 && ctx.n_inputs > 6 {
            return Err(OpError::new("input 'nonpad_kv_seqlen' needs opset >= 24"));
        }
        let is_causal = match a.int_or("is_causal", 0)? {
            0 => false,
            1 => true,
            v => {
                return Err(OpError::new(format!(
                    "attribute 'is_causal'={v} must be 0 or 1"
                )));
            }
        };
        let softmax_precision = match a.int("softmax_precision")? {
            None => None,
            Some(1) => Some(DType::F32),
            Some(11) => Some(DType::F64),
            Some(v @ (10 | 16)) => {
                return Err(OpError::new(format!(
                    "attribute 'softmax_precision'={v} ({}) is not supported (supported: 1, 11)",
                    if v == 10 { "FLOAT16" } else { "BFLOAT16" }
                )));
            }
            Some(v) => {
                return Err(OpError::new(format!(
                    "attribute 'softmax_precision'={v} is not one of 1, 10, 11, 16"
                )));
            }
        };
        let softcap = a.float_or("softcap", 0.0)?;
        if softcap.is_nan() || softcap < 0.0 {
            return Err(OpError::new(format!(
                "attribute 'softcap'={softcap} must be >= 0"
            )));
        }
        let qk_matmul_output_mode = match a.int_or("qk_matmul_output_mode", 0)? {
            v @ 0..=3 => v as u8,
            v => {
                return Err(OpError::new(format!(
                    "attribute 'qk_matmul_output_mode'={v} must be 0, 1, 2 or 3"
                )));
            }
        };
        let (mut left, mut right) = (-1, -1);
        if ctx.opset >= 25 {
            left = a.int_or("left_window_size", -1)?;
            right = a.int_or("right_window_size", -1)?;
            for (name, v) in [("left_window_size", left), ("right_window_size", right)] {
                if v < -1 {
                    return Err(OpError::new(format!(
                        "attribute '{name}'={v} must be -1 or nonnegative"
                    )));
                }
            }
        }
        Ok(Attention {
            is_causal,
            scale: a.float("scale")?,
            q_num_heads: positive(ctx, "q_num_heads")?,
            kv_num_heads: positive(ctx, "kv_num_heads")?,
            softmax_precision,
            softcap,
            qk_matmul_output_mode,
            left_window_size: left,
            right_window_size: right,
            strict_heads: ctx.opset >= 25,
            packed_qkv: None,
        })
    }
}

/// Sizes of one evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Geo {
    batch: usize,
    hq: usize,
    hkv: usize,
    lq: usize,
    lkv: usize,
    past: usize,
    /// Total kv length: `past + lkv`.
    lt: usize,
    d: usize,
    dv: usize,
    three_d: bool,
}

/// Shapes of the inputs, `None` where omitted.
struct Shapes<'a> {
    q: &'a [usize],
    k: &'a [usize],
    v: &'a [usize],
    mask: Option<&'a [usize]>,
    past_k: Option<&'a [usize]>,
    past_v: Option<&'a [usize]>,
    nonpad: Option<&'a [usize]>,
}

fn shape_err(what: &str, s: &[usize], want: &str) -> OpError {
    OpError::new(format!(
        "input '{what}' has shape {}, expected {want}",
        ShapeDisplay(s)
    ))
}

impl Attention {
    fn geometry(&self, s: &Shapes) -> OpResult<Geo> {
        let rank = s.q.len();
        if rank != 3 && rank != 4 {
            return Err(shape_err("Q", s.q, "rank 3 or 4"));
        }
        for (what, t) in [("K", s.k), ("V", s.v)] {
            if t.len() != rank {
                return Err(shape_err(what, t, &format!("rank {rank} like Q")));
            }
        }
        let (batch, hq, lq, d, hkv, lkv, dk, lv, dv);
        if rank == 3 {
            let (Some(nq), Some(nkv)) = (self.q_num_heads, self.kv_num_heads) else {
                return Err(OpError::new(
                    "3-D inputs need the attributes 'q_num_heads' and 'kv_num_heads'",
                ));
            };
            let split = |what: &str, t: &[usize], heads: usize| {
                if !t[2].is_multiple_of(heads) {
                    Err(OpError::new(format!(
                        "input '{what}' has hidden size {}, not a multiple of {heads} heads",
                        t[2]
                    )))
                } else {
                    Ok(t[2] / heads)
                }
            };
            (batch, lq, hq, hkv) = (s.q[0], s.q[1], nq, nkv);
            d = split("Q", s.q, nq)?;
            dk = split("K", s.k, nkv)?;
            dv = split("V", s.v, nkv)?;
            (lkv, lv) = (s.k[1], s.v[1]);
            if !kv_batch_ok(batch, s.k[0], s.v[0], s.past_k.is_some()) {
                return Err(OpError::new(format!(
                    "Q, K and V have batch sizes {}, {} and {}",
                    batch, s.k[0], s.v[0]
                )));
            }
        } else {
            if self.strict_heads && (self.q_num_heads.is_some() || self.kv_num_heads.is_some()) {
                return Err(OpError::new(
                    "attributes 'q_num_heads' and 'kv_num_heads' must not be given for 4-D inputs",
                ));
            }
            (batch, hq, lq, d) = (s.q[0], s.q[1], s.q[2], s.q[3]);
            (hkv, lkv, dk) = (s.k[1], s.k[2], s.k[3]);
            (lv, dv) = (s.v[2], s.v[3]);
            if !kv_batch_ok(batch, s.k[0], s.v[0], s.past_k.is_some()) {
                return Err(OpError::new(format!(
                    "Q, K and V have batch sizes {}, {} and {}",
                    batch, s.k[0], s.v[0]
                )));
            }
            if s.v[1] != hkv {
                return Err(OpError::new(format!(
                    "K has {hkv} heads but V has {}",
                    s.v[1]
                )));
            }
            for (name, attr, got) in [
                ("q_num_heads", self.q_num_heads, hq),
                ("kv_num_heads", self.kv_num_heads, hkv),
            ] {
                if let Some(n) = attr
                    && n != got
                {
                    return Err(OpError::new(format!(
                        "attribute '{name}'={n} but the 4-D input has {got} heads"
                    )));
                }
            }
        }
        if dk != d {
            return Err(OpError::new(format!("Q has head size {d} but K has {dk}")));
        }
        if lv != lkv {
            return Err(OpError::new(format!(
                "K has sequence length {lkv} but V has {lv}"
            )));
        }
        if hkv == 0 || !hq.is_multiple_of(hkv) {
            return Err(OpError::new(format!(
                "q_num_heads ({hq}) must be a multiple of kv_num_heads ({hkv})"
            )));
        }
        let past = match (s.past_k, s.past_v) {
            (None, None) => 0,
            (Some(pk), Some(pv)) => {
                let p = pk.get(2).copied().unwrap_or(0);
                if pk != [batch, hkv, p, d] {
                    return Err(shape_err(
                        "past_key",
                        pk,
                        &format!("[{batch},{hkv},past,{d}]"),
                    ));
                }
                if pv != [batch, hkv, p, dv] {
                    return Err(shape_err(
                        "past_value",
                        pv,
                        &format!("[{batch},{hkv},{p},{dv}]"),
                    ));
                }
                p
            }
            _ => {
                return Err(OpError::new(
                    "past_key and past_value must be given together",
                ));
            }
        };
        if let Some(n) = s.nonpad {
            if past > 0 || s.past_k.is_some() {
                return Err(OpError::new(
                    "nonpad_kv_seqlen cannot be combined with past_key / past_value",
                ));
            }
            if n != [batch] {
                return Err(shape_err("nonpad_kv_seqlen", n, &format!("[{batch}]")));
            }
        }
        let lt = past
            .checked_add(lkv)
            .ok_or_else(|| OpError::new("total sequence length overflows"))?;
        if lt == 0 {
            return Err(OpError::new("the total kv sequence length is 0"));
        }
        if let Some(m) = s.mask {
            let target = [batch, hq, lq, lt];
            let ok = !m.is_empty()
                && m.len() <= 4
                && m[m.len() - 1] <= lt
                && m[..m.len() - 1]
                    .iter()
                    .rev()
                    .zip(target[..3].iter().rev())
                    .all(|(&x, &t)| x == 1 || x == t);
            if !ok {
                return Err(shape_err(
                    "attn_mask",
                    m,
                    &format!(
                        "a shape of rank 1 to 4 that broadcasts to {} (the last dimension may be shorter)",
                        ShapeDisplay(&target)
                    ),
                ));
            }
        }
        for dims in [
            [batch, hq, lq, d],
            [batch, hkv, lt, dv],
            [batch, hq, lq, lt],
        ] {
            numel(&dims)?;
        }
        Ok(Geo {
            batch,
            hq,
            hkv,
            lq,
            lkv,
            past,
            lt,
            d,
            dv,
            three_d: rank == 3,
        })
    }

    fn output_types(&self, g: Geo, dtype: DType) -> OpResult<Vec<TensorType>> {
        let y = if g.three_d {
            let hidden =
                g.hq.checked_mul(g.dv)
                    .ok_or_else(|| OpError::new("output hidden size overflows"))?;
            vec![g.batch, g.lq, hidden]
        } else {
            vec![g.batch, g.hq, g.lq, g.dv]
        };
        Ok(vec![
            TensorType::new(dtype, y)?,
            TensorType::new(dtype, vec![g.batch, g.hkv, g.lt, g.d])?,
            TensorType::new(dtype, vec![g.batch, g.hkv, g.lt, g.dv])?,
            TensorType::new(dtype, vec![g.batch, g.hq, g.lq, g.lt])?,
        ])
    }

    fn windowed(&self) -> bool {
        self.left_window_size >= 0 || self.right_window_size >= 0
    }

    fn compute<T: Float>(&self, inputs: &[Option<&Tensor>], wide: bool) -> OpResult<Vec<Tensor>> {
        let q = tensor(inputs, 0, "Q")?;
        let k = tensor(inputs, 1, "K")?;
        let v = tensor(inputs, 2, "V")?;
        let mask = opt_tensor(inputs, 3);
        let past_k = opt_tensor(inputs, 4);
        let past_v = opt_tensor(inputs, 5);
        let nonpad = opt_tensor(inputs, 6);
        let g = self.geometry(&Shapes {
            q: q.shape(),
            k: k.shape(),
            v: v.shape(),
            mask: mask.map(|t| t.shape()),
            past_k: past_k.map(|t| t.shape()),
            past_v: past_v.map(|t| t.shape()),
            nonpad: nonpad.map(|t| t.shape()),
        })?;
        let types = self.output_types(g, q.dtype())?;
        let Geo {
            batch,
            hq,
            hkv,
            lq,
            lkv,
            past,
            lt,
            d,
            dv,
            three_d,
        } = g;

        // Q as [B, Hq, Lq, d] and the present key / value as [B, Hkv, Lt, d | dv].
        let to4 = |t: &Tensor, heads: usize, len: usize, hd: usize| -> OpResult<Vec<T>> {
            let src = t.view::<T>()?;
            if !three_d {
                return Ok(src.to_vec());
            }
            let mut out = Vec::with_capacity(src.len());
            for b in 0..batch {
                for h in 0..heads {
                    for i in 0..len {
                        let at = (b * len + i) * heads * hd + h * hd;
                        out.extend_from_slice(&src[at..at + hd]);
                    }
                }
            }
            Ok(out)
        };
        let q4 = to4(q, hq, lq, d)?;
        let k4 = to4(k, hkv, lkv, d)?;
        let v4 = to4(v, hkv, lkv, dv)?;
        let present = |past: Option<&Tensor>, cur: &[T], hd: usize| -> OpResult<Vec<T>> {
            let Some(p) = past else {
                return Ok(cur.to_vec());
            };
            let pv = p.view::<T>()?;
            let plen = g.past;
            let mut out = Vec::with_capacity(pv.len() + cur.len());
            for bh in 0..batch * hkv {
                out.extend_from_slice(&pv[bh * plen * hd..(bh + 1) * plen * hd]);
                out.extend_from_slice(&cur[bh * lkv * hd..(bh + 1) * lkv * hd]);
            }
            Ok(out)
        };
        let kp = present(past_k, &k4, d)?;
        let vp = present(past_v, &v4, dv)?;

        let scale = self
            .scale
            .map_or(1.0 / (d as f64).sqrt(), |s| s as f64)
            .sqrt();
        let scale = T::from_f64(scale);
        let qs: Vec<T> = q4.iter().map(|&x| x * scale).collect();
        let ks: Vec<T> = kp.iter().map(|&x| x * scale).collect();

        let neg_inf = T::NEG_INF;
        // The mask, padded to Lt and mapped to the full [B, Hq, Lq, Lt] score shape.
        let full = [batch, hq, lq, lt];
        let mask = match mask {
            None => None,
            Some(m) => {
                let shape = m.shape();
                let last = shape[shape.len() - 1];
                let rows: usize = shape[..shape.len() - 1].iter().product();
                let mut padded = Vec::with_capacity(numel(&[rows, lt])?);
                let values: Vec<T> = match m.dtype() {
                    DType::Bool => m
                        .view::<bool>()?
                        .iter()
                        .map(|&b| if b { T::ZERO } else { neg_inf })
                        .collect(),
                    _ => m.view::<T>()?.to_vec(),
                };
                for r in 0..rows {
                    padded.extend_from_slice(&values[r * last..(r + 1) * last]);
                    padded.resize((r + 1) * lt, neg_inf);
                }
                let mut pshape = shape.to_vec();
                let n = pshape.len();
                pshape[n - 1] = lt;
                Some((padded, broadcast_index(&pshape, &full)))
            }
        };
        let nonpad: Option<Vec<i64>> = nonpad.map(|t| t.to_i64_vec()).transpose()?;
        // The causal / window offset of batch entry `b`.
        let offset = |b: usize| -> i128 {
            match &nonpad {
                Some(n) if past_k.is_none() => n[b] as i128 - lq as i128,
                _ => past as i128,
            }
        };

        let reps = hq / hkv;
        let qk_shape_n = numel(&full)?;
        let mut qk_out = Vec::with_capacity(qk_shape_n);
        let mut y4 = Vec::with_capacity(numel(&[batch, hq, lq, dv])?);
        let mut bias = vec![T::ZERO; lt];
        let mut scores = vec![T::ZERO; lt];
        let mut probs = vec![T::ZERO; lt];
        let softcap = (self.softcap > 0.0).then(|| T::from_f64(self.softcap as f64));
        for b in 0..batch {
            let off = offset(b);
            for h in 0..hq {
                let hk = h / reps;
                for i in 0..lq {
                    let row = ((b * hq + h) * lq + i) * lt;
                    for (j, bj) in bias.iter_mut().enumerate() {
                        let mut x = match &mask {
                            Some((m, idx)) => m[idx[row + j]],
                            None => T::ZERO,
                        };
                        let pos = i as i128 + off - j as i128;
                        if self.is_causal {
                            x = x + if pos >= 0 { T::ZERO } else { neg_inf };
                        }
                        if self.windowed() {
                            let l = self.left_window_size;
                            let r = self.right_window_size;
                            let ok = (l < 0 || pos <= l as i128) && (r < 0 || -pos <= r as i128);
                            x = x + if ok { T::ZERO } else { neg_inf };
                        }
                        if let Some(n) = &nonpad {
                            x = x + if (j as i128) < n[b] as i128 {
                                T::ZERO
                            } else {
                                neg_inf
                            };
                        }
                        *bj = x;
                    }
                    let all_masked = bias.iter().all(|&x| x == neg_inf);
                    let qrow = &qs[((b * hq + h) * lq + i) * d..][..d];
                    for (j, s) in scores.iter_mut().enumerate() {
                        let krow = &ks[((b * hkv + hk) * lt + j) * d..][..d];
                        let raw = T::dot(d, wide, |p| (qrow[p], krow[p]));
                        if self.qk_matmul_output_mode == 0 {
                            qk_out.push(raw);
                        }
                        let capped = match softcap {
                            Some(c) => (raw / c).tanh() * c,
                            None => raw,
                        };
                        if self.qk_matmul_output_mode == 1 {
                            qk_out.push(capped);
                        }
                        *s = capped + bias[j];
                        if self.qk_matmul_output_mode == 2 {
                            qk_out.push(*s);
                        }
                    }
                    match self.softmax_precision {
                        Some(DType::F32) => softmax_row::<T, f32>(&scores, &mut probs, wide),
                        Some(DType::F64) => softmax_row::<T, f64>(&scores, &mut probs, wide),
                        _ => softmax_row::<T, T>(&scores, &mut probs, wide),
                    }
                    if all_masked {
                        probs.fill(T::ZERO);
                    }
                    if self.qk_matmul_output_mode == 3 {
                        qk_out.extend_from_slice(&probs);
                    }
                    let vbase = (b * hkv + hk) * lt * dv;
                    for c in 0..dv {
                        y4.push(T::dot(lt, wide, |j| (probs[j], vp[vbase + j * dv + c])));
                    }
                }
            }
        }
        let y = if three_d {
            let mut y3 = Vec::with_capacity(y4.len());
            for b in 0..batch {
                for i in 0..lq {
                    for h in 0..hq {
                        let at = ((b * hq + h) * lq + i) * dv;
                        y3.extend_from_slice(&y4[at..at + dv]);
                    }
                }
            }
            y3
        } else {
            y4
        };
        let mut types = types.into_iter();
        let mut next = |data: Vec<T>| -> OpResult<Tensor> {
            let ty = types
                .next()
                .ok_or_else(|| OpError::new("internal: missing output type"))?;
            Ok(Tensor::from_vec(ty.shape, data)?)
        };
        Ok(vec![next(y)?, next(kp)?, next(vp)?, next(qk_out)?])
    }
}

/// The reference's softmax of one row, computed in `P`: an all `-inf` row gives zeros.
fn softmax_row<T: Float, P: Float>(x: &[T], out: &mut [T], wide: bool) {
    let xp: Vec<P> = x.iter().map(|&v| P::from_f64(v.to_f64())).collect();
    let m = nan_max(xp.iter().copied());
    let m = if m == P::NEG_INF { P::ZERO } else { m };
    let e: Vec<P> = xp.iter().map(|&v| (v - m).exp()).collect();
    let s = super::matmul::sum(e.len(), wide, |j| e[j]);
    let s = if s == P::ZERO { P::ONE } else { s };
    for (o, &v) in out.iter_mut().zip(&e) {
        *o = T::from_f64((v / s).to_f64());
    }
}

impl Attention {
    /// The Q, K, V types of a packed input `[B, L, Eq + Ek + Ev]` (see [`Attention::packed_qkv`]).
    fn unpacked_types(widths: [usize; 3], t: &TensorType) -> OpResult<[TensorType; 3]> {
        match t.shape[..] {
            [b, l, w] if widths.iter().sum::<usize>() == w => {
                let ty = |e: usize| TensorType::new(t.dtype, vec![b, l, e]);
                Ok([ty(widths[0])?, ty(widths[1])?, ty(widths[2])?])
            }
            _ => Err(OpError::new(format!(
                "packed Q|K|V input {t} is not [B, L, {}]",
                widths.iter().sum::<usize>()
            ))),
        }
    }

    /// Columns `[o, o + e)` of every row of a 3-D tensor `[B, L, W]`.
    fn columns(t: &Tensor, o: usize, e: usize) -> OpResult<Tensor> {
        fn cols<T: Elem>(t: &Tensor, o: usize, e: usize) -> OpResult<Tensor> {
            let err = |e: String| OpError::new(e);
            let &[b, l, w] = t.shape() else {
                return Err(OpError::new("packed Q|K|V input must be 3-D"));
            };
            let x = t.view::<T>().map_err(err)?;
            let out: Vec<T> = x
                .chunks_exact(w.max(1))
                .flat_map(|r| r.get(o..o + e).unwrap_or_default())
                .copied()
                .collect();
            Tensor::from_vec(vec![b, l, e], out).map_err(err)
        }
        match t.dtype() {
            DType::F32 => cols::<f32>(t, o, e),
            DType::F64 => cols::<f64>(t, o, e),
            d => Err(OpError::new(format!(
                "input 'Q' has type {d}; supported: f32, f64"
            ))),
        }
    }

    fn unpacked(&self) -> Attention {
        Attention {
            packed_qkv: None,
            ..self.clone()
        }
    }
}

impl Operator for Attention {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        if let Some(widths) = self.packed_qkv {
            let p = fact(inputs, 0, "Q|K|V")?;
            if inputs.get(1).is_some_and(Option::is_some) || inputs.get(2).is_some_and(Option::is_some) {
                return Err(OpError::new("packed Q|K|V: inputs 'K' and 'V' must be absent"));
            }
            let tys = Self::unpacked_types(widths, p.ty)?;
            let mut args: Vec<Option<Fact>> = inputs.to_vec();
            for (i, ty) in tys.iter().enumerate() {
                args[i] = Some(Fact { ty, value: None });
            }
            return self.unpacked().infer(&args);
        }
        let q = fact(inputs, 0, "Q")?;
        let k = fact(inputs, 1, "K")?;
        let v = fact(inputs, 2, "V")?;
        check_dtype(q.ty.dtype, FLOATS, "Q")?;
        let mask = opt_fact(inputs, 3);
        let past_k = opt_fact(inputs, 4);
        let past_v = opt_fact(inputs, 5);
        let nonpad = opt_fact(inputs, 6);
        for (what, f) in [
            ("K", Some(k)),
            ("V", Some(v)),
            ("past_key", past_k),
            ("past_value", past_v),
        ] {
            if let Some(f) = f
                && f.ty.dtype != q.ty.dtype
            {
                return Err(OpError::new(format!(
                    "input '{what}' has type {}, Q has {} (mixed types are not supported)",
                    f.ty.dtype, q.ty.dtype
                )));
            }
        }
        if let Some(m) = mask
            && m.ty.dtype != DType::Bool
            && m.ty.dtype != q.ty.dtype
        {
            return Err(OpError::new(format!(
                "input 'attn_mask' has type {}; it must be bool or Q's type {}",
                m.ty.dtype, q.ty.dtype
            )));
        }
        if let Some(n) = nonpad {
            check_dtype(n.ty.dtype, &[DType::I64], "nonpad_kv_seqlen")?;
        }
        let g = self.geometry(&Shapes {
            q: &q.ty.shape,
            k: &k.ty.shape,
            v: &v.ty.shape,
            mask: mask.map(|f| f.ty.shape.as_slice()),
            past_k: past_k.map(|f| f.ty.shape.as_slice()),
            past_v: past_v.map(|f| f.ty.shape.as_slice()),
            nonpad: nonpad.map(|f| f.ty.shape.as_slice()),
        })?;
        self.output_types(g, q.ty.dtype)
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        if let Some([eq, ek, ev]) = self.packed_qkv {
            let p = tensor(inputs, 0, "Q|K|V")?;
            let (q, k, v) = (
                Self::columns(p, 0, eq)?,
                Self::columns(p, eq, ek)?,
                Self::columns(p, eq + ek, ev)?,
            );
            let mut args = inputs.to_vec();
            args.resize(args.len().max(3), None);
            args[0] = Some(&q);
            args[1] = Some(&k);
            args[2] = Some(&v);
            return self.unpacked().eval(&args, ctx);
        }
        let q = tensor(inputs, 0, "Q")?;
        let (k, v) = (tensor(inputs, 1, "K")?, tensor(inputs, 2, "V")?);
        let batch = q.shape().first().copied().unwrap_or(1);
        if batch != 1 && k.shape().first() == Some(&1) && v.shape().first() == Some(&1) {
            // A broadcast K / V: evaluate on the repeated tensors.
            let (k, v) = (repeat_batch(k, batch)?, repeat_batch(v, batch)?);
            let mut args = inputs.to_vec();
            args[1] = Some(&k);
            args[2] = Some(&v);
            return self.eval(&args, ctx);
        }
        match q.dtype() {
            DType::F32 => self.compute::<f32>(inputs, ctx.accumulate_f64),
            DType::F64 => self.compute::<f64>(inputs, ctx.accumulate_f64),
            other => Err(OpError::new(format!(
                "input 'Q' has type {other}; supported: f32, f64"
            ))),
        }
    }

    /// The two products (`Q Kᵀ` and `P V`) plus about five operations per score (scale, bias,
    /// softmax).
    /// From the operand shapes: scores = batch · heads · q_len · kv_len (past included), each
    /// costing 2·d (q·k), 2·dv (p·v) and about 5 for scale, softmax and mask.
    fn flops(&self, inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        if let Some(widths) = self.packed_qkv {
            let Some(Ok(tys)) = inputs.first().copied().flatten().map(|t| Self::unpacked_types(widths, t)) else {
                return 0;
            };
            let mut args = inputs.to_vec();
            args.resize(args.len().max(3), None);
            for (i, t) in tys.iter().enumerate() {
                args[i] = Some(t);
            }
            return self.unpacked().flops(&args, &[]);
        }
        let get = |i: usize| inputs.get(i).copied().flatten();
        let (Some(q), Some(k), Some(v)) = (get(0), get(1), get(2)) else {
            return 0;
        };
        let (b, hq, lq, d) = match q.shape[..] {
            [b, h, l, d] => (b, h, l, d),
            [b, l, hd] => {
                let h = self.q_num_heads.unwrap_or(1).max(1);
                (b, h, l, hd / h)
            }
            _ => return 0,
        };
        let (lk, dv) = match (&k.shape[..], &v.shape[..]) {
            ([_, _, lk, _], [_, _, _, dv]) => (*lk, *dv),
            ([_, lk, _], [_, _, hv]) => (*lk, *hv / self.kv_num_heads.unwrap_or(1).max(1)),
            _ => return 0,
        };
        let past = get(4).and_then(|p| p.shape.get(2).copied()).unwrap_or(0);
        let scores = (b * hq * lq * (lk + past)) as u64;
        scores.saturating_mul(2 * (d as u64 + dv as u64) + 5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Attr;

    fn parse(opset: i64, attrs: &[(&str, Attr)]) -> OpResult<Attention> {
        crate::ops::parse_test(opset, 3, 1, attrs)
    }

    #[test]
    fn parse_rejects_unsupported() {
        let e = parse(23, &[("softmax_precision", Attr::Int(10))]).unwrap_err();
        assert!(e.0.contains("FLOAT16"), "{e}");
        let e = parse(23, &[("qk_matmul_output_mode", Attr::Int(4))]).unwrap_err();
        assert!(e.0.contains("'qk_matmul_output_mode'=4"), "{e}");
        assert!(parse(22, &[]).is_err());
        // The window attributes exist from opset 25 only.
        assert_eq!(parse(23, &[]).unwrap().left_window_size, -1);
        let e = parse(25, &[("left_window_size", Attr::Int(-2))]).unwrap_err();
        assert!(e.0.contains("-1 or nonnegative"), "{e}");
    }

    #[test]
    fn shape_errors() {
        let op = parse(23, &[]).unwrap();
        let t = |s: &[usize]| TensorType::new(DType::F32, s.to_vec()).unwrap();
        let (q, k, v) = (t(&[1, 4, 2, 8]), t(&[1, 3, 5, 8]), t(&[1, 3, 5, 8]));
        let f = |t| Some(Fact { ty: t, value: None });
        let e = op.infer(&[f(&q), f(&k), f(&v)]).unwrap_err();
        assert!(e.0.contains("multiple of kv_num_heads"), "{e}");
        let q = t(&[1, 2, 8]);
        let e = op.infer(&[f(&q), f(&q), f(&q)]).unwrap_err();
        assert!(e.0.contains("'q_num_heads'"), "{e}");
        let (q, k) = (t(&[1, 3, 2, 8]), t(&[1, 3, 5, 8]));
        let m = t(&[2, 6]);
        let e = op.infer(&[f(&q), f(&k), f(&k), f(&m)]).unwrap_err();
        assert!(e.0.contains("attn_mask"), "{e}");
        let ty = op.infer(&[f(&q), f(&k), f(&k)]).unwrap();
        assert_eq!(ty[3].shape, vec![1, 3, 2, 5]);
    }

    /// A fully masked row gives zeros; a single visible key copies its value row.
    #[test]
    fn masked_rows() {
        let op = parse(23, &[]).unwrap();
        let q = Tensor::from_vec(vec![1, 1, 2, 1], vec![1.0f32, 1.0]).unwrap();
        let k = Tensor::from_vec(vec![1, 1, 2, 1], vec![1.0f32, 2.0]).unwrap();
        let v = Tensor::from_vec(vec![1, 1, 2, 1], vec![3.0f32, 5.0]).unwrap();
        let m = Tensor::from_vec(vec![2, 2], vec![false, false, false, true]).unwrap();
        let out = op
            .eval(
                &[Some(&q), Some(&k), Some(&v), Some(&m)],
                &EvalCtx::default(),
            )
            .unwrap();
        assert_eq!(out[0].view::<f32>().unwrap(), &[0.0, 5.0]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, broadcast_strides, f32_lit, lit};
    use crate::ir::{DType, TensorType};
    use crate::ops::{OpError, OpResult};
    /// Layout of a Q/K/V/output operand: 4-D `[B, heads, len, dim]` or 3-D `[B, len, heads·dim]`.
    fn attn_layout(t: &TensorType, heads: usize) -> OpResult<(TokenStream, usize, usize, usize)> {
        match t.shape.as_slice() {
            [b, h, l, d] => {
                let (hl, ll, dl) = (lit(*h), lit(*l), lit(*d));
                Ok((quote!(rt::attention::Layout::bhld(#hl, #ll, #dl)), *b, *l, *d))
            }
            [b, l, hd] if heads > 0 && hd % heads == 0 => {
                let d = hd / heads;
                let (hl, ll, dl) = (lit(heads), lit(*l), lit(d));
                Ok((quote!(rt::attention::Layout::blhd(#hl, #ll, #dl)), *b, *l, d))
            }
            _ => Err(OpError::new(format!("unsupported operand shape {t}"))),
        }
    }

    impl super::Attention {
        /// The Q, K and V operand types (unpacked from a packed Q|K|V input) and the query and
        /// key/value head counts.
        fn operands(&self, n: &NodeView) -> OpResult<([TensorType; 3], usize, usize)> {
            let [q, k, v] = match self.packed_qkv {
                Some(w) => super::Attention::unpacked_types(w, n.in_ty(0)?)?,
                None => [n.in_ty(0)?.clone(), n.in_ty(1)?.clone(), n.in_ty(2)?.clone()],
            };
            let (qh, kvh) = if q.rank() == 4 {
                (q.shape[1], k.shape.get(1).copied().unwrap_or(0))
            } else {
                (self.q_num_heads.unwrap_or(0), self.kv_num_heads.unwrap_or(0))
            };
            Ok(([q, k, v], qh, kvh))
        }
    }

    impl Lower for super::Attention {
        fn scratch(&self, n: &NodeView) -> Vec<(DType, usize)> {
            // `attention_scratch_len` of the call's dimensions, as the kernel sees them: K / V
            // of batch 1 for a larger query batch (without a mask or causal limit) run the
            // batch's queries as one sequence.
            let dims = (|| -> OpResult<blind_runtime::attention::AttnDims> {
                let ([q, k, v], qh, kvh) = self.operands(n)?;
                let (_, batch, q_len, head_dim) = attn_layout(&q, qh)?;
                let (_, kb, kv_len, _) = attn_layout(&k, kvh)?;
                let (_, _, _, v_head_dim) = attn_layout(&v, kvh)?;
                let merged = kb == 1 && batch > 1 && !n.has_input(3) && !self.is_causal;
                Ok(blind_runtime::attention::AttnDims {
                    batch: if merged { 1 } else { batch },
                    q_heads: qh,
                    kv_heads: kvh,
                    q_len: if merged { q_len.saturating_mul(batch) } else { q_len },
                    kv_len,
                    head_dim,
                    v_head_dim,
                })
            })();
            dims.map_or_else(
                |_| Vec::new(),
                |d| vec![(DType::F32, blind_runtime::attention::attention_scratch_len(&d))],
            )
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            for i in 4..cx.view.inputs.len() {
                if cx.view.has_input(i) {
                    return Err(OpError::new("past key/value and nonpad_kv_seqlen are not lowered"));
                }
            }
            for j in 1..cx.view.outputs.len() {
                if cx.view.has_output(j) {
                    return Err(OpError::new("only output 0 is lowered"));
                }
            }
            if self.left_window_size >= 0 || self.right_window_size >= 0 {
                return Err(OpError::new("sliding windows are not lowered"));
            }
            if matches!(self.softmax_precision, Some(d) if d != DType::F32) {
                return Err(OpError::new("only an f32 softmax is lowered"));
            }
            let ([q, k, v], qh, kvh) = self.operands(&cx.view)?;
            let out = cx.view.out_ty(0)?.clone();
            if q.dtype != DType::F32 {
                return Err(OpError::new("only f32 operands are lowered"));
            }
            let (mut ql, batch, q_len, head_dim) = attn_layout(&q, qh)?;
            let (mut kl, kb, kv_len, _) = attn_layout(&k, kvh)?;
            let (mut vl, _, _, v_dim) = attn_layout(&v, kvh)?;
            if let Some(w) = self.packed_qkv {
                // Rows of the packed tensor are `Eq + Ek + Ev` wide; each block's heads sit
                // side by side in its columns.
                let (row, len) = (w.iter().sum::<usize>(), q_len);
                let layout = |d: usize| {
                    let (b, r, d) = (lit(len * row), lit(row), lit(d));
                    quote!(rt::attention::Layout { batch: #b, head: #d, row: #r })
                };
                ql = layout(head_dim);
                kl = layout(head_dim);
                vl = layout(v_dim);
            }
            if kb != batch {
                // K and V of batch 1, read by every query batch entry.
                kl = quote!(#kl.broadcast());
                vl = quote!(#vl.broadcast());
            }
            let (ol, _, _, _) = attn_layout(&out, qh)?;
            let mask = if cx.view.has_input(3) {
                let m = cx.view.in_ty(3)?.clone();
                if m.shape.last() != Some(&kv_len) {
                    return Err(OpError::new("a mask shorter than the key length is not lowered"));
                }
                let st = broadcast_strides(&m.shape, &[batch, qh, q_len, kv_len]);
                let st: Vec<TokenStream> = st.iter().map(|&x| lit(x)).collect();
                let x = cx.input(3)?;
                match m.dtype {
                    DType::Bool => quote!(rt::attention::Mask::Keep(#x, [#(#st),*])),
                    DType::F32 => quote!(rt::attention::Mask::Additive(#x, [#(#st),*])),
                    d => return Err(OpError::new(format!("a {d} mask is not lowered"))),
                }
            } else {
                quote!(rt::attention::Mask::None)
            };
            let scale = f32_lit(self.scale.unwrap_or(1.0 / (head_dim as f32).sqrt()));
            let softcap = f32_lit(self.softcap);
            let causal = if self.is_causal { quote!(Some(0)) } else { quote!(None) };
            let dims = {
                let (b, qh, kvh, lq, lk, d, dv) = (
                    lit(batch),
                    lit(qh),
                    lit(kvh),
                    lit(q_len),
                    lit(kv_len),
                    lit(head_dim),
                    lit(v_dim),
                );
                quote!(rt::attention::AttnDims {
                    batch: #b, q_heads: #qh, kv_heads: #kvh, q_len: #lq, kv_len: #lk,
                    head_dim: #d, v_head_dim: #dv,
                })
            };
            let qi = cx.input(0)?;
            let (ki, vi) = match self.packed_qkv {
                Some([eq, ek, _]) => {
                    // K and V: the packed tensor from their first column on.
                    let total = cx.view.in_ty(0)?.numel();
                    let (k0, v0) = (eq, eq + ek);
                    let (kl0, kn) = (lit(k0), lit(total.saturating_sub(k0)));
                    let (vl0, vn) = (lit(v0), lit(total.saturating_sub(v0)));
                    (
                        quote!(rt::arena::view(#qi, #kl0, #kn)),
                        quote!(rt::arena::view(#qi, #vl0, #vn)),
                    )
                }
                None => (cx.input(1)?, cx.input(2)?),
            };
            let o = cx.output(0)?;
            let s = cx.scratch(0)?;
            Ok(quote!(rt::attention::attention(
                #qi, #ql, #ki, #kl, #vi, #vl, #o, #ol, #mask, #s, #dims, #scale, #causal, #softcap
            )))
        }
    }
}
