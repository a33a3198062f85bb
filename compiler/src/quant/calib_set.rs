//! Calibration sets of the heads, derived from encoder inputs (histories): the AR head sees the
//! encoder's `tokens`; the flow head sees `tokens` with the states `x_t` and times `t` of its
//! own sampler trajectory (candidate 0 from a zero base, the others from seeded Gaussian bases,
//! `EULER_STEPS` Euler steps), i.e. exactly the inputs it meets in deployment.
//!
//! Derive them from the current encoder whenever a checkpoint changes: committed tokens of an
//! older encoder would calibrate the heads on inputs they never see.

use crate::error::{Error, Result};
use crate::interp::Interpreter;
use crate::ir::{DType, Graph, Tensor};

use super::CalibSet;

/// Deterministic standard-normal generator (SplitMix64 and Box–Muller), so that a calibration
/// set is reproducible byte for byte.
pub struct Gaussian {
    state: u64,
    spare: Option<f32>,
}

impl Gaussian {
    pub fn new(seed: u64) -> Gaussian {
        Gaussian {
            state: seed,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1].
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    pub fn sample(&mut self) -> f32 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u, v) = (self.uniform(), self.uniform());
        let r = (-2.0 * u.ln()).sqrt();
        let th = std::f64::consts::TAU * v;
        self.spare = Some((r * th.sin()) as f32);
        (r * th.cos()) as f32
    }
}

fn named(g: &Graph, name: &str) -> Option<usize> {
    g.inputs.iter().position(|&i| g.values[i].name == name)
}

fn stack(name: &str, rows: &[Tensor]) -> Result<(String, Tensor)> {
    let mut shape = vec![rows.len()];
    shape.extend_from_slice(rows.first().map_or(&[][..], |t| t.shape()));
    let mut v = Vec::new();
    for r in rows {
        v.extend_from_slice(r.view::<f32>().map_err(|msg| Error::Model {
            model: name.to_string(),
            msg,
        })?);
    }
    let t = Tensor::from_vec(shape, v).map_err(|msg| Error::Model {
        model: name.to_string(),
        msg,
    })?;
    Ok((name.to_string(), t))
}

/// The encoder's outputs on every history: the AR head's calibration arrays
/// (`tokens` [N, ..]) and the tokens themselves.
pub fn encoder_outputs(encoder: &Graph, histories: &CalibSet) -> Result<Vec<Tensor>> {
    let interp = Interpreter::new(encoder)?;
    let mut out = Vec::new();
    for (i, s) in histories.samples.iter().enumerate() {
        let mut o = interp.run(s).map_err(|e| Error::Model {
            model: histories.source.clone(),
            msg: format!("encoder on history {i}: {e}"),
        })?;
        if o.is_empty() {
            return Err(Error::Model {
                model: encoder.source.clone(),
                msg: "the encoder has no output".into(),
            });
        }
        out.push(o.swap_remove(0));
    }
    Ok(out)
}

/// `tokens` arrays for a head that takes only `tokens`.
pub fn tokens_arrays(tokens: &[Tensor]) -> Result<Vec<(String, Tensor)>> {
    Ok(vec![stack("tokens", tokens)?])
}

