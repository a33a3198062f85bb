//! `gru_input`: a one-step forward `GRU` (what `gru_cell` makes of a GRUCell, or `nn.GRU`
//! called one step at a time) → `Linear` for the input product `x·Wᵀ + Wb` and `GruGates` for
//! the rest of the step.
//!
//! ```text
//! GRU(X [1,B,I], W, R, B, h0 [1,B,H]) → Y_h      becomes
//! g = Linear(x [B,I], Wᵀ, Wb);  h' = GruGates(g, h0 [B,H], R, Rb);  Y_h = h' [1,B,H]
//! ```
//!
//! On its own this changes no FLOP count; it exposes the input product to `gather_linear`
//! (an embedding times `W` becomes a table lookup) and to `cse` (an input that is the same at
//! every decode step is projected once).

use super::pattern::{Site, View, constant, fused_name, push_typed, reshape_to, rewrite_all};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::gru::{Activation, Direction};
use crate::ops::gru_gates::GruGates;
use crate::ops::linear::{Act, Linear};

struct Match {
    nodes: Vec<usize>,
    x: ValueId,
    /// The initial state, or zeros when the GRU has none.
    h0: Result<ValueId, Tensor>,
    y: Option<ValueId>,
    y_h: Option<ValueId>,
    batch: usize,
    input: usize,
    hidden: usize,
    /// `Wᵀ` [I, 3H].
    wt: Tensor,
    r: Tensor,
    wb: Option<Tensor>,
    rb: Option<Tensor>,
    lbr: bool,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn find(v: &View, n: usize) -> Option<Match> {
    let Op::GRU(op) = v.op(n) else { return None };
    let default_acts = op
        .activations
        .iter()
        .all(|a| *a == (Activation::Sigmoid, Activation::Tanh));
    if op.direction != Direction::Forward || op.clip.is_some() || op.batch_major || !default_acts {
        return None;
    }
    let node = v.node(n);
    if node.inputs.get(4).copied().flatten().is_some() {
        return None; // sequence_lens
    }
    let x = v.input(n, 0)?;
    let xt = v.ty(x)?;
    let [1, batch, input] = xt.shape[..] else {
        return None;
    };
    if xt.dtype != DType::F32 {
        return None;
    }
    let w = v.konst(v.input(n, 1)?)?;
    let r = v.konst(v.input(n, 2)?)?;
    let [1, h3, wi] = w.shape()[..] else {
        return None;
    };
    let hidden = h3 / 3;
    if wi != input || h3 != 3 * hidden || r.shape() != [1, h3, hidden] {
        return None;
    }
    let (wb, rb) = match node.inputs.get(3).copied().flatten() {
        None => (None, None),
        Some(b) => {
            let b = v.konst(b)?.view::<f32>().ok()?;
            if b.len() != 6 * hidden {
                return None;
            }
            let wb = Tensor::from_vec(vec![h3], b[..h3].to_vec()).ok()?;
            let rb = Tensor::from_vec(vec![h3], b[h3..].to_vec()).ok()?;
            (Some(wb), Some(rb))
        }
    };
    let wv = w.view::<f32>().ok()?;
    let mut wt = vec![0.0f32; h3 * input];
    for o in 0..h3 {
        for i in 0..input {
            wt[i * h3 + o] = wv[o * input + i];
        }
    }
    // Read through the `Unsqueeze`/`Reshape` that made `[1, B, I]` of a `[B, I]` value.
    let x = match v.def(x).map(|d| (d, v.op(d))) {
        Some((d, Op::Unsqueeze(_) | Op::Reshape(_)))
            if v.input(d, 0)
                .and_then(|i| v.ty(i))
                .is_some_and(|t| t.shape == [batch, input]) =>
        {
            v.input(d, 0)?
        }
        _ => x,
    };
    let h0 = match node.inputs.get(5).copied().flatten() {
        Some(h) => match v.def(h).map(|d| (d, v.op(d))) {
            Some((d, Op::Unsqueeze(_) | Op::Reshape(_)))
                if v.input(d, 0)
                    .and_then(|i| v.ty(i))
                    .is_some_and(|t| t.shape == [batch, hidden]) =>
            {
                Some(v.input(d, 0)?)
            }
            _ => Some(h),
        },
        None => None,
    };
    Some(Match {
        nodes: vec![n],
        x,
        h0: match h0 {
            Some(h0) => Ok(h0),
            None => Err(Tensor::from_vec(vec![batch, hidden], vec![0.0f32; batch * hidden]).ok()?),
        },
        y: v.output(n, 0)
            .filter(|&y| !v.readers(y).is_empty() || v.is_output(y)),
        y_h: v.output(n, 1),
        batch,
        input,
        hidden,
        wt: Tensor::from_vec(vec![input, h3], wt).ok()?,
        r: r.clone().reshaped(vec![h3, hidden]).ok()?,
        wb,
        rb,
        lbr: op.linear_before_reset,
    })
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "gru_input");
        let (b, h) = (m.batch, m.hidden);
        let x2 = reshape_to(g, &format!("{name}/x"), m.x, &[b, m.input]);
        let w = constant(g, format!("{name}/Wt"), m.wt);
        let wb = m.wb.map(|t| constant(g, format!("{name}/Wb"), t));
        let lin = Op::Linear(Linear { act: Act::None });
        let gates = push_typed(
            g,
            &format!("{name}/gates"),
            lin,
            vec![Some(x2), Some(w), wb],
            1,
        )[0];
        let h0 = match m.h0 {
            Ok(h0) => reshape_to(g, &format!("{name}/h0"), h0, &[b, h]),
            Err(zeros) => constant(g, format!("{name}/zeros"), zeros),
        };
        let r = constant(g, format!("{name}/R"), m.r);
        let rb = m.rb.map(|t| constant(g, format!("{name}/Rb"), t));
        let op = Op::GruGates(GruGates {
            linear_before_reset: m.lbr,
        });
        let hn = push_typed(g, &name, op, vec![Some(gates), Some(h0), Some(r), rb], 1)[0];
        if let Some(yh) = m.y_h {
            let v = reshape_to(g, &format!("{name}/y_h"), hn, &[1, b, h]);
            g.replace_uses(yh, v);
        }
        if let Some(y) = m.y {
            let v = reshape_to(g, &format!("{name}/y"), hn, &[1, 1, b, h]);
            g.replace_uses(y, v);
        }
    }))
}
