//! Fused scaled-dot-product attention (ONNX `Attention`, or the MatMul–Softmax–MatMul pattern
//! the compiler fuses). Short heads (every BLInD attention: 16-wide heads, at most 64 keys) run
//! a kernel that transposes each head's keys once and then, per group of up to eight query rows,
//! runs `Q·Kᵀ` as register tiles, the softmax on the group's scores in a small stack buffer
//! (whole vectors, all rows step by step) and `P·V` as register tiles, with no pass through the
//! scratch. On AVX-512 builds, unmasked heads with 16-wide rows (BLInD's) instead put sixteen
//! queries in the lanes of a register (eight on AVX2 + FMA builds): the scores of a key are
//! one vector, the softmax runs down the keys with no reduction across lanes, keys and values
//! are read in place, and only the query and output blocks are transposed. Longer heads run
//! `Q·Kᵀ` and `P·V` as register-blocked products over a group of query rows held in the
//! scratch, the masked softmax row by row in between. Both give the bits of the plain
//! row-at-a-time loop (the tests compare them).

use crate::gemm::{BSrc, MR, NR, Strided, gemm_strided, madd, mul_acc, row_tiles, transpose_rows};
use crate::strided::{sub, sub_mut};

/// Sizes of one attention call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnDims {
    /// Batch size.
    pub batch: usize,
    /// Query heads.
    pub q_heads: usize,
    /// Key/value heads; `q_heads` must be a multiple (grouped-query attention when smaller).
    pub kv_heads: usize,
    /// Query rows per head.
    pub q_len: usize,
    /// Key/value rows per head.
    pub kv_len: usize,
    /// Width of a query and key row.
    pub head_dim: usize,
    /// Width of a value and output row.
    pub v_head_dim: usize,
}

/// Element strides of a `[batch, head, row, col]` tensor whose `col`s are contiguous, so the
/// kernel reads and writes both 4-D `[B, H, L, d]` and 3-D `[B, L, H·d]` tensors without a
/// transpose: element `(b, h, i, c)` is at `b·batch + h·head + i·row + c`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Stride between batches.
    pub batch: usize,
    /// Stride between heads.
    pub head: usize,
    /// Stride between rows.
    pub row: usize,
}

impl Layout {
    /// Contiguous 4-D `[B, heads, len, dim]`.
    pub const fn bhld(heads: usize, len: usize, dim: usize) -> Layout {
        Layout {
            batch: heads.saturating_mul(len).saturating_mul(dim),
            head: len.saturating_mul(dim),
            row: dim,
        }
    }

    /// Contiguous 3-D `[B, len, heads·dim]` (heads side by side in each row).
    pub const fn blhd(heads: usize, len: usize, dim: usize) -> Layout {
        Layout {
            batch: len.saturating_mul(heads).saturating_mul(dim),
            head: dim,
            row: heads.saturating_mul(dim),
        }
    }

    /// The same layout read for every batch entry (batch stride 0): one `K` / `V` shared by a
    /// batch of queries.
    pub const fn broadcast(self) -> Layout {
        Layout { batch: 0, ..self }
    }

    /// Offset of row `(b, h, i)`.
    #[inline]
    fn at(self, b: usize, h: usize, i: usize) -> usize {
        b.wrapping_mul(self.batch)
            .wrapping_add(h.wrapping_mul(self.head))
            .wrapping_add(i.wrapping_mul(self.row))
    }
}

/// Attention mask. The element for (batch `b`, query head `h`, query row `i`, key `j`) is at
/// `b·s[0] + h·s[1] + i·s[2] + j·s[3]` for strides `s` (0 broadcasts that axis).
#[derive(Clone, Copy, Debug)]
pub enum Mask<'a> {
    /// No mask.
    None,
    /// Added to the scores; −inf excludes the key.
    Additive(&'a [f32], [usize; 4]),
    /// `false` excludes the key (an additive −inf).
    Keep(&'a [bool], [usize; 4]),
}

impl Mask<'_> {
    /// The bias for one score: `Some(0 or the additive value)`, or `None` when excluded.
    /// An element outside the mask slice (a broken contract) excludes the key.
    #[inline]
    fn bias(&self, b: usize, h: usize, i: usize, j: usize) -> Option<f32> {
        let off = |&[sb, sh, si, sj]: &[usize; 4]| {
            b.wrapping_mul(sb)
                .wrapping_add(h.wrapping_mul(sh))
                .wrapping_add(i.wrapping_mul(si))
                .wrapping_add(j.wrapping_mul(sj))
        };
        match self {
            Mask::None => Some(0.0),
            Mask::Additive(m, s) => m.get(off(s)).copied().filter(|&v| v != f32::NEG_INFINITY),
            Mask::Keep(m, s) => m.get(off(s)).copied().filter(|&k| k).map(|_| 0.0),
        }
    }

    /// Whether every element the strides reach over `dims` lies inside the mask.
    fn fits(&self, d: &AttnDims) -> bool {
        let reach = |len: usize, s: &[usize; 4]| {
            let ext = [d.batch, d.q_heads, d.q_len, d.kv_len];
            ext.contains(&0)
                || ext.iter().zip(s).fold(0usize, |a, (&e, &st)| {
                    a.saturating_add((e - 1).saturating_mul(st))
                }) < len
        };
        match self {
            Mask::None => true,
            Mask::Additive(m, s) => reach(m.len(), s),
            Mask::Keep(m, s) => reach(m.len(), s),
        }
    }
}

/// Scratch elements for [`attention`] at full speed. For short heads (`kv_len`, `head_dim` ≤ 64,
/// `v_head_dim` a multiple of 16 up to 64: every BLInD attention) the transposed keys of one
/// head, `head_dim·⌈kv_len / 16⌉·16`, for the fused kernel that keeps each group of query rows'
/// scores on its stack; otherwise the scores of every query row of one head, `q_len·kv_len`.
/// Less works too, down to one row (`kv_len`): the rows of a head are then processed
/// `⌊scratch / kv_len⌋` at a time, with identical results (but the keys are re-packed for every
/// group of rows).
pub const fn attention_scratch_len(dims: &AttnDims) -> usize {
    if fused_fits(dims) {
        return fused_scratch_len(dims);
    }
    let rows = if dims.q_len == 0 { 1 } else { dims.q_len };
    dims.kv_len.saturating_mul(rows)
}

/// Longest key row, key count and value row of the fused kernel.
const FUSED_MAX: usize = 64;

/// Panels of 16 keys (or value columns) the fused kernel holds per query row.
const FUSED_PANELS: usize = FUSED_MAX / NR;

const fn fused_fits(d: &AttnDims) -> bool {
    d.kv_len > 0
        && d.kv_len <= FUSED_MAX
        && d.head_dim > 0
        && d.head_dim <= FUSED_MAX
        && d.v_head_dim > 0
        && d.v_head_dim <= FUSED_MAX
        && d.v_head_dim.is_multiple_of(NR)
}

const fn fused_scratch_len(d: &AttnDims) -> usize {
    d.head_dim
        .saturating_mul(d.kv_len.div_ceil(NR))
        .saturating_mul(NR)
}

/// Scaled-dot-product attention with optional mask, causal masking, grouped-query heads and
/// softcap; `q`, `k`, `v` and `out` are addressed through their [`Layout`]s.
///
/// For each batch `b`, query head `h` (reading key/value head `h / (q_heads / kv_heads)`) and
/// query row `i`:
///
/// 1. `s[j] = scale · Σ_c q[i][c]·k[j][c]` (ascending `c`); with `softcap > 0`,
///    `s[j] = softcap · tanh(s[j] / softcap)` (before the mask, as ONNX);
/// 2. key `j` is excluded if the mask excludes it or, with `causal = Some(offset)`, if
///    `j > i + offset`; otherwise the additive mask value is added. ONNX `is_causal` is
///    `Some(0)` without a KV cache (top-left aligned, as onnxruntime and the ONNX reference) and
///    `Some(past_len)` = `Some(kv_len − q_len)` when `k`/`v` hold a cache followed by the new rows;
/// 3. softmax over `j`: `p[j] = e[j] · (1 / Σ e[j])` (one division per row, the sum in the
///    order of [`crate::norm::lane_sum`]), `e[j] = exp(s[j] − max)` by
///    [`crate::math::exp_score`]: 0 where `s[j] − max < −40` (those keys' share of the row is
///    below `4.2e-18`; keeping them makes subnormal floats, which x86 cores compute in
///    microcode);
/// 4. `out[i] = Σ_j p[j]·v[j]` (ascending `j`).
///
/// A row where every key is excluded, or whose largest score is −inf, is written as zeros (as the
/// ONNX reference and onnxruntime: no NaN). A NaN score makes its row NaN.
///
/// Steps 1 and 4 run on the register-blocked engine of [`crate::gemm`] (`Q·Kᵀ` and `P·V` for a
/// group of query rows at a time, same order of operations per element), step 2–3 row by row.
///
/// `scores` is scratch of at least `kv_len` elements; [`attention_scratch_len`] =
/// `q_len·kv_len` lets a head's rows run in one group (fastest).
///
/// Contract: `kv_heads > 0` and `q_heads % kv_heads == 0`; every row the layouts address for
/// `dims` lies inside its slice (`q`, `k`: `head_dim` wide; `v`, `out`: `v_head_dim` wide); the
/// mask strides stay inside the mask; `scores.len() >= kv_len`.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    ql: Layout,
    k: &[f32],
    kl: Layout,
    v: &[f32],
    vl: Layout,
    out: &mut [f32],
    ol: Layout,
    mask: Mask,
    scores: &mut [f32],
    dims: AttnDims,
    scale: f32,
    causal: Option<usize>,
    softcap: f32,
) {
    let d = dims;
    let group = d.q_heads.checked_div(d.kv_heads).unwrap_or(0);
    contract!(
        group > 0
            && d.q_heads.is_multiple_of(d.kv_heads)
            && layout_fits(q.len(), ql, [d.batch, d.q_heads, d.q_len, d.head_dim])
            && layout_fits(k.len(), kl, [d.batch, d.kv_heads, d.kv_len, d.head_dim])
            && layout_fits(v.len(), vl, [d.batch, d.kv_heads, d.kv_len, d.v_head_dim])
            && layout_fits(out.len(), ol, [d.batch, d.q_heads, d.q_len, d.v_head_dim])
            && mask.fits(&d)
            && scores.len() >= d.kv_len
    );
    if group == 0 {
        return;
    }
    let rows_per_pass = match scores.len().checked_div(d.kv_len) {
        Some(r) => r.min(d.q_len),
        None => d.q_len, // kv_len == 0: no scores to hold
    };
    if rows_per_pass == 0 {
        return;
    }
    // K and V shared by the whole batch (batch stride 0) and contiguous query / output rows
    // across batch entries: the batch's queries are one longer sequence against the same
    // keys, so each head's keys are packed once instead of once per batch entry. Only without
    // a mask or causal limit, which depend on the batch entry and the row.
    if d.batch > 1
        && kl.batch == 0
        && vl.batch == 0
        && matches!(mask, Mask::None)
        && causal.is_none()
        && ql.batch == d.q_len.saturating_mul(ql.row)
        && ol.batch == d.q_len.saturating_mul(ol.row)
    {
        let merged = AttnDims {
            batch: 1,
            q_len: d.q_len.saturating_mul(d.batch),
            ..d
        };
        attention(
            q, ql, k, kl, v, vl, out, ol, mask, scores, merged, scale, causal, softcap,
        );
        return;
    }
    if fused_fits(&d) && scores.len() >= fused_scratch_len(&d) {
        let Some(kt) = scores.get_mut(..fused_scratch_len(&d)) else {
            return;
        };
        let (kt, _) = kt.as_chunks_mut::<NR>();
        let args = FusedArgs {
            q,
            ql,
            mask: &mask,
            d: &d,
            scale,
            causal,
            softcap,
        };
        #[cfg(all(
            target_arch = "x86_64",
            target_feature = "avx2",
            target_feature = "fma",
            not(target_feature = "avx512f")
        ))]
        if mixed_tails(&args) {
            heads_mixed_tails(&args, [k, v], [kl, vl], out, ol);
            return;
        }
        each_head(&d, [k, v], [kl, vl], |head| {
            head_fused(&head, &args, kt, out, ol)
        });
        return;
    }
    if rows_per_pass < 4 && rows_per_pass < d.q_len {
        row_at_a_time(
            q, ql, k, kl, v, vl, out, ol, mask, scores, dims, scale, causal, softcap,
        );
        return;
    }
    each_head(&d, [k, v], [kl, vl], |head| {
        let mut i0 = 0;
        while i0 < d.q_len {
            let nr = rows_per_pass.min(d.q_len - i0);
            let rows = [i0, nr];
            if !rows_pass(
                &head, q, ql, out, ol, &mask, scores, &d, rows, scale, causal, softcap,
            ) {
                return false;
            }
            i0 += nr;
        }
        true
    });
}

