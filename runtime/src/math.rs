//! Vectorisable float functions.
//!
//! `libm::expf` branches on the argument's range, so a loop of calls stays scalar. [`expf`]
//! evaluates the same formulas (FreeBSD `e_expf.c`, as ported by `libm` 0.2) with every branch
//! turned into a select, so a loop over a slice vectorises, and every result is bit-identical to
//! `libm::expf` (the tests sweep the whole `f32` range); the ONNX `Exp` op uses it.
//! [`exp_fast`] is ≤ 2 ulp with no division (about 1.8× the speed of [`expf`] on a slice), and
//! [`exp_nonpos`] (≤ 2 ulp for arguments ≤ 0, subnormal results flushed to zero, about half of
//! [`exp_fast`]'s instructions) the one inside [`sigmoid`] and [`tanh`] and of every softmax,
//! where the last bit is not the contract and the time is: the `Softmax` op, and
//! attention as [`exp_score`], which also flushes `e^x` below `e^−40` (there a probability is
//! too small to matter, and subnormal ones cost the attention half its time).

// The constants the exponentials (and erf) share, scalar and sixteen-lane forms alike.
const LOG2E: f32 = core::f32::consts::LOG2_E;
// ln 2 split so that `k·C1` is exact for |k| < 2^9 (Cephes).
const C1: f32 = 0.693_359_4;
const C2: f32 = -2.121_944_4e-4;
// 1.5·2^23: adding it rounds to an integer (round half to even) for |v| < 2^22.
const ROUND: f32 = 12_582_912.0;
/// Cephes' `P(r)` of `e^r = 1 + r + r²·P(r)`, highest degree first (Horner).
const EXP_P: [f32; 6] = [
    1.987_569_1e-4,
    1.398_2e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];
/// [`exp_nonpos`]'s lower bound: ln(2^-126) rounded up, so that `e^LO ≥ 2^-126` and every
/// result above it is normal.
const NONPOS_LO: f32 = -87.336_54;
/// [`exp_score`]'s lower bound: `e^−40 ≈ 4.2e-18`. A probability of an attention row
/// (`kv_len ≤ 2^16` keys) is then 0 or at least `6e-23`, and its products with values of
/// magnitude `≥ 2e-16` stay normal.
pub const SCORE_LO: f32 = -40.0;
/// [`erf`]'s odd numerator and even denominator in `x²`, highest degree first (Horner).
const ERF_P: [f32; 7] = [
    -2.726_142_3e-10,
    2.770_681_4e-8,
    -2.101_024e-6,
    -5.692_506_4e-5,
    -7.349_906_3e-4,
    -2.954_6e-3,
    -1.609_603_3e-2,
];
const ERF_Q: [f32; 5] = [
    -1.456_607_2e-5,
    -2.133_740_6e-4,
    -1.682_827e-3,
    -7.373_329e-3,
    -1.426_474e-2,
];

