//! ONNX `GRU` (default activations: sigmoid for the update and reset gates, tanh for the hidden
//! gate), one direction at a time.
//!
//! Weights use the ONNX layout and gate order `z, r, h`, one direction's slice:
//! `w` is `[3·hidden, input]`, `r` is `[3·hidden, hidden]` (row `g·hidden + j` is gate `g`'s
//! weights for unit `j`), `b` is `[6·hidden]` = `Wb_z, Wb_r, Wb_h, Rb_z, Rb_r, Rb_h`. Every gate
//! pre-activation is a dot product of contiguous rows, summed in ascending order, and the terms
//! are added in the order of the ONNX reference implementation:
//!
//! - `z = σ((x·W_zᵀ + h·R_zᵀ) + (Wb_z + Rb_z))`, `r` likewise;
//! - `linear_before_reset = false`: `h̃ = tanh(((x·W_hᵀ + (r ⊙ h)·R_hᵀ) + Wb_h) + Rb_h)`;
//! - `linear_before_reset = true`: `h̃ = tanh((x·W_hᵀ + r ⊙ (h·R_hᵀ + Rb_h)) + Wb_h)`;
//! - `h' = (1 − z) ⊙ h̃ + z ⊙ h`.
//!
//! `clip`, when given, clamps each pre-activation to `[−clip, clip]` before σ / tanh.

use crate::gemm::{BSrc, NR, Strided, gemm_packed_strided, gemm_strided, packed_len};
use crate::strided::{sub, sub_mut};

/// Sizes of a [`gru`] call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GruDims {
    /// Time steps.
    pub seq: usize,
    /// Batch size.
    pub batch: usize,
    /// Input features.
    pub input: usize,
    /// Hidden units.
    pub hidden: usize,
}

/// Scratch elements [`gru_cell`] needs at least: `6·hidden` (the batch rows then run one at a
/// time). [`gru_cell_scratch_len_batched`] lets the whole batch run as one group (fastest).
pub const fn gru_cell_scratch_len(hidden: usize) -> usize {
    hidden.saturating_mul(6)
}

/// Scratch elements for [`gru_cell`] to run all `batch` rows as one group: `6·batch·hidden`
/// (any multiple of `6·hidden` in between runs that many rows per group; results are
/// identical).
pub const fn gru_cell_scratch_len_batched(batch: usize, hidden: usize) -> usize {
    let rows = if batch == 0 { 1 } else { batch };
    gru_cell_scratch_len(hidden).saturating_mul(rows)
}

/// Scratch elements [`gru`] needs: `8·batch·hidden` (the running state, double buffered, plus
/// [`gru_cell_scratch_len_batched`]; at least `2·batch·hidden + 6·hidden`, which runs the batch
/// one row at a time).
pub const fn gru_scratch_len(dims: &GruDims) -> usize {
    dims.batch
        .saturating_mul(dims.hidden)
        .saturating_mul(2)
        .saturating_add(gru_cell_scratch_len_batched(dims.batch, dims.hidden))
}

/// Elements of `W` `[3·hidden, input]` packed by [`pack_gru_w`].
pub const fn gru_w_packed_len(input: usize, hidden: usize) -> usize {
    packed_len(input, hidden.saturating_mul(3))
}

/// Elements of `R` `[3·hidden, hidden]` packed by [`pack_gru_r`].
pub const fn gru_r_packed_len(hidden: usize) -> usize {
    packed_len(hidden, hidden.saturating_mul(2)).saturating_add(packed_len(hidden, hidden))
}

/// Packs one direction's ONNX `W` `[3·hidden, input]` for [`gru_packed`] / [`gru_cell_packed`]
/// (the compiler calls it at compile time): [`crate::gemm::pack_bt`] of the whole matrix.
///
/// Contract: `w.len() == 3·hidden·input`, `out.len() == gru_w_packed_len(input, hidden)`.
pub fn pack_gru_w(w: &[f32], input: usize, hidden: usize, out: &mut [f32]) {
    contract!(
        w.len() == hidden.saturating_mul(3).saturating_mul(input)
            && out.len() == gru_w_packed_len(input, hidden)
    );
    crate::gemm::pack_bt(w, input, hidden.saturating_mul(3), out);
}

/// Packs one direction's ONNX `R` `[3·hidden, hidden]` for [`gru_packed`] /
/// [`gru_cell_packed`]: the `z, r` rows (`2·hidden` columns) and the `h` rows, each by
/// [`crate::gemm::pack_bt`], one after the other.
///
/// Contract: `r.len() == 3·hidden·hidden`, `out.len() == gru_r_packed_len(hidden)`.
pub fn pack_gru_r(r: &[f32], hidden: usize, out: &mut [f32]) {
    contract!(
        r.len() == hidden.saturating_mul(3).saturating_mul(hidden)
            && out.len() == gru_r_packed_len(hidden)
    );
    let h2 = hidden.saturating_mul(2);
    let zr = h2.saturating_mul(hidden);
    let pz = packed_len(hidden, h2);
    let (Some(rz), Some(rh)) = (r.get(..zr), r.get(zr..)) else {
        return;
    };
    let Some((oz, oh)) = out.split_at_mut_checked(pz) else {
        return;
    };
    crate::gemm::pack_bt(rz, hidden, h2, oz);
    crate::gemm::pack_bt(rh, hidden, hidden, oh);
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    crate::math::sigmoid(x)
}

/// Clamps to `[-c, c]` without `f32::clamp` (which panics on a NaN or negative bound).
#[inline]
fn clip_to(x: f32, clip: Option<f32>) -> f32 {
    match clip {
        Some(c) => x.max(-c).min(c),
        None => x,
    }
}

