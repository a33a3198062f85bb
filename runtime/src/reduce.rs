//! Reductions along the middle axis of an `[outer, axis, inner]` view (the compiler merges the
//! reduced axes into `axis` and their neighbours into `outer` / `inner`, or calls a kernel
//! repeatedly). Outputs are `[outer, inner]` unless said otherwise.

use core::cmp::Ordering;

use crate::strided::sub_mut;

/// `out[o][i] = Σ_a x[o][a][i]`, summed in ascending `a` from 0 (an empty axis gives 0);
/// with `inner == 1` (the sum of contiguous rows, such as the AR head's expected curvature
/// over 256 bins) in the fixed order of [`crate::norm::lane_sum`] instead, whose sixteen
/// independent lanes do not wait on one addition chain (a serial sum was half of that AR
/// head's time).
///
/// Contract: `x.len() == outer·axis·inner`, `out.len() == outer·inner`.
pub fn reduce_sum(x: &[f32], out: &mut [f32], outer: usize, axis: usize, inner: usize) {
    contract!(sizes_ok(x.len(), out.len(), outer, axis, inner, 1));
    sum_body(x, out, outer, axis, inner);
}

/// `out[o][i] = (Σ_a x[o][a][i]) / axis`, the sum as in [`reduce_sum`]. An empty axis gives 0
/// (as onnxruntime). Contract as [`reduce_sum`].
pub fn reduce_mean(x: &[f32], out: &mut [f32], outer: usize, axis: usize, inner: usize) {
    contract!(sizes_ok(x.len(), out.len(), outer, axis, inner, 1));
    sum_body(x, out, outer, axis, inner);
    if axis > 0 {
        let n = axis as f32;
        for o in out.iter_mut() {
            *o /= n;
        }
    }
}

fn sizes_ok(x: usize, out: usize, outer: usize, axis: usize, inner: usize, k: usize) -> bool {
    x == outer.saturating_mul(axis).saturating_mul(inner)
        && out == outer.saturating_mul(k).saturating_mul(inner)
}

fn sum_body(x: &[f32], out: &mut [f32], outer: usize, axis: usize, inner: usize) {
    if inner == 0 {
        return;
    }
    let Some(slab) = axis.checked_mul(inner) else {
        return;
    };
    if slab == 0 {
        out.iter_mut()
            .take(outer.saturating_mul(inner))
            .for_each(|o| *o = 0.0);
        return;
    }
    if inner == 1 {
        for (o, row) in out.iter_mut().zip(x.chunks_exact(axis)).take(outer) {
            *o = crate::norm::lane_sum(row, |v| v);
        }
        return;
    }
    for (os, xs) in out
        .chunks_exact_mut(inner)
        .zip(x.chunks_exact(slab))
        .take(outer)
    {
        os.fill(0.0);
        for row in xs.chunks_exact(inner) {
            for (o, &v) in os.iter_mut().zip(row) {
                *o += v;
            }
        }
    }
}

/// ONNX `ArgMax` along `axis` (`out` is `[outer, inner]`, indices in `0..axis`).
///
/// Scans `a` ascending keeping the running best, replacing it when `x > best` (first index wins
/// ties) or, with `select_last_index`, when `x >= best` (last index wins). NaN is handled exactly
/// as onnxruntime's scan does: a NaN never replaces the running best, and if element 0 is NaN
/// nothing replaces it, so the result is 0. An empty axis writes 0.
///
/// Contract: `x.len() == outer·axis·inner`, `out.len() == outer·inner`, `axis > 0`.
pub fn argmax(
    x: &[f32],
    out: &mut [i64],
    outer: usize,
    axis: usize,
    inner: usize,
    select_last_index: bool,
) {
    contract!(axis > 0 && sizes_ok(x.len(), out.len(), outer, axis, inner, 1));
    if select_last_index {
        arg_scan(x, out, outer, axis, inner, |v, best| v >= best);
    } else {
        arg_scan(x, out, outer, axis, inner, |v, best| v > best);
    }
}

/// ONNX `ArgMin`: as [`argmax`] with `<` / `<=` (NaN handled the same way).
pub fn argmin(
    x: &[f32],
    out: &mut [i64],
    outer: usize,
    axis: usize,
    inner: usize,
    select_last_index: bool,
) {
    contract!(axis > 0 && sizes_ok(x.len(), out.len(), outer, axis, inner, 1));
    if select_last_index {
        arg_scan(x, out, outer, axis, inner, |v, best| v <= best);
    } else {
        arg_scan(x, out, outer, axis, inner, |v, best| v < best);
    }
}

