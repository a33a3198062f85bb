//! Graph passes on the IR. Each is a small named rewrite:
//!
//! | pass | what it does |
//! |---|---|
//! | [`infer_and_fold`] | topological sort (reports cycles), static shape inference, constant folding |
//! | [`remove_identities`] | reroutes readers of `Identity` outputs to the input |
//! | [`eliminate_dead`] | drops nodes whose outputs no graph output needs |
//!
//! [`simplify`] runs them in that order; after it, every value has a static type, the nodes are
//! in execution order, and every node that could be computed at compile time is gone.
//! [`optimize`] then applies the fusion rewrites of [`fuse`].

use std::collections::VecDeque;
use std::sync::Arc;

use crate::error::{Error, NodeProblem, Result};
use crate::ir::Graph;
use crate::ops::{Fact, Op, Operator};

pub mod fuse;
pub mod hoist;

/// [`simplify`], then every fusion rewrite: what code generation compiles.
pub fn optimize(g: &mut Graph) -> Result<Vec<(&'static str, usize)>> {
    simplify(g)?;
    fuse::fuse(g)
}

/// Runs the simplifying passes of this module.
pub fn simplify(g: &mut Graph) -> Result<()> {
    infer_and_fold(g)?;
    remove_identities(g);
    eliminate_dead(g);
    Ok(())
}

fn node_error(g: &Graph, ni: usize, msg: String) -> Error {
    Error::Node {
        model: g.source.clone(),
        problem: NodeProblem {
            node: g.nodes[ni].name.clone(),
            op: g.nodes[ni].op_type().to_string(),
            msg,
        },
    }
}

/// Node indices in an order where every node comes after the producers of its inputs.
pub fn topo_order(g: &Graph) -> Result<Vec<usize>> {
    let producers = g.producers();
    let consumers = g.consumers();
    let mut pending: Vec<usize> = g
        .nodes
        .iter()
        .map(|n| {
            let mut deps: Vec<usize> = n
                .inputs
                .iter()
                .flatten()
                .filter_map(|&v| producers[v])
                .collect();
            deps.sort_unstable();
            deps.dedup();
            deps.len()
        })
        .collect();
    let mut ready: VecDeque<usize> = (0..g.nodes.len()).filter(|&i| pending[i] == 0).collect();
    let mut order = Vec::with_capacity(g.nodes.len());
    let mut done = vec![false; g.nodes.len()];
    while let Some(ni) = ready.pop_front() {
        order.push(ni);
        done[ni] = true;
        let mut next: Vec<usize> = g.nodes[ni]
            .outputs
            .iter()
            .flatten()
            .flat_map(|&v| consumers[v].iter().copied())
            .collect();
        next.sort_unstable();
        next.dedup();
        for c in next {
            pending[c] -= 1;
            if pending[c] == 0 {
                ready.push_back(c);
            }
        }
    }
    if order.len() != g.nodes.len() {
        let stuck: Vec<String> = (0..g.nodes.len())
            .filter(|&i| !done[i])
            .take(6)
            .map(|i| format!("'{}'", g.nodes[i].name))
            .collect();
        return Err(Error::Model {
            model: g.source.clone(),
            msg: format!(
                "the graph has a cycle through {} node(s), among them {}",
                g.nodes.len() - order.len(),
                stuck.join(", ")
            ),
        });
    }
    Ok(order)
}

/// Sorts the nodes, infers every value's static type and folds every node whose outputs are
/// known at compile time into constants.
pub fn infer_and_fold(g: &mut Graph) -> Result<()> {
    let order = topo_order(g)?;
    let mut keep = Vec::with_capacity(order.len());
    for ni in order {
        let node = &g.nodes[ni];
        let mut facts = Vec::with_capacity(node.inputs.len());
        for &i in &node.inputs {
            match i {
                None => facts.push(None),
                Some(id) => {
                    let v = &g.values[id];
                    let ty = v.ty.as_ref().ok_or_else(|| {
                        node_error(g, ni, format!("input '{}' has no known type", v.name))
                    })?;
                    facts.push(Some(Fact {
                        ty,
                        value: v.konst.as_deref(),
                    }));
                }
            }
        }
        let n_out = node.outputs.len();
        if let Some(folded) = node.op.fold(&facts) {
            let tensors = folded.map_err(|e| node_error(g, ni, e.0))?;
            if tensors.len() < n_out {
                return Err(node_error(
                    g,
                    ni,
                    format!("declares {n_out} outputs but produces {}", tensors.len()),
                ));
            }
            let outs = node.outputs.clone();
            for (o, t) in outs.into_iter().zip(tensors) {
                if let Some(o) = o {
                    g.values[o].ty = Some(t.ty());
                    g.values[o].konst = Some(Arc::new(t));
                }
            }
            continue;
        }
        let tys = node.op.infer(&facts).map_err(|e| node_error(g, ni, e.0))?;
        if tys.len() < n_out {
            return Err(node_error(
                g,
                ni,
                format!("declares {n_out} outputs but produces {}", tys.len()),
            ));
        }
        let outs = node.outputs.clone();
        for (o, t) in outs.into_iter().zip(tys) {
            if let Some(o) = o {
                g.values[o].ty = Some(t);
            }
        }
        keep.push(ni);
    }
    let mut nodes = std::mem::take(&mut g.nodes);
    let mut slots: Vec<Option<_>> = nodes.drain(..).map(Some).collect();
    g.nodes = keep.into_iter().filter_map(|i| slots[i].take()).collect();
    Ok(())
}