/// One GRU step for a batch: `h_out = GRU(x, h)` with the formulas in the module docs (no clip).
///
/// `x` is `[batch, input]`, `h` and `h_out` are `[batch, hidden]`, `b` is `[6·hidden]` or `None`
/// (zeros); `scratch` holds at least [`gru_cell_scratch_len`]`(hidden)` elements.
///
/// Contract: the sizes above, `w.len() == 3·hidden·input`, `r.len() == 3·hidden·hidden`.
#[allow(clippy::too_many_arguments)]
pub fn gru_cell(
    x: &[f32],
    h: &[f32],
    w: &[f32],
    r: &[f32],
    b: Option<&[f32]>,
    h_out: &mut [f32],
    scratch: &mut [f32],
    batch: usize,
    input: usize,
    hidden: usize,
    linear_before_reset: bool,
) {
    let bh = batch.saturating_mul(hidden);
    contract!(
        x.len() == batch.saturating_mul(input)
            && h.len() == bh
            && h_out.len() == bh
            && weights_ok(w, r, b, input, hidden)
            && scratch.len() >= gru_cell_scratch_len(hidden)
    );
    cell(
        x,
        h,
        Weights::Onnx { w, r },
        b,
        h_out,
        scratch,
        [batch, input, hidden],
        linear_before_reset,
        None,
    );
}

/// [`gru_cell`] with `w` and `r` pre-packed by [`pack_gru_w`] and [`pack_gru_r`] (same results,
/// bit for bit; no weight re-packing per call).
///
/// Contract: as [`gru_cell`], with `w.len() == gru_w_packed_len(input, hidden)` and
/// `r.len() == gru_r_packed_len(hidden)`.
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_packed(
    x: &[f32],
    h: &[f32],
    w_packed: &[f32],
    r_packed: &[f32],
    b: Option<&[f32]>,
    h_out: &mut [f32],
    scratch: &mut [f32],
    batch: usize,
    input: usize,
    hidden: usize,
    linear_before_reset: bool,
) {
    let bh = batch.saturating_mul(hidden);
    contract!(
        x.len() == batch.saturating_mul(input)
            && h.len() == bh
            && h_out.len() == bh
            && packed_ok(w_packed, r_packed, b, input, hidden)
            && scratch.len() >= gru_cell_scratch_len(hidden)
    );
    cell(
        x,
        h,
        Weights::Packed {
            w: w_packed,
            r: r_packed,
        },
        b,
        h_out,
        scratch,
        [batch, input, hidden],
        linear_before_reset,
        None,
    );
}

/// One GRU step whose input products are already computed: `gates` `[batch, 3·hidden]` holds
/// `x·Wᵀ + Wb` in the ONNX gate order `z, r, h` (for instance looked up from tables that the
/// compiler folded from an embedding and `W`), `r_packed` is packed by [`pack_gru_r`], and `rb`
/// is `R`'s bias `[3·hidden]` (`None`: zeros). Otherwise as [`gru_cell_packed`], whose
/// formulas it computes with `Wb` moved into `gates`.
///
/// Contract: `gates.len() == 3·batch·hidden`, `h.len() == h_out.len() == batch·hidden`,
/// `r_packed.len() == gru_r_packed_len(hidden)`, `rb.len() == 3·hidden`, `scratch.len() >=
/// gru_cell_scratch_len(hidden)`.
#[allow(clippy::too_many_arguments)]
pub fn gru_gates_packed(
    gates: &[f32],
    h: &[f32],
    r_packed: &[f32],
    rb: Option<&[f32]>,
    h_out: &mut [f32],
    scratch: &mut [f32],
    batch: usize,
    hidden: usize,
    linear_before_reset: bool,
) {
    let bh = batch.saturating_mul(hidden);
    let h3 = hidden.saturating_mul(3);
    contract!(
        gates.len() == bh.saturating_mul(3)
            && h.len() == bh
            && h_out.len() == bh
            && r_packed.len() == gru_r_packed_len(hidden)
            && rb.is_none_or(|b| b.len() == h3)
            && scratch.len() >= gru_cell_scratch_len(hidden)
    );
    // `Wb` is inside `gates`: that half of the bias reads zero.
    let wts = Weights::Gates { r: r_packed };
    let dims = [batch, h3, hidden];
    cell_with(
        gates,
        h,
        wts,
        &[],
        rb.unwrap_or_default(),
        h_out,
        scratch,
        dims,
        linear_before_reset,
        None,
    );
}

fn packed_ok(w: &[f32], r: &[f32], b: Option<&[f32]>, input: usize, hidden: usize) -> bool {
    w.len() == gru_w_packed_len(input, hidden)
        && r.len() == gru_r_packed_len(hidden)
        && b.is_none_or(|b| b.len() == hidden.saturating_mul(6))
}

fn weights_ok(w: &[f32], r: &[f32], b: Option<&[f32]>, input: usize, hidden: usize) -> bool {
    let h3 = hidden.saturating_mul(3);
    w.len() == h3.saturating_mul(input)
        && r.len() == h3.saturating_mul(hidden)
        && b.is_none_or(|b| b.len() == hidden.saturating_mul(6))
}

/// Gate weights: in the ONNX layout (`B` panels packed on the stack by every product) or
/// pre-packed by [`pack_gru_w`] / [`pack_gru_r`].
#[derive(Clone, Copy)]
enum Weights<'a> {
    Onnx {
        w: &'a [f32],
        r: &'a [f32],
    },
    Packed {
        w: &'a [f32],
        r: &'a [f32],
    },
    /// The input products are given (the `x` operand is `gates` `[batch, 3·hidden]`); `r` is
    /// pre-packed.
    Gates {
        r: &'a [f32],
    },
}

/// Which gates' columns of `h·Rᵀ` a product of [`Weights::h_gates`] computes.
#[derive(Clone, Copy, PartialEq, Eq)]
enum GateCols {
    /// The `z` and `r` gates, `2H` columns.
    Zr,
    /// The hidden gate, `H` columns.
    Hidden,
    /// All three, `3H` columns.
    All,
}