/// Calls `f` with the key and value rows of every (batch, query head) in order, until it
/// returns `false` or an operand is too short.
fn each_head<'a>(
    d: &AttnDims,
    [k, v]: [&'a [f32]; 2],
    [kl, vl]: [Layout; 2],
    mut f: impl FnMut(Head<'a>) -> bool,
) {
    for b in 0..d.batch {
        for h in 0..d.q_heads {
            let Some(head) = head_at(d, [k, v], [kl, vl], b, h) else {
                return;
            };
            if !f(head) {
                return;
            }
        }
    }
}

/// The key and value rows of (batch `b`, query head `h`); `None` when an operand is too short
/// or `kv_heads` is 0.
fn head_at<'a>(
    d: &AttnDims,
    [k, v]: [&'a [f32]; 2],
    [kl, vl]: [Layout; 2],
    b: usize,
    h: usize,
) -> Option<Head<'a>> {
    let kvh = h / d.q_heads.checked_div(d.kv_heads).filter(|&g| g > 0)?;
    Some(Head {
        b,
        h,
        kh: k.get(kl.at(b, kvh, 0)..)?,
        vh: v.get(vl.at(b, kvh, 0)..)?,
        kl,
        vl,
    })
}

/// One query row at a time with scalar dot products (the previous kernel): for a scratch of
/// fewer than four rows, where re-packing the keys for every group would cost more. Same
/// order of operations as the grouped path (the tests compare them bit for bit).
#[allow(clippy::too_many_arguments)]
fn row_at_a_time(
    q: &[f32],
    ql: Layout,
    k: &[f32],
    kl: Layout,
    v: &[f32],
    vl: Layout,
    out: &mut [f32],
    ol: Layout,
    mask: Mask,
    scores: &mut [f32],
    dims: AttnDims,
    scale: f32,
    causal: Option<usize>,
    softcap: f32,
) {
    let d = dims;
    let group = d.q_heads.checked_div(d.kv_heads).unwrap_or(0);
    if group == 0 {
        return;
    }
    let Some(scores) = scores.get_mut(..d.kv_len) else {
        return;
    };
    for b in 0..d.batch {
        for h in 0..d.q_heads {
            let kvh = h / group;
            for i in 0..d.q_len {
                let (Some(qrow), Some(orow)) = (
                    sub(q, ql.at(b, h, i), d.head_dim),
                    sub_mut(out, ol.at(b, h, i), d.v_head_dim),
                ) else {
                    return;
                };
                let mut any_allowed = false;
                let mut max = f32::NEG_INFINITY;
                for (j, s) in scores.iter_mut().enumerate() {
                    let Some(krow) = sub(k, kl.at(b, kvh, j), d.head_dim) else {
                        return;
                    };
                    let mut x = scale
                        * qrow
                            .iter()
                            .zip(krow)
                            .fold(0.0, |s, (&a, &b)| mul_acc(s, a, b));
                    if softcap > 0.0 {
                        x = softcap * libm::tanhf(x / softcap);
                    }
                    let allowed_by_causal = causal.is_none_or(|off| j <= i.saturating_add(off));
                    *s = match mask.bias(b, h, i, j) {
                        Some(bias) if allowed_by_causal => {
                            any_allowed = true;
                            x + bias
                        }
                        _ => f32::NEG_INFINITY,
                    };
                    if *s > max || s.is_nan() {
                        max = *s;
                    }
                }
                orow.fill(0.0);
                if !any_allowed || max == f32::NEG_INFINITY {
                    continue;
                }
                let inv = 1.0 / crate::math::exp_sub_sum(scores, max);
                for (j, &e) in scores.iter().enumerate() {
                    let Some(vrow) = sub(v, vl.at(b, kvh, j), d.v_head_dim) else {
                        return;
                    };
                    let p = e * inv;
                    for (o, &vv) in orow.iter_mut().zip(vrow) {
                        *o = mul_acc(*o, p, vv);
                    }
                }
            }
        }
    }
}

/// The key and value rows of one (batch, head).
struct Head<'a> {
    b: usize,
    h: usize,
    kh: &'a [f32],
    vh: &'a [f32],
    kl: Layout,
    vl: Layout,
}

/// Query rows `i0..i0 + nr` of one head; `false` when an operand is too short.
#[allow(clippy::too_many_arguments)]
fn rows_pass(
    hd: &Head,
    q: &[f32],
    ql: Layout,
    out: &mut [f32],
    ol: Layout,
    mask: &Mask,
    scores: &mut [f32],
    d: &AttnDims,
    [i0, nr]: [usize; 2],
    scale: f32,
    causal: Option<usize>,
    softcap: f32,
) -> bool {
    let (b, h) = (hd.b, hd.h);
    let Some(o) = out.get_mut(ol.at(b, h, i0)..) else {
        return false;
    };
    let Some(s) = scores.get_mut(..nr.saturating_mul(d.kv_len)) else {
        return false;
    };
    if d.kv_len == 0 {
        for r in 0..nr {
            if let Some(row) = sub_mut(o, r.wrapping_mul(ol.row), d.v_head_dim) {
                row.fill(0.0);
            }
        }
        return true;
    }
    let Some(qa) = q.get(ql.at(b, h, i0)..) else {
        return false;
    };
    // 1. Raw dot products q·kᵀ for the group.
    gemm_strided(
        &Strided {
            a: qa,
            lda: ql.row,
            b: BSrc::Cols(hd.kh, hd.kl.row),
            bias: None,
            m: nr,
            k: d.head_dim,
            n: d.kv_len,
            ldo: d.kv_len,
        },
        s,
    );
    // 2–3. Scale, softcap, mask and softmax each row into probabilities; a row with no key
    // left becomes all zeros (a real row of probabilities always has an element > 0).
    // The elementwise steps run over the whole group (full vectors, one tail), the row steps
    // row by row; each element sees the same operations as in `row_at_a_time`.
    let plain = matches!(mask, Mask::None) && causal.is_none();
    let whole = plain && softcap <= 0.0;
    if whole {
        // No mask: ONNX adds a zero bias (which turns −0 into +0).
        for sj in s.iter_mut() {
            *sj = *sj * scale + 0.0;
        }
    }
    for (r, row) in s.chunks_exact_mut(d.kv_len).enumerate() {
        let allowed = whole || mask_row(row, mask, [b, h, i0 + r], scale, causal, softcap, plain);
        let max = crate::norm::row_max(row);
        if !allowed || all_excluded(row, max) {
            // exp(−inf) is exactly 0: the row comes out as zeros.
            row.fill(f32::NEG_INFINITY);
        } else {
            for sj in row.iter_mut() {
                *sj -= max;
            }
        }
    }
    for sj in s.iter_mut() {
        *sj = crate::math::exp_score(*sj);
    }
    for row in s.chunks_exact_mut(d.kv_len) {
        let sum = crate::norm::lane_sum(row, |v| v);
        // 0 only for a row of zeros (a real row holds exp(0) = 1); NaN propagates.
        if sum != 0.0 {
            let inv = 1.0 / sum;
            for sj in row.iter_mut() {
                *sj *= inv;
            }
        }
    }
    // 4. out = p·v for the group.
    gemm_strided(
        &Strided {
            a: s,
            lda: d.kv_len,
            b: BSrc::Rows(hd.vh, hd.vl.row),
            bias: None,
            m: nr,
            k: d.kv_len,
            n: d.v_head_dim,
            ldo: ol.row,
        },
        o,
    );
    for (r, row) in s.chunks_exact(d.kv_len).enumerate() {
        if row.iter().all(|&p| p == 0.0)
            && let Some(orow) = sub_mut(o, r.wrapping_mul(ol.row), d.v_head_dim)
        {
            orow.fill(0.0);
        }
    }
    true
}

/// What every query row of a head shares in the fused kernel.
struct FusedArgs<'a, 'm> {
    q: &'a [f32],
    ql: Layout,
    mask: &'a Mask<'m>,
    d: &'a AttnDims,
    scale: f32,
    causal: Option<usize>,
    softcap: f32,
}

/// Query rows per group of the fused kernel: the register tiles of `q·kᵀ` and `p·v` are
/// `rows × 16` (8 accumulators of the 32 AVX-512 registers), and the more rows a group has,
/// the more independent chains its softmax steps overlap.
const FUSED_ROWS: usize = if MR >= 8 { 8 } else { 4 };

/// One head of the fused kernel (short heads, see [`attention_scratch_len`]): the keys are
/// transposed once into `kt` (`kt[p·head_dim + c][lane]` = key `16p + lane`, column `c`; zeros
/// past `kv_len`), then each group of up to [`FUSED_ROWS`] query rows gets its scores from
/// register tiles (`Σ_c q[i][c]·kᵀ[c][j]`, ascending `c`), the softmax of [`rows_pass`] on a
/// stack copy, and
/// `Σ_j p[j]·v[j]` (ascending `j`) with the value rows read in place. Every element sees the
/// operations of [`row_at_a_time`] in the same order, so the results are bit-identical to it.
fn head_fused(hd: &Head, a: &FusedArgs, kt: &mut [[f32; NR]], out: &mut [f32], ol: Layout) -> bool {
    let d = a.d;
    #[cfg_attr(
        not(any(
            all(
                target_arch = "x86_64",
                target_feature = "avx512f",
                target_feature = "fma"
            ),
            all(
                target_arch = "x86_64",
                target_feature = "avx2",
                target_feature = "fma"
            )
        )),
        allow(unused_mut)
    )]
    let mut first = 0;
    #[cfg(any(
        all(
            target_arch = "x86_64",
            target_feature = "avx512f",
            target_feature = "fma"
        ),
        all(
            target_arch = "x86_64",
            target_feature = "avx2",
            target_feature = "fma"
        )
    ))]
    if matches!(a.mask, Mask::None)
        && a.causal.is_none()
        && a.softcap <= 0.0
        && d.head_dim == NR
        && d.v_head_dim == NR
    {
        // Whole blocks of `LANES` queries in lanes; a short last block costs a lanes block as
        // much as a full one (`head_lanes` runs it over the last `LANES` queries when there
        // are that many, recomputing some: the same bits). Below `LANES_MIN_TAIL` queries it
        // goes to the row groups below, unless `TAIL_IN_LANES` and a full block precedes it
        // (AVX2, for the heads that `heads_mixed_tails` does not take: 10 = 8 + 2 queries of a
        // single head, or with more than 16 keys).
        let tail = d.q_len % wide::LANES;
        first = if tail >= wide::LANES_MIN_TAIL
            || (wide::TAIL_IN_LANES && tail > 0 && d.q_len >= wide::LANES)
        {
            d.q_len
        } else {
            d.q_len - tail
        };
        if !head_lanes::<{ wide::LANES }>(hd, a, first, out, ol, wide::block_lanes) {
            return false;
        }
        if first == d.q_len {
            return true;
        }
    }
    let panels = d.kv_len.div_ceil(NR);
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    ))]
    let done = d.head_dim == NR && wide::transpose_keys(hd.kh, hd.kl.row, d.kv_len, kt);
    #[cfg(not(all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    )))]
    let done = false;
    for (p, dst) in kt
        .chunks_exact_mut(d.head_dim)
        .take(if done { 0 } else { panels })
        .enumerate()
    {
        // Keys 16p .. 16p + 16 (rows past `kv_len` stay empty and transpose to zeros).
        let mut rows: [&[f32]; NR] = [&[]; NR];
        for (lane, row) in rows.iter_mut().enumerate() {
            let j = p * NR + lane;
            if j < d.kv_len {
                let Some(x) = sub(hd.kh, j.wrapping_mul(hd.kl.row), d.head_dim) else {
                    return false;
                };
                *row = x;
            }
        }
        transpose_rows(&rows, d.head_dim, dst);
    }
    let kt = &*kt;
    let mut ok = true;
    for (i0, rows) in row_tiles(d.q_len - first, FUSED_ROWS) {
        let i0 = first + i0;
        ok = match rows {
            8 => group::<8>(hd, a, kt, i0, out, ol),
            7 => group::<7>(hd, a, kt, i0, out, ol),
            6 => group::<6>(hd, a, kt, i0, out, ol),
            5 => group::<5>(hd, a, kt, i0, out, ol),
            4 => group::<4>(hd, a, kt, i0, out, ol),
            3 => group::<3>(hd, a, kt, i0, out, ol),
            2 => group::<2>(hd, a, kt, i0, out, ol),
            _ => (i0..i0 + rows).all(|i| group::<1>(hd, a, kt, i, out, ol)),
        };
        if !ok {
            break;
        }
    }
    ok
}

