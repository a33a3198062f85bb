//! `expected_bin`: the curvature decode of the AR head, the bin nearest the softmax-expected
//! centre, in one op.
//!
//! ```text
//! p = Softmax(x)          (last axis)
//! e = ReduceSum(p · c)    (last axis, keepdims; Mul in either operand order)
//! d = c − e
//! ArgMax(Neg(d · d))      (last axis, first index)   →   ExpectedBin(x, c)
//! ```
//!
//! for constant centres `c` of `n` elements (the same values in the product and the
//! difference), finite and strictly ascending, each intermediate read by the next node only.
//! Each decode step of the AR head runs these seven ops over `[K, 256]`: seven passes over
//! memory, one of them a division per element, and two broadcasting kernels. The fused op
//! reads the logits twice (maximum, then both sums) and compares the expectation with the
//! centres once.
//! The interpreter evaluates it as the seven ops (the same bits); the generated kernel's index
//! is tested equal to theirs.

use super::pattern::{Site, View, constant, fused_name, push_typed};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::common::norm_axis;
use crate::ops::expected_bin::{ExpectedBin, centres_ok};

struct Match {
    nodes: Vec<usize>,
    out: ValueId,
    logits: ValueId,
    centres: Vec<f32>,
    keepdims: bool,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

/// The values of a constant f32 `[1, .., 1, n]` tensor.
fn centres_of(v: &View, c: ValueId, n: usize) -> Option<Vec<f32>> {
    let t = v.konst(c)?;
    let (&last, lead) = t.shape().split_last()?;
    if t.dtype() != DType::F32 || last != n || lead.iter().any(|&d| d != 1) {
        return None;
    }
    Some(t.view::<f32>().ok()?.to_vec())
}

/// The last axis of a value of rank `r`, normalised.
fn is_last(axis: i64, r: usize) -> bool {
    r > 0 && norm_axis(axis, r).ok() == Some(r - 1)
}

/// The node writing `x`, if its op satisfies `is` and `reader` is the only reader of `x`.
fn fed_by(v: &View, x: ValueId, reader: usize, is: impl Fn(&Op) -> bool) -> Option<usize> {
    v.sole_reader(x).filter(|&r| r == reader)?;
    v.def_if(x, is)
}

fn find(v: &View, at: usize) -> Option<Match> {
    let Op::ArgMax(am) = v.op(at) else {
        return None;
    };
    let out = v.output(at, 0)?;
    let neg_out = v.input(at, 0)?;
    let ty = v.ty(neg_out)?;
    let (r, n) = (ty.rank(), *ty.shape.last()?);
    if am.select_last_index || !is_last(am.axis, r) || n < 2 {
        return None;
    }
    let neg = fed_by(v, neg_out, at, |o| matches!(o, Op::Neg(_)))?;
    let sq = fed_by(v, v.input(neg, 0)?, neg, |o| matches!(o, Op::Mul(_)))?;
    let (d, d_again) = v.operands(sq)?;
    // `d` is read twice by the square and by nothing else.
    if d != d_again || v.readers(d) != [sq] || v.is_output(d) {
        return None;
    }
    let sub = v.def_if(d, |o| matches!(o, Op::Sub(_)))?;
    let (c, e) = v.operands(sub)?;
    let centres = centres_of(v, c, n)?;
    let rs = fed_by(v, e, sub, |o| matches!(o, Op::ReduceSum(_)))?;
    let prod_out = v.input(rs, 0)?;
    let prod = fed_by(v, prod_out, rs, |o| matches!(o, Op::Mul(_)))?;
    let (a, b) = v.operands(prod)?;
    let (p, c2) = if v.konst(b).is_some() { (a, b) } else { (b, a) };
    if centres_of(v, c2, n)? != centres {
        return None;
    }
    let sm = fed_by(
        v,
        p,
        prod,
        |o| matches!(o, Op::Softmax(s) if is_last(s.axis, r)),
    )?;
    let logits = v.input(sm, 0)?;
    // Types: the softmax, its product and `d` are `[.., n]`, the expectation `[.., 1]`.
    let mut row = ty.shape.clone();
    row[r - 1] = 1;
    let shapes_ok = [logits, p, prod_out, d]
        .iter()
        .all(|&x| v.ty(x) == Some(ty))
        && v.ty(e).map(|t| &t.shape) == Some(&row)
        && ty.dtype == DType::F32;
    let wide: Vec<f64> = centres.iter().map(|&x| f64::from(x)).collect();
    (shapes_ok && centres_ok(&wide)).then(|| Match {
        nodes: vec![sm, prod, rs, sub, sq, neg, at],
        out,
        logits,
        centres,
        keepdims: am.keepdims,
    })
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(super::pattern::rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "expected_bin");
        let n = m.centres.len();
        let Ok(t) = Tensor::from_vec(vec![n], m.centres) else {
            return;
        };
        let c = constant(g, format!("{name}/centers"), t);
        let op = Op::ExpectedBin(ExpectedBin {
            keepdims: m.keepdims,
        });
        let out = push_typed(g, &name, op, vec![Some(m.logits), Some(c)], 1)[0];
        g.replace_uses(m.out, out);
    }))
}

