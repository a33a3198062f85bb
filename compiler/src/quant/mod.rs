//! int8 post-training quantisation, run after [`passes::optimize`](crate::passes::optimize):
//! every `Linear` (fused GEMM: FFN, attention projections, output heads) becomes a
//! [`QLinear`](crate::ops::qlinear): weights int8 symmetric per output channel, int32
//! accumulation, dequantisation with bias, activation and residual in the epilogue, output f32.
//! What [`QuantConfig`] chooses:
//!
//! - the activation's parameters ([`Granularity`]): static per tensor (a clipping range from
//!   calibration, [`Method`]), static per input channel (SmoothQuant smoothing), or dynamic per
//!   row (each row's own range at run time), 8-bit symmetric or asymmetric ([`ActScheme`]) or
//!   16-bit symmetric ([`Granularity::Row16`], int8 weights times 16-bit rows);
//! - the weights' rounding ([`WeightRounding`]): to nearest, or GPTQ against the calibration
//!   inputs;
//! - which layers stay f32 by their role ([`KeepPolicy`]) or name (`keep_f32`).
//!
//! The default is the configuration that did best in the README's int8 measurements (see there
//! for what it meets).
//!
//! Everything else stays f32: LayerNorm, softmax, GELU, sigmoid/tanh, the attention score path,
//! the table lookups the `gather_linear` rewrite made of the AR head's GRU input products, and
//! the hidden-state product inside `GruGates` (an f32 GEMV per decode step of 10 rows).
//!
//! | module | |
//! |---|---|
//! | [`calibrate`] | runs the reference interpreter over a calibration set, collects the statistics of every quantised GEMM input (range, per-channel extremes, sampled values, `Σ xᵀx`), picks the clipping range ([`Method`]) |
//! | [`quantize`] | the `Linear → QLinear` rewrite and the weight quantiser |
//! | [`gptq`] | error-compensating weight rounding against the calibration inputs |
//! | [`npz`] | `.npz` reading and writing (numpy arrays in a zip) |
//! | [`calib_set`] | makes the heads' calibration sets (encoder outputs, flow trajectories) |
//! | [`compare`] | what int8 costs: outputs, layers and task metrics against f32 and the ground truth |
//! | [`sensitivity`] | per-layer sensitivity sweeps and the mixed-precision search |
//!
//! Layers stay f32 when their name matches a `keep_f32` pattern, when [`KeepPolicy`] keeps
//! their role, or when their reduction length `K` is below [`QuantConfig::min_k`] (default
//! 16): those are the embeddings of raw inputs (e.g. the flow head's 2-d waypoint state), cheap
//! in f32 and where one int8 step of a per-tensor range is a large error.

pub mod calib_set;
pub mod calibrate;
pub mod compare;
pub mod gptq;
pub mod npz;
pub mod quantize;
pub mod sensitivity;

use std::path::Path;

use crate::error::{Error, Result};
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::qlinear::RowQuant;
use crate::testset;

/// How the activation clipping range is chosen from the calibration statistics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Method {
    /// `max |x|` over the calibration set.
    MinMax,
    /// The given percentile of `|x|` (e.g. 99.99).
    Percentile(f32),
    /// The range minimising the squared quantisation error (clipping plus rounding) over the
    /// calibration values, searched over 200 candidates in `(0, max |x|]`.
    Mse,
}

impl Method {
    /// Parses `minmax`, `percentile` (99.99), `percentile:P` or `mse`.
    pub fn parse(s: &str) -> std::result::Result<Method, String> {
        match s {
            "minmax" => Ok(Method::MinMax),
            "mse" => Ok(Method::Mse),
            "percentile" => Ok(Method::Percentile(99.99)),
            _ => match s.strip_prefix("percentile:").map(str::parse::<f32>) {
                Some(Ok(p)) if (50.0..=100.0).contains(&p) => Ok(Method::Percentile(p)),
                _ => Err(format!(
                    "unknown calibration method '{s}' (minmax, percentile, percentile:P with P in 50..=100, mse)"
                )),
            },
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Method::MinMax => f.write_str("minmax"),
            Method::Percentile(p) => write!(f, "percentile:{p}"),
            Method::Mse => f.write_str("mse"),
        }
    }
}

