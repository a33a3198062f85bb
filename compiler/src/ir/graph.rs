//! The graph: values (typed, possibly constant), nodes (typed ops), inputs and outputs.

use std::collections::HashMap;
use std::sync::Arc;

use super::{Tensor, TensorType};
use crate::ops::Op;

/// Index of a value in [`Graph::values`].
pub type ValueId = usize;

/// A tensor-valued edge of the graph.
#[derive(Clone, Debug)]
pub struct Value {
    /// The ONNX name (unique in the graph).
    pub name: String,
    /// Static type; `None` only between import and shape inference.
    pub ty: Option<TensorType>,
    /// Known value: initializers and everything constant folding produced.
    pub konst: Option<Arc<Tensor>>,
}

/// One operation. Inputs and outputs are positional; `None` is an omitted optional slot.
#[derive(Clone, Debug)]
pub struct Node {
    pub name: String,
    pub op: Op,
    pub inputs: Vec<Option<ValueId>>,
    pub outputs: Vec<Option<ValueId>>,
}

impl Node {
    /// The ONNX op type (or the fused op's name).
    pub fn op_type(&self) -> &'static str {
        self.op.op_type()
    }
}

/// A model graph in the IR. Nothing after the loader reads protobuf: this is the one currency
/// between the stages.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// How messages name the model (its path as given).
    pub source: String,
    pub name: String,
    pub values: Vec<Value>,
    pub nodes: Vec<Node>,
    pub inputs: Vec<ValueId>,
    pub outputs: Vec<ValueId>,
    /// Opset of the default ONNX domain.
    pub opset: i64,
    pub ir_version: i64,
    pub producer: String,
    /// The model's `metadata_props`, in file order.
    pub metadata: Vec<(String, String)>,
}

impl Graph {
    pub fn value(&self, id: ValueId) -> &Value {
        &self.values[id]
    }

    /// Adds a value and returns its id.
    pub fn add_value(&mut self, name: String, ty: Option<TensorType>) -> ValueId {
        self.values.push(Value {
            name,
            ty,
            konst: None,
        });
        self.values.len() - 1
    }

    /// Looks a value up by name.
    pub fn find_value(&self, name: &str) -> Option<ValueId> {
        self.values.iter().position(|v| v.name == name)
    }

    /// The static type of a value; shape inference guarantees one for every live value.
    pub fn ty(&self, id: ValueId) -> Option<&TensorType> {
        self.values[id].ty.as_ref()
    }

    /// The metadata entry `key`, if present.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// How many nodes of each op type the graph has, sorted by op type.
    pub fn op_histogram(&self) -> Vec<(&'static str, usize)> {
        let mut counts: HashMap<&'static str, usize> = HashMap::new();
        for n in &self.nodes {
            *counts.entry(n.op_type()).or_default() += 1;
        }
        let mut v: Vec<_> = counts.into_iter().collect();
        v.sort();
        v
    }

    /// Number of scalar parameters: elements of all constant values that some node reads.
    pub fn parameter_count(&self) -> usize {
        let mut used = vec![false; self.values.len()];
        for n in &self.nodes {
            for &i in n.inputs.iter().flatten() {
                used[i] = true;
            }
        }
        self.values
            .iter()
            .enumerate()
            .filter(|(i, v)| used[*i] && v.konst.is_some())
            .map(|(_, v)| v.konst.as_ref().map_or(0, |t| t.numel()))
            .sum()
    }

    /// For each value, the nodes that read it.
    pub fn consumers(&self) -> Vec<Vec<usize>> {
        let mut c = vec![Vec::new(); self.values.len()];
        for (ni, n) in self.nodes.iter().enumerate() {
            for &i in n.inputs.iter().flatten() {
                if !c[i].contains(&ni) {
                    c[i].push(ni);
                }
            }
        }
        c
    }

    /// For each value, the node that writes it (None for inputs and constants).
    pub fn producers(&self) -> Vec<Option<usize>> {
        let mut p = vec![None; self.values.len()];
        for (ni, n) in self.nodes.iter().enumerate() {
            for &o in n.outputs.iter().flatten() {
                p[o] = Some(ni);
            }
        }
        p
    }
}
