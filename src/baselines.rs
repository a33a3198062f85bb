//! CTRV and k-CTRV baselines: kinematic extrapolations of the last history state.
//!
//! Both read speed and curvature "now" (the last history sample, after
//! [`predictor::sanitize`](crate::predictor::sanitize)) and roll them out with
//! [`kinematics::integrate`] at constant speed.
//!
//! - [`Ctrv`] (`"ctrv"`): one candidate at constant speed and curvature, weight 1, whatever
//!   `k` (≥ 1) asks for: CTRV is a single hypothesis, so its top-k metrics equal its top-1.
//! - [`KCtrv`] (`"k-ctrv"`): `k` candidates at constant speed; curvature κ₀ + offset with the
//!   offsets 0, +δ, −δ, +2δ, −2δ, … and δ = 0.08 / ⌈(k−1)/2⌉, so the last candidate reaches
//!   ±0.08 1/m. For k = 5: δ = 0.04, offsets 0, +0.04, −0.04, +0.08, −0.08. For k = 10:
//!   δ = 0.016, offsets 0, ±0.016, ±0.032, ±0.048, ±0.064, then +0.08 (the tenth candidate;
//!   −0.08 would be the eleventh). k = 1 is CTRV. Weights are uniform, 1/k.

use crate::kinematics;
use crate::predictor::sanitize;
use crate::types::{Distribution, History, IntentModel, MAX_K, STEPS};

/// The largest curvature offset of [`KCtrv`] (1/m).
pub const KCTRV_MAX_OFFSET: f32 = 0.08;

/// Speed and curvature now, sanitized.
fn now_state(history: &History) -> (f32, f32) {
    let (h, _) = sanitize(history);
    (*h.speed.last().unwrap(), *h.curvature.last().unwrap())
}

/// Constant speed and curvature from the last history state.
#[derive(Clone, Copy, Debug, Default)]
pub struct Ctrv;

impl IntentModel for Ctrv {
    fn name(&self) -> &'static str {
        "ctrv"
    }

    fn predict(&mut self, history: &History, k: usize, out: &mut Distribution) {
        if k == 0 {
            out.len = 0;
            return;
        }
        let (v, c) = now_state(history);
        kinematics::integrate(&[v; STEPS], &[c; STEPS], &mut out.trajectories[0]);
        out.weights[0] = 1.0;
        out.len = 1;
    }
}

/// The curvature offset of candidate `i` of `k` (see the module docs).
pub fn kctrv_offset(i: usize, k: usize) -> f32 {
    if i == 0 || k < 2 {
        return 0.0;
    }
    let levels = (k - 1).div_ceil(2);
    let delta = KCTRV_MAX_OFFSET / levels as f32;
    let level = i.div_ceil(2) as f32;
    if i % 2 == 1 {
        level * delta
    } else {
        -level * delta
    }
}

/// Constant speed with symmetric curvature offsets around the measured curvature.
#[derive(Clone, Copy, Debug, Default)]
pub struct KCtrv;

impl IntentModel for KCtrv {
    fn name(&self) -> &'static str {
        "k-ctrv"
    }

    fn predict(&mut self, history: &History, k: usize, out: &mut Distribution) {
        let k = k.min(MAX_K);
        let (v, c) = now_state(history);
        for i in 0..k {
            let kappa = c + kctrv_offset(i, k);
            kinematics::integrate(&[v; STEPS], &[kappa; STEPS], &mut out.trajectories[i]);
            out.weights[i] = 1.0 / k as f32;
        }
        out.len = k;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_for_5_and_10() {
        let o5: Vec<f32> = (0..5).map(|i| kctrv_offset(i, 5)).collect();
        assert_eq!(o5, [0.0, 0.04, -0.04, 0.08, -0.08]);
        let o10: Vec<f32> = (0..10).map(|i| kctrv_offset(i, 10)).collect();
        let want = [
            0.0, 0.016, -0.016, 0.032, -0.032, 0.048, -0.048, 0.064, -0.064, 0.08,
        ];
        for (a, b) in o10.iter().zip(want) {
            assert!((a - b).abs() < 1e-7, "{o10:?}");
        }
        assert_eq!(kctrv_offset(1, 2), 0.08);
        assert_eq!(kctrv_offset(0, 1), 0.0);
    }

    #[test]
    fn ctrv_is_one_constant_arc() {
        let mut h = History {
            speed: [10.0; 12],
            ..Default::default()
        };
        h.curvature[11] = 0.02;
        let mut d = Distribution::default();
        Ctrv.predict(&h, 10, &mut d);
        assert_eq!(d.len, 1);
        assert_eq!(d.weights[0], 1.0);
        let mut want = [[0.0; 2]; STEPS];
        kinematics::integrate(&[10.0; STEPS], &[0.02; STEPS], &mut want);
        assert_eq!(d.trajectories[0], want);
        Ctrv.predict(&h, 0, &mut d);
        assert_eq!(d.len, 0);
    }

    #[test]
    fn kctrv_first_is_ctrv_and_spreads_left_then_right() {
        let h = History {
            speed: [8.0; 12],
            ..Default::default()
        };
        let (mut a, mut b) = (Distribution::default(), Distribution::default());
        Ctrv.predict(&h, 1, &mut a);
        KCtrv.predict(&h, 5, &mut b);
        assert_eq!(b.len, 5);
        assert_eq!(a.trajectories[0], b.trajectories[0]);
        assert!(b.trajectories[1][9][1] > 0.0 && b.trajectories[2][9][1] < 0.0);
        assert!((b.trajectories[3][9][1] + b.trajectories[4][9][1]).abs() < 1e-4);
        assert!(b.weights[..5].iter().all(|&w| w == 0.2));
        KCtrv.predict(&h, 50, &mut b);
        assert_eq!(b.len, MAX_K);
    }
}
