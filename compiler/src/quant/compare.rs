//! `blindc compare`: what int8 costs. Runs the f32 and the int8 graphs (both optimised; the
//! int8 one quantised) through the reference interpreter — generated code equals the
//! interpreter bit for bit, see `tests/quant.rs` — on an evaluation set and measures:
//!
//! - per graph output: max |Δ|, RMS of Δ and cosine similarity against f32 (floats), or the
//!   fraction of equal elements (integers);
//! - per layer: f32 and int8 activations matched tensor by tensor (the rewrite keeps value ids),
//!   cosine over the whole set, in execution order: where divergence starts;
//! - task level: for the AR head the top-k mode set (the indices of its `TopK` over modes) and
//!   the speed/curvature bins of the matched modes; for the flow head the sampler's trajectories
//!   (same bases for both builds) in metres (`blind.traj_scale`).
//!
//! A pipeline runs the encoder first; each build's heads read that build's own tokens.

use std::collections::HashMap;
use std::fmt::Write as _;

use crate::error::{Error, Result};
use crate::interp::Interpreter;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;

use super::CalibSet;
use super::calib_set::Gaussian;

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

/// The whole comparison.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub samples: usize,
    pub outputs: Vec<OutputRow>,
    /// Every f32 node output, in execution order per graph.
    pub layers: Vec<LayerRow>,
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

/// Outputs of the f32 and int8 builds, and the traced pair of a wanted value.
type PairRun = (Vec<Tensor>, Vec<Tensor>, Option<(Tensor, Tensor)>);

