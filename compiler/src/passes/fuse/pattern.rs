//! Small matching helpers the fusion rewrites share: who produces and who reads a value,
//! constant scalars compared with a relative tolerance, the "nothing outside the pattern reads
//! its intermediates" check, a driver that tries a matcher at every node, and layout chains
//! (`Reshape` / `Transpose` / `Squeeze` / `Unsqueeze` runs) matched by propagating element
//! indices through them.
//!
//! Matchers only read the graph and return `None` when anything is off (never panic); every
//! fallible computation (weights rebuilt, tensors built) happens while matching, so applying a
//! match cannot fail half-way.

use std::sync::Arc;

use crate::ir::{DType, Graph, Node, Tensor, TensorType, ValueId};
use crate::ops::{EvalCtx, Fact, Op, Operator};

/// Relative tolerance for matching a constant against its expected value.
pub const REL_TOL: f64 = 1e-6;

/// Whether `value` is within [`REL_TOL`] (relative) of `target`.
pub fn close_to(value: f64, target: f64) -> bool {
    value.is_finite() && (value - target).abs() <= REL_TOL * target.abs()
}

/// Who produces and who reads each value of a graph, computed once per graph state.
pub struct Index {
    producers: Vec<Option<usize>>,
    consumers: Vec<Vec<usize>>,
    is_output: Vec<bool>,
}

impl Index {
    pub fn new(g: &Graph) -> Index {
        let mut is_output = vec![false; g.values.len()];
        for &o in &g.outputs {
            if let Some(f) = is_output.get_mut(o) {
                *f = true;
            }
        }
        Index {
            producers: g.producers(),
            consumers: g.consumers(),
            is_output,
        }
    }
}

/// A graph with its [`Index`]: what matchers look at.
#[derive(Clone, Copy)]
pub struct View<'g> {
    pub g: &'g Graph,
    ix: &'g Index,
}

