//! The rewrite `Linear → QLinear`: per-output-channel symmetric int8 weights, the calibrated
//! per-tensor activation scale and zero point, the bias, activation and residual kept in the epilogue.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::qlinear::{self, QLinear, RowQuant, quantize_value};

/// Weights are symmetric in `-127..=127` (never -128, so the grid is symmetric about 0).
const W_MAX: f32 = 127.0;

/// Per-output-channel symmetric quantisation of `w [K, N]`: `(w_q [K, N] i8, w_scale [N])`.
pub fn quantize_weight(w: &Tensor) -> std::result::Result<(Tensor, Tensor), String> {
    let [k, n] = w.shape()[..] else {
        return Err(format!("weight must be [K, N], found {}", w.ty()));
    };
    let v = w.view::<f32>()?;
    let scales: Vec<f32> = (0..n)
        .map(|j| {
            let m = (0..k).map(|i| v[i * n + j].abs()).fold(0.0f32, f32::max);
            if m > 0.0 && m.is_finite() {
                m / W_MAX
            } else {
                1.0
            }
        })
        .collect();
    let q: Vec<i8> = v
        .iter()
        .enumerate()
        .map(|(i, &x)| quantize_value(x, scales[i % n], 0).max(-127))
        .collect();
    Ok((
        Tensor::from_vec(vec![k, n], q)?,
        Tensor::from_vec(vec![n], scales)?,
    ))
}

fn constant(g: &mut Graph, name: String, t: Tensor) -> ValueId {
    let id = g.add_value(name, Some(t.ty()));
    g.values[id].konst = Some(Arc::new(t));
    id
}

/// `w [K, N]` with row `k` multiplied by `s[k]`.
pub fn scale_rows(w: &Tensor, s: &[f32]) -> std::result::Result<Tensor, String> {
    let [k, n] = w.shape()[..] else {
        return Err(format!("weight must be [K, N], found {}", w.ty()));
    };
    if s.len() != k {
        return Err(format!("{} channel scales for K = {k}", s.len()));
    }
    let v = w.view::<f32>()?;
    let out: Vec<f32> = v.iter().enumerate().map(|(i, &x)| x * s[i / n]).collect();
    Tensor::from_vec(vec![k, n], out)
}

/// Rewrites node `ni` (a `Linear` with a constant f32 weight) into a `QLinear` whose input is
/// quantised with `x_scale` and `x_zero_point` (0: symmetric, no zero-point input), and with
/// `channel` (per-input-channel factors `s[k]`, all > 0) column `k` with `x_scale · s[k]`, the
/// weight's row `k` multiplied by `s[k]` before it is quantised. With `gram` (the input's
/// `Σ xᵀx`, `K × K`) the weight is rounded by [`super::gptq`] instead of to nearest.
pub fn rewrite(
    g: &mut Graph,
    ni: usize,
    x_scale: f32,
    x_zero_point: i8,
    channel: Option<&[f32]>,
    gram: Option<&[f64]>,
    rows: RowQuant,
) -> Result<()> {
    let fail = |g: &Graph, msg: String| Error::Model {
        model: g.source.clone(),
        msg: format!("quantizing node '{}': {msg}", g.nodes[ni].name),
    };
    let Op::Linear(lin) = &g.nodes[ni].op else {
        return Err(fail(g, "not a Linear".into()));
    };
    let act = lin.act;
    let inputs = g.nodes[ni].inputs.clone();
    let at = |i: usize| inputs.get(i).copied().flatten();
    let (Some(x), Some(w)) = (at(0), at(1)) else {
        return Err(fail(g, "missing x or W".into()));
    };
    let wt = g.values[w]
        .konst
        .clone()
        .filter(|t| t.dtype() == DType::F32)
        .ok_or_else(|| fail(g, "W is not an f32 constant".into()))?;
    if rows == RowQuant::Static && !(x_scale > 0.0 && x_scale.is_finite()) {
        return Err(fail(
            g,
            format!("activation scale {x_scale} is not finite and > 0"),
        ));
    }
    if let Some(c) = channel
        && !c.iter().all(|v| *v > 0.0 && v.is_finite())
    {
        return Err(fail(g, "channel scales must be finite and > 0".into()));
    }
    let wt = match channel {
        Some(c) => Arc::new(scale_rows(&wt, c).map_err(|e| fail(g, e))?),
        None => wt,
    };
    let (mut wq, ws) = quantize_weight(&wt).map_err(|e| fail(g, e))?;
    if let (Some(h), [k, n]) = (gram, wt.shape()) {
        // The smoothed input is x / s: its second moment is H / (s sᵀ).
        let h: Vec<f64> = match channel {
            Some(c) => h
                .iter()
                .enumerate()
                .map(|(i, &v)| v / (f64::from(c[i / k]) * f64::from(c[i % k])))
                .collect(),
            None => h.to_vec(),
        };
        let (w32, s32) = (wt.view::<f32>(), ws.view::<f32>());
        if let (Ok(w32), Ok(s32)) = (w32, s32)
            && let Some(q) = super::gptq::round(w32, *k, *n, s32, &h)
        {
            wq = Tensor::from_vec(vec![*k, *n], q).map_err(|e| fail(g, e))?;
        }
    }
    let name = g.nodes[ni].name.clone();
    let wq = constant(g, format!("{name}/w_int8"), wq);
    let ws = constant(g, format!("{name}/w_scale"), ws);
    // Dynamic rows find their own parameters: no scale, zero point or channel scales.
    let dynamic = rows != RowQuant::Static;
    if dynamic && channel.is_some() {
        return Err(fail(
            g,
            "per-channel scales need static activation parameters".into(),
        ));
    }
    let xs = (!dynamic).then(|| constant(g, format!("{name}/x_scale"), Tensor::scalar(x_scale)));
    let mut new_inputs = vec![None; qlinear::SLOTS];
    new_inputs[qlinear::X] = Some(x);
    new_inputs[qlinear::W] = Some(wq);
    new_inputs[qlinear::W_SCALE] = Some(ws);
    new_inputs[qlinear::X_SCALE] = xs;
    if x_zero_point != 0 && !dynamic {
        new_inputs[qlinear::X_ZERO_POINT] = Some(constant(
            g,
            format!("{name}/x_zero_point"),
            Tensor::scalar(x_zero_point),
        ));
    }
    new_inputs[qlinear::BIAS] = at(2);
    new_inputs[qlinear::RESIDUAL] = at(3);
    if let Some(c) = channel {
        let t = Tensor::from_vec(vec![c.len()], c.to_vec()).map_err(|e| fail(g, e))?;
        new_inputs[qlinear::X_CHANNEL_SCALE] =
            Some(constant(g, format!("{name}/x_channel_scale"), t));
    }
    let node = &mut g.nodes[ni];
    node.op = Op::QLinear(QLinear { act, rows });
    node.inputs = new_inputs;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_per_channel_symmetric() {
        let w = Tensor::from_vec(vec![2, 3], vec![127.0f32, -254.0, 0.0, -63.5, 2.0, 0.0]).unwrap();
        let (q, s) = quantize_weight(&w).unwrap();
        assert_eq!(s.view::<f32>().unwrap(), &[1.0, 2.0, 1.0]);
        assert_eq!(q.view::<i8>().unwrap(), &[127, -127, 0, -64, 1, 0]);
    }
}
