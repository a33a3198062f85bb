//! Normalisations: layer norm and softmax.

/// `Σ f(x[i])` in a fixed order that vectorises: over the full chunks of sixteen, sixteen lane
/// sums, lane `l` adding `f(x[i])` for `i ≡ l (mod 16)` in ascending `i` (from `+0`), folded in
/// halves (lane `l` plus lane `l + 8`, then `+ 4`, `+ 2`, `+ 1`); then the remaining
/// `len % 16` elements added one by one in ascending `i`. The same on every target.
#[inline]
pub fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let (chunks, tail) = x.as_chunks::<16>();
    // The tail is a serial sum, not more lanes: folded into the lanes, LLVM vectorises it as a
    // masked store that the reduction's loads must wait for.
    let mut s = tree16(chunk_sums(chunks, &f), |a, b| a + b);
    for &v in tail {
        s += f(v);
    }
    s
}

/// Lane-wise sums of `f` over `chunks`. Not inlined: inlined next to the reduction, LLVM
/// regroups the lanes into narrow vectors.
#[inline(never)]
fn chunk_sums(chunks: &[[f32; 16]], f: impl Fn(f32) -> f32) -> [f32; 16] {
    let mut lanes = [0.0f32; 16];
    for c in chunks {
        for j in 0..16 {
            lanes[j] += f(c[j]);
        }
    }
    lanes
}

/// ONNX `LayerNormalization` over the last `cols` elements of each of `rows` rows.
///
/// Per row, in this order: `mean = Σx / cols`, then the biased variance
/// `var = Σ(x − mean)² / cols` (two passes, each sum in the fixed order of [`lane_sum`]),
/// `inv_std = 1 / sqrt(var + epsilon)`, and `out = (x − mean) · inv_std · scale + bias` (as
/// onnxruntime: multiply by the reciprocal).
/// `scale` and `bias` have `cols` elements (`None`: 1 and 0). `x` and `out` are `[rows, cols]`.
///
/// Contract: `x.len() == out.len() == rows·cols`, `scale.len() == bias.len() == cols`.
pub fn layer_norm(
    x: &[f32],
    scale: Option<&[f32]>,
    bias: Option<&[f32]>,
    out: &mut [f32],
    rows: usize,
    cols: usize,
    epsilon: f32,
) {
    layer_norm_stats(x, scale, bias, out, None, None, rows, cols, epsilon);
}

/// [`layer_norm`] that also writes each row's `mean` and `inv_std` (ONNX `LayerNormalization`'s
/// optional `Mean` and `InvStdDev` outputs), `rows` elements each, when given.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_stats(
    x: &[f32],
    scale: Option<&[f32]>,
    bias: Option<&[f32]>,
    out: &mut [f32],
    mean: Option<&mut [f32]>,
    inv_std: Option<&mut [f32]>,
    rows: usize,
    cols: usize,
    epsilon: f32,
) {
    let n = rows.saturating_mul(cols);
    contract!(
        x.len() == n
            && out.len() == n
            && scale.is_none_or(|s| s.len() == cols)
            && bias.is_none_or(|b| b.len() == cols)
            && mean.as_ref().is_none_or(|m| m.len() == rows)
            && inv_std.as_ref().is_none_or(|s| s.len() == rows)
    );
    if cols == 0 {
        return;
    }
    #[cfg(all(target_arch = "x86_64", target_feature = "avx512f"))]
    if cols.is_multiple_of(16) {
        wide::layer_norm_rows(x, scale, bias, out, [mean, inv_std], rows, cols, epsilon);
        return;
    }
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "avx2",
        not(target_feature = "avx512f")
    ))]
    if cols.is_multiple_of(16) {
        avx2::layer_norm_rows(x, scale, bias, out, [mean, inv_std], rows, cols, epsilon);
        return;
    }
    layer_norm_generic(x, scale, bias, out, [mean, inv_std], rows, cols, epsilon);
}

/// The body of [`layer_norm_stats`] on every build (`cols > 0`).
#[allow(clippy::too_many_arguments)]
fn layer_norm_generic(
    x: &[f32],
    scale: Option<&[f32]>,
    bias: Option<&[f32]>,
    out: &mut [f32],
    [mut mean, mut inv_std]: [Option<&mut [f32]>; 2],
    rows: usize,
    cols: usize,
    epsilon: f32,
) {
    let n_cols = cols as f32;
    // Four rows at a time, each step for all of them before the next: a row's statistics are
    // one long dependency chain (sum, fold, mean, squared deviations, fold, sqrt, divide), and
    // the rows' chains overlap. Every value is computed as the per-row formula above.
    const ROWS: usize = 4;
    let mut r0 = 0;
    let group = ROWS.saturating_mul(cols);
    for (xg, og) in x
        .chunks(group)
        .zip(out.chunks_mut(group))
        .take(rows.div_ceil(ROWS))
    {
        let nr = xg.len() / cols;
        let mut xs: [&[f32]; ROWS] = [&[]; ROWS];
        for (xr, row) in xs.iter_mut().zip(xg.chunks_exact(cols)) {
            *xr = row;
        }
        let mut mu = [0.0f32; ROWS];
        for (m, xr) in mu.iter_mut().zip(&xs).take(nr) {
            *m = lane_sum(xr, |v| v) / n_cols;
        }
        let mut is = [0.0f32; ROWS];
        for ((i, xr), &m) in is.iter_mut().zip(&xs).zip(&mu).take(nr) {
            let var = lane_sum(xr, |v| (v - m) * (v - m)) / n_cols;
            *i = 1.0 / crate::math::sqrtf(var + epsilon);
        }
        let stats = xs.iter().zip(mu.iter().zip(&is));
        for (r, (or, (xr, (&m, &i)))) in og.chunks_exact_mut(cols).zip(stats).enumerate() {
            for (o, &v) in or.iter_mut().zip(*xr) {
                *o = (v - m) * i;
            }
            if let Some(s) = scale {
                for (o, &g) in or.iter_mut().zip(s) {
                    *o *= g;
                }
            }
            if let Some(b) = bias {
                for (o, &bv) in or.iter_mut().zip(b) {
                    *o += bv;
                }
            }
            if let Some(mo) = mean.as_deref_mut().and_then(|mo| mo.get_mut(r0 + r)) {
                *mo = m;
            }
            if let Some(so) = inv_std.as_deref_mut().and_then(|so| so.get_mut(r0 + r)) {
                *so = i;
            }
        }
        r0 += nr;
    }
}