/// How activations are mapped to int8.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActScheme {
    /// Symmetric about 0 (zero point 0): `scale = c / 127` for the clipping range `c`.
    Symmetric,
    /// The 256 levels over the calibrated `[lo, hi]`, with a zero point (uint8-style).
    Asymmetric,
    /// Asymmetric where calibration saw a one-sided input (`min ≥ -ONE_SIDED · max` or the
    /// mirror image; e.g. after GELU or SiLU), symmetric elsewhere.
    Auto,
}

/// An input counts as one-sided for [`ActScheme::Auto`] when the smaller tail is at most
/// this fraction of the larger: a symmetric grid would then leave almost half its levels unused.
pub const ONE_SIDED: f32 = 0.25;

impl ActScheme {
    /// Parses `symmetric`, `asymmetric` or `auto`.
    pub fn parse(s: &str) -> std::result::Result<ActScheme, String> {
        match s {
            "symmetric" => Ok(ActScheme::Symmetric),
            "asymmetric" => Ok(ActScheme::Asymmetric),
            "auto" => Ok(ActScheme::Auto),
            _ => Err(format!(
                "unknown activation scheme '{s}' (symmetric, asymmetric, auto)"
            )),
        }
    }
}

impl std::fmt::Display for ActScheme {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ActScheme::Symmetric => "symmetric",
            ActScheme::Asymmetric => "asymmetric",
            ActScheme::Auto => "auto",
        })
    }
}

/// How finely activation scales are resolved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Granularity {
    /// One scale (and zero point) per input tensor.
    Tensor,
    /// One scale per input channel (the last axis), made integer-friendly by smoothing
    /// (SmoothQuant): channel `k` is divided by `s[k] = max|x_k|^α / max_j |W_kj|^(1-α)` and the
    /// weight's row `k` multiplied by it, so that the activation's per-channel ranges even out
    /// while the weight absorbs the difference, then the smoothed tensor gets one range as
    /// `Method` picks. `α` (0..=1) is the share of the difficulty moved to the weight.
    Channel(f32),
    /// One scale (and zero point) per row (token), found at run time from the row's own range
    /// (`blind_runtime::qgemm::row_params`); calibration only decides symmetric or asymmetric
    /// (with [`ActScheme::Auto`]) and the layer needs no activation constants.
    Row,
    /// [`Granularity::Row`] with 16-bit symmetric rows (`blind_runtime::qgemm::row_scale16`:
    /// 65,535 levels instead of 256; the weights stay int8, W8A16): the same integer products
    /// on an AVX2 core, where the 8-bit rows are widened to 16 bits anyway. A layer with
    /// `K` > [`MAX_K16`](crate::ops::qlinear::MAX_K16) gets 8-bit rows. `--act` does not apply.
    Row16,
}

impl Granularity {
    /// Parses `tensor`, `channel` (α = 0.5), `channel:A`, `row` or `row16`.
    pub fn parse(s: &str) -> std::result::Result<Granularity, String> {
        match s {
            "tensor" => Ok(Granularity::Tensor),
            "row" => Ok(Granularity::Row),
            "row16" => Ok(Granularity::Row16),
            "channel" => Ok(Granularity::Channel(0.5)),
            _ => match s.strip_prefix("channel:").map(str::parse::<f32>) {
                Some(Ok(a)) if (0.0..=1.0).contains(&a) => Ok(Granularity::Channel(a)),
                _ => Err(format!(
                    "unknown granularity '{s}' (tensor, channel, channel:A with A in 0..=1, row, row16)"
                )),
            },
        }
    }
}

impl std::fmt::Display for Granularity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Granularity::Tensor => f.write_str("tensor"),
            Granularity::Channel(a) => write!(f, "channel:{a}"),
            Granularity::Row => f.write_str("row"),
            Granularity::Row16 => f.write_str("row16"),
        }
    }
}

/// How a report names the activations of a configuration: its [`ActScheme`], or "16-bit
/// symmetric" for [`Granularity::Row16`], which the scheme does not apply to.
pub fn act_label(act: ActScheme, granularity: Granularity) -> String {
    match granularity {
        Granularity::Row16 => "16-bit symmetric".to_string(),
        _ => act.to_string(),
    }
}

