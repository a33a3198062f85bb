//! int8 post-training quantisation, run after [`passes::optimize`](crate::passes::optimize):
//! every `Linear` (fused GEMM: FFN, attention projections, output heads) becomes a
//! [`QLinear`](crate::ops::qlinear): weights int8 symmetric per output channel, the input
//! activation int8 symmetric per tensor with a scale calibrated on data, int32 accumulation,
//! dequantisation with bias, activation and residual in the epilogue, output f32.
//!
//! Everything else stays f32: LayerNorm, softmax, GELU, sigmoid/tanh, the attention score path,
//! the table lookups the `gather_linear` rewrite made of the AR head's GRU input products, and
//! the hidden-state product inside `GruGates` (an f32 GEMV per decode step of 10 rows).
//!
//! | module | |
//! |---|---|
//! | [`calibrate`] | runs the reference interpreter over a calibration set, collects per-tensor statistics of every quantised GEMM input, picks the clipping range ([`Method`]) |
//! | [`quantize`] | the `Linear → QLinear` rewrite and the weight quantiser |
//! | [`npz`] | `.npz` reading and writing (numpy arrays in a zip) |
//! | [`calib_set`] | makes the heads' calibration sets (encoder outputs, flow trajectories) |
//!
//! Layers stay f32 when their name matches a `keep_f32` pattern, or when their reduction
//! length `K` is below [`QuantConfig::min_k`] (default 16): those are the embeddings of raw
//! inputs (e.g. the flow head's 2-d waypoint state), cheap in f32 and where one int8 step of a
//! per-tensor range is a large error.

pub mod calib_set;
pub mod calibrate;
pub mod compare;
pub mod npz;
pub mod quantize;

use std::path::Path;

use crate::error::{Error, Result};
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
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

/// What to quantise and how.
#[derive(Clone, Debug)]
pub struct QuantConfig {
    pub method: Method,
    /// Layers whose (fused) node name contains one of these stay f32. A pattern that matches
    /// no `Linear` is an error (it is probably a typo).
    pub keep_f32: Vec<String>,
    /// Layers with a reduction length below this stay f32.
    pub min_k: usize,
}

impl Default for QuantConfig {
    fn default() -> Self {
        QuantConfig {
            method: Method::Mse,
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
    pub k: usize,
    pub n: usize,
    /// `None` when the layer stays f32 (see `reason`).
    pub x_scale: Option<f32>,
    /// `max |x|` seen in calibration, and the clipping range chosen.
    pub max_abs: f32,
    pub clip: f32,
    pub reason: &'static str,
}

/// What [`quantize_graph`] did.
#[derive(Clone, Debug)]
pub struct QuantReport {
    pub method: Method,
    pub samples: usize,
    pub layers: Vec<Layer>,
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

/// Calibrates `g` (optimised) on `set` and rewrites its `Linear`s into `QLinear`s.
/// `progress(done, total)` is called after each calibration sample.
pub fn quantize_graph(
    g: &mut Graph,
    set: &CalibSet,
    cfg: &QuantConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<QuantReport> {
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
    if set.samples.is_empty() {
        return Err(Error::Model {
            model: set.source.clone(),
            msg: "the calibration set has no samples".into(),
        });
    }
    let mut targets: Vec<ValueId> = lin.iter().map(|&(_, x)| x).collect();
    targets.sort_unstable();
    targets.dedup();
    let total = set.samples.len();
    let stats = calibrate::collect(g, set, &targets, |d| progress(d, total))?;
    let mut layers = Vec::new();
    for &(ni, x) in &lin {
        let name = g.nodes[ni].name.clone();
        let w = g.nodes[ni].inputs.get(1).copied().flatten();
        let (k, n) = match w.and_then(|w| g.ty(w)).map(|t| &t.shape[..]) {
            Some(&[k, n]) => (k, n),
            _ => (0, 0),
        };
        let st = &stats[targets.binary_search(&x).unwrap_or(0)];
        let clip = st.clip(cfg.method);
        let reason = if cfg.keep_f32.iter().any(|p| name.contains(p.as_str())) {
            "kept f32 (--keep-f32)"
        } else if k < cfg.min_k {
            "kept f32 (K below min_k)"
        } else if g.values[x].konst.is_some() {
            "kept f32 (constant input)"
        } else if st.count == 0 {
            "kept f32 (no finite calibration values)"
        } else {
            "int8"
        };
        let x_scale = (reason == "int8").then(|| if clip > 0.0 { clip / 127.0 } else { 1.0 });
        if let Some(s) = x_scale {
            quantize::rewrite(g, ni, s)?;
        }
        layers.push(Layer {
            node: name,
            input: g.values[x].name.clone(),
            k,
            n,
            x_scale,
            max_abs: st.max_abs(),
            clip,
            reason,
        });
    }
    Ok(QuantReport {
        method: cfg.method,
        samples: total,
        layers,
    })
}