/// ONNX `Softmax` over the middle axis of an `[outer, axis, inner]` view:
/// `out = exp(x − max) / Σ exp(x − max)`, max and sum taken along `axis` (sum ascending),
/// `exp` by [`crate::math::exp_nonpos`] (≤ 2 ulp from `libm::expf`; an `exp(x − max)` below
/// `1.2e-38` is flushed to 0).
///
/// NaN and infinities behave as in onnxruntime: a slice containing NaN, or one whose elements are
/// all −inf, becomes all NaN (use [`crate::attention()`] for masked rows that should give 0).
///
/// Contract: `x.len() == out.len() == outer·axis·inner`.
pub fn softmax(x: &[f32], out: &mut [f32], outer: usize, axis: usize, inner: usize) {
    let n = outer.saturating_mul(axis).saturating_mul(inner);
    contract!(x.len() == n && out.len() == n);
    for (o, &v) in out.iter_mut().zip(x).take(n) {
        *o = v;
    }
    softmax_body(out, outer, axis, inner);
}

/// [`softmax`] in place. Contract: `x.len() == outer·axis·inner`.
pub fn softmax_inplace(x: &mut [f32], outer: usize, axis: usize, inner: usize) {
    contract!(x.len() == outer.saturating_mul(axis).saturating_mul(inner));
    softmax_body(x, outer, axis, inner);
}

/// One step of the softmax max: `v` replaces `m` when larger or NaN (so the max of a row with a
/// NaN is its last NaN).
#[inline(always)]
fn max_step(m: f32, v: f32) -> f32 {
    if v > m || v.is_nan() { v } else { m }
}

/// `x.iter().fold(−inf, max_step)`, vectorised: sixteen lane maxima and NaN flags over the
/// full chunks, a scalar step for the tail, the scalar fold only for a row that holds a NaN.
/// Without NaN the two agree except possibly for the sign of a zero maximum, which no use of it
/// can tell apart (`x − (±0)` and `exp` of it are equal).
#[inline]
pub(crate) fn row_max(x: &[f32]) -> f32 {
    let (chunks, tail) = x.as_chunks::<16>();
    let (lanes, nan_lanes) = chunk_max(chunks);
    let mut m = tree16(lanes, |a, b| if a > b { a } else { b });
    let mut nan = tree16(nan_lanes, |a, b| if a > b { a } else { b }) != 0.0;
    for &v in tail {
        nan |= v.is_nan();
        m = if m > v { m } else { v };
    }
    if nan {
        return x.iter().fold(f32::NEG_INFINITY, |m, &v| max_step(m, v));
    }
    m
}

/// Lane-wise maxima of `chunks` (−inf without any) and a flag per lane (1 where a NaN was
/// seen). Each step is written `a > b ? a : b`, the operand order of one `maxps`. Not inlined:
/// inlined next to the reduction, LLVM regroups the lanes into narrow vectors.
#[inline(never)]
fn chunk_max(chunks: &[[f32; 16]]) -> ([f32; 16], [f32; 16]) {
    let (mut m, mut nan) = ([f32::NEG_INFINITY; 16], [0.0f32; 16]);
    for c in chunks {
        for j in 0..16 {
            let v = c[j];
            nan[j] = if v.is_nan() { 1.0 } else { nan[j] };
            m[j] = if m[j] > v { m[j] } else { v };
        }
    }
    (m, nan)
}

/// `f` over 16 lanes pairwise (8, 4, 2, 1 apart): the fixed order in which [`lane_sum`],
/// [`row_max`], [`crate::qgemm::row_params`] and `argmax` reduce their lanes.
#[inline(always)]
pub(crate) fn tree16<T: Copy>(mut l: [T; 16], f: impl Fn(T, T) -> T) -> T {
    let mut w = 8;
    while w > 0 {
        for i in 0..w {
            l[i] = f(l[i], l[i + w]);
        }
        w /= 2;
    }
    l[0]
}

fn softmax_body(x: &mut [f32], outer: usize, axis: usize, inner: usize) {
    let Some(slab) = axis.checked_mul(inner) else {
        return;
    };
    if slab == 0 {
        return;
    }
    for block in x.chunks_exact_mut(slab).take(outer) {
        for c in 0..inner {
            if let Some(lane) = block.get_mut(c..) {
                softmax_lane(lane, inner);
            }
        }
    }
}