impl<'g> View<'g> {
    pub fn new(g: &'g Graph, ix: &'g Index) -> View<'g> {
        View { g, ix }
    }

    pub fn node(&self, n: usize) -> &'g Node {
        &self.g.nodes[n]
    }

    pub fn op(&self, n: usize) -> &'g Op {
        &self.g.nodes[n].op
    }

    /// Input slot `k` of node `n`, when present.
    pub fn input(&self, n: usize, k: usize) -> Option<ValueId> {
        self.g.nodes.get(n)?.inputs.get(k).copied().flatten()
    }

    /// Output slot `k` of node `n`, when present.
    pub fn output(&self, n: usize, k: usize) -> Option<ValueId> {
        self.g.nodes.get(n)?.outputs.get(k).copied().flatten()
    }

    /// The single node producing `v` (none for graph inputs and constants).
    pub fn def(&self, v: ValueId) -> Option<usize> {
        self.ix.producers.get(v).copied().flatten()
    }

    /// The node producing `v`, if its op satisfies `is` (e.g. `|o| matches!(o, Op::Mul(_))`).
    pub fn def_if(&self, v: ValueId, is: impl Fn(&Op) -> bool) -> Option<usize> {
        self.def(v).filter(|&n| is(self.op(n)))
    }

    /// The nodes reading `v`, each once.
    pub fn readers(&self, v: ValueId) -> &'g [usize] {
        self.ix.consumers.get(v).map_or(&[], |c| c.as_slice())
    }

    pub fn is_output(&self, v: ValueId) -> bool {
        self.ix.is_output.get(v).copied().unwrap_or(false)
    }

    /// The only reader of `v` when exactly one node reads it, in exactly one input slot, and `v`
    /// is not a graph output: `v` may then disappear into a fused op.
    pub fn sole_reader(&self, v: ValueId) -> Option<usize> {
        match self.readers(v) {
            [n] if !self.is_output(v) => {
                let uses = self
                    .node(*n)
                    .inputs
                    .iter()
                    .filter(|i| **i == Some(v))
                    .count();
                (uses == 1).then_some(*n)
            }
            _ => None,
        }
    }

    /// The only reader of `v`, if its op satisfies `is`.
    pub fn sole_reader_if(&self, v: ValueId, is: impl Fn(&Op) -> bool) -> Option<usize> {
        self.sole_reader(v).filter(|&n| is(self.op(n)))
    }

    pub fn ty(&self, v: ValueId) -> Option<&'g TensorType> {
        self.g.values.get(v)?.ty.as_ref()
    }

    pub fn konst(&self, v: ValueId) -> Option<&'g Tensor> {
        self.g.values.get(v)?.konst.as_deref()
    }

    /// The value of a constant float tensor with exactly one element (any rank).
    pub fn scalar(&self, v: ValueId) -> Option<f64> {
        let t = self.konst(v)?;
        if !t.dtype().is_float() || t.numel() != 1 {
            return None;
        }
        t.to_f64_vec().first().copied()
    }

    /// Whether `v` is a constant scalar within [`REL_TOL`] of `target`.
    pub fn scalar_is(&self, v: ValueId, target: f64) -> bool {
        self.scalar(v).is_some_and(|c| close_to(c, target))
    }

    /// The two inputs of a node that has exactly two, both present.
    pub fn operands(&self, n: usize) -> Option<(ValueId, ValueId)> {
        match self.node(n).inputs.as_slice() {
            [Some(a), Some(b)] => Some((*a, *b)),
            _ => None,
        }
    }

    /// The operand of a two-input node that is not `v` (`v` must be one of them).
    pub fn other(&self, n: usize, v: ValueId) -> Option<ValueId> {
        match self.operands(n)? {
            (a, b) if a == v => Some(b),
            (a, b) if b == v => Some(a),
            _ => None,
        }
    }

    /// For a commutative two-input node: the non-constant operand and the constant scalar, in
    /// either order. Fails unless the output has the non-constant operand's type (a scalar
    /// that would broadcast the result to a larger shape is no scalar here).
    pub fn with_scalar(&self, n: usize) -> Option<(ValueId, f64)> {
        let (a, b) = self.operands(n)?;
        let (x, c) = match (self.scalar(a), self.scalar(b)) {
            (None, Some(c)) => (a, c),
            (Some(c), None) => (b, c),
            _ => return None,
        };
        self.same_type(x, self.output(n, 0)?).then_some((x, c))
    }

    /// `Mul(x, c)` (either order) or `Div(x, c)` with a constant scalar `c`: `(x, factor)`.
    pub fn scaled(&self, n: usize) -> Option<(ValueId, f64)> {
        match self.op(n) {
            Op::Mul(_) => self.with_scalar(n),
            Op::Div(_) => {
                let (x, c) = self.operands(n)?;
                let c = self
                    .scalar(c)
                    .filter(|c| *c != 0.0 && self.scalar(x).is_none())?;
                self.same_type(x, self.output(n, 0)?)
                    .then_some((x, 1.0 / c))
            }
            _ => None,
        }
    }

    /// Whether two values have the same known static type.
    pub fn same_type(&self, a: ValueId, b: ValueId) -> bool {
        matches!((self.ty(a), self.ty(b)), (Some(x), Some(y)) if x == y)
    }

    /// Whether every value the nodes `inner` write, except `root`, is read only by nodes of
    /// `inner` and is no graph output: replacing `root` then leaves no reader of the pattern's
    /// intermediates behind. The nodes must be distinct.
    pub fn closed(&self, inner: &[usize], root: ValueId) -> bool {
        let mut sorted = inner.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        if sorted.len() != inner.len() {
            return false;
        }
        inner.iter().all(|&n| {
            self.node(n).outputs.iter().flatten().all(|&o| {
                o == root
                    || (!self.is_output(o)
                        && self
                            .readers(o)
                            .iter()
                            .all(|r| sorted.binary_search(r).is_ok()))
            })
        })
    }
}

