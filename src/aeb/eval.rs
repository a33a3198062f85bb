//! TP score and FP rate of an [`IntentModel`] under a set of trigger [`Policy`]s.

use indicatif::ProgressBar;

use super::collision::{Footprint, trajectory_collides};
use super::policy::Policy;
use super::scenario::{AebSet, Kind};
use crate::types::{Distribution, IntentModel, MAX_K};

/// Triggers up to this long after the expert's brake time still score 1 (s).
pub const LATE_GRACE_S: f32 = 0.5;
/// A trigger this much earlier than the expert scores 0 (s).
pub const EARLY_SPAN_S: f32 = 1.0;
/// Tolerance on timestamp comparisons (timestamps are 0.01 s ticks stored as f32).
const TIME_EPS: f32 = 1e-3;

/// The score of one TP scenario whose first trigger is at `trigger` (scenario time; `None`:
/// never), with the expert braking at `expert` and the collision at `collision`.
///
/// With `T` the time-to-collision at the trigger and `T_e = collision − expert`:
/// 0 for no trigger or `T ≤ 0`; 1 for `T_e − LATE_GRACE_S ≤ T ≤ T_e`; rising linearly from 0
/// at `T = 0` to 1 at `T_e − LATE_GRACE_S` (late: less room to brake); falling linearly from 1
/// at `T_e` to 0 at `T_e + EARLY_SPAN_S` (early: braking where an attentive driver would not).
pub fn tp_score(trigger: Option<f32>, expert: f32, collision: f32) -> f32 {
    let Some(t) = trigger else { return 0.0 };
    if !(t.is_finite() && expert.is_finite() && collision.is_finite()) {
        return 0.0;
    }
    let ttc = collision - t;
    let te = collision - expert;
    let full_from = (te - LATE_GRACE_S).max(0.0);
    if ttc <= TIME_EPS {
        0.0
    } else if ttc > te + TIME_EPS {
        (1.0 - (ttc - te) / EARLY_SPAN_S).max(0.0)
    } else if ttc + TIME_EPS >= full_from {
        1.0
    } else {
        ttc / full_from
    }
}

/// One policy's result on both sets.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub policy: Policy,
    /// Sum of the per-scenario scores.
    pub tp_score_sum: f64,
    /// TP scenarios that triggered before the collision.
    pub tp_triggered: usize,
    pub tp_scenarios: usize,
    pub fp_triggers: usize,
    pub fp_samples: usize,
    /// Per kind: (kind, score sum or trigger count, scenarios or samples).
    pub by_kind: Vec<(Kind, f64, usize)>,
    /// Per sample, whether the policy fired: the TP set's timestamps in file order, then the
    /// FP samples.
    pub fired: Vec<bool>,
    /// Per TP scenario, the time of its first trigger (`None`: never).
    pub first_trigger: Vec<Option<f32>>,
}

/// Where two evaluations of the same sets (e.g. the f32 and int8 builds) decide differently.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Flips {
    /// TP timestamps on which one fired and the other did not.
    pub tp_timestamps: usize,
    /// TP scenarios whose first trigger moved (or appeared, or vanished).
    pub tp_scenarios: usize,
    /// FP samples on which one fired and the other did not.
    pub fp_samples: usize,
}

impl Flips {
    /// Compares two outcomes of one policy on the same sets. `None` when they are not
    /// comparable (different sets).
    pub fn between(a: &Outcome, b: &Outcome) -> Option<Self> {
        if a.fired.len() != b.fired.len()
            || a.first_trigger.len() != b.first_trigger.len()
            || a.fp_samples != b.fp_samples
        {
            return None;
        }
        let n_tp = a.fired.len() - a.fp_samples;
        let differ = |x: &[bool], y: &[bool]| x.iter().zip(y).filter(|(p, q)| p != q).count();
        Some(Self {
            tp_timestamps: differ(&a.fired[..n_tp], &b.fired[..n_tp]),
            tp_scenarios: a
                .first_trigger
                .iter()
                .zip(&b.first_trigger)
                .filter(|(p, q)| p != q)
                .count(),
            fp_samples: differ(&a.fired[n_tp..], &b.fired[n_tp..]),
        })
    }
}

impl Outcome {
    /// Mean TP score in percent (0 for an empty set).
    pub fn tp_score_pct(&self) -> f64 {
        pct(self.tp_score_sum, self.tp_scenarios)
    }

    /// Share of FP samples that triggered, in percent (0 for an empty set).
    pub fn fp_rate_pct(&self) -> f64 {
        pct(self.fp_triggers as f64, self.fp_samples)
    }