/// One head of the unmasked fused kernel with 16-wide query, key and value rows, `L`
/// queries at a time in the lanes of a register: sixteen with AVX-512, eight with AVX2,
/// `block` being the SIMD module's `block_lanes`. Keys and values are read in place (no key
/// transpose, no reductions across lanes): `Q` transposed per block, `sᵀ[j] = Σ_c k[j][c] ·
/// qᵀ[c]`, the softmax of [`softmax_panels`] down the keys (its maximum and its sum in the
/// lane order of the row layout, replayed key by key), `oᵀ[c] = Σ_j v[j][c] · pᵀ[j]`,
/// transposed back (AVX2: `o[i] = Σ_j p[j][i] · v[j]` directly in the row layout, each
/// probability broadcast from the stored scores). Every query sees the operations of
/// [`row_at_a_time`] in their order.
/// `false` when an operand is too short.
#[cfg(any(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    ),
    all(
        target_arch = "x86_64",
        target_feature = "avx2",
        target_feature = "fma"
    )
))]
#[inline(always)]
fn head_lanes<const L: usize>(
    hd: &Head,
    a: &FusedArgs,
    q_end: usize,
    out: &mut [f32],
    ol: Layout,
    block: impl Fn(&[&[f32]; L], &[&[f32; NR]], &[&[f32; NR]], f32, &mut [[f32; NR]; L]) -> u32,
) -> bool {
    let d = a.d;
    let n = d.kv_len.min(FUSED_MAX);
    // The first `n` entries are written, and only they are read (filling all `FUSED_MAX`
    // took a seventh of a ten-key head).
    let mut key_rows = [const { core::mem::MaybeUninit::<&[f32; NR]>::uninit() }; FUSED_MAX];
    let mut val_rows = [const { core::mem::MaybeUninit::<&[f32; NR]>::uninit() }; FUSED_MAX];
    for j in 0..n {
        let (Some(k), Some(v)) = (
            sub(hd.kh, j.wrapping_mul(hd.kl.row), NR).and_then(|x| x.first_chunk::<NR>()),
            sub(hd.vh, j.wrapping_mul(hd.vl.row), NR).and_then(|x| x.first_chunk::<NR>()),
        ) else {
            return false;
        };
        key_rows[j].write(k);
        val_rows[j].write(v);
    }
    // SAFETY: the loop wrote entries `0..n` (`n ≤ FUSED_MAX`) of both, and
    // `MaybeUninit<T>` has the layout of `T`.
    let (keys, vals): (&[&[f32; NR]], &[&[f32; NR]]) = unsafe {
        (
            core::slice::from_raw_parts(key_rows.as_ptr().cast(), n),
            core::slice::from_raw_parts(val_rows.as_ptr().cast(), n),
        )
    };
    let mut q0 = 0;
    while q0 < q_end {
        // A partial last block after a full one takes the last `L` queries: every lane does
        // useful work, and the queries computed twice get the same bits twice (each lane's
        // operations depend only on its own query).
        if q_end - q0 < L && q_end >= L {
            q0 = q_end - L;
        }
        let nq = (q_end - q0).min(L);
        let mut rows: [&[f32]; L] = [&[]; L];
        for (i, row) in rows.iter_mut().enumerate().take(nq) {
            let Some(x) = sub(a.q, a.ql.at(hd.b, hd.h, q0 + i), NR) else {
                return false;
            };
            *row = x;
        }
        let mut o = [[0.0f32; NR]; L];
        let zero = block(&rows, keys, vals, a.scale, &mut o);
        for (i, orow) in o.iter().enumerate().take(nq) {
            let Some(dst) = sub_mut(out, ol.at(hd.b, hd.h, q0 + i), NR) else {
                return false;
            };
            if zero & (1 << i) != 0 {
                dst.fill(0.0);
            } else {
                dst.copy_from_slice(orow);
            }
        }
        q0 += nq;
    }
    true
}

/// Whether [`heads_mixed_tails`] runs the call (AVX2 builds): unmasked heads of 16-wide rows
/// with at most [`wide::MIXED_MAX`] keys whose last block of queries has one to three (longer
/// tails, from [`wide::LANES_MIN_TAIL`] on, take a lanes block of their own): the tails of
/// several heads then share one lanes block (the flow head's self-attention: ten queries per
/// head, two in the tail, four heads' tails in one block instead of four blocks of eight
/// lanes, six of them recomputing queries of the full block).
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
fn mixed_tails(a: &FusedArgs) -> bool {
    let d = a.d;
    let tail = d.q_len % wide::LANES;
    matches!(a.mask, Mask::None)
        && a.causal.is_none()
        && a.softcap <= 0.0
        && d.head_dim == NR
        && d.v_head_dim == NR
        && d.kv_len > 0
        && d.kv_len <= wide::MIXED_MAX
        && matches!(tail, 1..=3)
        && tail < wide::LANES_MIN_TAIL
        && d.q_heads > 1
}

/// Every (batch, head) of a call that [`mixed_tails`] accepts: each head's whole blocks of
/// queries in lanes ([`head_lanes`]), then the tails of `LANES / tail` heads of one batch
/// entry together ([`wide::tails_lanes`]: lane `g·tail + i` is query `q_len − tail + i` of
/// the group's head `g`). Every query sees the operations of [`row_at_a_time`] in their order.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
fn heads_mixed_tails(
    a: &FusedArgs,
    kv: [&[f32]; 2],
    kvl: [Layout; 2],
    out: &mut [f32],
    ol: Layout,
) {
    match a.d.q_len % wide::LANES {
        1 => mixed_tails_of::<1>(a, kv, kvl, out, ol),
        2 => mixed_tails_of::<2>(a, kv, kvl, out, ol),
        3 => mixed_tails_of::<3>(a, kv, kvl, out, ol),
        _ => {}
    }
}

/// [`heads_mixed_tails`] for tails of `T` queries.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
fn mixed_tails_of<const T: usize>(
    a: &FusedArgs,
    kv: [&[f32]; 2],
    kvl: [Layout; 2],
    out: &mut [f32],
    ol: Layout,
) {
    const L: usize = wide::LANES;
    let d = a.d;
    let n = d.kv_len.min(wide::MIXED_MAX);
    let per_block = L / T;
    let full = d.q_len - T;
    for b in 0..d.batch {
        let mut h0 = 0;
        while h0 < d.q_heads {
            let heads = per_block.min(d.q_heads - h0);
            // Rows of the unused lanes' heads stay zeros (their results are not stored).
            let mut keys = [[&wide::ZERO_ROW; wide::MIXED_MAX]; L];
            let mut vals = keys;
            let mut rows: [&[f32]; L] = [&[]; L];
            for g in 0..heads {
                let Some(hd) = head_at(d, kv, kvl, b, h0 + g) else {
                    return;
                };
                if full > 0 && !head_lanes::<L>(&hd, a, full, out, ol, wide::block_lanes) {
                    return;
                }
                for j in 0..n {
                    let (Some(k), Some(v)) = (
                        sub(hd.kh, j.wrapping_mul(hd.kl.row), NR).and_then(|x| x.first_chunk()),
                        sub(hd.vh, j.wrapping_mul(hd.vl.row), NR).and_then(|x| x.first_chunk()),
                    ) else {
                        return;
                    };
                    keys[g][j] = k;
                    vals[g][j] = v;
                }
                for i in 0..T {
                    let Some(x) = sub(a.q, a.ql.at(b, h0 + g, full + i), NR) else {
                        return;
                    };
                    rows[g * T + i] = x;
                }
            }
            let mut o = [[0.0f32; NR]; L];
            let zero = wide::tails_lanes::<T>(&rows, &keys, &vals, n, a.scale, &mut o);
            for (l, orow) in o.iter().enumerate().take(heads * T) {
                let Some(dst) = sub_mut(out, ol.at(b, h0 + l / T, full + l % T), NR) else {
                    return;
                };
                if zero & (1 << l) != 0 {
                    dst.fill(0.0);
                } else {
                    dst.copy_from_slice(orow);
                }
            }
            h0 += heads;
        }
    }
}

/// Query rows `i0..i0 + R` of one head; `false` when an operand is too short.
fn group<const R: usize>(
    hd: &Head,
    a: &FusedArgs,
    kt: &[[f32; NR]],
    i0: usize,
    out: &mut [f32],
    ol: Layout,
) -> bool {
    let d = a.d;
    let (b, h) = (hd.b, hd.h);
    let panels = d.kv_len.div_ceil(NR);
    let mut qrows: [&[f32]; R] = [&[]; R];
    for (r, row) in qrows.iter_mut().enumerate() {
        let Some(x) = sub(a.q, a.ql.at(b, h, i0 + r), d.head_dim) else {
            return false;
        };
        *row = x;
    }
    // 1. Raw dot products: per panel of 16 keys, an `R × 16` tile held in registers over the
    // whole `c` loop (the register-blocked product of `crate::gemm` with `k = head_dim`).
    let mut s = [[[0.0f32; NR]; FUSED_PANELS]; R];
    for p in 0..panels {
        let mut t = [[0.0f32; NR]; R];
        for c in 0..d.head_dim {
            let Some(kp) = kt.get(p * d.head_dim + c) else {
                return false;
            };
            for (tr, qr) in t.iter_mut().zip(&qrows) {
                madd(tr, qr.get(c).copied().unwrap_or(0.0), kp);
            }
        }
        for (sr, tr) in s.iter_mut().zip(&t) {
            if let Some(x) = sr.get_mut(p) {
                *x = *tr;
            }
        }
    }
    // 2–3. Scale, mask and softmax each row (as `rows_pass`, on the row's `kv_len` scores).
    let plain = matches!(a.mask, Mask::None) && a.causal.is_none();
    let whole = plain && a.softcap <= 0.0;
    let zero_row = if whole {
        Some(wide::softmax_panels(&mut s, panels, d.kv_len, a.scale))
    } else {
        softmax_masked(&mut s, a, [b, h, i0], plain)
    };
    let Some(zero_row) = zero_row else {
        return false;
    };
    // 4. out = p·v per 16 value columns, an `R × 16` tile in registers over the `j` loop, the
    // value rows read in place.
    for vc in 0..d.v_head_dim / NR {
        let mut t = [[0.0f32; NR]; R];
        for j in 0..d.kv_len {
            let Some(vv) = sub(hd.vh, j.wrapping_mul(hd.vl.row).wrapping_add(vc * NR), NR)
                .and_then(|x| x.first_chunk::<NR>())
            else {
                return false;
            };
            for (tr, sr) in t.iter_mut().zip(&s) {
                let p = sr.as_flattened().get(j).copied().unwrap_or(0.0);
                madd(tr, p, vv);
            }
        }
        for (r, tr) in t.iter().enumerate() {
            let Some(dst) = sub_mut(out, ol.at(b, h, i0 + r).wrapping_add(vc * NR), NR) else {
                return false;
            };
            if zero_row[r] {
                dst.fill(0.0);
            } else {
                dst.copy_from_slice(tr);
            }
        }
    }
    true
}

