//! Calibration: per-tensor statistics of every quantised GEMM input, collected by running the
//! reference interpreter over a calibration set, and the choice of clipping range from them.

use std::collections::HashMap;

use crate::error::{Error, Result};
use crate::interp::Interpreter;
use crate::ir::{Graph, Tensor, ValueId};

use super::{CalibSet, Method};

/// Values kept per tensor for percentiles and the MSE search (deterministically decimated).
const KEEP: usize = 1 << 20;
/// Values the MSE search evaluates each candidate on.
const MSE_SAMPLE: usize = 1 << 16;
/// Candidate clipping ranges of the MSE search: `max |x| · i / MSE_STEPS`, `i` in 1..=MSE_STEPS.
const MSE_STEPS: usize = 200;

/// Inputs with more channels than this get no `Σ xᵀx` (it grows with the square).
pub const GRAM_MAX: usize = 1024;
/// Candidate upper (and lower) ends of the asymmetric MSE search: `max · i / ASYM_STEPS`.
const ASYM_STEPS: usize = 100;

/// What calibration saw of one tensor.
#[derive(Clone, Debug, Default)]
pub struct TensorStats {
    pub min: f32,
    pub max: f32,
    /// Elements seen.
    pub count: u64,
    /// Every `stride`-th element seen, at most [`KEEP`], and its channel (index on the last
    /// axis).
    vals: Vec<f32>,
    chans: Vec<u32>,
    stride: u64,
    /// Per channel (the last axis, fixed by the first tensor seen): smallest and largest value.
    pub chan_min: Vec<f32>,
    pub chan_max: Vec<f32>,
    /// `Σ xᵀx` over the rows (vectors along the last axis) seen whose elements are all finite,
    /// `channels × channels`, row-major (empty above [`GRAM_MAX`] channels): the second moment
    /// the error-compensating weight rounding ([`super::gptq`]) minimises the output error
    /// under.
    pub gram: Vec<f64>,
    /// Rows added to `gram`.
    pub rows: u64,
    /// Non-finite elements seen.
    pub non_finite: u64,
}

/// How one quantised input is mapped to int8: `x ≈ (q - zero_point) · scale`, `q` in
/// `-128..=127` (see `ops::qlinear`). Symmetric ranges have `zero_point` 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActQuant {
    pub scale: f32,
    pub zero_point: i8,
    /// The clipping range the parameters were made from (`lo = -hi` when symmetric).
    pub lo: f32,
    pub hi: f32,
}

impl ActQuant {
    /// Symmetric about 0 with range `c`: `scale = c / 127`, zero point 0 (a range of 0, e.g. an
    /// all-zero input, gets scale 1).
    pub fn symmetric(c: f32) -> ActQuant {
        let scale = if c > 0.0 && c.is_finite() {
            c / 127.0
        } else {
            1.0
        };
        ActQuant {
            scale,
            zero_point: 0,
            lo: -c,
            hi: c,
        }
    }

    /// The 256 levels spread over `[min(lo, 0), max(hi, 0)]` (the range always holds 0, which
    /// is then exactly representable: `q = zero_point`): `scale = (hi - lo) / 255`,
    /// `zero_point = round(-128 - lo / scale)`.
    pub fn asymmetric(lo: f32, hi: f32) -> ActQuant {
        let (lo, hi) = (lo.min(0.0), hi.max(0.0));
        let width = hi - lo;
        if !(width > 0.0 && width.is_finite()) {
            return ActQuant::symmetric(0.0);
        }
        let scale = width / 255.0;
        let zp = (-128.0 - f64::from(lo) / f64::from(scale))
            .round()
            .clamp(-128.0, 127.0) as i8;
        ActQuant {
            scale,
            zero_point: zp,
            lo,
            hi,
        }
    }
}