impl Weights<'_> {
    /// The input gates `[g][0..3H]` (row stride 3H), `x[g][..input] · Wᵀ`: written to `out` by
    /// the product, or `x` itself when the gates are given (read in place, not copied). `None`
    /// when given gates are shorter than `g` rows.
    fn x_gates<'s>(
        &self,
        x: &'s [f32],
        g: usize,
        input: usize,
        hidden: usize,
        out: &'s mut [f32],
    ) -> Option<&'s [f32]> {
        let h3 = hidden.saturating_mul(3);
        match *self {
            Weights::Onnx { w, .. } => gemm_strided(
                &Strided {
                    a: x,
                    lda: input,
                    b: BSrc::Cols(w, input),
                    bias: None,
                    m: g,
                    k: input,
                    n: h3,
                    ldo: h3,
                },
                out,
            ),
            Weights::Packed { w, .. } => gemm_packed_strided(x, input, g, input, w, h3, out, h3),
            Weights::Gates { .. } => return x.get(..g.saturating_mul(h3)),
        }
        Some(out)
    }

    /// `out[g][cols] = a[g][..H] · R_gᵀ` (row stride 3H) for the gates `g` of `gates`; `All`
    /// gives each element the operations of the `Zr` and `Hidden` products. Packed, `All`
    /// needs `2H` to be a multiple of the panel width, so that the two packed parts lie as
    /// one packing of the `3H` columns; `false`, with nothing written, when it is not.
    fn h_gates(
        &self,
        a: &[f32],
        g: usize,
        hidden: usize,
        gates: GateCols,
        out: &mut [f32],
    ) -> bool {
        let h2 = hidden.saturating_mul(2);
        let h3 = hidden.saturating_mul(3);
        let (first, n) = match gates {
            GateCols::Zr => (0, h2),
            GateCols::Hidden => (h2, hidden),
            GateCols::All => (0, h3),
        };
        match *self {
            Weights::Onnx { r, .. } => {
                let rows =
                    first.saturating_mul(hidden)..first.saturating_add(n).saturating_mul(hidden);
                let part = r.get(rows).unwrap_or_default();
                gemm_strided(
                    &Strided {
                        a,
                        lda: hidden,
                        b: BSrc::Cols(part, hidden),
                        bias: None,
                        m: g,
                        k: hidden,
                        n,
                        ldo: h3,
                    },
                    out,
                );
            }
            Weights::Packed { r, .. } | Weights::Gates { r, .. } => {
                if gates == GateCols::All && !h2.is_multiple_of(NR) {
                    return false;
                }
                let zr_len = packed_len(hidden, h2);
                let part = match gates {
                    GateCols::Zr => r.get(..zr_len),
                    GateCols::Hidden => r.get(zr_len..),
                    GateCols::All => Some(r),
                };
                gemm_packed_strided(a, hidden, g, hidden, part.unwrap_or_default(), n, out, h3);
            }
        }
        true
    }
}

/// Body of [`gru_cell`] with an optional clip: the batch rows in groups of as many as the
/// scratch holds (`6·hidden` per row: the `x` and `h` gate products), each group's gate
/// products as register-blocked GEMMs. Stops early when a slice is too short.
#[allow(clippy::too_many_arguments)]
fn cell(
    x: &[f32],
    h: &[f32],
    wts: Weights,
    b: Option<&[f32]>,
    h_out: &mut [f32],
    scratch: &mut [f32],
    dims: [usize; 3],
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    let h3 = dims[2].saturating_mul(3);
    let (w, r) = b.and_then(|b| b.split_at_checked(h3)).unwrap_or_default();
    cell_with(
        x,
        h,
        wts,
        w,
        r,
        h_out,
        scratch,
        dims,
        linear_before_reset,
        clip,
    );
}

/// Columns per step of [`cell_with`]'s bias loops: the bias of a step is copied into arrays
/// once for all rows of the group, and the loops over fixed-size arrays vectorise (zipping a
/// row with the bias compiled to a scalar loop).
const CHUNK: usize = 16;

/// Elements `lo..lo + w` (`w ≤ 16`) of a bias half in an array, zeros after them and for an
/// absent (empty) half.
#[inline(always)]
fn bias_chunk(b: &[f32], lo: usize, w: usize) -> [f32; CHUNK] {
    let mut c = [0.0f32; CHUNK];
    let part = b.get(lo..lo.saturating_add(w)).unwrap_or_default();
    for (d, &v) in c.iter_mut().zip(part) {
        *d = v;
    }
    c
}

