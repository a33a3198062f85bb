//! Open-loop metrics: top-k minADE, minFDE, miss rate.
//!
//! For one window and the first `k` candidates of a [`Distribution`]:
//!
//! - each candidate's ADE is the mean L2 distance over the 10 waypoints, its FDE the distance
//!   at the last waypoint (2.0 s);
//! - **minADE / minFDE** are the ADE and FDE *of one candidate*, the one with the lowest ADE
//!   ("the candidate with the lowest trajectory error"; the first such on a tie). minFDE is
//!   therefore not the smallest FDE over candidates;
//! - a **miss** is a window where no candidate's last waypoint lies within
//!   [`MISS_THRESHOLD_M`] (2 m, inclusive) of the truth's. This is over all `k` candidates,
//!   independent of which one minADE picked.
//!
//! [`Accumulator`] averages these over windows; the miss rate is a fraction in [0, 1].

use crate::types::{Distribution, STEPS, Trajectory};

/// A final waypoint within this distance (m) of the truth's is a hit.
pub const MISS_THRESHOLD_M: f64 = 2.0;

/// Displacement errors of one candidate, in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Displacement {
    /// Mean L2 error over the waypoints.
    pub ade: f64,
    /// L2 error at the last waypoint.
    pub fde: f64,
}

/// ADE and FDE of `pred` against `truth` (f64 arithmetic).
pub fn displacement(pred: &Trajectory, truth: &Trajectory) -> Displacement {
    let mut sum = 0.0;
    let mut last = 0.0;
    for (p, t) in pred.iter().zip(truth.iter()) {
        let dx = f64::from(p[0]) - f64::from(t[0]);
        let dy = f64::from(p[1]) - f64::from(t[1]);
        last = dx.hypot(dy);
        sum += last;
    }
    Displacement {
        ade: sum / STEPS as f64,
        fde: last,
    }
}

/// Top-k metrics of one window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WindowMetrics {
    /// ADE of the lowest-ADE candidate (m).
    pub ade: f64,
    /// FDE of that same candidate (m).
    pub fde: f64,
    /// Index of that candidate.
    pub best: usize,
    /// No candidate ends within [`MISS_THRESHOLD_M`].
    pub miss: bool,
}

/// Top-k metrics of the first `min(k, dist.len)` candidates; `None` when that is none.
/// A non-finite candidate error counts as worse than any finite one.
pub fn top_k(dist: &Distribution, k: usize, truth: &Trajectory) -> Option<WindowMetrics> {
    let n = k.min(dist.len);
    let mut best: Option<(usize, Displacement)> = None;
    let mut miss = true;
    for (i, traj) in dist.trajectories[..n].iter().enumerate() {
        let d = displacement(traj, truth);
        if d.fde <= MISS_THRESHOLD_M {
            miss = false;
        }
        let better = match best {
            None => true,
            Some((_, b)) => d.ade < b.ade || (!b.ade.is_finite() && d.ade.is_finite()),
        };
        if better {
            best = Some((i, d));
        }
    }
    best.map(|(i, d)| WindowMetrics {
        ade: d.ade,
        fde: d.fde,
        best: i,
        miss,
    })
}

/// Running means of [`WindowMetrics`] for one (dataset, subset, method, k).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Accumulator {
    pub windows: u64,
    pub sum_ade: f64,
    pub sum_fde: f64,
    pub misses: u64,
}

impl Accumulator {
    pub fn add(&mut self, m: &WindowMetrics) {
        self.windows += 1;
        self.sum_ade += m.ade;
        self.sum_fde += m.fde;
        self.misses += u64::from(m.miss);
    }

    /// Mean minADE (m); NaN with no windows.
    pub fn ade(&self) -> f64 {
        self.sum_ade / self.windows as f64
    }

    /// Mean minFDE (m); NaN with no windows.
    pub fn fde(&self) -> f64 {
        self.sum_fde / self.windows as f64
    }

    /// Fraction of windows missed, in [0, 1]; NaN with no windows.
    pub fn miss_rate(&self) -> f64 {
        self.misses as f64 / self.windows as f64
    }

