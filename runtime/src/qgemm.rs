//! int8 GEMM with a dequantising epilogue: `y = act((Σ_k (q[i][k] - zp) · w[k][j]) · s[j] +
//! bias[j]) + residual[i][j]`, where `q` is the f32 activation quantised per tensor on entry.
//!
//! # Numerics (identical on every target)
//!
//! 1. Quantisation ([`quantize`]): `q = clamp(round_half_even(clamp(x / x_scale, -256, 256)) +
//!    zp, -128, 127)`; a NaN becomes `-256` in the inner clamp. [`qgemm_channels`] divides
//!    column `c` by its own `x_scales[c]` instead (per-channel activation scales, the channel
//!    factors folded into the weight by the compiler); everything after is the same.
//!    [`qgemm_dynamic`]'s rows multiply by the reciprocal of their own scale instead,
//!    `x · (1 / scale)` ([`quantize_mul`]): one division per row, not one per element.
//!    [`qgemm_dynamic16`] quantises each row to 16 bits instead, symmetric
//!    ([`row_scale16`], [`quantize16`]): 65,535 levels and no zero point, with the same int8
//!    weights, for `k ≤` [`MAX_K16`].
//! 2. The dot products are exact integer sums in i32 (`K ≤` [`MAX_K`]), so tiling, vector width
//!    and summation order cannot change them. The kernels compute `Σ (q + 128) · w` on `u8 × i8`
//!    (what AVX-512 VNNI's `vpdpbusd` multiplies) and subtract the correction
//!    `(128 + zp) · Σ_k w[k][j]` computed at pack time ([`zero_point_correction`]); the 16-bit
//!    rows' `Σ q · w` on `i16 × i8` needs none.
//! 3. Epilogue, in this order: `(acc as f32) · scale[j]` (one f32 multiply; `scale[j] = x_scale
//!    · w_scale[j]` is computed by the compiler), `+ bias[j]`, the activation (the same
//!    functions as [`crate::gemm::Act`]), `+ residual[i][j]`, `+ out[i][j]` (with
//!    `accumulate`).
//!
//! # Packed `B`
//!
//! [`pack_b`] stores `w [k][n]` (i8) as `⌈n / 16⌉` column panels of [`NR`] = 16 columns, each
//! `⌈k / 4⌉` groups of 64 bytes: group `g` of panel `p` holds `w[4g + t][16p + c]` at byte
//! `(p · ⌈k/4⌉ + g) · 64 + 4c + t`, zero outside `w`. That is one 512-bit register of four `k`
//! steps for sixteen columns, the operand layout of `vpdpbusd`. The layout does not depend on
//! target features.
//!
//! # Kernels
//!
//! The rows are quantised once into the caller's `u8` scratch (`m · ⌈k/4⌉ · 4` bytes), then
//! tiles of up to [`MR`] = 8 rows × one panel are accumulated in registers over the whole `k`.
//! With `avx512f` and `avx512vnni` enabled at compile time (e.g. `-C target-cpu=native` on a
//! machine that has them) the tile uses `vpdpbusd`, and two full panels side by side run as
//! one function from the first group of `k` to the stored outputs (the epilogue applied from
//! registers, lane for lane the operations of the portable one). With `avx2` (and no VNNI) the
//! products widen both operands to 16 bits and multiply them with `vpmaddwd`, and for `k ≤
//! 256` run panel by panel over all the rows with the epilogue from registers (see `mod
//! avx2`); the row parameters and the quantisation run in 256-bit registers too. The 16-bit
//! rows of [`qgemm_dynamic16`] skip the widening and run the same AVX2 products (on every
//! AVX2 build, VNNI ones included: `vpdpbusd` multiplies bytes only; `k ≤ 256`) or the
//! portable tile.
//! Otherwise portable loops that LLVM vectorises for the enabled features. All give the same bits;
//! [`qgemm_portable`] is always compiled and the tests compare against it.

use crate::gemm::Act;
use crate::norm::tree16;

/// Columns per packed panel.
pub const NR: usize = 16;
/// `k` steps per packed group.
pub const KG: usize = 4;
/// Rows per register tile.
pub const MR: usize = 8;
/// The largest `k`: `255 · 128 · MAX_K` fits in i32.
pub const MAX_K: usize = 65_536;

/// 1.5 · 2^23: adding and subtracting it rounds an `|v| ≤ 2^22` to an integer, ties to even
/// (in the default rounding mode), in every quantisation step of this module.
const MAGIC: f32 = 12_582_912.0;

const fn round_up(v: usize, to: usize) -> usize {
    v.div_ceil(to).saturating_mul(to)
}

/// Bytes of packed `w [k][n]`: `⌈n/16⌉·16 · ⌈k/4⌉·4` (saturating).
pub const fn packed_len(k: usize, n: usize) -> usize {
    round_up(n, NR).saturating_mul(round_up(k, KG))
}

/// Elements of the correction and scale vectors: `n` rounded up to [`NR`].
pub const fn corr_len(n: usize) -> usize {
    round_up(n, NR)
}

/// Bytes of `u8` scratch [`qgemm`] needs: `m · ⌈k/4⌉·4` (saturating).
pub const fn scratch_len(m: usize, k: usize) -> usize {
    m.saturating_mul(round_up(k, KG))
}

/// Packs `w [k][n]` (see the module docs). Contract: `w.len() ≥ k·n`,
/// `out.len() ≥ packed_len(k, n)`; otherwise nothing is written.
pub fn pack_b(w: &[i8], k: usize, n: usize, out: &mut [i8]) {
    let ok = k.checked_mul(n).is_some_and(|kn| w.len() >= kn) && out.len() >= packed_len(k, n);
    contract!(ok);
    if !ok {
        return;
    }
    let groups = k.div_ceil(KG);
    for (idx, o) in out[..packed_len(k, n)].iter_mut().enumerate() {
        let (block, byte) = (idx / 64, idx % 64);
        let (p, g) = (block / groups.max(1), block % groups.max(1));
        let (c, t) = (byte / KG, byte % KG);
        let (kk, j) = (g * KG + t, p * NR + c);
        *o = if kk < k && j < n { w[kk * n + j] } else { 0 };
    }
}

/// The per-column correction `(128 + zp) · Σ_k w[k][j]` (zero for padding columns). Contract:
/// `w.len() ≥ k·n`, `k ≤ MAX_K`, `out.len() ≥ corr_len(n)`; otherwise nothing is written.
pub fn zero_point_correction(w: &[i8], k: usize, n: usize, zp: i8, out: &mut [i32]) {
    let ok =
        k <= MAX_K && k.checked_mul(n).is_some_and(|kn| w.len() >= kn) && out.len() >= corr_len(n);
    contract!(ok);
    if !ok {
        return;
    }
    for (j, o) in out[..corr_len(n)].iter_mut().enumerate() {
        let mut s = 0i32;
        if j < n {
            for kk in 0..k {
                s = s.wrapping_add(w[kk * n + j] as i32);
            }
        }
        *o = s.wrapping_mul(128 + zp as i32);
    }
}

/// Quantises one value (step 1 of the module docs).
#[inline(always)]
pub fn quantize(x: f32, scale: f32, zp: i8) -> i8 {
    round_to_i8(x / scale, zp)
}

/// [`quantize`] of `x` whose scale's reciprocal is `inv`: `x · inv` in place of `x / scale`
/// (the rows of [`qgemm_dynamic`]).
#[inline(always)]
pub fn quantize_mul(x: f32, inv: f32, zp: i8) -> i8 {
    round_to_i8(x * inv, zp)
}

/// The steps of [`quantize`] after the division.
#[inline(always)]
fn round_to_i8(v: f32, zp: i8) -> i8 {
    // Comparisons, not `max`/`min`: a NaN fails both and becomes -256, and each is one vector
    // max/min instruction.
    let v = if v > -256.0 { v } else { -256.0 };
    let v = if v < 256.0 { v } else { 256.0 };
    let r = (v + MAGIC) - MAGIC;
    // SAFETY: `r` is an integer in [-256, 256], so the conversion is exact and in range.
    let q = unsafe { r.to_int_unchecked::<i32>() };
    (q + zp as i32).clamp(-128, 127) as i8
}

/// Quantises `x` into `out` as `q + 128` (u8), zero-filling `out` past `x`. No contract: the
/// shorter of the two bounds what is quantised.
pub fn quantize_row(x: &[f32], scale: f32, zp: i8, out: &mut [u8]) {
    quantize_row_as::<false>(x, scale, zp, out);
}

/// [`quantize_row`] by [`quantize_mul`]: `inv` is the reciprocal of the row's scale.
pub fn quantize_row_mul(x: &[f32], inv: f32, zp: i8, out: &mut [u8]) {
    quantize_row_as::<true>(x, inv, zp, out);
}

/// [`quantize_row`] (`MUL = false`, `s` the scale) or [`quantize_row_mul`] (`s` its reciprocal).
#[inline(always)]
fn quantize_row_as<const MUL: bool>(x: &[f32], s: f32, zp: i8, out: &mut [u8]) {
    let n = x.len().min(out.len());
    let (head, tail) = out.split_at_mut(n);
    let (xc, xt) = x[..n].as_chunks::<16>();
    let (oc, ot) = head.as_chunks_mut::<16>();
    for (o, c) in oc.iter_mut().zip(xc) {
        *o = wide::quantize16::<MUL>(c, s, zp);
    }
    for (o, &v) in ot.iter_mut().zip(xt) {
        *o = (quantize_as::<MUL>(v, s, zp) as i32 + 128) as u8;
    }
    tail.fill(0);
}

/// [`quantize`] or [`quantize_mul`].
#[inline(always)]
fn quantize_as<const MUL: bool>(x: f32, s: f32, zp: i8) -> i8 {
    if MUL {
        quantize_mul(x, s, zp)
    } else {
        quantize(x, s, zp)
    }
}

/// [`quantize_row`] with one scale per element (`x[i]` with `scales[i]`): per-channel
/// activation scales. No contract: the shortest of `x` and `scales` bounds what is quantised.
pub fn quantize_row_channels(x: &[f32], scales: &[f32], zp: i8, out: &mut [u8]) {
    let n = x.len().min(scales.len()).min(out.len());
    let (head, tail) = out.split_at_mut(n);
    for ((o, &v), &s) in head.iter_mut().zip(x).zip(scales) {
        *o = (quantize(v, s, zp) as i32 + 128) as u8;
    }
    tail.fill(0);
}

/// The per-column sums `Σ_k w[k][j]` (zero for padding columns) that [`qgemm_dynamic`]
/// corrects each row's zero point with. Contract: as [`zero_point_correction`].
pub fn column_sums(w: &[i8], k: usize, n: usize, out: &mut [i32]) {
    let ok =
        k <= MAX_K && k.checked_mul(n).is_some_and(|kn| w.len() >= kn) && out.len() >= corr_len(n);
    contract!(ok);
    if !ok {
        return;
    }
    for (j, o) in out[..corr_len(n)].iter_mut().enumerate() {
        let mut s = 0i32;
        if j < n {
            for kk in 0..k {
                s = s.wrapping_add(w[kk * n + j] as i32);
            }
        }
        *o = s;
    }
}

/// f32 elements of row parameters [`qgemm_dynamic`] needs: two per row (saturating).
pub const fn row_params_len(m: usize) -> usize {
    m.saturating_mul(2)
}

/// The dynamic quantisation parameters `(scale, zero point)` of one row, from its finite
/// elements (non-finite ones saturate when quantised):
///
/// - symmetric: `scale = max |x| / 127`, zero point 0;
/// - asymmetric: `lo = min(0, min x)`, `hi = max(0, max x)`, `scale = (hi - lo) / 255`,
///   `zero point = clamp(round_half_even(-128 - lo / scale), -128, 127)`.
///
/// A row of zeros (or a range that is not finite) gets scale 1 and zero point 0.
pub fn row_params(x: &[f32], asymmetric: bool) -> (f32, i8) {
    let (lo, hi) = row_range(x);
    if asymmetric {
        let w = hi - lo;
        if !(w > 0.0 && w.is_finite()) {
            return (1.0, 0);
        }
        let scale = w / 255.0;
        // In [-128, 127.5]: lo / scale is in [-255, 0].
        let z = -128.0 - lo / scale;
        let r = (z + MAGIC) - MAGIC;
        (scale, (r as i32).clamp(-128, 127) as i8)
    } else {
        let m = hi.max(-lo);
        if !(m > 0.0 && m.is_finite()) {
            return (1.0, 0);
        }
        (m / 127.0, 0)
    }
}

/// The minimum and maximum of the finite elements of `x` and 0 (non-finite elements read as 0).
#[inline(always)]
fn row_range(x: &[f32]) -> (f32, f32) {
    // Min and max are exact, so the lane order cannot change them; the range always includes 0.
    let (chunks, tail) = x.as_chunks::<16>();
    let (mut lo, mut hi) = wide::row_min_max(chunks);
    for &v in tail {
        let v = finite(v);
        lo = if lo < v { lo } else { v };
        hi = if hi > v { hi } else { v };
    }
    (lo, hi)
}

/// The largest magnitude of a 16-bit activation of [`qgemm_dynamic16`].
pub const Q16_MAX: i16 = 32_767;

/// The scale of one row of [`qgemm_dynamic16`]: `max |x| / 32767` over its finite elements,
/// 1 for a row without a finite nonzero element (symmetric: no zero point).
pub fn row_scale16(x: &[f32]) -> f32 {
    let (lo, hi) = row_range(x);
    let m = if hi > -lo { hi } else { -lo };
    if m > 0.0 && m.is_finite() {
        m / Q16_MAX as f32
    } else {
        1.0
    }
}

