//! Fusion rewrites: each is a small, named pass that recognises a pattern of nodes and replaces
//! it by fewer, larger ops that one kernel runs. A rewrite only appends new nodes and reroutes
//! the readers of the pattern's output; [`crate::passes::simplify`] afterwards sorts, types the
//! new values and drops what became dead.
//!
//! | rewrite | pattern → result |
//! |---|---|
//! | [`layer_norm`] | ReduceMean → Sub → Pow 2 → ReduceMean → Add eps → Sqrt → Div (→ Mul scale → Add bias) → `LayerNormalization` |
//! | [`gelu`] | x · 0.5 · (1 + Erf(x / √2)), and the tanh form → `Gelu` |
//! | [`gru_cell`] | GRUCell: Gemm ×2 → Split ×2 → Sigmoid(r), Sigmoid(z), Tanh(n) → blend → `GRU` (seq 1, linear_before_reset) |
//! | [`attention`] | MatMul(q·c, kᵀ·c) → Softmax → MatMul v (+ head split/merge layouts) → `Attention` |
//! | [`linear`] | MatMul/Gemm with a constant weight (+ bias Add, + activation, + residual Add) → `Linear` |
//! | [`linear_slice`] | `Gather` of one column block of a `Linear`'s output (through layout ops) → a `Linear` on that block of `W` |
//! | [`broadcast`] | `Linear` of an `Expand` → `Expand` of the `Linear`; `Attention` of `Expand`ed K, V → K, V of batch 1 |
//! | [`gru_input`] | one-step forward `GRU` → `Linear` (input product) + `GruGates` (the rest of the step) |
//! | [`gather_linear`] | `Linear` of a `Concat` of table lookups → lookups in tables folded with `W`, summed (+ a smaller `Linear` for the other parts) |
//! | [`qkv`] | `Attention` of three `Linear`s of one input (through order-keeping layout ops) → one `Linear` on `[Wq \| Wk \| Wv]`, the attention reading its column blocks |
//! | [`cse`] | nodes with the same op and inputs (constants compared by value) → one |
//! | [`gather_add`] | `Add` of a value and a single-use lookup in a constant table → `GatherAdd` (one pass over the rows) |
//! | [`expected_bin`] | ArgMax(−(c − ReduceSum(Softmax(x) · c))²) for ascending constant centres `c` → `ExpectedBin` (the AR head's curvature decode) |
//!
//! The first four turn exporter decompositions back into ONNX ops; they run before `linear`,
//! which would otherwise take the GRU cell's `Gemm`s, and which can then absorb a `Gelu` as its
//! activation. The next six are algebra on the fused graph: they remove FLOPs and copies
//! rather than kernel launches, and `cse` runs after them so that it sees every copy the others
//! left. `gather_add` runs after `cse`: once the decode-invariant sums are shared, it folds the
//! lookups that remain into the sums that read them. `expected_bin`, last, is a decode, not
//! algebra: it replaces seven passes over each step's logits by one kernel.
//! [`pattern`] holds the matching helpers they share.
//!
//! Each rewrite is tested equal to the unfused graph by the reference interpreter.

pub mod attention;
pub mod broadcast;
pub mod cse;
pub mod expected_bin;
pub mod gather_add;
pub mod gather_linear;
pub mod gelu;
pub mod gru_cell;
pub mod gru_input;
pub mod layer_norm;
pub mod linear;
pub mod linear_slice;
pub mod pattern;
pub mod qkv;

use crate::error::Result;
use crate::ir::{Graph, Node, ValueId};
use crate::ops::Op;

/// A named rewrite; `run` returns how many sites it rewrote.
pub struct Rewrite {
    pub name: &'static str,
    pub run: fn(&mut Graph) -> Result<usize>,
}

/// All rewrites, in the order [`fuse`] applies them.
pub const REWRITES: &[Rewrite] = &[
    Rewrite {
        name: "layer_norm",
        run: layer_norm::run,
    },
    Rewrite {
        name: "gelu",
        run: gelu::run,
    },
    Rewrite {
        name: "gru_cell",
        run: gru_cell::run,
    },
    Rewrite {
        name: "attention",
        run: attention::run,
    },
    Rewrite {
        name: "linear",
        run: linear::run,
    },
    Rewrite {
        name: "linear_slice",
        run: linear_slice::run,
    },
    Rewrite {
        name: "broadcast",
        run: broadcast::run,
    },
    Rewrite {
        name: "gru_input",
        run: gru_input::run,
    },
    Rewrite {
        name: "gather_linear",
        run: gather_linear::run,
    },
    Rewrite {
        name: "qkv",
        run: qkv::run,
    },
    Rewrite {
        name: "cse",
        run: cse::run,
    },
    Rewrite {
        name: "gather_add",
        run: gather_add::run,
    },
    Rewrite {
        name: "expected_bin",
        run: expected_bin::run,
    },
];

/// Applies every rewrite once, in order, re-simplifying after each that changed the graph.
/// Returns (name, sites) per rewrite.
pub fn fuse(g: &mut Graph) -> Result<Vec<(&'static str, usize)>> {
    let mut report = Vec::new();
    for r in REWRITES {
        let n = (r.run)(g)?;
        if n > 0 {
            super::simplify(g)?;
        }
        report.push((r.name, n));
    }
    Ok(report)
}

/// Helpers for writing rewrites.
impl Graph {
    /// Appends a node whose outputs are new, untyped values named `<name>:<k>`; returns their ids.
    pub fn push_node(
        &mut self,
        name: &str,
        op: Op,
        inputs: Vec<Option<ValueId>>,
        n_outputs: usize,
    ) -> Vec<ValueId> {
        let outs: Vec<ValueId> = (0..n_outputs)
            .map(|k| self.add_value(format!("{name}:{k}"), None))
            .collect();
        self.nodes.push(Node {
            name: name.to_string(),
            op,
            inputs,
            outputs: outs.iter().map(|&o| Some(o)).collect(),
        });
        outs
    }

    /// Makes every reader of `old` (nodes and graph outputs) read `new` instead. A graph output
    /// keeps its name: `new` takes it over.
    pub fn replace_uses(&mut self, old: ValueId, new: ValueId) {
        for n in &mut self.nodes {
            for i in n.inputs.iter_mut().flatten() {
                if *i == old {
                    *i = new;
                }
            }
        }
        if let Some(pos) = self.outputs.iter().position(|&o| o == old) {
            self.outputs[pos] = new;
            let name = std::mem::take(&mut self.values[old].name);
            self.values[old].name = format!("{name}:replaced");
            self.values[new].name = name;
        }
    }
}

impl Graph {
    /// Adds a constant value.
    pub fn add_const(&mut self, name: &str, t: crate::ir::Tensor) -> ValueId {
        let id = self.add_value(name.to_string(), Some(t.ty()));
        self.values[id].konst = Some(std::sync::Arc::new(t));
        id
    }
}