/// Softmax, in place, of the elements `x[0], x[stride], x[2·stride], …` (`stride > 0`).
#[inline]
fn softmax_lane(x: &mut [f32], stride: usize) {
    // A NaN makes the max NaN (and so every output), like numpy and onnxruntime.
    let max = if stride == 1 {
        row_max(x)
    } else {
        x.iter()
            .step_by(stride)
            .fold(f32::NEG_INFINITY, |m, &v| max_step(m, v))
    };
    if stride == 1 {
        // Contiguous (softmax over the last axis): vectorised exp and division.
        let sum = crate::math::exp_sub_sum(x, max);
        for v in x.iter_mut() {
            *v /= sum;
        }
        return;
    }
    let mut sum = 0.0f32;
    for v in x.iter_mut().step_by(stride) {
        *v = crate::math::exp_nonpos(*v - max);
        sum += *v;
    }
    for v in x.iter_mut().step_by(stride) {
        *v /= sum;
    }
}

/// [`layer_norm_stats`] for rows of whole chunks of sixteen, and the lane tree of
/// [`tree16`], in 512-bit registers (LLVM runs the generic bodies in 256-bit halves on cores it
/// tunes for 256-bit vectors): each step the operation of the generic body, lane for lane, in
/// its order.
#[cfg(all(target_arch = "x86_64", target_feature = "avx512f"))]
pub(crate) mod wide {
    use core::arch::x86_64::*;