/// One activation of [`qgemm_dynamic16`] from its row's reciprocal scale `inv`:
/// `clamp(round_half_even(x · inv), -32767, 32767)`; a NaN becomes -32767.
#[inline(always)]
pub fn quantize16(x: f32, inv: f32) -> i16 {
    const M: f32 = Q16_MAX as f32;
    let v = x * inv;
    // Comparisons, not `max`/`min`: a NaN fails both and becomes -32767.
    let v = if v > -M { v } else { -M };
    let v = if v < M { v } else { M };
    let r = (v + MAGIC) - MAGIC;
    // SAFETY: `r` is an integer in [-32767, 32767], so the conversion is exact and in range.
    unsafe { r.to_int_unchecked::<i32>() as i16 }
}

/// Quantises `x` by [`quantize16`] into `out` as two little-endian bytes per activation,
/// zero-filling `out` past `x`. No contract: the shorter of the two bounds what is quantised.
pub fn quantize_row16(x: &[f32], inv: f32, out: &mut [u8]) {
    let (pairs, _) = out.as_chunks_mut::<2>();
    let n = x.len().min(pairs.len());
    let (head, tail) = pairs.split_at_mut(n);
    for (o, &v) in head.iter_mut().zip(x) {
        *o = quantize16(v, inv).to_le_bytes();
    }
    tail.as_flattened_mut().fill(0);
}

/// The largest `k` of [`qgemm_dynamic16`]: `32767 · 128 · MAX_K16` fits in i32.
pub const MAX_K16: usize = 512;

/// Bytes of scratch [`qgemm_dynamic16`] needs: two per activation, `2 · m · ⌈k/4⌉·4`
/// (saturating).
pub const fn scratch16_len(m: usize, k: usize) -> usize {
    scratch_len(m, k).saturating_mul(2)
}

/// `out [m][n] = epilogue(q · w)` with each row of `x` quantised to 16 bits at run time, int8
/// weights (W8A16): row `i` gets the scale `s_i` of [`row_scale16`] and `q[i][k] =
/// quantize16(x[i][k], 1 / s_i)`; `acc = Σ_k q[i][k] · w[k][j]` in i32 (exact: `k ≤`
/// [`MAX_K16`]); then the epilogue of [`qgemm_dynamic`] with `x_scale · w_scale[j]` replaced
/// by `s_i · ep.scale[j]` (`ep.scale` holds the weight's scales). 256 times the levels of the
/// 8-bit rows for the same weight and the same integer products: on AVX2 builds both run on
/// `vpmaddwd`, which multiplies 16-bit operands. `scratch` receives the rows, `rows` each
/// row's `[scale, 0]`.
///
/// Contract: `k ≤ MAX_K16`, `x.len() ≥ m·k`, `packed.len() ≥ packed_len(k, n)`, `ep.scale` ≥
/// `corr_len(n)`, `bias` ≥ `n`, `residual` ≥ `m·n`, `scratch.len() ≥ scratch16_len(m, k)`,
/// `rows.len() ≥ row_params_len(m)`, `out.len() ≥ m·n`; otherwise nothing is written.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_dynamic16(
    x: &[f32],
    m: usize,
    k: usize,
    packed: &[i8],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
) {
    dynamic16(x, [m, k, n], packed, ep, scratch, rows, out, Tile::Fast);
}

/// [`qgemm_dynamic16`] on the plain reference loops, whatever the target features.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_dynamic16_portable(
    x: &[f32],
    m: usize,
    k: usize,
    packed: &[i8],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
) {
    dynamic16(x, [m, k, n], packed, ep, scratch, rows, out, Tile::Portable);
}

#[allow(clippy::too_many_arguments)]
fn dynamic16(
    x: &[f32],
    [m, k, n]: [usize; 3],
    packed: &[i8],
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
    tile: Tile,
) {
    let room = scratch.len() >= scratch16_len(m, k);
    let Some(p) = problem(x, [m, k, MAX_K16], packed, None, n, ep, room, out)
        .filter(|_| rows.len() >= row_params_len(m))
    else {
        contract!(false);
        return;
    };
    let params = rows.chunks_exact_mut(2).take(m);
    if k == 0 {
        // No columns: every row's sum is 0 whatever its scale.
        params.for_each(|r| r.copy_from_slice(&[1.0, 0.0]));
    } else {
        let dsts = scratch.chunks_exact_mut(2 * p.kp);
        for ((row, dst), r) in x.chunks_exact(k).zip(dsts).zip(params) {
            let s = row_scale16(row);
            quantize_row16(row, 1.0 / s, dst);
            r.copy_from_slice(&[s, 0.0]);
        }
    }
    let p = Problem {
        rows: Some(rows),
        ..p
    };
    run(&p, Acts::I16(scratch), out, tile);
}

/// [`row_params`] of each `k`-wide row of `x` (`k > 0`) into `rows` as `[scale, zero point]`
/// pairs, row by row.
#[cfg_attr(
    all(target_arch = "x86_64", target_feature = "avx512f", not(test)),
    allow(dead_code)
)]
fn rows_params_generic(x: &[f32], k: usize, asymmetric: bool, rows: &mut [f32]) {
    for (row, r) in x.chunks_exact(k).zip(rows.chunks_exact_mut(2)) {
        let (sc, zp) = row_params(row, asymmetric);
        r.copy_from_slice(&[sc, zp as f32]);
    }
}

/// [`rows_params_generic`] of each whole group of `G` rows through `group` (the group's rows,
/// its `2·G` parameters), the rows past the last whole group through the generic body.
#[cfg(all(
    target_arch = "x86_64",
    any(target_feature = "avx512f", target_feature = "avx2")
))]
#[inline(always)]
fn rows_params_by<const G: usize>(
    x: &[f32],
    k: usize,
    asymmetric: bool,
    rows: &mut [f32],
    group: impl Fn(&[f32], &mut [f32]),
) {
    let groups = x.len() / k.max(1) / G;
    let (head, tail) = x.split_at(groups * G * k);
    let (rh, rt) = rows.split_at_mut((groups * 2 * G).min(rows.len()));
    for (g, r) in head.chunks_exact(G * k).zip(rh.chunks_exact_mut(2 * G)) {
        group(g, r);
    }
    rows_params_generic(tail, k, asymmetric, rt);
}

/// Lane-wise minima and maxima of `chunks` over 16 lanes that start at 0, non-finite elements
/// read as 0. Each step is written `a < b ? a : b`, the operand order of one `minps` (likewise
/// `maxps`). Not inlined: inlined next to the reduction, LLVM regroups the lanes into narrow
/// vectors.
#[inline(never)]
#[cfg_attr(
    all(target_arch = "x86_64", target_feature = "avx512f", not(test)),
    allow(dead_code)
)]
fn chunk_min_max(chunks: &[[f32; 16]]) -> ([f32; 16], [f32; 16]) {
    let (mut lo, mut hi) = ([0.0f32; 16], [0.0f32; 16]);
    for c in chunks {
        for j in 0..16 {
            let v = finite(c[j]);
            lo[j] = if lo[j] < v { lo[j] } else { v };
            hi[j] = if hi[j] > v { hi[j] } else { v };
        }
    }
    (lo, hi)
}

/// The minimum and maximum of [`chunk_min_max`]'s lanes, each reduced by [`tree16`].
#[inline(always)]
#[cfg_attr(
    all(target_arch = "x86_64", target_feature = "avx512f", not(test)),
    allow(dead_code)
)]
fn row_min_max_generic(chunks: &[[f32; 16]]) -> (f32, f32) {
    let (lo, hi) = chunk_min_max(chunks);
    (
        tree16(lo, |a, b| if a < b { a } else { b }),
        tree16(hi, |a, b| if a > b { a } else { b }),
    )
}

/// `v`, or 0 for a non-finite `v`.
#[inline(always)]
fn finite(v: f32) -> f32 {
    if v.abs() <= f32::MAX { v } else { 0.0 }
}

/// Sixteen `q + 128` of [`quantize`] (or, with `MUL`, [`quantize_mul`]) at a time (the shared
/// step of [`quantize_row`] and [`quantize_row_mul`]).
#[inline(always)]
#[cfg_attr(
    all(
        target_arch = "x86_64",
        any(target_feature = "avx512f", target_feature = "avx2")
    ),
    allow(dead_code)
)]
fn quantize16_generic<const MUL: bool>(x: &[f32; 16], s: f32, zp: i8) -> [u8; 16] {
    x.map(|v| (quantize_as::<MUL>(v, s, zp) as i32 + 128) as u8)
}

/// The quantisation steps as the build runs them.
#[cfg(not(any(
    all(target_arch = "x86_64", target_feature = "avx512f"),
    all(target_arch = "x86_64", target_feature = "avx2")
)))]
mod wide {
    pub(super) use super::quantize16_generic as quantize16;
    pub(super) use super::row_min_max_generic as row_min_max;
    pub(super) use super::rows_params_generic as rows_params;
}

/// [`quantize16_generic`] and [`rows_params_generic`] in 256-bit registers, the same bits
/// lane for lane: the generic quantisation measured slower on these builds, and each row's
/// parameters are a chain of dependent divisions that eight rows can share.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    not(target_feature = "avx512f")
))]
mod wide {
    use super::MAGIC;
    pub(super) use super::row_min_max_generic as row_min_max;
    use core::arch::x86_64::*;

    #[inline(always)]
    pub(super) fn quantize16<const MUL: bool>(x: &[f32; 16], s: f32, zp: i8) -> [u8; 16] {
        // SAFETY: this module is compiled only when the build enables AVX2.
        unsafe { quantize16_avx2::<MUL>(x, s, zp) }
    }

    /// [`super::rows_params_generic`], eight rows at a time: each row's minimum and maximum
    /// from lane-wise minima and maxima (a partial last chunk padded with zeros, which every
    /// range includes; minima and maxima are exact, so the order cannot change them), then
    /// the steps of [`super::row_params`] for the eight rows in the lanes of one register.
    /// The rows past the last eight go through [`super::row_params`].
    #[inline(always)]
    pub(super) fn rows_params(x: &[f32], k: usize, asymmetric: bool, rows: &mut [f32]) {
        // SAFETY: as above.
        super::rows_params_by::<8>(x, k, asymmetric, rows, |g, r| unsafe {
            params8_avx2(g, k, asymmetric, r)
        });
    }

