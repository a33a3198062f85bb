//! `blindc compare`: what int8 costs. Runs the f32 and the int8 graphs (both optimised; the
//! int8 one quantised) through the reference interpreter — generated code equals the
//! interpreter bit for bit, see `tests/quant.rs` — on an evaluation set and measures:
//!
//! - per graph output: max |Δ|, RMS of Δ and cosine similarity against f32 (floats), or the
//!   fraction of equal elements (integers);
//! - per layer: f32 and int8 activations matched tensor by tensor (the rewrite keeps value ids),
//!   cosine over the whole set, in execution order: where divergence starts;
//! - task level ([`Task`]): for the AR head the top-k mode set (the indices of its `TopK` over
//!   modes) and the speed/curvature bins of the matched modes; for the flow head the sampler's
//!   trajectories (same bases for both builds) in metres (`blind.traj_scale`); and, when the
//!   evaluation set holds the ground-truth `future`, minFDE / minADE over all K candidates of
//!   each build against it.
//!
//! A pipeline runs the encoder first; each build's heads read that build's own tokens.
//!
//! [`outcomes`] runs one build alone and can reuse the stages a configuration did not change
//! from an earlier run: what a sensitivity sweep (`super::sensitivity`) runs many times.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::codegen::sampler::{EulerGrid, Schedule};
use crate::error::{Error, Result};
use crate::interp::Interpreter;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;

use super::calib_set::Gaussian;
use super::{CalibSet, npz};

/// One graph in its two builds.
pub struct Pair {
    pub name: String,
    pub f32: Graph,
    pub int8: Graph,
    /// Match intermediate tensors by value id (true when `int8` was quantised from `f32`; false
    /// for an independently made model, e.g. onnxruntime's QDQ export).
    pub match_layers: bool,
}

/// Cosine below this marks a layer as diverging.
pub const COS_DROP: f64 = 0.999;

#[derive(Clone, Debug, Default)]
struct Acc {
    max_abs: f64,
    sq: f64,
    dot: f64,
    na: f64,
    nb: f64,
    n: u64,
    eq: u64,
}

impl Acc {
    fn add(&mut self, a: &Tensor, b: &Tensor) {
        if a.dtype() == DType::F32 {
            let (Ok(a), Ok(b)) = (a.view::<f32>(), b.view::<f32>()) else {
                return;
            };
            for (&x, &y) in a.iter().zip(b) {
                let (x, y) = (f64::from(x), f64::from(y));
                let d = (y - x).abs();
                self.max_abs = self.max_abs.max(d);
                self.sq += d * d;
                self.dot += x * y;
                self.na += x * x;
                self.nb += y * y;
                self.n += 1;
                self.eq += (x == y) as u64;
            }
        } else {
            let (a, b) = (a.to_f64_vec(), b.to_f64_vec());
            for (x, y) in a.iter().zip(&b) {
                self.n += 1;
                self.eq += (x == y) as u64;
            }
        }
    }
    fn rms(&self) -> f64 {
        (self.sq / self.n.max(1) as f64).sqrt()
    }
    fn cos(&self) -> f64 {
        if self.na == 0.0 && self.nb == 0.0 {
            1.0
        } else {
            self.dot / (self.na.sqrt() * self.nb.sqrt()).max(f64::MIN_POSITIVE)
        }
    }
    fn equal(&self) -> f64 {
        self.eq as f64 / self.n.max(1) as f64
    }
}

/// One output of one graph.
#[derive(Clone, Debug)]
pub struct OutputRow {
    pub graph: String,
    pub output: String,
    pub float: bool,
    pub max_abs: f64,
    pub rms: f64,
    pub cosine: f64,
    /// Fraction of elements equal to f32.
    pub equal: f64,
}

/// One intermediate tensor.
#[derive(Clone, Debug)]
pub struct LayerRow {
    pub graph: String,
    pub node: String,
    pub op: String,
    pub tensor: String,
    pub cosine: f64,
    pub rms: f64,
}

/// The task-level agreement of a build with f32, and both against the ground truth.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Task {
    pub samples: usize,
    /// AR head: fraction of samples whose top-k mode index set is identical.
    pub ar_mode_set: Option<f64>,
    /// AR head: fraction of samples whose bins of every mode (matched by index) are identical.
    pub ar_bins_sample: Option<f64>,
    /// AR head: fraction of equal bins (matched modes).
    pub ar_bins_elem: Option<f64>,
    /// Flow: mean / max final-waypoint shift (m) and mean shift over all waypoints (m).
    pub flow_final_mean_m: Option<f64>,
    pub flow_final_max_m: Option<f64>,
    pub flow_all_mean_m: Option<f64>,
    /// minFDE / minADE over all K candidates against the ground-truth `future`, mean over the
    /// samples that have one: (f32, int8), metres.
    pub ar_min_fde: Option<(f64, f64)>,
    pub ar_min_ade: Option<(f64, f64)>,
    pub flow_min_fde: Option<(f64, f64)>,
    pub flow_min_ade: Option<(f64, f64)>,
}

/// What an int8 build must achieve (issue D's accuracy targets).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Targets {
    /// AR: at least this fraction of samples with identical bins.
    pub ar_bins_sample: f64,
    /// Flow: at most this mean final-waypoint shift (m).
    pub flow_final_mean_m: f64,
    /// minFDE (AR and flow): at most this relative increase over f32.
    pub min_fde_rel: f64,
}

impl Default for Targets {
    fn default() -> Self {
        Targets {
            ar_bins_sample: 0.95,
            flow_final_mean_m: 0.05,
            min_fde_rel: 0.03,
        }
    }
}

