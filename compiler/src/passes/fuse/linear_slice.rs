//! `linear_slice`: a lookup of one block of a `Linear`'s output features becomes a `Linear` that
//! computes only that block.
//!
//! ```text
//! Gather(layout(Linear(x, W, b)), j)  →  Reshape(Linear(x, W[:, o..o+E], b[o..o+E]))
//! ```
//!
//! PyTorch's `MultiheadAttention` projects q, k and v with one packed `[D, 3D]` weight, then
//! unflattens, transposes and selects each third (`Reshape`, `Unsqueeze`, `Transpose`,
//! `Squeeze`, `Gather`): every layer of the encoder copied its packed projection twice before
//! attention could read it. When the selected elements are, row by row, one contiguous block of
//! the product's columns (checked by tracing element indices through the layout ops and the
//! `Gather` with the ops' own evaluation), the three lookups become three products on column
//! blocks of `W`: the same multiply-adds, no copies. Each output element is computed by
//! exactly the operations it was before, so results are bit-identical.

use super::pattern::{Site, View, constant, fused_name, iota, is_layout, push_typed, reshape_to};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::{EvalCtx, Op, Operator};

struct Match {
    nodes: Vec<usize>,
    /// The `Linear` node whose output block is looked up.
    linear: usize,
    /// First column of the block, and its width.
    offset: usize,
    width: usize,
    out: ValueId,
    out_shape: Vec<usize>,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn find(v: &View, at: usize) -> Option<Match> {
    if !matches!(v.op(at), Op::Gather(_)) {
        return None;
    }
    let idx = v.konst(v.input(at, 1)?)?;
    if idx.dtype() != DType::I64 || !idx.shape().is_empty() {
        return None;
    }
    // Back through the layout ops to the product.
    let mut chain = Vec::new();
    let mut cur = v.input(at, 0)?;
    let linear = loop {
        let n = v.def(cur)?;
        if matches!(v.op(n), Op::Linear(_)) {
            break n;
        }
        if !is_layout(v.op(n)) || chain.len() >= 16 {
            return None;
        }
        chain.push(n);
        cur = v.input(n, 0)?;
    };
    let node = v.node(linear);
    // A residual would need the same slicing; weights and bias must be constants.
    if node.inputs.get(3).copied().flatten().is_some() {
        return None;
    }
    let w = v.konst(v.input(linear, 1)?)?;
    if let Some(b) = node.inputs.get(2).copied().flatten() {
        v.konst(b)?;
    }
    let lin_out = v.ty(v.output(linear, 0)?)?;
    let n = *lin_out.shape.last()?;
    if w.shape().len() != 2 || w.shape()[1] != n || n == 0 {
        return None;
    }
    // Trace element indices: product → layout ops → Gather.
    let mut t = iota(&lin_out.shape)?;
    for &c in chain.iter().rev() {
        t = super::pattern::eval_layout(v, c, &t)?;
    }
    let got = v
        .op(at)
        .eval(&[Some(&t), Some(idx)], &EvalCtx::default())
        .ok()?
        .into_iter()
        .next()?;
    let out = v.output(at, 0)?;
    let out_shape = v.ty(out)?.shape.clone();
    if got.shape() != out_shape.as_slice() {
        return None;
    }
    let got = got.view::<i64>().ok()?;
    let rows = lin_out.numel() / n;
    if rows == 0 || got.len() % rows != 0 {
        return None;
    }
    let width = got.len() / rows;
    let offset = usize::try_from(*got.first()?).ok()?;
    if width == 0 || width == n || offset + width > n {
        return None;
    }
    let block = got.iter().enumerate().all(|(i, &g)| {
        let (r, c) = (i / width, i % width);
        usize::try_from(g).is_ok_and(|g| g == r * n + offset + c)
    });
    block.then_some(Match {
        nodes: vec![at],
        linear,
        offset,
        width,
        out,
        out_shape,
    })
}

/// Columns `o..o + e` of a `[K, N]` (or `[N]`) f32 tensor.
fn columns(t: &Tensor, o: usize, e: usize) -> Option<Tensor> {
    let x = t.view::<f32>().ok()?;
    let (k, n) = match t.shape() {
        [k, n] => (*k, *n),
        [n] => (1, *n),
        _ => return None,
    };
    let mut out = Vec::with_capacity(k * e);
    for r in 0..k {
        out.extend_from_slice(x.get(r * n + o..r * n + o + e)?);
    }
    let shape = if t.shape().len() == 2 {
        vec![k, e]
    } else {
        vec![e]
    };
    Tensor::from_vec(shape, out).ok()
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(super::pattern::rewrite_all(g, find, |g, m| {
        let node = g.nodes[m.linear].clone();
        let name = fused_name(g, &m.nodes, "linear_slice");
        let slice = |g: &mut Graph, k: usize, what: &str| -> Option<Option<ValueId>> {
            let Some(id) = node.inputs.get(k).copied().flatten() else {
                return Some(None);
            };
            let t = columns(g.values[id].konst.as_deref()?, m.offset, m.width)?;
            Some(Some(constant(g, format!("{name}:{what}"), t)))
        };
        let (Some(Some(w)), Some(b)) = (slice(g, 1, "W"), slice(g, 2, "b")) else {
            return;
        };
        let inputs = vec![node.inputs[0], Some(w), b, None];
        let y = push_typed(g, &format!("{name}/linear"), node.op.clone(), inputs, 1)[0];
        let r = reshape_to(g, &name, y, &m.out_shape);
        g.replace_uses(m.out, r);
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interp::Interpreter;
    use crate::ir::TensorType;
    use crate::ops::gather::Gather;
    use crate::ops::linear::{Act, Linear};
    use crate::ops::reshape::Reshape;
    use crate::ops::transpose::Transpose;

    /// x [5, 4] · W [4, 6] + b, viewed as [5, 3, 2], transposed to [perm], gathered at `j`.
    fn graph(perm: Vec<i64>, j: i64) -> Graph {
        let mut g = Graph::default();
        let f = |shape: Vec<usize>| Some(TensorType::new(DType::F32, shape).unwrap());
        let x = g.add_value("x".into(), f(vec![5, 4]));
        g.inputs.push(x);
        let w: Vec<f32> = (0..24).map(|i| (i as f32 * 0.37).sin()).collect();
        let w = g.add_const("w", Tensor::from_vec(vec![4, 6], w).unwrap());
        let b = g.add_const("b", Tensor::from_vec(vec![6], vec![0.5f32; 6]).unwrap());
        let y = g.push_node(
            "lin",
            Op::Linear(Linear { act: Act::Relu }),
            vec![Some(x), Some(w), Some(b), None],
            1,
        )[0];
        let s = g.add_const("s", Tensor::from_vec(vec![3], vec![5i64, 3, 2]).unwrap());
        let r = g.push_node(
            "view",
            Op::Reshape(Reshape { allowzero: false }),
            vec![Some(y), Some(s)],
            1,
        )[0];
        let t = g.push_node(
            "perm",
            Op::Transpose(Transpose { perm: Some(perm) }),
            vec![Some(r)],
            1,
        )[0];
        let i = g.add_const("j", Tensor::from_vec(vec![], vec![j]).unwrap());
        let o = g.push_node(
            "pick",
            Op::Gather(Gather { axis: 0 }),
            vec![Some(t), Some(i)],
            1,
        )[0];
        g.outputs.push(o);
        crate::passes::simplify(&mut g).unwrap();
        g
    }

    /// Rewrites `sites` lookups, and the result is bit-identical on random inputs.
    fn check(perm: Vec<i64>, j: i64, sites: usize) {
        let a = graph(perm, j);
        let mut b = a.clone();
        assert_eq!(run(&mut b).unwrap(), sites);
        crate::passes::simplify(&mut b).unwrap();
        if sites > 0 {
            assert!(
                !b.nodes.iter().any(|n| matches!(n.op, Op::Gather(_))),
                "the lookup is gone"
            );
        }
        let x: Vec<f32> = (0..20).map(|i| (i as f32 * 0.71).cos() * 2.0).collect();
        let x = Tensor::from_vec(vec![5, 4], x).unwrap();
        let oa = Interpreter::new(&a)
            .unwrap()
            .run(std::slice::from_ref(&x))
            .unwrap();
        let ob = Interpreter::new(&b).unwrap().run(&[x]).unwrap();
        assert_eq!(oa[0].shape(), ob[0].shape());
        let bits = |t: &Tensor| -> Vec<u32> {
            t.view::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(bits(&oa[0]), bits(&ob[0]));
    }

    #[test]
    fn a_contiguous_block_of_columns_becomes_a_smaller_product() {
        // [3, 5, 2]: head j is columns 2j..2j+2 of every row.
        check(vec![1, 0, 2], 0, 1);
        check(vec![1, 0, 2], 2, 1);
    }

    #[test]
    fn a_lookup_that_is_not_a_column_block_stays() {
        // Gathering along the rows ([5, 3, 2] unchanged, pick row 1): the whole row, not a
        // block of every row.
        check(vec![0, 1, 2], 1, 0);
        // [2, 3, 5]: every other column (stride 2), not contiguous.
        check(vec![2, 1, 0], 0, 0);
    }

    #[test]
    fn splits_the_encoders_packed_projections() {
        use crate::import::{self, ImportOptions};
        let p = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../models/blind/encoder.onnx");
        let mut g = import::load(&p, &ImportOptions::default()).unwrap();
        crate::passes::simplify(&mut g).unwrap();
        let report = crate::passes::fuse::fuse(&mut g).unwrap();
        let sites = report.iter().find(|(n, _)| *n == "linear_slice").unwrap().1;
        // q, k and v of each of the four layers.
        assert_eq!(sites, 12);
        assert!(!g.nodes.iter().any(|n| {
            matches!(n.op, Op::Transpose(_) | Op::Gather(_))
                && g.ty(n.outputs[0].unwrap())
                    .is_some_and(|t| t.dtype == DType::F32)
                && n.name.contains("select")
        }));
    }
}
