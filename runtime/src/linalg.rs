//! Matrix products.
//!
//! All matrices are row-major `f32`. Each output element is `Σ_k a[i][k]·b[k][j]` accumulated
//! from 0 in ascending `k`, each term added by [`crate::gemm::mul_acc`] (fused where the build
//! has FMA), then `+ bias[j]` where there is a bias, i.e. the same order as an unfused `MatMul`
//! followed by `Add`. They run on the register-blocked engine of [`crate::gemm`] (`B` panels packed on the stack per call); for
//! constant weights prefer [`crate::gemm::gemm_packed`], which packs once at compile time.

use crate::gemm::{BSrc, Strided, gemm_strided};
use crate::strided::{self, lane, numel, ustride};

/// The largest batch rank [`matmul`] and [`matmul_bt`] accept.
pub const MAX_BATCH_RANK: usize = 6;

/// `out[m×n] = a[m×k] · b[k×n] + bias[n]`, with `bias` broadcast over rows (`None`: no bias).
///
/// `b` is row-major `[k][n]` (the compiler transposes `Gemm` weights at compile time).
/// Contract: `a.len() == m·k`, `b.len() == k·n`, `bias.len() == n`, `out.len() == m·n`.
pub fn gemm(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    m: usize,
    k: usize,
    n: usize,
) {
    contract!(
        a.len() == m.saturating_mul(k)
            && b.len() == k.saturating_mul(n)
            && bias.is_none_or(|c| c.len() == n)
            && out.len() == m.saturating_mul(n)
    );
    gemm_core(a, b, bias, out, m, k, n);
}

/// Body of [`gemm`]: the register-blocked engine of [`crate::gemm`] (same order of operations
/// as the naive loops). Stops early when a slice is shorter than its contract.
fn gemm_core(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    m: usize,
    k: usize,
    n: usize,
) {
    let s = Strided {
        a,
        lda: k,
        b: BSrc::Rows(b, n),
        bias,
        m,
        k,
        n,
        ldo: n,
    };
    gemm_strided(&s, out);
}

/// `out[m×n] = a[m×k] · b[n×k]ᵀ`, i.e. `out[i][j] = Σ_k a[i][k]·b[j][k]` (ascending `k`, as a
/// dot product of two contiguous rows). Stops early when a slice is shorter than its contract.
fn gemm_bt_core(a: &[f32], b: &[f32], out: &mut [f32], m: usize, k: usize, n: usize) {
    let s = Strided {
        a,
        lda: k,
        b: BSrc::Cols(b, k),
        bias: None,
        m,
        k,
        n,
        ldo: n,
    };
    gemm_strided(&s, out);
}

/// Batched matrix product with numpy broadcasting over batch axes (ONNX `MatMul`).
///
/// For each batch index `idx` (row-major over `batch_shape`, rank ≤ [`MAX_BATCH_RANK`]),
/// `a[m×k]` starts at `Σ idx·a_batch_strides` and `b[k×n]` at `Σ idx·b_batch_strides` (element
/// strides, 0 = broadcast along that batch axis); the products are written contiguously to
/// `out`, shape `[batch_shape…, m, n]`. An empty `batch_shape` is one plain product.
///
/// Contract: `a_batch_strides.len() == b_batch_strides.len() == batch_shape.len()`,
/// `out.len() == Π batch_shape · m·n`, and every addressed matrix lies inside `a` / `b`.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    a: &[f32],
    a_batch_strides: &[usize],
    b: &[f32],
    b_batch_strides: &[usize],
    out: &mut [f32],
    batch_shape: &[usize],
    m: usize,
    k: usize,
    n: usize,
) {
    contract!(batched_ok(
        a,
        a_batch_strides,
        b,
        b_batch_strides,
        out,
        batch_shape,
        [m, k, n]
    ));
    batched(
        a,
        a_batch_strides,
        b,
        b_batch_strides,
        out,
        batch_shape,
        [m, k, n],
        |am, bm, om| gemm_core(am, bm, None, om, m, k, n),
    );
}

