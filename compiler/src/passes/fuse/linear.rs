//! `linear`: `MatMul(x, W)` or `Gemm(x, B, C)` with a constant right operand, followed by a
//! bias `Add`, an activation and a residual `Add` (each optional, each absorbed only when its
//! input has no other reader) → one `Linear` with the weight laid out [K, N] at compile time
//! (`transB` and `alpha` folded in, `beta·C` as the bias).

use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::linear::{Act, Linear};

/// The only reader of `v`, when there is exactly one and `v` is not a graph output.
fn sole_reader(g: &Graph, consumers: &[Vec<usize>], v: ValueId) -> Option<usize> {
    match consumers[v].as_slice() {
        [n] if !g.outputs.contains(&v) => {
            // Read once (not as both operands).
            let uses = g.nodes[*n].inputs.iter().filter(|i| **i == Some(v)).count();
            (uses == 1).then_some(*n)
        }
        _ => None,
    }
}

/// The operand of a binary node that is not `v`.
fn other_operand(g: &Graph, n: usize, v: ValueId) -> Option<ValueId> {
    match g.nodes[n].inputs.as_slice() {
        [Some(a), Some(b)] if *a == v => Some(*b),
        [Some(a), Some(b)] if *b == v => Some(*a),
        _ => None,
    }
}

fn transpose2(t: &Tensor) -> Option<Tensor> {
    let [r, c] = t.shape()[..] else { return None };
    let v = t.view::<f32>().ok()?;
    let mut out = vec![0.0f32; r * c];
    for i in 0..r {
        for j in 0..c {
            out[j * r + i] = *v.get(i * c + j)?;
        }
    }
    Tensor::from_vec(vec![c, r], out).ok()
}

fn scale(t: Tensor, s: f32) -> Option<Tensor> {
    if s == 1.0 {
        return Some(t);
    }
    let v: Vec<f32> = t.view::<f32>().ok()?.iter().map(|x| x * s).collect();
    Tensor::from_vec(t.shape().to_vec(), v).ok()
}

/// A constant that broadcasts as a row of `n` (`[n]`, `[1, n]`, ...), flattened to `[n]`.
fn row(g: &Graph, v: ValueId, n: usize) -> Option<Tensor> {
    let t = g.values[v].konst.as_deref()?;
    let lead_ones = t.shape().iter().rev().skip(1).all(|&d| d == 1);
    if t.dtype() != DType::F32 || t.numel() != n || !lead_ones || t.shape().last() != Some(&n) {
        return None;
    }
    t.clone().reshaped(vec![n]).ok()
}