/// The masked or softcapped softmax of `R` rows of raw scores (query rows `i0..` of head
/// `(b, h)`), row by row as in [`rows_pass`]. Returns which rows are all zeros; `None` when a
/// row is shorter than `kv_len` (a broken contract).
fn softmax_masked<const R: usize>(
    s: &mut [[[f32; NR]; FUSED_PANELS]; R],
    a: &FusedArgs,
    [b, h, i0]: [usize; 3],
    plain: bool,
) -> Option<[bool; R]> {
    let mut zero = [false; R];
    for (r, (sr, z)) in s.iter_mut().zip(zero.iter_mut()).enumerate() {
        let row = sr.as_flattened_mut().get_mut(..a.d.kv_len)?;
        let at = [b, h, i0 + r];
        let allowed = mask_row(row, a.mask, at, a.scale, a.causal, a.softcap, plain);
        let max = crate::norm::row_max(row);
        if !allowed || all_excluded(row, max) {
            row.fill(0.0);
            *z = true;
            continue;
        }
        let sum = crate::math::exp_sub_sum(row, max);
        if sum != 0.0 {
            let inv = 1.0 / sum;
            for sj in row.iter_mut() {
                *sj *= inv;
            }
        }
        *z = row.iter().all(|&p| p == 0.0);
    }
    Some(zero)
}

/// The unmasked softmax of `R` rows of raw scores held as `panels` panels of 16 (`n` valid
/// scores per row, the lanes past them ignored and left 0), whole vectors at a time and each
/// step for every row before the next (the rows' latency chains overlap): `s·scale + 0`, the
/// maximum, `exp_score(s − max)`, the sum in the order of [`crate::norm::lane_sum`] (lanes over
/// the full panels, folded, then the tail one by one), the products with the sum's reciprocal.
/// The same values as [`row_at_a_time`] (a row holding a NaN comes out all NaN in both,
/// possibly with other NaN payloads). Returns which rows are all zeros (their maximum is −inf).
#[inline(always)]
#[cfg_attr(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma",
        not(test)
    ),
    allow(dead_code)
)]
fn softmax_panels<const R: usize>(
    s: &mut [[[f32; NR]; FUSED_PANELS]; R],
    panels: usize,
    n: usize,
    scale: f32,
) -> [bool; R] {
    let panels = panels.min(FUSED_PANELS).min(n.div_ceil(NR));
    // Full panels, then the partial one (if any), whose lanes past `n` become −inf: the
    // per-lane test is hoisted out of the full panels, which LLVM then keeps in whole vectors.
    let full = (n / NR).min(panels);
    let mut keep = [false; NR];
    for (l, k) in keep.iter_mut().enumerate() {
        *k = full * NR + l < n;
    }
    let max_step = |m: f32, v: f32| if m > v { m } else { v };
    let mut max = [f32::NEG_INFINITY; R];
    for (sr, mr) in s.iter_mut().zip(max.iter_mut()) {
        let mut m = [f32::NEG_INFINITY; NR];
        for sp in sr.iter_mut().take(full) {
            for (v, ml) in sp.iter_mut().zip(m.iter_mut()) {
                *v = *v * scale + 0.0;
                *ml = max_step(*ml, *v);
            }
        }
        if let Some(sp) = sr.get_mut(full..panels).and_then(|t| t.first_mut()) {
            for ((v, ml), &k) in sp.iter_mut().zip(m.iter_mut()).zip(&keep) {
                let x = *v * scale + 0.0;
                *v = if k { x } else { f32::NEG_INFINITY };
                *ml = max_step(*ml, *v);
            }
        }
        *mr = crate::norm::tree16(m, max_step);
    }
    let zero_rows = excluded_rows(s, &max, n);
    let mut sum = [0.0f32; R];
    for ((sr, &mr), sum) in s.iter_mut().zip(&max).zip(sum.iter_mut()) {
        let mut lanes = [0.0f32; NR];
        for sp in sr.iter_mut().take(full) {
            *sp = crate::math::exp_score16(sp.map(|v| v - mr));
            for (ll, &v) in lanes.iter_mut().zip(sp.iter()) {
                *ll += v;
            }
        }
        for sp in sr.iter_mut().take(panels).skip(full) {
            *sp = crate::math::exp_score16(sp.map(|v| v - mr));
        }
        *sum = crate::norm::tree16(lanes, |a, b| a + b);
    }
    for (sr, sum) in s.iter().zip(sum.iter_mut()) {
        if let Some(tail) = sr.get(full) {
            for &v in tail.iter().take(n % NR) {
                *sum += v;
            }
        }
    }
    for ((sr, &sum), &z) in s.iter_mut().zip(&sum).zip(&zero_rows) {
        // exp(−inf − (−inf)) is NaN: a row whose maximum is −inf is zeros, as in `rows_pass`.
        let inv = 1.0 / sum;
        for sp in sr.iter_mut().take(panels) {
            for v in sp.iter_mut() {
                *v = if z { 0.0 } else { *v * inv };
            }
        }
    }
    zero_rows
}

/// Whether a row of scores whose maximum is `max` comes out as zeros: every key excluded
/// (`max` is −inf) and no score NaN (a NaN makes the row NaN, as in [`row_at_a_time`], whose
/// running maximum keeps a NaN; the lane trees of the other kernels may lose it).
#[inline]
fn all_excluded(row: &[f32], max: f32) -> bool {
    max == f32::NEG_INFINITY && !row.iter().any(|v| v.is_nan())
}

/// [`all_excluded`] for each of `R` rows of `n` scaled scores held in panels.
#[inline]
fn excluded_rows<const R: usize>(
    s: &[[[f32; NR]; FUSED_PANELS]; R],
    max: &[f32; R],
    n: usize,
) -> [bool; R] {
    core::array::from_fn(|r| {
        let row = s[r].as_flattened();
        all_excluded(row.get(..n).unwrap_or(row), max[r])
    })
}

/// [`softmax_panels`] as the build runs it.
#[cfg(not(any(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    ),
    all(
        target_arch = "x86_64",
        target_feature = "avx2",
        target_feature = "fma"
    )
)))]
mod wide {
    pub(super) use super::softmax_panels;
}

/// The lanes kernel of the AVX-512 module in 256-bit registers, eight queries per block, on
/// AVX2 and FMA builds without AVX-512 (but `P·V` in the row layout, which needs half the
/// broadcasts and no transpose); [`softmax_panels`] as the generic body, which LLVM runs in
/// 256-bit vectors.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
mod wide {
    pub(super) use super::softmax_panels;
    use super::{FUSED_MAX, NR};
    use crate::gemm::avx2::transpose8;
    use crate::math::wide::exp_score_256;
    use core::arch::x86_64::*;
    use core::mem::MaybeUninit;

    /// Queries per block of [`head_lanes`]: the lanes of a 256-bit register.
    pub(super) const LANES: usize = 8;

    /// The fewest queries a last, partial block of [`head_lanes`] takes; shorter tails run in
    /// the row groups, which cost in proportion to their rows.
    pub(super) const LANES_MIN_TAIL: usize = 4;

    /// Whether a shorter tail after a full block runs as an overlapping lanes block rather
    /// than in the row groups: faster on a Zen 3 core for ten queries and ten keys per head
    /// (the flow head's self-attention took 14.9 µs so and 17.0 µs with its tails in the row
    /// groups, before its tails moved to [`super::heads_mixed_tails`]).
    pub(super) const TAIL_IN_LANES: bool = true;

    /// [`block`] for [`super::head_lanes`].
    #[inline(always)]
    pub(super) fn block_lanes(
        rows: &[&[f32]; LANES],
        keys: &[&[f32; NR]],
        vals: &[&[f32; NR]],
        scale: f32,
        o: &mut [[f32; NR]; LANES],
    ) -> u32 {
        // SAFETY: this module is compiled only when the build enables AVX2 and FMA.
        u32::from(unsafe { block(rows, keys, vals, scale, o) })
    }

    /// Keys per head that [`tails_lanes`] takes (the flow head's self-attention has ten).
    pub(super) const MIXED_MAX: usize = NR;

    /// The row an empty lane reads in [`tails_lanes`].
    pub(super) const ZERO_ROW: [f32; NR] = [0.0; NR];

    /// [`block`] with each lane a query of its own head: lane `l` is query row `rows[l]`
    /// (empty: an unused lane) of head `l / T`, whose first `n ≤ MIXED_MAX` key and value
    /// rows are `keys[l / T]` and `vals[l / T]`. `o` and the returned mask as [`block_lanes`].
    #[inline(always)]
    pub(super) fn tails_lanes<const T: usize>(
        rows: &[&[f32]; LANES],
        keys: &[[&[f32; NR]; MIXED_MAX]; LANES],
        vals: &[[&[f32; NR]; MIXED_MAX]; LANES],
        n: usize,
        scale: f32,
        o: &mut [[f32; NR]; LANES],
    ) -> u32 {
        // SAFETY: this module is compiled only when the build enables AVX2 and FMA.
        u32::from(unsafe { block_mixed::<T>(rows, keys, vals, n.min(MIXED_MAX), scale, o) })
    }