    /// Per kind in the sets: (kind, TP score % for a TP kind or FP rate % for an FP kind,
    /// scenarios or samples).
    pub fn by_kind_pct(&self) -> impl Iterator<Item = (Kind, f64, usize)> + '_ {
        self.by_kind
            .iter()
            .map(|&(kind, x, n)| (kind, pct(x, n), n))
    }
}

fn pct(x: f64, n: usize) -> f64 {
    if n == 0 { 0.0 } else { 100.0 * x / n as f64 }
}

fn bump(by_kind: &mut Vec<(Kind, f64, usize)>, kind: Kind, x: f64) {
    match by_kind.iter_mut().find(|e| e.0 == kind) {
        Some(e) => {
            e.1 += x;
            e.2 += 1;
        }
        None => by_kind.push((kind, x, 1)),
    }
}

/// Which candidates of `k` collide for one sample; writes the flags and weights.
fn query(
    model: &mut dyn IntentModel,
    k: usize,
    sample: &super::scenario::Sample,
    dist: &mut Distribution,
    collides: &mut Vec<bool>,
    weights: &mut Vec<f32>,
) {
    *dist = Distribution::default();
    model.predict(&sample.history, k, dist);
    let n = dist.len.min(k).min(MAX_K);
    let fp = Footprint::of(sample.history.vehicle_type);
    collides.clear();
    weights.clear();
    // Indexing up to `n` (not `candidates()`) keeps a model reporting `len > MAX_K` harmless.
    for (traj, &w) in dist.trajectories.iter().zip(&dist.weights).take(n) {
        collides.push(trajectory_collides(traj, &fp, &sample.obstacles));
        weights.push(w);
    }
}

/// Whether each policy fires, for the samples `range` of the TP samples followed by the FP
/// samples: `policies.len()` flags per sample, in order. A TP sample naming no scenario of
/// its set is not queried and fires nothing.
fn decide(
    model: &mut dyn IntentModel,
    k: usize,
    tp: &AebSet,
    fp: &AebSet,
    policies: &[Policy],
    range: std::ops::Range<usize>,
    progress: Option<&ProgressBar>,
) -> Vec<bool> {
    let mut dist = Distribution::default();
    let (mut collides, mut weights) = (vec![], vec![]);
    let mut out = Vec::with_capacity(range.len() * policies.len());
    for i in range {
        let Some(s) = tp
            .samples
            .get(i)
            .or_else(|| fp.samples.get(i - tp.samples.len()))
        else {
            break;
        };
        if i < tp.samples.len() && s.scenario as usize >= tp.scenarios.len() {
            out.extend(policies.iter().map(|_| false));
        } else {
            query(model, k, s, &mut dist, &mut collides, &mut weights);
            out.extend(policies.iter().map(|p| p.fires(&collides, &weights)));
        }
        if let Some(pb) = progress {
            pb.inc(1);
        }
    }
    out
}

/// Evaluates `model` with `k` candidates on the TP and FP sets under every policy.
///
/// A TP scenario triggers at its first timestamp (in time order) where the policy fires; its
/// score is [`tp_score`]. An FP sample counts when the policy fires on it.
pub fn evaluate(
    model: &mut dyn IntentModel,
    k: usize,
    tp: &AebSet,
    fp: &AebSet,
    policies: &[Policy],
    progress: Option<&ProgressBar>,
) -> Vec<Outcome> {
    let n = tp.samples.len() + fp.samples.len();
    let fired = decide(model, k, tp, fp, policies, 0..n, progress);
    outcomes(tp, fp, policies, &fired)
}

/// [`evaluate`] on up to `threads` threads, each with its own model from `make` and a
/// contiguous block of the samples. A model's prediction depends only on the history (each
/// of ours resets its state and seed on every call), so the outcomes are those of
/// [`evaluate`] on any thread count.
pub fn evaluate_on(
    make: &(dyn Fn() -> Box<dyn IntentModel> + Sync),
    k: usize,
    tp: &AebSet,
    fp: &AebSet,
    policies: &[Policy],
    threads: usize,
    progress: Option<&ProgressBar>,
) -> Vec<Outcome> {
    let n = tp.samples.len() + fp.samples.len();
    let fired = crate::par::par_blocks(n, threads, |range| {
        decide(make().as_mut(), k, tp, fp, policies, range, progress)
    });
    outcomes(tp, fp, policies, &fired)
}