/// One target against its measured value.
#[derive(Clone, Debug)]
pub struct Check {
    pub name: &'static str,
    pub value: f64,
    /// How far along the budget the value is: ≤ 1 meets the target.
    pub used: f64,
}

impl Task {
    /// `(int8 - f32) / f32` of a (f32, int8) pair.
    pub fn rel(p: Option<(f64, f64)>) -> Option<f64> {
        p.map(|(a, b)| if a > 0.0 { (b - a) / a } else { 0.0 })
    }

    /// The targets that apply (those whose metric was measured).
    pub fn checks(&self, t: &Targets) -> Vec<Check> {
        let mut v = Vec::new();
        if let Some(b) = self.ar_bins_sample {
            v.push(Check {
                name: "AR bins identical",
                value: b,
                used: (1.0 - b) / (1.0 - t.ar_bins_sample).max(1e-9),
            });
        }
        if let Some(s) = self.flow_final_mean_m {
            v.push(Check {
                name: "flow final-waypoint shift",
                value: s,
                used: s / t.flow_final_mean_m.max(1e-9),
            });
        }
        for (name, p) in [
            ("AR minFDE vs f32", self.ar_min_fde),
            ("flow minFDE vs f32", self.flow_min_fde),
        ] {
            if let Some(r) = Task::rel(p) {
                v.push(Check {
                    name,
                    value: r,
                    used: r.max(0.0) / t.min_fde_rel.max(1e-9),
                });
            }
        }
        v
    }

    /// The largest [`Check::used`]: ≤ 1 when every target holds.
    pub fn worst(&self, t: &Targets) -> f64 {
        self.checks(t).iter().map(|c| c.used).fold(0.0, f64::max)
    }

    pub fn meets(&self, t: &Targets) -> bool {
        self.worst(t) <= 1.0
    }
}

/// The whole comparison.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub samples: usize,
    pub outputs: Vec<OutputRow>,
    /// Every f32 node output, in execution order per graph.
    pub layers: Vec<LayerRow>,
    pub task: Task,
}

/// Evaluation samples (inputs of the pipeline's first graph) and, where the file has one, each
/// sample's ground-truth `future` ([T, 2] ego-frame waypoints in metres).
#[derive(Clone, Debug)]
pub struct EvalSet {
    pub inputs: CalibSet,
    pub future: Vec<Option<Vec<f32>>>,
}

impl EvalSet {
    /// An `.npz` (arrays named after `g`'s inputs, plus an optional `future` [N, T, 2]) or a
    /// test-set folder (no ground truth).
    pub fn load(path: &Path, g: &Graph) -> Result<EvalSet> {
        if path.is_dir() {
            let inputs = CalibSet::load(path, g)?;
            let n = inputs.samples.len();
            return Ok(EvalSet {
                inputs,
                future: vec![None; n],
            });
        }
        let arrays = npz::read(path)?;
        let inputs = CalibSet::from_arrays(&path.display().to_string(), &arrays, g)?;
        let n = inputs.samples.len();
        let future = match arrays.iter().find(|(name, _)| name == "future") {
            None => vec![None; n],
            Some((_, t)) => {
                let per = t.numel().checked_div(n).unwrap_or(0);
                let ok = t.shape().first() == Some(&n) && per > 0 && per % 2 == 0;
                let v = t.cast(DType::F32);
                let v = v.view::<f32>().ok().filter(|_| ok).ok_or_else(|| Error::Model {
                    model: path.display().to_string(),
                    msg: format!(
                        "array 'future' is {}: expected [{n}, T, 2] (one trajectory per sample)",
                        t.ty()
                    ),
                })?;
                v.chunks_exact(per).map(|c| Some(c.to_vec())).collect()
            }
        };
        Ok(EvalSet { inputs, future })
    }

    /// Every `every`-th sample.
    pub fn subsample(&self, every: usize) -> EvalSet {
        let every = every.max(1);
        EvalSet {
            inputs: super::calib_set::subsample(&self.inputs, every, usize::MAX),
            future: self.future.iter().step_by(every).cloned().collect(),
        }
    }

    pub fn concat(sets: Vec<EvalSet>) -> EvalSet {
        let future = sets.iter().flat_map(|s| s.future.clone()).collect();
        let inputs = super::calib_set::concat(sets.into_iter().map(|s| s.inputs).collect());
        EvalSet { inputs, future }
    }

    pub fn len(&self) -> usize {
        self.inputs.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.inputs.samples.is_empty()
    }
}

/// The AR head's decode of one sample.
#[derive(Clone, Debug, PartialEq)]
pub struct ArOutcome {
    /// The mode indices of its `TopK`, in rank order.
    pub modes: Vec<f64>,
    /// `[K, T]` bins, row per mode in rank order.
    pub speed: Vec<f64>,
    pub curvature: Vec<f64>,
}

/// What one build produced on one sample: what the task metrics read.
#[derive(Clone, Debug, Default)]
pub struct Outcome {
    /// The encoder's output (the heads' input).
    pub tokens: Option<Tensor>,
    pub ar: Option<ArOutcome>,
    /// The flow sampler's final state `[K, T, 2]` (model units).
    pub flow: Option<Vec<f32>>,
}

/// The graphs of one build of the pipeline (any subset).
#[derive(Clone, Copy, Debug, Default)]
pub struct Builds<'a> {
    pub encoder: Option<&'a Graph>,
    pub ar: Option<&'a Graph>,
    pub flow: Option<&'a Graph>,
}

fn bad(g: &Graph, msg: &str) -> Error {
    Error::Model {
        model: g.source.clone(),
        msg: format!("compare: {msg}"),
    }
}

