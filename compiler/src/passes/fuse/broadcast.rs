//! `broadcast`: compute before broadcasting. A batch that is an `Expand` of one row computes
//! the same thing for every entry; do it once and broadcast the result.
//!
//! ```text
//! Linear(Expand(y, s), W, b)            → Expand(Linear(y, W, b), s with N features)
//! Attention(q, Expand(k₁), Expand(v₁))  → Attention(q, k₁, v₁)     (k₁, v₁ of batch 1)
//! ```
//!
//! In the flow head the K candidates share the encoder tokens (`tokens.expand(K, ·, ·)`): the
//! cross-attention keys and values are then projected once instead of K times, and the
//! attention kernel reads them with a batch stride of 0.

use super::pattern::{Site, View, fused_name, ints, push_typed, rewrite_all};
use crate::error::Result;
use crate::ir::{Graph, ValueId};
use crate::ops::Op;

struct Match {
    nodes: Vec<usize>,
    kind: Kind,
}

enum Kind {
    Linear {
        y: ValueId,
        out: ValueId,
        shape: Vec<usize>,
    },
    Attention {
        k: ValueId,
        v: ValueId,
    },
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

/// `x = Expand(y, ·)` with `y` of `x`'s rank, and `x`'s shape.
fn expand_source(v: &View, x: ValueId) -> Option<(ValueId, Vec<usize>)> {
    let e = v.def_if(x, |o| matches!(o, Op::Expand(_)))?;
    let y = v.input(e, 0)?;
    let (yt, xt) = (v.ty(y)?, v.ty(x)?);
    (yt.rank() == xt.rank() && yt.shape != xt.shape).then(|| (y, xt.shape.clone()))
}

fn find(v: &View, at: usize) -> Option<Match> {
    match v.op(at) {
        Op::Linear(_) => {
            // A residual would have the expanded shape: leave those alone.
            if v.node(at).inputs.get(3).copied().flatten().is_some() {
                return None;
            }
            let (y, _) = expand_source(v, v.input(at, 0)?)?;
            let yt = v.ty(y)?;
            let out = v.output(at, 0)?;
            let ot = v.ty(out)?;
            // Only the rows broadcast, not the features.
            if yt.shape.last() != v.ty(v.input(at, 0)?)?.shape.last() {
                return None;
            }
            Some(Match {
                nodes: vec![at],
                kind: Kind::Linear {
                    y,
                    out,
                    shape: ot.shape.clone(),
                },
            })
        }
        Op::Attention(_) => {
            let node = v.node(at);
            if node.inputs.iter().skip(3).any(|i| i.is_some()) {
                return None; // masks and caches keep their batch
            }
            let (k1, ks) = expand_source(v, v.input(at, 1)?)?;
            let (v1, vs) = expand_source(v, v.input(at, 2)?)?;
            let same_but_batch = |src: ValueId, full: &[usize]| {
                v.ty(src)
                    .is_some_and(|t| t.shape[0] == 1 && t.shape[1..] == full[1..])
            };
            (same_but_batch(k1, &ks) && same_but_batch(v1, &vs)).then(|| Match {
                nodes: vec![at],
                kind: Kind::Attention { k: k1, v: v1 },
            })
        }
        _ => None,
    }
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let at = m.nodes[0];
        let name = fused_name(g, &m.nodes, "broadcast");
        match m.kind {
            Kind::Linear { y, out, shape } => {
                let node = g.nodes[at].clone();
                let mut inputs = node.inputs.clone();
                inputs[0] = Some(y);
                let lin = push_typed(g, &format!("{name}/linear"), node.op, inputs, 1)[0];
                let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
                let Some(s) = ints(g, format!("{name}/shape"), &dims) else {
                    return;
                };
                let op = Op::Expand(crate::ops::expand::Expand);
                let e = push_typed(g, &name, op, vec![Some(lin), Some(s)], 1)[0];
                g.replace_uses(out, e);
            }
            Kind::Attention { k, v } => {
                g.nodes[at].inputs[1] = Some(k);
                g.nodes[at].inputs[2] = Some(v);
            }
        }
    }))
}