/// The flow head's calibration arrays `tokens`, `x_t`, `t`: for each of `tokens`, the Euler
/// steps of the sampler (`grid`, see [`crate::codegen::sampler::euler_grid`]) from one set of
/// bases (seeded by `seed` and the index).
pub fn flow_arrays(
    flow: &Graph,
    tokens: &[Tensor],
    grid: &crate::codegen::sampler::EulerGrid,
    seed: u64,
) -> Result<Vec<(String, Tensor)>> {
    let bad = |msg: String| Error::Model {
        model: flow.source.clone(),
        msg: format!("flow calibration set: {msg}"),
    };
    let (Some(it), Some(ix), Some(itime)) =
        (named(flow, "tokens"), named(flow, "x_t"), named(flow, "t"))
    else {
        return Err(bad("the graph needs the inputs tokens, x_t and t".into()));
    };
    let ty = |i: usize| flow.values[flow.inputs[i]].ty.clone();
    let (Some(xty), Some(tty)) = (ty(ix), ty(itime)) else {
        return Err(bad("untyped inputs".into()));
    };
    if xty.dtype != DType::F32 || tty.dtype != DType::F32 || grid.steps() == 0 {
        return Err(bad("x_t and t must be f32 and steps > 0".into()));
    }
    let k = xty.shape.first().copied().unwrap_or(1).max(1);
    let per = xty.numel() / k;
    let interp = Interpreter::new(flow)?;
    let (mut tok_rows, mut x_rows, mut t_rows) = (Vec::new(), Vec::new(), Vec::new());
    for (h, tok) in tokens.iter().enumerate() {
        let mut rng = Gaussian::new(seed.wrapping_add(h as u64));
        let mut x: Vec<f32> = (0..xty.numel())
            .map(|i| if i < per { 0.0 } else { rng.sample() })
            .collect();
        for (&t, &dt) in grid.times().iter().zip(grid.dts()) {
            let tv = vec![t; tty.numel()];
            let xt = Tensor::from_vec(xty.shape.clone(), x.clone()).map_err(&bad)?;
            let tt = Tensor::from_vec(tty.shape.clone(), tv).map_err(&bad)?;
            let mut inputs = vec![Tensor::scalar(0.0f32); 3];
            inputs[it] = tok.clone();
            inputs[ix] = xt.clone();
            inputs[itime] = tt.clone();
            let v = interp.run(&inputs)?;
            let v = v
                .first()
                .and_then(|v| v.view::<f32>().ok())
                .filter(|v| v.len() == x.len())
                .ok_or_else(|| bad("velocity is not shaped like x_t".into()))?;
            for (xi, vi) in x.iter_mut().zip(v) {
                *xi += dt * vi;
            }
            tok_rows.push(tok.clone());
            x_rows.push(xt);
            t_rows.push(tt);
        }
    }
    Ok(vec![
        stack("tokens", &tok_rows)?,
        stack("x_t", &x_rows)?,
        stack("t", &t_rows)?,
    ])
}

/// Every `every`-th sample of `set` (starting at 0), at most `max`.
pub fn subsample(set: &CalibSet, every: usize, max: usize) -> CalibSet {
    CalibSet {
        source: set.source.clone(),
        samples: set
            .samples
            .iter()
            .step_by(every.max(1))
            .take(max)
            .cloned()
            .collect(),
    }
}

/// Concatenates the samples of several sets.
pub fn concat(sets: Vec<CalibSet>) -> CalibSet {
    let source = sets
        .iter()
        .map(|s| s.source.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    CalibSet {
        source,
        samples: sets.into_iter().flat_map(|s| s.samples).collect(),
    }
}

/// The samples of `set` as arrays named after `g`'s inputs, stacked along a new leading axis
/// (the `.npz` layout [`CalibSet::from_arrays`] reads).
pub fn to_arrays(g: &Graph, set: &CalibSet) -> Result<Vec<(String, Tensor)>> {
    let mut out = Vec::new();
    for (i, &id) in g.inputs.iter().enumerate() {
        let rows: Vec<Tensor> = set.samples.iter().map(|s| s[i].clone()).collect();
        let name = g.values[id].name.clone();
        let dtype = rows.first().map_or(DType::F32, |t| t.dtype());
        let mut shape = vec![rows.len()];
        shape.extend_from_slice(rows.first().map_or(&[][..], |t| t.shape()));
        let mut bytes = Vec::new();
        for r in &rows {
            bytes.extend_from_slice(&r.data().to_le_bytes());
        }
        let data = crate::ir::Data::from_le_bytes(dtype, &bytes).map_err(|msg| Error::Model {
            model: name.clone(),
            msg,
        })?;
        let t = Tensor::new(shape, data).map_err(|msg| Error::Model {
            model: name.clone(),
            msg,
        })?;
        out.push((name, t));
    }
    Ok(out)
}