fn input_index(g: &Graph, name: &str) -> Option<usize> {
    g.inputs.iter().position(|&i| g.values[i].name == name)
}

fn output_index(g: &Graph, name: &str) -> Option<usize> {
    g.outputs.iter().position(|&i| g.values[i].name == name)
}

/// The index output of the AR head's mode `TopK`.
fn topk_indices(g: &Graph) -> Option<ValueId> {
    g.nodes
        .iter()
        .find(|n| matches!(n.op, Op::TopK(_)))
        .and_then(|n| n.outputs.get(1).copied().flatten())
}

/// A list of numbers in metadata (`[a, b, ...]`).
fn meta_floats(g: &Graph, key: &str) -> Option<Vec<f64>> {
    let v: Vec<f64> = g
        .meta(key)?
        .trim()
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|v| v.trim().parse().ok())
        .collect::<Option<Vec<f64>>>()?;
    (!v.is_empty()).then_some(v)
}

fn traj_scale(g: &Graph) -> (f64, f64) {
    let v = meta_floats(g, "blind.traj_scale").unwrap_or_default();
    (
        v.first().copied().unwrap_or(1.0),
        v.get(1).copied().unwrap_or(1.0),
    )
}

/// What turns the AR head's bins into waypoints: the bins' values and the step length, from
/// the head's metadata (speed: `blind.speed_bin_values`, or the centres for a head exported
/// without it).
#[derive(Clone, Debug)]
struct ArMeta {
    speed: Vec<f64>,
    curvature: Vec<f64>,
    step_s: f64,
}

fn ar_meta(g: &Graph) -> Option<ArMeta> {
    Some(ArMeta {
        speed: meta_floats(g, "blind.speed_bin_values")
            .or_else(|| meta_floats(g, "blind.speed_bin_centers"))?,
        curvature: meta_floats(g, "blind.curvature_bin_centers")?,
        step_s: g.meta("blind.step_s")?.trim().parse().ok()?,
    })
}

impl ArMeta {
    /// Waypoints `[T][2]` of mode row `m`: the bins' values integrated as arcs of constant
    /// speed and curvature per step (the predictor's `kinematics::integrate`, same f64 steps).
    fn trajectory(&self, ar: &ArOutcome, m: usize) -> Vec<[f64; 2]> {
        let k = ar.modes.len().max(1);
        let t = ar.speed.len() / k;
        let centre = |c: &[f64], b: f64| c[(b.max(0.0) as usize).min(c.len() - 1)];
        let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, 0.0f64);
        let mut out = Vec::with_capacity(t);
        for j in 0..t {
            let s = centre(&self.speed, ar.speed[m * t + j]) * self.step_s;
            let kappa = centre(&self.curvature, ar.curvature[m * t + j]);
            let dtheta = kappa * s;
            let half = 0.5 * dtheta;
            let sinc = if half.abs() < 1e-4 {
                1.0 - half * half / 6.0
            } else {
                half.sin() / half
            };
            let chord = s * sinc;
            let dir = heading + half;
            x += chord * dir.cos();
            y += chord * dir.sin();
            heading += dtheta;
            // The predictor stores waypoints in f32.
            out.push([f64::from(x as f32), f64::from(y as f32)]);
        }
        out
    }
}

/// The flow head's sampler, as the predictor runs it: candidate 0 from a zero base, the others
/// from Gaussian bases seeded per sample, the Euler steps of the graph's [`EulerGrid`].
struct Sampler {
    it: usize,
    ix: usize,
    itime: usize,
    x_shape: Vec<usize>,
    t_shape: Vec<usize>,
    grid: EulerGrid,
    k: usize,
    per: usize,
}

impl Sampler {
    fn new(g: &Graph) -> Result<Sampler> {
        let (Some(it), Some(ix), Some(itime)) = (
            input_index(g, "tokens"),
            input_index(g, "x_t"),
            input_index(g, "t"),
        ) else {
            return Err(bad(g, "the flow head needs inputs tokens, x_t, t"));
        };
        let ty = |i: usize| g.values[g.inputs[i]].ty.clone();
        let (Some(xty), Some(tty)) = (ty(ix), ty(itime)) else {
            return Err(bad(g, "untyped inputs"));
        };
        let grid = crate::codegen::sampler::euler_grid(g)?
            .unwrap_or_else(|| EulerGrid::new(10, Schedule::Uniform));
        let k = xty.shape.first().copied().unwrap_or(1).max(1);
        Ok(Sampler {
            it,
            ix,
            itime,
            per: xty.numel() / k,
            k,
            x_shape: xty.shape,
            t_shape: tty.shape,
            grid,
        })
    }

    fn base(&self, seed: u64, si: usize) -> Vec<f32> {
        let mut rng = Gaussian::new(seed.wrapping_add(si as u64));
        (0..self.k * self.per)
            .map(|i| if i < self.per { 0.0 } else { rng.sample() })
            .collect()
    }

    fn inputs(&self, g: &Graph, tokens: &Tensor, x: &[f32], step: usize) -> Result<Vec<Tensor>> {
        let n: usize = self.t_shape.iter().product();
        let tt = Tensor::from_vec(
            self.t_shape.clone(),
            vec![self.grid.times().get(step).copied().unwrap_or(1.0); n],
        )
        .map_err(|m| bad(g, &m))?;
        let mut v = vec![Tensor::scalar(0.0f32); 3];
        v[self.it] = tokens.clone();
        v[self.ix] = Tensor::from_vec(self.x_shape.clone(), x.to_vec()).map_err(|m| bad(g, &m))?;
        v[self.itime] = tt;
        Ok(v)
    }