impl TensorStats {
    /// Adds a tensor whose last axis has `channels` elements (1: no channel statistics).
    fn add(&mut self, v: &[f32], channels: usize) {
        if self.count == 0 && self.non_finite == 0 {
            self.min = f32::INFINITY;
            self.max = f32::NEG_INFINITY;
            self.stride = 1;
            self.chan_min = vec![f32::INFINITY; channels.max(1)];
            self.chan_max = vec![f32::NEG_INFINITY; channels.max(1)];
            if channels <= GRAM_MAX {
                self.gram = vec![0.0; channels * channels];
            }
        }
        let nc = self.chan_min.len();
        if self.gram.len() == nc * nc {
            for row in v.chunks_exact(nc) {
                if !row.iter().all(|x| x.is_finite()) {
                    continue;
                }
                // The upper triangle here; `gram()` mirrors it.
                for (a, &xa) in row.iter().enumerate() {
                    let xa = f64::from(xa);
                    let g = &mut self.gram[a * nc..(a + 1) * nc];
                    for (gb, &xb) in g[a..].iter_mut().zip(&row[a..]) {
                        *gb += xa * f64::from(xb);
                    }
                }
                self.rows += 1;
            }
        }
        for (i, &x) in v.iter().enumerate() {
            if !x.is_finite() {
                self.non_finite += 1;
                continue;
            }
            let c = i % nc;
            self.min = self.min.min(x);
            self.max = self.max.max(x);
            self.chan_min[c] = self.chan_min[c].min(x);
            self.chan_max[c] = self.chan_max[c].max(x);
            if self.count.is_multiple_of(self.stride) {
                self.vals.push(x);
                self.chans.push(c as u32);
                if self.vals.len() >= KEEP {
                    // Keep every other value and halve the rate from now on.
                    self.vals = self.vals.iter().copied().step_by(2).collect();
                    self.chans = self.chans.iter().copied().step_by(2).collect();
                    self.stride *= 2;
                }
            }
            self.count += 1;
        }
    }

    /// The full symmetric `Σ xᵀx` (`channels²`, row-major), or `None` when not collected.
    pub fn gram_full(&self) -> Option<Vec<f64>> {
        let nc = self.chan_min.len();
        if self.rows == 0 || self.gram.len() != nc * nc {
            return None;
        }
        let mut g = self.gram.clone();
        for a in 0..nc {
            for b in 0..a {
                g[a * nc + b] = g[b * nc + a];
            }
        }
        Some(g)
    }

    /// `max |x|` of each channel (0 for a channel that saw nothing finite).
    pub fn chan_max_abs(&self) -> Vec<f32> {
        self.chan_min
            .iter()
            .zip(&self.chan_max)
            .map(|(lo, hi)| {
                let m = lo.abs().max(hi.abs());
                if m.is_finite() { m } else { 0.0 }
            })
            .collect()
    }

    /// The statistics of `x[.., k] / s[k]` (what a layer with per-channel smoothing factors `s`,
    /// all > 0, quantises): exact extremes from the per-channel ones, the kept values divided.
    pub fn smoothed(&self, s: &[f32]) -> TensorStats {
        let f = |c: usize| s.get(c).copied().unwrap_or(1.0);
        let mut out = self.clone();
        if self.count == 0 {
            return out;
        }
        for (v, &c) in out.vals.iter_mut().zip(&self.chans) {
            *v /= f(c as usize);
        }
        for c in 0..out.chan_min.len() {
            if out.chan_min[c].is_finite() {
                out.chan_min[c] /= f(c);
                out.chan_max[c] /= f(c);
            }
        }
        out.min = out.chan_min.iter().copied().fold(f32::INFINITY, f32::min);
        out.max = out
            .chan_max
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        out
    }

    /// `max |x|`.
    pub fn max_abs(&self) -> f32 {
        if self.count == 0 {
            0.0
        } else {
            self.min.abs().max(self.max.abs())
        }
    }

    /// The kept values, decimated to at most [`MSE_SAMPLE`] for the MSE searches.
    fn mse_sample(&self) -> Vec<f32> {
        let step = self.vals.len().div_ceil(MSE_SAMPLE).max(1);
        self.vals.iter().copied().step_by(step).collect()
    }

    /// The symmetric clipping range `c` (the activation scale is `c / 127`) that `method` picks.
    pub fn clip(&self, method: Method) -> f32 {
        let max_abs = self.max_abs();
        if self.vals.is_empty() || max_abs == 0.0 {
            return max_abs;
        }
        match method {
            Method::MinMax => max_abs,
            Method::Percentile(p) => {
                let mut v: Vec<f32> = self.vals.iter().map(|x| x.abs()).collect();
                v.sort_by(f32::total_cmp);
                percentile(&v, p).max(max_abs * 1e-6)
            }
            Method::Mse => {
                let sample: Vec<f32> = self.mse_sample().iter().map(|x| x.abs()).collect();
                let mut best = (f64::INFINITY, max_abs);
                for i in 1..=MSE_STEPS {
                    let c = max_abs * i as f32 / MSE_STEPS as f32;
                    let err = clip_error(&sample, c);
                    // Ties go to the larger range (later candidates replace only when better).
                    if err < best.0 {
                        best = (err, c);
                    }
                }
                best.1
            }
        }
    }