/// Like [`matmul`], but each `b` matrix is stored transposed, `[n×k]` row-major:
/// `out[i][j] = Σ_k a[i][k]·b[j][k]` (attention's `q·kᵀ` without a transpose). Same contract
/// as [`matmul`] with `b` matrices of `n·k` elements.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bt(
    a: &[f32],
    a_batch_strides: &[usize],
    b: &[f32],
    b_batch_strides: &[usize],
    out: &mut [f32],
    batch_shape: &[usize],
    m: usize,
    k: usize,
    n: usize,
) {
    contract!(batched_ok(
        a,
        a_batch_strides,
        b,
        b_batch_strides,
        out,
        batch_shape,
        [m, k, n]
    ));
    batched(
        a,
        a_batch_strides,
        b,
        b_batch_strides,
        out,
        batch_shape,
        [m, k, n],
        |am, bm, om| gemm_bt_core(am, bm, om, m, k, n),
    );
}

/// Whether a batched call keeps its contract.
fn batched_ok(
    a: &[f32],
    sa: &[usize],
    b: &[f32],
    sb: &[usize],
    out: &[f32],
    batch_shape: &[usize],
    [m, k, n]: [usize; 3],
) -> bool {
    let reach = |len: usize, strides: &[usize], mat: usize| {
        batch_shape.contains(&0)
            || batch_shape.iter().zip(strides).fold(mat, |acc, (&e, &s)| {
                acc.saturating_add((e - 1).saturating_mul(s))
            }) <= len
    };
    batch_shape.len() <= MAX_BATCH_RANK
        && sa.len() == batch_shape.len()
        && sb.len() == batch_shape.len()
        && out.len() == numel(batch_shape).saturating_mul(m.saturating_mul(n))
        && reach(a.len(), sa, m.saturating_mul(k))
        && reach(b.len(), sb, k.saturating_mul(n))
}