    /// Eight `k`-wide rows `x` (`k > 0`) → their `[scale, zero point]` pairs in `out` (16).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn params8_avx2(x: &[f32], k: usize, asymmetric: bool, out: &mut [f32]) {
        let s = _mm256_set1_ps;
        let max = s(f32::MAX);
        let (mut lo, mut hi) = ([0.0f32; 8], [0.0f32; 8]);
        for ((row, l), h) in x.chunks_exact(k).zip(lo.iter_mut()).zip(hi.iter_mut()) {
            let (chunks, tail) = row.as_chunks::<8>();
            let mut pad = [0.0f32; 8];
            pad[..tail.len()].copy_from_slice(tail);
            let pad = (!tail.is_empty()).then_some(&pad);
            // `v < lo ? v : lo` (and likewise the maximum) skips a NaN `v`, which `finite`
            // reads as 0, already in the range; an infinity stays in its lane, and only then
            // does the row run again with `finite`.
            let (mut vl, mut vh) = fold8(chunks, pad, |(l, h), v| {
                (_mm256_min_ps(v, l), _mm256_max_ps(v, h))
            });
            let inf = |v: __m256| {
                let abs = _mm256_andnot_ps(s(-0.0), v);
                _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(abs, max)) != 0
            };
            if inf(vl) || inf(vh) {
                (vl, vh) = fold8(chunks, pad, |(l, h), v| {
                    // `finite`: |v| <= MAX ? v : 0 (NaN fails the comparison).
                    let abs = _mm256_andnot_ps(s(-0.0), v);
                    let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(abs, max), v);
                    (_mm256_min_ps(l, v), _mm256_max_ps(h, v))
                });
            }
            (*l, *h) = (
                reduce8(vl, |a, b| _mm_min_ps(a, b)),
                reduce8(vh, |a, b| _mm_max_ps(a, b)),
            );
        }
        // SAFETY: eight floats each.
        let (lo, hi) = unsafe { (_mm256_loadu_ps(lo.as_ptr()), _mm256_loadu_ps(hi.as_ptr())) };
        let (scale, zp) = if asymmetric {
            let w = _mm256_sub_ps(hi, lo);
            let ok = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(w, _mm256_setzero_ps()),
                _mm256_cmp_ps::<_CMP_LE_OQ>(w, max),
            );
            let scale = _mm256_div_ps(w, s(255.0));
            // In [-128, 127.5]: lo / scale is in [-255, 0] (on the valid lanes).
            let z = _mm256_sub_ps(s(-128.0), _mm256_div_ps(lo, scale));
            let r = _mm256_sub_ps(_mm256_add_ps(z, s(MAGIC)), s(MAGIC));
            let q = _mm256_min_epi32(
                _mm256_max_epi32(_mm256_cvttps_epi32(r), _mm256_set1_epi32(-128)),
                _mm256_set1_epi32(127),
            );
            (
                _mm256_blendv_ps(s(1.0), scale, ok),
                _mm256_and_ps(ok, _mm256_cvtepi32_ps(q)),
            )
        } else {
            let m = _mm256_max_ps(hi, _mm256_sub_ps(_mm256_setzero_ps(), lo));
            let ok = _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(m, _mm256_setzero_ps()),
                _mm256_cmp_ps::<_CMP_LE_OQ>(m, max),
            );
            (
                _mm256_blendv_ps(s(1.0), _mm256_div_ps(m, s(127.0)), ok),
                _mm256_setzero_ps(),
            )
        };
        let (mut sc, mut zq) = ([0.0f32; 8], [0.0f32; 8]);
        // SAFETY: eight floats each.
        unsafe {
            _mm256_storeu_ps(sc.as_mut_ptr(), scale);
            _mm256_storeu_ps(zq.as_mut_ptr(), zp);
        }
        for ((o, &a), &b) in out.chunks_exact_mut(2).zip(&sc).zip(&zq) {
            o.copy_from_slice(&[a, b]);
        }
    }

    /// `step` over the chunks of a row, then over its zero-padded tail if it has one (a
    /// chunk of zeros changes no range, which starts at 0), from two zero registers: a plain
    /// loop (a chained iterator compiles to a slower one).
    #[inline(always)]
    fn fold8(
        chunks: &[[f32; 8]],
        pad: Option<&[f32; 8]>,
        step: impl Fn((__m256, __m256), __m256) -> (__m256, __m256),
    ) -> (__m256, __m256) {
        // SAFETY (the loads): this module is compiled only when the build enables AVX2; each
        // chunk holds the eight floats its load reads.
        let mut acc = unsafe { (_mm256_setzero_ps(), _mm256_setzero_ps()) };
        for c in chunks {
            acc = step(acc, unsafe { _mm256_loadu_ps(c.as_ptr()) });
        }
        if let Some(p) = pad {
            acc = step(acc, unsafe { _mm256_loadu_ps(p.as_ptr()) });
        }
        acc
    }

    /// The eight lanes of `v` reduced by `f` (a minimum or a maximum: any order gives the
    /// same value).
    #[inline(always)]
    fn reduce8(v: __m256, f: impl Fn(__m128, __m128) -> __m128) -> f32 {
        // SAFETY: this module is compiled only when the build enables AVX2.
        unsafe {
            let l = f(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let l = f(l, _mm_movehl_ps(l, l));
            let l = f(l, _mm_shuffle_ps::<0b01>(l, l));
            _mm_cvtss_f32(l)
        }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn quantize16_avx2<const MUL: bool>(x: &[f32; 16], scale: f32, zp: i8) -> [u8; 16] {
        let s = _mm256_set1_ps;
        let q = |x: __m256| {
            let v = if MUL {
                _mm256_mul_ps(x, s(scale))
            } else {
                _mm256_div_ps(x, s(scale))
            };
            // `v > -256 ? v : -256` and `v < 256 ? v : 256` (the operand order of maxps/minps:
            // a NaN becomes -256).
            let v = _mm256_min_ps(_mm256_max_ps(v, s(-256.0)), s(256.0));
            // `cvtps2dq` rounds half to even (the default rounding mode, which Rust assumes),
            // as the magic-number steps of `round_to_i8` do on [-256, 256].
            _mm256_add_epi32(
                _mm256_cvtps_epi32(v),
                _mm256_set1_epi32(i32::from(zp) + 128),
            )
        };
        // SAFETY: `x` holds the sixteen floats the loads read.
        let (a, b) = unsafe {
            (
                _mm256_loadu_ps(x.as_ptr()),
                _mm256_loadu_ps(x.as_ptr().add(8)),
            )
        };
        // `clamp(q + zp, -128, 127) + 128` is `q + zp + 128` saturated to 0..=255, what the
        // two unsigned saturating packs do: to u16 (lanes a0-3 b0-3 | a4-7 b4-7, per 128-bit
        // half; the lanes are in -256..=511), the 64-bit permute restores the order, then to
        // u8.
        let t = _mm256_packus_epi32(q(a), q(b));
        let t = _mm256_permute4x64_epi64::<0b11_01_10_00>(t);
        let u = _mm_packus_epi16(_mm256_castsi256_si128(t), _mm256_extracti128_si256::<1>(t));
        let mut out = [0u8; 16];
        // SAFETY: sixteen bytes.
        unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), u) };
        out
    }
}

/// [`quantize16_generic`] and [`row_min_max_generic`] in 512-bit registers (LLVM runs the
/// generic bodies in 256-bit halves on cores it tunes for 256-bit vectors): each step the same
/// operation, lane for lane.
#[cfg(all(target_arch = "x86_64", target_feature = "avx512f"))]
mod wide {
    use super::MAGIC;
    use crate::norm::wide::{tree16, tree16_rows};
    use core::arch::x86_64::*;

    #[inline(always)]
    pub(super) fn quantize16<const MUL: bool>(x: &[f32; 16], s: f32, zp: i8) -> [u8; 16] {
        // SAFETY: this module is compiled only when the build enables AVX-512F.
        unsafe { quantize16_avx512::<MUL>(x, s, zp) }
    }

    #[inline(always)]
    pub(super) fn row_min_max(chunks: &[[f32; 16]]) -> (f32, f32) {
        // SAFETY: as above.
        unsafe { row_min_max_avx512(chunks) }
    }

    /// [`super::rows_params_generic`], sixteen rows at a time in the lanes of a register: each
    /// row's lane minima and maxima as in [`row_min_max_avx512`] (a partial last chunk padded
    /// with zeros, which every range includes), transposed, reduced across the sixteen vectors
    /// (minima and maxima are exact, so the order cannot change them), then the steps of
    /// [`super::row_params`] for all sixteen rows at once. The rows past the last sixteen go
    /// through [`super::row_params`].
    #[inline(always)]
    pub(super) fn rows_params(x: &[f32], k: usize, asymmetric: bool, rows: &mut [f32]) {
        // SAFETY: as above.
        super::rows_params_by::<16>(x, k, asymmetric, rows, |g, r| unsafe {
            params16_avx512(g, k, asymmetric, r)
        });
    }

    /// Sixteen `k`-wide rows `x` (`k > 0`) → their `[scale, zero point]` pairs in `out` (32).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn params16_avx512(x: &[f32], k: usize, asymmetric: bool, out: &mut [f32]) {
        let s = _mm512_set1_ps;
        let max = s(f32::MAX);
        let mut lo = [_mm512_setzero_ps(); 16];
        let mut hi = [_mm512_setzero_ps(); 16];
        for ((row, l), h) in x.chunks_exact(k).zip(lo.iter_mut()).zip(hi.iter_mut()) {
            let (chunks, tail) = row.as_chunks::<16>();
            let mut pad = [0.0f32; 16];
            pad[..tail.len()].copy_from_slice(tail);
            (*l, *h) = lanes_min_max(chunks.iter().chain(core::iter::once(&pad)));
        }
        // Lane `r` of `lo` / `hi`: row `r`'s minimum / maximum.
        let lo = tree16_rows(lo, |a, b| _mm512_min_ps(a, b));
        let hi = tree16_rows(hi, |a, b| _mm512_max_ps(a, b));
        let (scale, zp) = if asymmetric {
            let w = _mm512_sub_ps(hi, lo);
            let ok = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(w, _mm512_setzero_ps())
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(w, max);
            let scale = _mm512_div_ps(w, s(255.0));
            // In [-128, 127.5]: lo / scale is in [-255, 0] (on the valid lanes).
            let z = _mm512_sub_ps(s(-128.0), _mm512_div_ps(lo, scale));
            let r = _mm512_sub_ps(_mm512_add_ps(z, s(MAGIC)), s(MAGIC));
            let q = _mm512_min_epi32(
                _mm512_max_epi32(_mm512_cvttps_epi32(r), _mm512_set1_epi32(-128)),
                _mm512_set1_epi32(127),
            );
            (
                _mm512_mask_blend_ps(ok, s(1.0), scale),
                _mm512_maskz_mov_ps(ok, _mm512_cvtepi32_ps(q)),
            )
        } else {
            let m = _mm512_max_ps(hi, _mm512_sub_ps(_mm512_setzero_ps(), lo));
            let ok = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, _mm512_setzero_ps())
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(m, max);
            (
                _mm512_mask_blend_ps(ok, s(1.0), _mm512_div_ps(m, s(127.0))),
                _mm512_setzero_ps(),
            )
        };
        let (mut sc, mut zq) = ([0.0f32; 16], [0.0f32; 16]);
        // SAFETY: sixteen floats each.
        unsafe {
            _mm512_storeu_ps(sc.as_mut_ptr(), scale);
            _mm512_storeu_ps(zq.as_mut_ptr(), zp);
        }
        for ((o, &a), &b) in out.chunks_exact_mut(2).zip(&sc).zip(&zq) {
            o.copy_from_slice(&[a, b]);
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn quantize16_avx512<const MUL: bool>(x: &[f32; 16], scale: f32, zp: i8) -> [u8; 16] {
        let s = _mm512_set1_ps;
        // SAFETY: `x` holds the sixteen floats the load reads.
        let x = unsafe { _mm512_loadu_ps(x.as_ptr()) };
        let v = if MUL {
            _mm512_mul_ps(x, s(scale))
        } else {
            _mm512_div_ps(x, s(scale))
        };
        // `v > -256 ? v : -256` and `v < 256 ? v : 256` (the operand order of maxps/minps:
        // a NaN becomes -256).
        let v = _mm512_min_ps(_mm512_max_ps(v, s(-256.0)), s(256.0));
        let r = _mm512_sub_ps(_mm512_add_ps(v, s(MAGIC)), s(MAGIC));
        let q = _mm512_add_epi32(_mm512_cvttps_epi32(r), _mm512_set1_epi32(i32::from(zp)));
        let q = _mm512_min_epi32(
            _mm512_max_epi32(q, _mm512_set1_epi32(-128)),
            _mm512_set1_epi32(127),
        );
        let q = _mm512_add_epi32(q, _mm512_set1_epi32(128));
        let mut out = [0u8; 16];
        // SAFETY: sixteen bytes, each the low byte of a lane in 0..=255.
        unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm512_cvtepi32_epi8(q)) };
        out
    }

    /// [`super::row_min_max_generic`]: the lanes in registers, then the same lane tree.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn row_min_max_avx512(chunks: &[[f32; 16]]) -> (f32, f32) {
        let (lo, hi) = lanes_min_max(chunks);
        (
            tree16(lo, |a, b| _mm512_min_ps(a, b)),
            tree16(hi, |a, b| _mm512_max_ps(a, b)),
        )
    }

    /// [`super::chunk_min_max`] in registers: lane-wise minima and maxima of `chunks` from 0,
    /// non-finite elements read as 0.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn lanes_min_max<'a>(chunks: impl IntoIterator<Item = &'a [f32; 16]>) -> (__m512, __m512) {
        let (mut lo, mut hi) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        let max = _mm512_set1_ps(f32::MAX);
        for c in chunks {
            // SAFETY: `c` holds the sixteen floats the load reads.
            let x = unsafe { _mm512_loadu_ps(c.as_ptr()) };
            // `finite`: |v| <= MAX ? v : 0 (NaN fails the comparison).
            let fin = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(_mm512_abs_ps(x), max);
            let v = _mm512_maskz_mov_ps(fin, x);
            lo = _mm512_min_ps(lo, v);
            hi = _mm512_max_ps(hi, v);
        }
        (lo, hi)
    }
}

/// [`qgemm`] with dynamic per-row activation quantisation: each row of `x` gets its own scale
/// and zero point ([`row_params`]), written to `rows` (two f32 per row), quantises by
/// [`quantize_mul`] with `1 / scale_i` and applies it in the
/// epilogue: `(Σ (q - zp_i) · w) · (scale_i · ep.scale[j])`. `sums` are the
/// [`column_sums`] of the packed weight; `ep.scale[j]` is the weight's scale alone.
///
/// Contract: as [`qgemm`] (with `sums` for `corr`), and `rows.len() ≥ row_params_len(m)`.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_dynamic(
    x: &[f32],
    m: usize,
    k: usize,
    asymmetric: bool,
    packed: &[i8],
    sums: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
) {
    dynamic(
        x,
        m,
        k,
        asymmetric,
        packed,
        sums,
        n,
        ep,
        scratch,
        rows,
        out,
        Tile::Fast,
    );
}

/// [`qgemm_dynamic`] on the plain reference loops, whatever the target features.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_dynamic_portable(
    x: &[f32],
    m: usize,
    k: usize,
    asymmetric: bool,
    packed: &[i8],
    sums: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
) {
    dynamic(
        x,
        m,
        k,
        asymmetric,
        packed,
        sums,
        n,
        ep,
        scratch,
        rows,
        out,
        Tile::Portable,
    );
}

#[allow(clippy::too_many_arguments)]
fn dynamic(
    x: &[f32],
    m: usize,
    k: usize,
    asymmetric: bool,
    packed: &[i8],
    sums: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    rows: &mut [f32],
    out: &mut [f32],
    tile: Tile,
) {
    let room = scratch.len() >= scratch_len(m, k);
    let Some(p) = problem(x, [m, k, MAX_K], packed, Some(sums), n, ep, room, out)
        .filter(|_| rows.len() >= row_params_len(m))
    else {
        contract!(false);
        return;
    };
    let kp = p.kp;
    if kp == 0 {
        // No columns: every row's sum is 0 whatever its parameters.
        for r in rows[..row_params_len(m)].chunks_exact_mut(2) {
            r.copy_from_slice(&[1.0, 0.0]);
        }
    } else {
        // Every row's parameters first, then the rows: each row's parameters are a chain of
        // dependent steps (min/max, two divisions, a rounding), and the rows' chains overlap
        // (on AVX-512 builds sixteen rows share each step, one per lane).
        let (xr, rr) = (&x[..m * k], &mut rows[..row_params_len(m)]);
        match tile {
            Tile::Fast => wide::rows_params(xr, k, asymmetric, rr),
            Tile::Portable => rows_params_generic(xr, k, asymmetric, rr),
        }
        for ((row, dst), r) in x
            .chunks_exact(k.max(1))
            .zip(scratch.chunks_exact_mut(kp))
            .zip(rows.chunks_exact(2))
            .take(m)
        {
            // The zero point is an integer in [-128, 127], exact as f32.
            quantize_row_mul(row, 1.0 / r[0], r[1] as i8, dst);
        }
    }
    let p = Problem {
        rows: Some(rows),
        ..p
    };
    run(&p, Acts::U8(scratch), out, tile);
}

