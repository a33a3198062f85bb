//! Errors of the compiler library. Each names the model file and, where there is one, the
//! node, tensor or field that is wrong.

use std::fmt;
use std::path::PathBuf;

/// One problem with one node.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeProblem {
    pub node: String,
    /// Op type, prefixed by its domain when that is not the default one.
    pub op: String,
    pub msg: String,
}

impl fmt::Display for NodeProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "node '{}' ({}): {}", self.node, self.op, self.msg)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{model}: not a valid ONNX model: {msg}")]
    Decode { model: String, msg: String },
    /// A problem with the model as a whole (opsets, inputs, outputs, graph structure).
    #[error("{model}: {msg}")]
    Model { model: String, msg: String },
    /// A problem with an initializer or a tensor in a test set.
    #[error("{model}: tensor '{tensor}': {msg}")]
    Tensor {
        model: String,
        tensor: String,
        msg: String,
    },
    /// Every node that could not be imported (unsupported ops, bad attributes), all at once.
    #[error("{model}: {} node(s) cannot be imported:\n{}", problems.len(), list(problems))]
    Nodes {
        model: String,
        problems: Vec<NodeProblem>,
    },
    /// A node that failed shape inference, folding or evaluation.
    #[error("{model}: {problem}")]
    Node { model: String, problem: NodeProblem },
}

fn list(problems: &[NodeProblem]) -> String {
    problems
        .iter()
        .map(|p| format!("  - {p}"))
        .collect::<Vec<_>>()
        .join("\n")
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
