//! `gather_add`: the sum of a value and rows looked up in a constant table, in one op.
//!
//! ```text
//! Add(x, Gather(T, i))  or  Add(Gather(T, i), x)   →   GatherAdd(x, T, i)
//! ```
//!
//! for a constant f32 `[V, d]` table gathered along axis 0 with i64 indices, the lookup read by
//! nothing else, and `x` of the sum's type (no broadcast). The AR head's decode steps sum their
//! GRU input products this way (`gather_linear` writes them as lookups plus adds): each lookup
//! then costs one pass over its rows instead of a gather and an add. IEEE addition is
//! commutative, so the operand order of the `Add` changes no bit.

use super::pattern::{Site, View, fused_name, push_typed};
use crate::error::Result;
use crate::ir::{DType, Graph, ValueId};
use crate::ops::Op;
use crate::ops::gather_add::GatherAdd;

struct Match {
    nodes: Vec<usize>,
    out: ValueId,
    x: ValueId,
    table: ValueId,
    idx: ValueId,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn find(v: &View, at: usize) -> Option<Match> {
    if !matches!(v.op(at), Op::Add(_)) {
        return None;
    }
    let out = v.output(at, 0)?;
    let out_ty = v.ty(out)?;
    let (a, b) = v.operands(at)?;
    // The first operand that is a lookup read only by this sum.
    [(a, b), (b, a)].into_iter().find_map(|(g, x)| {
        let gn = v.def_if(g, |o| matches!(o, Op::Gather(ga) if ga.axis == 0))?;
        v.sole_reader(g).filter(|&r| r == at)?;
        let table = v.input(gn, 0)?;
        let idx = v.input(gn, 1)?;
        let t = v.konst(table)?;
        let ok = t.dtype() == DType::F32
            && t.rank() == 2
            && v.ty(idx)?.dtype == DType::I64
            && v.ty(x)? == out_ty
            && v.ty(g)? == out_ty;
        ok.then(|| Match {
            nodes: vec![gn, at],
            out,
            x,
            table,
            idx,
        })
    })
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(super::pattern::rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "gather_add");
        let op = Op::GatherAdd(GatherAdd);
        let out = push_typed(g, &name, op, vec![Some(m.x), Some(m.table), Some(m.idx)], 1)[0];
        g.replace_uses(m.out, out);
    }))
}

#[cfg(test)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, random};
    use super::*;
    use crate::interp::Interpreter;
    use crate::ir::Tensor;
    use crate::ops::add::Add;
    use crate::ops::argmax::ArgMax;
    use crate::ops::gather::Gather;

    /// Both operand orders fuse, bit for bit; a lookup that another node also reads, a
    /// broadcast sum and a gather along another axis do not.
    #[test]
    fn fuses_single_use_lookups_into_the_sum() {
        let gather = |axis| Op::Gather(Gather { axis });
        let argmax = || {
            Op::ArgMax(ArgMax {
                axis: 1,
                keepdims: false,
                select_last_index: false,
            })
        };
        let mut t = G::new(17);
        let x = t.input("x", &[3, 8]);
        // Run-time indices (constant ones would fold the lookups away).
        let (y, z, w) = (
            t.input("y", &[3, 5]),
            t.input("z", &[3, 5]),
            t.input("w", &[1, 5]),
        );
        let table = t.konst(&[5, 8], 7);
        let (i, j, k) = (
            t.node(argmax(), &[y]),
            t.node(argmax(), &[z]),
            t.node(argmax(), &[w]),
        );
        let g1 = t.node(gather(0), &[table, i]);
        let s1 = t.node(Op::Add(Add), &[x, g1]);
        let g2 = t.node(gather(0), &[table, j]);
        let s2 = t.node(Op::Add(Add), &[g2, s1]);
        // Read by two sums: stays a Gather.
        let g3 = t.node(gather(0), &[table, i]);
        let s3 = t.node(Op::Add(Add), &[s2, g3]);
        let s4 = t.node(Op::Add(Add), &[s3, g3]);
        // Broadcast: [3, 8] + [1, 8] stays an Add.
        let g5 = t.node(gather(0), &[table, k]);
        let s5 = t.node(Op::Add(Add), &[s4, g5]);
        // Along axis 1 of a [3, 8] table: stays.
        let cols = t.konst(&[3, 8], 9);
        let v = t.input("v", &[8, 8]);
        let c = t.node(argmax(), &[v]);
        let g6 = t.node(gather(1), &[cols, c]);
        let s6 = t.node(Op::Add(Add), &[s5, g6]);
        let g = t.finish(&[s6]);
        let f = check_rewrite(&g, run, 2, 1.0);
        let fused = f
            .nodes
            .iter()
            .filter(|n| matches!(n.op, Op::GatherAdd(_)))
            .count();
        let gathers = f
            .nodes
            .iter()
            .filter(|n| matches!(n.op, Op::Gather(_)))
            .count();
        assert_eq!((fused, gathers), (2, 3));
        let shapes = [vec![3, 8], vec![3, 5], vec![3, 5], vec![1, 5], vec![8, 8]];
        let ins: Vec<Tensor> = (0u64..)
            .zip(shapes)
            .map(|(seed, s)| Tensor::from_vec(s.clone(), random(s.iter().product(), seed)).unwrap())
            .collect();
        let bits = |g: &Graph| {
            let out = Interpreter::new(g).unwrap().run(&ins).unwrap();
            let v = out[0].view::<f32>().unwrap();
            v.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(&g), bits(&f));
    }
}