/// How the activation is quantised on entry: one scale, or one per column of `x`.
#[derive(Clone, Copy)]
enum XScale<'a> {
    Tensor(f32),
    Channel(&'a [f32]),
}

/// What [`qgemm`] does with each integer dot product (see the module docs for the order).
#[derive(Clone, Copy, Debug)]
pub struct QEpilogue<'a> {
    /// `[corr_len(n)]`: `x_scale · w_scale[j]`.
    pub scale: &'a [f32],
    /// `[n]`, added to every row after the scale.
    pub bias: Option<&'a [f32]>,
    /// Activation, after the bias.
    pub act: Act,
    /// `[m][n]`, added after the activation.
    pub residual: Option<&'a [f32]>,
    /// Add the value `out` holds on entry (after `residual`): `out` is an in-place residual.
    pub accumulate: bool,
}

struct Problem<'a> {
    m: usize,
    n: usize,
    kp: usize,
    packed: &'a [i8],
    /// The zero-point correction per column, or (with `rows`) the column sums `Σ_k w[k][j]`;
    /// `None` for symmetric 16-bit rows ([`qgemm_dynamic16`]), which have no zero point.
    corr: Option<&'a [i32]>,
    ep: QEpilogue<'a>,
    /// Dynamic per-row parameters `[scale, zero point]` per row ([`qgemm_dynamic`]).
    rows: Option<&'a [f32]>,
}

#[allow(clippy::too_many_arguments)]
fn problem<'a>(
    x: &[f32],
    [m, k, max_k]: [usize; 3],
    packed: &'a [i8],
    corr: Option<&'a [i32]>,
    n: usize,
    ep: QEpilogue<'a>,
    room: bool,
    out: &[f32],
) -> Option<Problem<'a>> {
    let mn = m.checked_mul(n)?;
    let ok = k <= max_k
        && room
        && x.len() >= m.checked_mul(k)?
        && packed.len() >= packed_len(k, n)
        && corr.is_none_or(|c| c.len() >= corr_len(n))
        && ep.scale.len() >= corr_len(n)
        && ep.bias.is_none_or(|b| b.len() >= n)
        && ep.residual.is_none_or(|r| r.len() >= mn)
        && out.len() >= mn
        && packed_len(k, n) < usize::MAX;
    ok.then_some(Problem {
        m,
        n,
        kp: round_up(k, KG),
        packed,
        corr,
        ep,
        rows: None,
    })
}

/// `out [m][n] = epilogue(quantise(x [m][k]) · w)` with `w` packed by [`pack_b`] and `corr`
/// from [`zero_point_correction`] with the same `zp`. `scratch` receives the quantised rows.
///
/// Contract: `k ≤ MAX_K`, `x.len() ≥ m·k`, `packed.len() ≥ packed_len(k, n)`, `corr` and
/// `ep.scale` ≥ `corr_len(n)`, `bias` ≥ `n`, `residual` ≥ `m·n`, `scratch.len() ≥
/// scratch_len(m, k)`, `out.len() ≥ m·n`; otherwise nothing is written.
#[allow(clippy::too_many_arguments)]
pub fn qgemm(
    x: &[f32],
    m: usize,
    k: usize,
    x_scale: f32,
    zp: i8,
    packed: &[i8],
    corr: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    out: &mut [f32],
) {
    fixed(
        x,
        m,
        k,
        XScale::Tensor(x_scale),
        zp,
        packed,
        corr,
        n,
        ep,
        scratch,
        out,
        Tile::Fast,
    );
}

/// [`qgemm`] with per-channel activation scales: `x[i][c]` is quantised with `x_scales[c]`
/// (`k` of them). The weight, its correction and the epilogue are as for [`qgemm`]; the
/// caller has folded the channel factors into the weight (`ep.scale[j]` is the common
/// activation scale times `w_scale[j]`).
///
/// Contract: as [`qgemm`], and `x_scales.len() ≥ k`.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_channels(
    x: &[f32],
    m: usize,
    k: usize,
    x_scales: &[f32],
    zp: i8,
    packed: &[i8],
    corr: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    out: &mut [f32],
) {
    fixed(
        x,
        m,
        k,
        XScale::Channel(x_scales),
        zp,
        packed,
        corr,
        n,
        ep,
        scratch,
        out,
        Tile::Fast,
    );
}

/// [`qgemm_channels`] on the plain reference loops, whatever the target features.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_channels_portable(
    x: &[f32],
    m: usize,
    k: usize,
    x_scales: &[f32],
    zp: i8,
    packed: &[i8],
    corr: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    out: &mut [f32],
) {
    fixed(
        x,
        m,
        k,
        XScale::Channel(x_scales),
        zp,
        packed,
        corr,
        n,
        ep,
        scratch,
        out,
        Tile::Portable,
    );
}

/// [`qgemm`] on the plain reference loops, whatever the target features.
#[allow(clippy::too_many_arguments)]
pub fn qgemm_portable(
    x: &[f32],
    m: usize,
    k: usize,
    x_scale: f32,
    zp: i8,
    packed: &[i8],
    corr: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    out: &mut [f32],
) {
    fixed(
        x,
        m,
        k,
        XScale::Tensor(x_scale),
        zp,
        packed,
        corr,
        n,
        ep,
        scratch,
        out,
        Tile::Portable,
    );
}

/// The products with static activation parameters: the contract check, the quantisation of the
/// rows, the tiles.
#[allow(clippy::too_many_arguments)]
fn fixed(
    x: &[f32],
    m: usize,
    k: usize,
    scale: XScale,
    zp: i8,
    packed: &[i8],
    corr: &[i32],
    n: usize,
    ep: QEpilogue,
    scratch: &mut [u8],
    out: &mut [f32],
    tile: Tile,
) {
    let scales_ok = match scale {
        XScale::Tensor(_) => true,
        XScale::Channel(c) => c.len() >= k,
    };
    let room = scratch.len() >= scratch_len(m, k);
    let Some(p) =
        problem(x, [m, k, MAX_K], packed, Some(corr), n, ep, room, out).filter(|_| scales_ok)
    else {
        contract!(false);
        return;
    };
    quantize_rows(x, m, k, p.kp, scale, zp, scratch);
    run(&p, Acts::U8(scratch), out, tile);
}

fn quantize_rows(x: &[f32], m: usize, k: usize, kp: usize, scale: XScale, zp: i8, s: &mut [u8]) {
    if kp == 0 {
        return;
    }
    for (row, dst) in x.chunks_exact(k.max(1)).zip(s.chunks_exact_mut(kp)).take(m) {
        match scale {
            XScale::Tensor(sc) => quantize_row(row, sc, zp, dst),
            XScale::Channel(sc) => quantize_row_channels(row, sc, zp, dst),
        }
    }
}

/// Which tile kernels a product runs: the plain loops, or the fastest the build enables.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Tile {
    Portable,
    Fast,
}

/// A tile kernel: `rows` (1..=MR) quantised rows of `kp` activations each (row `r` at byte
/// `r · kp`, or `2 · r · kp` for 16-bit rows) times one packed panel, into `acc[r][c]` (every
/// element of rows `0..rows` written).
type TileFn = fn(a: &[u8], rows: usize, kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]);

/// The quantised rows a product multiplies: `q + 128` as `u8` ([`qgemm`], [`qgemm_channels`],
/// [`qgemm_dynamic`]), or `i16` as two little-endian bytes ([`qgemm_dynamic16`]).
#[derive(Clone, Copy)]
enum Acts<'a> {
    U8(&'a [u8]),
    I16(&'a [u8]),
}

impl<'a> Acts<'a> {
    /// The bytes, and the bytes per activation.
    fn bytes(self) -> (&'a [u8], usize) {
        match self {
            Acts::U8(a) => (a, 1),
            Acts::I16(a) => (a, 2),
        }
    }
}

fn run(p: &Problem, acts: Acts, out: &mut [f32], tile: Tile) {
    let tile_fn: TileFn = match (tile, acts) {
        (Tile::Portable, Acts::U8(_)) => tile_portable,
        (Tile::Fast, Acts::U8(_)) => tile_fast,
        (_, Acts::I16(_)) => tile16_portable,
    };
    let (a, width) = acts.bytes();
    let panel_len = p.kp * NR;
    let panels = p.n.div_ceil(NR);
    // Without a residual after it, the activation runs once over the whole output (one call
    // that vectorises) instead of once per tile row.
    let late_act = p.ep.residual.is_none() && !p.ep.accumulate;
    // On VNNI builds only the 16-bit rows, which `vpdpbusd` cannot multiply.
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    if tile == Tile::Fast
        && (matches!(acts, Acts::I16(_))
            || !cfg!(all(
                target_feature = "avx512f",
                target_feature = "avx512vnni"
            )))
        && avx2::run(p, acts, out, late_act)
    {
        if late_act && let Some(o) = out.get_mut(..p.m * p.n) {
            p.ep.act.apply_slice(o);
        }
        return;
    }
    // Each tile call writes the accumulators of all its rows: no zeroing per tile.
    let mut acc = [[0i32; NR]; MR];
    let mut i0 = 0;
    while i0 < p.m {
        let rows = (p.m - i0).min(MR);
        let Some(a_tile) = a.get(width * i0 * p.kp..width * (i0 + rows) * p.kp) else {
            return;
        };
        let mut pi = 0;
        while pi < panels {
            #[cfg(all(
                target_arch = "x86_64",
                target_feature = "avx512f",
                target_feature = "avx512vnni"
            ))]
            if tile == Tile::Fast
                && matches!(acts, Acts::U8(_))
                && (late_act || p.ep.act == Act::None)
                && vnni::tile2(p, a_tile, rows, i0, pi, out)
            {
                pi += 2;
                continue;
            }
            let Some(panel) = p.packed.get(pi * panel_len..(pi + 1) * panel_len) else {
                return;
            };
            tile_fn(a_tile, rows, p.kp, panel, &mut acc);
            epilogue(p, &acc, i0, rows, pi * NR, !late_act, out);
            pi += 1;
        }
        i0 += rows;
    }
    if late_act && let Some(o) = out.get_mut(..p.m * p.n) {
        p.ep.act.apply_slice(o);
    }
}

/// Step 3 of the module docs for one tile; the activation only if `act`.
#[inline(always)]
fn epilogue(
    p: &Problem,
    acc: &[[i32; NR]; MR],
    i0: usize,
    rows: usize,
    c0: usize,
    act: bool,
    out: &mut [f32],
) {
    let w = (p.n - c0).min(NR);
    let (Some(corr), Some(scale)) = (
        match p.corr {
            Some(c) => c
                .get(c0..c0 + NR)
                .and_then(|c| <&[i32; NR]>::try_from(c).ok()),
            None => Some(&[0; NR]),
        },
        p.ep.scale
            .get(c0..c0 + NR)
            .and_then(|c| <&[f32; NR]>::try_from(c).ok()),
    ) else {
        return;
    };
    let bias: Option<[f32; NR]> = p.ep.bias.and_then(|b| {
        // A full panel copies a fixed 16 values (no `memcpy` call for a variable length).
        if w == NR {
            b.get(c0..c0 + NR)?.try_into().ok()
        } else {
            let mut t = [0.0f32; NR];
            t[..w].copy_from_slice(b.get(c0..c0 + w)?);
            Some(t)
        }
    });
    for (r, acc_r) in acc.iter().enumerate().take(rows) {
        let i = i0 + r;
        // Dynamic rows: this row's zero point times the column sums, its scale times the
        // column's. Static: the correction as it is (`1 ·`) and the column's scale (`1.0 ·`),
        // both exact.
        let (f, rs) = match p.rows.and_then(|rp| rp.get(2 * i..2 * i + 2)) {
            Some(&[rs, rz]) => (128 + rz as i32, rs),
            _ => (1, 1.0),
        };
        let mut v = dequant(acc_r, f, corr, rs, scale);
        if let Some(b) = &bias {
            for c in 0..NR {
                v[c] += b[c];
            }
        }
        if act {
            p.ep.act.apply_slice(&mut v[..w]);
        }
        let at = i * p.n + c0;
        if w == NR {
            let Some(o) = out.get_mut(at..at + NR) else {
                return;
            };
            store(p, &mut v, at, o);
        } else {
            let Some(o) = out.get_mut(at..at + w) else {
                return;
            };
            store(p, &mut v[..w], at, o);
        }
    }
}

/// `(acc - f · corr) · (rs · scale)` lane by lane.
#[inline(always)]
fn dequant(acc: &[i32; NR], f: i32, corr: &[i32; NR], rs: f32, scale: &[f32; NR]) -> [f32; NR] {
    core::array::from_fn(|c| acc[c].wrapping_sub(f.wrapping_mul(corr[c])) as f32 * (rs * scale[c]))
}