    /// `x += dt · velocity` for step `step` (as the generated `sample`).
    fn advance(&self, g: &Graph, x: &mut [f32], out: &[Tensor], step: usize) -> Result<()> {
        let v = out
            .first()
            .and_then(|v| v.view::<f32>().ok())
            .filter(|v| v.len() == x.len())
            .ok_or_else(|| bad(g, "no velocity shaped like x_t"))?;
        let dt = self.grid.dts().get(step).copied().unwrap_or(0.0);
        for (xi, vi) in x.iter_mut().zip(v) {
            *xi += dt * vi;
        }
        Ok(())
    }

    /// The whole trajectory of one build, from `x` (the base).
    fn run(&self, g: &Graph, tokens: &Tensor, mut x: Vec<f32>) -> Result<Vec<f32>> {
        let interp = Interpreter::new(g)?;
        for s in 0..self.grid.steps() {
            let out = interp.run(&self.inputs(g, tokens, &x, s)?)?;
            self.advance(g, &mut x, &out, s)?;
        }
        Ok(x)
    }
}

fn ar_outcome(g: &Graph, outputs: &[Tensor], modes: Option<Tensor>) -> Option<ArOutcome> {
    let row = |name: &str| output_index(g, name).map(|o| outputs[o].to_f64_vec());
    Some(ArOutcome {
        modes: modes?.to_f64_vec(),
        speed: row("speed_bin").unwrap_or_default(),
        curvature: row("curvature_bin").unwrap_or_default(),
    })
}

/// Runs the AR head, tracing its `TopK` indices.
fn run_ar(g: &Graph, tokens: &Tensor) -> Result<Option<ArOutcome>> {
    let topk = topk_indices(g);
    let mut modes = None;
    let out = Interpreter::new(g)?.run_traced(std::slice::from_ref(tokens), |id, t| {
        if Some(id) == topk {
            modes = Some(t.clone());
        }
    })?;
    Ok(ar_outcome(g, &out, modes))
}

/// The heads' tokens of a sample: the encoder's output, or the sample's `tokens` input when
/// the pipeline has no encoder.
fn sample_tokens(head: &Graph, eval: &CalibSet, sample: &[Tensor]) -> Result<Tensor> {
    input_index(head, "tokens")
        .and_then(|i| sample.get(i).cloned())
        .ok_or_else(|| Error::Model {
            model: eval.source.clone(),
            msg: "compare: no 'tokens' input in the evaluation samples".into(),
        })
}