/// Rewrites every match; returns the number of sites.
pub fn run(g: &mut Graph) -> Result<usize> {
    let mut sites = 0;
    let count = g.nodes.len();
    for ni in 0..count {
        let consumers = g.consumers();
        let n = &g.nodes[ni];
        let (Some(x), Some(out)) = (
            n.inputs.first().copied().flatten(),
            n.outputs.first().copied().flatten(),
        ) else {
            continue;
        };
        if g.ty(x).map(|t| t.dtype) != Some(DType::F32) {
            continue;
        }
        // The product and its [K, N] weight.
        let (w, mut bias) = match &n.op {
            Op::MatMul(_) => {
                let Some(w) = n.inputs.get(1).copied().flatten() else {
                    continue;
                };
                let Some(wt) = g.values[w].konst.as_deref() else {
                    continue;
                };
                if wt.rank() != 2
                    || wt.dtype() != DType::F32
                    || g.ty(x).is_none_or(|t| t.rank() < 1)
                {
                    continue;
                }
                (wt.clone(), None)
            }
            Op::Gemm(gm) if !gm.trans_a => {
                let Some(b) = n.inputs.get(1).copied().flatten() else {
                    continue;
                };
                let Some(bt) = g.values[b].konst.as_deref() else {
                    continue;
                };
                let bt = if gm.trans_b {
                    transpose2(bt)
                } else {
                    Some(bt.clone())
                };
                let Some(w) = bt.and_then(|t| scale(t, gm.alpha)) else {
                    continue;
                };
                let nn = w.shape()[1];
                let bias = match n.inputs.get(2).copied().flatten() {
                    None => None,
                    Some(c) => match row(g, c, nn).and_then(|t| scale(t, gm.beta)) {
                        Some(t) => Some(t),
                        None => continue,
                    },
                };
                (w, bias)
            }
            _ => continue,
        };
        let nn = w.shape()[1];
        let mut last = out;
        if bias.is_none()
            && let Some(a) = sole_reader(g, &consumers, last)
            && matches!(g.nodes[a].op, Op::Add(_))
            && let Some(b) = other_operand(g, a, last).and_then(|b| row(g, b, nn))
        {
            bias = Some(b);
            last = g.nodes[a].outputs[0].unwrap_or(last);
        }
        let mut act = Act::None;
        if let Some(a) = sole_reader(g, &consumers, last)
            && let Some(found) = Act::of(&g.nodes[a].op)
        {
            act = found;
            last = g.nodes[a].outputs[0].unwrap_or(last);
        }
        let mut residual = None;
        if let Some(a) = sole_reader(g, &consumers, last)
            && matches!(g.nodes[a].op, Op::Add(_))
            && let Some(r) = other_operand(g, a, last)
            && let Some(sum) = g.nodes[a].outputs[0]
            && g.ty(r).is_some()
            && g.ty(r) == g.ty(sum)
            && g.values[r].konst.is_none()
        {
            residual = Some(r);
            last = sum;
        }
        let name = format!("{}+linear", g.nodes[ni].name);
        let wv = g.add_const(&format!("{name}:W"), w);
        let bv = bias.map(|b| g.add_const(&format!("{name}:b"), b));
        // Typed at once (the replaced value's type), so a later product that reads it (an
        // FFN's second layer) is recognised in this same pass.
        let outs = super::pattern::push_typed(
            g,
            &name,
            Op::Linear(Linear { act }),
            vec![Some(x), Some(wv), bv, residual],
            1,
        );
        g.replace_uses(last, outs[0]);
        sites += 1;
    }
    Ok(sites)
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use crate::import::{self, ImportOptions};
    use crate::ir::Graph;

    fn model(rel: &str) -> Graph {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(rel);
        let mut g = import::load(&p, &ImportOptions::default()).unwrap();
        crate::passes::simplify(&mut g).unwrap();
        g
    }

    /// Sites on a real model, and the rewritten graph equal to the original on its golden sets.
    fn check(rel: &str, sites: usize) {
        let a = model(rel);
        let mut b = a.clone();
        assert_eq!(super::run(&mut b).unwrap(), sites, "{rel}");
        crate::passes::simplify(&mut b).unwrap();
        crate::passes::fuse::pattern::testing::same_on_goldens(rel, &a, &b);
    }

    #[test]
    fn fuses_the_linear_layers_of_the_shipped_models() {
        check("models/blind/encoder.onnx", 18);
        check("models/blind/flow_head.onnx", 24);
        check("models/fixtures/legacy17/encoder.onnx", 18);
    }

    #[test]
    fn an_intermediate_with_a_second_reader_stays() {
        use crate::ir::Tensor;
        use crate::ops::{Op, add::Add, matmul::MatMul, relu::Relu};
        let mut g = Graph::default();
        let x = g.add_value(
            "x".into(),
            Some(crate::ir::TensorType::new(crate::ir::DType::F32, vec![2, 3]).unwrap()),
        );
        g.inputs.push(x);
        let w = g.add_const("w", Tensor::from_vec(vec![3, 2], vec![1.0f32; 6]).unwrap());
        let y = g.push_node("mm", Op::MatMul(MatMul), vec![Some(x), Some(w)], 1)[0];
        let r = g.push_node("relu", Op::Relu(Relu), vec![Some(y)], 1)[0];
        // `y` is also read here, so only the MatMul itself may become a Linear.
        let s = g.push_node("sum", Op::Add(Add), vec![Some(r), Some(y)], 1)[0];
        g.outputs.push(s);
        crate::passes::simplify(&mut g).unwrap();
        assert_eq!(super::run(&mut g).unwrap(), 1);
        crate::passes::simplify(&mut g).unwrap();
        let ops: Vec<_> = g.op_histogram();
        assert_eq!(ops, vec![("Add", 1), ("Linear", 1), ("Relu", 1)]);
    }
}