/// The smoothing factors of [`Granularity::Channel`] for input statistics `st` and weight
/// `w [K, N]`; 1 for a channel whose activation or weight row is all zero.
pub fn smoothing(st: &calibrate::TensorStats, w: &Tensor, alpha: f32) -> Vec<f32> {
    let xs = st.chan_max_abs();
    let [k, n] = w.shape()[..] else {
        return Vec::new();
    };
    let Ok(wv) = w.view::<f32>() else {
        return vec![1.0; k];
    };
    (0..k)
        .map(|c| {
            let wm = wv[c * n..(c + 1) * n]
                .iter()
                .fold(0.0f32, |m, v| m.max(v.abs()));
            let xm = xs.get(c).copied().unwrap_or(0.0);
            let s = (f64::from(xm).powf(f64::from(alpha))
                / f64::from(wm).powf(f64::from(1.0 - alpha))) as f32;
            if xm > 0.0 && wm > 0.0 && s.is_finite() && s > 0.0 {
                s
            } else {
                1.0
            }
        })
        .collect()
}

/// How weights are rounded to their int8 grid (per output channel, symmetric, scale
/// `max |W| / 127` either way).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightRounding {
    /// Each weight to its nearest level.
    Nearest,
    /// Error-compensating ([`gptq`]): input rows in order, each rounding error spread over the
    /// rows not yet rounded so that the layer's output error on the calibration inputs is
    /// small. Layers without calibration second moments fall back to nearest.
    Gptq,
}

impl WeightRounding {
    /// Parses `nearest` or `gptq`.
    pub fn parse(s: &str) -> std::result::Result<WeightRounding, String> {
        match s {
            "nearest" => Ok(WeightRounding::Nearest),
            "gptq" => Ok(WeightRounding::Gptq),
            _ => Err(format!("unknown weight rounding '{s}' (nearest, gptq)")),
        }
    }
}

impl std::fmt::Display for WeightRounding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            WeightRounding::Nearest => "nearest",
            WeightRounding::Gptq => "gptq",
        })
    }
}

/// Which layers stay f32 by their place in the graph (on top of `keep_f32` and `min_k`): by
/// their role ([`KeepRoles`]), and the first `first` layers, in execution order, that the roles
/// and the graph (`min_k`, constant inputs) leave int8; a layer kept f32 by name still counts
/// as one of them.
///
/// The first layers are the products nearest the inputs: in the encoder, the first attention
/// block's projections, which read the embedded raw speed and curvature. The README's
/// sensitivity sweep measures what they cost in int8: of the encoder's 16 int8 layers, keeping
/// its first (the QKV projection) in f32 recovers more of the flow shift than any other layer
/// (likely because a 256-step grid per row blurs the inputs' fine differences before any layer
/// has spread them over many channels).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeepPolicy {
    pub roles: KeepRoles,
    pub first: usize,
}

/// The roles [`KeepPolicy`] keeps f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeepRoles {
    /// Every eligible layer int8.
    None,
    /// The output heads stay f32: every `Linear` whose output reaches an `ArgMax`,
    /// `ExpectedBin` or `TopK` (a logits layer: speed, curvature and mode heads) or a graph
    /// output (a regression head: the flow velocity) through data movement and element-wise
    /// ops only ([`head_layers`]).
    Heads,
    /// [`KeepRoles::Heads`], and the products that feed a recurrent cell: every `Linear` whose
    /// output reaches a `GRU` or `GruGates` that way ([`recurrent_layers`]: the AR decoder's
    /// initial state and its input gates' context part). Their error is fed back at every
    /// decode step.
    HeadsAndRecurrent,
}

impl KeepPolicy {
    /// Every eligible layer int8.
    pub const NONE: KeepPolicy = KeepPolicy::roles(KeepRoles::None);

    /// The policy keeping `roles` and no first layers.
    pub const fn roles(roles: KeepRoles) -> KeepPolicy {
        KeepPolicy { roles, first: 0 }
    }

    /// Parses `none`, `heads` or `heads+gru`, optionally followed by `+first:N` (or `first:N`
    /// alone, for no role).
    pub fn parse(s: &str) -> std::result::Result<KeepPolicy, String> {
        let bad = || {
            format!("unknown keep policy '{s}' (none, heads, heads+gru; each optionally +first:N)")
        };
        let (roles, first) = match s.rsplit_once("first:") {
            Some((head, n)) => {
                let n: usize = n.parse().map_err(|_| bad())?;
                let head = match head {
                    "" => "none",
                    h => h.strip_suffix('+').ok_or_else(bad)?,
                };
                (head, n)
            }
            None => (s, 0),
        };
        let roles = match roles {
            "none" => KeepRoles::None,
            "heads" => KeepRoles::Heads,
            "heads+gru" => KeepRoles::HeadsAndRecurrent,
            _ => return Err(bad()),
        };
        Ok(KeepPolicy { roles, first })
    }