/// Runs one build on every sample of `eval`. With `base` (outcomes of an earlier run on the
/// same set and seed), a stage whose `changed` flag is false and whose input did not change
/// is copied from `base` instead of run: `changed` = [encoder, AR head, flow head].
/// `progress(done, total)` follows the samples.
pub fn outcomes(
    b: Builds,
    changed: [bool; 3],
    base: Option<&[Outcome]>,
    eval: &EvalSet,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Outcome>> {
    let base = base.filter(|v| v.len() == eval.len());
    let sampler = b.flow.map(Sampler::new).transpose()?;
    let total = eval.len();
    let mut out = Vec::with_capacity(total);
    for (si, sample) in eval.inputs.samples.iter().enumerate() {
        let prev = base.map(|v| &v[si]);
        let (tokens, fresh) = match (b.encoder, prev.and_then(|p| p.tokens.as_ref())) {
            (Some(_), Some(t)) if !changed[0] => (t.clone(), false),
            (Some(g), _) => {
                let o = Interpreter::new(g)?.run(sample)?;
                let t = o
                    .into_iter()
                    .next()
                    .ok_or_else(|| bad(g, "the encoder has no output"))?;
                (t, true)
            }
            (None, _) => {
                let head = b.ar.or(b.flow).ok_or_else(|| Error::Model {
                    model: eval.inputs.source.clone(),
                    msg: "compare: no graph to run".into(),
                })?;
                (sample_tokens(head, &eval.inputs, sample)?, prev.is_none())
            }
        };
        let mut o = Outcome::default();
        if let Some(g) = b.ar {
            o.ar = match prev.and_then(|p| p.ar.clone()) {
                Some(a) if !fresh && !changed[1] => Some(a),
                _ => run_ar(g, &tokens)?,
            };
        }
        if let (Some(g), Some(s)) = (b.flow, sampler.as_ref()) {
            o.flow = match prev.and_then(|p| p.flow.clone()) {
                Some(f) if !fresh && !changed[2] => Some(f),
                _ => Some(s.run(g, &tokens, s.base(seed, si))?),
            };
        }
        o.tokens = Some(tokens);
        out.push(o);
        progress(si + 1, total);
    }
    Ok(out)
}

/// The task metrics of build `b` against build `a` (f32) on `eval`, from their outcomes.
/// `ar` and `flow` are the heads' graphs (for the bin centres and the trajectory scale).
pub fn task(
    ar: Option<&Graph>,
    flow: Option<&Graph>,
    a: &[Outcome],
    b: &[Outcome],
    eval: &EvalSet,
) -> Task {
    let mut r = Task {
        samples: a.len(),
        ..Task::default()
    };
    let n = a.len().min(b.len());
    let arm = ar.and_then(ar_meta);
    let (mut mode_same, mut bins_same, mut bins_eq, mut bins_n, mut ar_n) =
        (0usize, 0usize, 0u64, 0u64, 0usize);
    let (mut fin_sum, mut fin_max, mut fin_n, mut all_sum, mut all_n) =
        (0.0, 0.0f64, 0u64, 0.0, 0u64);
    // minFDE / minADE sums (f32, int8) and the samples with a ground truth.
    let mut ar_gt = ([0.0f64; 2], [0.0f64; 2], 0usize);
    let mut flow_gt = ([0.0f64; 2], [0.0f64; 2], 0usize);
    let min_de = |truth: &[f32], trajs: &[Vec<[f64; 2]>]| -> Option<(f64, f64)> {
        let t = truth.len() / 2;
        let mut best = (f64::INFINITY, f64::INFINITY);
        for tr in trajs {
            if tr.len() != t || t == 0 {
                return None;
            }
            let d: Vec<f64> = tr
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    (p[0] - f64::from(truth[2 * j])).hypot(p[1] - f64::from(truth[2 * j + 1]))
                })
                .collect();
            best.0 = best.0.min(d[t - 1]);
            best.1 = best.1.min(d.iter().sum::<f64>() / t as f64);
        }
        best.0.is_finite().then_some(best)
    };
    let flow_scale = flow.map(traj_scale);
    let k = flow.and_then(|g| Sampler::new(g).ok()).map_or(1, |s| s.k);
    for si in 0..n {
        let truth = eval.future.get(si).and_then(|f| f.as_deref());
        if let (Some(xa), Some(xb)) = (&a[si].ar, &b[si].ar) {
            ar_n += 1;
            let mut sa = xa.modes.clone();
            let mut sb = xb.modes.clone();
            sa.sort_by(f64::total_cmp);
            sb.sort_by(f64::total_cmp);
            mode_same += (sa == sb) as usize;
            let mut all = sa == sb;
            let km = xa.modes.len().max(1);
            for (ra, rb) in [(&xa.speed, &xb.speed), (&xa.curvature, &xb.curvature)] {
                let t = ra.len() / km;
                for (ia, m) in xa.modes.iter().enumerate() {
                    let Some(ib) = xb.modes.iter().position(|x| x == m) else {
                        continue;
                    };
                    let (Some(pa), Some(pb)) =
                        (ra.get(ia * t..(ia + 1) * t), rb.get(ib * t..(ib + 1) * t))
                    else {
                        continue;
                    };
                    let eq = pa.iter().zip(pb).filter(|(x, y)| x == y).count();
                    bins_eq += eq as u64;
                    bins_n += t as u64;
                    all &= eq == t;
                }
            }
            bins_same += all as usize;
            if let (Some(m), Some(truth)) = (&arm, truth) {
                let tr = |o: &ArOutcome| -> Vec<Vec<[f64; 2]>> {
                    (0..o.modes.len()).map(|i| m.trajectory(o, i)).collect()
                };
                if let (Some(da), Some(db)) = (min_de(truth, &tr(xa)), min_de(truth, &tr(xb))) {
                    ar_gt.0[0] += da.0;
                    ar_gt.0[1] += db.0;
                    ar_gt.1[0] += da.1;
                    ar_gt.1[1] += db.1;
                    ar_gt.2 += 1;
                }
            }
        }
        if let (Some(xa), Some(xb), Some((sx, sy))) = (&a[si].flow, &b[si].flow, flow_scale) {
            let wp = xa.len() / k / 2;
            for c in 0..k {
                for w in 0..wp {
                    let i = (c * wp + w) * 2;
                    let dx = f64::from(xa[i] - xb[i]) * sx;
                    let dy = f64::from(xa[i + 1] - xb[i + 1]) * sy;
                    let d = (dx * dx + dy * dy).sqrt();
                    all_sum += d;
                    all_n += 1;
                    if w + 1 == wp {
                        fin_sum += d;
                        fin_max = fin_max.max(d);
                        fin_n += 1;
                    }
                }
            }
            if let Some(truth) = truth {
                // The predictor scales each coordinate in f32.
                let tr = |x: &[f32]| -> Vec<Vec<[f64; 2]>> {
                    x.chunks_exact(2 * wp.max(1))
                        .map(|c| {
                            c.chunks_exact(2)
                                .map(|p| [f64::from(p[0] * sx as f32), f64::from(p[1] * sy as f32)])
                                .collect()
                        })
                        .collect()
                };
                if let (Some(da), Some(db)) = (min_de(truth, &tr(xa)), min_de(truth, &tr(xb))) {
                    flow_gt.0[0] += da.0;
                    flow_gt.0[1] += db.0;
                    flow_gt.1[0] += da.1;
                    flow_gt.1[1] += db.1;
                    flow_gt.2 += 1;
                }
            }
        }
    }
    if ar_n > 0 {
        r.ar_mode_set = Some(mode_same as f64 / ar_n as f64);
        r.ar_bins_sample = Some(bins_same as f64 / ar_n as f64);
        r.ar_bins_elem = Some(bins_eq as f64 / bins_n.max(1) as f64);
    }
    if fin_n > 0 {
        r.flow_final_mean_m = Some(fin_sum / fin_n as f64);
        r.flow_final_max_m = Some(fin_max);
        r.flow_all_mean_m = Some(all_sum / all_n.max(1) as f64);
    }
    let mean = |s: [f64; 2], n: usize| (n > 0).then(|| (s[0] / n as f64, s[1] / n as f64));
    r.ar_min_fde = mean(ar_gt.0, ar_gt.2);
    r.ar_min_ade = mean(ar_gt.1, ar_gt.2);
    r.flow_min_fde = mean(flow_gt.0, flow_gt.2);
    r.flow_min_ade = mean(flow_gt.1, flow_gt.2);
    r
}

struct GraphAcc {
    outputs: Vec<Acc>,
    layers: HashMap<ValueId, Acc>,
}