/// The correctly rounded square root (the bits of `libm::sqrtf`). On builds with AVX it is the
/// VEX-encoded `vsqrtss`: libm's x86 form is a legacy-SSE `sqrtss` in inline assembly, which
/// next to 256- and 512-bit code stalls on the registers' upper halves.
#[inline(always)]
pub fn sqrtf(x: f32) -> f32 {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    {
        use core::arch::x86_64::{_mm_cvtss_f32, _mm_set_ss, _mm_sqrt_ss};
        // SAFETY: the build enables AVX (cfg above), which includes SSE; no memory is touched.
        unsafe { _mm_cvtss_f32(_mm_sqrt_ss(_mm_set_ss(x))) }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx")))]
    {
        libm::sqrtf(x)
    }
}

/// `e^x`, bit-identical to `libm::expf` (including NaN, ±inf, overflow, underflow, subnormal
/// results), written without branches.
#[inline(always)]
pub fn expf(x: f32) -> f32 {
    // libm's constants, by their bits.
    const LN2_HI: f32 = f32::from_bits(0x3f31_7200); // 6.9314575195e-01
    const LN2_LO: f32 = f32::from_bits(0x35bf_be8e); // 1.4286067653e-06
    const INV_LN2: f32 = f32::from_bits(0x3fb8_aa3b); // 1.4426950216e+00
    const P1: f32 = f32::from_bits(0x3e2a_aa8f); // 1.6666625440e-1
    const P2: f32 = f32::from_bits(0xbb35_5215); // -2.7667332906e-3
    let bits = x.to_bits();
    let neg = bits >> 31 != 0;
    let hx = bits & 0x7fff_ffff;

    // Argument reduction: x = k·ln2 + r. The three cases of libm (|x| > 1.5 ln2, > 0.5 ln2,
    // smaller) give the same formulas with k = 0 in the last one.
    let half = if neg { -0.5 } else { 0.5 };
    // `as i32` truncates toward zero like libm's cast, but its saturating semantics keep the
    // conversion scalar; k_big is only used where |x| < 104, so the value is first brought into
    // a range where the unchecked (vectorisable) conversion is defined: NaN → 0, clamp ±256.
    let kv = INV_LN2 * x + half;
    let kv = if kv.is_nan() {
        0.0
    } else {
        kv.clamp(-256.0, 256.0)
    };
    // SAFETY: `kv` is finite and within ±256, so it is representable as i32 after truncation.
    let k_big: i32 = unsafe { kv.to_int_unchecked() };
    let k_one = if neg { -1 } else { 1 };
    let k = if hx > 0x3f85_1592 {
        k_big
    } else if hx > 0x3eb1_7218 {
        k_one
    } else {
        0
    };
    let kf = k as f32;
    let hi = x - kf * LN2_HI;
    let lo = kf * LN2_LO;
    let r = hi - lo;
    let rr = r * r;
    let c = r - rr * (P1 + rr * P2);
    let y = 1.0 + (r * c / (2.0 - c) - lo + hi);

    // y·2^k as libm's scalbnf: one pre-scale when 2^k is not a normal float, then one product.
    let (pre, k2) = if k < -126 {
        (f32::from_bits(0x0c80_0000), k + 102) // 2^-102
    } else if k > 127 {
        (f32::from_bits(0x7f00_0000), k - 127) // 2^127
    } else {
        (1.0, k)
    };
    // k2 is in [-126, 127] for every x that reaches this value (|x| < 104), so the exponent
    // field is in [1, 254]; clamp it for the lanes whose result is replaced below.
    let field = (k2 + 127).clamp(1, 254) as u32;
    let scaled = (y * pre) * f32::from_bits(field << 23);

    // Special cases, in libm's order of precedence.
    if hx > 0x7f80_0000 {
        x // NaN
    } else if hx >= 0x42b1_7218 && !neg {
        f32::INFINITY // x ≥ 88.722839: overflow
    } else if hx >= 0x42cf_f1b5 && neg {
        0.0 // x ≤ −103.972084: underflow
    } else if hx <= 0x3900_0000 {
        1.0 + x // |x| ≤ 2^-14
    } else {
        scaled
    }
}

/// `e^x` for the places where a last-bit difference from `libm` does not matter (sigmoid,
/// tanh; softmax has the cheaper [`exp_nonpos`]): branch-free and division-free, its polynomial in fused multiply-adds on FMA
/// builds (like every product of [`crate::gemm`]), so a slice of it runs at about 1.8× the
/// speed of [`expf`]. Cody–Waite reduction `x = k·ln2 + r` with `k = round(x / ln2)` and
/// `|r| ≤ ln2 / 2`, `e^r` by Cephes' degree-7 polynomial (`1 + r + r²·P(r)`), then `2^k` in
/// two factors so that subnormal results come out too. Relative error ≤ 2 ulp over all `f32`
/// (tested against `libm::expf`); NaN → NaN, +inf and `x > 88.72` → +inf, −inf and
/// `x < −103.97` → +0. Deterministic per build like every function here.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    // The clamp keeps k in [-150, 128]; NaN stays NaN through `clamp`.
    let xc = x.clamp(-104.0, 89.0);
    let kf = (xc * LOG2E + ROUND) - ROUND;
    let r = (xc - kf * C1) - kf * C2;
    let p = horner(&EXP_P, r);
    let y = p * (r * r) + r + 1.0;
    // 2^k = 2^k1 · 2^k2 with both factors normal floats for k in [-150, 128]. NaN lanes give
    // k = 0 after the unchecked conversion is kept in range; their y is NaN already.
    let kc = if kf.is_nan() { 0.0 } else { kf };
    // SAFETY: `kc` is an integer in [-150, 128] (or 0), representable as i32.
    let k: i32 = unsafe { kc.to_int_unchecked() };
    let k1 = k >> 1;
    let k2 = k - k1;
    let f1 = f32::from_bits(((k1 + 127) as u32) << 23);
    let f2 = f32::from_bits(((k2 + 127) as u32) << 23);
    let v = (y * f1) * f2;
    if x > 88.722_83 {
        f32::INFINITY
    } else if x < -103.972_08 {
        0.0
    } else {
        v
    }
}

/// `e^x` for the shifted scores `x = s − max ≤ 0` of a softmax (attention and the `Softmax`
/// op): about half the instructions of [`exp_fast`], because the argument is one-sided and the
/// result is a normal float or zero. Relative error ≤ 2 ulp from `libm::expf` for
/// `−87.336 ≤ x ≤ 0` (results down to the smallest normal float, tested); `x` below that gives
/// +0, flushed where `libm` gives a subnormal (less than `1.2e-38`: no probability of a softmax
/// row, whose largest element is 1, changes by more than that); −inf → +0, NaN → NaN; `x > 0`
/// is taken as 0 (gives 1). Cody–Waite reduction `x = k·ln2 + r` (`k` in [−126, 0]), `e^r` by
/// the polynomial of [`exp_fast`], `2^k` assembled from `k`'s bits in one product.
#[inline(always)]
pub fn exp_nonpos(x: f32) -> f32 {
    exp_nonpos_from(x, NONPOS_LO)
}

/// The exponential of attention's shifted scores: [`exp_nonpos`], and +0 for `x <`
/// [`SCORE_LO`] = −40 (where [`exp_nonpos`] gives `e^x` down to `1.2e-38`). A key that far
/// below the row's maximum holds less than `4.2e-18` of the row's probability, but the
/// smallest such probabilities and their products with the values are subnormal floats, and
/// x86 cores run each operation on a subnormal operand or result in microcode: on the trained
/// encoder's peaked heads that was half of the attention's time. For `x ≥ SCORE_LO` the bits of [`exp_nonpos`].
#[inline(always)]
pub fn exp_score(x: f32) -> f32 {
    exp_nonpos_from(x, SCORE_LO)
}

/// [`exp_score`] of sixteen values, the same bits lane by lane (see [`exp_nonpos16`]).
#[inline(always)]
pub fn exp_score16(x: [f32; 16]) -> [f32; 16] {
    wide::exp_score16(x)
}