/// [`cell`] with the bias in its two halves, `Wb` and `Rb` (`3·hidden` each in the gate order
/// `z, r, h`; an empty half reads as zeros).
#[allow(clippy::too_many_arguments)]
fn cell_with(
    x: &[f32],
    h: &[f32],
    wts: Weights,
    wb: &[f32],
    rb: &[f32],
    h_out: &mut [f32],
    scratch: &mut [f32],
    [batch, input, hidden]: [usize; 3],
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    let (Some(h2), Some(h3), Some(h6)) = (
        hidden.checked_mul(2),
        hidden.checked_mul(3),
        hidden.checked_mul(6),
    ) else {
        return;
    };
    let Some(group) = scratch.len().checked_div(h6).map(|g| g.min(batch)) else {
        return; // hidden == 0
    };
    if group == 0 {
        return;
    }
    let mut b0 = 0;
    while b0 < batch {
        let g = group.min(batch - b0);
        let (Some(xs), Some(hs), Some(outs)) = (
            b0.checked_mul(input)
                .and_then(|s| sub(x, s, g.saturating_mul(input))),
            b0.checked_mul(hidden)
                .and_then(|s| sub(h, s, g.saturating_mul(hidden))),
            b0.checked_mul(hidden)
                .and_then(|s| sub_mut(h_out, s, g.saturating_mul(hidden))),
        ) else {
            return;
        };
        let gh3 = g.saturating_mul(h3);
        let Some((xbuf, rest)) = scratch.split_at_mut_checked(gh3) else {
            return;
        };
        let Some(hg) = rest.get_mut(..gh3) else {
            return;
        };
        let Some(xg) = wts.x_gates(xs, g, input, hidden, xbuf) else {
            return;
        };
        // With the reset gate after the product, the hidden gate's `h·R_hᵀ` does not wait for
        // `r`: one product for all three gates.
        let merged = linear_before_reset && wts.h_gates(hs, g, hidden, GateCols::All, hg);
        if !merged {
            wts.h_gates(hs, g, hidden, GateCols::Zr, hg);
        }
        // z and r, their terms added and activated in one pass, in place of their h·Rᵀ. The
        // sigmoids in a pass of their own, four registers' chains side by side, timed the same
        // on a Zen 5 core (`scripts/ab-runtime.sh`, AR head ±0.0 %).
        for lo in (0..h2).step_by(CHUNK) {
            let w = CHUNK.min(h2 - lo);
            let (bw, br) = (bias_chunk(wb, lo, w), bias_chunk(rb, lo, w));
            let mut b = [0.0f32; CHUNK];
            for ((d, u), v) in b.iter_mut().zip(bw).zip(br) {
                *d = u + v;
            }
            for (xrow, hrow) in xg.chunks_exact(h3).zip(hg.chunks_exact_mut(h3)) {
                let (Some(xc), Some(hc)) = (sub(xrow, lo, w), sub_mut(hrow, lo, w)) else {
                    return;
                };
                for ((a, &xv), &bv) in hc.iter_mut().zip(xc).zip(&b) {
                    *a = sigmoid(clip_to((xv + *a) + bv, clip));
                }
            }
        }
        if linear_before_reset {
            if let (false, Some(hh)) = (merged, hg.get_mut(h2..)) {
                wts.h_gates(hs, g, hidden, GateCols::Hidden, hh);
            }
        } else {
            // r ⊙ h, parked in the output rows, is the hidden gate's left operand.
            for ((o, hrow), grow) in outs
                .chunks_exact_mut(hidden)
                .zip(hs.chunks_exact(hidden))
                .zip(hg.chunks_exact(h3))
            {
                for ((p, &hj), &rj) in o
                    .iter_mut()
                    .zip(hrow)
                    .zip(grow.get(hidden..).unwrap_or_default())
                {
                    *p = rj * hj;
                }
            }
            let Some(hh) = hg.get_mut(h2..) else {
                return;
            };
            wts.h_gates(outs, g, hidden, GateCols::Hidden, hh);
        }
        // Candidate state and the new hidden state.
        for lo in (0..hidden).step_by(CHUNK) {
            let w = CHUNK.min(hidden - lo);
            let (bw, br) = (bias_chunk(wb, h2 + lo, w), bias_chunk(rb, h2 + lo, w));
            for ((o, xrow), grow) in outs
                .chunks_exact_mut(hidden)
                .zip(xg.chunks_exact(h3))
                .zip(hg.chunks_exact(h3))
            {
                let (Some(o), Some(xh), Some(rg), Some(hh)) = (
                    sub_mut(o, lo, w),
                    sub(xrow, h2 + lo, w),
                    sub(grow, hidden + lo, w),
                    sub(grow, h2 + lo, w),
                ) else {
                    return;
                };
                let parts = xh.iter().zip(rg).zip(hh).zip(bw.iter().zip(&br));
                for (o, (((&xv, &rj), &hd), (&bw, &br))) in o.iter_mut().zip(parts) {
                    let pre = if linear_before_reset {
                        (xv + rj * (hd + br)) + bw
                    } else {
                        ((xv + hd) + bw) + br
                    };
                    *o = clip_to(pre, clip);
                }
            }
        }
        for ((o, hrow), grow) in outs
            .chunks_exact_mut(hidden)
            .zip(hs.chunks_exact(hidden))
            .zip(hg.chunks_exact(h3))
        {
            let z = grow.get(..hidden).unwrap_or_default();
            // tanh and the blend in passes of their own, so that they vectorise.
            for o in o.iter_mut() {
                *o = crate::math::tanh(*o);
            }
            for ((o, &hj), &zj) in o.iter_mut().zip(hrow).zip(z) {
                *o = (1.0 - zj) * *o + zj * hj;
            }
        }
        b0 += g;
    }
}

/// The size contract of [`gru`] and [`gru_packed`] beyond the weights.
fn seq_ok(
    x: &[f32],
    h0: Option<&[f32]>,
    y: Option<&[f32]>,
    y_step_stride: usize,
    y_h: Option<&[f32]>,
    scratch: &[f32],
    dims: GruDims,
) -> bool {
    let bh = dims.batch.saturating_mul(dims.hidden);
    x.len()
        == dims
            .seq
            .saturating_mul(dims.batch.saturating_mul(dims.input))
        && h0.is_none_or(|h| h.len() == bh)
        && y_h.is_none_or(|h| h.len() == bh)
        && y.is_none_or(|y| {
            dims.seq == 0
                || (y_step_stride >= bh
                    && (dims.seq - 1)
                        .saturating_mul(y_step_stride)
                        .saturating_add(bh)
                        <= y.len())
        })
        && scratch.len()
            >= bh
                .saturating_mul(2)
                .saturating_add(gru_cell_scratch_len(dims.hidden))
}

/// ONNX `GRU` over a whole sequence for ONE direction (the compiler calls it once per direction
/// of a bidirectional GRU, with that direction's weight slices and output offsets).
///
/// - `x`: `[seq, batch, input]`; with `reverse` the steps run `t = seq−1 … 0`.
/// - `w`, `r`, `b`: this direction's weights (module docs); `b = None` means zeros.
/// - `h0`: `[batch, hidden]` initial state (`None`: zeros).
/// - `y`: per-step states; step `t`'s `[batch, hidden]` block (contiguous) is written at
///   `t·y_step_stride`. For ONNX `Y` `[seq, num_directions, batch, hidden]` pass the view that
///   starts at `direction·batch·hidden` and `y_step_stride = num_directions·batch·hidden`.
/// - `y_h`: `[batch, hidden]` final state (the state after the last step processed, i.e. the one
///   for `t = 0` when `reverse`); `h0` when `seq = 0`.
/// - `scratch`: [`gru_scratch_len`] = `8·batch·hidden` elements for full speed; at least
///   `2·batch·hidden + 6·hidden` (the batch rows then run one at a time).
/// - `clip`: clamps every gate pre-activation to `[−clip, clip]`.
///
/// `layout = 1` (batch-major) tensors and `sequence_lens` are not supported: the compiler
/// transposes or rejects them.
///
/// Contract: `x.len() == seq·batch·input`, weights as [`gru_cell`], `h0.len() == y_h.len() ==
/// batch·hidden`, `y_step_stride >= batch·hidden` and `y` holds `(seq−1)·y_step_stride +
/// batch·hidden` elements when `seq > 0`, scratch as above.
#[allow(clippy::too_many_arguments)]
pub fn gru(
    x: &[f32],
    w: &[f32],
    r: &[f32],
    b: Option<&[f32]>,
    h0: Option<&[f32]>,
    y: Option<&mut [f32]>,
    y_step_stride: usize,
    y_h: Option<&mut [f32]>,
    scratch: &mut [f32],
    dims: GruDims,
    reverse: bool,
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    contract!(
        weights_ok(w, r, b, dims.input, dims.hidden)
            && seq_ok(
                x,
                h0,
                y.as_deref(),
                y_step_stride,
                y_h.as_deref(),
                scratch,
                dims
            )
    );
    run_seq(
        x,
        Weights::Onnx { w, r },
        b,
        h0,
        y,
        y_step_stride,
        y_h,
        scratch,
        dims,
        reverse,
        linear_before_reset,
        clip,
    );
}