/// The residual and the store of one tile row (`v` and `o` of the same length).
#[inline(always)]
fn store(p: &Problem, v: &mut [f32], at: usize, o: &mut [f32]) {
    if let Some(res) = p.ep.residual.and_then(|res| res.get(at..at + v.len())) {
        for (x, &rv) in v.iter_mut().zip(res) {
            *x += rv;
        }
    }
    if p.ep.accumulate {
        for (o, &x) in o.iter_mut().zip(v.iter()) {
            *o += x;
        }
    } else {
        o.copy_from_slice(v);
    }
}

fn tile_portable(a: &[u8], rows: usize, kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]) {
    tile_portable_as::<false>(a, rows, kp, panel, acc);
}

/// [`tile_portable`] on 16-bit rows ([`qgemm_dynamic16`]): row `r` at byte `2 · r · kp`, each
/// activation two little-endian bytes.
fn tile16_portable(a: &[u8], rows: usize, kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]) {
    tile_portable_as::<true>(a, rows, kp, panel, acc);
}

fn tile_portable_as<const WIDE: bool>(
    a: &[u8],
    rows: usize,
    kp: usize,
    panel: &[i8],
    acc: &mut [[i32; NR]; MR],
) {
    match rows {
        8 => tile_rows::<8, WIDE>(a, kp, panel, acc),
        7 => tile_rows::<7, WIDE>(a, kp, panel, acc),
        6 => tile_rows::<6, WIDE>(a, kp, panel, acc),
        5 => tile_rows::<5, WIDE>(a, kp, panel, acc),
        4 => tile_rows::<4, WIDE>(a, kp, panel, acc),
        3 => tile_rows::<3, WIDE>(a, kp, panel, acc),
        2 => tile_rows::<2, WIDE>(a, kp, panel, acc),
        _ => tile_rows::<1, WIDE>(a, kp, panel, acc),
    }
}

/// `R` rows of `u8` activations (`i16`, two little-endian bytes each, with `WIDE`) times one
/// panel.
fn tile_rows<const R: usize, const WIDE: bool>(
    a: &[u8],
    kp: usize,
    panel: &[i8],
    acc: &mut [[i32; NR]; MR],
) {
    let w = if WIDE { 2 } else { 1 };
    let mut t = [[0i32; NR]; R];
    for (g, b) in panel.chunks_exact(NR * KG).enumerate() {
        for (r, tr) in t.iter_mut().enumerate() {
            let at = w * (r * kp + g * KG);
            let Some(a4) = a.get(at..at + w * KG) else {
                return;
            };
            let av: [i32; KG] = core::array::from_fn(|q| {
                if WIDE {
                    i16::from_le_bytes([a4[2 * q], a4[2 * q + 1]]) as i32
                } else {
                    a4[q] as i32
                }
            });
            for (c, tc) in tr.iter_mut().enumerate() {
                let mut s = 0i32;
                for q in 0..KG {
                    s += av[q] * b[c * KG + q] as i32;
                }
                *tc = tc.wrapping_add(s);
            }
        }
    }
    acc[..R].copy_from_slice(&t);
}

#[cfg(not(any(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "avx512vnni"
    ),
    all(target_arch = "x86_64", target_feature = "avx2")
)))]
use tile_portable as tile_fast;

#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    not(all(target_feature = "avx512f", target_feature = "avx512vnni"))
))]
use avx2::tile as tile_fast;

/// The AVX2 tile: exact `u8 × i8` products through `vpmaddwd` on 16-bit operands.
///
/// AVX2's byte product `vpmaddubsw` saturates its pair sums at `i16` (two products of
/// `255 · 127` overflow), so it cannot give the portable bits. Instead each group of four `k`
/// steps of four columns (16 bytes of the panel) is sign-extended to sixteen `i16`, each row's
/// four activation bytes of the group are zero-extended to four `u16` (one `u64`), and
/// `vpmaddwd` of the group's registers with that `u64` broadcast to every 64-bit lane sums the
/// products two by two into eight exact `i32`: the first and the second half of each column's
/// four products side by side. Those pairs are added once per chunk of `k` (`vphaddd`).
///
/// Both operands are widened to stack buffers before the products, so that the inner loop is
/// loads, `vpmaddwd` and `vpaddd` only (the activation broadcast is a `vpbroadcastq` from
/// memory); rows run two at a time: eight accumulators and the group's four panel registers.
/// For `k ≤ 256` (every BLInD layer) [`run`] takes the whole product: the panels are widened
/// once for all the rows, as many at a time as fill 8 KiB, each pair of rows is widened once
/// per such block of panels, and a full panel's epilogue runs from the registers (no
/// accumulator round trip, no per-tile call). Longer `k` goes through [`tile`], which widens
/// up to [`CHUNK`] groups of the panel and of every row of a tile per pass.
///
/// The 16-bit rows of [`super::qgemm_dynamic16`] are already what the widening makes; [`run`]
/// takes them as they are, on AVX-512 VNNI builds too (`vpdpbusd` multiplies bytes only), where
/// the 8-bit products take the VNNI tile instead and [`tile`] goes unused.
#[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
#[cfg_attr(
    all(target_feature = "avx512f", target_feature = "avx512vnni"),
    allow(dead_code)
)]
mod avx2 {
    use super::{Acts, KG, MR, NR, Problem, tile_portable};
    use crate::gemm::{Act, row_tiles};
    use core::arch::x86_64::*;
    use core::mem::MaybeUninit;

    /// The most groups of four `k` steps [`run`] takes (`k ≤ 256`): the widened panel, 8 KiB,
    /// is on the stack.
    const MAXG: usize = 64;
    /// Rows per block of [`run`]: eight accumulators and a panel group's four registers.
    const RB: usize = 2;

    /// The whole product of [`super::run`] (without the late activation, which the caller
    /// applies), panel by panel: each panel is widened once for all the rows (not once per
    /// row tile), then blocks of up to [`RB`] rows run over the whole `k` in registers, and a
    /// full panel's epilogue without a per-tile activation runs from those registers: the
    /// operations of [`super::epilogue`] lane for lane. A partial panel, or a per-tile
    /// activation, goes through the accumulators and [`super::epilogue`]. `false`, with
    /// nothing written, when `k` is longer than [`MAXG`] groups or an operand is shorter
    /// than the product reads.
    pub(super) fn run(p: &Problem, acts: Acts, out: &mut [f32], late_act: bool) -> bool {
        let (a, width) = acts.bytes();
        let groups = p.kp / KG;
        let panels = p.n.div_ceil(NR);
        let panel_len = p.kp * NR;
        let ok = (1..=MAXG).contains(&groups)
            && p.kp.is_multiple_of(KG)
            && p.m.checked_mul(p.kp * width).is_some_and(|l| l <= a.len())
            && p.m.checked_mul(p.n).is_some_and(|l| l <= out.len())
            && p.packed.len() >= panels * panel_len
            && p.corr.is_none_or(|c| c.len() >= panels * NR)
            && p.ep.scale.len() >= panels * NR
            && p.ep.bias.is_none_or(|b| b.len() >= p.n)
            && p.ep.residual.is_none_or(|r| r.len() >= p.m * p.n)
            && p.rows.is_none_or(|r| r.len() >= 2 * p.m);
        if !ok {
            return false;
        }
        let in_registers = late_act || p.ep.act == Act::None;
        // As many panels as fill the widened buffer share each widening of the rows.
        let per_block = (MAXG / groups).max(1);
        let mut bw = [MaybeUninit::<[__m256i; 4]>::uninit(); MAXG];
        let mut aw = [[MaybeUninit::<u64>::uninit(); MAXG]; RB];
        let mut acc = [[0i32; NR]; MR];
        let mut first = 0;
        while first < panels {
            let count = (panels - first).min(per_block);
            // SAFETY: the build enables avx2 (cfg of this module); panels `first..first +
            // count` are `count · groups ≤ MAXG` groups of 64 bytes inside `p.packed`
            // (checked above), contiguous.
            unsafe {
                widen_panel(
                    p.packed.as_ptr().add(first * panel_len),
                    count * groups,
                    &mut bw,
                )
            };
            // SAFETY: entries `0..count · groups` were written above; `MaybeUninit<T>` has
            // the layout of `T`.
            let bws = unsafe {
                core::slice::from_raw_parts(bw.as_ptr().cast::<[__m256i; 4]>(), count * groups)
            };
            for (i0, rows) in row_tiles(p.m, RB) {
                for (r, awr) in aw.iter_mut().enumerate().take(rows) {
                    // SAFETY: row `i0 + r < m` has `kp = 4 · groups` activations of `width`
                    // bytes inside `a`.
                    unsafe {
                        let at = a.as_ptr().add((i0 + r) * p.kp * width);
                        match acts {
                            Acts::U8(_) => widen_row(at, groups, awr),
                            Acts::I16(_) => copy_row16(at, groups, awr),
                        }
                    }
                }
                let ar = aw.as_ptr().cast::<[u64; MAXG]>();
                for (j, bp) in bws.chunks_exact(groups).enumerate() {
                    let c0 = (first + j) * NR;
                    let direct = in_registers && c0 + NR <= p.n;
                    // SAFETY: rows `0..rows` of `aw` hold `groups` widened entries; the
                    // epilogue's offsets were checked above (rows `i0..i0 + rows < m`,
                    // columns `c0..c0 + 16 ≤ n` when `direct`).
                    unsafe {
                        if rows >= 2 {
                            let s = block_rows::<2, MAXG>(ar, bp);
                            finish(p, s, i0, c0, direct, &mut acc, late_act, out);
                        } else {
                            let s = block_rows::<1, MAXG>(ar, bp);
                            finish(p, s, i0, c0, direct, &mut acc, late_act, out);
                        }
                    }
                }
            }
            first += count;
        }
        true
    }

    /// Rows `0..R` of the widened activations (rows of `N` entries) times the widened panel,
    /// over every group of `bw`: each row's sixteen column sums in order, in two registers.
    #[target_feature(enable = "avx2")]
    unsafe fn block_rows<const R: usize, const N: usize>(
        aw: *const [u64; N],
        bw: &[[__m256i; 4]],
    ) -> [[__m256i; 2]; R] {
        let mut v = [[_mm256_setzero_si256(); 4]; R];
        for (g, bq) in bw.iter().enumerate() {
            for (r, vr) in v.iter_mut().enumerate() {
                // SAFETY: the caller passes `R` rows of `aw` whose first `bw.len()` entries
                // are written.
                let av = _mm256_set1_epi64x(unsafe { (*aw.add(r))[g] } as i64);
                for (x, &b) in vr.iter_mut().zip(bq) {
                    *x = _mm256_add_epi32(*x, _mm256_madd_epi16(av, b));
                }
            }
        }
        // `vphaddd` adds neighbours within each 128-bit lane: columns 0, 1, 4, 5 | 2, 3, 6, 7
        // of the eight; the 64-bit permute puts them in order.
        v.map(|vr| {
            [
                _mm256_permute4x64_epi64(_mm256_hadd_epi32(vr[0], vr[1]), 0b11_01_10_00),
                _mm256_permute4x64_epi64(_mm256_hadd_epi32(vr[2], vr[3]), 0b11_01_10_00),
            ]
        })
    }

    /// The epilogue of rows `i0..i0 + R`, columns `c0..c0 + 16` from the sums `s`: in
    /// registers when `direct` (a full panel, no per-tile activation), otherwise through
    /// `acc` and [`super::epilogue`].
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2")]
    unsafe fn finish<const R: usize>(
        p: &Problem,
        s: [[__m256i; 2]; R],
        i0: usize,
        c0: usize,
        direct: bool,
        acc: &mut [[i32; NR]; MR],
        late_act: bool,
        out: &mut [f32],
    ) {
        if !direct {
            for (dst, sr) in acc.iter_mut().zip(s) {
                // SAFETY: `dst` is 16 i32 = 64 bytes; the stores are unaligned.
                unsafe {
                    _mm256_storeu_si256(dst.as_mut_ptr().cast(), sr[0]);
                    _mm256_storeu_si256(dst.as_mut_ptr().add(8).cast(), sr[1]);
                }
            }
            super::epilogue(p, acc, i0, R, c0, !late_act, out);
            return;
        }
        let ep = &p.ep;
        // SAFETY (every load and store below): columns `c0..c0 + 16` of the correction,
        // scale, bias, and of the residual and output rows `i0..i0 + R` (checked by [`run`]).
        let (corr, scale, bias) = unsafe {
            let sp = ep.scale.as_ptr().add(c0);
            (
                p.corr.map(|c| {
                    let cp = c.as_ptr().add(c0);
                    [
                        _mm256_loadu_si256(cp.cast()),
                        _mm256_loadu_si256(cp.add(8).cast()),
                    ]
                }),
                [_mm256_loadu_ps(sp), _mm256_loadu_ps(sp.add(8))],
                ep.bias.map(|b| {
                    let bp = b.as_ptr().add(c0);
                    [_mm256_loadu_ps(bp), _mm256_loadu_ps(bp.add(8))]
                }),
            )
        };
        for (r, sr) in s.into_iter().enumerate() {
            let i = i0 + r;
            // The zero point is an integer in [-128, 127] (written by the row parameters).
            let (f, rs) = match p.rows.and_then(|rp| rp.get(2 * i..2 * i + 2)) {
                Some(&[rs, rz]) => (128 + _mm_cvttss_si32(_mm_set_ss(rz)), rs),
                _ => (1, 1.0),
            };
            let (fv, rsv) = (_mm256_set1_epi32(f), _mm256_set1_ps(rs));
            let at = i * p.n + c0;
            for h in 0..2 {
                let d = match corr {
                    Some(c) => _mm256_sub_epi32(sr[h], _mm256_mullo_epi32(fv, c[h])),
                    None => sr[h],
                };
                let mut y = _mm256_mul_ps(_mm256_cvtepi32_ps(d), _mm256_mul_ps(rsv, scale[h]));
                if let Some(b) = bias {
                    y = _mm256_add_ps(y, b[h]);
                }
                unsafe {
                    if let Some(res) = ep.residual {
                        y = _mm256_add_ps(y, _mm256_loadu_ps(res.as_ptr().add(at + 8 * h)));
                    }
                    let o = out.as_mut_ptr().add(at + 8 * h);
                    if ep.accumulate {
                        y = _mm256_add_ps(_mm256_loadu_ps(o), y);
                    }
                    _mm256_storeu_ps(o, y);
                }
            }
        }
    }