/// `e^x` for `lo ≤ x ≤ 0`, +0 below `lo` (`lo ≥` [`NONPOS_LO`]): clamping at `lo` instead of
/// [`NONPOS_LO`] changes nothing at or above `lo`.
#[inline(always)]
fn exp_nonpos_from(x: f32, lo: f32) -> f32 {
    // `clamp` keeps NaN (`f32::max`/`min` would drop it).
    let xc = x.clamp(lo, 0.0);
    // `t` is ROUND + k exactly (k = round(xc / ln2) in [−126, 0] is far below ROUND's ulp).
    let t = fma(xc, LOG2E, ROUND);
    let kf = t - ROUND;
    let r = fma(kf, -C2, fma(kf, -C1, xc));
    let p = horner(&EXP_P, r);
    let y = fma(p, r * r, r) + 1.0;
    // The low mantissa bits of `t` hold k in two's complement; k + 127 in [1, 127] shifted
    // into the exponent field is 2^k (the bits of ROUND shift out). A NaN `t` gives some
    // float, and `y` is NaN already.
    let two_k = f32::from_bits(t.to_bits().wrapping_add(127) << 23);
    let v = y * two_k;
    if x < lo { 0.0 } else { v }
}

/// [`exp_nonpos`] of sixteen values, the same bits lane by lane (tested). With AVX-512 one
/// 512-bit register per step in `core::arch` intrinsics: LLVM vectorises the scalar function in
/// 256-bit halves on the cores it tunes for 256-bit vectors, which have two 512-bit FMA units
/// and so do twice the work per instruction in 512 bits. The scalar function lane by lane
/// elsewhere.
#[inline(always)]
pub fn exp_nonpos16(x: [f32; 16]) -> [f32; 16] {
    wide::exp_nonpos16(x)
}

/// `GELU(x) = 0.5·x·(1 + erf(x/√2))` (with [`erf`]) of sixteen values, in this order of
/// operations; with AVX-512 in one 512-bit register per step (see [`exp_nonpos16`]), the
/// scalar formula lane by lane elsewhere: the same bits either way (tested).
#[inline(always)]
pub fn gelu16(x: [f32; 16]) -> [f32; 16] {
    wide::gelu16(x)
}

/// `x[i] = gelu(x[i])` for every element, the bits of [`gelu`]: 32 values at a time (four
/// independent 256-bit chains on AVX2 builds), then 16, then one by one.
#[inline]
pub fn gelu_inplace(x: &mut [f32]) {
    let (c32, rest) = x.as_chunks_mut::<32>();
    for c in c32 {
        wide::gelu32_inplace(c);
    }
    let (c16, tail) = rest.as_chunks_mut::<16>();
    for c in c16 {
        *c = gelu16(*c);
    }
    for v in tail {
        *v = gelu(*v);
    }
}

/// The exact GELU of one value: `0.5·x·(1 + erf(x/√2))`.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * core::f32::consts::FRAC_1_SQRT_2))
}

/// The scalar functions lane by lane, on builds without AVX-512 or AVX2 + FMA.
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
    #[inline(always)]
    pub(super) fn exp_nonpos16(x: [f32; 16]) -> [f32; 16] {
        x.map(super::exp_nonpos)
    }

    #[inline(always)]
    pub(super) fn exp_score16(x: [f32; 16]) -> [f32; 16] {
        x.map(super::exp_score)
    }

    #[inline(always)]
    pub(super) fn gelu16(x: [f32; 16]) -> [f32; 16] {
        x.map(super::gelu)
    }

    #[inline(always)]
    pub(super) fn gelu32_inplace(x: &mut [f32; 32]) {
        *x = x.map(super::gelu);
    }
}

/// The sixteen-lane functions in 512-bit registers, each the operations of its scalar
/// function in their order.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "fma"
))]
pub(crate) mod wide {
    use super::{C1, C2, ERF_P, ERF_Q, EXP_P, LOG2E, NONPOS_LO, ROUND, SCORE_LO};
    use core::arch::x86_64::*;

    #[inline(always)]
    pub(super) fn exp_nonpos16(x: [f32; 16]) -> [f32; 16] {
        // SAFETY: this module is compiled only when the build enables AVX-512F and FMA.
        unsafe { exp16_avx512(x, NONPOS_LO) }
    }

    #[inline(always)]
    pub(super) fn exp_score16(x: [f32; 16]) -> [f32; 16] {
        // SAFETY: as above.
        unsafe { exp16_avx512(x, SCORE_LO) }
    }

    #[inline(always)]
    pub(super) fn gelu16(x: [f32; 16]) -> [f32; 16] {
        // SAFETY: as above.
        unsafe { gelu16_avx512(x) }
    }

    #[inline(always)]
    pub(super) fn gelu32_inplace(x: &mut [f32; 32]) {
        for c in x.as_chunks_mut::<16>().0 {
            *c = gelu16(*c);
        }
    }