    /// The `Linear` nodes (indices) of `g` the policy's roles keep f32.
    pub fn layers(self, g: &Graph) -> Vec<usize> {
        match self.roles {
            KeepRoles::None => Vec::new(),
            KeepRoles::Heads => head_layers(g),
            KeepRoles::HeadsAndRecurrent => {
                let mut v = head_layers(g);
                v.extend(recurrent_layers(g));
                v.sort_unstable();
                v.dedup();
                v
            }
        }
    }
}

impl std::fmt::Display for KeepPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let roles = match self.roles {
            KeepRoles::None => "none",
            KeepRoles::Heads => "heads",
            KeepRoles::HeadsAndRecurrent => "heads+gru",
        };
        match self.first {
            0 => f.write_str(roles),
            n => write!(f, "{roles}+first:{n}"),
        }
    }
}

/// Ops a layer's output may pass through on its way to a decision, a graph output or a
/// recurrent cell: they move values, act element-wise or sum (an expected curvature that the
/// `expected_bin` rewrite did not fuse: a `ReduceSum` of the softmax times the bin centres),
/// so the layer's error reaches it undiluted by another product.
const PASS_THROUGH: &[&str] = &[
    "Tanh",
    "Sigmoid",
    "Relu",
    "Gelu",
    "Reshape",
    "Squeeze",
    "Unsqueeze",
    "Transpose",
    "Concat",
    "Slice",
    "Split",
    "Gather",
    "Expand",
    "Identity",
    "Cast",
    "Add",
    "GatherAdd",
    "Sub",
    "Mul",
    "Div",
    "Neg",
    "Softmax",
    "ReduceSum",
];

/// The `Linear` nodes (indices) of [`KeepRoles::Heads`]: those from which an `ArgMax`,
/// an `ExpectedBin` (the fused curvature decode), a `TopK` or a graph output is reached
/// through `PASS_THROUGH` ops only.
pub fn head_layers(g: &Graph) -> Vec<usize> {
    layers_reaching(g, &["ArgMax", "ExpectedBin", "TopK"], true)
}

/// The `Linear` nodes (indices) from which a `GRU` or `GruGates` is reached through
/// `PASS_THROUGH` ops only (see [`KeepRoles::HeadsAndRecurrent`]).
pub fn recurrent_layers(g: &Graph) -> Vec<usize> {
    layers_reaching(g, &["GRU", "GruGates"], false)
}

/// The `Linear` nodes from whose output a node of one of `ops` (or, with `outputs`, a graph
/// output) is reached through `PASS_THROUGH` ops only.
fn layers_reaching(g: &Graph, ops: &[&str], outputs: bool) -> Vec<usize> {
    let consumers = g.consumers();
    let mut out = Vec::new();
    for (ni, _) in linears(g) {
        let mut stack: Vec<ValueId> = g.nodes[ni].outputs.iter().flatten().copied().collect();
        let mut seen = std::collections::HashSet::new();
        let mut found = false;
        while let Some(v) = stack.pop() {
            if found {
                break;
            }
            if !seen.insert(v) {
                continue;
            }
            if outputs && g.outputs.contains(&v) {
                found = true;
                break;
            }
            for &c in &consumers[v] {
                let op = g.nodes[c].op_type();
                if ops.contains(&op) {
                    found = true;
                } else if PASS_THROUGH.contains(&op) {
                    stack.extend(g.nodes[c].outputs.iter().flatten().copied());
                }
            }
        }
        if found {
            out.push(ni);
        }
    }
    out
}

/// What to quantise and how.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantConfig {
    pub method: Method,
    pub act: ActScheme,
    pub granularity: Granularity,
    pub weights: WeightRounding,
    pub policy: KeepPolicy,
    /// Layers whose (fused) node name contains one of these stay f32. A pattern that matches
    /// no `Linear` is an error (it is probably a typo).
    pub keep_f32: Vec<String>,
    /// Layers with a reduction length below this stay f32.
    pub min_k: usize,
}

/// The default is the configuration that did best in the README's int8 sweeps: dynamic
/// asymmetric per-row activations, GPTQ weights, output heads, recurrent inputs and the first
/// two layers of each graph in f32 (on the trained models it meets the mode-set, shift and
/// minFDE targets and misses the AR bins target, see the README). `method` applies to static
/// activation ranges only (min-max did best there).
impl Default for QuantConfig {
    fn default() -> Self {
        QuantConfig {
            method: Method::MinMax,
            act: ActScheme::Asymmetric,
            granularity: Granularity::Row,
            weights: WeightRounding::Gptq,
            policy: KeepPolicy {
                roles: KeepRoles::HeadsAndRecurrent,
                first: 2,
            },
            keep_f32: Vec::new(),
            min_k: 16,
        }
    }
}

