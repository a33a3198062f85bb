//! `layer_norm`: the decomposed layer normalisation → one `LayerNormalization`.
//!
//! ```text
//! m = ReduceMean(x, axes)            axes: the last k axes, keepdims
//! d = x - m
//! v = ReduceMean(d², axes)           d² as Pow(d, 2) or d · d
//! n = d / Sqrt(v + eps)              or d · (1 / Sqrt(v + eps)), or d · Pow(v + eps, -0.5)
//! y = n · scale + bias               both optional, constants
//! ```
//!
//! → `LayerNormalization(x, scale, bias)` with `axis` the first reduced axis and `epsilon` the
//! added constant (scale ones when absent). The scale and bias must not vary along the kept
//! (leading) axes; they are laid out over the normalised axes at compile time. Only f32 (the
//! op's statistics are f32). `Reciprocal` is not an IR op, so that spelling cannot occur.

use super::pattern::{Site, View, constant, fused_name, push_typed, rewrite_all};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::common::broadcast_index;
use crate::ops::layer_normalization::LayerNormalization;

struct Match {
    nodes: Vec<usize>,
    x: ValueId,
    out: ValueId,
    axis: usize,
    epsilon: f32,
    scale: Tensor,
    bias: Option<Tensor>,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "layer_norm");
        let s = constant(g, format!("{name}/scale"), m.scale);
        let b = m.bias.map(|b| constant(g, format!("{name}/bias"), b));
        let op = Op::LayerNormalization(LayerNormalization {
            axis: m.axis as i64,
            epsilon: m.epsilon,
        });
        let y = push_typed(g, &name, op, vec![Some(m.x), Some(s), b], 1)[0];
        g.replace_uses(m.out, y);
    }))
}

/// The reduced axes of a `ReduceMean` node reading `x`, when they are a suffix `[axis, rank)`
/// and the dims are kept: `axis`.
fn suffix_mean(v: &View, n: usize, x: ValueId) -> Option<usize> {
    let Op::ReduceMean(r) = v.op(n) else {
        return None;
    };
    if v.input(n, 0)? != x || !r.0.keepdims {
        return None;
    }
    let shape = &v.ty(x)?.shape;
    let axes = match (r.0.axes_input, v.input(n, 1)) {
        (true, Some(a)) => Some(v.konst(a)?.to_i64_vec().ok()?),
        _ => None,
    };
    let (mask, _) = r.0.plan(shape, axes.as_deref()).ok()?;
    let mask = mask?;
    let axis = mask.iter().position(|&m| m)?;
    mask[axis..].iter().all(|&m| m).then_some(axis)
}

