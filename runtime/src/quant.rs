//! ONNX quantization ops: [`quantize_linear`], [`dequantize_linear`], [`dynamic_quantize_linear`]
//! and [`matmul_integer`].
//!
//! Scales and zero points are per tensor or per axis: the tensor is viewed as
//! `[outer, channels, inner]` and element `(o, c, i)` uses `scale[c]` and `zero_point[c]`
//! (per tensor: `channels` = 1). Rounding is half to even (`libm::rintf`), results saturate to
//! the target type, NaN quantizes to the zero point.

/// An 8-bit quantized element type.
pub trait Quantized: Copy {
    /// Smallest value, as i32.
    const MIN: i32;
    /// Largest value, as i32.
    const MAX: i32;
    /// The value as i32.
    fn to_i32(self) -> i32;
    /// `v`, which must lie in `MIN..=MAX`.
    fn from_i32(v: i32) -> Self;
}

impl Quantized for i8 {
    const MIN: i32 = -128;
    const MAX: i32 = 127;
    fn to_i32(self) -> i32 {
        self as i32
    }
    fn from_i32(v: i32) -> i8 {
        v as i8
    }
}

impl Quantized for u8 {
    const MIN: i32 = 0;
    const MAX: i32 = 255;
    fn to_i32(self) -> i32 {
        self as i32
    }
    fn from_i32(v: i32) -> u8 {
        v as u8
    }
}

/// An element type [`dequantize_linear`] reads: the 8-bit types and int32 (biases).
pub trait Dequantize: Copy {
    /// The value as f32 (int32 rounds to the nearest f32, as the ONNX reference converts).
    fn to_f32(self) -> f32;
}

impl Dequantize for i8 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}

impl Dequantize for u8 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}

impl Dequantize for i32 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}

/// `saturate(round_half_even(q) + zero_point)`; NaN gives the zero point.
#[inline]
fn quantize_one<T: Quantized>(q: f32, zero_point: i32) -> T {
    if q.is_nan() {
        return T::from_i32(zero_point.clamp(T::MIN, T::MAX));
    }
    // Clamped in f32 first: huge values saturate instead of overflowing the conversion. The
    // bounds and every 8-bit zero point are exact in f32, so the sum is exact for |q| < 2^23 and
    // beyond that far outside the range either way.
    let v = (libm::rintf(q) + zero_point as f32).clamp(T::MIN as f32, T::MAX as f32);
    T::from_i32(v as i32)
}

/// `out = saturate(round(x / scale[c]) + zero_point[c])` over `[outer, channels, inner]`. Without
/// a zero point it is 0.
///
/// Contract: `x.len() == out.len() == outer * channels * inner`, `scale.len() == channels` and
/// a given zero point has `channels` elements.
#[allow(clippy::too_many_arguments)]
pub fn quantize_linear<T: Quantized>(
    x: &[f32],
    scale: &[f32],
    zero_point: Option<&[T]>,
    out: &mut [T],
    outer: usize,
    channels: usize,
    inner: usize,
) {
    let n = outer * channels * inner;
    contract!(x.len() == n && out.len() == n && scale.len() == channels);
    contract!(zero_point.is_none_or(|z| z.len() == channels));
    let mut p = 0;
    for _ in 0..outer {
        for c in 0..channels {
            let (Some(&s), Some(lo)) = (scale.get(c), out.get_mut(p..p + inner)) else {
                return;
            };
            let Some(xs) = x.get(p..p + inner) else {
                return;
            };
            let zp = zero_point.and_then(|z| z.get(c)).map_or(0, |z| z.to_i32());
            for (o, &v) in lo.iter_mut().zip(xs) {
                *o = quantize_one(v / s, zp);
            }
            p += inner;
        }
    }
}

/// `out = (x - zero_point[c]) * scale[c]` over `[outer, channels, inner]`, with `x` and the zero
/// point converted to f32 first. Without a zero point it is 0.
///
/// Contract: as [`quantize_linear`].
#[allow(clippy::too_many_arguments)]
pub fn dequantize_linear<T: Dequantize>(
    x: &[T],
    scale: &[f32],
    zero_point: Option<&[T]>,
    out: &mut [f32],
    outer: usize,
    channels: usize,
    inner: usize,
) {
    let n = outer * channels * inner;
    contract!(x.len() == n && out.len() == n && scale.len() == channels);
    contract!(zero_point.is_none_or(|z| z.len() == channels));
    let mut p = 0;
    for _ in 0..outer {
        for c in 0..channels {
            let (Some(&s), Some(lo)) = (scale.get(c), out.get_mut(p..p + inner)) else {
                return;
            };
            let Some(xs) = x.get(p..p + inner) else {
                return;
            };
            let zp = zero_point
                .and_then(|z| z.get(c))
                .map_or(0.0, |z| z.to_f32());
            for (o, &v) in lo.iter_mut().zip(xs) {
                *o = (v.to_f32() - zp) * s;
            }
            p += inner;
        }
    }
}