/// The outcomes from the flags of [`decide`] over all samples.
fn outcomes(tp: &AebSet, fp: &AebSet, policies: &[Policy], fired: &[bool]) -> Vec<Outcome> {
    let np = policies.len().max(1);
    let (tp_flags, fp_flags) = fired.split_at((tp.samples.len() * policies.len()).min(fired.len()));
    let mut out: Vec<Outcome> = policies
        .iter()
        .map(|&policy| Outcome {
            policy,
            tp_score_sum: 0.0,
            tp_triggered: 0,
            tp_scenarios: tp.scenarios.len(),
            fp_triggers: 0,
            fp_samples: fp.samples.len(),
            by_kind: vec![],
            fired: Vec::with_capacity(tp.samples.len() + fp.samples.len()),
            first_trigger: vec![None; tp.scenarios.len()],
        })
        .collect();
    // Each policy's first firing time per scenario goes straight into its outcome.
    for (s, flags) in tp.samples.iter().zip(tp_flags.chunks(np)) {
        for (o, &f) in out.iter_mut().zip(flags) {
            o.fired.push(f);
            if let Some(slot) = o.first_trigger.get_mut(s.scenario as usize)
                && f
                && slot.is_none_or(|t| s.time < t)
            {
                *slot = Some(s.time);
            }
        }
    }
    for o in out.iter_mut() {
        for (sc, &trigger) in tp.scenarios.iter().zip(&o.first_trigger) {
            let score = tp_score(trigger, sc.expert_time, sc.collision_time);
            o.tp_score_sum += f64::from(score);
            if trigger.is_some_and(|t| t < sc.collision_time) {
                o.tp_triggered += 1;
            }
            bump(&mut o.by_kind, sc.kind, f64::from(score));
        }
    }
    for (s, flags) in fp.samples.iter().zip(fp_flags.chunks(np)) {
        for (o, &f) in out.iter_mut().zip(flags) {
            o.fired.push(f);
            o.fp_triggers += usize::from(f);
            bump(&mut o.by_kind, s.kind, f64::from(u8::from(f)));
        }
    }
    out
}

/// The calibration rule of `blind aeb calibrate`: given `(TP score %, FP rate %)` per setting
/// of a grid, ordered from the setting the model was trained with outward, the index of the
/// setting with the lowest FP rate among those whose TP score is at least `min_tp_pct`; ties go
/// to the earlier setting; a setting with a NaN score is skipped. `None` when no setting reaches
/// `min_tp_pct`.
pub fn pick_operating_point(grid: &[(f64, f64)], min_tp_pct: f64) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, &(tp, fp)) in grid.iter().enumerate() {
        if tp.is_nan() || fp.is_nan() || tp < min_tp_pct {
            continue;
        }
        if best.is_none_or(|b| fp < grid[b].1) {
            best = Some(i);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn operating_point_rule() {
        let grid = [
            (100.0, 12.0),
            (99.0, 10.0),
            (98.0, 9.0),
            (96.0, 7.0),
            (97.5, 8.0),
        ];
        assert_eq!(
            pick_operating_point(&grid, 97.5),
            Some(4),
            "lowest FP at the bound"
        );
        assert_eq!(pick_operating_point(&grid, 98.5), Some(1));
        assert_eq!(pick_operating_point(&grid, 95.0), Some(3));
        assert_eq!(pick_operating_point(&grid, 100.5), None);
        let ties = [(99.0, 8.0), (98.0, 8.0)];
        assert_eq!(
            pick_operating_point(&ties, 97.0),
            Some(0),
            "a tie keeps the earlier"
        );
        assert_eq!(
            pick_operating_point(&[(f64::NAN, 1.0), (99.0, 5.0)], 90.0),
            Some(1)
        );
        assert_eq!(pick_operating_point(&[], 0.0), None);
    }

    #[test]
    fn score_shape() {
        let (e, c) = (8.0, 10.0); // expert at TTC 2.0
        assert_eq!(tp_score(None, e, c), 0.0);
        assert_eq!(
            tp_score(Some(10.0), e, c),
            0.0,
            "at the collision is too late"
        );
        assert_eq!(tp_score(Some(10.5), e, c), 0.0, "after it");
        assert_eq!(tp_score(Some(8.0), e, c), 1.0, "with the expert");
        assert_eq!(tp_score(Some(8.5), e, c), 1.0, "within the grace");
        assert!(
            (tp_score(Some(9.25), e, c) - 0.5).abs() < 1e-5,
            "TTC 0.75 of 1.5"
        );
        assert!(
            (tp_score(Some(7.5), e, c) - 0.5).abs() < 1e-5,
            "0.5 s early"
        );
        assert_eq!(tp_score(Some(7.0), e, c), 0.0, "a full second early");
        assert_eq!(tp_score(Some(3.0), e, c), 0.0);
        assert_eq!(tp_score(Some(f32::NAN), e, c), 0.0);
        // Rounding of tick times does not cost the full score.
        assert_eq!(tp_score(Some(7.9999), e, c), 1.0);
    }
}