/// A match: the nodes it replaces (no node may belong to two applied matches).
pub trait Site {
    fn nodes(&self) -> &[usize];
}

/// Tries `find` at every node present when the rewrite starts, in order, and applies each
/// match at once (the index is rebuilt after a change, so later matches see the rerouted
/// graph). A match touching a node an earlier match used is skipped. Returns the count.
pub fn rewrite_all<M: Site>(
    g: &mut Graph,
    find: impl Fn(&View, usize) -> Option<M>,
    mut apply: impl FnMut(&mut Graph, M),
) -> usize {
    let n0 = g.nodes.len();
    let mut used = vec![false; n0];
    let mut ix = Index::new(g);
    let mut count = 0;
    for at in 0..n0 {
        if used[at] {
            continue;
        }
        let Some(m) = find(&View::new(g, &ix), at) else {
            continue;
        };
        if m.nodes().iter().any(|&n| n >= n0 || used[n]) {
            continue;
        }
        for &n in m.nodes() {
            used[n] = true;
        }
        apply(g, m);
        ix = Index::new(g);
        count += 1;
    }
    count
}

/// [`Graph::push_node`], then types the new outputs by the op's shape rule right away (left
/// untyped if the rule fails; `simplify` reports that later), so that later matches in the
/// same rewrite can read the types of what earlier ones built.
pub fn push_typed(
    g: &mut Graph,
    name: &str,
    op: Op,
    inputs: Vec<Option<ValueId>>,
    n_outputs: usize,
) -> Vec<ValueId> {
    let outs = g.push_node(name, op, inputs, n_outputs);
    if let Some(node) = g.nodes.last() {
        let facts: Option<Vec<Option<Fact>>> = node
            .inputs
            .iter()
            .map(|i| match i {
                None => Some(None),
                Some(i) => {
                    let v = g.values.get(*i)?;
                    Some(Some(Fact {
                        ty: v.ty.as_ref()?,
                        value: v.konst.as_deref(),
                    }))
                }
            })
            .collect();
        let tys = facts.and_then(|f| node.op.infer(&f).ok());
        if let Some(tys) = tys {
            for (&o, t) in outs.iter().zip(tys) {
                g.values[o].ty = Some(t);
            }
        }
    }
    outs
}

/// The name of a fused node: the first and last of the (execution-ordered) nodes it replaces,
/// and the rewrite, e.g. `/gru/Gemm..gru/Add_3+gru_cell`, so that generated code names the
/// ONNX nodes each fused call came from.
pub fn fused_name(g: &Graph, nodes: &[usize], rewrite: &str) -> String {
    let name = |i: Option<&usize>| {
        i.and_then(|&i| g.nodes.get(i))
            .map_or("?", |n| n.name.as_str())
    };
    let (first, last) = (name(nodes.iter().min()), name(nodes.iter().max()));
    if first == last {
        format!("{first}+{rewrite}")
    } else {
        format!("{first}..{last}+{rewrite}")
    }
}

/// Adds a typed constant value and returns its id.
pub fn constant(g: &mut Graph, name: String, t: Tensor) -> ValueId {
    let id = g.add_value(name, Some(t.ty()));
    g.values[id].konst = Some(Arc::new(t));
    id
}

/// An `i64` vector constant (shapes, axes).
pub fn ints(g: &mut Graph, name: String, v: &[i64]) -> Option<ValueId> {
    let t = Tensor::from_vec(vec![v.len()], v.to_vec()).ok()?;
    Some(constant(g, name, t))
}

/// `x` viewed as `shape`: `x` itself when it has that shape already, else a new `Reshape`
/// (an alias at run time).
pub fn reshape_to(g: &mut Graph, name: &str, x: ValueId, shape: &[usize]) -> ValueId {
    if g.ty(x).is_some_and(|t| t.shape == shape) {
        return x;
    }
    let dims: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
    let Some(s) = ints(g, format!("{name}/shape"), &dims) else {
        return x;
    };
    let op = Op::Reshape(crate::ops::reshape::Reshape { allowzero: false });
    push_typed(g, name, op, vec![Some(x), Some(s)], 1)[0]
}