    /// [`tails_lanes`]: the keys transposed like the queries (lane `l` of `kt[j][c]` is column
    /// `c` of key `j` of lane `l`'s head), each score `Σ_c kᵀ[c]·qᵀ[c]` from `+0` in ascending
    /// `c` as in [`block`], its softmax, and `P·V` query by query with its head's value rows.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn block_mixed<const T: usize>(
        rows: &[&[f32]; LANES],
        keys: &[[&[f32; NR]; MIXED_MAX]; LANES],
        vals: &[[&[f32; NR]; MIXED_MAX]; LANES],
        n: usize,
        scale: f32,
        o: &mut [[f32; NR]; LANES],
    ) -> u8 {
        let transposed = |r: [&[f32; NR]; LANES]| -> [__m256; NR] {
            // SAFETY: eight floats of the sixteen of each row.
            let half = |h: usize| {
                core::array::from_fn(|i| unsafe { _mm256_loadu_ps(r[i].as_ptr().add(h)) })
            };
            let (lo, hi) = (transpose8(half(0)), transpose8(half(8)));
            core::array::from_fn(|c| if c < 8 { lo[c] } else { hi[c - 8] })
        };
        let qt = transposed(core::array::from_fn(|i| {
            rows[i].first_chunk().unwrap_or(&ZERO_ROW)
        }));
        let (sc, zero) = (_mm256_set1_ps(scale), _mm256_setzero_ps());
        let mut kt = [const { MaybeUninit::<[__m256; NR]>::uninit() }; MIXED_MAX];
        for (j, ktj) in kt.iter_mut().enumerate().take(n) {
            ktj.write(transposed(core::array::from_fn(|l| keys[l / T][j])));
        }
        // SAFETY: the loop above wrote elements `0..n`.
        let kt: &[[__m256; NR]] = unsafe { core::slice::from_raw_parts(kt.as_ptr().cast(), n) };
        let mut scores = [zero; MIXED_MAX];
        let s = &mut scores[..n];
        let (s4, s1) = s.as_chunks_mut::<4>();
        let (k4, k1) = kt.as_chunks::<4>();
        for (sj, k) in s4.iter_mut().zip(k4) {
            let mut t = [zero; 4];
            for (c, &q) in qt.iter().enumerate() {
                for (tg, kg) in t.iter_mut().zip(k) {
                    *tg = _mm256_fmadd_ps(kg[c], q, *tg);
                }
            }
            for (sg, tg) in sj.iter_mut().zip(t) {
                *sg = _mm256_add_ps(_mm256_mul_ps(tg, sc), zero);
            }
        }
        for (sj, k) in s1.iter_mut().zip(k1) {
            let mut t = zero;
            for (c, &q) in qt.iter().enumerate() {
                t = _mm256_fmadd_ps(k[c], q, t);
            }
            *sj = _mm256_add_ps(_mm256_mul_ps(t, sc), zero);
        }
        let zero_rows = softmax(s);
        let p: &[[f32; LANES]] =
            // SAFETY: `__m256` is eight `f32`, with at least their alignment.
            unsafe { core::slice::from_raw_parts(s.as_ptr().cast(), s.len()) };
        for (i, orow) in o.iter_mut().enumerate() {
            let v = &vals[i / T];
            let mut acc = [zero; 2];
            for (pj, vj) in p.iter().zip(v) {
                let b = _mm256_set1_ps(pj[i]);
                // SAFETY: eight floats of the sixteen, twice.
                let (v0, v1) = unsafe {
                    (
                        _mm256_loadu_ps(vj.as_ptr()),
                        _mm256_loadu_ps(vj.as_ptr().add(8)),
                    )
                };
                acc[0] = _mm256_fmadd_ps(b, v0, acc[0]);
                acc[1] = _mm256_fmadd_ps(b, v1, acc[1]);
            }
            // SAFETY: sixteen floats.
            unsafe {
                _mm256_storeu_ps(orow.as_mut_ptr(), acc[0]);
                _mm256_storeu_ps(orow.as_mut_ptr().add(8), acc[1]);
            }
        }
        _mm256_movemask_ps(zero_rows) as u8
    }

    /// [`crate::norm::tree16`]'s pairing on sixteen registers standing for the lanes of the
    /// row layout: `f(l[i], l[i + w])` for `w` = 8, 4, 2, 1, every lane (query) at once.
    #[inline(always)]
    fn fold_pairs(mut l: [__m256; NR], f: impl Fn(__m256, __m256) -> __m256) -> __m256 {
        let mut w = NR / 2;
        while w > 0 {
            for i in 0..w {
                l[i] = f(l[i], l[i + w]);
            }
            w /= 2;
        }
        l[0]
    }

    /// Eight query rows (`rows`, empty past the block) against `keys` and `vals`: `o[i]` the
    /// attention output of row `i`; returns the mask of rows whose maximum score is −inf and
    /// which hold no NaN.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn block(
        rows: &[&[f32]; LANES],
        keys: &[&[f32; NR]],
        vals: &[&[f32; NR]],
        scale: f32,
        o: &mut [[f32; NR]; LANES],
    ) -> u8 {
        let n = keys.len().min(FUSED_MAX);
        let half = |h: usize| -> [__m256; 8] {
            core::array::from_fn(|i| match rows[i].first_chunk::<NR>() {
                // SAFETY: eight floats of the sixteen.
                Some(x) => unsafe { _mm256_loadu_ps(x.as_ptr().add(h)) },
                None => _mm256_setzero_ps(),
            })
        };
        let (lo, hi) = (transpose8(half(0)), transpose8(half(8)));
        let qt: [__m256; NR] = core::array::from_fn(|c| if c < 8 { lo[c] } else { hi[c - 8] });
        let (sc, zero) = (_mm256_set1_ps(scale), _mm256_setzero_ps());
        // Scores, scaled as in the row layout (`s·scale + 0`); only the first `n` are written
        // and read. Four keys at a time, their sums advancing together: one key's 16 dependent
        // multiply-adds, issued alone, leave the FMA units idle most of their latency.
        let mut scores = [const { MaybeUninit::<__m256>::uninit() }; FUSED_MAX];
        let (key4, key1) = keys[..n].as_chunks::<4>();
        let (s4, s1) = scores[..n].as_chunks_mut::<4>();
        for (sj, k) in s4.iter_mut().zip(key4) {
            let mut t = [zero; 4];
            for (c, &q) in qt.iter().enumerate() {
                for (tg, kg) in t.iter_mut().zip(k) {
                    *tg = _mm256_fmadd_ps(_mm256_set1_ps(kg[c]), q, *tg);
                }
            }
            for (sg, tg) in sj.iter_mut().zip(t) {
                sg.write(_mm256_add_ps(_mm256_mul_ps(tg, sc), zero));
            }
        }
        for (sj, k) in s1.iter_mut().zip(key1) {
            let mut t = zero;
            for (c, &kc) in k.iter().enumerate() {
                t = _mm256_fmadd_ps(_mm256_set1_ps(kc), qt[c], t);
            }
            sj.write(_mm256_add_ps(_mm256_mul_ps(t, sc), zero));
        }
        // SAFETY: the loop above wrote elements `0..n`, and `MaybeUninit<T>` has the layout of
        // `T`.
        let s: &mut [__m256] =
            unsafe { core::slice::from_raw_parts_mut(scores.as_mut_ptr().cast(), n) };
        let zero_rows = softmax(s);
        // `o[i] = Σ_j p[j][i] · v[j]` (ascending `j`) in the row layout, four queries at a
        // time: each value row is two vectors, and each query's probability is lane `i` of
        // `s[j]`, broadcast from where `s` lies (one broadcast per two multiply-adds, and no
        // transpose of the result).
        let p: &[[f32; LANES]] =
            // SAFETY: `__m256` is eight `f32`, with at least their alignment.
            unsafe { core::slice::from_raw_parts(s.as_ptr().cast(), s.len()) };
        for (o4, i0) in o.chunks_exact_mut(4).zip((0..LANES).step_by(4)) {
            let mut acc = [[zero; 2]; 4];
            for (pj, v) in p.iter().zip(vals) {
                // SAFETY: eight floats of the sixteen, twice.
                let (v0, v1) = unsafe {
                    (
                        _mm256_loadu_ps(v.as_ptr()),
                        _mm256_loadu_ps(v.as_ptr().add(8)),
                    )
                };
                for (a, &pv) in acc.iter_mut().zip(&pj[i0..i0 + 4]) {
                    let b = _mm256_set1_ps(pv);
                    a[0] = _mm256_fmadd_ps(b, v0, a[0]);
                    a[1] = _mm256_fmadd_ps(b, v1, a[1]);
                }
            }
            for (orow, a) in o4.iter_mut().zip(acc) {
                // SAFETY: sixteen floats.
                unsafe {
                    _mm256_storeu_ps(orow.as_mut_ptr(), a[0]);
                    _mm256_storeu_ps(orow.as_mut_ptr().add(8), a[1]);
                }
            }
        }
        _mm256_movemask_ps(zero_rows) as u8
    }

    /// The softmax of [`block`]'s scores `s` (one register per key, the lanes its queries), in
    /// place: each lane as [`super::softmax_panels`] computes its row. Returns the lanes whose
    /// maximum is −inf and which hold no NaN (their rows are zeros).
    // Always inlined (a `#[target_feature]` function cannot be), so that neither block pays
    // for a call with its scores spilled around it.
    #[inline(always)]
    fn softmax(s: &mut [__m256]) -> __m256 {
        // SAFETY: this module is compiled only when the build enables AVX2 and FMA.
        unsafe {
            let n = s.len();
            let (zero, ninf) = (_mm256_setzero_ps(), _mm256_set1_ps(f32::NEG_INFINITY));
            // The maximum: lane `l` of the row layout takes keys `16p + l` in ascending `p` (the
            // lanes past `n` in the partial panel take −inf), then the lanes fold pairwise.
            let max_step = |m, x| _mm256_max_ps(m, x);
            let panels = n.div_ceil(NR);
            let full = n / NR;
            let mut m = [ninf; NR];
            for p in 0..panels {
                for (l, ml) in m.iter_mut().enumerate() {
                    let j = p * NR + l;
                    *ml = max_step(*ml, if j < n { s[j] } else { ninf });
                }
            }
            let mx = fold_pairs(m, max_step);
            // A row whose maximum is −inf and which holds no NaN is zeros (see `all_excluded`).
            let mut zero_rows = _mm256_cmp_ps::<_CMP_EQ_OQ>(mx, ninf);
            if _mm256_movemask_ps(zero_rows) != 0 {
                for sj in s.iter() {
                    zero_rows =
                        _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(*sj, *sj), zero_rows);
                }
            }
            // exp(s − max); the sum as the row layout's: lanes over the full panels from +0,
            // folded pairwise, then the partial panel's keys one by one.
            // Four keys' exponentials at a time, step by step (independent chains overlap).
            let (quads, rest) = s.as_chunks_mut::<4>();
            for q in quads {
                *q = exp_score_256(q.map(|x| _mm256_sub_ps(x, mx)));
            }
            for sj in rest {
                *sj = exp_score_256([_mm256_sub_ps(*sj, mx)])[0];
            }
            let mut lanes = [zero; NR];
            for (j, sj) in s.iter().enumerate().take(full * NR) {
                lanes[j % NR] = _mm256_add_ps(lanes[j % NR], *sj);
            }
            let mut sum = fold_pairs(lanes, |a, b| _mm256_add_ps(a, b));
            for sj in s.iter().skip(full * NR) {
                sum = _mm256_add_ps(sum, *sj);
            }
            let inv = _mm256_div_ps(_mm256_set1_ps(1.0), sum);
            for sj in s.iter_mut() {
                *sj = _mm256_andnot_ps(zero_rows, _mm256_mul_ps(*sj, inv));
            }
            zero_rows
        }
    }
}

/// [`softmax_panels`] in 512-bit registers (the generic body runs in 256-bit halves on cores
/// LLVM tunes for 256-bit vectors): each step the same operation, lane for lane, in the same
/// order, the lane trees as [`crate::norm::tree16`] pairs them.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "fma"
))]
mod wide {
    use super::{FUSED_PANELS, NR};
    use crate::gemm::wide::transpose16_avx512;
    use crate::math::wide::exp_score_512;
    use crate::norm::wide::tree16 as tree;
    use core::arch::x86_64::*;
    use core::mem::MaybeUninit;

    /// Queries per block of [`head_lanes`]: the lanes of a 512-bit register.
    pub(super) const LANES: usize = NR;

    /// The fewest queries a last, partial block of [`head_lanes`] takes; shorter tails run in
    /// the row groups, which cost in proportion to their rows. On a Zen 5 core (alternating
    /// runs of `examples/profile_models encoder` and `flow_sample`) the encoder's tail of 5
    /// queries (37 = 2·16 + 5) in a group of 5 rows instead of a lanes block took about 2 %
    /// off the encoder; the flow head's tail of 4 cost the same either way, and its ten-query
    /// heads were slower in row groups (8 + 2 rows) than in one block.
    pub(super) const LANES_MIN_TAIL: usize = 8;

    /// Whether a shorter tail after a full block runs as an overlapping lanes block (see the
    /// AVX2 module): not measured on an AVX-512 core, so the row groups as before.
    pub(super) const TAIL_IN_LANES: bool = false;

    /// The keys of a head with 16-wide rows transposed into `kt` as [`super::head_fused`]
    /// lays them out (`kt[16p + c][lane]` = column `c` of key `16p + lane`, zeros past
    /// `kv_len`), key `j` at `kh[j·row..]`: the rows' bounds checked once, each panel
    /// loaded, transposed in registers and stored. `false`, with nothing written, when `kh` or
    /// `kt` is too short.
    pub(super) fn transpose_keys(
        kh: &[f32],
        row: usize,
        kv_len: usize,
        kt: &mut [[f32; NR]],
    ) -> bool {
        let panels = kv_len.div_ceil(NR);
        let last = kv_len
            .checked_sub(1)
            .and_then(|j| j.checked_mul(row))
            .and_then(|s| s.checked_add(NR));
        if last.is_none_or(|e| e > kh.len()) || kt.len() < panels * NR {
            return false;
        }
        for (p, dst) in kt
            .as_chunks_mut::<NR>()
            .0
            .iter_mut()
            .take(panels)
            .enumerate()
        {
            // SAFETY: the build enables AVX-512F (cfg of this module); key `j < kv_len` starts
            // at `j·row`, and `(kv_len − 1)·row + 16 ≤ kh.len()` (checked above); each store
            // writes one of the sixteen rows of `dst`.
            unsafe {
                let r: [__m512; NR] = core::array::from_fn(|lane| {
                    let j = p * NR + lane;
                    if j < kv_len {
                        _mm512_loadu_ps(kh.as_ptr().add(j * row))
                    } else {
                        _mm512_setzero_ps()
                    }
                });
                for (o, v) in dst.iter_mut().zip(transpose16_avx512(r)) {
                    _mm512_storeu_ps(o.as_mut_ptr(), v);
                }
            }
        }
        true
    }

