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

use crate::linalg::dot;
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

/// Scratch elements [`gru_cell`] needs: `6·hidden` (reused for every batch row).
pub const fn gru_cell_scratch_len(hidden: usize) -> usize {
    hidden.saturating_mul(6)
}

/// Scratch elements [`gru`] needs: `2·batch·hidden + 6·hidden` (the running state, double
/// buffered, plus [`gru_cell_scratch_len`]).
pub const fn gru_scratch_len(dims: &GruDims) -> usize {
    dims.batch
        .saturating_mul(dims.hidden)
        .saturating_mul(2)
        .saturating_add(gru_cell_scratch_len(dims.hidden))
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    crate::elementwise::UnOp::Sigmoid.apply(x)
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
        w,
        r,
        b,
        h_out,
        scratch,
        [batch, input, hidden],
        linear_before_reset,
        None,
    );
}

fn weights_ok(w: &[f32], r: &[f32], b: Option<&[f32]>, input: usize, hidden: usize) -> bool {
    let h3 = hidden.saturating_mul(3);
    w.len() == h3.saturating_mul(input)
        && r.len() == h3.saturating_mul(hidden)
        && b.is_none_or(|b| b.len() == hidden.saturating_mul(6))
}

/// Body of [`gru_cell`] with an optional clip; stops early when a slice is too short.
#[allow(clippy::too_many_arguments)]
fn cell(
    x: &[f32],
    h: &[f32],
    w: &[f32],
    r: &[f32],
    b: Option<&[f32]>,
    h_out: &mut [f32],
    scratch: &mut [f32],
    [batch, input, hidden]: [usize; 3],
    linear_before_reset: bool,
    clip: Option<f32>,
) {
    if hidden == 0 {
        return;
    }
    let Some(h2) = hidden.checked_mul(2) else {
        return;
    };
    let Some(h3) = hidden.checked_mul(3) else {
        return;
    };
    let Some((xg, rest)) = scratch.split_at_mut_checked(h3) else {
        return;
    };
    let Some((zr, rest)) = rest.split_at_mut_checked(h2) else {
        return;
    };
    let Some(rh) = rest.get_mut(..hidden) else {
        return;
    };
    let (Some(zr_len), Some(h_len)) = (h2.checked_mul(hidden), hidden.checked_mul(hidden)) else {
        return;
    };
    let (Some(r_zr), Some(r_h)) = (sub(r, 0, zr_len), sub(r, zr_len, h_len)) else {
        return;
    };
    let bias = |i: usize| b.and_then(|b| b.get(i)).copied().unwrap_or(0.0);

    for bi in 0..batch {
        let (Some(xrow), Some(hrow), Some(orow)) = (
            bi.checked_mul(input).and_then(|s| sub(x, s, input)),
            bi.checked_mul(hidden).and_then(|s| sub(h, s, hidden)),
            bi.checked_mul(hidden)
                .and_then(|s| sub_mut(h_out, s, hidden)),
        ) else {
            return;
        };

        // x·Wᵀ for all three gates.
        if input == 0 {
            xg.fill(0.0);
        } else {
            for (g, wrow) in xg.iter_mut().zip(w.chunks_exact(input)) {
                *g = dot(xrow, wrow);
            }
        }

        // z and r.
        for (gi, ((a, &xv), rrow)) in zr
            .iter_mut()
            .zip(xg.iter())
            .zip(r_zr.chunks_exact(hidden))
            .enumerate()
        {
            let pre = (xv + dot(hrow, rrow)) + (bias(gi) + bias(h3 + gi));
            *a = sigmoid(clip_to(pre, clip));
        }
        let (z, rg) = zr.split_at(hidden);

        // Candidate state and the new hidden state.
        let xh = xg.get(h2..).unwrap_or_default();
        if linear_before_reset {
            for (j, ((((o, &xv), rrow), &zj), &rj)) in orow
                .iter_mut()
                .zip(xh)
                .zip(r_h.chunks_exact(hidden))
                .zip(z)
                .zip(rg)
                .enumerate()
            {
                let hh = dot(hrow, rrow) + bias(h3 + h2 + j);
                let pre = (xv + rj * hh) + bias(h2 + j);
                let ht = libm::tanhf(clip_to(pre, clip));
                let hj = hrow.get(j).copied().unwrap_or(0.0);
                *o = (1.0 - zj) * ht + zj * hj;
            }
        } else {
            for ((p, &rj), &hj) in rh.iter_mut().zip(rg).zip(hrow) {
                *p = rj * hj;
            }
            for (j, ((((o, &xv), rrow), &zj), &hj)) in orow
                .iter_mut()
                .zip(xh)
                .zip(r_h.chunks_exact(hidden))
                .zip(z)
                .zip(hrow)
                .enumerate()
            {
                let pre = ((xv + dot(rh, rrow)) + bias(h2 + j)) + bias(h3 + h2 + j);
                let ht = libm::tanhf(clip_to(pre, clip));
                *o = (1.0 - zj) * ht + zj * hj;
            }
        }
    }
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
/// - `scratch`: at least [`gru_scratch_len`] = `2·batch·hidden + 6·hidden` elements.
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
    contract!(
        x.len() == seq.saturating_mul(bi)
            && weights_ok(w, r, b, input, hidden)
            && h0.is_none_or(|h| h.len() == bh)
            && y_h.as_ref().is_none_or(|h| h.len() == bh)
            && y.as_ref().is_none_or(|y| {
                seq == 0
                    || (y_step_stride >= bh
                        && (seq - 1).saturating_mul(y_step_stride).saturating_add(bh) <= y.len())
            })
            && scratch.len() >= gru_scratch_len(&dims)
    );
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
            w,
            r,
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