fn find(v: &View, at: usize) -> Option<Match> {
    // Anchor: d = Sub(x, ReduceMean(x)).
    if !matches!(v.op(at), Op::Sub(_)) {
        return None;
    }
    let (x, mean) = v.operands(at)?;
    let xt = v.ty(x)?;
    if xt.dtype != DType::F32 {
        return None;
    }
    let mean_node = v.def(mean)?;
    let axis = suffix_mean(v, mean_node, x)?;
    let d = v.output(at, 0)?;
    if v.is_output(d) {
        return None;
    }
    // d has two readers: the square and the normalising node.
    let readers = v.readers(d);
    if readers.len() != 2 {
        return None;
    }
    let square = |n: usize| match v.op(n) {
        Op::Pow(_) => v
            .operands(n)
            .is_some_and(|(b, e)| b == d && v.scalar_is(e, 2.0)),
        Op::Mul(_) => v.operands(n) == Some((d, d)),
        _ => false,
    };
    let (sq, norm) = match (readers[0], readers[1]) {
        (a, b) if square(a) => (a, b),
        (a, b) if square(b) => (b, a),
        _ => return None,
    };
    let var_node = v.sole_reader(v.output(sq, 0)?)?;
    if suffix_mean(v, var_node, v.output(sq, 0)?)? != axis {
        return None;
    }
    let add = v.sole_reader_if(v.output(var_node, 0)?, |o| matches!(o, Op::Add(_)))?;
    let (_, eps) = v.with_scalar(add)?;
    if !(eps > 0.0 && eps < 1.0) {
        return None;
    }
    let ve = v.output(add, 0)?;
    let mut nodes = vec![mean_node, at, sq, var_node, add];
    // The denominator, ending at the normalising node `norm`.
    let r = v.sole_reader(ve)?;
    match v.op(r) {
        Op::Sqrt(_) => {
            let std = v.output(r, 0)?;
            nodes.push(r);
            match v.op(norm) {
                Op::Div(_) if v.operands(norm)? == (d, std) => {}
                Op::Mul(_) => {
                    let inv = v.other(norm, d)?;
                    let rec = v.def_if(inv, |o| matches!(o, Op::Div(_)))?;
                    let (one, s) = v.operands(rec)?;
                    if s != std || !v.scalar_is(one, 1.0) {
                        return None;
                    }
                    nodes.push(rec);
                }
                _ => return None,
            }
        }
        Op::Pow(_) => {
            let (b, e) = v.operands(r)?;
            if b != ve || !v.scalar_is(e, -0.5) {
                return None;
            }
            if !matches!(v.op(norm), Op::Mul(_)) || v.other(norm, d)? != v.output(r, 0)? {
                return None;
            }
            nodes.push(r);
        }
        _ => return None,
    }
    nodes.push(norm);
    let mut out = v.output(norm, 0)?;
    let trailing = &xt.shape[axis..];
    // Optional constant scale, then optional constant bias.
    let mut scale = None;
    let mut bias = None;
    if let Some(m) = v.sole_reader_if(out, |o| matches!(o, Op::Mul(_)))
        && let Some(t) = v
            .other(m, out)
            .and_then(|c| over_axes(v, c, axis, trailing))
        && v.same_type(x, v.output(m, 0)?)
    {
        scale = Some(t);
        nodes.push(m);
        out = v.output(m, 0)?;
    }
    if let Some(a) = v.sole_reader_if(out, |o| matches!(o, Op::Add(_)))
        && let Some(t) = v
            .other(a, out)
            .and_then(|c| over_axes(v, c, axis, trailing))
        && v.same_type(x, v.output(a, 0)?)
    {
        bias = Some(t);
        nodes.push(a);
        out = v.output(a, 0)?;
    }
    if !v.same_type(x, out) || !v.closed(&nodes, out) {
        return None;
    }
    let scale = match scale {
        Some(s) => s,
        None => {
            Tensor::from_vec(trailing.to_vec(), vec![1.0f32; trailing.iter().product()]).ok()?
        }
    };
    Some(Match {
        nodes,
        x,
        out,
        axis,
        epsilon: eps as f32,
        scale,
        bias,
    })
}

/// A constant f32 operand `c` that broadcasts to `x` without varying along the axes before
/// `axis`, laid out as `trailing` (the normalised dims).
fn over_axes(v: &View, c: ValueId, axis: usize, trailing: &[usize]) -> Option<Tensor> {
    let t = v.konst(c)?;
    if t.dtype() != DType::F32 {
        return None;
    }
    let s = t.shape();
    let rank = axis + trailing.len();
    if s.len() > rank {
        return None;
    }
    // Right-aligned: dims over kept axes must be 1, dims over normalised axes 1 or equal.
    let lead = rank - s.len();
    for (k, &d) in s.iter().enumerate() {
        let a = lead + k;
        let ok = if a < axis {
            d == 1
        } else {
            d == 1 || d == trailing[a - axis]
        };
        if !ok {
            return None;
        }
    }
    let tail: Vec<usize> = if s.len() > trailing.len() {
        s[s.len() - trailing.len()..].to_vec()
    } else {
        s.to_vec()
    };
    let vals = t.view::<f32>().ok()?;
    let idx = broadcast_index(&tail, trailing);
    let data: Vec<f32> = idx
        .iter()
        .map(|&i| vals.get(i).copied())
        .collect::<Option<_>>()?;
    Tensor::from_vec(trailing.to_vec(), data).ok()
}