    /// [`super::tree16`] of the lanes of `l`: `f(l[i], l[i + w])` for `w` = 8, 4, 2, 1.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn tree16(mut l: __m512, f: impl Fn(__m512, __m512) -> __m512) -> f32 {
        l = f(l, _mm512_shuffle_f32x4::<0b00_00_11_10>(l, l));
        l = f(l, _mm512_shuffle_f32x4::<0b00_00_00_01>(l, l));
        l = f(l, _mm512_permute_ps::<0b00_00_11_10>(l));
        l = f(l, _mm512_permute_ps::<0b00_00_00_01>(l));
        _mm512_cvtss_f32(l)
    }

    /// [`tree16`] of sixteen registers at once: lane `r` of the result is `tree16(v[r], f)`,
    /// the same pairs in the same order (`v` transposed, then `f(t[i], t[i + w])` for `w` = 8,
    /// 4, 2, 1 across the registers).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn tree16_rows(v: [__m512; 16], f: impl Fn(__m512, __m512) -> __m512) -> __m512 {
        super::tree16(crate::gemm::wide::transpose16_avx512(v), f)
    }

    /// The rows of [`super::layer_norm_stats`] when `cols` is a multiple of 16 (checked
    /// contract as there; a row past the end of `x` or `out` is not normalised).
    ///
    /// Sixteen rows at a time, one per lane ([`stats16`]; a last group of fewer than
    /// [`WIDE_MIN`] rows takes [`stats`]), each group's statistics kept in two registers and
    /// handed to [`normalise`] lane by lane, whose loops the scale and bias choices are hoisted
    /// out of. Against statistics stored to and reloaded from arrays, per-row option checks
    /// and a last group of five rows in the four-row path, on a Zen 5 core: encoder −1.3 %,
    /// flow sampler −1.0 % (`scripts/ab-runtime.sh eef5b9a 488dcf5 200`).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn layer_norm_rows(
        x: &[f32],
        scale: Option<&[f32]>,
        bias: Option<&[f32]>,
        out: &mut [f32],
        [mut mean, mut inv_std]: [Option<&mut [f32]>; 2],
        rows: usize,
        cols: usize,
        epsilon: f32,
    ) {
        let scale = scale.filter(|s| s.len() >= cols);
        let bias = bias.filter(|b| b.len() >= cols);
        let rows = rows.min(x.len() / cols).min(out.len() / cols);
        let (x, out) = (&x[..rows * cols], &mut out[..rows * cols]);
        for (g, (xg, og)) in x
            .chunks(WIDE * cols)
            .zip(out.chunks_mut(WIDE * cols))
            .enumerate()
        {
            let nr = xg.len() / cols;
            let mut xs: [&[[f32; 16]]; WIDE] = [&[]; WIDE];
            for (xr, row) in xs.iter_mut().zip(xg.chunks_exact(cols)) {
                *xr = row.as_chunks::<16>().0;
            }
            // SAFETY (here and below): this module is compiled only when the build enables
            // AVX-512F.
            let (mu, is) = if nr >= WIDE_MIN {
                unsafe { stats16(&xs, cols as f32, epsilon) }
            } else {
                unsafe { stats(&xs, nr, cols as f32, epsilon) }
            };
            // `og` holds `nr` rows of `cols`; `scale` and `bias` at least `cols` (above).
            unsafe {
                match (scale, bias) {
                    (Some(s), Some(b)) => normalise::<true, true>(&xs[..nr], mu, is, s, b, og),
                    (Some(s), None) => normalise::<true, false>(&xs[..nr], mu, is, s, &[], og),
                    (None, Some(b)) => normalise::<false, true>(&xs[..nr], mu, is, &[], b, og),
                    (None, None) => normalise::<false, false>(&xs[..nr], mu, is, &[], &[], og),
                }
            }
            let at = g * WIDE;
            for (stat, v) in [(mean.as_deref_mut(), mu), (inv_std.as_deref_mut(), is)] {
                if let Some(dst) = stat.and_then(|s| s.get_mut(at..)) {
                    let mut lanes = [0.0f32; WIDE];
                    // SAFETY: sixteen floats.
                    unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), v) };
                    for (d, l) in dst.iter_mut().zip(&lanes[..nr]) {
                        *d = *l;
                    }
                }
            }
        }
    }

    /// Rows per group of [`layer_norm_rows`]: one per lane.
    const WIDE: usize = 16;

    /// The fewest rows a group runs in lanes ([`stats16`]); fewer take [`stats`], whose cost is
    /// in proportion to its rows where the lanes' transposes are a fixed cost.
    const WIDE_MIN: usize = 5;

    /// Mean and `1 / sqrt(var + epsilon)` of up to sixteen rows, lane `r` for row `r` (rows
    /// past the group are empty): each row's lane sums as [`stats`] takes them,
    /// [`tree16_rows`] in place of sixteen [`tree16`]s (the same pairs), and the divisions and
    /// square roots of all sixteen rows in one instruction each (IEEE-exact, as the scalar
    /// ones).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn stats16(xs: &[&[[f32; 16]]; WIDE], n: f32, epsilon: f32) -> (__m512, __m512) {
        // SAFETY (loads): each reads one chunk of sixteen floats.
        let load = |c: &[f32; 16]| unsafe { _mm512_loadu_ps(c.as_ptr()) };
        let add = |a, b| _mm512_add_ps(a, b);
        let nv = _mm512_set1_ps(n);
        let lanes: [__m512; WIDE] = core::array::from_fn(|r| {
            xs[r]
                .iter()
                .fold(_mm512_setzero_ps(), |l, c| add(l, load(c)))
        });
        let mv = _mm512_div_ps(tree16_rows(lanes, add), nv);
        let lanes: [__m512; WIDE] = core::array::from_fn(|r| {
            let m = lane(mv, r);
            xs[r].iter().fold(_mm512_setzero_ps(), |l, c| {
                let d = _mm512_sub_ps(load(c), m);
                add(l, _mm512_mul_ps(d, d))
            })
        });
        let var = _mm512_div_ps(tree16_rows(lanes, add), nv);
        let sd = _mm512_sqrt_ps(_mm512_add_ps(var, _mm512_set1_ps(epsilon)));
        (mv, _mm512_div_ps(_mm512_set1_ps(1.0), sd))
    }

    /// Lane `r` of `v` in every lane.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn lane(v: __m512, r: usize) -> __m512 {
        _mm512_permutexvar_ps(_mm512_set1_epi32(r as i32), v)
    }

    /// [`stats16`] of the first `nr` rows one at a time (each step for every row before the
    /// next, so the rows' chains overlap), lane `r` for row `r`, the rest zeros.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn stats(xs: &[&[[f32; 16]]; WIDE], nr: usize, n: f32, epsilon: f32) -> (__m512, __m512) {
        // SAFETY (loads): each reads one chunk of sixteen floats.
        let load = |c: &[f32; 16]| unsafe { _mm512_loadu_ps(c.as_ptr()) };
        let add = |a, b| _mm512_add_ps(a, b);
        let mut mu = [0.0f32; WIDE];
        for (m, xr) in mu.iter_mut().zip(xs).take(nr) {
            let lanes = xr.iter().fold(_mm512_setzero_ps(), |l, c| add(l, load(c)));
            *m = tree16(lanes, add) / n;
        }
        let mut is = [0.0f32; WIDE];
        for ((i, xr), &m) in is.iter_mut().zip(xs).zip(&mu).take(nr) {
            let mv = _mm512_set1_ps(m);
            let lanes = xr.iter().fold(_mm512_setzero_ps(), |l, c| {
                let d = _mm512_sub_ps(load(c), mv);
                add(l, _mm512_mul_ps(d, d))
            });
            let var = tree16(lanes, add) / n;
            *i = 1.0 / crate::math::sqrtf(var + epsilon);
        }
        // SAFETY: sixteen floats each.
        unsafe { (_mm512_loadu_ps(mu.as_ptr()), _mm512_loadu_ps(is.as_ptr())) }
    }

    /// `out = (x − mean) · inv_std (· scale) (+ bias)` for the rows `xs` (row `r`'s statistics
    /// in lane `r` of `mu` and `is`). `S` and `B`: whether `scale` and `bias` apply.
    ///
    /// # Safety
    ///
    /// `out` holds `xs.len()` rows of `16 · xs[r].len()` floats, `scale` (with `S`) and `bias`
    /// (with `B`) at least a row's.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn normalise<const S: bool, const B: bool>(
        xs: &[&[[f32; 16]]],
        mu: __m512,
        is: __m512,
        scale: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        let o = out.as_mut_ptr();
        let mut at = 0;
        for (r, xr) in xs.iter().enumerate() {
            let (mv, iv) = (lane(mu, r), lane(is, r));
            for (c, xc) in xr.iter().enumerate() {
                // SAFETY: `xc` is sixteen floats; `at + 16 ≤ out.len()`, and `scale` and
                // `bias` hold column chunk `c` (the contract above).
                unsafe {
                    let mut y = _mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(xc.as_ptr()), mv), iv);
                    if S {
                        y = _mm512_mul_ps(y, _mm512_loadu_ps(scale.as_ptr().add(16 * c)));
                    }
                    if B {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(bias.as_ptr().add(16 * c)));
                    }
                    _mm512_storeu_ps(o.add(at), y);
                }
                at += 16;
            }
        }
    }
}