impl GraphAcc {
    fn new(g: &Graph) -> GraphAcc {
        GraphAcc {
            outputs: vec![Acc::default(); g.outputs.len()],
            layers: HashMap::new(),
        }
    }
}

/// Outputs of the f32 and int8 builds, and the traced values they were asked for.
type PairRun = (Vec<Tensor>, Vec<Tensor>, Option<Tensor>, Option<Tensor>);

/// Runs both builds, returns the outputs (f32, int8) and accumulates the statistics; also the
/// traced values of `want` (an id in the f32 graph, one in the int8 graph).
fn run_pair(
    p: &Pair,
    a_in: &[Tensor],
    b_in: &[Tensor],
    acc: &mut GraphAcc,
    want: (Option<ValueId>, Option<ValueId>),
) -> Result<PairRun> {
    let ia = Interpreter::new(&p.f32)?;
    let ib = Interpreter::new(&p.int8)?;
    let mut seen: HashMap<ValueId, Tensor> = HashMap::new();
    let keep = p.match_layers;
    let mut want_a = None;
    let oa = ia.run_traced(a_in, |id, t| {
        if Some(id) == want.0 {
            want_a = Some(t.clone());
        }
        if keep {
            seen.insert(id, t.clone());
        }
    })?;
    let mut want_b = None;
    let ob = ib.run_traced(b_in, |id, t| {
        if Some(id) == want.1 {
            want_b = Some(t.clone());
        }
        if let Some(a) = seen.get(&id)
            && a.dtype() == DType::F32
            && a.shape() == t.shape()
        {
            acc.layers.entry(id).or_default().add(a, t);
        }
    })?;
    for ((x, y), s) in oa.iter().zip(&ob).zip(acc.outputs.iter_mut()) {
        s.add(x, y);
    }
    Ok((oa, ob, want_a, want_b))
}