    /// [`block`] for [`super::head_lanes`].
    #[inline(always)]
    pub(super) fn block_lanes(
        rows: &[&[f32]; LANES],
        keys: &[&[f32; NR]],
        vals: &[&[f32; NR]],
        scale: f32,
        o: &mut [[f32; NR]; LANES],
    ) -> u32 {
        // SAFETY: this module is compiled only when the build enables AVX-512F and FMA.
        u32::from(unsafe { block(rows, keys, vals, scale, o) })
    }

    /// [`crate::norm::tree16`]'s pairing on sixteen registers standing for the lanes of the
    /// row layout: `f(l[i], l[i + w])` for `w` = 8, 4, 2, 1, every lane (query) at once.
    #[inline(always)]
    fn fold_pairs(mut l: [__m512; NR], f: impl Fn(__m512, __m512) -> __m512) -> __m512 {
        let mut w = NR / 2;
        while w > 0 {
            for i in 0..w {
                l[i] = f(l[i], l[i + w]);
            }
            w /= 2;
        }
        l[0]
    }

    /// Sixteen query rows (`rows`, empty past the block) against `keys` and `vals`: `o[i]` the
    /// attention output of row `i`; returns the mask of rows whose maximum score is −inf.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn block(
        rows: &[&[f32]; NR],
        keys: &[&[f32; NR]],
        vals: &[&[f32; NR]],
        scale: f32,
        o: &mut [[f32; NR]; NR],
    ) -> u16 {
        let n = keys.len().min(super::FUSED_MAX);
        let r: [__m512; NR] = core::array::from_fn(|i| match rows[i].first_chunk::<NR>() {
            // SAFETY: sixteen floats.
            Some(x) => unsafe { _mm512_loadu_ps(x.as_ptr()) },
            None => _mm512_setzero_ps(),
        });
        let qt = transpose16_avx512(r);
        let (sc, zero, ninf) = (
            _mm512_set1_ps(scale),
            _mm512_setzero_ps(),
            _mm512_set1_ps(f32::NEG_INFINITY),
        );
        // Scores, scaled as in the row layout (`s·scale + 0`). Only the first `n` are written
        // and read (zeroing all `FUSED_MAX`, 4 KiB per block, took 2 % of the flow head).
        // Four keys per step: each key's sum is one chain of sixteen dependent multiply-adds,
        // here four chains side by side instead of one after another. With the sums of the
        // exponentials below in a pass of their own, on a Zen 5 core (`cargo run --release
        // -p blind-runtime --example gemm_speed attn`, fastest of ten alternating runs) the
        // flow head's cross-attention took 11.3 µs instead of 12.1 (100 queries) and 17.7
        // instead of 19.6 (10 × 10 queries); the encoder's and the flow's self-attention
        // were unchanged within the noise. Eight keys per step were no faster (the encoder's
        // self-attention 4.4 µs against 4.3 with four, the flow head's unchanged).
        let mut scores = [const { MaybeUninit::<__m512>::uninit() }; super::FUSED_MAX];
        let (quads, rest) = keys[..n].as_chunks::<4>();
        let (s4, s1) = scores.split_at_mut(quads.len() * 4);
        for (sj, k) in s4.as_chunks_mut::<4>().0.iter_mut().zip(quads) {
            let mut t = [zero; 4];
            for (c, &q) in qt.iter().enumerate() {
                for (tu, ku) in t.iter_mut().zip(k) {
                    *tu = _mm512_fmadd_ps(_mm512_set1_ps(ku[c]), q, *tu);
                }
            }
            for (su, tu) in sj.iter_mut().zip(t) {
                su.write(_mm512_add_ps(_mm512_mul_ps(tu, sc), zero));
            }
        }
        for (sj, k) in s1.iter_mut().zip(rest) {
            let mut t = zero;
            for (c, &kc) in k.iter().enumerate() {
                t = _mm512_fmadd_ps(_mm512_set1_ps(kc), qt[c], t);
            }
            sj.write(_mm512_add_ps(_mm512_mul_ps(t, sc), zero));
        }
        // SAFETY: the loop above wrote elements `0..n`, and `MaybeUninit<T>` has the layout of
        // `T`.
        let s: &mut [__m512] =
            unsafe { core::slice::from_raw_parts_mut(scores.as_mut_ptr().cast(), n) };
        // The maximum: lane `l` of the row layout takes keys `16p + l` in ascending `p` (the
        // lanes past `n` in the partial panel take −inf), then the lanes fold pairwise.
        let max_step = |m, x| _mm512_max_ps(m, x);
        let panels = n.div_ceil(NR);
        let full = n / NR;
        let mut m = [ninf; NR];
        for p in 0..panels {
            for (l, ml) in m.iter_mut().enumerate() {
                let j = p * NR + l;
                *ml = max_step(*ml, if j < n { s[j] } else { ninf });
            }
        }
        let mx = fold_pairs(m, max_step);
        // A row whose maximum is −inf and which holds no NaN is zeros (see `all_excluded`).
        let mut zero_rows = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(mx, ninf);
        if zero_rows != 0 {
            for sj in s.iter() {
                zero_rows &= !_mm512_cmp_ps_mask::<_CMP_UNORD_Q>(*sj, *sj);
            }
        }
        // exp(s − max); the sum as the row layout's: lanes over the full panels from +0,
        // folded pairwise, then the partial panel's keys one by one.
        for sj in s.iter_mut() {
            *sj = exp_score_512(_mm512_sub_ps(*sj, mx));
        }
        // Lane `l` over keys `l`, `16 + l`, … in a pass of its own: indexed by `j % 16` in the
        // loop above, the sixteen sums lived on the stack.
        let (full_keys, _) = s.as_chunks::<NR>();
        let lanes: [__m512; NR] = core::array::from_fn(|l| {
            full_keys
                .iter()
                .take(full)
                .fold(zero, |a, p| _mm512_add_ps(a, p[l]))
        });
        let mut sum = fold_pairs(lanes, |a, b| _mm512_add_ps(a, b));
        for sj in s.iter().skip(full * NR) {
            sum = _mm512_add_ps(sum, *sj);
        }
        let mut acc = [zero; NR];
        let inv = _mm512_div_ps(_mm512_set1_ps(1.0), sum);
        for (sj, v) in s.iter().zip(vals) {
            let p = _mm512_maskz_mul_ps(!zero_rows, *sj, inv);
            for (ac, &vc) in acc.iter_mut().zip(v.iter()) {
                *ac = _mm512_fmadd_ps(_mm512_set1_ps(vc), p, *ac);
            }
        }
        let ot = transpose16_avx512(acc);
        for (orow, v) in o.iter_mut().zip(ot) {
            // SAFETY: sixteen floats.
            unsafe { _mm512_storeu_ps(orow.as_mut_ptr(), v) };
        }
        zero_rows
    }

    #[inline(always)]
    pub(super) fn softmax_panels<const R: usize>(
        s: &mut [[[f32; NR]; FUSED_PANELS]; R],
        panels: usize,
        n: usize,
        scale: f32,
    ) -> [bool; R] {
        // SAFETY: this module is compiled only when the build enables AVX-512F and FMA.
        unsafe { softmax_avx512(s, panels, n, scale) }
    }

    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn softmax_avx512<const R: usize>(
        s: &mut [[[f32; NR]; FUSED_PANELS]; R],
        panels: usize,
        n: usize,
        scale: f32,
    ) -> [bool; R] {
        let panels = panels.min(FUSED_PANELS).min(n.div_ceil(NR));
        let full = (n / NR).min(panels);
        // Lanes of the partial panel (index `full`) that hold scores.
        let valid = n.saturating_sub(full * NR).min(NR);
        let keep: __mmask16 = ((1u32 << valid) - 1) as u16;
        let (sc, zero, ninf) = (
            _mm512_set1_ps(scale),
            _mm512_setzero_ps(),
            _mm512_set1_ps(f32::NEG_INFINITY),
        );
        // SAFETY (every load and store below): each addresses one `[f32; 16]` of `s`.
        let load = |x: &[f32; NR]| unsafe { _mm512_loadu_ps(x.as_ptr()) };
        let store = |x: &mut [f32; NR], v| unsafe { _mm512_storeu_ps(x.as_mut_ptr(), v) };
        let max_step = |m, x| _mm512_max_ps(m, x);
        let mut max = [f32::NEG_INFINITY; R];
        for (sr, mr) in s.iter_mut().zip(max.iter_mut()) {
            let mut m = ninf;
            for (p, x) in sr.iter_mut().enumerate().take(panels) {
                let mut y = _mm512_add_ps(_mm512_mul_ps(load(x), sc), zero);
                if p >= full {
                    y = _mm512_mask_blend_ps(keep, ninf, y);
                }
                store(x, y);
                m = max_step(m, y);
            }
            *mr = tree(m, max_step);
        }
        let zero_rows = super::excluded_rows(s, &max, n);
        let mut sum = [0.0f32; R];
        for ((sr, &mr), sum) in s.iter_mut().zip(&max).zip(sum.iter_mut()) {
            let mut lanes = zero;
            let mv = _mm512_set1_ps(mr);
            for (p, x) in sr.iter_mut().enumerate().take(panels) {
                let e = exp_score_512(_mm512_sub_ps(load(x), mv));
                store(x, e);
                if p < full {
                    lanes = _mm512_add_ps(lanes, e);
                }
            }
            *sum = tree(lanes, |a, b| _mm512_add_ps(a, b));
        }
        // The partial panels' scores one by one, each row in ascending order, the rows side
        // by side (their chains of additions overlap).
        if full < panels {
            for j in 0..n % NR {
                for (sum, sr) in sum.iter_mut().zip(s.iter()) {
                    *sum += sr[full][j];
                }
            }
        }
        for ((sr, &sum), &z) in s.iter_mut().zip(&sum).zip(&zero_rows) {
            // exp(−inf − (−inf)) is NaN: a row whose maximum is −inf is zeros.
            let inv = _mm512_set1_ps(1.0 / sum);
            for x in sr.iter_mut().take(panels) {
                let y = if z { zero } else { _mm512_mul_ps(load(x), inv) };
                store(x, y);
            }
        }
        zero_rows
    }
}

/// Scales (and softcaps) one row of raw scores and applies the mask and causal limit: excluded
/// keys become −inf. Returns whether any key is allowed.
#[inline]
fn mask_row(
    row: &mut [f32],
    mask: &Mask,
    [b, h, i]: [usize; 3],
    scale: f32,
    causal: Option<usize>,
    softcap: f32,
    plain: bool,
) -> bool {
    if softcap > 0.0 {
        for sj in row.iter_mut() {
            *sj = softcap * libm::tanhf((scale * *sj) / softcap);
        }
    } else {
        for sj in row.iter_mut() {
            *sj *= scale;
        }
    }
    if plain {
        // No mask: ONNX adds a zero bias (which turns −0 into +0).
        for sj in row.iter_mut() {
            *sj += 0.0;
        }
        return !row.is_empty();
    }
    let mut any_allowed = false;
    for (j, sj) in row.iter_mut().enumerate() {
        let allowed_by_causal = causal.is_none_or(|off| j <= i.saturating_add(off));
        *sj = match mask.bias(b, h, i, j) {
            Some(bias) if allowed_by_causal => {
                any_allowed = true;
                *sj + bias
            }
            _ => f32::NEG_INFINITY,
        };
    }
    any_allowed
}

