//! `cse`: common-subexpression elimination. Two nodes with the same op (attributes included)
//! reading the same values compute the same result; the later one's readers read the earlier
//! one's outputs. Constants count as the same when their type and bytes are equal, so that the
//! per-step copies of a weight that other rewrites folded also merge.
//!
//! In the AR head this is what turns the decode-invariant terms (the mode embedding's and the
//! pooled context's share of every GRU step's input product) into one computation per
//! prediction instead of one per step.

use std::collections::HashMap;

use crate::error::Result;
use crate::ir::{Graph, ValueId};

/// A constant by value: dtype, shape, little-endian bytes.
type ConstKey = (String, Vec<usize>, Vec<u8>);
/// A node by what it computes: the op (attributes included) and its canonical inputs.
type NodeKey = (String, Vec<Option<ValueId>>);

pub fn run(g: &mut Graph) -> Result<usize> {
    let mut canon: Vec<ValueId> = (0..g.values.len()).collect();
    let mut consts: HashMap<ConstKey, ValueId> = HashMap::new();
    for (id, v) in g.values.iter().enumerate() {
        if let Some(t) = &v.konst {
            let key = (
                format!("{:?}", t.dtype()),
                t.shape().to_vec(),
                t.data().to_le_bytes(),
            );
            canon[id] = *consts.entry(key).or_insert(id);
        }
    }
    let mut seen: HashMap<NodeKey, Vec<Option<ValueId>>> = HashMap::new();
    let mut merged = 0;
    for n in &g.nodes {
        let inputs: Vec<Option<ValueId>> = n.inputs.iter().map(|i| i.map(|i| canon[i])).collect();
        let key = (format!("{:?}", n.op), inputs);
        match seen.get(&key) {
            Some(prev)
                if prev.len() == n.outputs.len()
                    && !n.outputs.iter().flatten().any(|o| g.outputs.contains(o)) =>
            {
                for (o, p) in n.outputs.iter().zip(prev) {
                    if let (Some(o), Some(p)) = (o, p) {
                        canon[*o] = *p;
                    }
                }
                merged += 1;
            }
            Some(_) => {}
            None => {
                seen.insert(key, n.outputs.clone());
            }
        }
    }
    if merged > 0 {
        for n in &mut g.nodes {
            for i in n.inputs.iter_mut().flatten() {
                *i = canon[*i];
            }
        }
    }
    Ok(merged)
}