    pub fn merge(&mut self, other: &Self) {
        self.windows += other.windows;
        self.sum_ade += other.sum_ade;
        self.sum_fde += other.sum_fde;
        self.misses += other.misses;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(step: f32, y: f32) -> Trajectory {
        let mut t = [[0.0; 2]; STEPS];
        for (j, p) in t.iter_mut().enumerate() {
            *p = [step * (j + 1) as f32, y];
        }
        t
    }

    fn dist(ts: &[Trajectory]) -> Distribution {
        let mut d = Distribution::default();
        for (i, t) in ts.iter().enumerate() {
            d.trajectories[i] = *t;
            d.weights[i] = 1.0 / ts.len() as f32;
        }
        d.len = ts.len();
        d
    }

    #[test]
    fn constant_offset_gives_equal_ade_and_fde() {
        let d = displacement(&line(1.0, 3.0), &line(1.0, 0.0));
        assert_eq!(d, Displacement { ade: 3.0, fde: 3.0 });
    }

    #[test]
    fn speed_error_grows_linearly() {
        // Errors 0.5, 1.0, …, 5.0: mean 2.75, last 5.
        let d = displacement(&line(1.5, 0.0), &line(1.0, 0.0));
        assert!(
            (d.ade - 2.75).abs() < 1e-9 && (d.fde - 5.0).abs() < 1e-9,
            "{d:?}"
        );
    }

    #[test]
    fn best_candidate_by_ade_and_its_fde() {
        let truth = line(1.0, 0.0);
        // A: ADE 2.75, FDE 5 (too fast). B: ADE 2.5, FDE 2.5 (constant lateral offset).
        // C: ADE 3, FDE 1.9 (lowest FDE, but not the lowest ADE).
        let mut c = line(1.0, 0.0);
        for (j, p) in c.iter_mut().enumerate() {
            p[1] = if j == 9 { 1.9 } else { (30.0 - 1.9) / 9.0 };
        }
        let d = dist(&[line(1.5, 0.0), line(1.0, 2.5), c]);
        let m1 = top_k(&d, 1, &truth).unwrap();
        assert_eq!((m1.best, m1.miss), (0, true));
        assert!((m1.ade - 2.75).abs() < 1e-9 && (m1.fde - 5.0).abs() < 1e-9);
        let m2 = top_k(&d, 2, &truth).unwrap();
        assert_eq!((m2.best, m2.ade, m2.fde, m2.miss), (1, 2.5, 2.5, true));
        let m3 = top_k(&d, 3, &truth).unwrap();
        // C's ADE is 3 > 2.5: B stays the pick, but C's end is within 2 m: a hit.
        assert!((displacement(&c, &truth).ade - 3.0).abs() < 1e-6);
        assert_eq!((m3.best, m3.ade, m3.fde, m3.miss), (1, 2.5, 2.5, false));
        // k beyond len uses what is there.
        assert_eq!(top_k(&d, 10, &truth), Some(m3));
        assert_eq!(top_k(&d, 0, &truth), None);
    }

    #[test]
    fn threshold_is_inclusive() {
        let truth = line(1.0, 0.0);
        assert!(!top_k(&dist(&[line(1.0, 2.0)]), 1, &truth).unwrap().miss);
        assert!(top_k(&dist(&[line(1.0, 2.01)]), 1, &truth).unwrap().miss);
    }

    #[test]
    fn nan_candidate_never_wins() {
        let truth = line(1.0, 0.0);
        let mut bad = line(1.0, 0.0);
        bad[3][0] = f32::NAN;
        let m = top_k(&dist(&[bad, line(1.0, 1.0)]), 2, &truth).unwrap();
        assert_eq!((m.best, m.ade), (1, 1.0));
    }

    #[test]
    fn accumulator_means() {
        let mut a = Accumulator::default();
        a.add(&WindowMetrics {
            ade: 1.0,
            fde: 2.0,
            best: 0,
            miss: false,
        });
        a.add(&WindowMetrics {
            ade: 3.0,
            fde: 4.0,
            best: 0,
            miss: true,
        });
        assert_eq!((a.ade(), a.fde(), a.miss_rate()), (2.0, 3.0, 0.5));
        let mut b = Accumulator::default();
        b.merge(&a);
        assert_eq!(a, b);
        assert!(Accumulator::default().ade().is_nan());
    }
}