fn arg_scan(
    x: &[f32],
    out: &mut [i64],
    outer: usize,
    axis: usize,
    inner: usize,
    replaces: impl Fn(f32, f32) -> bool,
) {
    if inner == 0 {
        return;
    }
    let Some(slab) = axis.checked_mul(inner) else {
        return;
    };
    if slab == 0 {
        out.iter_mut()
            .take(outer.saturating_mul(inner))
            .for_each(|o| *o = 0);
        return;
    }
    for (os, xs) in out
        .chunks_exact_mut(inner)
        .zip(x.chunks_exact(slab))
        .take(outer)
    {
        if inner == 1
            && let (Some(o), Some(i)) = (os.first_mut(), first_extreme(xs, &replaces))
        {
            *o = i as i64;
            continue;
        }
        for (c, o) in os.iter_mut().enumerate() {
            let mut lane = xs.iter().skip(c).step_by(inner).copied().enumerate();
            let Some((_, mut best)) = lane.next() else {
                continue;
            };
            let mut best_i = 0;
            for (a, v) in lane {
                if replaces(v, best) {
                    best = v;
                    best_i = a;
                }
            }
            *o = best_i as i64;
        }
    }
}

/// The index [`arg_scan`]'s scan finds in a contiguous row, for the first-index rule
/// (`replaces` is `v > best` or `v < best`; `None` for the last-index rules): the extreme value
/// in 16 independent lanes (a NaN never replaces a lane's value, as in the scan; a NaN first
/// element keeps index 0), then the first element equal to it. Equal values (±0 included)
/// are one value to both, so the index is the scan's.
fn first_extreme(xs: &[f32], replaces: &impl Fn(f32, f32) -> bool) -> Option<usize> {
    const L: usize = 16;
    let &x0 = xs.first()?;
    // The last-index rules replace on equality; they keep the scan.
    if replaces(x0, x0) {
        return None;
    }
    if x0.is_nan() {
        return Some(0);
    }
    let mut lanes = [x0; L];
    let mut chunks = xs.chunks_exact(L);
    for c in &mut chunks {
        for (m, &v) in lanes.iter_mut().zip(c) {
            *m = if replaces(v, *m) { v } else { *m };
        }
    }
    // The lanes hold no NaN: a pairwise tree, then the tail.
    let mut best = crate::norm::tree16(lanes, |a, b| if replaces(b, a) { b } else { a });
    for &v in chunks.remainder() {
        if replaces(v, best) {
            best = v;
        }
    }
    // The first chunk holding it (a whole-chunk compare, no early exit inside), then its place.
    let mut chunks = xs.chunks_exact(L);
    for (ci, c) in (&mut chunks).enumerate() {
        let mut hit = false;
        for &v in c {
            hit |= v == best;
        }
        if hit {
            return c.iter().position(|&v| v == best).map(|p| ci * L + p);
        }
    }
    let done = xs.len() - chunks.remainder().len();
    chunks
        .remainder()
        .iter()
        .position(|&v| v == best)
        .map(|p| done + p)
}

/// The bin whose centre is nearest the expectation of `centers` under the softmax of each row
/// of `x` (`[rows, n]`; `out` gets one index per row): ONNX's
/// `ArgMax(−(c − ReduceSum(Softmax(x) · c))²)` along the last axis, which the AR head writes
/// for its curvature decode and the compiler fuses into one `ExpectedBin` op.
///
/// Per row, in this order: `m` = the row's maximum; `s = Σ exp(x_j − m)` and
/// `t = Σ exp(x_j − m) · c_j`, both in the fixed lane order of [`crate::norm::lane_sum`], the
/// exponential [`crate::math::exp_score`] (the softmax's); `e = t / s`; then the `j` with the
/// smallest `(c_j − e)²`, the first one on ties, as the `ArgMax` picks. The softmax divides
/// each element by `s`; dividing the sum once instead changes `e` by rounding only, so the
/// chosen bin can differ from the unfused graph's only where `e` lies within rounding of the
/// midpoint of two centres. `centers` must ascend (the compiler checks it): the nearest centre
/// is one of the two around the count of centres below `e`. A row holding a NaN, or all −inf,
/// gives 0, as the `ArgMax` of its softmax (all NaN) does.
///
/// Contract: `x.len() == rows·n`, `centers.len() == n`, `out.len() == rows`, `n > 0`.
pub fn expected_bin(x: &[f32], centers: &[f32], out: &mut [i64], rows: usize, n: usize) {
    contract!(
        n > 0 && centers.len() == n && out.len() == rows && x.len() == rows.saturating_mul(n)
    );
    if n == 0 || centers.len() != n {
        return;
    }
    for (o, row) in out.iter_mut().zip(x.chunks_exact(n)) {
        let e = softmax_mean(row, centers);
        *o = if e.is_nan() {
            0
        } else {
            nearest(centers, e) as i64
        };
    }
}

/// `Σ exp(x_j − m) · c_j / Σ exp(x_j − m)` over a row (see [`expected_bin`]): in registers on
/// AVX-512 builds, the same operations in the same order (tested).
#[inline]
fn softmax_mean(x: &[f32], centers: &[f32]) -> f32 {
    wide::softmax_mean(x, centers)
}