    /// Groups of four `k` steps widened per pass of [`tile`]: 4 KiB of panel and 2 KiB of
    /// activations on the stack; a longer `k` runs in several passes, each adding its sums to
    /// the tile's.
    const CHUNK: usize = 32;

    pub(super) fn tile(a: &[u8], rows: usize, kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]) {
        let groups = panel.len() / (NR * KG);
        let ok = (1..=MR).contains(&rows)
            && groups * KG <= kp
            && rows.checked_mul(kp).is_some_and(|l| l <= a.len());
        if !ok {
            // The portable tile's own bounds handling for a short operand.
            return tile_portable(a, rows, kp, panel, acc);
        }
        if groups == 0 {
            for r in &mut acc[..rows] {
                *r = [0; NR];
            }
            return;
        }
        let mut bw = [MaybeUninit::<[__m256i; 4]>::uninit(); CHUNK];
        let mut aw = [[MaybeUninit::<u64>::uninit(); CHUNK]; MR];
        let mut g0 = 0;
        while g0 < groups {
            let ng = (groups - g0).min(CHUNK);
            // SAFETY: the build enables avx2 (cfg of this module); groups `g0..g0 + ng` of the
            // panel (64 bytes each) and bytes `4 · g0 .. 4 · (g0 + ng)` of rows `0..rows` of
            // `a` (stride `kp ≥ 4 · groups`, `rows · kp ≤ a.len()`) lie inside the operands
            // (checked above).
            unsafe {
                widen_panel(panel.as_ptr().add(g0 * NR * KG), ng, &mut bw);
                for (r, awr) in aw.iter_mut().enumerate().take(rows) {
                    widen_row(a.as_ptr().add(r * kp + g0 * KG), ng, awr);
                }
            }
            // SAFETY: entries `0..ng` of `bw` and of rows `0..rows` of `aw` were written above;
            // `MaybeUninit<T>` has the layout of `T`.
            let bws =
                unsafe { core::slice::from_raw_parts(bw.as_ptr().cast::<[__m256i; 4]>(), ng) };
            let mut r = 0;
            while r < rows {
                let ar = aw[r..].as_ptr().cast::<[u64; CHUNK]>();
                // SAFETY: as above; `block::<R>` reads rows `r..r + R < rows` of `aw`.
                unsafe {
                    if rows - r >= 2 {
                        block::<2>(ar, bws, g0 == 0, &mut acc[r..]);
                        r += 2;
                    } else {
                        block::<1>(ar, bws, g0 == 0, &mut acc[r..]);
                        r += 1;
                    }
                }
            }
            g0 += ng;
        }
    }

    /// Sign-extends `ng ≤ N` groups of 64 panel bytes at `b` into `out[0..ng]`.
    #[target_feature(enable = "avx2")]
    unsafe fn widen_panel<const N: usize>(
        b: *const i8,
        ng: usize,
        out: &mut [MaybeUninit<[__m256i; 4]>; N],
    ) {
        for (g, o) in out.iter_mut().enumerate().take(ng) {
            // SAFETY: the caller passes `ng` groups of 64 bytes at `b`.
            let bp = unsafe { b.add(g * NR * KG) };
            o.write(unsafe {
                [
                    _mm256_cvtepi8_epi16(_mm_loadu_si128(bp.cast())),
                    _mm256_cvtepi8_epi16(_mm_loadu_si128(bp.add(16).cast())),
                    _mm256_cvtepi8_epi16(_mm_loadu_si128(bp.add(32).cast())),
                    _mm256_cvtepi8_epi16(_mm_loadu_si128(bp.add(48).cast())),
                ]
            });
        }
    }

    /// Zero-extends the `4 · ng` activation bytes at `a` (`ng ≤ N`, `N` a multiple of 4) into
    /// `out[0..ng]`, four `u16` per group: four groups per `vpmovzxbw`, the last `ng % 4` one
    /// by one.
    #[target_feature(enable = "avx2")]
    unsafe fn widen_row<const N: usize>(a: *const u8, ng: usize, out: &mut [MaybeUninit<u64>; N]) {
        let whole = ng / 4 * 4;
        for g in (0..whole).step_by(4) {
            // SAFETY: the caller passes `4 · ng` bytes at `a` (16 from byte `4g`); `out` holds
            // `N ≥ g + 4` entries of 8 bytes.
            unsafe {
                let w = _mm256_cvtepu8_epi16(_mm_loadu_si128(a.add(g * KG).cast()));
                _mm256_storeu_si256(out.as_mut_ptr().add(g).cast(), w);
            }
        }
        for (g, o) in out.iter_mut().enumerate().take(ng).skip(whole) {
            // SAFETY: bytes `4g..4g + 4` lie inside the `4 · ng` the caller passes.
            let w = unsafe { a.add(g * KG).cast::<u32>().read_unaligned() } as u64;
            let w = (w | (w << 16)) & 0x0000_ffff_0000_ffff;
            o.write((w | (w << 8)) & 0x00ff_00ff_00ff_00ff);
        }
    }

    /// The `ng ≤ N` groups of four 16-bit activations (two little-endian bytes each) at `a`
    /// into `out[0..ng]` as they are: the layout [`widen_row`] makes of bytes.
    #[target_feature(enable = "avx2")]
    unsafe fn copy_row16<const N: usize>(a: *const u8, ng: usize, out: &mut [MaybeUninit<u64>; N]) {
        for (g, o) in out.iter_mut().enumerate().take(ng) {
            // SAFETY: the caller passes `8 · ng` bytes at `a`.
            o.write(u64::from_le(unsafe {
                a.add(8 * g).cast::<u64>().read_unaligned()
            }));
        }
    }

    /// [`block_rows`] over one chunk of groups, stored into `acc[0..R]` (`first`) or added
    /// to them.
    #[target_feature(enable = "avx2")]
    unsafe fn block<const R: usize>(
        aw: *const [u64; CHUNK],
        bw: &[[__m256i; 4]],
        first: bool,
        acc: &mut [[i32; NR]],
    ) {
        // SAFETY: as for `block_rows` (the caller's contract).
        let sums = unsafe { block_rows::<R, CHUNK>(aw, bw) };
        for (dst, [mut lo, mut hi]) in acc.iter_mut().zip(sums) {
            // SAFETY: `dst` is 16 i32 = 64 bytes; the loads and stores are unaligned.
            unsafe {
                if !first {
                    lo = _mm256_add_epi32(lo, _mm256_loadu_si256(dst.as_ptr().cast()));
                    hi = _mm256_add_epi32(hi, _mm256_loadu_si256(dst.as_ptr().add(8).cast()));
                }
                _mm256_storeu_si256(dst.as_mut_ptr().cast(), lo);
                _mm256_storeu_si256(dst.as_mut_ptr().add(8).cast(), hi);
            }
        }
    }
}

#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "avx512vnni"
))]
use vnni::tile as tile_fast;

/// The AVX-512 VNNI tile: one `vpdpbusd` per row and group of four `k` steps.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "avx512vnni"
))]
mod vnni {
    use super::{KG, MR, NR, Problem};
    use core::arch::x86_64::*;

    /// Two full panels `pi, pi + 1` of row tile `a` (rows `i0..i0 + rows`), from the first
    /// group of `k` to the stored outputs in 512-bit registers: the products of
    /// [`rows_n`] and the epilogue of [`super::epilogue`] without its activation (the caller
    /// checks that none is due per tile), lane for lane the same operations. `false`, with
    /// nothing written, when the panels are not both full or an operand is shorter than the
    /// tile reads.
    #[inline(always)]
    pub(super) fn tile2(
        p: &Problem,
        a: &[u8],
        rows: usize,
        i0: usize,
        pi: usize,
        out: &mut [f32],
    ) -> bool {
        let c0 = pi * NR;
        let w = 2 * NR;
        let end = c0 + w;
        let panel_len = p.kp * NR;
        let fits = |len: usize, at: usize| at.checked_add(w).is_some_and(|e| e <= len);
        let ok = end <= p.n
            && rows <= MR
            && p.kp.is_multiple_of(KG)
            && a.len() >= rows * p.kp
            && p.packed.len() >= (pi + 2) * panel_len
            && p.corr.is_some_and(|c| c.len() >= end)
            && p.ep.scale.len() >= end
            && p.ep.bias.is_none_or(|b| b.len() >= end)
            && p.rows.is_none_or(|r| r.len() >= 2 * (i0 + rows))
            && (0..rows).all(|r| fits(out.len(), (i0 + r) * p.n + c0))
            && p.ep
                .residual
                .is_none_or(|x| (0..rows).all(|r| fits(x.len(), (i0 + r) * p.n + c0)));
        if !ok {
            return false;
        }
        // SAFETY: the build enables avx512f and avx512vnni (cfg of this module); every offset
        // the kernels read or write was checked above.
        unsafe {
            match rows {
                8 => tile2_n::<8>(p, a, i0, c0, out),
                7 => tile2_n::<7>(p, a, i0, c0, out),
                6 => tile2_n::<6>(p, a, i0, c0, out),
                5 => tile2_n::<5>(p, a, i0, c0, out),
                4 => tile2_n::<4>(p, a, i0, c0, out),
                3 => tile2_n::<3>(p, a, i0, c0, out),
                2 => tile2_n::<2>(p, a, i0, c0, out),
                _ => tile2_n::<1>(p, a, i0, c0, out),
            }
        }
        true
    }

