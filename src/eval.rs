//! Open-loop evaluation: top-k minADE, minFDE and miss rate per dataset, subset, method and k
//! (the paper's Table I), for the CTRV baselines and the compiled AR and flow heads.
//!
//! - **Methods** ([`Method`]): `ctrv`, `k-ctrv`, `ar`, `flow` (flow seeded by
//!   [`EvalOptions::seed`], its bases scaled by [`EvalOptions::flow_base_scale`]).
//! - **Subsets** ([`Subset`]): `all` windows, and `moving` ones (speed at "now" ≥
//!   [`MOVING_MIN_SPEED`] = 2 m/s).
//! - **k**: [`EvalOptions::ks`], by default 1, 5, 10. CTRV, AR and flow are predicted once at
//!   the largest k and scored on prefixes (their top-k is the first k of their top-10);
//!   k-CTRV spreads its offsets by k, so it is predicted once per k.
//! - **Rows** ([`Row`]): one per (dataset, subset, method, k), with the window count, mean
//!   minADE and minFDE in metres and the miss rate as a fraction in [0, 1] (see
//!   [`crate::metrics`] for the definitions). [`write_json`] writes them as a JSON list.
//!
//! `precision` picks the f32 or the int8 build of the models for the AR and flow heads.
//! `indicator_off` replaces every history's indicator by `Off` before any method sees it, to
//! measure what the indicator input changes.

use std::io::Write;

use serde::{Deserialize, Serialize};

use crate::baselines::{Ctrv, KCtrv};
use crate::data::Dataset;
use crate::metrics::{Accumulator, WindowMetrics, top_k};
use crate::predictor::{MAX_BASE_SCALE, Precision, base_scale_ok};
use crate::types::{Distribution, HISTORY_LEN, History, Indicator, IntentModel, MAX_K, Trajectory};

/// The k of Table I.
pub const DEFAULT_KS: [usize; 3] = [1, 5, 10];
/// Windows at or above this speed now (m/s) form the `moving` subset.
pub const MOVING_MIN_SPEED: f32 = 2.0;

/// The evaluated predictors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Method {
    Ctrv,
    KCtrv,
    Ar,
    Flow,
}

impl Method {
    pub const ALL: [Self; 4] = [Self::Ctrv, Self::KCtrv, Self::Ar, Self::Flow];

    pub fn name(self) -> &'static str {
        match self {
            Self::Ctrv => "ctrv",
            Self::KCtrv => "k-ctrv",
            Self::Ar => "ar",
            Self::Flow => "flow",
        }
    }

    /// The method of a name as [`Method::name`] writes it.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// A fresh model; the learned heads run the `precision` build of the models, `seed` is
    /// the flow sampler's.
    pub fn model(self, precision: Precision, seed: u64) -> Box<dyn IntentModel> {
        match self {
            Self::Ctrv => Box::new(Ctrv),
            Self::KCtrv => Box::new(KCtrv),
            Self::Ar => precision.ar(),
            Self::Flow => precision.flow(seed),
        }
    }

    /// [`Method::model`] as `opts` asks for it (build, flow seed and base scale); `None` when
    /// the base scale is out of range (see [`EvalOptions::validate`]).
    pub fn model_for(self, opts: &EvalOptions) -> Option<Box<dyn IntentModel>> {
        match self {
            Self::Flow => opts.precision.flow_scaled(opts.seed, opts.flow_base_scale),
            m => Some(m.model(opts.precision, opts.seed)),
        }
    }

    /// Whether top-k is the first k of top-[`MAX_K`] (one prediction serves every k).
    fn prefix_consistent(self) -> bool {
        !matches!(self, Self::KCtrv)
    }
}

/// The evaluated subsets of a dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Subset {
    All,
    Moving,
}

impl Subset {
    pub const ALL: [Self; 2] = [Self::All, Self::Moving];

    pub fn name(self) -> &'static str {
        match self {
            Self::All => "all",
            Self::Moving => "moving",
        }
    }

    pub fn contains(self, h: &History) -> bool {
        match self {
            Self::All => true,
            Self::Moving => h.speed[HISTORY_LEN - 1] >= MOVING_MIN_SPEED,
        }
    }
}