    /// [`super::horner`] on sixteen lanes.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn horner16<const N: usize>(c: &[f32; N], x: __m512) -> __m512 {
        let (first, rest) = c.split_first().unwrap_or((&0.0, &[]));
        rest.iter().fold(_mm512_set1_ps(*first), |p, &ci| {
            _mm512_fmadd_ps(p, x, _mm512_set1_ps(ci))
        })
    }

    /// [`super::exp_nonpos_from`]'s operations, in its order, on one 512-bit register.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn exp16_avx512(x: [f32; 16], lo: f32) -> [f32; 16] {
        // SAFETY: `x` holds exactly the 16 floats the unaligned load reads.
        let out = exp_from_512(unsafe { _mm512_loadu_ps(x.as_ptr()) }, lo);
        let mut o = [0.0f32; 16];
        // SAFETY: `o` holds exactly the 16 floats the unaligned store writes.
        unsafe { _mm512_storeu_ps(o.as_mut_ptr(), out) };
        o
    }

    /// [`super::exp_score`] of the lanes of a register, for kernels that hold their values
    /// in registers (no round trip through an array).
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    pub(crate) fn exp_score_512(v: __m512) -> __m512 {
        exp_from_512(v, SCORE_LO)
    }

    /// [`super::exp_nonpos_from`] of the lanes of a register.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn exp_from_512(v: __m512, lo: f32) -> __m512 {
        let s = _mm512_set1_ps;
        // `clamp`: vmaxps/vminps return their second operand when either is NaN (and when both
        // are zeros), so NaN and −0 pass through as in `f32::clamp`.
        let xc = _mm512_min_ps(_mm512_setzero_ps(), _mm512_max_ps(s(lo), v));
        let t = _mm512_fmadd_ps(xc, s(LOG2E), s(ROUND));
        let kf = _mm512_sub_ps(t, s(ROUND));
        let r = _mm512_fmadd_ps(kf, s(-C2), _mm512_fmadd_ps(kf, s(-C1), xc));
        let p = horner16(&EXP_P, r);
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), s(1.0));
        let bits = _mm512_add_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(127));
        let two_k = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(bits));
        let e = _mm512_mul_ps(y, two_k);
        let below = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, s(lo));
        _mm512_mask_blend_ps(below, e, _mm512_setzero_ps())
    }

    /// [`super::gelu`]'s operations (and [`super::erf`]'s), in their order, on one 512-bit
    /// register.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    fn gelu16_avx512(x: [f32; 16]) -> [f32; 16] {
        let s = _mm512_set1_ps;
        // SAFETY: `x` holds exactly the 16 floats the unaligned load reads.
        let v = unsafe { _mm512_loadu_ps(x.as_ptr()) };
        let xs = _mm512_mul_ps(v, s(core::f32::consts::FRAC_1_SQRT_2));
        // `clamp` as in `exp_nonpos16_avx512` (NaN and −0 pass through).
        let xc = _mm512_min_ps(s(4.0), _mm512_max_ps(s(-4.0), xs));
        let x2 = _mm512_mul_ps(xc, xc);
        let p = horner16(&ERF_P, x2);
        let q = horner16(&ERF_Q, x2);
        let y = _mm512_div_ps(_mm512_mul_ps(xc, p), q);
        let y = _mm512_min_ps(s(1.0), _mm512_max_ps(s(-1.0), y));
        // ±1 with the sign of xc where x2 ≥ 16.
        let sign = _mm512_and_si512(_mm512_castps_si512(xc), _mm512_set1_epi32(i32::MIN));
        let one = _mm512_castsi512_ps(_mm512_or_si512(sign, _mm512_castps_si512(s(1.0))));
        let sat = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x2, s(16.0));
        let e = _mm512_mask_blend_ps(sat, y, one);
        let g = _mm512_mul_ps(_mm512_mul_ps(s(0.5), v), _mm512_add_ps(s(1.0), e));
        let mut o = [0.0f32; 16];
        // SAFETY: `o` holds exactly the 16 floats the unaligned store writes.
        unsafe { _mm512_storeu_ps(o.as_mut_ptr(), g) };
        o
    }
}

/// The sixteen-lane functions in 256-bit registers (AVX2 + FMA builds without AVX-512, where
/// the lane-by-lane `map` compiles to an out-of-line call per sixteen values), each the
/// operations of its scalar function in their order, on `N` registers at once (every step
/// for all `N` before the next, independent chains side by side).
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
pub(crate) mod wide {
    use super::{C1, C2, ERF_P, ERF_Q, EXP_P, LOG2E, NONPOS_LO, ROUND, SCORE_LO};
    use core::arch::x86_64::*;

    /// `f` on the `N` eight-lane groups of `x` (`8·N` floats; `M` must be `8·N`).
    #[inline(always)]
    fn lanes<const M: usize, const N: usize>(
        x: [f32; M],
        f: impl Fn([__m256; N]) -> [__m256; N],
    ) -> [f32; M] {
        const { assert!(M == 8 * N) };
        // SAFETY: this module is compiled only when the build enables AVX2 and FMA; group `i`
        // is the 8 floats at `8i` of the `8N` of `x` and `o`.
        unsafe {
            let v = f(core::array::from_fn(|i| {
                _mm256_loadu_ps(x.as_ptr().add(8 * i))
            }));
            let mut o = [0.0f32; M];
            for (i, r) in v.iter().enumerate() {
                _mm256_storeu_ps(o.as_mut_ptr().add(8 * i), *r);
            }
            o
        }
    }

    #[inline(always)]
    pub(super) fn exp_nonpos16(x: [f32; 16]) -> [f32; 16] {
        // SAFETY (each closure): the build enables AVX2 and FMA (cfg above).
        lanes(x, |v: [__m256; 2]| unsafe { exp_from(v, NONPOS_LO) })
    }

    #[inline(always)]
    pub(super) fn exp_score16(x: [f32; 16]) -> [f32; 16] {
        lanes(x, |v: [__m256; 2]| unsafe { exp_from(v, SCORE_LO) })
    }

    #[inline(always)]
    pub(super) fn gelu16(x: [f32; 16]) -> [f32; 16] {
        lanes(x, |v: [__m256; 2]| unsafe { gelu(v) })
    }