    /// The asymmetric range `[lo, hi]` (`lo ≤ 0 ≤ hi`) that `method` picks: min and max, the
    /// `100 - P` and `P` percentiles of the signed values, or the range minimising the squared
    /// error of [`ActQuant::asymmetric`] (each end searched over `ASYM_STEPS` fractions of
    /// the observed one, upper end, then lower, then upper again).
    pub fn range(&self, method: Method) -> (f32, f32) {
        if self.vals.is_empty() {
            return (0.0, 0.0);
        }
        let (lo0, hi0) = (self.min.min(0.0), self.max.max(0.0));
        match method {
            Method::MinMax => (lo0, hi0),
            Method::Percentile(p) => {
                let mut v = self.vals.clone();
                v.sort_by(f32::total_cmp);
                let hi = percentile(&v, p).max(0.0);
                let lo = percentile(&v, 100.0 - p).min(0.0);
                (lo, hi)
            }
            Method::Mse => {
                let sample = self.mse_sample();
                let err = |lo: f32, hi: f32| {
                    let q = ActQuant::asymmetric(lo, hi);
                    quant_error(&sample, q.scale, q.zero_point)
                };
                let search = |fixed: f32, end: f32, upper: bool| -> f32 {
                    if end == 0.0 {
                        return 0.0;
                    }
                    let mut best = (f64::INFINITY, end);
                    for i in 1..=ASYM_STEPS {
                        let c = end * i as f32 / ASYM_STEPS as f32;
                        let e = if upper { err(fixed, c) } else { err(c, fixed) };
                        // Ties go to the wider range.
                        if e <= best.0 {
                            best = (e, c);
                        }
                    }
                    best.1
                };
                let hi = search(lo0, hi0, true);
                let lo = search(hi, lo0, false);
                let hi = search(lo, hi0, true);
                (lo, hi)
            }
        }
    }
}