    #[target_feature(enable = "avx512f,avx512vnni")]
    unsafe fn tile2_n<const R: usize>(
        p: &Problem,
        a: &[u8],
        i0: usize,
        c0: usize,
        out: &mut [f32],
    ) {
        let kp = p.kp;
        let mut v0 = [_mm512_setzero_si512(); R];
        let mut v1 = [_mm512_setzero_si512(); R];
        let b0 = unsafe { p.packed.as_ptr().add(c0 * kp) };
        let b1 = unsafe { b0.add(NR * kp) };
        let ap = a.as_ptr();
        for g in 0..kp / KG {
            // SAFETY (loads in this loop): group `g` of both panels and bytes `4g..4g + 4` of
            // each row lie inside the slices (checked by `tile2`).
            let (bv0, bv1) = unsafe {
                (
                    _mm512_loadu_si512(b0.add(g * 64).cast()),
                    _mm512_loadu_si512(b1.add(g * 64).cast()),
                )
            };
            for (r, (x0, x1)) in v0.iter_mut().zip(v1.iter_mut()).enumerate() {
                let word = unsafe { ap.add(r * kp + g * KG).cast::<i32>().read_unaligned() };
                let wv = _mm512_set1_epi32(word);
                *x0 = _mm512_dpbusd_epi32(*x0, wv, bv0);
                *x1 = _mm512_dpbusd_epi32(*x1, wv, bv1);
            }
        }
        let ep = &p.ep;
        // `tile2` runs only with a correction.
        let Some(corr) = p.corr else { return };
        for (r, (x0, x1)) in v0.into_iter().zip(v1).enumerate() {
            let i = i0 + r;
            let (f, rs) = match p.rows.and_then(|rp| rp.get(2 * i..2 * i + 2)) {
                Some(&[rs, rz]) => (128 + rz as i32, rs),
                _ => (1, 1.0),
            };
            let at = i * p.n + c0;
            for (h, x) in [x0, x1].into_iter().enumerate() {
                let c = c0 + h * NR;
                // SAFETY: columns `c..c + 16` of the correction, scale, bias, residual and
                // output row `i` (checked by `tile2`).
                unsafe {
                    let corr = _mm512_loadu_si512(corr.as_ptr().add(c).cast());
                    let d = _mm512_sub_epi32(x, _mm512_mullo_epi32(_mm512_set1_epi32(f), corr));
                    let sc = _mm512_mul_ps(
                        _mm512_set1_ps(rs),
                        _mm512_loadu_ps(ep.scale.as_ptr().add(c)),
                    );
                    let mut y = _mm512_mul_ps(_mm512_cvtepi32_ps(d), sc);
                    if let Some(b) = ep.bias {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(b.as_ptr().add(c)));
                    }
                    if let Some(res) = ep.residual {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(res.as_ptr().add(at + h * NR)));
                    }
                    let o = out.as_mut_ptr().add(at + h * NR);
                    if ep.accumulate {
                        y = _mm512_add_ps(_mm512_loadu_ps(o), y);
                    }
                    _mm512_storeu_ps(o, y);
                }
            }
        }
    }

    pub(super) fn tile(a: &[u8], rows: usize, kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]) {
        // SAFETY: this module is compiled only when the build enables avx512f and avx512vnni.
        unsafe {
            match rows {
                8 => rows_n::<8>(a, kp, panel, acc),
                7 => rows_n::<7>(a, kp, panel, acc),
                6 => rows_n::<6>(a, kp, panel, acc),
                5 => rows_n::<5>(a, kp, panel, acc),
                4 => rows_n::<4>(a, kp, panel, acc),
                3 => rows_n::<3>(a, kp, panel, acc),
                2 => rows_n::<2>(a, kp, panel, acc),
                _ => rows_n::<1>(a, kp, panel, acc),
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512vnni")]
    fn rows_n<const R: usize>(a: &[u8], kp: usize, panel: &[i8], acc: &mut [[i32; NR]; MR]) {
        let mut v: [__m512i; R] = [_mm512_setzero_si512(); R];
        for (g, b) in panel.chunks_exact(NR * KG).enumerate() {
            // SAFETY: `b` is a chunk of exactly 64 bytes; the load is unaligned.
            let bv = unsafe { _mm512_loadu_si512(b.as_ptr().cast()) };
            for (r, vr) in v.iter_mut().enumerate() {
                let Some(a4) = a.get(r * kp + g * KG..r * kp + g * KG + KG) else {
                    return;
                };
                let word = i32::from_le_bytes([a4[0], a4[1], a4[2], a4[3]]);
                *vr = _mm512_dpbusd_epi32(*vr, _mm512_set1_epi32(word), bv);
            }
        }
        for (dst, vr) in acc.iter_mut().zip(v) {
            // SAFETY: `dst` is 16 i32 = 64 bytes; the store is unaligned.
            unsafe { _mm512_storeu_si512(dst.as_mut_ptr().cast(), vr) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, ok, violates};
    use std::vec;
    use std::vec::Vec;

    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        m: usize,
        k: usize,
        xs: f32,
        zp: i8,
        w: &[i8],
        n: usize,
        scale: &[f32],
        bias: Option<&[f32]>,
        act: Act,
        channels: Option<&[f32]>,
    ) -> Vec<f32> {
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut acc = 0i32;
                for kk in 0..k {
                    let sc = channels.map_or(xs, |c| c[kk]);
                    let q = quantize(x[i * k + kk], sc, zp) as i32 - zp as i32;
                    acc += q * w[kk * n + j] as i32;
                }
                let mut v = acc as f32 * scale[j];
                if let Some(b) = bias {
                    v += b[j];
                }
                y[i * n + j] = v;
            }
            act.apply_slice(&mut y[i * n..(i + 1) * n]);
        }
        y
    }

    /// The reference of [`qgemm_dynamic`]: per-row parameters, `acc · (s_i · w_scale[j])`.
    #[allow(clippy::too_many_arguments)]
    fn naive_dynamic(
        x: &[f32],
        m: usize,
        k: usize,
        asym: bool,
        w: &[i8],
        n: usize,
        w_scale: &[f32],
        bias: &[f32],
        act: Act,
    ) -> Vec<f32> {
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            let row = &x[i * k..(i + 1) * k];
            let (s, zp) = row_params(row, asym);
            for j in 0..n {
                let mut acc = 0i32;
                for kk in 0..k {
                    acc += (quantize_mul(row[kk], 1.0 / s, zp) as i32 - zp as i32)
                        * w[kk * n + j] as i32;
                }
                y[i * n + j] = acc as f32 * (s * w_scale[j]) + bias[j];
            }
            act.apply_slice(&mut y[i * n..(i + 1) * n]);
        }
        y
    }

    /// [`qgemm_dynamic16`] element by element, sums in i64.
    #[allow(clippy::too_many_arguments)]
    fn naive_dynamic16(
        x: &[f32],
        m: usize,
        k: usize,
        w: &[i8],
        n: usize,
        w_scale: &[f32],
        bias: &[f32],
        act: Act,
    ) -> Vec<f32> {
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            let row = &x[i * k..(i + 1) * k];
            let s = row_scale16(row);
            for j in 0..n {
                let mut acc = 0i64;
                for kk in 0..k {
                    acc += quantize16(row[kk], 1.0 / s) as i64 * w[kk * n + j] as i64;
                }
                y[i * n + j] = i32::try_from(acc).unwrap() as f32 * (s * w_scale[j]) + bias[j];
            }
            act.apply_slice(&mut y[i * n..(i + 1) * n]);
        }
        y
    }

    struct Case {
        m: usize,
        k: usize,
        n: usize,
        zp: i8,
        act: Act,
    }

    fn check(c: Case, seed: u64) {
        let Case { m, k, n, zp, act } = c;
        let mut rng = Rng::new(seed);
        let x: Vec<f32> = rng.vec(m * k).iter().map(|v| v * 3.0).collect();
        let w: Vec<i8> = (0..k * n)
            .map(|_| (rng.below(255) as i32 - 127) as i8)
            .collect();
        let xs = 0.02f32;
        let scale: Vec<f32> = (0..corr_len(n))
            .map(|j| xs * (0.001 + j as f32 * 1e-4))
            .collect();
        let bias = rng.vec(n);
        let residual = rng.vec(m * n);
        let mut packed = vec![0i8; packed_len(k, n)];
        ok(|| pack_b(&w, k, n, &mut packed));
        let mut corr = vec![0i32; corr_len(n)];
        ok(|| zero_point_correction(&w, k, n, zp, &mut corr));
        let plain = naive(&x, m, k, xs, zp, &w, n, &scale, Some(&bias), act, None);
        let mut want = plain.clone();
        for (y, r) in want.iter_mut().zip(&residual) {
            *y += r;
        }
        let ep = QEpilogue {
            scale: &scale,
            bias: Some(&bias),
            act,
            residual: Some(&residual),
            accumulate: false,
        };
        let mut s = vec![0u8; scratch_len(m, k)];
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        // No residual (the activation then runs once after the product), with and without a
        // bias.
        for bias in [Some(&bias[..]), None] {
            let ep = QEpilogue {
                bias,
                residual: None,
                ..ep
            };
            let mut fast = vec![f32::NAN; m * n];
            ok(|| qgemm(&x, m, k, xs, zp, &packed, &corr, n, ep, &mut s, &mut fast));
            let mut port = vec![f32::NAN; m * n];
            ok(|| qgemm_portable(&x, m, k, xs, zp, &packed, &corr, n, ep, &mut s, &mut port));
            assert_eq!(bits(&fast), bits(&port), "no residual, m={m} k={k} n={n}");
            if bias.is_some() {
                assert_eq!(bits(&port), bits(&plain), "no residual, m={m} k={k} n={n}");
            }
        }
        let mut fast = vec![f32::NAN; m * n];
        ok(|| qgemm(&x, m, k, xs, zp, &packed, &corr, n, ep, &mut s, &mut fast));
        let mut port = vec![f32::NAN; m * n];
        ok(|| qgemm_portable(&x, m, k, xs, zp, &packed, &corr, n, ep, &mut s, &mut port));
        assert_eq!(
            bits(&fast),
            bits(&port),
            "fast vs portable, m={m} k={k} n={n}"
        );
        assert_eq!(
            bits(&port),
            bits(&want),
            "portable vs naive, m={m} k={k} n={n}"
        );
        // In-place residual: out holds the residual on entry.
        let mut acc_out = residual.clone();
        let ep = QEpilogue {
            residual: None,
            accumulate: true,
            ..ep
        };
        ok(|| {
            qgemm(
                &x,
                m,
                k,
                xs,
                zp,
                &packed,
                &corr,
                n,
                ep,
                &mut s,
                &mut acc_out,
            )
        });
        assert_eq!(bits(&acc_out), bits(&want), "accumulate, m={m} k={k} n={n}");
        // Per-channel activation scales: each column its own (some far apart).
        let xsc: Vec<f32> = (0..k).map(|c| xs * (0.25 + (c % 7) as f32)).collect();
        let mut want = naive(
            &x,
            m,
            k,
            xs,
            zp,
            &w,
            n,
            &scale,
            Some(&bias),
            act,
            Some(&xsc),
        );
        for (y, r) in want.iter_mut().zip(&residual) {
            *y += r;
        }
        let ep = QEpilogue {
            residual: Some(&residual),
            accumulate: false,
            ..ep
        };
        let mut fast = vec![f32::NAN; m * n];
        ok(|| qgemm_channels(&x, m, k, &xsc, zp, &packed, &corr, n, ep, &mut s, &mut fast));
        let mut port = vec![f32::NAN; m * n];
        ok(|| {
            qgemm_channels_portable(&x, m, k, &xsc, zp, &packed, &corr, n, ep, &mut s, &mut port)
        });
        assert_eq!(
            bits(&fast),
            bits(&port),
            "channels: fast vs portable, m={m} k={k} n={n}"
        );
        assert_eq!(
            bits(&port),
            bits(&want),
            "channels: portable vs naive, m={m} k={k} n={n}"
        );
        // Dynamic rows, symmetric and asymmetric; some rows one-sided.
        let xd: Vec<f32> = x
            .iter()
            .enumerate()
            .map(|(i, &v)| if (i / k.max(1)) % 3 == 1 { v.abs() } else { v })
            .collect();
        let mut sums = vec![0i32; corr_len(n)];
        ok(|| column_sums(&w, k, n, &mut sums));
        for asym in [false, true] {
            let mut want = naive_dynamic(&xd, m, k, asym, &w, n, &scale, &bias, act);
            for (y, r) in want.iter_mut().zip(&residual) {
                *y += r;
            }
            let mut rows = vec![0.0f32; row_params_len(m)];
            let mut fast = vec![f32::NAN; m * n];
            ok(|| {
                qgemm_dynamic(
                    &xd, m, k, asym, &packed, &sums, n, ep, &mut s, &mut rows, &mut fast,
                )
            });
            let mut port = vec![f32::NAN; m * n];
            ok(|| {
                qgemm_dynamic_portable(
                    &xd, m, k, asym, &packed, &sums, n, ep, &mut s, &mut rows, &mut port,
                )
            });
            assert_eq!(
                bits(&fast),
                bits(&port),
                "dynamic {asym}: fast vs portable, m={m} k={k} n={n}"
            );
            assert_eq!(
                bits(&port),
                bits(&want),
                "dynamic {asym}: portable vs naive, m={m} k={k} n={n}"
            );
        }
        if k <= MAX_K16 {
            // 16-bit rows: the same weight, its own quantisation and no zero point.
            let mut want = naive_dynamic16(&xd, m, k, &w, n, &scale, &bias, act);
            for (y, r) in want.iter_mut().zip(&residual) {
                *y += r;
            }
            let mut s16 = vec![0u8; scratch16_len(m, k)];
            let mut rows = vec![0.0f32; row_params_len(m)];
            let mut fast = vec![f32::NAN; m * n];
            ok(|| qgemm_dynamic16(&xd, m, k, &packed, n, ep, &mut s16, &mut rows, &mut fast));
            let mut port = vec![f32::NAN; m * n];
            ok(|| {
                qgemm_dynamic16_portable(&xd, m, k, &packed, n, ep, &mut s16, &mut rows, &mut port)
            });
            assert_eq!(
                bits(&fast),
                bits(&port),
                "dynamic16: fast vs portable, m={m} k={k} n={n}"
            );
            assert_eq!(
                bits(&port),
                bits(&want),
                "dynamic16: portable vs naive, m={m} k={k} n={n}"
            );
        }
        if k > 1 {
            // The per-channel scales matter: one tensor scale gives other sums.
            let mut one = vec![f32::NAN; m * n];
            ok(|| qgemm(&x, m, k, xs, zp, &packed, &corr, n, ep, &mut s, &mut one));
            assert_ne!(bits(&one), bits(&port), "m={m} k={k} n={n}");
        }
    }

    #[test]
    fn qgemm_matches_naive_and_portable() {
        let shapes = [
            (1, 1, 1),
            (37, 64, 192),
            (37, 256, 64),
            (100, 64, 64),
            (5, 7, 17),
            (9, 130, 33),
            (4, 4, 16),
            // Every tile height 1..=MR appears above or here.
            (2, 9, 31),
            (3, 64, 48),
            (6, 33, 20),
            (7, 16, 16),
            // Longer than the whole-product path of the AVX2 build takes (k ≤ 256).
            (5, 300, 40),
        ];
        for (i, &(m, k, n)) in shapes.iter().enumerate() {
            for (zp, act) in [(0, Act::None), (-3, Act::Gelu), (17, Act::Relu)] {
                check(Case { m, k, n, zp, act }, i as u64 * 7 + 1);
            }
        }
    }

    /// An epilogue that only scales.
    fn scaled(scale: &[f32]) -> QEpilogue<'_> {
        QEpilogue {
            scale,
            bias: None,
            act: Act::None,
            residual: None,
            accumulate: false,
        }
    }

    /// Dynamic rows multiply by the reciprocal of their scale, on every tile: on this row
    /// `x / scale` and `x · (1 / scale)` round to 78 and 79.
    #[test]
    fn dynamic_rows_quantise_by_the_reciprocal() {
        let (mx, v) = (f32::from_bits(1_080_849_678), f32::from_bits(1_074_931_738));
        let (s, zp) = row_params(&[mx, v], false);
        assert_eq!((quantize(v, s, zp), quantize_mul(v, 1.0 / s, zp)), (78, 79));
        // Seventeen equal rows: sixteen in the lanes of one register (AVX-512), one more.
        let (m, k, n) = (17, 2, 1);
        let x: Vec<f32> = (0..m).flat_map(|_| [mx, v]).collect();
        let w = [0i8, 1];
        let mut packed = vec![0i8; packed_len(k, n)];
        pack_b(&w, k, n, &mut packed);
        let mut sums = vec![0i32; corr_len(n)];
        column_sums(&w, k, n, &mut sums);
        let scale = vec![1.0f32; corr_len(n)];
        let ep = scaled(&scale);
        for f in [qgemm_dynamic, qgemm_dynamic_portable] {
            let mut scratch = vec![0u8; scratch_len(m, k)];
            let mut rows = vec![0.0f32; row_params_len(m)];
            let mut out = vec![0.0f32; m * n];
            let (pk, sm) = (&packed[..], &sums[..]);
            ok(|| {
                f(
                    &x,
                    m,
                    k,
                    false,
                    pk,
                    sm,
                    n,
                    ep,
                    &mut scratch,
                    &mut rows,
                    &mut out,
                )
            });
            assert_eq!(out, vec![79.0 * s; m]);
        }
    }

    /// 16-bit rows: the largest magnitude maps to ±32767, non-finite values saturate (NaN to
    /// -32767), and the largest sums at `k = MAX_K16` stay exact on every tile.
    #[test]
    fn dynamic16_rows_saturate_and_stay_exact() {
        let s = row_scale16(&[0.5, -3.0, f32::INFINITY, 2.0]);
        assert_eq!(s, 3.0 / 32767.0);
        let q = |v: f32| quantize16(v, 1.0 / s);
        assert_eq!((q(-3.0), q(3.0), q(0.0)), (-32767, 32767, 0));
        assert_eq!(
            (q(f32::INFINITY), q(-1e30), q(f32::NAN)),
            (32767, -32767, -32767)
        );
        assert_eq!(row_scale16(&[0.0; 5]), 1.0);
        assert_eq!(row_scale16(&[f32::NAN, f32::NEG_INFINITY]), 1.0);
        let mut out = [7u8; 8];
        quantize_row16(&[-3.0, 1.5], 1.0 / s, &mut out);
        assert_eq!(out, [1, 128, 0, 64, 0, 0, 0, 0]);
        // Every activation ±32767 against weights of -128: |sum| = 32767 · 128 · 512.
        let (m, k, n) = (3, MAX_K16, 17);
        let x: Vec<f32> = (0..m * k)
            .map(|i| if i < k || i % 3 == 0 { -1.0 } else { 1.0 })
            .collect();
        let w = vec![-128i8; k * n];
        let mut packed = vec![0i8; packed_len(k, n)];
        pack_b(&w, k, n, &mut packed);
        let scale = vec![1.0f32; corr_len(n)];
        let bias = vec![0.0f32; n];
        let want = naive_dynamic16(&x, m, k, &w, n, &scale, &bias, Act::None);
        assert_eq!(want[0], (32767i64 * 128 * 512) as i32 as f32 / 32767.0);
        for f in [qgemm_dynamic16, qgemm_dynamic16_portable] {
            let mut scratch = vec![0u8; scratch16_len(m, k)];
            let mut rows = vec![0.0f32; row_params_len(m)];
            let mut got = vec![f32::NAN; m * n];
            let ep = scaled(&scale);
            ok(|| f(&x, m, k, &packed, n, ep, &mut scratch, &mut rows, &mut got));
            assert_eq!(got, want);
        }
        // No columns: the bias alone, every row's scale 1.
        let (bias, scale) = ([0.5f32, -1.0, 2.0], vec![1.0f32; corr_len(3)]);
        let ep = QEpilogue {
            bias: Some(&bias),
            ..scaled(&scale)
        };
        for f in [qgemm_dynamic16, qgemm_dynamic16_portable] {
            let (mut rows, mut got) = (vec![f32::NAN; 4], vec![f32::NAN; 6]);
            ok(|| f(&[], 2, 0, &[], 3, ep, &mut [], &mut rows, &mut got));
            assert_eq!(
                (rows, got),
                (vec![1.0, 0.0, 1.0, 0.0], [bias, bias].concat())
            );
        }
        // Past MAX_K16 the contract fails and nothing is written.
        let k = MAX_K16 + 1;
        let mut packed = vec![0i8; packed_len(k, 1)];
        pack_b(&vec![1i8; k], k, 1, &mut packed);
        let (mut scratch, mut rows) = (vec![0u8; scratch16_len(1, k)], vec![0.0f32; 2]);
        let mut got = [f32::NAN];
        let scale = vec![1.0f32; corr_len(1)];
        let x = vec![1.0f32; k];
        violates(|| {
            qgemm_dynamic16(
                &x,
                1,
                k,
                &packed,
                1,
                scaled(&scale),
                &mut scratch,
                &mut rows,
                &mut got,
            )
        });
        assert!(got[0].is_nan());
        // Scratch of 8-bit rows is too short for 16-bit ones.
        let (k, mut got) = (8, [f32::NAN]);
        let mut short = vec![0u8; scratch_len(1, k)];
        violates(|| {
            qgemm_dynamic16(
                &x[..k],
                1,
                k,
                &packed,
                1,
                scaled(&scale),
                &mut short,
                &mut rows,
                &mut got,
            )
        });
        assert!(got[0].is_nan());
    }

    #[test]
    fn qgemm_extreme_values_stay_exact() {
        // Saturated activations and weights at both ends, the largest sums per column.
        let (m, k, n) = (3, 300, 20);
        let x: Vec<f32> = (0..m * k)
            .map(|i| if i % 2 == 0 { 1e9 } else { -1e9 })
            .collect();
        let w: Vec<i8> = (0..k * n)
            .map(|i| if i % 3 == 0 { -128 } else { 127 })
            .collect();
        let scale = vec![1.0f32; corr_len(n)];
        let mut packed = vec![0i8; packed_len(k, n)];
        pack_b(&w, k, n, &mut packed);
        let mut corr = vec![0i32; corr_len(n)];
        zero_point_correction(&w, k, n, 0, &mut corr);
        let ep = scaled(&scale);
        let mut s = vec![0u8; scratch_len(m, k)];
        let mut out = vec![0.0f32; m * n];
        ok(|| qgemm(&x, m, k, 1.0, 0, &packed, &corr, n, ep, &mut s, &mut out));
        let want = naive(&x, m, k, 1.0, 0, &w, n, &scale, None, Act::None, None);
        assert_eq!(out, want);
    }

    #[test]
    fn row_params_cover_each_row() {
        // Symmetric: the largest magnitude maps to ±127.
        let (s, z) = row_params(&[0.5, -2.54, 1.0], false);
        assert_eq!((s, z), (2.54 / 127.0, 0));
        assert_eq!(quantize(-2.54, s, z), -127);
        // Asymmetric: [lo, hi] onto -128..=127, 0 exactly representable.
        let (s, z) = row_params(&[-0.17, 3.0, 1.0], true);
        assert_eq!(quantize(-0.17, s, z), -128);
        assert_eq!(quantize(3.0, s, z), 127);
        assert_eq!(quantize(0.0, s, z), z);
        // One-sided rows include 0; zeros and non-finite rows get scale 1.
        assert_eq!(row_params(&[1.0, 2.0], true).1, -128);
        assert_eq!(row_params(&[-1.0, -2.0], true).1, 127);
        assert_eq!(row_params(&[0.0; 3], true), (1.0, 0));
        assert_eq!(row_params(&[f32::NAN, f32::INFINITY], false), (1.0, 0));
        assert_eq!(row_params(&[f32::NAN, 2.0], false), (2.0 / 127.0, 0));
        assert_eq!(row_params(&[f32::MAX, -f32::MAX], true), (1.0, 0));
    }

    /// The lane-wise range equals a plain scan at every length (full lanes, tail, both), with
    /// non-finite values anywhere.
    #[test]
    fn row_params_equal_a_plain_scan() {
        let plain = |x: &[f32], asym: bool| {
            let (mut lo, mut hi) = (0.0f32, 0.0f32);
            for &v in x.iter().filter(|v| v.is_finite()) {
                lo = lo.min(v);
                hi = hi.max(v);
            }
            // A two-element row has no full lane: only the tail path reads it.
            row_params(&[lo, hi], asym)
        };
        let mut rng = Rng::new(41);
        for n in [0, 1, 15, 16, 17, 31, 32, 33, 64, 70] {
            for (t, asym) in [(0, false), (1, true), (2, true)] {
                let mut x: Vec<f32> = rng.vec(n).iter().map(|v| v * 5.0 - 1.0).collect();
                if t == 2 && n > 0 {
                    x[n - 1] = f32::NAN;
                    x[n / 2] = f32::NEG_INFINITY;
                    x[n / 3] = f32::INFINITY;
                }
                assert_eq!(row_params(&x, asym), plain(&x, asym), "n = {n}, case {t}");
            }
        }
    }

    /// The rows' parameters as the build computes them (sixteen rows per register on AVX-512)
    /// equal [`row_params`] row by row, for every row count and width, with zero, constant,
    /// one-sided, huge and non-finite rows among them.
    #[test]
    fn rows_params_as_built_equal_row_params() {
        let mut rng = Rng::new(43);
        for k in [1, 5, 16, 17, 64, 100] {
            for m in [1, 15, 16, 17, 33, 40] {
                let mut x: Vec<f32> = rng.vec(m * k).iter().map(|v| v * 6.0 - 2.0).collect();
                for (i, row) in x.chunks_exact_mut(k).enumerate() {
                    match i % 8 {
                        1 => row.fill(0.0),
                        2 => row.iter_mut().for_each(|v| *v = v.abs() + 1.0),
                        3 => row.iter_mut().for_each(|v| *v = -v.abs() - 1e-3),
                        4 => row[0] = f32::NAN,
                        5 => row[k - 1] = f32::INFINITY,
                        6 => row.fill(-0.0),
                        7 => {
                            row[0] = f32::MAX;
                            row[k / 2] = -f32::MAX;
                        }
                        _ => {}
                    }
                }
                for asym in [false, true] {
                    let mut got = vec![f32::NAN; 2 * m];
                    let mut want = vec![f32::NAN; 2 * m];
                    wide::rows_params(&x, k, asym, &mut got);
                    rows_params_generic(&x, k, asym, &mut want);
                    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "m = {m}, k = {k}, asymmetric {asym}"
                    );
                    for (row, p) in x.chunks_exact(k).zip(want.chunks_exact(2)) {
                        let (sc, zp) = row_params(row, asym);
                        assert_eq!([sc, zp as f32], [p[0], p[1]]);
                    }
                }
            }
        }
    }

    #[test]
    fn quantize_rounds_half_to_even_and_saturates() {
        let q = |x| quantize(x, 1.0, 0);
        assert_eq!([q(0.5), q(1.5), q(2.5), q(-0.5), q(-1.5)], [0, 2, 2, 0, -2]);
        assert_eq!(
            [q(1e30), q(-1e30), q(f32::INFINITY), q(f32::NAN)],
            [127, -128, 127, -128]
        );
        assert_eq!(quantize(126.0, 1.0, 5), 127);
        assert_eq!(quantize(-0.49, 0.001, -3), -128);
    }

    #[test]
    fn quantize_rows_and_min_max_equal_the_scalar_steps() {
        let mut rng = Rng::new(41);
        let special = [
            0.0,
            -0.0,
            0.5,
            -1.5,
            2.5,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e30,
            -1e30,
            f32::MIN_POSITIVE,
        ];
        for n in [0, 1, 15, 16, 17, 40, 64, 100] {
            let x: Vec<f32> = (0..n)
                .map(|i| {
                    if i % 5 == 0 {
                        special[i / 5 % special.len()]
                    } else {
                        rng.f32() * 600.0 - 300.0
                    }
                })
                .collect();
            type Row = fn(&[f32], f32, i8, &mut [u8]);
            type One = fn(f32, f32, i8) -> i8;
            for (scale, zp) in [(1.0, 0), (0.37, -5), (2.5, 100), (1e-3, -128)] {
                let forms: [(f32, Row, One); 2] = [
                    (scale, quantize_row, quantize),
                    (1.0 / scale, quantize_row_mul, quantize_mul),
                ];
                for (s, row, one) in forms {
                    let mut got = vec![7u8; n + 3];
                    row(&x, s, zp, &mut got);
                    let want: Vec<u8> = x
                        .iter()
                        .map(|&v| (one(v, s, zp) as i32 + 128) as u8)
                        .chain([0; 3])
                        .collect();
                    assert_eq!(got, want, "n={n} s={s} zp={zp}");
                }
            }
            let (chunks, _) = x.as_chunks::<16>();
            let (lo, hi) = wide::row_min_max(chunks);
            let (lo_g, hi_g) = row_min_max_generic(chunks);
            let b = |v: f32| v.to_bits();
            assert_eq!((b(lo), b(hi)), (b(lo_g), b(hi_g)), "n={n}");
        }
    }

    #[test]
    fn qgemm_contract_violations_write_nothing() {
        let scale = [1.0f32; NR];
        let ep = scaled(&scale);
        let packed = [0i8; 64];
        let corr = [0i32; NR];
        let mut s = [0u8; 4];
        let mut out = [7.0f32; 2];
        // x too short.
        violates(|| {
            qgemm(
                &[1.0; 3], 2, 4, 1.0, 0, &packed, &corr, 1, ep, &mut s, &mut out,
            )
        });
        assert_eq!(out, [7.0; 2]);
        // Dynamic rows without room for their parameters (everything else in bounds).
        let mut s8 = [0u8; 8];
        let mut rows = [0.0f32; 3];
        violates(|| {
            qgemm_dynamic(
                &[1.0; 8], 2, 4, true, &packed, &corr, 1, ep, &mut s8, &mut rows, &mut out,
            )
        });
        assert_eq!(out, [7.0; 2]);
        // Per-channel scales shorter than k (everything else in bounds).
        violates(|| {
            qgemm_channels(
                &[1.0; 8], 2, 4, &[1.0; 3], 0, &packed, &corr, 1, ep, &mut s8, &mut out,
            )
        });
        assert_eq!(out, [7.0; 2]);
        let mut small = [0i8; 3];
        violates(|| pack_b(&[1; 8], 2, 4, &mut small));
        assert_eq!(small, [0; 3]);
    }
}