    /// Four registers at a time, loaded from and stored to `x` directly (through the array
    /// copies of [`lanes`], a quarter slower).
    #[inline(always)]
    pub(super) fn gelu32_inplace(x: &mut [f32; 32]) {
        // SAFETY: the build enables AVX2 and FMA (cfg above); group `i` is the 8 floats at
        // `8i` of the 32 of `x`.
        unsafe {
            let v = gelu::<4>(core::array::from_fn(|i| {
                _mm256_loadu_ps(x.as_ptr().add(8 * i))
            }));
            for (i, r) in v.iter().enumerate() {
                _mm256_storeu_ps(x.as_mut_ptr().add(8 * i), *r);
            }
        }
    }

    /// `f(a[i], b[i])` for each `i`.
    #[inline(always)]
    fn zip<const N: usize>(
        a: [__m256; N],
        b: [__m256; N],
        f: impl Fn(__m256, __m256) -> __m256,
    ) -> [__m256; N] {
        core::array::from_fn(|i| f(a[i], b[i]))
    }

    /// [`super::horner`] on `N` registers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn horner<const C: usize, const N: usize>(c: &[f32; C], x: [__m256; N]) -> [__m256; N] {
        let (first, rest) = c.split_first().unwrap_or((&0.0, &[]));
        rest.iter().fold([_mm256_set1_ps(*first); N], |p, &ci| {
            zip(p, x, |p, x| _mm256_fmadd_ps(p, x, _mm256_set1_ps(ci)))
        })
    }

    /// [`super::exp_score`] of the lanes of `N` registers, for kernels that hold their values
    /// in registers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn exp_score_256<const N: usize>(v: [__m256; N]) -> [__m256; N] {
        exp_from(v, SCORE_LO)
    }

    /// [`super::exp_nonpos_from`]'s operations, in its order, on `N` registers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp_from<const N: usize>(v: [__m256; N], lo: f32) -> [__m256; N] {
        let s = _mm256_set1_ps;
        // `clamp`: vmaxps/vminps return their second operand when either is NaN (and when both
        // are zeros), so NaN and −0 pass through as in `f32::clamp`.
        let xc = v.map(|x| _mm256_min_ps(_mm256_setzero_ps(), _mm256_max_ps(s(lo), x)));
        let t = xc.map(|x| _mm256_fmadd_ps(x, s(LOG2E), s(ROUND)));
        let kf = t.map(|t| _mm256_sub_ps(t, s(ROUND)));
        let r1 = zip(kf, xc, |k, x| _mm256_fmadd_ps(k, s(-C1), x));
        let r = zip(kf, r1, |k, r| _mm256_fmadd_ps(k, s(-C2), r));
        let p = horner(&EXP_P, r);
        let r2 = r.map(|r| _mm256_mul_ps(r, r));
        let y = core::array::from_fn(|i| _mm256_add_ps(_mm256_fmadd_ps(p[i], r2[i], r[i]), s(1.0)));
        let e = zip(y, t, |y, t| {
            let bits = _mm256_add_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(127));
            _mm256_mul_ps(y, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(bits)))
        });
        // `x < lo` is false for NaN (ordered compare): NaN lanes keep their NaN.
        zip(v, e, |x, e| {
            _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(x, s(lo)), e)
        })
    }

    /// [`super::gelu`]'s operations (and [`super::erf`]'s), in their order, on `N` registers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn gelu<const N: usize>(v: [__m256; N]) -> [__m256; N] {
        let s = _mm256_set1_ps;
        let xs = v.map(|x| _mm256_mul_ps(x, s(core::f32::consts::FRAC_1_SQRT_2)));
        let xc = xs.map(|x| _mm256_min_ps(s(4.0), _mm256_max_ps(s(-4.0), x)));
        let x2 = xc.map(|x| _mm256_mul_ps(x, x));
        let p = horner(&ERF_P, x2);
        let q = horner(&ERF_Q, x2);
        let num = zip(xc, p, |x, p| _mm256_mul_ps(x, p));
        let y = zip(num, q, |n, q| _mm256_div_ps(n, q));
        let y = y.map(|y| _mm256_min_ps(s(1.0), _mm256_max_ps(s(-1.0), y)));
        // ±1 with the sign of xc where x2 ≥ 16.
        let one = xc.map(|x| _mm256_or_ps(_mm256_and_ps(x, s(-0.0)), s(1.0)));
        let e = core::array::from_fn(|i| {
            _mm256_blendv_ps(y[i], one[i], _mm256_cmp_ps::<_CMP_GE_OQ>(x2[i], s(16.0)))
        });
        zip(v, e, |x, e| {
            _mm256_mul_ps(_mm256_mul_ps(s(0.5), x), _mm256_add_ps(s(1.0), e))
        })
    }
}

/// `c[0]·x^(n−1) + … + c[n−1]` in Horner form, one [`fma`] per step.
#[inline(always)]
fn horner<const N: usize>(c: &[f32; N], x: f32) -> f32 {
    let (first, rest) = c.split_first().unwrap_or((&0.0, &[]));
    rest.iter().fold(*first, |p, &ci| fma(p, x, ci))
}

/// `a·b + c` as the products of [`crate::gemm`] compute it ([`crate::gemm::mul_acc`]: one
/// rounding on FMA builds, two elsewhere); LLVM vectorises a loop of it into vector FMAs.
#[inline(always)]
fn fma(a: f32, b: f32, c: f32) -> f32 {
    crate::gemm::mul_acc(c, a, b)
}