/// Runs both builds, returns the outputs (f32, int8) and accumulates the statistics; also the
/// traced values of `want` (f32, int8).
fn run_pair(
    p: &Pair,
    a_in: &[Tensor],
    b_in: &[Tensor],
    acc: &mut GraphAcc,
    want: Option<ValueId>,
) -> Result<PairRun> {
    let ia = Interpreter::new(&p.f32)?;
    let ib = Interpreter::new(&p.int8)?;
    let mut seen: HashMap<ValueId, Tensor> = HashMap::new();
    let keep = p.match_layers || want.is_some();
    let oa = ia.run_traced(a_in, |id, t| {
        if keep {
            seen.insert(id, t.clone());
        }
    })?;
    let mut picked = None;
    let ob = ib.run_traced(b_in, |id, t| {
        if let Some(a) = seen.get(&id) {
            if Some(id) == want {
                picked = Some((a.clone(), t.clone()));
            }
            if p.match_layers && a.dtype() == DType::F32 && a.shape() == t.shape() {
                acc.layers.entry(id).or_default().add(a, t);
            }
        }
    })?;
    for ((x, y), s) in oa.iter().zip(&ob).zip(acc.outputs.iter_mut()) {
        s.add(x, y);
    }
    Ok((oa, ob, picked))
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

fn traj_scale(g: &Graph) -> Vec<f64> {
    g.meta("blind.traj_scale")
        .map(|s| {
            s.trim_matches(|c| c == '[' || c == ']')
                .split(',')
                .filter_map(|v| v.trim().parse().ok())
                .collect()
        })
        .unwrap_or_else(|| vec![1.0, 1.0])
}

/// Compares the builds on `eval` (inputs of `encoder` when given, else of the head).
/// `progress(done, total)` follows the samples.
pub fn compare(
    encoder: Option<&Pair>,
    ar: Option<&Pair>,
    flow: Option<&Pair>,
    eval: &CalibSet,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<Report> {
    let bad = |g: &Graph, msg: &str| Error::Model {
        model: g.source.clone(),
        msg: format!("compare: {msg}"),
    };
    let mut enc_acc = encoder.map(|p| GraphAcc::new(&p.f32));
    let mut ar_acc = ar.map(|p| GraphAcc::new(&p.f32));
    let mut flow_acc = flow.map(|p| GraphAcc::new(&p.f32));
    let topk = ar.and_then(|p| topk_indices(&p.f32));
    let (mut mode_same, mut bins_same, mut bins_eq, mut bins_n) = (0usize, 0usize, 0u64, 0u64);
    let (mut fin_sum, mut fin_max, mut fin_n, mut all_sum, mut all_n) =
        (0.0, 0.0f64, 0u64, 0.0, 0u64);
    let total = eval.samples.len();
    for (si, sample) in eval.samples.iter().enumerate() {
        let (ta, tb) = match (encoder, enc_acc.as_mut()) {
            (Some(p), Some(acc)) => {
                let (oa, ob, _) = run_pair(p, sample, sample, acc, None)?;
                let (Some(a), Some(b)) = (oa.into_iter().next(), ob.into_iter().next()) else {
                    return Err(bad(&p.f32, "the encoder has no output"));
                };
                (a, b)
            }
            _ => {
                let g = ar.or(flow).map(|p| &p.f32);
                let t = g
                    .and_then(|g| input_index(g, "tokens"))
                    .and_then(|i| sample.get(i).cloned());
                let Some(t) = t else {
                    return Err(Error::Model {
                        model: eval.source.clone(),
                        msg: "compare: no 'tokens' input in the evaluation samples".into(),
                    });
                };
                (t.clone(), t)
            }
        };
        if let (Some(p), Some(acc)) = (ar, ar_acc.as_mut()) {
            let (oa, ob, modes) = run_pair(
                p,
                std::slice::from_ref(&ta),
                std::slice::from_ref(&tb),
                acc,
                topk,
            )?;
            if let Some((ma, mb)) = modes {
                let (ma, mb) = (ma.to_f64_vec(), mb.to_f64_vec());
                let mut sa = ma.clone();
                let mut sb = mb.clone();
                sa.sort_by(f64::total_cmp);
                sb.sort_by(f64::total_cmp);
                mode_same += (sa == sb) as usize;
                // Bins of each mode found in both, matched by mode index.
                let mut all = sa == sb;
                for name in ["speed_bin", "curvature_bin"] {
                    let Some(o) = output_index(&p.f32, name) else {
                        continue;
                    };
                    let (a, b) = (oa[o].to_f64_vec(), ob[o].to_f64_vec());
                    let k = ma.len().max(1);
                    let t = a.len() / k;
                    for (ia, m) in ma.iter().enumerate() {
                        let Some(ib) = mb.iter().position(|x| x == m) else {
                            continue;
                        };
                        let (ra, rb) = (&a[ia * t..(ia + 1) * t], &b[ib * t..(ib + 1) * t]);
                        let eq = ra.iter().zip(rb).filter(|(x, y)| x == y).count();
                        bins_eq += eq as u64;
                        bins_n += t as u64;
                        all &= eq == t;
                    }
                }
                bins_same += all as usize;
            }
        }
        if let (Some(p), Some(acc)) = (flow, flow_acc.as_mut()) {
            let g = &p.f32;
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
            let steps = crate::codegen::sampler::euler_steps(g)?.unwrap_or(10);
            let k = xty.shape.first().copied().unwrap_or(1).max(1);
            let per = xty.numel() / k;
            let mut rng = Gaussian::new(seed.wrapping_add(si as u64));
            let base: Vec<f32> = (0..xty.numel())
                .map(|i| if i < per { 0.0 } else { rng.sample() })
                .collect();
            let (mut xa, mut xb) = (base.clone(), base);
            for s in 0..steps {
                let tt = Tensor::from_vec(
                    tty.shape.clone(),
                    vec![s as f32 / steps as f32; tty.numel()],
                )
                .map_err(|m| bad(g, &m))?;
                let mk = |tok: &Tensor, x: &[f32]| -> Result<Vec<Tensor>> {
                    let mut v = vec![Tensor::scalar(0.0f32); 3];
                    v[it] = tok.clone();
                    v[ix] =
                        Tensor::from_vec(xty.shape.clone(), x.to_vec()).map_err(|m| bad(g, &m))?;
                    v[itime] = tt.clone();
                    Ok(v)
                };
                let (oa, ob, _) = run_pair(p, &mk(&ta, &xa)?, &mk(&tb, &xb)?, acc, None)?;
                for (x, o) in [(&mut xa, &oa), (&mut xb, &ob)] {
                    let v = o
                        .first()
                        .and_then(|v| v.view::<f32>().ok())
                        .ok_or_else(|| bad(g, "no velocity"))?;
                    for (xi, vi) in x.iter_mut().zip(v) {
                        *xi += vi / steps as f32;
                    }
                }
            }
            let sc = traj_scale(g);
            let (sx, sy) = (
                sc.first().copied().unwrap_or(1.0),
                sc.get(1).copied().unwrap_or(1.0),
            );
            let wp = per / 2;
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
        }
        progress(si + 1, total);
    }
    let mut r = Report {
        samples: total,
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
    if ar.is_some() && topk.is_some() && total > 0 {
        r.ar_mode_set = Some(mode_same as f64 / total as f64);
        r.ar_bins_sample = Some(bins_same as f64 / total as f64);
        r.ar_bins_elem = Some(bins_eq as f64 / bins_n.max(1) as f64);
    }
    if flow.is_some() && fin_n > 0 {
        r.flow_final_mean_m = Some(fin_sum / fin_n as f64);
        r.flow_final_max_m = Some(fin_max);
        r.flow_all_mean_m = Some(all_sum / all_n.max(1) as f64);
    }
    Ok(r)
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
    pub fn markdown(&self, title: &str) -> String {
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
        let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.2} %", v * 100.0));
        let m = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.4} m"));
        let _ = writeln!(s, "| metric | value |\n|---|---:|");
        let _ = writeln!(
            s,
            "| AR top-k mode set identical (samples) | {} |",
            pct(self.ar_mode_set)
        );
        let _ = writeln!(
            s,
            "| AR speed and curvature bins identical (samples) | {} |",
            pct(self.ar_bins_sample)
        );
        let _ = writeln!(
            s,
            "| AR bins equal (elements, matched modes) | {} |",
            pct(self.ar_bins_elem)
        );
        let _ = writeln!(
            s,
            "| flow final-waypoint shift, mean | {} |",
            m(self.flow_final_mean_m)
        );
        let _ = writeln!(
            s,
            "| flow final-waypoint shift, max | {} |",
            m(self.flow_final_max_m)
        );
        let _ = writeln!(
            s,
            "| flow waypoint shift, mean over all | {} |",
            m(self.flow_all_mean_m)
        );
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
        fn q(s: &str) -> String {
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
        fn n(v: f64) -> String {
            if v.is_finite() {
                format!("{v}")
            } else {
                "null".into()
            }
        }
        fn opt(v: Option<f64>) -> String {
            v.map_or("null".into(), n)
        }
        let outputs: Vec<String> = self
            .outputs
            .iter()
            .map(|o| {
                format!(
                    "{{\"graph\":{},\"output\":{},\"float\":{},\"max_abs\":{},\"rms\":{},\"cosine\":{},\"equal\":{}}}",
                    q(&o.graph), q(&o.output), o.float, n(o.max_abs), n(o.rms), n(o.cosine), n(o.equal)
                )
            })
            .collect();
        let layers: Vec<String> = self
            .layers
            .iter()
            .map(|l| {
                format!(
                    "{{\"graph\":{},\"node\":{},\"op\":{},\"tensor\":{},\"cosine\":{},\"rms\":{}}}",
                    q(&l.graph),
                    q(&l.node),
                    q(&l.op),
                    q(&l.tensor),
                    n(l.cosine),
                    n(l.rms)
                )
            })
            .collect();
        format!(
            "{{\"samples\":{},\"outputs\":[{}],\"task\":{{\"ar_mode_set_identical\":{},\"ar_bins_identical\":{},\"ar_bins_equal_elements\":{},\"flow_final_shift_mean_m\":{},\"flow_final_shift_max_m\":{},\"flow_shift_mean_m\":{}}},\"layers\":[{}]}}\n",
            self.samples,
            outputs.join(","),
            opt(self.ar_mode_set),
            opt(self.ar_bins_sample),
            opt(self.ar_bins_elem),
            opt(self.flow_final_mean_m),
            opt(self.flow_final_max_m),
            opt(self.flow_all_mean_m),
            layers.join(",")
        )
    }
}