/// [`gru`] with `w` and `r` pre-packed by [`pack_gru_w`] and [`pack_gru_r`] (same results, bit
/// for bit; no weight re-packing per step).
///
/// Contract: as [`gru`], with `w.len() == gru_w_packed_len(input, hidden)` and
/// `r.len() == gru_r_packed_len(hidden)`.
#[allow(clippy::too_many_arguments)]
pub fn gru_packed(
    x: &[f32],
    w_packed: &[f32],
    r_packed: &[f32],
    b: Option<&[f32]>,
    h0: Option<&[f32]>,
    y: Option<&mut [f32]>,
    y_step_stride: usize,
    y_h: Option<&mut [f32]>,
    scratch: &mut [f32],
    dims: GruDims,
    reverse: bool,
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    contract!(
        packed_ok(w_packed, r_packed, b, dims.input, dims.hidden)
            && seq_ok(
                x,
                h0,
                y.as_deref(),
                y_step_stride,
                y_h.as_deref(),
                scratch,
                dims
            )
    );
    run_seq(
        x,
        Weights::Packed {
            w: w_packed,
            r: r_packed,
        },
        b,
        h0,
        y,
        y_step_stride,
        y_h,
        scratch,
        dims,
        reverse,
        linear_before_reset,
        clip,
    );
}

