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

/// What calibration saw of one tensor.
#[derive(Clone, Debug, Default)]
pub struct TensorStats {
    pub min: f32,
    pub max: f32,
    /// Elements seen.
    pub count: u64,
    /// |x| of every `stride`-th element seen, at most [`KEEP`].
    abs: Vec<f32>,
    stride: u64,
    /// Non-finite elements seen.
    pub non_finite: u64,
}

impl TensorStats {
    fn add(&mut self, v: &[f32]) {
        if self.count == 0 {
            self.min = f32::INFINITY;
            self.max = f32::NEG_INFINITY;
            self.stride = 1;
        }
        for &x in v {
            if !x.is_finite() {
                self.non_finite += 1;
                continue;
            }
            self.min = self.min.min(x);
            self.max = self.max.max(x);
            if self.count.is_multiple_of(self.stride) {
                self.abs.push(x.abs());
                if self.abs.len() >= KEEP {
                    // Keep every other value and halve the rate from now on.
                    let kept: Vec<f32> = self.abs.iter().copied().step_by(2).collect();
                    self.abs = kept;
                    self.stride *= 2;
                }
            }
            self.count += 1;
        }
    }

    /// `max |x|`.
    pub fn max_abs(&self) -> f32 {
        if self.count == 0 {
            0.0
        } else {
            self.min.abs().max(self.max.abs())
        }
    }

    /// The clipping range `c` (the activation scale is `c / 127`) that `method` picks.
    pub fn clip(&self, method: Method) -> f32 {
        let max_abs = self.max_abs();
        if self.abs.is_empty() || max_abs == 0.0 {
            return max_abs;
        }
        match method {
            Method::MinMax => max_abs,
            Method::Percentile(p) => {
                let mut v = self.abs.clone();
                v.sort_by(f32::total_cmp);
                let p = f64::from(p).clamp(0.0, 100.0) / 100.0;
                let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
                v[i].max(max_abs * 1e-6)
            }
            Method::Mse => {
                let step = self.abs.len().div_ceil(MSE_SAMPLE).max(1);
                let sample: Vec<f32> = self.abs.iter().copied().step_by(step).collect();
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
        Ok(v) => s.add(v),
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
        s.add(v);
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
    fn decimation_keeps_extremes() {
        let mut s = TensorStats::default();
        let v: Vec<f32> = (0..3 * KEEP).map(|i| (i % 1000) as f32).collect();
        s.add(&v);
        s.add(&[-2000.0]);
        assert!(s.abs.len() < KEEP);
        assert_eq!(s.max_abs(), 2000.0);
        assert_eq!(s.count, 3 * KEEP as u64 + 1);
    }
}