/// Whether every row of a `[n0, n1, n2]` × `width` tensor addressed by `l` lies inside `len`.
fn layout_fits(len: usize, l: Layout, [n0, n1, n2, width]: [usize; 4]) -> bool {
    if n0 == 0 || n1 == 0 || n2 == 0 {
        return true;
    }
    let last = (n0 - 1)
        .saturating_mul(l.batch)
        .saturating_add((n1 - 1).saturating_mul(l.head))
        .saturating_add((n2 - 1).saturating_mul(l.row));
    last.saturating_add(width) <= len
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, assert_close, ok, violates};
    use std::vec;
    use std::vec::Vec;

    type BiasFn<'a> = dyn Fn(usize, usize, usize, usize) -> f64 + 'a;

    /// Straightforward f64 reference over contiguous [B, H, L, d] tensors, following the ONNX
    /// reference (`op_attention.py`): bias = mask (+ causal), softcap before the bias, rows whose
    /// bias is all −inf give 0.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        d: AttnDims,
        bias: &BiasFn,
        scale: f32,
        causal: Option<usize>,
        softcap: f32,
    ) -> Vec<f32> {
        let mut out = vec![0.0f32; d.batch * d.q_heads * d.q_len * d.v_head_dim];
        let group = d.q_heads / d.kv_heads;
        for b in 0..d.batch {
            for h in 0..d.q_heads {
                let kh = h / group;
                for i in 0..d.q_len {
                    let mut s = vec![0.0f64; d.kv_len];
                    let mut all_masked = true;
                    for j in 0..d.kv_len {
                        let mut x = 0.0f64;
                        for c in 0..d.head_dim {
                            x += q[((b * d.q_heads + h) * d.q_len + i) * d.head_dim + c] as f64
                                * k[((b * d.kv_heads + kh) * d.kv_len + j) * d.head_dim + c] as f64;
                        }
                        x *= scale as f64;
                        if softcap > 0.0 {
                            x = softcap as f64 * (x / softcap as f64).tanh();
                        }
                        let mut bv = bias(b, h, i, j);
                        if causal.is_some_and(|off| j > i + off) {
                            bv = f64::NEG_INFINITY;
                        }
                        if bv != f64::NEG_INFINITY {
                            all_masked = false;
                        }
                        s[j] = x + bv;
                    }
                    if all_masked {
                        continue;
                    }
                    let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|&x| (x - max).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    for c in 0..d.v_head_dim {
                        let mut acc = 0.0;
                        for j in 0..d.kv_len {
                            acc += e[j] / sum
                                * v[((b * d.kv_heads + kh) * d.kv_len + j) * d.v_head_dim + c]
                                    as f64;
                        }
                        out[((b * d.q_heads + h) * d.q_len + i) * d.v_head_dim + c] = acc as f32;
                    }
                }
            }
        }
        out
    }

    fn dims(
        b: usize,
        hq: usize,
        hk: usize,
        lq: usize,
        lk: usize,
        dq: usize,
        dv: usize,
    ) -> AttnDims {
        AttnDims {
            batch: b,
            q_heads: hq,
            kv_heads: hk,
            q_len: lq,
            kv_len: lk,
            head_dim: dq,
            v_head_dim: dv,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn run4(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        d: AttnDims,
        mask: Mask,
        scale: f32,
        causal: Option<usize>,
        softcap: f32,
    ) -> Vec<f32> {
        let mut out = vec![f32::NAN; d.batch * d.q_heads * d.q_len * d.v_head_dim];
        let mut scores = vec![0.0; attention_scratch_len(&d)];
        ok(|| {
            attention(
                q,
                Layout::bhld(d.q_heads, d.q_len, d.head_dim),
                k,
                Layout::bhld(d.kv_heads, d.kv_len, d.head_dim),
                v,
                Layout::bhld(d.kv_heads, d.kv_len, d.v_head_dim),
                &mut out,
                Layout::bhld(d.q_heads, d.q_len, d.v_head_dim),
                mask,
                &mut scores,
                d,
                scale,
                causal,
                softcap,
            )
        });
        out
    }

    /// [`attention`] on contiguous [B, H, L, d] operands with `scratch` elements of scratch.
    #[allow(clippy::too_many_arguments)]
    fn run_scratch(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        d: AttnDims,
        mask: Mask,
        scale: f32,
        causal: Option<usize>,
        softcap: f32,
        scratch: usize,
        old: bool,
    ) -> Vec<f32> {
        let mut out = vec![f32::NAN; d.batch * d.q_heads * d.q_len * d.v_head_dim];
        let mut scores = vec![0.0; scratch];
        let f = if old { row_at_a_time } else { attention };
        ok(|| {
            f(
                q,
                Layout::bhld(d.q_heads, d.q_len, d.head_dim),
                k,
                Layout::bhld(d.kv_heads, d.kv_len, d.head_dim),
                v,
                Layout::bhld(d.kv_heads, d.kv_len, d.v_head_dim),
                &mut out,
                Layout::bhld(d.q_heads, d.q_len, d.v_head_dim),
                mask,
                &mut scores,
                d,
                scale,
                causal,
                softcap,
            )
        });
        out
    }

    fn bits(x: &[f32]) -> Vec<u32> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn broadcast_kv_equals_repeated_kv() {
        let d = AttnDims {
            batch: 3,
            q_heads: 2,
            kv_heads: 2,
            q_len: 4,
            kv_len: 5,
            head_dim: 3,
            v_head_dim: 3,
        };
        let mut rng = Rng::new(5);
        let q = rng.vec(3 * 4 * 6);
        let k1 = rng.vec(5 * 6);
        let v1 = rng.vec(5 * 6);
        let (k3, v3) = (k1.repeat(3), v1.repeat(3));
        let l = |len| Layout::blhd(2, len, 3);
        let mut s = vec![0.0; attention_scratch_len(&d)];
        let (mut want, mut got) = (vec![0.0; 3 * 4 * 6], vec![0.0; 3 * 4 * 6]);
        let scale = 1.0 / 3f32.sqrt();
        ok(|| {
            attention(
                &q,
                l(4),
                &k3,
                l(5),
                &v3,
                l(5),
                &mut want,
                l(4),
                Mask::None,
                &mut s,
                d,
                scale,
                None,
                0.0,
            )
        });
        ok(|| {
            attention(
                &q,
                l(4),
                &k1,
                l(5).broadcast(),
                &v1,
                l(5).broadcast(),
                &mut got,
                l(4),
                Mask::None,
                &mut s,
                d,
                scale,
                None,
                0.0,
            )
        });
        assert_eq!(got, want);
    }

    #[test]
    fn matches_onnxruntime_golden() {
        // onnxruntime 1.32, Attention-23, Q [1,2,3,4], K [1,1,5,4], V [1,1,5,2] (GQA 2:1),
        // q = sin(0.7·n), k = cos(0.3·n), v = sin(0.5·n + 1) over the flat index n.
        let d = dims(1, 2, 1, 3, 5, 4, 2);
        let make =
            |n: usize, f: fn(f32) -> f32| -> Vec<f32> { (0..n).map(|i| f(i as f32)).collect() };
        let q = make(24, |x| libm::sinf(0.7 * x));
        let k = make(20, |x| libm::cosf(0.3 * x));
        let v = make(10, |x| libm::sinf(0.5 * x + 1.0));
        // Bool mask [3, 5] with query row 1 fully masked and row 2 keeping keys 0, 2, 4.
        let keep: Vec<bool> = (0..15)
            .map(|n| n / 5 == 0 || (n / 5 == 2 && n % 2 == 0))
            .collect();
        let out = run4(
            &q,
            &k,
            &v,
            d,
            Mask::Keep(&keep, [0, 0, 5, 1]),
            0.5,
            None,
            0.0,
        );
        let want = [
            0.062_690_46,
            0.136_127_05,
            0.0,
            0.0,
            -0.152_018_17,
            -0.045_728_86,
            0.253_977_06,
            0.091_316_69,
            0.0,
            0.0,
            0.254_601_66,
            0.360_354_54,
        ];
        assert_close(&out, &want, 2e-6);
        // is_causal without a cache: top-left.
        let out = run4(&q, &k, &v, d, Mask::None, 0.5, Some(0), 0.0);
        let want = [
            0.841_471,
            0.997_495,
            0.891_849_9,
            0.701_115_67,
            0.704_017_64,
            0.596_787_33,
            0.841_471,
            0.997_495,
            0.878_609_2,
            0.779_010_65,
            0.781_689_05,
            0.719_989_9,
        ];
        assert_close(&out, &want, 2e-6);
        // softcap = 1.5.
        let out = run4(&q, &k, &v, d, Mask::None, 0.5, None, 1.5);
        let want = [
            0.047_518_447,
            0.105_452_046,
            0.100_535_2,
            -0.172_186_29,
            -0.128_468_84,
            -0.139_188_62,
            0.249_809_49,
            0.088_049_82,
            -0.200_315_92,
            -0.360_072_85,
            0.294_744_94,
            0.272_642_08,
        ];
        assert_close(&out, &want, 2e-6);
    }

    /// The BLInD heads (and the other short shapes of the test below) take the fused kernel:
    /// its scratch is the transposed keys, not the scores.
    #[test]
    fn short_heads_take_the_fused_kernel() {
        for (d, fused) in [
            (dims(1, 4, 4, 37, 37, 16, 16), true),
            (dims(10, 4, 4, 10, 37, 16, 16), true),
            (dims(10, 4, 4, 10, 10, 16, 16), true),
            (dims(2, 2, 1, 9, 64, 64, 32), true),
            (dims(1, 1, 1, 3, 65, 16, 16), false),
            (dims(2, 4, 2, 3, 7, 8, 5), false),
            (dims(1, 2, 2, 3, 0, 4, 4), false),
        ] {
            assert_eq!(fused_fits(&d), fused, "{d:?}");
            let want = if fused {
                d.head_dim * d.kv_len.div_ceil(16) * 16
            } else {
                d.q_len * d.kv_len
            };
            assert_eq!(attention_scratch_len(&d), want, "{d:?}");
        }
    }

    #[test]
    fn matches_naive_with_masks_causal_gqa_softcap() {
        let mut rng = Rng::new(40);
        let cases = [
            dims(1, 1, 1, 1, 1, 1, 1),
            dims(1, 4, 4, 6, 6, 16, 16),
            dims(2, 4, 2, 3, 7, 8, 5),
            dims(2, 6, 1, 5, 4, 3, 6),
            dims(1, 2, 2, 10, 37, 16, 16),
            dims(1, 2, 1, 37, 37, 16, 16),
            // Query blocks of sixteen, keys in whole and partial panels (the AVX-512 kernel
            // with queries in lanes).
            dims(1, 1, 1, 20, 16, 16, 16),
            dims(1, 1, 1, 17, 33, 16, 16),
            dims(2, 2, 2, 5, 64, 16, 16),
            dims(2, 1, 1, 10, 300, 20, 17),
            dims(2, 2, 1, 9, 64, 64, 32),
            dims(1, 1, 1, 11, 17, 7, 48),
            dims(1, 1, 1, 3, 65, 16, 16),
            dims(1, 2, 2, 3, 0, 4, 4),
        ];
        for d in cases {
            let q: Vec<f32> = rng.vec(d.batch * d.q_heads * d.q_len * d.head_dim);
            let k = rng.vec(d.batch * d.kv_heads * d.kv_len * d.head_dim);
            let v = rng.vec(d.batch * d.kv_heads * d.kv_len * d.v_head_dim);
            let scale = 2.0 / (d.head_dim as f32).sqrt();
            // Additive mask [B, 1, Lq, Lk] broadcast over heads, with some −inf.
            let add: Vec<f32> = (0..d.batch * d.q_len * d.kv_len)
                .map(|_| {
                    if rng.below(4) == 0 {
                        f32::NEG_INFINITY
                    } else {
                        rng.f32()
                    }
                })
                .collect();
            let add_s = [d.q_len * d.kv_len, 0, d.kv_len, 1];
            // Keep mask [H, Lk] broadcast over batch and rows.
            let keep: Vec<bool> = (0..d.q_heads * d.kv_len)
                .map(|_| rng.below(3) != 0)
                .collect();
            let keep_s = [0, d.kv_len, 0, 1];
            let none = |_: usize, _: usize, _: usize, _: usize| 0.0;
            let addf = |b: usize, _: usize, i: usize, j: usize| {
                add[b * add_s[0] + i * add_s[2] + j] as f64
            };
            let keepf = |_: usize, h: usize, _: usize, j: usize| {
                if keep[h * keep_s[1] + j] {
                    0.0
                } else {
                    f64::NEG_INFINITY
                }
            };
            let masks: [(Mask, &BiasFn); 3] = [
                (Mask::None, &none),
                (Mask::Additive(&add, add_s), &addf),
                (Mask::Keep(&keep, keep_s), &keepf),
            ];
            for (mask, f) in masks {
                for causal in [
                    None,
                    Some(0),
                    Some(d.kv_len.saturating_sub(d.q_len)),
                    Some(2),
                ] {
                    for softcap in [0.0, 1.5] {
                        let got = run4(&q, &k, &v, d, mask, scale, causal, softcap);
                        let want = naive(&q, &k, &v, d, f, scale, causal, softcap);
                        assert_close(&got, &want, 2e-5);
                        // Bit-identical to the row-at-a-time kernel, whatever the scratch.
                        let args = (&q[..], &k[..], &v[..], d, mask, scale, causal, softcap);
                        let one = d.kv_len.max(1);
                        let old = run_scratch(
                            args.0, args.1, args.2, d, mask, scale, causal, softcap, one, true,
                        );
                        assert_eq!(bits(&got), bits(&old));
                        for scratch in [one, 2 * one + 1, 3 * one] {
                            let o = run_scratch(
                                args.0, args.1, args.2, d, mask, scale, causal, softcap, scratch,
                                false,
                            );
                            assert_eq!(bits(&o), bits(&old), "scratch {scratch}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn softmax_panels_as_built_equal_the_generic_body() {
        fn check<const R: usize>(rng: &mut Rng, n: usize) {
            let panels = n.div_ceil(NR);
            let mut s = [[[0.0f32; NR]; FUSED_PANELS]; R];
            for (r, sr) in s.iter_mut().enumerate() {
                for (j, x) in sr.as_flattened_mut().iter_mut().take(n).enumerate() {
                    *x = match (r, j) {
                        (1, 0) => f32::NAN,
                        (2, _) => f32::NEG_INFINITY,
                        (3, 1) => f32::INFINITY,
                        _ => rng.f32() * 40.0 - 20.0,
                    };
                }
            }
            let mut want = s;
            let zw = softmax_panels(&mut want, panels, n, 0.25);
            let zg = wide::softmax_panels(&mut s, panels, n, 0.25);
            assert_eq!(zg, zw, "n={n} R={R}");
            for (g, w) in s
                .iter()
                .flatten()
                .flatten()
                .zip(want.iter().flatten().flatten())
            {
                assert!(
                    g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                    "n={n}"
                );
            }
        }
        let mut rng = Rng::new(31);
        for n in [1, 2, 10, 15, 16, 17, 37, 48, 63, 64] {
            check::<8>(&mut rng, n);
            check::<5>(&mut rng, n);
            check::<1>(&mut rng, n);
        }
    }

    /// Without a mask, a query whose every score is −inf gives zeros and a NaN score a NaN row,
    /// as in the row-at-a-time kernel; the other rows keep its bits.
    #[test]
    fn unmasked_special_scores_match_the_row_kernel() {
        let mut rng = Rng::new(44);
        // Query counts whose last lanes block is partial and overlaps the one before it
        // (AVX2: 8 lanes, AVX-512: 16), next to special rows.
        for q_len in [20, 19, 10, 9, 13, 30] {
            let d = dims(1, 1, 1, q_len, 37, 16, 16);
            let mut q: Vec<f32> = rng.vec(d.q_len * 16);
            let mut k: Vec<f32> = rng.vec(d.kv_len * 16);
            let v = rng.vec(d.kv_len * 16);
            for j in 0..d.kv_len {
                k[j * 16] = -1.0 - k[j * 16];
            }
            let last = q_len - 3;
            q[3 * 16..4 * 16].fill(0.0);
            q[3 * 16] = f32::INFINITY;
            q[5 * 16 + 7] = f32::NAN;
            q[last * 16] = f32::NEG_INFINITY;
            let got = run4(&q, &k, &v, d, Mask::None, 0.25, None, 0.0);
            let old = run_scratch(&q, &k, &v, d, Mask::None, 0.25, None, 0.0, 37, true);
            assert!(got[3 * 16..4 * 16].iter().all(|&x| x == 0.0));
            assert!(got[5 * 16..6 * 16].iter().all(|x| x.is_nan()));
            for (i, (g, o)) in got.iter().zip(&old).enumerate() {
                assert!(
                    g.to_bits() == o.to_bits() || (g.is_nan() && o.is_nan()),
                    "q_len {q_len}, element {i}"
                );
            }
        }
    }

    /// Heads whose last block has one to three queries (AVX2 builds run those tails of several
    /// heads in one lanes block, each lane with its own keys): the bits of the row kernel, for
    /// head counts that fill the block or leave lanes empty, grouped-query heads, and special
    /// values in a tail query.
    #[test]
    fn short_tails_of_several_heads_match_the_row_kernel() {
        let mut rng = Rng::new(45);
        for (b, hq, hk) in [
            (1, 4, 4),
            (3, 4, 2),
            (2, 5, 5),
            (1, 8, 1),
            (2, 3, 3),
            (1, 2, 2),
        ] {
            for q_len in [1, 2, 3, 9, 10, 11, 18] {
                for kv_len in [1, 6, 10, 16] {
                    let d = dims(b, hq, hk, q_len, kv_len, 16, 16);
                    let mut q = rng.vec(b * hq * q_len * 16);
                    let k = rng.vec(b * hk * kv_len * 16);
                    let v = rng.vec(b * hk * kv_len * 16);
                    // The last query of head 1 (a tail query) all −inf scores, of head 0 NaN.
                    let row = |h: usize| ((h * q_len) + q_len - 1) * 16;
                    q[row(0) + 3] = f32::NAN;
                    if hq > 1 {
                        q[row(1)..row(1) + 16].fill(0.0);
                        q[row(1)] = f32::NEG_INFINITY;
                    }
                    let got = run4(&q, &k, &v, d, Mask::None, 0.25, None, 0.0);
                    let old = run_scratch(&q, &k, &v, d, Mask::None, 0.25, None, 0.0, 64, true);
                    for (i, (g, o)) in got.iter().zip(&old).enumerate() {
                        assert!(
                            g.to_bits() == o.to_bits() || (g.is_nan() && o.is_nan()),
                            "{d:?}, element {i}: {g:e} vs {o:e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn fully_masked_rows_are_zero() {
        let d = dims(1, 1, 1, 2, 3, 2, 2);
        let q = [1.0, 2.0, 3.0, 4.0];
        let k = [1.0; 6];
        let v = [5.0; 6];
        let add = [f32::NEG_INFINITY; 6];
        let out = run4(
            &q,
            &k,
            &v,
            d,
            Mask::Additive(&add, [0, 0, 3, 1]),
            1.0,
            None,
            0.0,
        );
        assert_eq!(out, [0.0; 4]);
        let keep = [false, false, false, true, true, true];
        let out = run4(
            &q,
            &k,
            &v,
            d,
            Mask::Keep(&keep, [0, 0, 3, 1]),
            1.0,
            None,
            0.0,
        );
        assert_eq!(out, [0.0, 0.0, 5.0, 5.0]);
        // A score of −inf on every allowed key also gives 0, not NaN.
        let kinf = [f32::NEG_INFINITY; 6];
        let out = run4(&[1.0; 4], &kinf, &v, d, Mask::None, 1.0, None, 0.0);
        assert_eq!(out, [0.0; 4]);
    }

    #[test]
    fn three_d_layout_equals_four_d() {
        let mut rng = Rng::new(41);
        let d = dims(2, 4, 2, 5, 6, 8, 8);
        let (b, hq, hk, lq, lk, e) = (
            d.batch, d.q_heads, d.kv_heads, d.q_len, d.kv_len, d.head_dim,
        );
        let q4 = rng.vec(b * hq * lq * e);
        let k4 = rng.vec(b * hk * lk * e);
        let v4 = rng.vec(b * hk * lk * e);
        let want = run4(&q4, &k4, &v4, d, Mask::None, 0.3, Some(1), 0.0);
        // [B, H, L, d] → [B, L, H·d].
        let to3 = |x: &[f32], h: usize, l: usize| {
            let mut y = vec![0.0; x.len()];
            for bb in 0..b {
                for hh in 0..h {
                    for ll in 0..l {
                        for c in 0..e {
                            y[((bb * l + ll) * h + hh) * e + c] =
                                x[((bb * h + hh) * l + ll) * e + c];
                        }
                    }
                }
            }
            y
        };
        let (q3, k3, v3) = (to3(&q4, hq, lq), to3(&k4, hk, lk), to3(&v4, hk, lk));
        let mut out3 = vec![0.0; want.len()];
        let mut scores = vec![0.0; lk];
        ok(|| {
            attention(
                &q3,
                Layout::blhd(hq, lq, e),
                &k3,
                Layout::blhd(hk, lk, e),
                &v3,
                Layout::blhd(hk, lk, e),
                &mut out3,
                Layout::blhd(hq, lq, e),
                Mask::None,
                &mut scores,
                d,
                0.3,
                Some(1),
                0.0,
            )
        });
        assert_eq!(out3, to3(&want, hq, lq));
    }

    #[test]
    fn short_slices_do_not_panic() {
        let d = dims(1, 2, 1, 3, 4, 2, 2);
        let x = [0.5f32; 64];
        let l = Layout::bhld(2, 4, 2);
        let mut out = [0.0f32; 12];
        let mut scores = [0.0f32; 4];
        let run = |q: &[f32], k: &[f32], out: &mut [f32], scores: &mut [f32], mask: Mask, d| {
            attention(q, l, k, l, k, l, out, l, mask, scores, d, 1.0, Some(0), 0.0)
        };
        violates(|| run(&x[..3], &x, &mut out, &mut scores, Mask::None, d));
        violates(|| run(&x, &x[..5], &mut out, &mut scores, Mask::None, d));
        violates(|| run(&x, &x, &mut out[..5], &mut scores, Mask::None, d));
        violates(|| run(&x, &x, &mut out, &mut scores[..2], Mask::None, d));
        violates(|| {
            run(
                &x,
                &x,
                &mut out,
                &mut scores,
                Mask::Keep(&[true; 3], [0, 0, 1, 1]),
                d,
            )
        });
        violates(|| {
            run(
                &x,
                &x,
                &mut out,
                &mut scores,
                Mask::Additive(&[0.0; 2], [9, 9, 9, 9]),
                d,
            )
        });
        violates(|| {
            run(
                &x,
                &x,
                &mut out,
                &mut scores,
                Mask::None,
                AttnDims { kv_heads: 0, ..d },
            )
        });
        violates(|| {
            run(
                &x,
                &x,
                &mut out,
                &mut scores,
                Mask::None,
                AttnDims {
                    q_heads: 3,
                    kv_heads: 2,
                    ..d
                },
            )
        });
        violates(|| {
            run(
                &x,
                &x,
                &mut out,
                &mut scores,
                Mask::None,
                AttnDims {
                    batch: usize::MAX,
                    q_len: usize::MAX,
                    ..d
                },
            )
        });
    }
}