/// The largest tensor a layout chain is traced on.
const MAX_TRACE: usize = 1 << 20;

/// Ops whose output is a rearrangement of input 0's elements (the other inputs constant).
pub(crate) fn is_layout(op: &Op) -> bool {
    matches!(
        op,
        Op::Reshape(_) | Op::Transpose(_) | Op::Squeeze(_) | Op::Unsqueeze(_) | Op::Identity(_)
    )
}

/// Runs layout node `n` on `x` in place of its input 0; `None` unless the other inputs are
/// constant and the result has the node's inferred type (in `i64`).
pub(crate) fn eval_layout(v: &View, n: usize, x: &Tensor) -> Option<Tensor> {
    let node = v.node(n);
    let mut args: Vec<Option<&Tensor>> = Vec::with_capacity(node.inputs.len());
    for (k, i) in node.inputs.iter().enumerate() {
        args.push(match (k, i) {
            (0, _) => Some(x),
            (_, None) => None,
            (_, Some(i)) => Some(v.konst(*i)?),
        });
    }
    let out = node
        .op
        .eval(&args, &EvalCtx::default())
        .ok()?
        .into_iter()
        .next()?;
    let want = v.ty(v.output(n, 0)?)?;
    (out.shape() == want.shape.as_slice()).then_some(out)
}

/// `[0, 1, ..., n-1]` as an `i64` tensor of shape `shape`.
pub(crate) fn iota(shape: &[usize]) -> Option<Tensor> {
    let n: usize = shape.iter().product();
    if n > MAX_TRACE {
        return None;
    }
    Tensor::from_vec(shape.to_vec(), (0..n as i64).collect::<Vec<i64>>()).ok()
}

/// Walks back from `start` through layout ops and returns the farthest value `s` such that
/// `start`'s element at flat index `i` is `s`'s element at flat index `want[i]` (with `s`
/// holding exactly `want.len()` elements): then `start` is `s` seen through `want`, and a
/// consumer can read `s` directly. `start` itself is a candidate.
pub fn layout_source(v: &View, start: ValueId, want: &[i64]) -> Option<ValueId> {
    // chain[k] = (value, node producing chain[k - 1] from it)
    let mut chain: Vec<(ValueId, Option<usize>)> = vec![(start, None)];
    let mut cur = start;
    while chain.len() < 16 {
        let Some(n) = v.def_if(cur, is_layout) else {
            break;
        };
        let Some(x) = v.input(n, 0) else { break };
        chain.push((x, Some(n)));
        cur = x;
    }
    for k in (0..chain.len()).rev() {
        let src = chain[k].0;
        let Some(ty) = v.ty(src) else { continue };
        if ty.numel() != want.len() {
            continue;
        }
        let Some(mut t) = iota(&ty.shape) else {
            continue;
        };
        let mut ok = true;
        for j in (1..=k).rev() {
            let Some(n) = chain[j].1 else {
                ok = false;
                break;
            };
            match eval_layout(v, n, &t) {
                Some(next) => t = next,
                None => {
                    ok = false;
                    break;
                }
            }
        }
        if ok && t.view::<i64>().ok() == Some(want) {
            return Some(src);
        }
    }
    None
}

/// Walks forward from `start` through layout ops, each the sole reader of the value before it,
/// and returns the farthest value `t` (possibly `start`) whose flat element `i` is `start`'s
/// flat element `want[i]`, with the nodes from `start` to `t`: `t` is then a plain reshape of
/// the tensor laid out as `want` describes.
pub fn layout_sink(v: &View, start: ValueId, want: &[i64]) -> Option<(ValueId, Vec<usize>)> {
    let ty = v.ty(start)?;
    if ty.dtype == DType::Bool || ty.numel() != want.len() {
        return None;
    }
    let mut t = iota(&ty.shape)?;
    let mut best = (t.view::<i64>().ok() == Some(want)).then(|| (start, Vec::new()));
    let mut cur = start;
    let mut nodes = Vec::new();
    while nodes.len() < 16 {
        let Some(n) = v.sole_reader_if(cur, is_layout) else {
            break;
        };
        if v.input(n, 0) != Some(cur) {
            break;
        }
        let (Some(next), Some(out)) = (eval_layout(v, n, &t), v.output(n, 0)) else {
            break;
        };
        t = next;
        cur = out;
        nodes.push(n);
        if t.view::<i64>().ok() == Some(want) {
            best = Some((cur, nodes.clone()));
        }
    }
    best
}

