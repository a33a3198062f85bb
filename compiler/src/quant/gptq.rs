//! Error-compensating weight rounding (GPTQ: Frantar et al., "GPTQ: Accurate Post-Training
//! Quantization for Generative Pre-trained Transformers", 2022, the one-shot form of Optimal
//! Brain Quantization).
//!
//! Rounding each weight to its nearest int8 level minimises the weight error, not the layer's
//! output error. With the calibration inputs' second moment `H = Σ xᵀx` (`K × K`, collected by
//! [`super::calibrate`]), the input rows `k = 0, 1, …` are rounded in order and each rounding
//! error is spread over the rows not yet rounded, weighted by `H⁻¹`, so that `Σ_x ‖x·(W - Ŵ)‖²`
//! is (greedily) minimised. The per-output-channel scales are fixed first (max |W| / 127, as
//! for nearest rounding), so the kernels and the `QLinear` format do not change.
//!
//! Everything is f64 in a fixed order: the same inputs give the same bytes.

/// `λ = DAMP · mean(diag H)` is added to the diagonal: keeps `H` invertible when inputs are
/// collinear or few (the value of the paper).
pub const DAMP: f64 = 0.01;

/// Lower Cholesky factor `L` (`a = L Lᵀ`) of the symmetric `n × n` matrix `a`; `None` when it
/// is not positive definite.
fn cholesky(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for p in 0..j {
                s -= l[i * n + p] * l[j * n + p];
            }
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

/// The inverse of the symmetric positive definite `a` from its Cholesky factor.
fn inverse(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let l = cholesky(a, n)?;
    // L⁻¹ by forward substitution, column by column.
    let mut li = vec![0.0f64; n * n];
    for c in 0..n {
        for i in c..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for p in c..i {
                s -= l[i * n + p] * li[p * n + c];
            }
            li[i * n + c] = s / l[i * n + i];
        }
    }
    // A⁻¹ = L⁻ᵀ L⁻¹.
    let mut inv = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for p in i..n {
                s += li[p * n + i] * li[p * n + j];
            }
            inv[i * n + j] = s;
            inv[j * n + i] = s;
        }
    }
    Some(inv)
}

/// int8 weights `[K, N]` (row-major, values in -127..=127) for `w [K, N]` with per-output-channel
/// `scales [N]`, rounded against `h = Σ xᵀx` (`K × K`). `None` when `h` is unusable (wrong size,
/// not finite, not positive definite even damped): the caller rounds to nearest instead.
pub fn round(w: &[f32], k: usize, n: usize, scales: &[f32], h: &[f64]) -> Option<Vec<i8>> {
    if w.len() != k * n || scales.len() != n || h.len() != k * k || k == 0 {
        return None;
    }
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mut h = h.to_vec();
    let mut wf: Vec<f64> = w.iter().map(|&v| f64::from(v)).collect();
    // An input that is always 0 carries no information: its rows are rounded to nearest and
    // its diagonal set to 1 (GPTQ's treatment of dead inputs).
    for i in 0..k {
        if h[i * k + i] <= 0.0 {
            h[i * k + i] = 1.0;
        }
    }
    let mean_diag = (0..k).map(|i| h[i * k + i]).sum::<f64>() / k as f64;
    for i in 0..k {
        h[i * k + i] += DAMP * mean_diag;
    }
    // U: the upper Cholesky factor of H⁻¹ (H⁻¹ = Uᵀ U), the transpose of its lower factor.
    let hinv = inverse(&h, k)?;
    let lo = cholesky(&hinv, k)?;
    let u = |i: usize, j: usize| lo[j * k + i];
    let mut q = vec![0i8; k * n];
    for r in 0..k {
        let d = u(r, r);
        for j in 0..n {
            let s = f64::from(scales[j]);
            let v = wf[r * n + j];
            let qv = (v / s).round().clamp(-127.0, 127.0);
            q[r * n + j] = qv as i8;
            let err = (v - qv * s) / d;
            for r2 in r + 1..k {
                wf[r2 * n + j] -= err * u(r, r2);
            }
        }
    }
    Some(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random numbers in [-1, 1).
    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn inverse_of_a_known_matrix() {
        let a = [4.0, 2.0, 2.0, 3.0];
        let inv = inverse(&a, 2).unwrap();
        let want = [0.375, -0.25, -0.25, 0.5];
        for (x, y) in inv.iter().zip(want) {
            assert!((x - y).abs() < 1e-12, "{inv:?}");
        }
        assert!(inverse(&[1.0, 2.0, 2.0, 1.0], 2).is_none());
    }

    #[test]
    fn output_error_is_below_nearest_rounding() {
        // Correlated inputs (a shared component), K = 32, N = 8, coarse scales so that rounding
        // matters.
        let (k, n, rows) = (32, 8, 400);
        let mut seed = 7;
        let xs: Vec<Vec<f64>> = (0..rows)
            .map(|_| {
                let c = lcg(&mut seed);
                (0..k).map(|_| c + 0.3 * lcg(&mut seed)).collect()
            })
            .collect();
        let w: Vec<f32> = (0..k * n).map(|_| lcg(&mut seed) as f32).collect();
        let scales = vec![0.05f32; n];
        let mut h = vec![0.0; k * k];
        for x in &xs {
            for a in 0..k {
                for b in 0..k {
                    h[a * k + b] += x[a] * x[b];
                }
            }
        }
        let g = round(&w, k, n, &scales, &h).unwrap();
        let nearest: Vec<i8> = w
            .iter()
            .enumerate()
            .map(|(i, &v)| (v / scales[i % n]).round().clamp(-127.0, 127.0) as i8)
            .collect();
        let err = |q: &[i8]| -> f64 {
            xs.iter()
                .map(|x| {
                    (0..n)
                        .map(|j| {
                            let d: f64 = (0..k)
                                .map(|a| {
                                    x[a] * (f64::from(w[a * n + j])
                                        - f64::from(q[a * n + j]) * f64::from(scales[j]))
                                })
                                .sum();
                            d * d
                        })
                        .sum::<f64>()
                })
                .sum()
        };
        let (eg, en) = (err(&g), err(&nearest));
        assert!(eg < 0.5 * en, "gptq {eg} vs nearest {en}");
        // Deterministic, and within the grid.
        assert_eq!(round(&w, k, n, &scales, &h).unwrap(), g);
        assert!(g.iter().all(|&v| v >= -127));
        // Unusable second moments.
        assert!(round(&w, k, n, &scales, &h[1..]).is_none());
        let mut bad = h.clone();
        bad[3] = f64::NAN;
        assert!(round(&w, k, n, &scales, &bad).is_none());
    }
}
