//! `qkv`: the Q, K and V projections of one input become one product, and the attention reads
//! its three column blocks.
//!
//! ```text
//! Attention(layout(Linear(x, Wq, bq)), layout(Linear(x, Wk, bk)), layout(Linear(x, Wv, bv)))
//!   →  Attention[packed](Reshape(Linear(x, [Wq | Wk | Wv], [bq | bk | bv])))
//! ```
//!
//! Self-attention projects one input three times. One product over the concatenated weight
//! reads the input once (and quantises it once in int8) and fills wider register tiles; the
//! attention kernel addresses Q, K and V as column blocks of its rows (`Layout` strides), so
//! nothing is copied. Applies when the layout ops between each product and the attention keep
//! the element order (traced by index propagation) and the three products share their input,
//! activation and `K`. Each output element is computed by exactly the operations it was before,
//! so results are bit-identical. Runs after `linear_slice`, which splits the exporters' packed
//! projections into one product per block.

use super::pattern::{
    Site, View, constant, fused_name, iota, layout_source, push_typed, reshape_to,
};
use crate::error::Result;
use std::sync::Arc;

use crate::ir::{DType, Graph, Tensor};
use crate::ops::attention::Attention;
use crate::ops::concat::Concat;
use crate::ops::{EvalCtx, Op, Operator};