/// The flat index map of a permuted view: for a tensor of shape `shape` (the view) that holds
/// a source of shape `src_shape` with `shape[k] = src_shape[perm[k]]`, the source flat index
/// of each view element.
pub fn permuted_index(src_shape: &[usize], perm: &[usize]) -> Option<Vec<i64>> {
    if perm.len() != src_shape.len() {
        return None;
    }
    let mut src_strides = vec![1usize; src_shape.len()];
    for i in (0..src_shape.len().saturating_sub(1)).rev() {
        src_strides[i] = src_strides[i + 1].checked_mul(src_shape[i + 1])?;
    }
    let shape: Vec<usize> = perm
        .iter()
        .map(|&p| src_shape.get(p).copied())
        .collect::<Option<_>>()?;
    let steps: Vec<usize> = perm.iter().map(|&p| src_strides[p]).collect();
    let n: usize = shape.iter().product();
    if n > MAX_TRACE {
        return None;
    }
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        out.push(idx.iter().zip(&steps).map(|(i, s)| i * s).sum::<usize>() as i64);
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    Some(out)
}

#[cfg(test)]
pub(crate) mod testing {
    //! A tiny graph builder for the rewrites' synthetic tests, and an interpreter comparison.

    use super::*;
    use crate::interp::Interpreter;
    use crate::ir::Value;

    pub struct G(pub Graph);

    impl G {
        pub fn new(opset: i64) -> G {
            G(Graph {
                source: "synthetic".into(),
                name: "synthetic".into(),
                opset,
                ..Graph::default()
            })
        }

        pub fn input(&mut self, name: &str, shape: &[usize]) -> ValueId {
            let ty = TensorType::new(DType::F32, shape.to_vec()).unwrap();
            let id = self.0.add_value(name.into(), Some(ty));
            self.0.inputs.push(id);
            id
        }

        pub fn scalar(&mut self, v: f32) -> ValueId {
            let name = format!("c{}", self.0.values.len());
            constant(
                &mut self.0,
                name,
                Tensor::from_vec(vec![], vec![v]).unwrap(),
            )
        }

        pub fn konst(&mut self, shape: &[usize], seed: u64) -> ValueId {
            let n: usize = shape.iter().product();
            let data = random(n, seed);
            let name = format!("w{}", self.0.values.len());
            constant(
                &mut self.0,
                name,
                Tensor::from_vec(shape.to_vec(), data).unwrap(),
            )
        }

        pub fn ints(&mut self, v: &[i64]) -> ValueId {
            let name = format!("i{}", self.0.values.len());
            ints(&mut self.0, name, v).unwrap()
        }

        /// Adds a node with `n_out` outputs.
        pub fn node_n(&mut self, op: Op, inputs: &[ValueId], n_out: usize) -> Vec<ValueId> {
            let name = format!("n{}", self.0.nodes.len());
            let outs: Vec<ValueId> = (0..n_out)
                .map(|k| {
                    self.0.values.push(Value {
                        name: format!("{name}_{k}"),
                        ty: None,
                        konst: None,
                    });
                    self.0.values.len() - 1
                })
                .collect();
            self.0.nodes.push(Node {
                name,
                op,
                inputs: inputs.iter().map(|&i| Some(i)).collect(),
                outputs: outs.iter().map(|&o| Some(o)).collect(),
            });
            outs
        }