/// `erf(x)`, branch-free (vectorises): a rational minimax approximation `x·P(x²)/Q(x²)` on
/// `|x| ≤ 4` (the argument is clamped there; `1 − erf(4) < 1.6e-8`, so `|x| ≥ 4` gives ±1),
/// evaluated in `f32` (Horner steps as fused multiply-adds on FMA builds), result clamped to
/// `[−1, 1]`. Max abs error vs `libm::erff` ≤ 5e-7 over
/// all `f32` (tested, 4.8e-7 seen: the rounding of the `f32` evaluation near ±1).
/// NaN → NaN, ±inf → ±1. Not bit-identical to `libm::erff`.
///
/// The division is not what bounds GELU here: sixteen degree-5 polynomials on intervals of
/// 1/4, each coefficient looked up by one lane permutation, had no division and 8× less error,
/// and timed the same (`scripts/ab-runtime.sh` on a Zen 5 core: encoder −1.2 %, within what
/// the method resolves).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    // `clamp` keeps NaN (`f32::min`/`max` would drop it); its bound check folds away.
    let xc = x.clamp(-4.0, 4.0);
    let x2 = xc * xc;
    // Odd numerator, even denominator (monomial coefficients, Horner form).
    let p = horner(&ERF_P, x2);
    let q = horner(&ERF_Q, x2);
    let y = (xc * p / q).clamp(-1.0, 1.0);
    // At the clamp bound the rational's rounding gives 1 − 6e-8; erf(±4) rounds to ±1.
    if x2 >= 16.0 { 1.0f32.copysign(xc) } else { y }
}

/// `tanh(x)`, branch-free (vectorises) with [`exp_nonpos`]: an odd Taylor polynomial for
/// `|x| < 0.3125`, else `±(1 − e)/(1 + e)` with `e = e^{−2|x|}` (at most 0.54 there, so `1 − e`
/// cancels nothing; `e` flushes to 0 for large `|x|`, giving exactly ±1). Max abs error vs
/// `libm::tanhf` ≤ 2e-7 over all `f32` (tested); NaN → NaN, ±inf → ±1, ±0 → ±0. Not
/// bit-identical to `libm::tanhf`.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let ax = f32::from_bits(x.to_bits() & 0x7fff_ffff);
    let e = exp_nonpos(-2.0 * ax);
    let big = (1.0 - e) / (1.0 + e);
    // ax − ax³/3 + 2ax⁵/15 − 17ax⁷/315 + 62ax⁹/2835 − 1382ax¹¹/155925 (next term < 1e-9).
    let x2 = ax * ax;
    let mut p = -1382.0f32 / 155_925.0;
    p = p * x2 + 62.0 / 2835.0;
    p = p * x2 + -17.0 / 315.0;
    p = p * x2 + 2.0 / 15.0;
    p = p * x2 + -1.0 / 3.0;
    let small = ax + ax * (x2 * p);
    let t = if ax < 0.3125 { small } else { big };
    // Both branches are ≥ +0 (or NaN); the sign of x goes on last.
    f32::from_bits(t.to_bits() | (x.to_bits() & 0x8000_0000))
}

/// `1 / (1 + e^{−x})` with [`exp_nonpos`] on `−|x|`: `s = 1 / (1 + e^{−|x|})` is the value
/// for `x ≥ 0`, `e^{−|x|} · s` for `x < 0` (0 below `x = −87.3`, where `e^x` flushes).
/// Branch-free, so slices vectorise. NaN → NaN, ±inf → 1 / 0; abs error vs the correctly
/// rounded value ≤ 1.2e-7 (tested).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpos(-f32::from_bits(x.to_bits() & 0x7fff_ffff));
    let s = 1.0 / (1.0 + e);
    if x >= 0.0 { s } else { e * s }
}