struct Match {
    nodes: Vec<usize>,
    attention: usize,
    /// The Q, K, V products.
    linears: [usize; 3],
    widths: [usize; 3],
    /// The attention's Q shape `[B, L, Eq]`.
    rows: [usize; 2],
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn find(v: &View, at: usize) -> Option<Match> {
    let Op::Attention(a) = v.op(at) else {
        return None;
    };
    let node = v.node(at);
    // Past key/value and the extra outputs are left alone.
    if a.packed_qkv.is_some()
        || node.inputs.iter().skip(4).any(Option::is_some)
        || node.outputs.iter().skip(1).any(Option::is_some)
    {
        return None;
    }
    let mut linears = [0usize; 3];
    let mut widths = [0usize; 3];
    let mut rows = [0usize; 2];
    for i in 0..3 {
        let input = v.input(at, i)?;
        let ty = v.ty(input)?;
        let &[b, l, e] = ty.shape.as_slice() else {
            return None;
        };
        if ty.dtype != DType::F32 || (i > 0 && [b, l] != rows) {
            return None;
        }
        rows = [b, l];
        // The product whose output, element for element, is this input.
        let want = iota(&ty.shape)?;
        let src = layout_source(v, input, want.view::<i64>().ok()?)?;
        let lin = v.def_if(src, |op| matches!(op, Op::Linear(_)))?;
        v.sole_reader(src)?;
        if v.ty(src)?.shape.last() != Some(&e) {
            return None;
        }
        linears[i] = lin;
        widths[i] = e;
    }
    let [q, k, w] = linears;
    if q == k || k == w || q == w {
        return None;
    }
    let first = v.node(q);
    let act = |n: usize| match v.op(n) {
        Op::Linear(l) => Some(l.act),
        _ => None,
    };
    for &n in &linears {
        let node = v.node(n);
        // One input, one activation, constant weights of one `K`, no residual.
        if act(n) != act(q)
            || v.input(n, 0) != v.input(q, 0)
            || node.inputs.get(3).copied().flatten().is_some()
        {
            return None;
        }
        let wt = v.konst(v.input(n, 1)?)?;
        if wt.dtype() != DType::F32 || wt.shape().len() != 2 {
            return None;
        }
        if wt.shape()[0] != v.konst(v.input(q, 1)?)?.shape()[0] {
            return None;
        }
        // Biases: all three or none (a zero bias added to a product without one could turn
        // a −0 into +0).
        let b = node.inputs.get(2).copied().flatten();
        if b.is_some() != first.inputs.get(2).copied().flatten().is_some() {
            return None;
        }
        if let Some(b) = b {
            v.konst(b)?;
        }
    }
    let mut nodes = vec![at];
    nodes.extend(linears);
    Some(Match {
        nodes,
        attention: at,
        linears,
        widths,
        rows,
    })
}

/// The tensors side by side along their last axis (`[K, e]` → `[K, Σ e]`, `[e]` → `[Σ e]`),
/// by the `Concat` op's own evaluation.
fn side_by_side(ts: &[Arc<Tensor>]) -> Option<Tensor> {
    let axis = ts.first()?.shape().len() as i64 - 1;
    let args: Vec<Option<&Tensor>> = ts.iter().map(|t| Some(&**t)).collect();
    Op::Concat(Concat { axis })
        .eval(&args, &EvalCtx::default())
        .ok()?
        .into_iter()
        .next()
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(super::pattern::rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "qkv");
        let lin = m.linears.map(|n| g.nodes[n].clone());
        // The three weights (and biases: all three have one, or none has, `find` checked)
        // side by side.
        let joined = |g: &Graph, k: usize| -> Option<Tensor> {
            let ts: Option<Vec<Arc<Tensor>>> = lin
                .iter()
                .map(|n| n.inputs.get(k).copied().flatten())
                .map(|id| id.and_then(|i| g.values[i].konst.clone()))
                .collect();
            side_by_side(&ts?)
        };
        let Some(w) = joined(g, 1) else {
            return;
        };
        let bias = match lin[0].inputs.get(2).copied().flatten() {
            None => None,
            Some(_) => match joined(g, 2) {
                Some(b) => Some(constant(g, format!("{name}:b"), b)),
                None => return,
            },
        };
        let w = constant(g, format!("{name}:W"), w);
        let y = push_typed(
            g,
            &format!("{name}/linear"),
            lin[0].op.clone(),
            vec![lin[0].inputs[0], Some(w), bias, None],
            1,
        )[0];
        let total: usize = m.widths.iter().sum();
        let p = reshape_to(
            g,
            &format!("{name}/rows"),
            y,
            &[m.rows[0], m.rows[1], total],
        );
        let node = g.nodes[m.attention].clone();
        let Op::Attention(a) = &node.op else {
            return;
        };
        let op = Op::Attention(Attention {
            packed_qkv: Some(m.widths),
            ..a.clone()
        });
        let mut inputs = node.inputs.clone();
        inputs[0] = Some(p);
        inputs[1] = None;
        inputs[2] = None;
        let out = push_typed(g, &name, op, inputs, 1)[0];
        if let Some(old) = node.outputs[0] {
            g.replace_uses(old, out);
        }
    }))
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use crate::import::{self, ImportOptions};
    use crate::ir::Graph;
    use crate::ops::Op;

    /// A shipped model with every rewrite before `qkv` applied.
    fn before_qkv(rel: &str) -> Graph {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(rel);
        let mut g = import::load(&p, &ImportOptions::default()).unwrap();
        crate::passes::simplify(&mut g).unwrap();
        for r in super::super::REWRITES
            .iter()
            .take_while(|r| r.name != "qkv")
        {
            if (r.run)(&mut g).unwrap() > 0 {
                crate::passes::simplify(&mut g).unwrap();
            }
        }
        g
    }

    /// Sites on a real model; the rewritten graph is bit-identical to the original on its
    /// golden sets and has `sites` fewer products per merge (three become one).
    fn check(rel: &str, sites: usize) {
        let a = before_qkv(rel);
        let mut b = a.clone();
        assert_eq!(super::run(&mut b).unwrap(), sites, "{rel}");
        crate::passes::simplify(&mut b).unwrap();
        let linears = |g: &Graph| {
            g.nodes
                .iter()
                .filter(|n| matches!(n.op, Op::Linear(_)))
                .count()
        };
        assert_eq!(linears(&a) - linears(&b), 2 * sites, "{rel}");
        super::super::pattern::testing::same_on_goldens(rel, &a, &b);
    }

    #[test]
    fn merges_self_attention_projections_of_the_shipped_models() {
        // Every encoder layer; the flow head's self-attention layers, not its cross-attention
        // (queries and keys/values come from different inputs there).
        check("models/blind/encoder.onnx", 4);
        check("models/blind/flow_head.onnx", 2);
        check("models/fixtures/legacy17/encoder.onnx", 4);
    }
}