/// [`softmax_mean`] through arrays: the path of builds without AVX-512, and the reference
/// that the register form is tested against.
#[cfg_attr(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma",
        not(test)
    ),
    allow(dead_code)
)]
#[inline]
fn softmax_mean_portable(x: &[f32], centers: &[f32]) -> f32 {
    use crate::math::exp_score;
    let m = crate::norm::row_max(x);
    let (xc, xt) = x.as_chunks::<16>();
    let (cc, ct) = centers.as_chunks::<16>();
    let (s, t) = exp_lane_sums(xc, cc, m);
    let add = |a: f32, b: f32| a + b;
    let (mut s, mut t) = (crate::norm::tree16(s, add), crate::norm::tree16(t, add));
    for (&v, &c) in xt.iter().zip(ct) {
        let p = exp_score(v - m);
        s += p;
        t += p * c;
    }
    t / s
}

/// Lane-wise `Σ exp(x − m)` and `Σ exp(x − m) · c` over the chunks. Not inlined: inlined next
/// to the reductions, LLVM keeps the sums in scalar registers and moves every lane out of the
/// vector of exponentials.
#[inline(never)]
fn exp_lane_sums(xc: &[[f32; 16]], cc: &[[f32; 16]], m: f32) -> ([f32; 16], [f32; 16]) {
    let (mut s, mut t) = ([0.0f32; 16], [0.0f32; 16]);
    for (xs, cs) in xc.iter().zip(cc) {
        let p = crate::math::exp_score16(xs.map(|v| v - m));
        for j in 0..16 {
            s[j] += p[j];
            t[j] += p[j] * cs[j];
        }
    }
    (s, t)
}

/// The first `j` with the smallest `(centers[j] − e)²`, for ascending `centers` (not empty)
/// and a number `e`. Left of the first centre `≥ e` the squares do not increase towards `e`,
/// from it on they do not decrease, so the smallest is at one of those two; equal squares
/// further left (rounding can make neighbours' squares equal) come first.
fn nearest(centers: &[f32], e: f32) -> usize {
    let d2 = |j: usize| centers.get(j).map_or(f32::INFINITY, |&c| (c - e) * (c - e));
    // The partition point, as a count that vectorises: a binary search over 256 centres is a
    // chain of dependent loads, longer than the count.
    let p = count_below(centers, e);
    let mut best = p.min(centers.len().saturating_sub(1));
    let mut v = d2(best);
    if p > 0 && d2(p - 1) <= v {
        best = p - 1;
        v = d2(best);
    }
    while best > 0 && d2(best - 1) == v {
        best -= 1;
    }
    best
}

/// How many of `centers` are below `e` (0 for a NaN `e`). On AVX-512 builds sixteen
/// comparisons to a mask at a time (the count of the scalar loop widened each comparison to
/// 64-bit lanes; a count in 32-bit lanes LLVM turned into gathers across the chunks).
#[inline]
fn count_below(centers: &[f32], e: f32) -> usize {
    wide::count_below(centers, e)
}

/// [`softmax_mean`] and [`count_below`] on builds without AVX-512.
#[cfg(not(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "fma"
)))]
mod wide {
    #[inline(always)]
    pub(super) fn softmax_mean(x: &[f32], centers: &[f32]) -> f32 {
        super::softmax_mean_portable(x, centers)
    }

    #[inline(always)]
    pub(super) fn count_below(centers: &[f32], e: f32) -> usize {
        centers.iter().filter(|&&c| c < e).count()
    }
}

/// [`softmax_mean`] and [`count_below`] in 512-bit registers.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "fma"
))]
mod wide {
    use crate::math::exp_score;
    use crate::math::wide::exp_score_512;
    use crate::norm::wide::tree16;
    use core::arch::x86_64::*;