/// `x[i] = exp_score(x[i] − sub)` for every element (vectorised; `sub` is the maximum of an
/// attention row), returning `Σ x[i]` summed in the fixed order of [`crate::norm::lane_sum`]
/// (a serial sum was half the cost of a softmax row).
#[inline]
pub(crate) fn exp_sub_sum(x: &mut [f32], sub: f32) -> f32 {
    for v in x.iter_mut() {
        *v = exp_score(*v - sub);
    }
    crate::norm::lane_sum(x, |v| v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[track_caller]
    fn same(x: f32) {
        let (got, want) = (expf(x), libm::expf(x));
        assert!(
            got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
            "expf({x:e} = {:#x}): {got:e} vs libm {want:e}",
            x.to_bits()
        );
    }

    /// The inputs both exponentials are checked on: every 61st bit pattern (all exponents,
    /// both signs, NaNs and infinities), [−110, 95) in steps of 1e-3 (subnormal results, the
    /// region softmax lives in, overflow) and the special values.
    fn exp_sweep(mut f: impl FnMut(f32)) {
        let mut b = 0u32;
        while let Some(next) = b.checked_add(61) {
            f(f32::from_bits(b));
            b = next;
        }
        let mut x = -110.0f32;
        while x < 95.0 {
            f(x);
            x += 1.0e-3;
        }
        for x in [
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            88.722_83,
            88.722_84,
        ] {
            f(x);
        }
    }

    #[test]
    fn sqrtf_is_libms() {
        let special = [
            0.0,
            -0.0,
            -1.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            1e-45,
        ];
        let sweep = (0..200_000u32).map(|i| f32::from_bits(i.wrapping_mul(21_475)));
        for x in special.into_iter().chain(sweep) {
            let (got, want) = (sqrtf(x), libm::sqrtf(x));
            assert!(
                got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                "{x}"
            );
        }
    }

    #[test]
    fn expf_matches_libm_on_a_sweep_and_edges() {
        exp_sweep(same);
        // A few ulps around each threshold of the algorithm.
        for edge in [
            0x3900_0000u32,
            0x3eb1_7218,
            0x3f85_1592,
            0x42ae_ac50,
            0x42b1_7218,
            0x42cf_f1b5,
            0x7f80_0000,
        ] {
            for d in 0..64u32 {
                for sign in [0, 0x8000_0000] {
                    same(f32::from_bits((edge + d) | sign));
                    same(f32::from_bits(edge.saturating_sub(d) | sign));
                }
            }
        }
        // A million random bit patterns with |x| < 128 (where all the arithmetic happens).
        let mut rng = crate::test_support::Rng::new(80);
        for _ in 0..1_000_000 {
            let b = rng.next_u64() as u32;
            same(f32::from_bits((b % 0x4300_0000) | (b & 0x8000_0000)));
        }
    }

    /// Every 4093rd bit pattern: about a million inputs spread over every exponent and sign.
    #[test]
    fn expf_matches_libm_on_a_sweep_of_all_bit_patterns() {
        let mut b = 0u32;
        while let Some(next) = b.checked_add(4093) {
            same(f32::from_bits(b));
            b = next;
        }
    }

    /// Distance in units in the last place between two finite non-negative floats.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_fast_is_within_two_ulp_of_libm() {
        let mut worst = 0u32;
        let mut check = |x: f32| {
            let (got, want) = (exp_fast(x), libm::expf(x));
            if want.is_nan() {
                assert!(got.is_nan(), "exp_fast({x:e}) = {got:e}, want NaN");
                return;
            }
            let d = ulps(got, want);
            // Subnormal results lose relative precision: there the bound is absolute.
            let ok = if want < f32::MIN_POSITIVE {
                (got - want).abs() <= 2.0 * f32::from_bits(1)
            } else {
                d <= 2
            };
            assert!(
                ok,
                "exp_fast({x:e} = {:#x}) = {got:e} vs libm {want:e} ({d} ulp)",
                x.to_bits()
            );
            if want >= f32::MIN_POSITIVE {
                worst = worst.max(d);
            }
        };
        exp_sweep(&mut check);
        std::println!("exp_fast: worst {worst} ulp");
        assert_eq!(exp_fast(0.0), 1.0);
        assert_eq!(exp_fast(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_fast(f32::INFINITY), f32::INFINITY);
    }

    #[test]
    fn exp_nonpos_is_within_two_ulp_of_libm_down_to_the_smallest_normal() {
        let mut worst = 0u32;
        let mut checked = 0u32;
        let mut check = |x: f32| {
            let got = exp_nonpos(x);
            if x.is_nan() {
                assert!(got.is_nan(), "exp_nonpos(NaN) = {got:e}");
                return;
            }
            if x > 0.0 {
                assert_eq!(got, 1.0, "exp_nonpos({x:e}) is taken at 0");
                return;
            }
            if x < NONPOS_LO {
                assert_eq!(got.to_bits(), 0, "exp_nonpos({x:e}) = {got:e}, want +0");
                return;
            }
            let want = libm::expf(x);
            assert!(
                want >= f32::MIN_POSITIVE,
                "{x:e}: the bound is above the normal range"
            );
            let d = ulps(got, want);
            assert!(
                d <= 2,
                "exp_nonpos({x:e} = {:#x}) = {got:e} vs libm {want:e} ({d} ulp)",
                x.to_bits()
            );
            worst = worst.max(d);
            checked += 1;
        };
        exp_sweep(&mut check);
        // Every 613th float in [−1, 0], and every float around the flush bound.
        for b in (0x8000_0000u32..=0xbf80_0000).step_by(613) {
            check(f32::from_bits(b));
        }
        for b in NONPOS_LO.to_bits() - 4096..NONPOS_LO.to_bits() + 4096 {
            check(f32::from_bits(b));
        }
        std::println!("exp_nonpos: worst {worst} ulp over {checked} arguments");
        assert!(checked > 100_000);
        assert_eq!(exp_nonpos(0.0), 1.0);
        assert_eq!(exp_nonpos(-0.0), 1.0);
        assert_eq!(exp_nonpos(f32::NEG_INFINITY).to_bits(), 0);
        assert!(exp_nonpos(f32::NAN).is_nan());
        assert_eq!(exp_nonpos(f32::INFINITY), 1.0);
    }

    /// Checks that `wide` equals `scalar` bit for bit (NaN as NaN) on every lane, over the
    /// exponential sweep (sixteen consecutive arguments per call) and on sixteen copies of
    /// each of `extra`.
    fn check16(
        name: &str,
        wide: fn([f32; 16]) -> [f32; 16],
        scalar: fn(f32) -> f32,
        extra: &[f32],
    ) {
        let mut batch = [0.0f32; 16];
        let mut n = 0;
        let mut check = |x: f32| {
            batch[n] = x;
            n += 1;
            if n == 16 {
                for (&x, g) in batch.iter().zip(wide(batch)) {
                    let want = scalar(x);
                    assert!(
                        g.to_bits() == want.to_bits() || (g.is_nan() && want.is_nan()),
                        "{name} lane {x:e} = {g:e}, scalar {want:e}"
                    );
                }
                n = 0;
            }
        };
        exp_sweep(&mut check);
        for &x in extra {
            for _ in 0..16 {
                check(x);
            }
        }
    }

    #[test]
    fn exp_nonpos16_equals_exp_nonpos_lane_by_lane() {
        let extra = [
            0.0,
            -0.0,
            NONPOS_LO,
            -87.336_55,
            f32::NAN,
            -f32::NAN,
            1.0,
            -1e-45,
        ];
        check16("exp_nonpos16", exp_nonpos16, exp_nonpos, &extra);
    }

    #[test]
    fn exp_score_is_exp_nonpos_down_to_its_bound_and_zero_below() {
        let mut zeros = 0u32;
        exp_sweep(|x| {
            let got = exp_score(x);
            if x < SCORE_LO {
                assert_eq!(got.to_bits(), 0, "exp_score({x:e}) = {got:e}, want +0");
                zeros += 1;
            } else {
                let want = exp_nonpos(x);
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "exp_score({x:e}) = {got:e} vs exp_nonpos {want:e}"
                );
                if !x.is_nan() {
                    // A probability of a row of up to 2^16 keys stays normal.
                    assert!(
                        got / 65536.0 >= f32::MIN_POSITIVE,
                        "exp_score({x:e}) = {got:e}"
                    );
                }
            }
        });
        assert!(zeros > 0);
        assert_eq!(exp_score(SCORE_LO), exp_nonpos(SCORE_LO));
        assert_eq!(exp_score(-40.000_004).to_bits(), 0);
    }

    #[test]
    fn exp_score16_equals_exp_score_lane_by_lane() {
        let extra = [
            0.0,
            -0.0,
            SCORE_LO,
            -40.000_004,
            NONPOS_LO,
            f32::NAN,
            -f32::NAN,
            1.0,
        ];
        check16("exp_score16", exp_score16, exp_score, &extra);
    }

    #[test]
    fn gelu16_equals_gelu_lane_by_lane() {
        // ±4·√2 is where erf's argument reaches its clamp.
        let extra = [
            0.0,
            -0.0,
            5.656_854,
            -5.656_854,
            5.656_855,
            f32::NAN,
            f32::INFINITY,
        ];
        check16("gelu16", gelu16, gelu, &extra);
    }

    #[test]
    fn gelu_inplace_equals_gelu_element_by_element() {
        // Lengths that end in each kind of chunk: 32s, a 16, a scalar tail.
        let mut all = std::vec::Vec::new();
        sweep(|x| all.push(x));
        all.extend([0.0, -0.0, 5.656_854, -5.656_855, f32::NAN, f32::INFINITY]);
        for len in [all.len(), 32 * 7 + 16 + 5, 31, 17, 3] {
            let x = &all[all.len() - len..];
            let mut got = x.to_vec();
            gelu_inplace(&mut got);
            for (&v, g) in x.iter().zip(got) {
                let want = gelu(v);
                assert!(
                    g.to_bits() == want.to_bits() || (g.is_nan() && want.is_nan()),
                    "gelu_inplace({v:e}) = {g:e}, gelu {want:e} (length {len})"
                );
            }
        }
    }

    #[test]
    fn exp_sub_sum_matches_scalar() {
        // Scores spread over 60: some fall below `SCORE_LO` of the maximum.
        let mut x: std::vec::Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin() * 30.0).collect();
        let max = crate::norm::row_max(&x);
        let want: std::vec::Vec<f32> = x.iter().map(|&v| exp_score(v - max)).collect();
        assert!(want.contains(&0.0));
        let want_sum = crate::norm::lane_sum(&want, |v| v);
        let sum = exp_sub_sum(&mut x, max);
        assert_eq!(x, want);
        assert_eq!(sum.to_bits(), want_sum.to_bits());
    }

    /// Every 4093rd bit pattern plus ±[0, 10] in steps of 1e-5 (and the edges).
    fn sweep(mut f: impl FnMut(f32)) {
        let mut b = 0u32;
        while let Some(next) = b.checked_add(4093) {
            f(f32::from_bits(b));
            b = next;
        }
        for i in 0..=1_000_000 {
            let x = i as f32 * 1e-5;
            f(x);
            f(-x);
        }
        for x in [
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
            f32::MAX,
            f32::MIN,
            1e-30,
            -1e-30,
        ] {
            f(x);
        }
    }

    #[track_caller]
    fn within(name: &str, x: f32, got: f32, want: f32, tol: f32, worst: &mut f32) {
        if want.is_nan() {
            assert!(got.is_nan(), "{name}({x:e}): {got:e}, want NaN");
            return;
        }
        let err = (got - want).abs();
        assert!(
            err <= tol,
            "{name}({x:e}) = {got:e} vs libm {want:e}: error {err:e}"
        );
        *worst = worst.max(err);
    }

    #[test]
    fn erf_tanh_sigmoid_within_bounds() {
        let (mut we, mut wt, mut ws) = (0.0f32, 0.0f32, 0.0f32);
        sweep(|x| {
            within("erf", x, erf(x), libm::erff(x), 5e-7, &mut we);
            within("tanh", x, tanh(x), libm::tanhf(x), 2e-7, &mut wt);
            let want = (1.0 / (1.0 + libm::exp(-f64::from(x)))) as f32;
            within("sigmoid", x, sigmoid(x), want, 1.2e-7, &mut ws);
        });
        std::println!("max abs error: erf {we:e}, tanh {wt:e}, sigmoid {ws:e}");
        for (x, want) in [(f32::INFINITY, 1.0f32), (f32::NEG_INFINITY, -1.0)] {
            assert_eq!(erf(x), want);
            assert_eq!(tanh(x), want);
        }
        assert_eq!(sigmoid(f32::INFINITY), 1.0);
        assert_eq!(sigmoid(f32::NEG_INFINITY), 0.0);
        assert!(erf(f32::NAN).is_nan() && tanh(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
        assert_eq!(tanh(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(tanh(1e-30), 1e-30);
    }
}