/// Replaces readers of each `Identity` output by its input. An `Identity` whose output is a
/// graph output stays (the output keeps its name).
pub fn remove_identities(g: &mut Graph) {
    let mut remap: Vec<usize> = (0..g.values.len()).collect();
    let mut removed = vec![false; g.nodes.len()];
    for (ni, n) in g.nodes.iter().enumerate() {
        if !matches!(n.op, Op::Identity(_)) {
            continue;
        }
        let (Some(Some(x)), Some(Some(y))) = (n.inputs.first(), n.outputs.first()) else {
            continue;
        };
        if g.outputs.contains(y) {
            continue;
        }
        remap[*y] = remap[*x];
        removed[ni] = true;
    }
    let nodes = std::mem::take(&mut g.nodes);
    g.nodes = nodes
        .into_iter()
        .enumerate()
        .filter(|(i, _)| !removed[*i])
        .map(|(_, mut n)| {
            for i in n.inputs.iter_mut().flatten() {
                *i = remap[*i];
            }
            n
        })
        .collect();
}

/// Drops nodes none of whose outputs a graph output depends on.
pub fn eliminate_dead(g: &mut Graph) {
    let mut live = vec![false; g.values.len()];
    for &o in &g.outputs {
        live[o] = true;
    }
    let mut keep = vec![false; g.nodes.len()];
    for (ni, n) in g.nodes.iter().enumerate().rev() {
        if n.outputs.iter().flatten().any(|&o| live[o]) {
            keep[ni] = true;
            for &i in n.inputs.iter().flatten() {
                live[i] = true;
            }
        }
    }
    let nodes = std::mem::take(&mut g.nodes);
    g.nodes = nodes
        .into_iter()
        .enumerate()
        .filter(|(i, _)| keep[*i])
        .map(|(_, n)| n)
        .collect();
    // Constants nothing reads any more are dropped so that they do not count as parameters.
    for (i, v) in g.values.iter_mut().enumerate() {
        if !live[i] && !g.inputs.contains(&i) {
            v.konst = None;
        }
    }
}

/// Total FLOPs of the graph per evaluation.
pub fn flops(g: &Graph) -> u64 {
    g.nodes
        .iter()
        .map(|n| {
            let ins: Vec<_> = n.inputs.iter().map(|i| i.and_then(|i| g.ty(i))).collect();
            let outs: Vec<_> = n
                .outputs
                .iter()
                .filter_map(|o| o.and_then(|o| g.ty(o)).cloned())
                .collect();
            if outs.len() != n.outputs.len() {
                return 0;
            }
            n.op.flops(&ins, &outs)
        })
        .sum()
}

/// The part of [`flops`] done in int8 GEMMs: `2 · M · N · K` per `QLinear` with 8-bit rows
/// (the integer multiply-adds; its dequantising epilogue counts as f32 work). A `QLinear` with
/// 16-bit rows counts as f32 work too: its products are not 8 × 8 bits, so a core's int8
/// dot-product rate does not apply to them.
pub fn int8_ops(g: &Graph) -> u64 {
    use crate::ops::qlinear::RowQuant;
    g.nodes
        .iter()
        .filter(|n| matches!(&n.op, Op::QLinear(q) if q.rows != RowQuant::Dynamic16))
        .map(|n| {
            let k = n
                .inputs
                .first()
                .copied()
                .flatten()
                .and_then(|x| g.ty(x))
                .and_then(|t| t.shape.last().copied())
                .unwrap_or(0) as u64;
            let mn = n
                .outputs
                .first()
                .copied()
                .flatten()
                .and_then(|o| g.ty(o))
                .map_or(0, |t| t.numel() as u64);
            2 * mn * k
        })
        .sum()
}
