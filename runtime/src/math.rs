//! Vectorisable float functions, bit-identical to `libm`'s.
//!
//! `libm::expf` branches on the argument's range, so a loop of calls stays scalar. [`expf`]
//! evaluates the same formulas (FreeBSD `e_expf.c`, as ported by `libm` 0.2) with every branch
//! turned into a select, so a loop over a slice vectorises, and every result is bit-identical to
//! `libm::expf` (the tests sweep the whole `f32` range).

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
    let k_big = (INV_LN2 * x + half) as i32;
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

/// `x[i] = expf(x[i] − sub)` for every element (vectorised), returning `Σ x[i]` summed in
/// ascending order.
#[inline]
pub(crate) fn exp_sub_sum(x: &mut [f32], sub: f32) -> f32 {
    for v in x.iter_mut() {
        *v = expf(*v - sub);
    }
    x.iter().fold(0.0f32, |s, &v| s + v)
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

    #[test]
    fn expf_matches_libm_on_a_sweep_and_edges() {
        // Every 61st bit pattern: all exponents, both signs, NaNs and infinities.
        let mut b = 0u32;
        while let Some(next) = b.checked_add(61) {
            same(f32::from_bits(b));
            b = next;
        }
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
        // Subnormal results and the region softmax lives in.
        let mut x = -110.0f32;
        while x < 5.0 {
            same(x);
            x += 1.0e-3;
        }
        for x in [
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
        ] {
            same(x);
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

    #[test]
    fn exp_sub_sum_matches_scalar() {
        let mut x: std::vec::Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin() * 9.0).collect();
        let max = 8.5;
        let want: std::vec::Vec<f32> = x.iter().map(|&v| libm::expf(v - max)).collect();
        let want_sum = want.iter().fold(0.0f32, |s, &v| s + v);
        let sum = exp_sub_sum(&mut x, max);
        assert_eq!(x, want);
        assert_eq!(sum.to_bits(), want_sum.to_bits());
    }
}
