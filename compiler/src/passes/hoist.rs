//! Cross-graph hoisting: splits a graph into the part that depends only on some of its inputs
//! (the *prelude*) and the rest (the *step*). A caller that evaluates the graph many times with
//! those inputs fixed (the flow sampler: the same encoder tokens for every Euler step) runs the
//! prelude once and the step per evaluation.
//!
//! The values where the two parts meet (the prelude's outputs, the step's extra inputs) are
//! renamed `<prefix>_0`, `<prefix>_1`, … (the flow sampler's token part: `hoisted_0`, …) in the
//! order the step first reads them.

use crate::error::{Error, Result};
use crate::ir::{Graph, ValueId};

/// The two parts of a graph; see the module docs.
pub struct Split {
    /// Inputs: the fixed inputs. Outputs: the hoisted values.
    pub prelude: Graph,
    /// Inputs: the other inputs of the original graph, in their order, then the hoisted values.
    /// Outputs: the original graph's outputs.
    pub step: Graph,
    /// Number of hoisted values.
    pub hoisted: usize,
}

/// Splits `g` (simplified, nodes in execution order) at the inputs named `fixed`, naming the
/// values where the parts meet `<prefix>_<k>`. Returns `None` when nothing but the inputs
/// themselves would be hoisted, or when a step node or a graph output reads a fixed input
/// itself (the step would lose that input).
pub fn split(g: &Graph, fixed: &[&str], prefix: &str) -> Result<Option<Split>> {
    let mut invariant = vec![false; g.values.len()];
    for name in fixed {
        let v = g
            .inputs
            .iter()
            .copied()
            .find(|&i| g.values[i].name == *name)
            .ok_or_else(|| Error::Model {
                model: g.source.clone(),
                msg: format!("hoisting: the graph has no input '{name}'"),
            })?;
        invariant[v] = true;
    }
    for (i, v) in g.values.iter().enumerate() {
        if v.konst.is_some() {
            invariant[i] = true;
        }
    }
    let mut node_inv = vec![false; g.nodes.len()];
    for (ni, n) in g.nodes.iter().enumerate() {
        if n.inputs.iter().flatten().all(|&i| invariant[i]) {
            node_inv[ni] = true;
            for &o in n.outputs.iter().flatten() {
                invariant[o] = true;
            }
        }
    }
    // Hoisted: invariant node outputs (neither constants nor the fixed inputs) that a step node
    // or a graph output reads.
    let produced =
        |v: ValueId| invariant[v] && g.values[v].konst.is_none() && !g.inputs.contains(&v);
    // What the step reads: its nodes' inputs and the graph's outputs.
    let reads: Vec<ValueId> = g
        .nodes
        .iter()
        .enumerate()
        .filter(|(ni, _)| !node_inv[*ni])
        .flat_map(|(_, n)| n.inputs.iter().flatten().copied())
        .chain(g.outputs.iter().copied())
        .collect();
    let mut hoisted: Vec<ValueId> = Vec::new();
    for &v in &reads {
        if produced(v) && !hoisted.contains(&v) {
            hoisted.push(v);
        }
    }
    let fixed_ids: Vec<ValueId> = g
        .inputs
        .iter()
        .copied()
        .filter(|&i| fixed.contains(&g.values[i].name.as_str()))
        .collect();
    let step_reads_fixed = reads.iter().any(|v| fixed_ids.contains(v));
    if hoisted.is_empty() || step_reads_fixed {
        return Ok(None);
    }

    let mut prelude = g.clone();
    prelude.inputs = fixed_ids.clone();
    prelude.outputs = hoisted.clone();
    let keep: Vec<bool> = node_inv.clone();
    prelude.nodes = prelude
        .nodes
        .into_iter()
        .enumerate()
        .filter(|(i, _)| keep[*i])
        .map(|(_, n)| n)
        .collect();

    let mut step = g.clone();
    step.nodes = step
        .nodes
        .into_iter()
        .enumerate()
        .filter(|(i, _)| !keep[*i])
        .map(|(_, n)| n)
        .collect();
    step.inputs = g
        .inputs
        .iter()
        .copied()
        .filter(|i| !fixed_ids.contains(i))
        .chain(hoisted.iter().copied())
        .collect();
    for (k, &v) in hoisted.iter().enumerate() {
        for part in [&mut prelude, &mut step] {
            part.values[v].name = format!("{prefix}_{k}");
        }
    }
    // Each part keeps only the constants it reads.
    super::eliminate_dead(&mut prelude);
    super::eliminate_dead(&mut step);
    Ok(Some(Split {
        prelude,
        step,
        hoisted: hoisted.len(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ir::{DType, TensorType};
    use crate::ops::Op;
    use crate::ops::add::Add;
    use crate::ops::sin::Sin;

    /// `y = sin(a) + b`, and with `direct` also `+ a` (a step node reading `a` itself).
    fn graph(direct: bool) -> Graph {
        let mut g = Graph::default();
        let f = || Some(TensorType::new(DType::F32, vec![4]).unwrap());
        let a = g.add_value("a".into(), f());
        let b = g.add_value("b".into(), f());
        g.inputs = vec![a, b];
        let sa = g.push_node("sin", Op::Sin(Sin), vec![Some(a)], 1)[0];
        let mut y = g.push_node("add", Op::Add(Add), vec![Some(sa), Some(b)], 1)[0];
        if direct {
            y = g.push_node("add2", Op::Add(Add), vec![Some(y), Some(a)], 1)[0];
        }
        g.outputs = vec![y];
        crate::passes::simplify(&mut g).unwrap();
        g
    }

    #[test]
    fn splits_at_the_fixed_input() {
        let s = split(&graph(false), &["a"], "hoisted").unwrap().unwrap();
        assert_eq!(s.hoisted, 1);
        let names = |g: &Graph, ids: &[ValueId]| -> Vec<String> {
            ids.iter().map(|&v| g.values[v].name.clone()).collect()
        };
        assert_eq!(names(&s.prelude, &s.prelude.inputs), ["a"]);
        assert_eq!(names(&s.prelude, &s.prelude.outputs), ["hoisted_0"]);
        assert_eq!(names(&s.step, &s.step.inputs), ["b", "hoisted_0"]);
        assert_eq!(s.prelude.nodes.len(), 1);
        assert_eq!(s.step.nodes.len(), 1);
    }

    #[test]
    fn no_split_when_the_step_reads_the_fixed_input_itself() {
        // Without the check the step would lose its input `a` and still read it.
        assert!(split(&graph(true), &["a"], "hoisted").unwrap().is_none());
        // Nothing to hoist: `b`'s only reader also reads `sin(a)`.
        assert!(split(&graph(false), &["b"], "hoisted").unwrap().is_none());
    }

    #[test]
    fn an_unknown_input_is_an_error() {
        let e = split(&graph(false), &["c"], "hoisted")
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("no input 'c'"), "{e}");
    }
}