    #[inline(always)]
    pub(super) fn count_below(centers: &[f32], e: f32) -> usize {
        // SAFETY: this module is compiled only when the build enables AVX-512F and FMA.
        unsafe { count_below_512(centers, e) }
    }

    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn count_below_512(centers: &[f32], e: f32) -> usize {
        let (chunks, tail) = centers.as_chunks::<16>();
        let ev = _mm512_set1_ps(e);
        let mut n = 0;
        for c in chunks {
            // SAFETY: a chunk is sixteen floats.
            let v = unsafe { _mm512_loadu_ps(c.as_ptr()) };
            n += _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, ev).count_ones() as usize;
        }
        n + tail.iter().filter(|&&c| c < e).count()
    }

    #[inline(always)]
    pub(super) fn softmax_mean(x: &[f32], centers: &[f32]) -> f32 {
        // SAFETY: this module is compiled only when the build enables AVX-512F and FMA.
        unsafe { softmax_mean_512(x, centers) }
    }

    /// The operations of [`super::softmax_mean_portable`] in their order: the lane maxima as
    /// `chunk_max` takes them (`m > v ? m : v`, one `vmaxps`), folded as `row_max` folds them
    /// (a row holding a NaN gives NaN, as its fallback's maximum does); the lane sums of
    /// `exp_score(x − m)` and of its products with the centres as `exp_lane_sums`, folded by
    /// `tree16`; then the serial tail. Two rows side by side, each step on both before the
    /// next, timed the same as one after the other (`scripts/ab-runtime.sh`, AR head −0.1 %).
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn softmax_mean_512(x: &[f32], centers: &[f32]) -> f32 {
        let (xc, xt) = x.as_chunks::<16>();
        let (cc, ct) = centers.as_chunks::<16>();
        // SAFETY (each load): a chunk is sixteen floats.
        let load = |c: &[f32; 16]| unsafe { _mm512_loadu_ps(c.as_ptr()) };
        let mut lanes = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut nan: __mmask16 = 0;
        for c in xc {
            let v = load(c);
            nan |= _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
            lanes = _mm512_max_ps(lanes, v);
        }
        let mut m = tree16(lanes, |a, b| _mm512_max_ps(a, b));
        let mut nan = nan != 0;
        for &v in xt {
            nan |= v.is_nan();
            m = if m > v { m } else { v };
        }
        if nan {
            return f32::NAN;
        }
        let (mv, zero) = (_mm512_set1_ps(m), _mm512_setzero_ps());
        let (mut s, mut t) = (zero, zero);
        for (c, k) in xc.iter().zip(cc) {
            let p = exp_score_512(_mm512_sub_ps(load(c), mv));
            s = _mm512_add_ps(s, p);
            t = _mm512_add_ps(t, _mm512_mul_ps(p, load(k)));
        }
        let add = |a, b| _mm512_add_ps(a, b);
        let (mut s, mut t) = (tree16(s, add), tree16(t, add));
        for (&v, &c) in xt.iter().zip(ct) {
            let p = exp_score(v - m);
            s += p;
            t += p * c;
        }
        t / s
    }
}

/// Value order used by [`topk`]: NaN above every number (NaNs equal), −0 equal to +0.
#[inline]
fn value_cmp(a: f32, b: f32) -> Ordering {
    match (a.is_nan(), b.is_nan()) {
        (true, true) => Ordering::Equal,
        (true, false) => Ordering::Greater,
        (false, true) => Ordering::Less,
        (false, false) => a.partial_cmp(&b).unwrap_or(Ordering::Equal),
    }
}

/// ONNX `TopK` (`sorted = 1`) along `axis`: `values` and `indices` are `[outer, k, inner]`.
///
/// Output `r` of each lane is the `r`-th element in the order: larger value first (`largest`) or
/// smaller value first (otherwise), equal values by lower index first. NaN counts as larger than
/// every number, so it comes first when `largest` and last otherwise (as onnxruntime). Selection
/// is O(k·axis) with no scratch.
///
/// Contract: `x.len() == outer·axis·inner`, `values.len() == indices.len() == outer·k·inner`,
/// `k <= axis`.
#[allow(clippy::too_many_arguments)]
pub fn topk(
    x: &[f32],
    values: &mut [f32],
    indices: &mut [i64],
    outer: usize,
    axis: usize,
    inner: usize,
    k: usize,
    largest: bool,
) {
    contract!(
        k <= axis
            && sizes_ok(x.len(), values.len(), outer, axis, inner, k)
            && indices.len() == values.len()
    );
    // Whether (va, ia) ranks strictly before (vb, ib).
    let before = |va: f32, ia: usize, vb: f32, ib: usize| {
        let ord = value_cmp(va, vb);
        let ord = if largest { ord.reverse() } else { ord };
        ord == Ordering::Less || (ord == Ordering::Equal && ia < ib)
    };
    let (Some(xslab), Some(oslab)) = (axis.checked_mul(inner), k.checked_mul(inner)) else {
        return;
    };
    if xslab == 0 || oslab == 0 {
        return;
    }
    let slabs = x
        .chunks_exact(xslab)
        .zip(values.chunks_exact_mut(oslab))
        .zip(indices.chunks_exact_mut(oslab))
        .take(outer);
    for ((xs, vs), is) in slabs {
        for c in 0..inner {
            let lane = xs.iter().skip(c).step_by(inner).copied().enumerate();
            let mut prev: Option<(f32, usize)> = None;
            let outs = vs.iter_mut().skip(c).step_by(inner);
            for (vo, io) in outs.zip(is.iter_mut().skip(c).step_by(inner)) {
                let mut best: Option<(f32, usize)> = None;
                for (a, v) in lane.clone() {
                    let after_prev = prev.is_none_or(|(pv, pi)| before(pv, pi, v, a));
                    if after_prev && best.is_none_or(|(bv, bi)| before(v, a, bv, bi)) {
                        best = Some((v, a));
                    }
                }
                let Some((v, a)) = best else {
                    break;
                };
                *vo = v;
                *io = a as i64;
                prev = best;
            }
        }
    }
}