/// What to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOptions {
    pub methods: Vec<Method>,
    /// Values of k, each in 1..=[`MAX_K`].
    pub ks: Vec<usize>,
    /// Every `stride`-th window (≥ 1) ...
    pub stride: usize,
    /// ... and at most this many of them.
    pub limit: Option<usize>,
    /// The flow sampler's seed (each window's bases come from it and the window's history,
    /// [`crate::predictor::history_seed`]).
    pub seed: u64,
    /// The standard deviation of the flow sampler's Gaussian bases (1: as trained; see
    /// [`crate::predictor::FlowPredictor::set_base_scale`]).
    pub flow_base_scale: f32,
    /// Which build of the models the AR and flow heads run.
    pub precision: Precision,
    /// Force every indicator sample to `Off`.
    pub indicator_off: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            methods: Method::ALL.to_vec(),
            ks: DEFAULT_KS.to_vec(),
            stride: 1,
            limit: None,
            seed: 0,
            flow_base_scale: 1.0,
            precision: Precision::F32,
            indicator_off: false,
        }
    }
}

impl EvalOptions {
    /// The window indices of a dataset of `len` windows that are evaluated.
    pub fn windows(&self, len: usize) -> impl Iterator<Item = usize> + use<> {
        (0..len)
            .step_by(self.stride.max(1))
            .take(self.limit.unwrap_or(usize::MAX))
    }

    /// The history a method sees for `h`.
    pub fn prepare(&self, h: &History) -> History {
        let mut h = *h;
        if self.indicator_off {
            h.indicator = [Indicator::Off; HISTORY_LEN];
        }
        h
    }

    /// Checks the options; the message names the offending one.
    pub fn validate(&self) -> Result<(), String> {
        if self.stride == 0 {
            return Err("stride must be at least 1".into());
        }
        if self.ks.is_empty() {
            return Err("no k to evaluate".into());
        }
        if let Some(k) = self.ks.iter().find(|&&k| k == 0 || k > MAX_K) {
            return Err(format!("k = {k} is outside 1..={MAX_K}"));
        }
        if self.methods.is_empty() {
            return Err("no method to evaluate".into());
        }
        let s = self.flow_base_scale;
        if !base_scale_ok(s) {
            return Err(format!(
                "flow base scale {s} is outside (0, {MAX_BASE_SCALE}]"
            ));
        }
        Ok(())
    }
}

/// One line of the results: a (dataset, subset, method, k) cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub dataset: String,
    /// `"all"` or `"moving"`.
    pub subset: String,
    /// `"ctrv"`, `"k-ctrv"`, `"ar"` or `"flow"`.
    pub method: String,
    pub k: usize,
    /// Windows scored.
    pub windows: u64,
    /// Mean minADE (m); null in JSON when no window was scored.
    pub ade_m: Option<f64>,
    /// Mean FDE (m) of the minADE candidate.
    pub fde_m: Option<f64>,
    /// Fraction (0..=1) of windows where no candidate ends within 2 m.
    pub miss_rate: Option<f64>,
}

/// A dataset as the evaluation reads it: name, histories and ground-truth futures.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalSet {
    pub name: String,
    pub histories: Vec<History>,
    pub futures: Vec<Trajectory>,
}

