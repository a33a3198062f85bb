//! Where the accuracy goes: per-layer sensitivity of the task metrics, and the mixed-precision
//! search that keeps the most sensitive layers in f32 until the targets hold.
//!
//! A *group* is the set of `Linear` nodes of one graph that share a weight (the AR head's
//! decoder is unrolled: its speed head is ten `Linear`s of one matrix, one per step); groups
//! are what a sweep toggles. Each graph is calibrated once ([`super::Calibration`]); every
//! configuration is a fresh [`super::apply`] of it, and [`compare::outcomes`] reruns only the
//! graphs a configuration changed and those downstream of them.
//!
//! - [`Mode::OneInt8`]: one group int8, everything else f32: the damage that group does alone.
//! - [`Mode::OneF32`]: everything int8 but one group: what keeping that group in f32 recovers.
//! - [`auto`]: from all-int8, keep groups in f32 in order of their one-int8 damage until the
//!   targets hold, then return to int8 every kept group the targets do not need (last first).

use std::collections::HashSet;

use crate::error::Result;
use crate::ir::{Graph, Tensor};

use super::compare::{self, Builds, EvalSet, Outcome, Targets, Task};
use super::{Calibration, KeepPolicy, QuantConfig};

/// The pipeline's stages, in order: encoder, AR head, flow head.
pub const ROLES: [&str; 3] = ["encoder", "ar_head", "flow_head"];

/// One graph of the pipeline: its optimised f32 graph and its calibration.
pub struct Stage {
    pub f32: Graph,
    pub cal: Calibration,
    /// This graph's keep policy in place of the configuration's (`None`: the configuration's).
    pub policy: Option<KeepPolicy>,
}

impl Stage {
    /// The configuration this stage is quantised with: `cfg`, with the stage's own keep
    /// policy where it has one.
    fn cfg(&self, cfg: &QuantConfig) -> QuantConfig {
        QuantConfig {
            policy: self.policy.unwrap_or(cfg.policy),
            ..cfg.clone()
        }
    }
}

/// The pipeline (any subset of the three stages) and the base configuration.
pub struct Pipeline {
    pub stages: [Option<Stage>; 3],
    pub cfg: QuantConfig,
}

/// Linear nodes of one stage that share a weight.
#[derive(Clone, Debug, PartialEq)]
pub struct Group {
    /// Index into [`ROLES`].
    pub stage: usize,
    /// The first node's name.
    pub name: String,
    pub nodes: Vec<String>,
    pub k: usize,
    pub n: usize,
}

impl Group {
    /// `role: name (×count)`.
    pub fn label(&self) -> String {
        let more = if self.nodes.len() > 1 {
            format!(" (×{})", self.nodes.len())
        } else {
            String::new()
        };
        format!("{}: {}{more}", ROLES[self.stage], self.name)
    }
}

/// One configuration's task metrics.
#[derive(Clone, Debug)]
pub struct Row {
    pub group: Group,
    pub task: Task,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    OneInt8,
    OneF32,
}

impl Mode {
    pub fn parse(s: &str) -> std::result::Result<Mode, String> {
        match s {
            "one-int8" => Ok(Mode::OneInt8),
            "one-f32" => Ok(Mode::OneF32),
            _ => Err(format!(
                "unknown sensitivity mode '{s}' (one-int8, one-f32)"
            )),
        }
    }
}

/// The weight of a `Linear` node as comparable bits: shape and f32 bit patterns.
fn weight_key(g: &Graph, ni: usize) -> Option<(Vec<usize>, Vec<u32>)> {
    let w = g.nodes[ni].inputs.get(1).copied().flatten()?;
    let t: &Tensor = g.values[w].konst.as_deref()?;
    let bits = t.view::<f32>().ok()?.iter().map(|v| v.to_bits()).collect();
    Some((t.shape().to_vec(), bits))
}