/// Calibration samples in graph-input order, each shaped like the graph's inputs.
#[derive(Clone, Debug)]
pub struct CalibSet {
    /// Where the samples came from (for error messages).
    pub source: String,
    pub samples: Vec<Vec<Tensor>>,
}

impl CalibSet {
    /// Reads an `.npz` (one array per graph input, named after it, leading axis = samples) or
    /// an ONNX test-set folder (`test_data_set_N/input_K.pb`, or a folder of such folders).
    pub fn load(path: &Path, g: &Graph) -> Result<CalibSet> {
        if path.is_dir() {
            let dirs = if path.join("input_0.pb").exists() {
                vec![path.to_path_buf()]
            } else {
                let mut v: Vec<_> = std::fs::read_dir(path)
                    .map_err(|source| Error::Io {
                        path: path.to_path_buf(),
                        source,
                    })?
                    .flatten()
                    .map(|e| e.path())
                    .filter(|p| {
                        p.is_dir()
                            && p.file_name()
                                .is_some_and(|n| n.to_string_lossy().starts_with("test_data_set_"))
                    })
                    .collect();
                v.sort();
                v
            };
            if dirs.is_empty() {
                return Err(Error::Model {
                    model: path.display().to_string(),
                    msg: "no test_data_set_N folders (and no input_0.pb) in this folder".into(),
                });
            }
            let mut samples = Vec::new();
            for d in &dirs {
                let set = testset::load(d)?;
                let ins = testset::inputs_for(g, &set)?;
                samples.push(conform(g, ins, &d.display().to_string())?);
            }
            return Ok(CalibSet {
                source: path.display().to_string(),
                samples,
            });
        }
        let arrays = npz::read(path)?;
        CalibSet::from_arrays(&path.display().to_string(), &arrays, g)
    }

    /// Splits arrays named after the graph inputs along their leading (sample) axis.
    pub fn from_arrays(source: &str, arrays: &[(String, Tensor)], g: &Graph) -> Result<CalibSet> {
        let bad = |msg: String| Error::Model {
            model: source.to_string(),
            msg,
        };
        let mut n_samples: Option<usize> = None;
        let mut cols = Vec::new();
        for &id in &g.inputs {
            let v = &g.values[id];
            let ty =
                v.ty.as_ref()
                    .ok_or_else(|| bad(format!("input '{}' has no type", v.name)))?;
            let Some((_, t)) = arrays.iter().find(|(n, _)| *n == v.name) else {
                let have: Vec<&str> = arrays.iter().map(|(n, _)| n.as_str()).collect();
                return Err(bad(format!(
                    "no array '{}' for the graph input of that name (arrays: {})",
                    v.name,
                    have.join(", ")
                )));
            };
            let n = t.shape().first().copied().unwrap_or(0);
            let per = t.numel().checked_div(n).unwrap_or(0);
            if n == 0 || per != ty.numel() {
                return Err(bad(format!(
                    "array '{}' is {}: expected [samples, ...] with {} elements per sample (input {ty})",
                    v.name,
                    t.ty(),
                    ty.numel()
                )));
            }
            if *n_samples.get_or_insert(n) != n {
                return Err(bad(format!(
                    "array '{}' has {n} samples, the others {}",
                    v.name,
                    n_samples.unwrap_or(0)
                )));
            }
            cols.push((t.cast(ty.dtype), ty.clone(), per));
        }
        let n = n_samples.unwrap_or(0);
        let mut samples = Vec::with_capacity(n);
        for s in 0..n {
            let mut row = Vec::new();
            for (t, ty, per) in &cols {
                row.push(slice_sample(t, s, *per, &ty.shape).map_err(&bad)?);
            }
            samples.push(row);
        }
        Ok(CalibSet {
            source: source.to_string(),
            samples,
        })
    }
}

fn slice_sample(
    t: &Tensor,
    s: usize,
    per: usize,
    shape: &[usize],
) -> std::result::Result<Tensor, String> {
    macro_rules! take {
        ($($v:ident => $t:ty),*) => {
            match t.dtype() {
                $(DType::$v => Tensor::from_vec(shape.to_vec(), t.view::<$t>()?[s * per..(s + 1) * per].to_vec()),)*
            }
        };
    }
    take!(F32 => f32, F64 => f64, I64 => i64, I32 => i32, I8 => i8, U8 => u8, Bool => bool)
}