#[cfg(test)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, count};
    use super::*;
    use crate::ops::argmax::ArgMax;
    use crate::ops::mul::Mul;
    use crate::ops::neg::Neg;
    use crate::ops::reduce_sum::{Reduce, ReduceSum};
    use crate::ops::softmax::Softmax;
    use crate::ops::sub::Sub;

    /// The decode as the AR head exports it, over `axis`, with the product's operands swapped
    /// when `swap`, centres `c` in the product and `c2` in the difference. Returns the ArgMax
    /// output.
    fn decode(t: &mut G, x: ValueId, c: ValueId, c2: ValueId, swap: bool, axis: i64) -> ValueId {
        let p = t.node(
            Op::Softmax(Softmax {
                axis,
                flatten: false,
            }),
            &[x],
        );
        let pc = if swap {
            t.node(Op::Mul(Mul), &[c, p])
        } else {
            t.node(Op::Mul(Mul), &[p, c])
        };
        let axes = t.ints(&[-1]);
        let e = t.node(
            Op::ReduceSum(ReduceSum(Reduce {
                axes_attr: None,
                axes_input: true,
                keepdims: true,
                noop_with_empty_axes: false,
            })),
            &[pc, axes],
        );
        let d = t.node(Op::Sub(Sub), &[c2, e]);
        let d2 = t.node(Op::Mul(Mul), &[d, d]);
        let neg = t.node(Op::Neg(Neg), &[d2]);
        t.node(
            Op::ArgMax(ArgMax {
                axis: -1,
                keepdims: false,
                select_last_index: false,
            }),
            &[neg],
        )
    }

    fn ascending(t: &mut G, n: usize) -> ValueId {
        let v: Vec<f32> = (0..n)
            .map(|j| (j as f32 - 3.0) * 0.25 + 0.01 * (j * j) as f32)
            .collect();
        t.0.add_const("centres", Tensor::from_vec(vec![n], v).unwrap())
    }

    /// Both operand orders of the product fuse, with the same indices as the seven ops;
    /// centres that differ between the product and the difference, unsorted centres, and a
    /// softmax over another axis do not.
    #[test]
    fn fuses_the_expected_curvature_decode() {
        let mut t = G::new(20);
        let x = t.input("x", &[5, 8]);
        let y = t.input("y", &[5, 8]);
        let c = ascending(&mut t, 8);
        let a = decode(&mut t, x, c, c, false, -1);
        let b = decode(&mut t, y, c, c, true, 1);
        // Another set of centres in the difference: stays.
        let other = t.konst(&[8], 3);
        let s1 = decode(&mut t, x, c, other, false, -1);
        // Unsorted centres (the same in both places): stays.
        let s2 = decode(&mut t, y, other, other, false, -1);
        // Softmax over axis 0: stays.
        let s3 = decode(&mut t, x, c, c, false, 0);
        let g = t.finish(&[a, b, s1, s2, s3]);
        // Scaled logits spread the softmax from flat to peaked.
        let f = check_rewrite(&g, run, 2, 4.0);
        assert_eq!(count(&f, "ExpectedBin"), 2);
        assert_eq!(count(&f, "Softmax"), 3);
    }
}