/// Compares the builds on `eval` (inputs of `encoder` when given, else of the head).
/// `progress(done, total)` follows the samples.
pub fn compare(
    encoder: Option<&Pair>,
    ar: Option<&Pair>,
    flow: Option<&Pair>,
    eval: &EvalSet,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<Report> {
    let mut enc_acc = encoder.map(|p| GraphAcc::new(&p.f32));
    let mut ar_acc = ar.map(|p| GraphAcc::new(&p.f32));
    let mut flow_acc = flow.map(|p| GraphAcc::new(&p.f32));
    // An independent int8 model has its own TopK (a quantised one shares the f32 graph's ids).
    let topk = ar.and_then(|p| topk_indices(&p.f32));
    let topk_b = ar.and_then(|p| topk_indices(&p.int8));
    let sampler = flow.map(|p| Sampler::new(&p.f32)).transpose()?;
    let total = eval.len();
    let (mut out_a, mut out_b) = (Vec::with_capacity(total), Vec::with_capacity(total));
    for (si, sample) in eval.inputs.samples.iter().enumerate() {
        let (ta, tb) = match (encoder, enc_acc.as_mut()) {
            (Some(p), Some(acc)) => {
                let (oa, ob, _, _) = run_pair(p, sample, sample, acc, (None, None))?;
                let (Some(a), Some(b)) = (oa.into_iter().next(), ob.into_iter().next()) else {
                    return Err(bad(&p.f32, "the encoder has no output"));
                };
                (a, b)
            }
            _ => {
                let head = ar.or(flow).map(|p| &p.f32).ok_or_else(|| Error::Model {
                    model: eval.inputs.source.clone(),
                    msg: "compare: no graph to run".into(),
                })?;
                let t = sample_tokens(head, &eval.inputs, sample)?;
                (t.clone(), t)
            }
        };
        let (mut oa, mut ob) = (Outcome::default(), Outcome::default());
        if let (Some(p), Some(acc)) = (ar, ar_acc.as_mut()) {
            let (ra, rb, ma, mb) = run_pair(
                p,
                std::slice::from_ref(&ta),
                std::slice::from_ref(&tb),
                acc,
                (topk, topk_b),
            )?;
            oa.ar = ar_outcome(&p.f32, &ra, ma);
            ob.ar = ar_outcome(&p.int8, &rb, mb);
        }
        if let (Some(p), Some(acc), Some(s)) = (flow, flow_acc.as_mut(), sampler.as_ref()) {
            let base = s.base(seed, si);
            let (mut xa, mut xb) = (base.clone(), base);
            for step in 0..s.grid.steps() {
                let (ra, rb, _, _) = run_pair(
                    p,
                    &s.inputs(&p.f32, &ta, &xa, step)?,
                    &s.inputs(&p.f32, &tb, &xb, step)?,
                    acc,
                    (None, None),
                )?;
                s.advance(&p.f32, &mut xa, &ra, step)?;
                s.advance(&p.f32, &mut xb, &rb, step)?;
            }
            oa.flow = Some(xa);
            ob.flow = Some(xb);
        }
        out_a.push(oa);
        out_b.push(ob);
        progress(si + 1, total);
    }
    let mut r = Report {
        samples: total,
        task: task(
            ar.map(|p| &p.f32),
            flow.map(|p| &p.f32),
            &out_a,
            &out_b,
            eval,
        ),
        ..Report::default()
    };
    for (p, acc) in [(encoder, enc_acc), (ar, ar_acc), (flow, flow_acc)] {
        let (Some(p), Some(acc)) = (p, acc) else {
            continue;
        };
        for (o, a) in p.f32.outputs.iter().zip(&acc.outputs) {
            let float = p.f32.values[*o]
                .ty
                .as_ref()
                .is_some_and(|t| t.dtype == DType::F32);
            r.outputs.push(OutputRow {
                graph: p.name.clone(),
                output: p.f32.values[*o].name.clone(),
                float,
                max_abs: a.max_abs,
                rms: a.rms(),
                cosine: a.cos(),
                equal: a.equal(),
            });
        }
        for n in &p.f32.nodes {
            for &o in n.outputs.iter().flatten() {
                if let Some(a) = acc.layers.get(&o) {
                    r.layers.push(LayerRow {
                        graph: p.name.clone(),
                        node: n.name.clone(),
                        op: p
                            .int8
                            .nodes
                            .iter()
                            .find(|m| m.outputs.contains(&Some(o)))
                            .map_or(n.op_type(), |m| m.op_type())
                            .to_string(),
                        tensor: p.f32.values[o].name.clone(),
                        cosine: a.cos(),
                        rms: a.rms(),
                    });
                }
            }
        }
    }
    Ok(r)
}

/// `12.34 %` or `–`.
pub fn pct(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{:.2} %", v * 100.0))
}

/// `0.1234 m` or `–`.
pub fn metres(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{v:.4} m"))
}

/// `f32 → int8 (+x.xx %)` of a ground-truth metric, or `–`.
pub fn gt(p: Option<(f64, f64)>) -> String {
    match p {
        None => "–".to_string(),
        Some((a, b)) => format!(
            "{a:.4} m → {b:.4} m ({:+.2} %)",
            Task::rel(p).unwrap_or(0.0) * 100.0
        ),
    }
}

impl Task {
    /// The task table (markdown rows after a header), with the targets.
    pub fn markdown(&self, targets: &Targets) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "| metric | value |\n|---|---:|");
        let rows: [(&str, String); 10] = [
            (
                "AR top-k mode set identical (samples)",
                pct(self.ar_mode_set),
            ),
            (
                "AR speed and curvature bins identical (samples)",
                pct(self.ar_bins_sample),
            ),
            (
                "AR bins equal (elements, matched modes)",
                pct(self.ar_bins_elem),
            ),
            (
                "flow final-waypoint shift, mean",
                metres(self.flow_final_mean_m),
            ),
            (
                "flow final-waypoint shift, max",
                metres(self.flow_final_max_m),
            ),
            (
                "flow waypoint shift, mean over all",
                metres(self.flow_all_mean_m),
            ),
            (
                "AR minFDE@K vs ground truth (f32 → int8)",
                gt(self.ar_min_fde),
            ),
            (
                "AR minADE@K vs ground truth (f32 → int8)",
                gt(self.ar_min_ade),
            ),
            (
                "flow minFDE@K vs ground truth (f32 → int8)",
                gt(self.flow_min_fde),
            ),
            (
                "flow minADE@K vs ground truth (f32 → int8)",
                gt(self.flow_min_ade),
            ),
        ];
        for (k, v) in rows {
            let _ = writeln!(s, "| {k} | {v} |");
        }
        let checks = self.checks(targets);
        if !checks.is_empty() {
            let _ = writeln!(
                s,
                "\nTargets (AR bins identical ≥ {:.0} %, flow final-waypoint shift ≤ {} m, minFDE ≤ f32 + {:.0} %): {}",
                targets.ar_bins_sample * 100.0,
                targets.flow_final_mean_m,
                targets.min_fde_rel * 100.0,
                checks
                    .iter()
                    .map(|c| format!(
                        "{} {}",
                        c.name,
                        if c.used <= 1.0 { "met" } else { "MISSED" }
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        s
    }
}

impl Report {
    /// The first layers (execution order, per graph) whose cosine drops below [`COS_DROP`].
    pub fn divergence(&self, per_graph: usize) -> Vec<&LayerRow> {
        let mut out = Vec::new();
        let mut graphs: Vec<&str> = Vec::new();
        for l in &self.layers {
            if !graphs.contains(&l.graph.as_str()) {
                graphs.push(&l.graph);
            }
        }
        for g in graphs {
            out.extend(
                self.layers
                    .iter()
                    .filter(|l| l.graph == g && l.cosine < COS_DROP)
                    .take(per_graph),
            );
        }
        out
    }

    /// The report as a markdown document.
    pub fn markdown(&self, title: &str, targets: &Targets) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# {title}\n\n{} evaluation samples.\n", self.samples);
        let _ = writeln!(s, "## Outputs (int8 against f32)\n");
        let _ = writeln!(s, "| graph | output | max abs | RMS | cosine | equal |");
        let _ = writeln!(s, "|---|---|---:|---:|---:|---:|");
        for o in &self.outputs {
            if o.float {
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.3e} | {:.3e} | {:.6} | {:.1} % |",
                    o.graph,
                    o.output,
                    o.max_abs,
                    o.rms,
                    o.cosine,
                    o.equal * 100.0
                );
            } else {
                let _ = writeln!(
                    s,
                    "| {} | {} | | | | {:.2} % |",
                    o.graph,
                    o.output,
                    o.equal * 100.0
                );
            }
        }
        let _ = writeln!(s, "\n## Task level\n");
        s.push_str(&self.task.markdown(targets));
        let _ = writeln!(
            s,
            "\n## Where divergence starts\n\nThe first tensors per graph, in execution order, whose cosine against f32 is below {COS_DROP}:\n"
        );
        let _ = writeln!(
            s,
            "| graph | node | op | tensor | cosine | RMS |\n|---|---|---|---|---:|---:|"
        );
        for l in self.divergence(5) {
            let _ = writeln!(
                s,
                "| {} | `{}` | {} | `{}` | {:.6} | {:.3e} |",
                l.graph, l.node, l.op, l.tensor, l.cosine, l.rms
            );
        }
        s
    }

    /// The report as JSON (every layer included).
    pub fn json(&self) -> String {
        let outputs: Vec<String> = self
            .outputs
            .iter()
            .map(|o| {
                format!(
                    "{{\"graph\":{},\"output\":{},\"float\":{},\"max_abs\":{},\"rms\":{},\"cosine\":{},\"equal\":{}}}",
                    json_str(&o.graph), json_str(&o.output), o.float, json_num(o.max_abs), json_num(o.rms), json_num(o.cosine), json_num(o.equal)
                )
            })
            .collect();
        let layers: Vec<String> = self
            .layers
            .iter()
            .map(|l| {
                format!(
                    "{{\"graph\":{},\"node\":{},\"op\":{},\"tensor\":{},\"cosine\":{},\"rms\":{}}}",
                    json_str(&l.graph),
                    json_str(&l.node),
                    json_str(&l.op),
                    json_str(&l.tensor),
                    json_num(l.cosine),
                    json_num(l.rms)
                )
            })
            .collect();
        format!(
            "{{\"samples\":{},\"outputs\":[{}],\"task\":{},\"layers\":[{}]}}\n",
            self.samples,
            outputs.join(","),
            self.task.json(),
            layers.join(",")
        )
    }
}