/// [`layer_norm_stats`] in 256-bit registers (AVX2 builds without AVX-512, where LLVM's code
/// for the generic body runs one row's statistics at a time): each row's sixteen lane sums as
/// two registers (lanes 0–7 and 8–15), folded in [`tree16`]'s pairs (the two registers, then
/// the 128-bit halves, then within them), every other step as the generic body's.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    not(target_feature = "avx512f")
))]
mod avx2 {
    use core::arch::x86_64::*;

    /// Rows of [`stats8`], one per lane.
    const WIDE: usize = 8;

    /// The rows of [`super::layer_norm_stats`] when `cols` is a multiple of 16 (checked
    /// contract as there; a row past the end of `x` or `out` is not normalised).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn layer_norm_rows(
        x: &[f32],
        scale: Option<&[f32]>,
        bias: Option<&[f32]>,
        out: &mut [f32],
        [mut mean, mut inv_std]: [Option<&mut [f32]>; 2],
        rows: usize,
        cols: usize,
        epsilon: f32,
    ) {
        let scale = scale.filter(|s| s.len() >= cols);
        let bias = bias.filter(|b| b.len() >= cols);
        let rows = rows.min(x.len() / cols).min(out.len() / cols);
        let mut at = 0;
        let (x, out) = (&x[..rows * cols], &mut out[..rows * cols]);
        // Eight rows at a time, one per lane ([`stats8`]), then the rest side by side.
        let wide_rows = rows / WIDE * WIDE;
        let (xw, xn) = x.split_at(wide_rows * cols);
        let (ow, on) = out.split_at_mut(wide_rows * cols);
        let groups = xw
            .chunks_exact(WIDE * cols)
            .zip(ow.chunks_exact_mut(WIDE * cols))
            .map(|(xg, og)| (xg, og, true))
            .chain(
                xn.chunks(WIDE * cols)
                    .zip(on.chunks_mut(WIDE * cols))
                    .map(|(xg, og)| (xg, og, false)),
            );
        for (xg, og, wide) in groups {
            let mut xs: [&[[f32; 16]]; WIDE] = [&[]; WIDE];
            for (xr, row) in xs.iter_mut().zip(xg.chunks_exact(cols)) {
                *xr = row.as_chunks::<16>().0;
            }
            let nr = xg.len() / cols;
            // SAFETY: this module is compiled only when the build enables AVX2.
            let (mu, is) = unsafe {
                if wide {
                    stats8(&xs, cols as f32, epsilon)
                } else {
                    stats(&xs, nr, cols as f32, epsilon)
                }
            };
            for (r, or) in og.chunks_exact_mut(cols).enumerate() {
                // SAFETY: as above; `or` has `cols` elements, `scale` and `bias` at least as
                // many (filtered above).
                unsafe { normalise(xs[r], mu[r], is[r], scale, bias, or) };
                if let Some(mo) = mean.as_deref_mut().and_then(|mo| mo.get_mut(at)) {
                    *mo = mu[r];
                }
                if let Some(so) = inv_std.as_deref_mut().and_then(|so| so.get_mut(at)) {
                    *so = is[r];
                }
                at += 1;
            }
        }
    }

    /// [`super::tree16`] with `+` of the sixteen lanes `lo` (0–7) and `hi` (8–15).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn sum16(lo: __m256, hi: __m256) -> f32 {
        let l8 = _mm256_add_ps(lo, hi);
        let l4 = _mm_add_ps(_mm256_castps256_ps128(l8), _mm256_extractf128_ps::<1>(l8));
        let l2 = _mm_add_ps(l4, _mm_movehl_ps(l4, l4));
        let l1 = _mm_add_ss(l2, _mm_shuffle_ps::<0b01>(l2, l2));
        _mm_cvtss_f32(l1)
    }

    /// The lane sums of `f` over a row's chunks: `(lanes 0–7, lanes 8–15)`, each lane in
    /// ascending chunk order from +0.
    #[inline(always)]
    fn lanes(xr: &[[f32; 16]], f: impl Fn(__m256) -> __m256) -> (__m256, __m256) {
        // SAFETY: the build enables AVX2 (module cfg); each load reads eight floats of a
        // sixteen-float chunk.
        unsafe {
            xr.iter()
                .fold((_mm256_setzero_ps(), _mm256_setzero_ps()), |(lo, hi), c| {
                    (
                        _mm256_add_ps(lo, f(_mm256_loadu_ps(c.as_ptr()))),
                        _mm256_add_ps(hi, f(_mm256_loadu_ps(c.as_ptr().add(8)))),
                    )
                })
        }
    }

    /// [`stats`] of eight rows, one per lane: each row's lane sums as there, folded by the
    /// pairs of [`sum16`] across the rows at once (the two registers added, the eight rows'
    /// results transposed, then lanes `l` and `l + 4`, `+ 2`, `+ 1`), and the divisions and
    /// square roots of all eight rows in one instruction each (IEEE-exact, as the scalar
    /// ones).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn stats8(xs: &[&[[f32; 16]]; WIDE], n: f32, epsilon: f32) -> ([f32; WIDE], [f32; WIDE]) {
        let fold = |l: [__m256; WIDE]| {
            // SAFETY: the build enables AVX2 (module cfg).
            let t = unsafe { crate::gemm::avx2::transpose8(l) };
            let w4: [__m256; 4] = core::array::from_fn(|i| _mm256_add_ps(t[i], t[i + 4]));
            let w2 = [_mm256_add_ps(w4[0], w4[2]), _mm256_add_ps(w4[1], w4[3])];
            _mm256_add_ps(w2[0], w2[1])
        };
        let nv = _mm256_set1_ps(n);
        let sums: [__m256; WIDE] = core::array::from_fn(|r| {
            let (lo, hi) = lanes(xs[r], |v| v);
            _mm256_add_ps(lo, hi)
        });
        let mv = _mm256_div_ps(fold(sums), nv);
        let mut mu = [0.0f32; WIDE];
        // SAFETY: eight floats.
        unsafe { _mm256_storeu_ps(mu.as_mut_ptr(), mv) };
        let sq: [__m256; WIDE] = core::array::from_fn(|r| {
            let m = _mm256_set1_ps(mu[r]);
            let (lo, hi) = lanes(xs[r], |v| {
                let d = _mm256_sub_ps(v, m);
                _mm256_mul_ps(d, d)
            });
            _mm256_add_ps(lo, hi)
        });
        let var = _mm256_div_ps(fold(sq), nv);
        let sd = _mm256_sqrt_ps(_mm256_add_ps(var, _mm256_set1_ps(epsilon)));
        let mut is = [0.0f32; WIDE];
        // SAFETY: eight floats.
        unsafe { _mm256_storeu_ps(is.as_mut_ptr(), _mm256_div_ps(_mm256_set1_ps(1.0), sd)) };
        (mu, is)
    }

    /// Mean and `1 / sqrt(var + epsilon)` of the first `nr` rows, each step for every row
    /// before the next.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn stats<const R: usize>(
        xs: &[&[[f32; 16]]; R],
        nr: usize,
        n: f32,
        epsilon: f32,
    ) -> ([f32; R], [f32; R]) {
        let mut mu = [0.0f32; R];
        for (m, xr) in mu.iter_mut().zip(xs).take(nr) {
            let (lo, hi) = lanes(xr, |v| v);
            *m = sum16(lo, hi) / n;
        }
        let mut is = [0.0f32; R];
        for ((i, xr), &m) in is.iter_mut().zip(xs).zip(&mu).take(nr) {
            let mv = _mm256_set1_ps(m);
            let (lo, hi) = lanes(xr, |v| {
                let d = _mm256_sub_ps(v, mv);
                _mm256_mul_ps(d, d)
            });
            let var = sum16(lo, hi) / n;
            *i = 1.0 / crate::math::sqrtf(var + epsilon);
        }
        (mu, is)
    }

    /// `out = (x − mean) · inv_std (· scale) (+ bias)`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn normalise(
        xr: &[[f32; 16]],
        m: f32,
        i: f32,
        scale: Option<&[f32]>,
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let (mv, iv) = (_mm256_set1_ps(m), _mm256_set1_ps(i));
        // A loop per form, over plain chunk indices: a `flat_map` over the chunks' halves
        // kept its state on the stack, a store and a reload on every step's critical path.
        let n = xr.len().min(out.len() / 16);
        let (xp, op) = (xr.as_ptr().cast::<f32>(), out.as_mut_ptr());
        // SAFETY (every closure call): `h < 2n`, so the eight floats at `8h` lie inside the
        // row (`n` chunks of sixteen) and `out`; `scale` and `bias` are at least as long as
        // the row (checked by the caller).
        let y = |h: usize| unsafe {
            _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(xp.add(8 * h)), mv), iv)
        };
        let ld = |v: &[f32], h: usize| unsafe { _mm256_loadu_ps(v.as_ptr().add(8 * h)) };
        let st = |h: usize, v: __m256| unsafe { _mm256_storeu_ps(op.add(8 * h), v) };
        match (scale, bias) {
            (Some(s), Some(b)) => {
                for h in 0..2 * n {
                    st(h, _mm256_add_ps(_mm256_mul_ps(y(h), ld(s, h)), ld(b, h)));
                }
            }
            (Some(s), None) => {
                for h in 0..2 * n {
                    st(h, _mm256_mul_ps(y(h), ld(s, h)));
                }
            }
            (None, Some(b)) => {
                for h in 0..2 * n {
                    st(h, _mm256_add_ps(y(h), ld(b, h)));
                }
            }
            (None, None) => {
                for h in 0..2 * n {
                    st(h, y(h));
                }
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

    fn naive_ln(x: &[f32], g: &[f32], b: &[f32], cols: usize, eps: f32) -> Vec<f32> {
        let mut out = Vec::new();
        for row in x.chunks(cols) {
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
            for (j, &v) in row.iter().enumerate() {
                out.push(
                    (((v as f64 - mean) / (var + eps as f64).sqrt()) * g[j] as f64 + b[j] as f64)
                        as f32,
                );
            }
        }
        out
    }

    /// The lane-wise maximum equals the scalar fold at every length, with NaN and infinities in
    /// the full lanes or the tail.
    #[test]
    fn row_max_equals_the_scalar_fold() {
        let mut rng = Rng::new(23);
        for n in [0, 1, 15, 16, 17, 37, 64, 70] {
            for case in 0..4 {
                let mut x: Vec<f32> = rng.vec(n).iter().map(|v| v * 8.0 - 4.0).collect();
                if n > 0 {
                    match case {
                        1 => x[n / 2] = f32::NAN,
                        2 => x[n - 1] = f32::NAN,
                        3 => {
                            x[0] = f32::NEG_INFINITY;
                            x[n - 1] = f32::INFINITY;
                        }
                        _ => {}
                    }
                }
                let want = x.iter().fold(f32::NEG_INFINITY, |m, &v| max_step(m, v));
                let got = row_max(&x);
                assert!(
                    got == want || (got.is_nan() && want.is_nan()),
                    "n = {n}, case {case}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn lane_sum_follows_its_documented_order() {
        let mut rng = Rng::new(22);
        for n in [0, 1, 2, 15, 16, 17, 37, 64, 100, 256, 1000] {
            let x: Vec<f32> = rng.vec(n).iter().map(|v| v * 1e3).collect();
            let full = n / 16 * 16;
            let mut lanes = [0.0f32; 16];
            for (i, &v) in x[..full].iter().enumerate() {
                lanes[i % 16] += v * 2.0;
            }
            for w in [8, 4, 2, 1] {
                for l in 0..w {
                    lanes[l] += lanes[l + w];
                }
            }
            for &v in &x[full..] {
                lanes[0] += v * 2.0;
            }
            let got = lane_sum(&x, |v| v * 2.0);
            assert_eq!(got.to_bits(), lanes[0].to_bits(), "n = {n}");
            let exact: f64 = x.iter().map(|&v| 2.0 * v as f64).sum();
            assert!(
                (got as f64 - exact).abs() <= 1e-3 * (1.0 + exact.abs()),
                "{got} vs {exact}"
            );
        }
    }

    #[test]
    fn layer_norm_matches_onnxruntime_value() {
        // onnxruntime 1.32: x = [1, 2, 4], eps = 1e-5.
        let mut out = [0.0; 3];
        let mut mean = [0.0];
        let mut is = [0.0];
        ok(|| {
            layer_norm_stats(
                &[1.0, 2.0, 4.0],
                None,
                None,
                &mut out,
                Some(&mut mean),
                Some(&mut is),
                1,
                3,
                1e-5,
            )
        });
        assert_close(&out, &[-1.069_041_4, -0.267_260_28, 1.336_301_8], 1e-6);
        assert_close(&mean, &[2.333_333_3], 1e-7);
        assert_close(&is, &[0.801_781_06], 1e-7);
    }

    /// Rows normalised four at a time give the bits of each row normalised alone, statistics
    /// included.
    #[test]
    fn layer_norm_groups_of_rows_equal_single_rows() {
        let mut rng = Rng::new(21);
        let (rows, cols) = (37, 64);
        let x: Vec<f32> = rng.vec(rows * cols).iter().map(|v| v * 3.0 + 1.0).collect();
        let (g, b) = (rng.vec(cols), rng.vec(cols));
        let mut out = vec![0.0; x.len()];
        let (mut mean, mut inv) = (vec![0.0; rows], vec![0.0; rows]);
        ok(|| {
            let (m, i) = (Some(&mut mean[..]), Some(&mut inv[..]));
            layer_norm_stats(&x, Some(&g), Some(&b), &mut out, m, i, rows, cols, 1e-5)
        });
        for r in 0..rows {
            let mut one = vec![0.0; cols];
            let (mut m1, mut i1) = ([0.0f32], [0.0f32]);
            let xr = &x[r * cols..(r + 1) * cols];
            layer_norm_stats(
                xr,
                Some(&g),
                Some(&b),
                &mut one,
                Some(&mut m1),
                Some(&mut i1),
                1,
                cols,
                1e-5,
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&out[r * cols..(r + 1) * cols]), bits(&one), "row {r}");
            assert_eq!(
                (mean[r].to_bits(), inv[r].to_bits()),
                (m1[0].to_bits(), i1[0].to_bits())
            );
        }
    }

    /// The build's layer norm (512-bit on AVX-512 builds when `cols` is a multiple of 16)
    /// equals the generic body bit for bit.
    #[test]
    fn layer_norm_as_built_equals_the_generic_body() {
        let mut rng = Rng::new(24);
        for &(rows, cols) in &[
            (1, 16),
            (3, 64),
            (4, 64),
            (16, 32),
            (37, 64),
            (7, 64),
            (33, 256),
            (2, 48),
        ] {
            let x: Vec<f32> = rng.vec(rows * cols).iter().map(|v| v * 5.0 - 1.0).collect();
            let (g, b) = (rng.vec(cols), rng.vec(cols));
            for (sc, bi) in [
                (Some(&g[..]), Some(&b[..])),
                (None, None),
                (Some(&g[..]), None),
                (None, Some(&b[..])),
            ] {
                let mut got = vec![0.0; x.len()];
                let (mut m, mut i) = (vec![0.0; rows], vec![0.0; rows]);
                let stats = (Some(&mut m[..]), Some(&mut i[..]));
                layer_norm_stats(&x, sc, bi, &mut got, stats.0, stats.1, rows, cols, 1e-5);
                let mut want = vec![0.0; x.len()];
                let (mut mw, mut iw) = (vec![0.0; rows], vec![0.0; rows]);
                let st = [Some(&mut mw[..]), Some(&mut iw[..])];
                layer_norm_generic(&x, sc, bi, &mut want, st, rows, cols, 1e-5);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{rows}x{cols}");
                assert_eq!(
                    (bits(&m), bits(&i)),
                    (bits(&mw), bits(&iw)),
                    "{rows}x{cols}"
                );
            }
        }
    }

    #[test]
    fn layer_norm_matches_naive() {
        let mut rng = Rng::new(20);
        for &(rows, cols) in &[(1, 1), (3, 7), (37, 64), (2, 256)] {
            let x: Vec<f32> = rng.vec(rows * cols).iter().map(|v| v * 3.0 + 1.0).collect();
            let g = rng.vec(cols);
            let b = rng.vec(cols);
            let mut out = vec![0.0; x.len()];
            ok(|| layer_norm(&x, Some(&g), Some(&b), &mut out, rows, cols, 1e-5));
            assert_close(&out, &naive_ln(&x, &g, &b, cols, 1e-5), 2e-5);
            let ones = vec![1.0; cols];
            let zeros = vec![0.0; cols];
            ok(|| layer_norm(&x, None, None, &mut out, rows, cols, 1e-5));
            assert_close(&out, &naive_ln(&x, &ones, &zeros, cols, 1e-5), 2e-5);
        }
        // A constant row normalises to 0 (no 0/0).
        let mut out = [9.0; 4];
        layer_norm(&[3.0; 4], None, Some(&[1.0; 4]), &mut out, 1, 4, 1e-5);
        assert_eq!(out, [1.0; 4]);
    }

    fn naive_softmax(x: &[f32], outer: usize, axis: usize, inner: usize) -> Vec<f32> {
        let mut out = vec![0.0; x.len()];
        for o in 0..outer {
            for i in 0..inner {
                let at = |a: usize| o * axis * inner + a * inner + i;
                let max = (0..axis)
                    .map(|a| x[at(a)])
                    .fold(f32::NEG_INFINITY, f32::max);
                let sum: f64 = (0..axis).map(|a| ((x[at(a)] - max) as f64).exp()).sum();
                for a in 0..axis {
                    out[at(a)] = (((x[at(a)] - max) as f64).exp() / sum) as f32;
                }
            }
        }
        out
    }

    #[test]
    fn softmax_matches_naive_any_axis() {
        let mut rng = Rng::new(21);
        for &(outer, axis, inner) in &[(1, 1, 1), (2, 5, 1), (3, 4, 6), (1, 37, 1), (4, 1, 3)] {
            let x: Vec<f32> = rng
                .vec(outer * axis * inner)
                .iter()
                .map(|v| v * 10.0)
                .collect();
            let want = naive_softmax(&x, outer, axis, inner);
            let mut out = vec![0.0; x.len()];
            ok(|| softmax(&x, &mut out, outer, axis, inner));
            assert_close(&out, &want, 1e-6);
            let mut y = x.clone();
            ok(|| softmax_inplace(&mut y, outer, axis, inner));
            assert_eq!(y, out);
        }
        // Large values do not overflow; sums are 1.
        let mut out = [0.0; 3];
        softmax(&[1000.0, 1000.0, -1000.0], &mut out, 1, 3, 1);
        assert_eq!(out, [0.5, 0.5, 0.0]);
    }

    #[test]
    fn softmax_nan_and_all_neg_inf_like_onnxruntime() {
        let mut out = [0.0; 4];
        softmax(
            &[f32::NEG_INFINITY, f32::NEG_INFINITY, 1.0, f32::NAN],
            &mut out,
            2,
            2,
            1,
        );
        assert!(out.iter().all(|v| v.is_nan()));
        softmax(&[f32::NEG_INFINITY, 0.0, f32::NAN, 0.0], &mut out, 1, 4, 1);
        assert!(out.iter().all(|v| v.is_nan()));
        softmax(&[f32::NEG_INFINITY, 0.0], &mut out[..2], 1, 2, 1);
        assert_eq!(&out[..2], &[0.0, 1.0]);
    }

    #[test]
    fn short_slices_do_not_panic() {
        let x = [1.0; 12];
        let mut out = [0.0; 12];
        violates(|| layer_norm(&x[..5], None, None, &mut out, 3, 4, 1e-5));
        violates(|| layer_norm(&x, Some(&x[..2]), Some(&x[..1]), &mut out, 3, 4, 1e-5));
        violates(|| layer_norm(&x, None, None, &mut out[..3], 3, 4, 1e-5));
        violates(|| layer_norm(&x, None, None, &mut out, usize::MAX, usize::MAX, 1e-5));
        violates(|| {
            layer_norm_stats(
                &x,
                None,
                None,
                &mut out,
                Some(&mut [0.0; 1]),
                Some(&mut []),
                3,
                4,
                1e-5,
            )
        });
        violates(|| softmax(&x[..3], &mut out, 2, 3, 2));
        violates(|| softmax(&x, &mut out[..1], 2, 3, 2));
        violates(|| softmax_inplace(&mut out[..7], 2, 3, 2));
        violates(|| softmax_inplace(&mut out, usize::MAX, 3, usize::MAX));
    }
}