/// ONNX `DynamicQuantizeLinear`: `scale = (max(0, max x) - min(0, min x)) / 255` (1/255 when
/// both are 0), `zero_point = round(clamp(-min / scale, 0, 255))`, `y = saturate(round(x /
/// scale) + zero_point)` as uint8. NaN elements are ignored by min and max.
///
/// Contract: `y.len() == x.len()`, `scale.len() == zero_point.len() == 1`.
pub fn dynamic_quantize_linear(x: &[f32], y: &mut [u8], scale: &mut [f32], zero_point: &mut [u8]) {
    contract!(y.len() == x.len() && scale.len() == 1 && zero_point.len() == 1);
    let (mut lo, mut hi) = (0f32, 0f32);
    for &v in x {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    let s = if hi == lo { 1.0 } else { hi - lo } / 255.0;
    let zp = libm::rintf((0.0 - lo / s).clamp(0.0, 255.0)) as i32;
    for (o, &v) in y.iter_mut().zip(x) {
        *o = quantize_one(v / s, zp);
    }
    if let (Some(so), Some(zo)) = (scale.first_mut(), zero_point.first_mut()) {
        *so = s;
        *zo = zp as u8;
    }
}

/// ONNX `MatMulInteger` of `a` `[rows, k]` and `b` `[k, n]` into int32 `out` `[rows, n]`:
/// `sum_p (a[r,p] - a_zp[r]) * (b[p,j] - b_zp[j])`, summed in ascending `p` (wrapping).
/// `a_zero_point` has 1 element (per tensor) or `rows` (per row), `b_zero_point` 1 (per tensor)
/// or `n` (per column); absent ones are 0.
///
/// Contract: `a.len() == rows * k`, `b.len() == k * n`, `out.len() == rows * n`, zero points as
/// above.
#[allow(clippy::too_many_arguments)]
pub fn matmul_integer<A: Quantized, B: Quantized>(
    a: &[A],
    a_zero_point: Option<&[A]>,
    b: &[B],
    b_zero_point: Option<&[B]>,
    out: &mut [i32],
    rows: usize,
    k: usize,
    n: usize,
) {
    contract!(a.len() == rows * k && b.len() == k * n && out.len() == rows * n);
    contract!(a_zero_point.is_none_or(|z| z.len() == 1 || z.len() == rows));
    contract!(b_zero_point.is_none_or(|z| z.len() == 1 || z.len() == n));
    let azp = |r: usize| {
        a_zero_point.map_or(0, |z| {
            z.get(if z.len() == 1 { 0 } else { r })
                .map_or(0, |v| v.to_i32())
        })
    };
    let bzp = |j: usize| {
        b_zero_point.map_or(0, |z| {
            z.get(if z.len() == 1 { 0 } else { j })
                .map_or(0, |v| v.to_i32())
        })
    };
    for (r, (orow, arow)) in out
        .chunks_exact_mut(n.max(1))
        .zip(a.chunks_exact(k.max(1)))
        .enumerate()
    {
        let za = azp(r);
        for (j, o) in orow.iter_mut().enumerate() {
            let zb = bzp(j);
            let mut s = 0i32;
            for (p, &av) in arow.iter().enumerate() {
                let bv = b.get(p * n + j).map_or(0, |v| v.to_i32());
                s = s.wrapping_add((av.to_i32() - za).wrapping_mul(bv - zb));
            }
            *o = s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{ok, violates};

    #[test]
    fn quantize_rounds_half_even_saturates_and_uses_each_channel() {
        let x = [0.5f32, 1.5, 2.5, -0.5, 1000.0, f32::NAN];
        let mut out = [0i8; 6];
        ok(|| quantize_linear(&x, &[1.0], None, &mut out, 1, 1, 6));
        assert_eq!(out, [0, 2, 2, 0, 127, 0]);
        // [2, 3, 1]: channel c divides by scale[c] and adds zero_point[c].
        let x = [1.0f32, 1.0, 1.0, -2.0, -2.0, -2.0];
        let mut out = [0u8; 6];
        let zp = [10u8, 20, 30];
        ok(|| quantize_linear(&x, &[1.0, 0.5, 0.25], Some(&zp), &mut out, 2, 3, 1));
        assert_eq!(out, [11, 22, 34, 8, 16, 22]);
        violates(|| quantize_linear(&x, &[1.0], None, &mut out, 2, 3, 1));
    }

    #[test]
    fn dequantize_per_axis_and_int32() {
        // [1, 3, 2]: the three channels have different scales and zero points.
        let x = [2i8, 2, 4, 4, 6, 6];
        let mut out = [0f32; 6];
        ok(|| dequantize_linear(&x, &[1.0, 0.5, 0.25], Some(&[0, 2, -2]), &mut out, 1, 3, 2));
        assert_eq!(out, [2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
        let mut out = [0f32; 2];
        ok(|| dequantize_linear(&[1000i32, -3], &[0.001, 2.0], None, &mut out, 1, 2, 1));
        assert_eq!(out, [1000.0 * 0.001f32, -6.0]);
    }

    #[test]
    fn dynamic_quantize_spec_example() {
        let x = [0.0f32, 2.0, -3.0, -2.5, 1.34, 0.5];
        let (mut y, mut s, mut z) = ([0u8; 6], [0f32], [0u8]);
        ok(|| dynamic_quantize_linear(&x, &mut y, &mut s, &mut z));
        assert_eq!(
            (y, s[0], z[0]),
            ([153, 255, 0, 26, 221, 179], 5.0 / 255.0, 153)
        );
    }

    #[test]
    fn matmul_integer_zero_points() {
        let a = [11u8, 12, 20, 21];
        let b = [1i8, 2, 3, 4, 5, 6];
        let mut out = [0i32; 6];
        ok(|| matmul_integer(&a, Some(&[10, 20]), &b, Some(&[0, 1, 2]), &mut out, 2, 2, 3));
        assert_eq!(out, [9, 9, 9, 4, 4, 4]);
        ok(|| matmul_integer(&a, Some(&[10]), &b, None, &mut out, 2, 2, 3));
        assert_eq!(out, [9, 12, 15, 54, 75, 96]);
    }
}