impl Task {
    /// The metrics as one JSON object (null where not measured).
    pub fn json(&self) -> String {
        let opt = |v: Option<f64>| v.map_or("null".into(), json_num);
        let pair = |p: Option<(f64, f64)>| {
            format!(
                "{},{},{}",
                opt(p.map(|p| p.0)),
                opt(p.map(|p| p.1)),
                opt(Task::rel(p))
            )
        };
        let gt = |name: &str, p: Option<(f64, f64)>| {
            let v = pair(p);
            let mut it = v.split(',');
            format!(
                "\"{name}_f32_m\":{},\"{name}_int8_m\":{},\"{name}_rel\":{}",
                it.next().unwrap_or("null"),
                it.next().unwrap_or("null"),
                it.next().unwrap_or("null")
            )
        };
        format!(
            "{{\"ar_mode_set_identical\":{},\"ar_bins_identical\":{},\"ar_bins_equal_elements\":{},\"flow_final_shift_mean_m\":{},\"flow_final_shift_max_m\":{},\"flow_shift_mean_m\":{},{},{},{},{}}}",
            opt(self.ar_mode_set),
            opt(self.ar_bins_sample),
            opt(self.ar_bins_elem),
            opt(self.flow_final_mean_m),
            opt(self.flow_final_max_m),
            opt(self.flow_all_mean_m),
            gt("ar_min_fde", self.ar_min_fde),
            gt("ar_min_ade", self.ar_min_ade),
            gt("flow_min_fde", self.flow_min_fde),
            gt("flow_min_ade", self.flow_min_ade),
        )
    }
}

/// A JSON string literal.
pub fn json_str(s: &str) -> String {
    let mut o = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(o, "\\u{:04x}", c as u32);
            }
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

/// A JSON number (`null` when not finite).
pub fn json_num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        "null".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_budget_and_relative_change() {
        let t = Targets::default();
        let mut task = Task {
            ar_bins_sample: Some(0.97),
            flow_final_mean_m: Some(0.04),
            ar_min_fde: Some((2.0, 2.02)),
            flow_min_fde: Some((1.0, 0.9)),
            ..Task::default()
        };
        assert!(task.meets(&t), "{:?}", task.checks(&t));
        assert!((task.worst(&t) - 0.8).abs() < 1e-9, "{}", task.worst(&t));
        assert_eq!(
            Task::rel(Some((2.0, 2.02))).map(|r| (r * 1e4).round()),
            Some(100.0)
        );
        // Each target can miss on its own.
        task.flow_min_fde = Some((1.0, 1.04));
        assert!(!task.meets(&t));
        task.flow_min_fde = None;
        task.ar_bins_sample = Some(0.94);
        assert!(!task.meets(&t));
        task.ar_bins_sample = None;
        task.flow_final_mean_m = Some(0.051);
        assert!(!task.meets(&t));
        // Nothing measured: nothing to miss.
        assert!(Task::default().meets(&t));
        assert!(task.json().contains("\"flow_min_fde_f32_m\":null"));
    }

    #[test]
    fn ar_bins_integrate_like_the_predictor() {
        let m = ArMeta {
            speed: vec![0.0, 10.0],
            curvature: vec![-0.1, 0.0, 0.1],
            step_s: 0.2,
        };
        // Straight at 10 m/s: 2 m per step.
        let straight = ArOutcome {
            modes: vec![0.0],
            speed: vec![1.0; 3],
            curvature: vec![1.0; 3],
        };
        let tr = m.trajectory(&straight, 0);
        assert_eq!(tr, vec![[2.0, 0.0], [4.0, 0.0], [6.0, 0.0]]);
        // Left turn: on the circle of radius 10 about (0, 10).
        let left = ArOutcome {
            curvature: vec![2.0; 3],
            ..straight.clone()
        };
        for p in m.trajectory(&left, 0) {
            let r = p[0].hypot(p[1] - 10.0);
            assert!((r - 10.0).abs() < 1e-5 && p[1] > 0.0, "{p:?}");
        }
        // A bin outside the table takes the nearest end.
        let far = ArOutcome {
            speed: vec![99.0, -3.0, 1.0],
            curvature: vec![1.0; 3],
            ..straight
        };
        assert_eq!(m.trajectory(&far, 0)[0], [2.0, 0.0]);
        assert_eq!(m.trajectory(&far, 0)[1], [2.0, 0.0]);
    }
}