/// ONNX `CumSum` along `axis`. Inclusive: `out[a] = Σ_{j ≤ a} x[j]`; `exclusive`: `j < a`;
/// `reverse`: `j ≥ a` / `j > a`. Accumulated in walk order (ascending `a`, or descending when
/// `reverse`): `out[a] = out[previous] + x[…]`. `out` has `x`'s shape.
///
/// Contract: `x.len() == out.len() == outer·axis·inner`.
#[allow(clippy::too_many_arguments)]
pub fn cumsum(
    x: &[f32],
    out: &mut [f32],
    outer: usize,
    axis: usize,
    inner: usize,
    exclusive: bool,
    reverse: bool,
) {
    contract!(sizes_ok(x.len(), out.len(), outer, axis, inner, axis));
    let Some(slab) = axis.checked_mul(inner) else {
        return;
    };
    if slab == 0 {
        return;
    }
    for (xs, os) in x
        .chunks_exact(slab)
        .zip(out.chunks_exact_mut(slab))
        .take(outer)
    {
        for step in 0..axis {
            let a = if reverse { axis - 1 - step } else { step };
            if step == 0 {
                let Some(cur) = sub_mut(os, a * inner, inner) else {
                    return;
                };
                if exclusive {
                    cur.fill(0.0);
                } else if let Some(xr) = xs.get(a * inner..(a + 1) * inner) {
                    cur.copy_from_slice(xr);
                }
                continue;
            }
            let p = if reverse { a + 1 } else { a - 1 };
            let src = if exclusive { p } else { a };
            let Some(xr) = xs.get(src * inner..(src + 1) * inner) else {
                return;
            };
            // Borrow the previous and the current output row at once.
            let Some((lo, hi)) = os.split_at_mut_checked(a.max(p) * inner) else {
                return;
            };
            let (cur, prev) = if reverse {
                (lo.get_mut(a * inner..), &*hi)
            } else {
                (hi.get_mut(..inner), lo.get(p * inner..).unwrap_or_default())
            };
            let Some(cur) = cur else {
                return;
            };
            for ((o, &pv), &xv) in cur.iter_mut().zip(prev).zip(xr) {
                *o = pv + xv;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, assert_close, ok, violates};
    use std::vec;
    use std::vec::Vec;

    const NAN: f32 = f32::NAN;

    #[test]
    fn sum_and_mean() {
        let mut rng = Rng::new(30);
        let shapes = [
            (1, 1, 1),
            (2, 3, 4),
            (3, 12, 1),
            (1, 5, 7),
            (2, 0, 3),
            (10, 256, 1),
            (2, 37, 1),
        ];
        for &(outer, axis, inner) in &shapes {
            let x = rng.vec(outer * axis * inner);
            let mut want = vec![0.0f32; outer * inner];
            for o in 0..outer {
                if inner == 1 {
                    // Sixteen lanes in ascending order, folded in halves, then the tail.
                    let row = &x[o * axis..(o + 1) * axis];
                    let full = axis / 16 * 16;
                    let mut lanes = [0.0f32; 16];
                    for (i, &v) in row[..full].iter().enumerate() {
                        lanes[i % 16] += v;
                    }
                    for half in [8, 4, 2, 1] {
                        for l in 0..half {
                            lanes[l] += lanes[l + half];
                        }
                    }
                    want[o] = row[full..].iter().fold(lanes[0], |s, &v| s + v);
                    continue;
                }
                for a in 0..axis {
                    for i in 0..inner {
                        want[o * inner + i] += x[(o * axis + a) * inner + i];
                    }
                }
            }
            let mut out = vec![f32::NAN; outer * inner];
            ok(|| reduce_sum(&x, &mut out, outer, axis, inner));
            assert_eq!(out, want);
            let mean: Vec<f32> = want
                .iter()
                .map(|s| if axis > 0 { s / axis as f32 } else { 0.0 })
                .collect();
            ok(|| reduce_mean(&x, &mut out, outer, axis, inner));
            assert_eq!(out, mean);
        }
    }

    /// The scan as the docs state it, one element at a time.
    fn naive_arg(row: &[f32], replaces: impl Fn(f32, f32) -> bool) -> i64 {
        let (mut best, mut at) = (row[0], 0);
        for (i, &v) in row.iter().enumerate().skip(1) {
            if replaces(v, best) {
                best = v;
                at = i;
            }
        }
        at as i64
    }

    #[test]
    fn long_rows_match_the_scan() {
        // Rows longer than the 16 lanes, with ties, signed zeros and NaNs anywhere.
        let mut rng = Rng::new(31);
        let pool = [0.0f32, -0.0, 1.0, -1.0, 2.5, NAN, 2.5, -7.0];
        for len in [1usize, 15, 16, 17, 40, 64, 256, 257] {
            for _ in 0..200 {
                let row: Vec<f32> = (0..len)
                    .map(|_| pool[rng.below(pool.len() as u64) as usize])
                    .collect();
                for last in [false, true] {
                    let mut got = [0i64];
                    ok(|| argmax(&row, &mut got, 1, len, 1, last));
                    let want = if last {
                        naive_arg(&row, |v, b| v >= b)
                    } else {
                        naive_arg(&row, |v, b| v > b)
                    };
                    assert_eq!(got[0], want, "argmax {row:?} last={last}");
                    ok(|| argmin(&row, &mut got, 1, len, 1, last));
                    let want = if last {
                        naive_arg(&row, |v, b| v <= b)
                    } else {
                        naive_arg(&row, |v, b| v < b)
                    };
                    assert_eq!(got[0], want, "argmin {row:?} last={last}");
                }
            }
        }
    }

    #[test]
    fn argmax_ties_and_nan_like_onnxruntime() {
        // Rows and the indices onnxruntime 1.32 returns (first; select_last_index).
        let rows: [([f32; 5], i64, i64); 7] = [
            ([2.0, NAN, 7.0, NAN, 1.0], 2, 2),
            ([3.0, 3.0, 1.0, 3.0, 0.0], 0, 3),
            ([NAN; 5], 0, 0),
            ([NAN, 2.0, 7.0, 4.0, 1.0], 0, 0),
            ([2.0, 4.0, 7.0, 1.0, NAN], 2, 2),
            ([7.0, NAN, 7.0, 1.0, 1.0], 0, 2),
            ([NAN, NAN, 1.0, 1.0, NAN], 0, 0),
        ];
        let x: Vec<f32> = rows.iter().flat_map(|r| r.0).collect();
        for (last, pick) in [(false, 1), (true, 2)] {
            let want: Vec<i64> = rows
                .iter()
                .map(|r| if pick == 1 { r.1 } else { r.2 })
                .collect();
            let mut out = vec![-1; rows.len()];
            ok(|| argmax(&x, &mut out, rows.len(), 5, 1, last));
            assert_eq!(out, want, "select_last_index={last}");
            // The same along a strided axis (transposed input).
            let xt: Vec<f32> = (0..5)
                .flat_map(|a| rows.iter().map(move |r| r.0[a]))
                .collect();
            let mut out = vec![-1; rows.len()];
            ok(|| argmax(&xt, &mut out, 1, 5, rows.len(), last));
            assert_eq!(out, want, "strided, select_last_index={last}");
        }
        let mut out = [0; 2];
        ok(|| {
            argmin(
                &[2.0, NAN, 7.0, NAN, 1.0, 1.0],
                &mut out[..1],
                1,
                6,
                1,
                false,
            )
        });
        ok(|| {
            argmin(
                &[2.0, NAN, 7.0, NAN, 1.0, 1.0],
                &mut out[1..],
                1,
                6,
                1,
                true,
            )
        });
        assert_eq!(out, [4, 5]);
    }

    /// Sort-based reference: stable sort by the documented order.
    fn naive_topk(lane: &[f32], k: usize, largest: bool) -> (Vec<f32>, Vec<i64>) {
        let mut idx: Vec<usize> = (0..lane.len()).collect();
        idx.sort_by(|&a, &b| {
            let o = value_cmp(lane[a], lane[b]);
            if largest { o.reverse() } else { o }
        });
        idx.truncate(k);
        (
            idx.iter().map(|&i| lane[i]).collect(),
            idx.iter().map(|&i| i as i64).collect(),
        )
    }

    #[test]
    fn topk_sorted_ties_and_nan() {
        // onnxruntime 1.32, k = 4.
        let x = [2.0, NAN, 7.0, NAN, 1.0, 7.0, 3.0, 3.0, 1.0, 3.0, 0.0, 1.0];
        let mut v = [0.0; 8];
        let mut i = [0; 8];
        ok(|| topk(&x, &mut v, &mut i, 2, 6, 1, 4, true));
        assert_eq!(i, [1, 3, 2, 5, 0, 1, 3, 2]);
        assert_close(&v, &[NAN, NAN, 7.0, 7.0, 3.0, 3.0, 3.0, 1.0], 0.0);
        ok(|| topk(&x, &mut v, &mut i, 2, 6, 1, 4, false));
        assert_eq!(i, [4, 0, 2, 5, 4, 2, 5, 0]);
        assert_eq!(v, [1.0, 2.0, 7.0, 7.0, 0.0, 1.0, 1.0, 3.0]);

        let mut rng = Rng::new(31);
        for &(outer, axis, inner, k) in &[(1, 1, 1, 1), (2, 10, 3, 4), (3, 16, 1, 10), (1, 7, 2, 7)]
        {
            // Few distinct values, so ties are common.
            let x: Vec<f32> = (0..outer * axis * inner)
                .map(|_| rng.below(4) as f32)
                .collect();
            for largest in [true, false] {
                let mut v = vec![0.0; outer * k * inner];
                let mut ix = vec![0; outer * k * inner];
                ok(|| topk(&x, &mut v, &mut ix, outer, axis, inner, k, largest));
                for o in 0..outer {
                    for c in 0..inner {
                        let lane: Vec<f32> =
                            (0..axis).map(|a| x[(o * axis + a) * inner + c]).collect();
                        let (wv, wi) = naive_topk(&lane, k, largest);
                        for r in 0..k {
                            assert_eq!(v[(o * k + r) * inner + c], wv[r]);
                            assert_eq!(ix[(o * k + r) * inner + c], wi[r]);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn cumsum_all_modes() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let cases = [
            (false, false, [1.0, 3.0, 6.0, 10.0]),
            (true, false, [0.0, 1.0, 3.0, 6.0]),
            (false, true, [10.0, 9.0, 7.0, 4.0]),
            (true, true, [9.0, 7.0, 4.0, 0.0]),
        ];
        for (exclusive, reverse, want) in cases {
            let mut out = [f32::NAN; 4];
            ok(|| cumsum(&x, &mut out, 1, 4, 1, exclusive, reverse));
            assert_eq!(out, want, "exclusive={exclusive} reverse={reverse}");
        }
        let mut rng = Rng::new(32);
        let (outer, axis, inner) = (2, 5, 3);
        let x = rng.vec(outer * axis * inner);
        for exclusive in [false, true] {
            for reverse in [false, true] {
                let mut want = vec![0.0f32; x.len()];
                for o in 0..outer {
                    for i in 0..inner {
                        let at = |a: usize| (o * axis + a) * inner + i;
                        let order: Vec<usize> = if reverse {
                            (0..axis).rev().collect()
                        } else {
                            (0..axis).collect()
                        };
                        let mut acc = 0.0f32;
                        for &a in &order {
                            if exclusive {
                                want[at(a)] = acc;
                                acc += x[at(a)];
                            } else {
                                acc += x[at(a)];
                                want[at(a)] = acc;
                            }
                        }
                    }
                }
                let mut out = vec![f32::NAN; x.len()];
                ok(|| cumsum(&x, &mut out, outer, axis, inner, exclusive, reverse));
                assert_eq!(out, want, "exclusive={exclusive} reverse={reverse}");
            }
        }
    }

    /// The unfused graph's decode, composed from the runtime's own kernels: softmax, times the
    /// centres, the row sum, minus the centres, squared, negated, argmax.
    fn unfused_expected_bin(x: &[f32], c: &[f32], rows: usize, n: usize) -> Vec<i64> {
        let mut p = x.to_vec();
        crate::norm::softmax_inplace(&mut p, rows, n, 1);
        let q: Vec<f32> = p.iter().enumerate().map(|(i, v)| v * c[i % n]).collect();
        let mut e = vec![0.0f32; rows];
        reduce_sum(&q, &mut e, rows, n, 1);
        let negd2: Vec<f32> = (0..rows * n)
            .map(|i| {
                let d = c[i % n] - e[i / n];
                -(d * d)
            })
            .collect();
        let mut out = vec![0i64; rows];
        argmax(&negd2, &mut out, rows, n, 1, false);
        out
    }

    #[test]
    fn expected_bin_is_the_unfused_decode() {
        let mut rng = Rng::new(41);
        // Uneven centres (fine near 0 as the AR head's curvature bins), widths with and without
        // a tail after the chunks of sixteen, logits from flat to peaked.
        for (rows, n) in [(10, 256), (3, 37), (4, 16), (2, 5), (1, 1)] {
            let c: Vec<f32> = (0..n)
                .map(|j| {
                    let u = (j as f32 + 0.5) / n as f32 * 2.0 - 1.0;
                    0.25 * u * u * u
                })
                .collect();
            for scale in [0.1f32, 3.0, 30.0] {
                let x: Vec<f32> = rng.vec(rows * n).iter().map(|v| v * scale).collect();
                let mut got = vec![-1i64; rows];
                ok(|| expected_bin(&x, &c, &mut got, rows, n));
                assert_eq!(
                    got,
                    unfused_expected_bin(&x, &c, rows, n),
                    "rows {rows}, n {n}, scale {scale}"
                );
            }
        }
    }

    /// The register form (AVX-512 builds: `tests/simd_builds.rs` runs this on them) gives the
    /// bits of the portable one; elsewhere both are the same function.
    #[test]
    fn softmax_mean_is_the_portable_one() {
        let mut rng = Rng::new(43);
        let ninf = f32::NEG_INFINITY;
        for n in [256, 37, 16, 5, 1] {
            let c: Vec<f32> = (0..n).map(|j| j as f32 * 0.01 - 0.5).collect();
            for scale in [0.1f32, 3.0, 60.0] {
                for row in 0..4 {
                    let mut x: Vec<f32> = rng.vec(n).iter().map(|v| v * scale).collect();
                    // A NaN, an infinity and −infs in some rows, in a chunk and in the tail.
                    match row {
                        1 => x[n - 1] = NAN,
                        2 => x[0] = f32::INFINITY,
                        3 => x.iter_mut().step_by(2).for_each(|v| *v = ninf),
                        _ => {}
                    }
                    let (got, want) = (softmax_mean(&x, &c), softmax_mean_portable(&x, &c));
                    assert!(
                        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                        "n {n}, scale {scale}, row {row}: {got:e} vs {want:e}"
                    );
                }
            }
        }
    }

    #[test]
    fn count_below_counts() {
        let c: Vec<f32> = (0..37).map(|j| j as f32).collect();
        for e in [-1.0, 0.0, 0.5, 15.5, 16.0, 35.9, 36.0, 100.0, NAN] {
            let want = c.iter().filter(|&&v| v < e).count();
            assert_eq!(count_below(&c, e), want, "e {e}");
        }
    }

    #[test]
    fn expected_bin_ties_and_non_numbers() {
        let c = [0.0f32, 1.0, 2.0, 4.0];
        let mut out = [-1i64; 6];
        let ninf = f32::NEG_INFINITY;
        let x = [
            0.0, 0.0, ninf, ninf, // e = 0.5 exactly: the first of the two
            ninf, 0.0, 0.0, ninf, // e = 1.5: bin 1
            ninf, ninf, ninf, 0.0, // one-hot on the last bin
            -5.0, 2.0, NAN, 0.0, // a NaN: 0
            ninf, ninf, ninf, ninf, // all −inf: 0
            1e30, -1e30, 0.0, 0.0, // peaked: bin 0
        ];
        ok(|| expected_bin(&x, &c, &mut out, 6, 4));
        assert_eq!(out, [0, 1, 3, 0, 0, 0]);
        assert_eq!(unfused_expected_bin(&x, &c, 6, 4), out);
    }

    #[test]
    fn nearest_is_the_first_smallest_square() {
        let naive = |c: &[f32], e: f32| {
            let mut best = 0;
            for j in 1..c.len() {
                if (c[j] - e) * (c[j] - e) < (c[best] - e) * (c[best] - e) {
                    best = j;
                }
            }
            best
        };
        // Far from the centres their differences round to one value: the first wins.
        let wide = [0.0f32, 1.0, 1.000_000_1, 3.0];
        let cases: Vec<f32> = vec![-1e9, -2.0, 0.0, 0.5, 0.9, 1.000_000_05, 2.0, 2.5, 1e8, 1e9];
        for &e in &cases {
            assert_eq!(nearest(&wide, e), naive(&wide, e), "e = {e}");
        }
        assert_eq!(nearest(&wide, 1e9), 0);
        let mut rng = Rng::new(42);
        let mut c: Vec<f32> = rng.vec(50);
        c.sort_by(f32::total_cmp);
        c.dedup();
        for _ in 0..2000 {
            let e = rng.f32() * 1.5;
            assert_eq!(nearest(&c, e), naive(&c, e), "e = {e}");
        }
        assert_eq!(nearest(&[7.0], -3.0), 0);
    }

    #[test]
    fn short_slices_do_not_panic() {
        let x = [1.0; 12];
        let mut out = [0.0; 12];
        let mut idx = [0i64; 12];
        violates(|| reduce_sum(&x[..5], &mut out[..4], 2, 3, 2));
        violates(|| reduce_mean(&x, &mut out[..1], 2, 3, 2));
        violates(|| reduce_sum(&x, &mut out, usize::MAX, usize::MAX, 2));
        violates(|| argmax(&x[..5], &mut idx[..4], 2, 3, 2, false));
        violates(|| argmax(&x, &mut idx[..4], 2, 0, 2, true));
        violates(|| argmin(&x, &mut idx, usize::MAX, 2, usize::MAX, true));
        violates(|| expected_bin(&x[..5], &x[..3], &mut idx[..2], 2, 3));
        violates(|| expected_bin(&x, &x[..3], &mut idx[..3], 4, 3));
        violates(|| expected_bin(&x, &x[..0], &mut idx[..0], 0, 0));
        violates(|| topk(&x[..3], &mut out[..4], &mut idx[..4], 2, 3, 1, 2, true));
        violates(|| topk(&x[..4], &mut out[..6], &mut idx[..6], 1, 4, 1, 6, true));
        violates(|| topk(&x, &mut out[..4], &mut idx[..1], 2, 6, 1, 2, false));
        violates(|| topk(&x, &mut out, &mut idx, usize::MAX, 6, 1, usize::MAX, false));
        for (e, r) in [(false, false), (true, false), (false, true), (true, true)] {
            violates(|| cumsum(&x[..5], &mut out, 2, 3, 2, e, r));
            violates(|| cumsum(&x, &mut out[..5], 2, 3, 2, e, r));
            violates(|| cumsum(&x, &mut out, 1, usize::MAX, 2, e, r));
        }
    }
}