/// The body of [`gru`] and [`gru_packed`].
#[allow(clippy::too_many_arguments)]
fn run_seq(
    x: &[f32],
    wts: Weights,
    b: Option<&[f32]>,
    h0: Option<&[f32]>,
    mut y: Option<&mut [f32]>,
    y_step_stride: usize,
    y_h: Option<&mut [f32]>,
    scratch: &mut [f32],
    dims: GruDims,
    reverse: bool,
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    let GruDims {
        seq,
        batch,
        input,
        hidden,
    } = dims;
    let bh = batch.saturating_mul(hidden);
    let bi = batch.saturating_mul(input);
    let Some((cur, rest)) = scratch.split_at_mut_checked(bh) else {
        return;
    };
    let Some((next, cell_scratch)) = rest.split_at_mut_checked(bh) else {
        return;
    };
    match h0 {
        Some(h0) => {
            cur.fill(0.0);
            for (c, &v) in cur.iter_mut().zip(h0) {
                *c = v;
            }
        }
        None => cur.fill(0.0),
    }
    let mut cur = cur;
    let mut next = next;
    for step in 0..seq {
        let t = if reverse { seq - 1 - step } else { step };
        let Some(xt) = t.checked_mul(bi).and_then(|s| sub(x, s, bi)) else {
            return;
        };
        cell(
            xt,
            cur,
            wts,
            b,
            next,
            cell_scratch,
            [batch, input, hidden],
            linear_before_reset,
            clip,
        );
        if let Some(y) = y.as_deref_mut() {
            let Some(dst) = t.checked_mul(y_step_stride).and_then(|s| sub_mut(y, s, bh)) else {
                return;
            };
            dst.copy_from_slice(next);
        }
        core::mem::swap(&mut cur, &mut next);
    }
    if let Some(yh) = y_h {
        for (o, &v) in yh.iter_mut().zip(cur.iter()) {
            *o = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, assert_close, ok, violates};
    use std::vec;
    use std::vec::Vec;

    /// f64 step-by-step reference straight from the ONNX formulas.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        w: &[f32],
        r: &[f32],
        b: &[f32],
        h0: &[f32],
        d: GruDims,
        reverse: bool,
        lbr: bool,
        clip: Option<f32>,
    ) -> (Vec<f32>, Vec<f32>) {
        let (bs, ni, nh) = (d.batch, d.input, d.hidden);
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let cl = |v: f64| clip.map_or(v, |c| v.clamp(-c as f64, c as f64));
        let mut h: Vec<f64> = h0.iter().map(|&v| v as f64).collect();
        let mut y = vec![0.0f32; d.seq * bs * nh];
        let wdot = |m: &[f32], row: usize, v: &[f64], n: usize| -> f64 {
            (0..n).map(|c| m[row * n + c] as f64 * v[c]).sum()
        };
        for step in 0..d.seq {
            let t = if reverse { d.seq - 1 - step } else { step };
            let mut hn = vec![0.0f64; bs * nh];
            for bb in 0..bs {
                let xr: Vec<f64> = (0..ni).map(|c| x[(t * bs + bb) * ni + c] as f64).collect();
                let hr: Vec<f64> = h[bb * nh..(bb + 1) * nh].to_vec();
                let gate = |g: usize, j: usize, hv: &[f64]| {
                    wdot(w, g * nh + j, &xr, ni) + wdot(r, g * nh + j, hv, nh)
                };
                let z: Vec<f64> = (0..nh)
                    .map(|j| sig(cl(gate(0, j, &hr) + b[j] as f64 + b[3 * nh + j] as f64)))
                    .collect();
                let rr: Vec<f64> = (0..nh)
                    .map(|j| {
                        sig(cl(gate(1, j, &hr)
                            + b[nh + j] as f64
                            + b[4 * nh + j] as f64))
                    })
                    .collect();
                for j in 0..nh {
                    let xh = wdot(w, 2 * nh + j, &xr, ni) + b[2 * nh + j] as f64;
                    let pre = if lbr {
                        xh + rr[j] * (wdot(r, 2 * nh + j, &hr, nh) + b[5 * nh + j] as f64)
                    } else {
                        let rh: Vec<f64> = (0..nh).map(|c| rr[c] * hr[c]).collect();
                        xh + wdot(r, 2 * nh + j, &rh, nh) + b[5 * nh + j] as f64
                    };
                    let ht = cl(pre).tanh();
                    hn[bb * nh + j] = (1.0 - z[j]) * ht + z[j] * hr[j];
                }
            }
            h = hn;
            for (o, &v) in y[t * bs * nh..(t + 1) * bs * nh].iter_mut().zip(&h) {
                *o = v as f32;
            }
        }
        (y, h.iter().map(|&v| v as f32).collect())
    }

    /// One step in the order of operations the module docs give, one scalar dot product at a
    /// time (the previous kernel): the bit-exact reference.
    #[allow(clippy::too_many_arguments)]
    fn ref_step(
        x: &[f32],
        h: &[f32],
        w: &[f32],
        r: &[f32],
        b: Option<&[f32]>,
        [batch, input, hidden]: [usize; 3],
        lbr: bool,
        clip: Option<f32>,
    ) -> Vec<f32> {
        let dot = |a: &[f32], c: &[f32]| {
            a.iter()
                .zip(c)
                .fold(0.0f32, |s, (&p, &q)| crate::gemm::mul_acc(s, p, q))
        };
        let bias = |i: usize| b.map_or(0.0, |b| b[i]);
        let (h2, h3) = (2 * hidden, 3 * hidden);
        let mut out = vec![0.0; batch * hidden];
        for bi in 0..batch {
            let xr = &x[bi * input..(bi + 1) * input];
            let hr = &h[bi * hidden..(bi + 1) * hidden];
            let xg: Vec<f32> = (0..h3)
                .map(|g| dot(xr, &w[g * input..(g + 1) * input]))
                .collect();
            let zr: Vec<f32> = (0..h2)
                .map(|g| {
                    let pre = (xg[g] + dot(hr, &r[g * hidden..(g + 1) * hidden]))
                        + (bias(g) + bias(h3 + g));
                    sigmoid(clip_to(pre, clip))
                })
                .collect();
            let rh: Vec<f32> = (0..hidden).map(|j| zr[hidden + j] * hr[j]).collect();
            for j in 0..hidden {
                let rrow = &r[(h2 + j) * hidden..(h2 + j + 1) * hidden];
                let pre = if lbr {
                    (xg[h2 + j] + zr[hidden + j] * (dot(hr, rrow) + bias(h3 + h2 + j)))
                        + bias(h2 + j)
                } else {
                    ((xg[h2 + j] + dot(&rh, rrow)) + bias(h2 + j)) + bias(h3 + h2 + j)
                };
                let ht = crate::math::tanh(clip_to(pre, clip));
                out[bi * hidden + j] = (1.0 - zr[j]) * ht + zr[j] * hr[j];
            }
        }
        out
    }

    fn bits(x: &[f32]) -> Vec<u32> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn bit_identical_to_reference_packed_and_any_scratch() {
        let mut rng = Rng::new(52);
        for (batch, input, hidden) in [(10, 256, 64), (3, 5, 7), (1, 1, 1), (7, 33, 20), (2, 0, 4)]
        {
            let d = GruDims {
                seq: 3,
                batch,
                input,
                hidden,
            };
            let x = rng.vec(d.seq * batch * input);
            let w = rng.vec(3 * hidden * input);
            let r = rng.vec(3 * hidden * hidden);
            let b = rng.vec(6 * hidden);
            let h0 = rng.vec(batch * hidden);
            let mut wp = vec![0.0; gru_w_packed_len(input, hidden)];
            let mut rp = vec![0.0; gru_r_packed_len(hidden)];
            ok(|| pack_gru_w(&w, input, hidden, &mut wp));
            ok(|| pack_gru_r(&r, hidden, &mut rp));
            let bh = batch * hidden;
            for lbr in [false, true] {
                for clip in [None, Some(0.7)] {
                    for bias in [Some(&b[..]), None] {
                        // Reference: step by step.
                        let mut want = vec![0.0; d.seq * bh];
                        let mut hcur = h0.clone();
                        for t in 0..d.seq {
                            let xt = &x[t * batch * input..(t + 1) * batch * input];
                            hcur = ref_step(
                                xt,
                                &hcur,
                                &w,
                                &r,
                                bias,
                                [batch, input, hidden],
                                lbr,
                                clip,
                            );
                            want[t * bh..(t + 1) * bh].copy_from_slice(&hcur);
                        }
                        let min = 2 * bh + 6 * hidden;
                        for scratch_len in [gru_scratch_len(&d), min, min + 6 * hidden] {
                            for packed in [false, true] {
                                let mut y = vec![f32::NAN; d.seq * bh];
                                let mut scratch = vec![0.0; scratch_len];
                                let (ww, rr) = if packed { (&wp, &rp) } else { (&w, &r) };
                                let f = if packed { gru_packed } else { gru };
                                ok(|| {
                                    f(
                                        &x,
                                        ww,
                                        rr,
                                        bias,
                                        Some(&h0),
                                        Some(&mut y),
                                        bh,
                                        None,
                                        &mut scratch,
                                        d,
                                        false,
                                        lbr,
                                        clip,
                                    )
                                });
                                assert_eq!(
                                    bits(&y),
                                    bits(&want),
                                    "{d:?} {lbr} {packed} {scratch_len}"
                                );
                            }
                        }
                        // One cell, grouped and packed.
                        let xt = &x[..batch * input];
                        let want1 =
                            ref_step(xt, &h0, &w, &r, bias, [batch, input, hidden], lbr, None);
                        for packed in [false, true] {
                            for sl in [
                                gru_cell_scratch_len(hidden),
                                gru_cell_scratch_len_batched(batch, hidden),
                            ] {
                                let mut h1 = vec![f32::NAN; bh];
                                let mut cs = vec![0.0; sl];
                                if packed {
                                    ok(|| {
                                        gru_cell_packed(
                                            xt, &h0, &wp, &rp, bias, &mut h1, &mut cs, batch,
                                            input, hidden, lbr,
                                        )
                                    });
                                } else {
                                    ok(|| {
                                        gru_cell(
                                            xt, &h0, &w, &r, bias, &mut h1, &mut cs, batch, input,
                                            hidden, lbr,
                                        )
                                    });
                                }
                                assert_eq!(bits(&h1), bits(&want1));
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn matches_naive_both_modes_and_directions() {
        let mut rng = Rng::new(50);
        let cases = [
            GruDims {
                seq: 1,
                batch: 1,
                input: 1,
                hidden: 1,
            },
            GruDims {
                seq: 4,
                batch: 2,
                input: 3,
                hidden: 5,
            },
            GruDims {
                seq: 10,
                batch: 10,
                input: 8,
                hidden: 16,
            },
            GruDims {
                seq: 3,
                batch: 1,
                input: 64,
                hidden: 32,
            },
        ];
        for d in cases {
            let x: Vec<f32> = rng
                .vec(d.seq * d.batch * d.input)
                .iter()
                .map(|v| 2.0 * v)
                .collect();
            let w = rng.vec(3 * d.hidden * d.input);
            let r = rng.vec(3 * d.hidden * d.hidden);
            let b = rng.vec(6 * d.hidden);
            let h0 = rng.vec(d.batch * d.hidden);
            let zeros_b = vec![0.0; 6 * d.hidden];
            let zeros_h = vec![0.0; d.batch * d.hidden];
            for reverse in [false, true] {
                for lbr in [false, true] {
                    for clip in [None, Some(0.5)] {
                        for (bias, init) in [(true, true), (false, false)] {
                            let (want_y, want_h) = naive(
                                &x,
                                &w,
                                &r,
                                if bias { &b } else { &zeros_b },
                                if init { &h0 } else { &zeros_h },
                                d,
                                reverse,
                                lbr,
                                clip,
                            );
                            let bh = d.batch * d.hidden;
                            let mut y = vec![f32::NAN; d.seq * bh];
                            let mut yh = vec![f32::NAN; bh];
                            let mut scratch = vec![0.0; gru_scratch_len(&d)];
                            ok(|| {
                                gru(
                                    &x,
                                    &w,
                                    &r,
                                    bias.then_some(&b[..]),
                                    init.then_some(&h0[..]),
                                    Some(&mut y),
                                    bh,
                                    Some(&mut yh),
                                    &mut scratch,
                                    d,
                                    reverse,
                                    lbr,
                                    clip,
                                )
                            });
                            assert_close(&y, &want_y, 2e-5);
                            assert_close(&yh, &want_h, 2e-5);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bidirectional_by_two_calls_and_cell() {
        let mut rng = Rng::new(51);
        let d = GruDims {
            seq: 5,
            batch: 2,
            input: 3,
            hidden: 4,
        };
        let bh = d.batch * d.hidden;
        let x = rng.vec(d.seq * d.batch * d.input);
        let w = rng.vec(2 * 3 * d.hidden * d.input);
        let r = rng.vec(2 * 3 * d.hidden * d.hidden);
        let b = rng.vec(2 * 6 * d.hidden);
        let h0 = rng.vec(2 * bh);
        // ONNX Y [seq, 2, batch, hidden], Y_h [2, batch, hidden].
        let mut y = vec![f32::NAN; d.seq * 2 * bh];
        let mut yh = vec![f32::NAN; 2 * bh];
        let mut scratch = vec![0.0; gru_scratch_len(&d)];
        for dir in 0..2 {
            let (wn, rn, bn) = (
                3 * d.hidden * d.input,
                3 * d.hidden * d.hidden,
                6 * d.hidden,
            );
            let (yv, yhv) = (&mut y[dir * bh..], &mut yh[dir * bh..(dir + 1) * bh]);
            let ylen = (d.seq - 1) * 2 * bh + bh;
            ok(|| {
                gru(
                    &x,
                    &w[dir * wn..(dir + 1) * wn],
                    &r[dir * rn..(dir + 1) * rn],
                    Some(&b[dir * bn..(dir + 1) * bn]),
                    Some(&h0[dir * bh..(dir + 1) * bh]),
                    Some(&mut yv[..ylen]),
                    2 * bh,
                    Some(yhv),
                    &mut scratch,
                    d,
                    dir == 1,
                    false,
                    None,
                )
            });
            let (wy, wh) = naive(
                &x,
                &w[dir * wn..(dir + 1) * wn],
                &r[dir * rn..(dir + 1) * rn],
                &b[dir * bn..(dir + 1) * bn],
                &h0[dir * bh..(dir + 1) * bh],
                d,
                dir == 1,
                false,
                None,
            );
            let got: Vec<f32> = (0..d.seq)
                .flat_map(|t| y[(t * 2 + dir) * bh..(t * 2 + dir + 1) * bh].to_vec())
                .collect();
            assert_close(&got, &wy, 2e-5);
            assert_close(&yh[dir * bh..(dir + 1) * bh], &wh, 2e-5);
        }
        // One step of gru equals gru_cell.
        let d1 = GruDims { seq: 1, ..d };
        let xs = &x[..d.batch * d.input];
        let (wn, rn, bn) = (
            3 * d.hidden * d.input,
            3 * d.hidden * d.hidden,
            6 * d.hidden,
        );
        for lbr in [false, true] {
            let mut yh1 = vec![0.0; bh];
            gru(
                xs,
                &w[..wn],
                &r[..rn],
                Some(&b[..bn]),
                Some(&h0[..bh]),
                None,
                0,
                Some(&mut yh1),
                &mut scratch,
                d1,
                false,
                lbr,
                None,
            );
            let mut h1 = vec![0.0; bh];
            let mut cs = vec![0.0; gru_cell_scratch_len(d.hidden)];
            ok(|| {
                gru_cell(
                    xs,
                    &h0[..bh],
                    &w[..wn],
                    &r[..rn],
                    Some(&b[..bn]),
                    &mut h1,
                    &mut cs,
                    d.batch,
                    d.input,
                    d.hidden,
                    lbr,
                )
            });
            assert_eq!(h1, yh1);
        }
    }

    #[test]
    fn matches_onnxruntime_golden() {
        // onnxruntime 1.32, GRU hidden 3, X [2, 1, 2], W/R/B/initial_h = sin(0.37·n + c) over the
        // flat index n (c = 0, 1, 2, 3), forward and reverse, both linear_before_reset.
        let d = GruDims {
            seq: 2,
            batch: 1,
            input: 2,
            hidden: 3,
        };
        let make = |n: usize, c: f32| -> Vec<f32> {
            (0..n).map(|i| libm::sinf(0.37 * i as f32 + c)).collect()
        };
        let x = [0.5, -1.0, 1.5, 0.25];
        let (w, r, b, h0) = (make(18, 0.0), make(27, 1.0), make(18, 2.0), make(3, 3.0));
        let goldens: [(bool, bool, [f32; 6]); 4] = GRU_GOLDEN;
        for (reverse, lbr, want) in goldens {
            let mut y = [0.0; 6];
            let mut scratch = vec![0.0; gru_scratch_len(&d)];
            ok(|| {
                gru(
                    &x,
                    &w,
                    &r,
                    Some(&b),
                    Some(&h0),
                    Some(&mut y),
                    3,
                    None,
                    &mut scratch,
                    d,
                    reverse,
                    lbr,
                    None,
                )
            });
            assert_close(&y, &want, 2e-6);
        }
    }

    #[test]
    fn given_gates_match_the_packed_cell() {
        let (batch, input, hidden) = (3, 5, 4);
        let mut rng = Rng::new(11);
        let x = rng.vec(batch * input);
        let h = rng.vec(batch * hidden);
        let w = rng.vec(3 * hidden * input);
        let r = rng.vec(3 * hidden * hidden);
        let b = rng.vec(6 * hidden);
        let mut wp = vec![0.0; gru_w_packed_len(input, hidden)];
        let mut rp = vec![0.0; gru_r_packed_len(hidden)];
        pack_gru_w(&w, input, hidden, &mut wp);
        pack_gru_r(&r, hidden, &mut rp);
        // gates = x·Wᵀ + Wb, in f64 as a compiler would fold it.
        let mut gates = vec![0.0f32; batch * 3 * hidden];
        for bb in 0..batch {
            for o in 0..3 * hidden {
                let dot: f64 = (0..input)
                    .map(|c| f64::from(x[bb * input + c]) * f64::from(w[o * input + c]))
                    .sum();
                gates[bb * 3 * hidden + o] = (dot + f64::from(b[o])) as f32;
            }
        }
        for lbr in [false, true] {
            let mut want = vec![0.0; batch * hidden];
            let mut got = vec![0.0; batch * hidden];
            let mut s = vec![0.0; gru_cell_scratch_len_batched(batch, hidden)];
            ok(|| {
                gru_cell_packed(
                    &x,
                    &h,
                    &wp,
                    &rp,
                    Some(&b),
                    &mut want,
                    &mut s,
                    batch,
                    input,
                    hidden,
                    lbr,
                )
            });
            ok(|| {
                gru_gates_packed(
                    &gates,
                    &h,
                    &rp,
                    Some(&b[3 * hidden..]),
                    &mut got,
                    &mut s,
                    batch,
                    hidden,
                    lbr,
                )
            });
            assert_close(&got, &want, 1e-5);
        }
        violates(|| {
            let mut out = vec![0.0; batch * hidden];
            let mut s = vec![0.0; 6 * hidden];
            gru_gates_packed(
                &gates[1..],
                &h,
                &rp,
                None,
                &mut out,
                &mut s,
                batch,
                hidden,
                false,
            )
        });
    }

    #[rustfmt::skip]
    const GRU_GOLDEN: [(bool, bool, [f32; 6]); 4] = [
        (false, false, [0.240_684_09, 0.089_542_56, -0.272_020_76, -0.268_499_5, -0.077_534_23, -0.305_839_33]),
        (false, true, [-0.037_984_51, -0.147_174_98, -0.462_322_12, -0.611_119, -0.344_985_34, -0.495_628_27]),
        (true, false, [-0.349_063_66, -0.153_236_39, -0.166_892_13, -0.524_271_13, -0.381_279_6, -0.551_525_6]),
        (true, true, [-0.623_799_8, -0.325_776_82, -0.451_386_7, -0.548_018_3, -0.393_984_56, -0.585_722_15]),
    ];

    #[test]
    fn short_slices_do_not_panic() {
        let d = GruDims {
            seq: 3,
            batch: 2,
            input: 2,
            hidden: 2,
        };
        let v = [0.5f32; 64];
        let mut y = [0.0f32; 12];
        let mut yh = [0.0f32; 4];
        let mut s = [0.0f32; 20];
        let w = &v[..12];
        let r = &v[..12];
        violates(|| {
            gru(
                &v[..5],
                w,
                r,
                None,
                None,
                Some(&mut y),
                4,
                Some(&mut yh),
                &mut s,
                d,
                false,
                false,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                &v[..3],
                r,
                None,
                None,
                None,
                4,
                None,
                &mut s,
                d,
                true,
                true,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                w,
                &v[..1],
                Some(&v[..2]),
                None,
                None,
                4,
                None,
                &mut s,
                d,
                false,
                true,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                w,
                r,
                None,
                Some(&v[..1]),
                Some(&mut y[..5]),
                4,
                None,
                &mut s,
                d,
                false,
                false,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                w,
                r,
                None,
                None,
                Some(&mut y),
                2,
                Some(&mut yh[..1]),
                &mut s,
                d,
                false,
                false,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                w,
                r,
                None,
                None,
                Some(&mut y),
                4,
                None,
                &mut s[..9],
                d,
                false,
                false,
                None,
            )
        });
        violates(|| {
            gru(
                &v[..12],
                w,
                r,
                None,
                None,
                Some(&mut y),
                usize::MAX,
                None,
                &mut s,
                d,
                true,
                false,
                Some(-1.0),
            )
        });
        let huge = GruDims {
            seq: usize::MAX,
            batch: usize::MAX,
            input: 2,
            hidden: usize::MAX,
        };
        violates(|| {
            gru(
                &v,
                w,
                r,
                None,
                None,
                Some(&mut y),
                4,
                Some(&mut yh),
                &mut s,
                huge,
                false,
                false,
                None,
            )
        });
        violates(|| {
            gru_cell(
                &v[..3],
                &v[..4],
                w,
                r,
                None,
                &mut yh,
                &mut s,
                2,
                2,
                2,
                false,
            )
        });
        violates(|| {
            gru_cell(
                &v[..4],
                &v[..4],
                w,
                r,
                None,
                &mut yh,
                &mut s[..3],
                2,
                2,
                2,
                true,
            )
        });
        violates(|| {
            gru_cell(
                &v[..4],
                &v[..4],
                w,
                r,
                None,
                &mut yh,
                &mut s,
                2,
                2,
                usize::MAX,
                true,
            )
        });
    }
}