#[cfg(test)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, count};
    use super::*;
    use crate::ops::reduce_sum::Reduce;
    use crate::ops::{
        add::Add, div::Div, mul::Mul, pow::Pow, reduce_mean::ReduceMean, sqrt::Sqrt, sub::Sub,
        tanh::Tanh,
    };

    fn mean(axes: &[i64]) -> Op {
        Op::ReduceMean(ReduceMean(Reduce {
            axes_attr: Some(axes.to_vec()),
            axes_input: false,
            keepdims: true,
            noop_with_empty_axes: false,
        }))
    }

    struct Opts {
        axes: Vec<i64>,
        eps: f32,
        mul_square: bool,
        reciprocal: bool,
        affine: bool,
        extra_reader: bool,
    }

    const BASE: Opts = Opts {
        axes: Vec::new(),
        eps: 1e-5,
        mul_square: false,
        reciprocal: false,
        affine: true,
        extra_reader: false,
    };

    fn graph(o: Opts) -> Graph {
        let mut b = G::new(17);
        let x = b.input("x", &[3, 5, 16]);
        let axes = if o.axes.is_empty() { vec![-1] } else { o.axes };
        let m = b.node(mean(&axes), &[x]);
        let d = b.node(Op::Sub(Sub), &[x, m]);
        let sq = if o.mul_square {
            b.node(Op::Mul(Mul), &[d, d])
        } else {
            let two = b.scalar(2.0);
            b.node(Op::Pow(Pow), &[d, two])
        };
        let var = b.node(mean(&axes), &[sq]);
        let eps = b.scalar(o.eps);
        let ve = b.node(Op::Add(Add), &[var, eps]);
        let std = b.node(Op::Sqrt(Sqrt), &[ve]);
        let mut y = if o.reciprocal {
            let one = b.scalar(1.0);
            let inv = b.node(Op::Div(Div), &[one, std]);
            b.node(Op::Mul(Mul), &[inv, d])
        } else {
            b.node(Op::Div(Div), &[d, std])
        };
        if o.affine {
            let s = b.konst(&[16], 3);
            y = b.node(Op::Mul(Mul), &[s, y]);
            let bias = b.konst(&[1, 1, 16], 4);
            y = b.node(Op::Add(Add), &[y, bias]);
        }
        let mut outs = vec![y];
        if o.extra_reader {
            outs.push(b.node(Op::Tanh(Tanh), &[std]));
        }
        b.finish(&outs)
    }

    #[test]
    fn decomposition_fuses() {
        let f = check_rewrite(&graph(BASE), run, 1, 3.0);
        assert_eq!(f.nodes.len(), 1);
        assert_eq!(count(&f, "LayerNormalization"), 1);
    }

    #[test]
    fn variants_fuse() {
        let f = check_rewrite(
            &graph(Opts {
                mul_square: true,
                reciprocal: true,
                affine: false,
                ..BASE
            }),
            run,
            1,
            3.0,
        );
        assert_eq!(f.nodes.len(), 1);
        // Over the last two axes.
        let f = check_rewrite(
            &graph(Opts {
                axes: vec![1, 2],
                ..BASE
            }),
            run,
            1,
            3.0,
        );
        let Op::LayerNormalization(ln) = &f.nodes[0].op else {
            panic!("{:?}", f.nodes[0].op)
        };
        assert_eq!(ln.axis, 1);
    }

    #[test]
    fn does_not_fire() {
        // The standard deviation is read outside the pattern.
        check_rewrite(
            &graph(Opts {
                extra_reader: true,
                ..BASE
            }),
            run,
            0,
            3.0,
        );
        // Reducing a non-suffix axis is no layer norm.
        check_rewrite(
            &graph(Opts {
                axes: vec![1],
                ..BASE
            }),
            run,
            0,
            3.0,
        );
        // A negative "epsilon" is a wrong constant.
        check_rewrite(&graph(Opts { eps: -1e-5, ..BASE }), run, 0, 0.5);
    }
}