/// Casts and reshapes test-set inputs to the graph's input types.
fn conform(g: &Graph, ins: Vec<Tensor>, source: &str) -> Result<Vec<Tensor>> {
    g.inputs
        .iter()
        .zip(ins)
        .map(|(&id, t)| {
            let v = &g.values[id];
            let ty = v.ty.as_ref().ok_or_else(|| Error::Model {
                model: source.to_string(),
                msg: format!("input '{}' has no type", v.name),
            })?;
            if t.numel() != ty.numel() {
                return Err(Error::Model {
                    model: source.to_string(),
                    msg: format!("input '{}' is {}, the graph wants {ty}", v.name, t.ty()),
                });
            }
            t.cast(ty.dtype)
                .reshaped(ty.shape.clone())
                .map_err(|msg| Error::Model {
                    model: source.to_string(),
                    msg,
                })
        })
        .collect()
}

/// One `Linear` the pass looked at.
#[derive(Clone, Debug)]
pub struct Layer {
    /// The fused node's name.
    pub node: String,
    /// The name of its input tensor.
    pub input: String,
    /// Rows (`x`'s elements / `K`), reduction length and output channels.
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// `None` when the layer stays f32 (see `reason`); with dynamic rows the scale a static
    /// range would have had (the kernel finds each row's own).
    pub x_scale: Option<f32>,
    /// The input's zero point (0 when symmetric, dynamic or f32).
    pub zero_point: i8,
    /// Static or dynamic per-row activation parameters (static when f32).
    pub rows: RowQuant,
    /// `max |x|` seen in calibration, and the clipping range chosen (`clip_lo = -clip` when
    /// symmetric).
    pub max_abs: f32,
    pub clip: f32,
    pub clip_lo: f32,
    /// The smallest and largest value seen in calibration.
    pub min: f32,
    pub max: f32,
    pub reason: &'static str,
}

/// What [`quantize_graph`] did.
#[derive(Clone, Debug)]
pub struct QuantReport {
    pub method: Method,
    pub act: ActScheme,
    pub granularity: Granularity,
    pub weights: WeightRounding,
    pub policy: KeepPolicy,
    pub samples: usize,
    pub layers: Vec<Layer>,
}

impl QuantReport {
    /// Multiply-adds of the int8 layers and of all `Linear` layers, per run of the graph.
    pub fn macs(&self) -> (u64, u64) {
        let mac = |l: &Layer| (l.m * l.k * l.n) as u64;
        let int8 = self
            .layers
            .iter()
            .filter(|l| l.x_scale.is_some())
            .map(mac)
            .sum();
        (int8, self.layers.iter().map(mac).sum())
    }
}

/// The `Linear` nodes of `g` and their input values, in execution order.
pub fn linears(g: &Graph) -> Vec<(usize, ValueId)> {
    g.nodes
        .iter()
        .enumerate()
        .filter(|(_, n)| matches!(n.op, Op::Linear(_)))
        .filter_map(|(i, n)| n.inputs.first().copied().flatten().map(|x| (i, x)))
        .collect()
}

/// The statistics of every `Linear` input of one graph over a calibration set: what
/// [`apply`] needs, computed once (a sensitivity sweep applies many configurations).
#[derive(Clone, Debug)]
pub struct Calibration {
    pub samples: usize,
    targets: Vec<ValueId>,
    stats: Vec<calibrate::TensorStats>,
}

impl Calibration {
    fn stats(&self, x: ValueId) -> Option<&calibrate::TensorStats> {
        self.targets.binary_search(&x).ok().map(|i| &self.stats[i])
    }
}

/// Runs `g` (optimised) over `set` and collects the statistics of every `Linear` input.
/// `progress(done, total)` is called after each calibration sample.
pub fn calibrate_graph(
    g: &Graph,
    set: &CalibSet,
    mut progress: impl FnMut(usize, usize),
) -> Result<Calibration> {
    if set.samples.is_empty() {
        return Err(Error::Model {
            model: set.source.clone(),
            msg: "the calibration set has no samples".into(),
        });
    }
    let mut targets: Vec<ValueId> = linears(g).iter().map(|&(_, x)| x).collect();
    targets.sort_unstable();
    targets.dedup();
    let total = set.samples.len();
    let stats = calibrate::collect(g, set, &targets, |d| progress(d, total))?;
    Ok(Calibration {
        samples: total,
        targets,
        stats,
    })
}