/// Walks the batch and calls `f(a_matrix, b_matrix, out_matrix)` for each batch index.
#[allow(clippy::too_many_arguments)]
fn batched(
    a: &[f32],
    sa: &[usize],
    b: &[f32],
    sb: &[usize],
    out: &mut [f32],
    batch_shape: &[usize],
    [m, k, n]: [usize; 3],
    f: impl Fn(&[f32], &[f32], &mut [f32]),
) {
    if batch_shape.len() > MAX_BATCH_RANK {
        return;
    }
    let (Some(mn), Some(mk), Some(kn)) = (m.checked_mul(n), m.checked_mul(k), k.checked_mul(n))
    else {
        return;
    };
    if mn == 0 {
        return;
    }
    let Some(walk) = strided::offsets(batch_shape, [0, 0], |op, axis| {
        ustride(if op == 0 { sa } else { sb }, axis)
    }) else {
        return;
    };
    for (om, [oa, ob]) in out.chunks_exact_mut(mn).zip(walk) {
        let (Some(am), Some(bm)) = (lane(a, oa, mk), lane(b, ob, kn)) else {
            return;
        };
        f(am, bm, om);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, assert_close, dot_idx, indices, ok, strides_of, violates};
    use std::vec;
    use std::vec::Vec;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0;
                for kk in 0..k {
                    s = crate::gemm::mul_acc(s, a[i * k + kk], b[kk * n + j]);
                }
                out[i * n + j] = s;
            }
        }
        out
    }

    fn transpose(b: &[f32], k: usize, n: usize) -> Vec<f32> {
        let mut t = vec![0.0; k * n];
        for kk in 0..k {
            for j in 0..n {
                t[j * k + kk] = b[kk * n + j];
            }
        }
        t
    }

    #[test]
    fn gemm_hand_computed() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2×3
        let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // 3×2
        let mut out = [0.0; 4];
        ok(|| gemm(&a, &b, Some(&[10.0, 20.0]), &mut out, 2, 3, 2));
        assert_eq!(out, [14.0, 25.0, 20.0, 31.0]);
        ok(|| gemm(&a, &b, None, &mut out, 2, 3, 2));
        assert_eq!(out, [4.0, 5.0, 10.0, 11.0]);
    }

    #[test]
    fn gemm_matches_naive() {
        let mut rng = Rng::new(10);
        for &(m, k, n) in &[
            (1, 1, 1),
            (3, 5, 7),
            (8, 64, 16),
            (1, 64, 256),
            (5, 0, 3),
            (0, 4, 2),
        ] {
            let a = rng.vec(m * k);
            let b = rng.vec(k * n);
            let bias = rng.vec(n);
            let mut want = naive(&a, &b, m, k, n);
            let mut out = vec![f32::NAN; m * n];
            ok(|| gemm(&a, &b, None, &mut out, m, k, n));
            assert_eq!(out, want, "bit-exact: same order");
            for (w, row) in want.iter_mut().enumerate() {
                *row += bias[w % n];
            }
            ok(|| gemm(&a, &b, Some(&bias), &mut out, m, k, n));
            assert_eq!(out, want);
        }
    }

    #[test]
    fn matmul_broadcast_batches() {
        let mut rng = Rng::new(11);
        // (batch shape, a's batch shape, b's batch shape) with 1 = broadcast.
        let cases: [(&[usize], &[usize], &[usize]); 6] = [
            (&[], &[], &[]),
            (&[3], &[3], &[3]),
            (&[3], &[1], &[3]),
            (&[2, 3], &[2, 3], &[1, 1]),
            (&[2, 3], &[2, 1], &[1, 3]),
            (&[2, 1, 2], &[1, 1, 2], &[2, 1, 1]),
        ];
        for (bs, ba, bb) in cases {
            let (m, k, n) = (3, 4, 5);
            let stride = |own: &[usize], mat: usize| -> Vec<usize> {
                let s = strides_of(own);
                own.iter()
                    .zip(&s)
                    .map(|(&e, &s)| if e == 1 { 0 } else { s * mat })
                    .collect()
            };
            let sa = stride(ba, m * k);
            let sb = stride(bb, k * n);
            let a = rng.vec(ba.iter().product::<usize>() * m * k);
            let b = rng.vec(bb.iter().product::<usize>() * k * n);
            let mut want = Vec::new();
            for idx in indices(bs) {
                let oa = dot_idx(&idx, &sa);
                let ob = dot_idx(&idx, &sb);
                want.extend(naive(&a[oa..oa + m * k], &b[ob..ob + k * n], m, k, n));
            }
            let mut out = vec![0.0; want.len()];
            ok(|| matmul(&a, &sa, &b, &sb, &mut out, bs, m, k, n));
            assert_eq!(out, want, "{bs:?}");

            // The same with b stored transposed.
            let bt: Vec<f32> = b
                .chunks(k * n)
                .flat_map(|mat| transpose(mat, k, n))
                .collect();
            let mut out_bt = vec![0.0; want.len()];
            ok(|| matmul_bt(&a, &sa, &bt, &sb, &mut out_bt, bs, m, k, n));
            assert_close(&out_bt, &want, 0.0);
        }
    }

    #[test]
    fn short_slices_do_not_panic() {
        let a = [1.0; 12];
        let mut out = [0.0; 12];
        violates(|| gemm(&a[..5], &a, None, &mut out, 3, 4, 3));
        violates(|| gemm(&a, &a[..2], None, &mut out, 3, 4, 3));
        violates(|| gemm(&a, &a, Some(&[1.0]), &mut out[..9], 3, 4, 3));
        violates(|| gemm(&a, &a, None, &mut out[..2], 3, 4, 3));
        violates(|| gemm(&a, &a, None, &mut out, usize::MAX, usize::MAX, 3));
        violates(|| gemm(&a, &a, None, &mut out, 3, usize::MAX, 4));
        violates(|| matmul(&a, &[12], &a, &[0], &mut out, &[4], 1, 3, 1));
        violates(|| matmul(&a, &[7], &a, &[0], &mut out, &[2], 2, 3, 3));
        violates(|| matmul(&a, &[0; 7], &a, &[0; 7], &mut out, &[1; 7], 1, 1, 1));
        violates(|| matmul(&a, &[], &a, &[0], &mut out, &[1], 3, 4, 1));
        violates(|| matmul_bt(&a, &[0], &a[..1], &[0], &mut out, &[1], 3, 4, 3));
        violates(|| matmul_bt(&a, &[0], &a, &[0], &mut out, &[1], usize::MAX, 2, 2));
    }
}