        pub fn node(&mut self, op: Op, inputs: &[ValueId]) -> ValueId {
            self.node_n(op, inputs, 1)[0]
        }

        /// Marks the outputs and simplifies.
        pub fn finish(mut self, outputs: &[ValueId]) -> Graph {
            self.0.outputs = outputs.to_vec();
            crate::passes::simplify(&mut self.0).unwrap();
            self.0
        }
    }

    /// Deterministic values in [-1, 1).
    pub fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Applies `run` (then simplifies) to a copy of `g`; checks the site count, then compares
    /// both graphs on random inputs scaled by `range`. Returns the fused graph.
    pub fn check_rewrite(
        g: &Graph,
        run: fn(&mut Graph) -> crate::error::Result<usize>,
        sites: usize,
        range: f32,
    ) -> Graph {
        let mut f = g.clone();
        let n = run(&mut f).unwrap();
        assert_eq!(n, sites, "sites");
        crate::passes::simplify(&mut f).unwrap();
        for seed in 0..3u64 {
            let inputs: Vec<Tensor> = g
                .inputs
                .iter()
                .enumerate()
                .map(|(k, &i)| {
                    let ty = g.ty(i).unwrap();
                    let v: Vec<f32> = random(ty.numel(), seed * 31 + k as u64 + 7)
                        .into_iter()
                        .map(|x| x * range)
                        .collect();
                    Tensor::from_vec(ty.shape.clone(), v).unwrap()
                })
                .collect();
            let want = Interpreter::new(g).unwrap().run(&inputs).unwrap();
            let got = Interpreter::new(&f).unwrap().run(&inputs).unwrap();
            for (w, a) in want.iter().zip(&got) {
                assert_eq!(w.shape(), a.shape());
                for (x, y) in w.to_f64_vec().iter().zip(a.to_f64_vec()) {
                    assert!((x - y).abs() <= 1e-5 + 1e-4 * x.abs(), "{x} vs {y}");
                }
            }
        }
        f
    }

    /// `b` (a rewrite of `a`) gives bit-identical outputs on every golden test set of the
    /// shipped model `rel` (a path from the workspace root).
    pub fn same_on_goldens(rel: &str, a: &Graph, b: &Graph) {
        use crate::testset::{self, Tolerance};
        let p = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(rel);
        let exact = Tolerance {
            atol: 0.0,
            rtol: 0.0,
        };
        for dir in testset::default_dirs(&p) {
            let set = testset::load(&dir).unwrap();
            let ins = testset::inputs_for(a, &set).unwrap();
            let oa = Interpreter::new(a).unwrap().run(&ins).unwrap();
            let ob = Interpreter::new(b).unwrap().run(&ins).unwrap();
            for (x, y) in oa.iter().zip(&ob) {
                assert!(
                    testset::compare(x, y, exact).ok(),
                    "{rel} on {}",
                    dir.display()
                );
            }
        }
    }

    /// How many nodes of `op_type` the graph has.
    pub fn count(g: &Graph, op_type: &str) -> usize {
        g.nodes.iter().filter(|n| n.op_type() == op_type).count()
    }
}

#[cfg(test)]
// The exporters' literals (1.4142135, 0.70710677) are what the matcher must accept.
#[allow(clippy::approx_constant)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_is_relative() {
        assert!(close_to(1.414_213_5, std::f64::consts::SQRT_2));
        assert!(close_to(0.707_106_77, std::f64::consts::FRAC_1_SQRT_2));
        assert!(!close_to(1.4142, std::f64::consts::SQRT_2));
        assert!(!close_to(f64::NAN, 1.0));
    }

    #[test]
    fn permuted_index_of_a_transpose() {
        // A [2, 3] source seen transposed as [3, 2].
        let m = permuted_index(&[2, 3], &[1, 0]).unwrap();
        assert_eq!(m, vec![0, 3, 1, 4, 2, 5]);
        assert!(permuted_index(&[2, 3], &[0]).is_none());
    }
}