impl EvalSet {
    pub fn len(&self) -> usize {
        self.histories.len().min(self.futures.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl From<&Dataset> for EvalSet {
    fn from(d: &Dataset) -> Self {
        Self {
            name: d.name.clone(),
            histories: (0..d.len()).map(|i| d.history(i)).collect(),
            futures: d.future.clone(),
        }
    }
}

/// One window's results: which subsets it is in, and per method and `k` (method-major) its
/// metrics (`None`: the model gave no candidate).
type WindowResult = ([bool; 2], Vec<Option<WindowMetrics>>);

/// The windows `idx` of `set` scored by `models` (in the order of `opts.methods`);
/// `on_window` is called after each.
fn score_windows(
    set: &EvalSet,
    opts: &EvalOptions,
    models: &mut [Box<dyn IntentModel>],
    idx: &[usize],
    mut on_window: impl FnMut(),
) -> Vec<WindowResult> {
    let kmax = opts.ks.iter().copied().max().unwrap_or(1).min(MAX_K);
    let mut dist = Box::new(Distribution::default());
    let mut out = Vec::with_capacity(idx.len());
    for &i in idx {
        let h = opts.prepare(&set.histories[i]);
        let truth = &set.futures[i];
        let mut metrics = Vec::with_capacity(models.len() * opts.ks.len());
        for (method, model) in opts.methods.iter().zip(models.iter_mut()) {
            if method.prefix_consistent() {
                model.predict(&h, kmax, &mut dist);
            }
            for &k in &opts.ks {
                if !method.prefix_consistent() {
                    model.predict(&h, k, &mut dist);
                }
                metrics.push(top_k(&dist, k, truth));
            }
        }
        out.push((Subset::ALL.map(|s| s.contains(&h)), metrics));
        on_window();
    }
    out
}

/// The rows of `set` from its windows' results, summed in window order.
fn rows_of(set: &EvalSet, opts: &EvalOptions, windows: &[WindowResult]) -> Vec<Row> {
    let nk = opts.ks.len();
    // acc[method][k index][subset]
    let mut acc = vec![vec![[Accumulator::default(); 2]; nk]; opts.methods.len()];
    for (subsets, metrics) in windows {
        for (j, m) in metrics.iter().enumerate() {
            let Some(m) = m else { continue };
            for (si, &inside) in subsets.iter().enumerate() {
                if inside {
                    acc[j / nk][j % nk][si].add(m);
                }
            }
        }
    }
    let mut rows = Vec::new();
    for (si, subset) in Subset::ALL.iter().enumerate() {
        for (mi, method) in opts.methods.iter().enumerate() {
            for (ki, &k) in opts.ks.iter().enumerate() {
                let a = &acc[mi][ki][si];
                let finite = |x: f64| (a.windows > 0).then_some(x);
                rows.push(Row {
                    dataset: set.name.clone(),
                    subset: subset.name().into(),
                    method: method.name().into(),
                    k,
                    windows: a.windows,
                    ade_m: finite(a.ade()),
                    fde_m: finite(a.fde()),
                    miss_rate: finite(a.miss_rate()),
                });
            }
        }
    }
    rows
}

/// Scores `methods` (already built, in the order of `opts.methods`) on `set`. `on_window`
/// is called after every window (for progress).
pub fn evaluate_with(
    set: &EvalSet,
    opts: &EvalOptions,
    models: &mut [Box<dyn IntentModel>],
    on_window: impl FnMut(),
) -> Vec<Row> {
    let idx: Vec<usize> = opts.windows(set.len()).collect();
    let windows = score_windows(set, opts, models, &idx, on_window);
    rows_of(set, opts, &windows)
}

/// The models of `opts.methods`, fresh, for options that [`EvalOptions::validate`] accepted
/// (a base scale it would reject is taken as 1).
fn models(opts: &EvalOptions) -> Vec<Box<dyn IntentModel>> {
    opts.methods
        .iter()
        .map(|m| {
            m.model_for(opts)
                .unwrap_or_else(|| m.model(opts.precision, opts.seed))
        })
        .collect()
}

/// [`evaluate_with`] on fresh models; an error from [`EvalOptions::validate`] when `opts`
/// are not valid.
pub fn evaluate(
    set: &EvalSet,
    opts: &EvalOptions,
    on_window: impl FnMut(),
) -> Result<Vec<Row>, String> {
    opts.validate()?;
    Ok(evaluate_with(set, opts, &mut models(opts), on_window))
}

/// [`evaluate`] on up to `threads` threads, each with its own models and a contiguous block
/// of the windows. The sums run in window order after all blocks are done, and each model's
/// prediction depends only on its input, so the rows equal [`evaluate`]'s bit for bit on any
/// thread count. The same error as [`evaluate`] for options that are not valid.
pub fn evaluate_on(
    set: &EvalSet,
    opts: &EvalOptions,
    threads: usize,
    on_window: impl Fn() + Sync,
) -> Result<Vec<Row>, String> {
    opts.validate()?;
    let idx: Vec<usize> = opts.windows(set.len()).collect();
    let windows = crate::par::par_blocks(idx.len(), threads, |range| {
        score_windows(set, opts, &mut models(opts), &idx[range], &on_window)
    });
    Ok(rows_of(set, opts, &windows))
}

/// Writes `rows` as a pretty-printed JSON list.
pub fn write_json(rows: &[Row], mut w: impl Write) -> std::io::Result<()> {
    serde_json::to_writer_pretty(&mut w, rows).map_err(std::io::Error::other)?;
    writeln!(w)
}

fn cell(r: Option<&Row>) -> String {
    match r {
        Some(Row {
            ade_m: Some(a),
            fde_m: Some(f),
            miss_rate: Some(m),
            ..
        }) => format!("{a:.2}/{f:.2}/{:.1}", 100.0 * m),
        _ => "-".into(),
    }
}

/// Table I: per subset, one row per (method, dataset), one column per k, cells
/// `ADE/FDE/MR%`.
pub fn format_table(rows: &[Row]) -> String {
    let mut ks: Vec<usize> = rows.iter().map(|r| r.k).collect();
    ks.sort_unstable();
    ks.dedup();
    let mut out = String::new();
    for subset in Subset::ALL.map(Subset::name) {
        let in_subset: Vec<&Row> = rows.iter().filter(|r| r.subset == subset).collect();
        if in_subset.is_empty() {
            continue;
        }
        let mut keys: Vec<(usize, &str, &str)> = Vec::new();
        let mut datasets: Vec<&str> = Vec::new();
        for r in &in_subset {
            if !datasets.contains(&r.dataset.as_str()) {
                datasets.push(&r.dataset);
            }
        }
        for r in &in_subset {
            let order = Method::from_name(&r.method).map_or(usize::MAX, |m| m as usize);
            let key = (order, r.method.as_str(), r.dataset.as_str());
            if !keys.contains(&key) {
                keys.push(key);
            }
        }
        keys.sort_by_key(|&(o, m, d)| (o, m, datasets.iter().position(|x| *x == d)));
        let dw = datasets.iter().map(|d| d.len()).max().unwrap_or(7).max(7);
        out.push_str(&format!(
            "subset: {subset}   (ADE m / FDE m / MR %)\n{:<8} {:<dw$} {:>8}",
            "method", "dataset", "windows"
        ));
        for k in &ks {
            out.push_str(&format!(" {:>18}", format!("k={k}")));
        }
        out.push('\n');
        for (_, method, dataset) in keys {
            let find = |k: usize| {
                in_subset
                    .iter()
                    .copied()
                    .find(|r| r.method == method && r.dataset == dataset && r.k == k)
            };
            let windows = ks.iter().find_map(|&k| find(k)).map_or(0, |r| r.windows);
            out.push_str(&format!("{method:<8} {dataset:<dw$} {windows:>8}"));
            for &k in &ks {
                out.push_str(&format!(" {:>18}", cell(find(k))));
            }
            out.push('\n');
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_stride_and_limit() {
        let o = EvalOptions {
            stride: 3,
            limit: Some(2),
            ..EvalOptions::default()
        };
        assert_eq!(o.windows(10).collect::<Vec<_>>(), [0, 3]);
        assert_eq!(EvalOptions::default().windows(3).count(), 3);
    }

    #[test]
    fn validate_names_the_bad_option() {
        let bad = EvalOptions {
            ks: vec![1, 11],
            ..EvalOptions::default()
        };
        assert!(bad.validate().unwrap_err().contains("k = 11"));
        for s in [0.0, -1.0, 4.5, f32::NAN] {
            let bad = EvalOptions {
                flow_base_scale: s,
                ..EvalOptions::default()
            };
            assert!(bad.validate().unwrap_err().contains("base scale"), "{s}");
        }
        assert!(EvalOptions::default().validate().is_ok());
    }

    #[test]
    fn method_names_round_trip() {
        for m in Method::ALL {
            assert_eq!(Method::from_name(m.name()), Some(m));
            for p in Precision::ALL {
                assert_eq!(m.model(p, 0).name(), m.name());
            }
        }
    }
}