/// The value at percentile `p` (0..=100) of sorted `v` (not empty).
fn percentile(v: &[f32], p: f32) -> f32 {
    let p = f64::from(p).clamp(0.0, 100.0) / 100.0;
    let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

/// Σ (|x| - dequant(quant(|x|)))² for a symmetric int8 grid with range `c`.
fn clip_error(abs: &[f32], c: f32) -> f64 {
    let s = f64::from(c) / 127.0;
    abs.iter()
        .map(|&a| {
            let a = f64::from(a);
            let q = (a / s).round().min(127.0);
            let e = a - q * s;
            e * e
        })
        .sum()
}

/// Σ (x - (q - zp) · s)² with `q = clamp(round(x / s) + zp, -128, 127)`.
fn quant_error(v: &[f32], scale: f32, zp: i8) -> f64 {
    let (s, z) = (f64::from(scale), f64::from(zp));
    v.iter()
        .map(|&x| {
            let x = f64::from(x);
            let q = ((x / s).round() + z).clamp(-128.0, 127.0);
            let e = x - (q - z) * s;
            e * e
        })
        .sum()
}

/// Runs `g` on every sample and returns the statistics of each value in `targets` (graph
/// inputs or node outputs, f32). `progress` is called after each sample.
pub fn collect(
    g: &Graph,
    set: &CalibSet,
    targets: &[ValueId],
    mut progress: impl FnMut(usize),
) -> Result<Vec<TensorStats>> {
    let interp = Interpreter::new(g)?;
    let slot: HashMap<ValueId, usize> = targets.iter().enumerate().map(|(i, &v)| (v, i)).collect();
    let mut stats = vec![TensorStats::default(); targets.len()];
    let mut first_err: Option<String> = None;
    for (si, sample) in set.samples.iter().enumerate() {
        for (&id, t) in g.inputs.iter().zip(sample) {
            if let Some(&i) = slot.get(&id) {
                add(&mut stats[i], t, &mut first_err, &g.values[id].name);
            }
        }
        interp
            .run_traced(sample, |id, t| {
                if let Some(&i) = slot.get(&id) {
                    add(&mut stats[i], t, &mut first_err, &g.values[id].name);
                }
            })
            .map_err(|e| Error::Model {
                model: set.source.clone(),
                msg: format!("calibration sample {si}: {e}"),
            })?;
        progress(si + 1);
    }
    if let Some(msg) = first_err {
        return Err(Error::Model {
            model: g.source.clone(),
            msg,
        });
    }
    Ok(stats)
}

fn add(s: &mut TensorStats, t: &Tensor, err: &mut Option<String>, name: &str) {
    match t.view::<f32>() {
        Ok(v) => s.add(v, t.shape().last().copied().unwrap_or(1)),
        Err(e) => {
            err.get_or_insert_with(|| format!("calibrated tensor '{name}': {e}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(v: &[f32]) -> TensorStats {
        let mut s = TensorStats::default();
        s.add(v, 1);
        s
    }

    #[test]
    fn methods_pick_ranges() {
        // 999 values in [-1, 1] and one outlier at 50.
        let mut v: Vec<f32> = (0..999).map(|i| (i as f32 / 499.0) - 1.0).collect();
        v.push(50.0);
        let s = stats(&v);
        assert_eq!(s.clip(Method::MinMax), 50.0);
        let p = s.clip(Method::Percentile(99.0));
        assert!((0.95..=1.0).contains(&p), "{p}");
        // With one far outlier the squared error of clipping it outweighs the finer grid for
        // the rest: the MSE range is the one of the candidates with the least error, which
        // here is the full range.
        let m = s.clip(Method::Mse);
        let abs: Vec<f32> = v.iter().map(|x| x.abs()).collect();
        assert!(m > 0.0 && m <= 50.0, "{m}");
        assert!(
            clip_error(&abs, m) <= clip_error(&abs, p),
            "{m} vs percentile {p}"
        );
        assert!(clip_error(&abs, m) <= clip_error(&abs, 25.0), "{m}");
        // A wide bulk with a thin tail: clipping the tail wins.
        let mut tail: Vec<f32> = (0..20_000)
            .map(|i| (i % 2000) as f32 / 1000.0 - 1.0)
            .collect();
        tail.extend([1.3f32, -1.25, 1.2]);
        let t = stats(&tail).clip(Method::Mse);
        assert!((1.0..1.3).contains(&t), "{t}");
        assert_eq!(stats(&[0.0; 4]).clip(Method::Mse), 0.0);
    }

    #[test]
    fn asymmetric_parameters_cover_the_range_and_represent_zero() {
        // GELU-like: [-0.17, 3].
        let q = ActQuant::asymmetric(-0.17, 3.0);
        assert!((q.scale - 3.17 / 255.0).abs() < 1e-7, "{q:?}");
        // 0 maps to the zero point exactly, both ends stay inside -128..=127.
        assert_eq!(quant_value(0.0, q), q.zero_point as i32);
        assert_eq!(quant_value(-0.17, q), -128);
        assert_eq!(quant_value(3.0, q), 127);
        // A positive-only range starts at 0; a negative-only one ends at 0.
        let p = ActQuant::asymmetric(0.5, 2.0);
        assert_eq!((p.lo, p.zero_point), (0.0, -128));
        let n = ActQuant::asymmetric(-2.0, -0.5);
        assert_eq!((n.hi, n.zero_point), (0.0, 127));
        // Nothing seen: scale 1, zero point 0.
        assert_eq!(ActQuant::asymmetric(0.0, 0.0), ActQuant::symmetric(0.0));
        assert_eq!(ActQuant::symmetric(0.0).scale, 1.0);
    }

    fn quant_value(x: f32, q: ActQuant) -> i32 {
        crate::ops::qlinear::quantize_value(x, q.scale, q.zero_point) as i32
    }

    #[test]
    fn asymmetric_ranges_per_method() {
        // One-sided: 10,000 values in [-0.1, 2] (uniform) and one outlier at 10.
        let mut v: Vec<f32> = (0..10_000)
            .map(|i| -0.1 + 2.1 * i as f32 / 9_999.0)
            .collect();
        v.push(10.0);
        let s = stats(&v);
        assert_eq!(s.range(Method::MinMax), (-0.1, 10.0));
        let (lo, hi) = s.range(Method::Percentile(99.9));
        assert!(
            (-0.1..-0.09).contains(&lo) && (1.99..=2.0).contains(&hi),
            "{lo} {hi}"
        );
        let (lo, hi) = s.range(Method::Mse);
        assert!((-0.1..0.0).contains(&lo), "{lo}");
        // The MSE range is at least as good as min-max and as the percentile range.
        let err = |(lo, hi): (f32, f32)| {
            let q = ActQuant::asymmetric(lo, hi);
            quant_error(&v, q.scale, q.zero_point)
        };
        assert!(err((lo, hi)) <= err((-0.1, 10.0)), "{hi}");
        assert!(
            err((lo, hi)) <= err(s.range(Method::Percentile(99.9))) * 1.01,
            "{hi}"
        );
        // An asymmetric grid on a one-sided input beats the symmetric one of the same method.
        let c = s.clip(Method::Mse);
        let sym = quant_error(&v, c / 127.0, 0);
        assert!(err((lo, hi)) < sym, "{} vs {sym}", err((lo, hi)));
        assert_eq!(stats(&[0.0; 4]).range(Method::Mse), (0.0, 0.0));
        assert_eq!(TensorStats::default().range(Method::Mse), (0.0, 0.0));
    }

    #[test]
    fn decimation_keeps_extremes() {
        let mut s = TensorStats::default();
        let v: Vec<f32> = (0..3 * KEEP).map(|i| (i % 1000) as f32).collect();
        s.add(&v, 1);
        s.add(&[-2000.0], 1);
        assert!(s.vals.len() < KEEP);
        assert_eq!(s.max_abs(), 2000.0);
        assert_eq!(s.count, 3 * KEEP as u64 + 1);
    }
}