impl Pipeline {
    /// The groups that `cfg` would quantise, per stage in execution order.
    pub fn groups(&self) -> Result<Vec<Group>> {
        let mut out: Vec<Group> = Vec::new();
        for (si, st) in self.stages.iter().enumerate() {
            let Some(st) = st else { continue };
            let mut q = st.f32.clone();
            let rep = super::apply(&mut q, &st.cal, &st.cfg(&self.cfg), |_| false)?;
            let int8: HashSet<&str> = rep
                .layers
                .iter()
                .filter(|l| l.x_scale.is_some())
                .map(|l| l.node.as_str())
                .collect();
            let mut keys: Vec<(Vec<usize>, Vec<u32>)> = Vec::new();
            let first = out.len();
            for (ni, _) in super::linears(&st.f32) {
                let name = &st.f32.nodes[ni].name;
                if !int8.contains(name.as_str()) {
                    continue;
                }
                let key = weight_key(&st.f32, ni);
                let l = rep.layers.iter().find(|l| &l.node == name);
                let (k, n) = l.map_or((0, 0), |l| (l.k, l.n));
                match key
                    .as_ref()
                    .and_then(|key| keys.iter().position(|x| x == key))
                {
                    Some(gi) => out[first + gi].nodes.push(name.clone()),
                    None => {
                        keys.push(key.unwrap_or_default());
                        out.push(Group {
                            stage: si,
                            name: name.clone(),
                            nodes: vec![name.clone()],
                            k,
                            n,
                        });
                    }
                }
            }
        }
        Ok(out)
    }

    /// Stage `si` quantised with the nodes in `f32` kept f32 (`None` when the stage is absent).
    pub fn quantized(&self, si: usize, f32: &HashSet<String>) -> Result<Option<Graph>> {
        let Some(st) = &self.stages[si] else {
            return Ok(None);
        };
        let mut q = st.f32.clone();
        super::apply(&mut q, &st.cal, &st.cfg(&self.cfg), |n| f32.contains(n))?;
        Ok(Some(q))
    }

    fn f32(&self, si: usize) -> Option<&Graph> {
        self.stages[si].as_ref().map(|s| &s.f32)
    }

    /// The f32 build's outcomes: the reference every configuration is measured against.
    pub fn reference(
        &self,
        eval: &EvalSet,
        seed: u64,
        progress: impl FnMut(usize, usize),
    ) -> Result<Vec<Outcome>> {
        let b = Builds {
            encoder: self.f32(0),
            ar: self.f32(1),
            flow: self.f32(2),
        };
        compare::outcomes(b, [true; 3], None, eval, seed, progress)
    }

    /// Outcomes of the configuration whose stages are `graphs` (`None`: the f32 graph), rerunning
    /// only the stages in `changed` (and what reads them) relative to `base`.
    fn run(
        &self,
        graphs: &[Option<Graph>; 3],
        changed: [bool; 3],
        base: &[Outcome],
        eval: &EvalSet,
        seed: u64,
    ) -> Result<Vec<Outcome>> {
        let pick = |i: usize| graphs[i].as_ref().or(self.f32(i));
        let b = Builds {
            encoder: pick(0),
            ar: pick(1),
            flow: pick(2),
        };
        compare::outcomes(b, changed, Some(base), eval, seed, |_, _| {})
    }

    fn task(&self, reference: &[Outcome], o: &[Outcome], eval: &EvalSet) -> Task {
        compare::task(self.f32(1), self.f32(2), reference, o, eval)
    }

    /// Every stage quantised with `keep` (per stage) in f32.
    fn build(&self, keep: &[HashSet<String>; 3]) -> Result<[Option<Graph>; 3]> {
        Ok([
            self.quantized(0, &keep[0])?,
            self.quantized(1, &keep[1])?,
            self.quantized(2, &keep[2])?,
        ])
    }

    /// The task metrics of the configuration that keeps `keep` (per stage) in f32.
    pub fn evaluate(
        &self,
        keep: &[HashSet<String>; 3],
        reference: &[Outcome],
        eval: &EvalSet,
        seed: u64,
    ) -> Result<(Task, Vec<Outcome>)> {
        let graphs = self.build(keep)?;
        let o = self.run(&graphs, [true; 3], reference, eval, seed)?;
        Ok((self.task(reference, &o, eval), o))
    }

    /// One row per group (see [`Mode`]). `progress(done, total, label)` follows the groups.
    pub fn sweep(
        &self,
        mode: Mode,
        groups: &[Group],
        reference: &[Outcome],
        eval: &EvalSet,
        seed: u64,
        mut progress: impl FnMut(usize, usize, &str),
    ) -> Result<Vec<Row>> {
        let none: [HashSet<String>; 3] = Default::default();
        // One-f32 rows change one stage of the all-int8 build: run that build once.
        let (all_int8, base) = match mode {
            Mode::OneInt8 => (None, reference.to_vec()),
            Mode::OneF32 => {
                let g = self.build(&none)?;
                let o = self.run(&g, [true; 3], reference, eval, seed)?;
                (Some(g), o)
            }
        };
        let mut rows = Vec::new();
        for (i, gr) in groups.iter().enumerate() {
            progress(i, groups.len(), &gr.label());
            let nodes: HashSet<String> = gr.nodes.iter().cloned().collect();
            let mut graphs: [Option<Graph>; 3] = match &all_int8 {
                Some(g) => g.clone(),
                None => Default::default(),
            };
            graphs[gr.stage] = match mode {
                Mode::OneF32 => self.quantized(gr.stage, &nodes)?,
                Mode::OneInt8 => {
                    let st = self.stages[gr.stage].as_ref();
                    let others: HashSet<String> = st
                        .map(|s| {
                            super::linears(&s.f32)
                                .into_iter()
                                .map(|(ni, _)| s.f32.nodes[ni].name.clone())
                                .filter(|n| !nodes.contains(n))
                                .collect()
                        })
                        .unwrap_or_default();
                    self.quantized(gr.stage, &others)?
                }
            };
            let mut changed = [false; 3];
            changed[gr.stage] = true;
            let o = self.run(&graphs, changed, &base, eval, seed)?;
            rows.push(Row {
                group: gr.clone(),
                task: self.task(reference, &o, eval),
            });
        }
        progress(groups.len(), groups.len(), "");
        Ok(rows)
    }
}