/// Calibrates `g` (optimised) on `set` and rewrites its `Linear`s into `QLinear`s.
/// `progress(done, total)` is called after each calibration sample.
pub fn quantize_graph(
    g: &mut Graph,
    set: &CalibSet,
    cfg: &QuantConfig,
    progress: impl FnMut(usize, usize),
) -> Result<QuantReport> {
    check_patterns(g, cfg)?;
    let cal = calibrate_graph(g, set, progress)?;
    apply(g, &cal, cfg, |_| false)
}

/// The `keep_f32` patterns that match a `Linear` of `g` (a pipeline passes one list to all
/// its graphs; each must match somewhere, see [`unmatched_patterns`]).
pub fn patterns_for(g: &Graph, patterns: &[String]) -> Vec<String> {
    let lin = linears(g);
    patterns
        .iter()
        .filter(|p| {
            lin.iter()
                .any(|&(ni, _)| g.nodes[ni].name.contains(p.as_str()))
        })
        .cloned()
        .collect()
}

/// The patterns that match no `Linear` of any of `graphs`, as an error listing the nodes.
pub fn unmatched_patterns(graphs: &[&Graph], patterns: &[String]) -> Result<()> {
    for pat in patterns {
        if graphs
            .iter()
            .all(|g| patterns_for(g, std::slice::from_ref(pat)).is_empty())
        {
            let names: Vec<String> = graphs
                .iter()
                .flat_map(|g| {
                    linears(g)
                        .into_iter()
                        .map(|(ni, _)| g.nodes[ni].name.clone())
                })
                .collect();
            return Err(Error::Model {
                model: graphs.first().map_or(String::new(), |g| g.source.clone()),
                msg: format!(
                    "--keep-f32 '{pat}' matches no Linear node; the Linear nodes are:\n  {}",
                    names.join("\n  ")
                ),
            });
        }
    }
    Ok(())
}

fn check_patterns(g: &Graph, cfg: &QuantConfig) -> Result<()> {
    let lin = linears(g);
    for pat in &cfg.keep_f32 {
        if !lin
            .iter()
            .any(|&(ni, _)| g.nodes[ni].name.contains(pat.as_str()))
        {
            let names: Vec<&str> = lin
                .iter()
                .map(|&(ni, _)| g.nodes[ni].name.as_str())
                .collect();
            return Err(Error::Model {
                model: g.source.clone(),
                msg: format!(
                    "--keep-f32 '{pat}' matches no Linear node; the Linear nodes are:\n  {}",
                    names.join("\n  ")
                ),
            });
        }
    }
    Ok(())
}

/// Whether `cfg` quantises an input with these statistics asymmetrically.
fn asymmetric(st: &calibrate::TensorStats, cfg: &QuantConfig) -> bool {
    let one_sided = st.min >= -ONE_SIDED * st.max || st.max <= -ONE_SIDED * st.min;
    match cfg.act {
        ActScheme::Symmetric => false,
        ActScheme::Asymmetric => true,
        ActScheme::Auto => one_sided,
    }
}

/// The static activation parameters `cfg` picks from one input's statistics.
pub fn act_quant(st: &calibrate::TensorStats, cfg: &QuantConfig) -> calibrate::ActQuant {
    if asymmetric(st, cfg) {
        let (lo, hi) = st.range(cfg.method);
        calibrate::ActQuant::asymmetric(lo, hi)
    } else {
        calibrate::ActQuant::symmetric(st.clip(cfg.method))
    }
}

