//! `gather_linear`: algebra across gathers. A `Linear` whose input is a `Concat` (along the
//! features) with parts that are rows looked up in constant tables is split per part:
//!
//! ```text
//! Linear(Concat(Gather(T₁, i₁), Expand(c), p), W, b)
//!   = Gather(T₁·W₁ + b, i₁) + Linear(c, W₂) + Linear(p, W₃)      (W₁, W₂, W₃: row blocks of W)
//! ```
//!
//! `T₁·W₁` is folded at compile time (in f64), so the lookup part costs no multiply at run time;
//! an `Expand`ed part is projected before it is broadcast (once instead of per row); the other
//! parts keep a smaller `Linear`, which takes the sum of the lookups as its residual. The terms
//! are summed in the order their inputs become available, so that terms which are the same at
//! every decode step (a mode embedding, a pooled context) are summed first and `cse` can share
//! their sum between steps. An activation moves after the sum.

use super::pattern::{Site, View, constant, fused_name, push_typed};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::add::Add;
use crate::ops::common::norm_axis;
use crate::ops::linear::{Act, Linear};

/// One part of the concatenated input, with its first row in `W`.
enum Part {
    /// `Gather(table, idx)` along axis 0 of a constant `[V, d]` table.
    Lookup {
        table: Tensor,
        idx: ValueId,
    },
    /// `Expand(y, ·)` with `y` of the same rank.
    Broadcast {
        y: ValueId,
    },
    Other {
        x: ValueId,
    },
}