/// What [`auto`] chose.
#[derive(Clone, Debug)]
pub struct Auto {
    /// The groups kept f32, in the order they were added.
    pub kept: Vec<Group>,
    /// Every configuration tried: what changed (`+ group` kept f32, `- group` back to int8,
    /// `all int8` first) and its metrics, and whether it was kept.
    pub trail: Vec<(String, Task, bool)>,
    /// The final configuration's metrics.
    pub task: Task,
}

impl Auto {
    /// The kept nodes per stage.
    pub fn keep_sets(&self) -> [HashSet<String>; 3] {
        keep_sets(&self.kept)
    }
}

fn keep_sets(groups: &[Group]) -> [HashSet<String>; 3] {
    let mut k: [HashSet<String>; 3] = Default::default();
    for g in groups {
        k[g.stage].extend(g.nodes.iter().cloned());
    }
    k
}

/// The mixed-precision search: `ranking` (one-int8 sweep rows) orders the groups by the share
/// of the target budget they use alone (ties: execution order); they are kept in f32 one by one
/// until `targets` hold, then each kept group (the last added first) goes back to int8 if the
/// targets still hold without it. When even all groups in f32 miss, everything ranked stays f32.
/// `progress(step, label)` names each configuration tried.
pub fn auto(
    p: &Pipeline,
    ranking: &[Row],
    reference: &[Outcome],
    eval: &EvalSet,
    seed: u64,
    targets: &Targets,
    mut progress: impl FnMut(usize, &str),
) -> Result<Auto> {
    let mut order: Vec<(usize, f64)> = ranking
        .iter()
        .enumerate()
        .map(|(i, r)| (i, r.task.worst(targets)))
        .collect();
    order.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut step = 0;
    progress(step, "all int8");
    let (mut cur, mut out) = p.evaluate(&Default::default(), reference, eval, seed)?;
    let mut trail = vec![("all int8".to_string(), cur.clone(), true)];
    let mut kept: Vec<Group> = Vec::new();
    let mut graphs = p.build(&Default::default())?;
    for &(i, _) in &order {
        if cur.meets(targets) {
            break;
        }
        let g = ranking[i].group.clone();
        step += 1;
        progress(step, &format!("+ {}", g.label()));
        kept.push(g.clone());
        let keep = keep_sets(&kept);
        graphs[g.stage] = p.quantized(g.stage, &keep[g.stage])?;
        let mut changed = [false; 3];
        changed[g.stage] = true;
        out = p.run(&graphs, changed, &out, eval, seed)?;
        cur = p.task(reference, &out, eval);
        trail.push((format!("+ {}", g.label()), cur.clone(), true));
    }
    if cur.meets(targets) {
        // Prune: the last added first (the earlier ones did the most).
        let mut i = kept.len();
        while i > 0 {
            i -= 1;
            let g = kept[i].clone();
            let mut trial = kept.clone();
            trial.remove(i);
            step += 1;
            progress(step, &format!("- {}", g.label()));
            let keep = keep_sets(&trial);
            let mut tg = graphs.clone();
            tg[g.stage] = p.quantized(g.stage, &keep[g.stage])?;
            let mut changed = [false; 3];
            changed[g.stage] = true;
            let o = p.run(&tg, changed, &out, eval, seed)?;
            let t = p.task(reference, &o, eval);
            let ok = t.meets(targets);
            trail.push((format!("- {}", g.label()), t.clone(), ok));
            if ok {
                kept = trial;
                graphs = tg;
                out = o;
                cur = t;
            }
        }
    }
    Ok(Auto {
        kept,
        trail,
        task: cur,
    })
}