/// Rewrites the `Linear`s of `g` (the graph `cal` was made on) into `QLinear`s as `cfg` says;
/// a layer whose node name `keep` accepts also stays f32 (mixed precision chosen by the
/// caller, e.g. a sensitivity sweep).
pub fn apply(
    g: &mut Graph,
    cal: &Calibration,
    cfg: &QuantConfig,
    keep: impl Fn(&str) -> bool,
) -> Result<QuantReport> {
    check_patterns(g, cfg)?;
    let lin = linears(g);
    let by_role = cfg.policy.layers(g);
    let heads = if by_role.is_empty() {
        Vec::new()
    } else {
        head_layers(g)
    };
    let empty = calibrate::TensorStats::default();
    let kn = |g: &Graph, ni: usize| {
        let w = g.nodes[ni].inputs.get(1).copied().flatten();
        match w.and_then(|w| g.ty(w)).map(|t| &t.shape[..]) {
            Some(&[k, n]) => (k, n),
            _ => (0, 0),
        }
    };
    // Why the graph (`min_k`, constant input, no calibration values) or a role keeps a layer
    // f32, in that order of precedence, with name patterns and mixed precision between them.
    let by_graph = |ni: usize, x: ValueId| {
        if kn(g, ni).0 < cfg.min_k {
            Some("kept f32 (K below min_k)")
        } else if g.values[x].konst.is_some() {
            Some("kept f32 (constant input)")
        } else if cal.stats(x).is_none_or(|st| st.count == 0) {
            Some("kept f32 (no finite calibration values)")
        } else {
            None
        }
    };
    let by_role_of = |ni: usize| {
        if heads.contains(&ni) {
            Some("kept f32 (output head)")
        } else if by_role.contains(&ni) {
            Some("kept f32 (recurrent input)")
        } else {
            None
        }
    };
    // The first layers are counted among those the roles and the graph leave int8, before any
    // name pattern or mixed-precision choice: keeping one of them f32 by name does not move
    // the count on to the next layer.
    let first: Vec<usize> = (0..lin.len())
        .filter(|&i| {
            let (ni, x) = lin[i];
            by_graph(ni, x).is_none() && by_role_of(ni).is_none()
        })
        .take(cfg.policy.first)
        .collect();
    let reasons: Vec<&'static str> = lin
        .iter()
        .enumerate()
        .map(|(i, &(ni, x))| {
            let name = &g.nodes[ni].name;
            if cfg.keep_f32.iter().any(|p| name.contains(p.as_str())) {
                "kept f32 (--keep-f32)"
            } else if let Some(r) = by_graph(ni, x) {
                r
            } else if keep(name) {
                "kept f32 (mixed precision)"
            } else if let Some(r) = by_role_of(ni) {
                r
            } else if first.contains(&i) {
                "kept f32 (first layers)"
            } else {
                "int8"
            }
        })
        .collect();
    let mut layers = Vec::new();
    for (&(ni, x), &reason) in lin.iter().zip(&reasons) {
        let name = g.nodes[ni].name.clone();
        let (k, n) = kn(g, ni);
        let w = g.nodes[ni].inputs.get(1).copied().flatten();
        let st = cal.stats(x).unwrap_or(&empty);
        let wt = w.and_then(|w| g.values[w].konst.clone());
        // Per-channel smoothing (static scales only).
        let channel = match (cfg.granularity, &wt) {
            (Granularity::Channel(alpha), Some(wt)) if st.chan_min.len() == k && k > 0 => {
                Some(smoothing(st, wt, alpha))
            }
            _ => None,
        };
        let smoothed = channel.as_ref().map(|c| st.smoothed(c));
        let aq = act_quant(smoothed.as_ref().unwrap_or(st), cfg);
        let int8 = reason == "int8";
        let rows = match cfg.granularity {
            Granularity::Row16 if int8 && k <= crate::ops::qlinear::MAX_K16 => RowQuant::Dynamic16,
            Granularity::Row | Granularity::Row16 if int8 => RowQuant::Dynamic {
                asymmetric: asymmetric(st, cfg),
            },
            _ => RowQuant::Static,
        };
        if int8 {
            let gram = match cfg.weights {
                WeightRounding::Nearest => None,
                WeightRounding::Gptq => st.gram_full(),
            };
            quantize::rewrite(
                g,
                ni,
                aq.scale,
                aq.zero_point,
                channel.as_deref(),
                gram.as_deref(),
                rows,
            )?;
        }
        let m = g.ty(x).map_or(0, |t| t.numel() / k.max(1));
        layers.push(Layer {
            node: name,
            input: g.values[x].name.clone(),
            m,
            k,
            n,
            x_scale: int8.then_some(aq.scale),
            zero_point: if int8 && rows == RowQuant::Static {
                aq.zero_point
            } else {
                0
            },
            rows,
            max_abs: st.max_abs(),
            clip: aq.hi,
            clip_lo: aq.lo,
            min: if st.count == 0 { 0.0 } else { st.min },
            max: if st.count == 0 { 0.0 } else { st.max },
            reason,
        });
    }
    Ok(QuantReport {
        method: cfg.method,
        act: cfg.act,
        granularity: cfg.granularity,
        weights: cfg.weights,
        policy: cfg.policy,
        samples: cal.samples,
        layers,
    })
}