struct Match {
    nodes: Vec<usize>,
    out: ValueId,
    act: Act,
    /// `W` [K, N] as f32 rows.
    w: Vec<f32>,
    n: usize,
    bias: Option<Vec<f32>>,
    /// (part, first row in W, width, readiness).
    parts: Vec<(Part, usize, usize, usize)>,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn find(v: &View, at: usize) -> Option<Match> {
    let Op::Linear(lin) = v.op(at) else {
        return None;
    };
    let node = v.node(at);
    if node.inputs.get(3).copied().flatten().is_some() {
        return None;
    }
    let x = v.input(at, 0)?;
    let xt = v.ty(x)?;
    let w = v.konst(v.input(at, 1)?)?;
    let [k, n] = w.shape()[..] else { return None };
    let bias = match node.inputs.get(2).copied().flatten() {
        Some(b) => Some(v.konst(b)?.view::<f32>().ok()?.to_vec()),
        None => None,
    };
    let cat = v.def_if(x, |o| matches!(o, Op::Concat(_)))?;
    let Op::Concat(c) = v.op(cat) else {
        return None;
    };
    if norm_axis(c.axis, xt.rank()).ok()? + 1 != xt.rank() {
        return None;
    }
    let ready = |val: ValueId| v.def(val).map_or(0, |d| d + 1);
    let mut parts = Vec::new();
    let mut row = 0;
    for p in v.node(cat).inputs.iter() {
        let p = (*p)?;
        let pt = v.ty(p)?;
        let d = *pt.shape.last()?;
        let part = match v.def(p).map(|d| (d, v.op(d))) {
            Some((g, Op::Gather(ga))) if ga.axis == 0 => {
                let table = v.konst(v.input(g, 0)?);
                match table {
                    Some(t) if t.dtype() == DType::F32 && t.rank() == 2 && t.shape()[1] == d => {
                        let idx = v.input(g, 1)?;
                        (
                            Part::Lookup {
                                table: t.clone(),
                                idx,
                            },
                            ready(idx),
                        )
                    }
                    _ => (Part::Other { x: p }, usize::MAX),
                }
            }
            Some((e, Op::Expand(_))) if v.ty(v.input(e, 0)?)?.rank() == pt.rank() => {
                let y = v.input(e, 0)?;
                (Part::Broadcast { y }, ready(y))
            }
            _ => (Part::Other { x: p }, usize::MAX),
        };
        parts.push((part.0, row, d, part.1));
        row += d;
    }
    if row != k || !parts.iter().any(|p| matches!(p.0, Part::Lookup { .. })) {
        return None;
    }
    Some(Match {
        nodes: vec![at],
        out: v.output(at, 0)?,
        act: lin.act,
        w: w.view::<f32>().ok()?.to_vec(),
        n,
        bias,
        parts,
    })
}

/// Rows `r0..r0+d` of `w` ([K, n]) as a `[d, n]` tensor.
fn rows(w: &[f32], n: usize, r0: usize, d: usize) -> Option<Tensor> {
    Tensor::from_vec(vec![d, n], w.get(r0 * n..(r0 + d) * n)?.to_vec()).ok()
}

/// `table · W[r0..r0+d] (+ bias)`, accumulated in f64.
fn fold_table(
    table: &Tensor,
    w: &[f32],
    n: usize,
    r0: usize,
    bias: Option<&[f32]>,
) -> Option<Tensor> {
    let t = table.view::<f32>().ok()?;
    let (rows_v, d) = (table.shape()[0], table.shape()[1]);
    let mut out = vec![0.0f32; rows_v * n];
    for r in 0..rows_v {
        for j in 0..n {
            let mut acc = bias.map_or(0.0, |b| f64::from(b[j]));
            for c in 0..d {
                acc += f64::from(t[r * d + c]) * f64::from(*w.get((r0 + c) * n + j)?);
            }
            out[r * n + j] = acc as f32;
        }
    }
    Tensor::from_vec(vec![rows_v, n], out).ok()
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(super::pattern::rewrite_all(g, find, |g, mut m| {
        let name = fused_name(g, &m.nodes, "gather_linear");
        m.parts.sort_by_key(|p| p.3);
        let others: Vec<&(Part, usize, usize, usize)> = m
            .parts
            .iter()
            .filter(|p| matches!(p.0, Part::Other { .. }))
            .collect();
        // The bias goes into the remaining Linear, or else into the first lookup table.
        let mut bias_left = if others.is_empty() {
            m.bias.clone()
        } else {
            None
        };
        let mut terms: Vec<ValueId> = Vec::new();
        for (k, (part, r0, d, _)) in m.parts.iter().enumerate() {
            let pname = format!("{name}/part{k}");
            match part {
                Part::Lookup { table, idx } => {
                    let Some(t) = fold_table(table, &m.w, m.n, *r0, bias_left.take().as_deref())
                    else {
                        return;
                    };
                    let tv = constant(g, format!("{pname}/table"), t);
                    let op = Op::Gather(crate::ops::gather::Gather { axis: 0 });
                    terms.push(push_typed(g, &pname, op, vec![Some(tv), Some(*idx)], 1)[0]);
                }
                Part::Broadcast { y } => {
                    let Some(wi) = rows(&m.w, m.n, *r0, *d) else {
                        return;
                    };
                    let wv = constant(g, format!("{pname}/W"), wi);
                    let op = Op::Linear(Linear { act: Act::None });
                    terms.push(push_typed(g, &pname, op, vec![Some(*y), Some(wv), None], 1)[0]);
                }
                Part::Other { .. } => {}
            }
        }
        let mut sum = terms[0];
        for (k, &t) in terms.iter().enumerate().skip(1) {
            let op = Op::Add(Add);
            sum = push_typed(
                g,
                &format!("{name}/sum{k}"),
                op,
                vec![Some(sum), Some(t)],
                1,
            )[0];
        }
        if !others.is_empty() {
            // The remaining parts, concatenated when there are several, with their W rows.
            let xs: Vec<Option<ValueId>> = others
                .iter()
                .map(|p| match p.0 {
                    Part::Other { x } => Some(x),
                    _ => None,
                })
                .collect();
            let mut wrows = Vec::new();
            for p in &others {
                let Some(r) = m.w.get(p.1 * m.n..(p.1 + p.2) * m.n) else {
                    return;
                };
                wrows.extend_from_slice(r);
            }
            let kk = wrows.len() / m.n.max(1);
            let x = if xs.len() == 1 {
                xs[0].unwrap_or(sum)
            } else {
                let rank = g.ty(sum).map_or(2, |t| t.rank()) as i64;
                let op = Op::Concat(crate::ops::concat::Concat { axis: rank - 1 });
                push_typed(g, &format!("{name}/rest"), op, xs, 1)[0]
            };
            let Ok(wt) = Tensor::from_vec(vec![kk, m.n], wrows) else {
                return;
            };
            let wv = constant(g, format!("{name}/W"), wt);
            let bv = m
                .bias
                .clone()
                .and_then(|b| Tensor::from_vec(vec![m.n], b).ok())
                .map(|b| constant(g, format!("{name}/b"), b));
            let op = Op::Linear(Linear { act: Act::None });
            sum = push_typed(
                g,
                &format!("{name}/linear"),
                op,
                vec![Some(x), Some(wv), bv, Some(sum)],
                1,
            )[0];
        }
        if let Some(op) = m.act.op() {
            sum = push_typed(g, &format!("{name}/act"), op, vec![Some(sum)], 1)[0];
        }
        g.replace_uses(m.out, sum);
    }))
}
