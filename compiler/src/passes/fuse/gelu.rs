//! `gelu`: the exporters' decompositions of GELU → one `Gelu`.
//!
//! ```text
//! erf:   x · 0.5 · (1 + Erf(x / 1.4142135))         (or x · 0.70710677 inside the Erf)
//! tanh:  x · 0.5 · (1 + Tanh(0.7978846 · (x + 0.044715 · x³)))   (x³ as Pow(x, 3) or x·x·x)
//! ```
//!
//! The outer product may be associated either way: `(x · a) · 0.5`, `(a · 0.5) · x` or
//! `(x · 0.5) · a` (with `· 0.5` also written `/ 2`), every multiply and add in either operand
//! order. Constants match within a relative 1e-6. Fires only when the intermediates have no
//! reader outside the pattern and the result has `x`'s type (float).

use super::pattern::{Site, View, fused_name, push_typed, rewrite_all};
use crate::error::Result;
use crate::ir::{Graph, ValueId};
use crate::ops::Op;
use crate::ops::gelu::{Approximate, Gelu};

/// `sqrt(2 / pi)`.
const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;

struct Match {
    nodes: Vec<usize>,
    x: ValueId,
    out: ValueId,
    approximate: Approximate,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "gelu");
        let op = Op::Gelu(Gelu {
            approximate: m.approximate,
        });
        let y = push_typed(g, &name, op, vec![Some(m.x)], 1)[0];
        g.replace_uses(m.out, y);
    }))
}

fn is_mul(op: &Op) -> bool {
    matches!(op, Op::Mul(_))
}

fn is_add(op: &Op) -> bool {
    matches!(op, Op::Add(_))
}

fn find(v: &View, at: usize) -> Option<Match> {
    let (x, nodes, f_out, approximate) = match v.op(at) {
        Op::Erf(_) => {
            // Erf(x / sqrt 2)
            let arg = v.input(at, 0)?;
            let pre = v.def(arg)?;
            let (x, k) = v.scaled(pre)?;
            if !super::pattern::close_to(k, std::f64::consts::FRAC_1_SQRT_2) {
                return None;
            }
            (x, vec![pre, at], v.output(at, 0)?, Approximate::None)
        }
        Op::Tanh(_) => {
            let (x, mut nodes) = tanh_argument(v, v.input(at, 0)?)?;
            nodes.push(at);
            (x, nodes, v.output(at, 0)?, Approximate::Tanh)
        }
        _ => return None,
    };
    let ty = v.ty(x)?;
    if !ty.dtype.is_float() {
        return None;
    }
    let (mut outer_nodes, out) = outer(v, x, f_out)?;
    let mut all = nodes;
    all.append(&mut outer_nodes);
    if !v.same_type(x, out) || !v.closed(&all, out) {
        return None;
    }
    Some(Match {
        nodes: all,
        x,
        out,
        approximate,
    })
}

/// `0.7978846 · (x + 0.044715 · x³)`: returns `x` and the nodes.
fn tanh_argument(v: &View, arg: ValueId) -> Option<(ValueId, Vec<usize>)> {
    let m = v.def_if(arg, is_mul)?;
    let (s, k) = v.with_scalar(m)?;
    if !super::pattern::close_to(k, SQRT_2_OVER_PI) {
        return None;
    }
    let add = v.def_if(s, is_add)?;
    let (a, b) = v.operands(add)?;
    for (x, w) in [(a, b), (b, a)] {
        let Some(wm) = v.def_if(w, is_mul) else {
            continue;
        };
        let Some((cube, c)) = v.with_scalar(wm) else {
            continue;
        };
        if !super::pattern::close_to(c, 0.044715) {
            continue;
        }
        if let Some(mut cube_nodes) = cube_of(v, cube, x) {
            let mut nodes = vec![m, add, wm];
            nodes.append(&mut cube_nodes);
            return Some((x, nodes));
        }
    }
    None
}

/// The nodes computing `x³` as `Pow(x, 3)`, `x · (x · x)` or `(x · x) · x`.
fn cube_of(v: &View, cube: ValueId, x: ValueId) -> Option<Vec<usize>> {
    let n = v.def(cube)?;
    match v.op(n) {
        Op::Pow(_) => {
            let (b, e) = v.operands(n)?;
            (b == x && v.scalar_is(e, 3.0)).then(|| vec![n])
        }
        Op::Mul(_) => {
            let sq = v.other(n, x)?;
            let s = v.def_if(sq, is_mul)?;
            (v.operands(s)? == (x, x)).then(|| vec![n, s])
        }
        _ => None,
    }
}

/// From `f` (the Erf or Tanh output): `x · 0.5 · (1 + f)` in its associations. Returns the
/// nodes after `f` and the result.
fn outer(v: &View, x: ValueId, f: ValueId) -> Option<(Vec<usize>, ValueId)> {
    let add = v.sole_reader_if(f, is_add)?;
    if !v.other(add, f).is_some_and(|c| v.scalar_is(c, 1.0)) {
        return None;
    }
    let a = v.output(add, 0)?;
    let m1 = v.sole_reader_if(a, is_mul)?;
    let o = v.other(m1, a)?;
    let p = v.output(m1, 0)?;
    if o == x {
        // (x · a) · 0.5
        let m2 = v.sole_reader(p)?;
        let (y, k) = v.scaled(m2)?;
        if y != p || !super::pattern::close_to(k, 0.5) {
            return None;
        }
        return Some((vec![add, m1, m2], v.output(m2, 0)?));
    }
    if v.scalar_is(o, 0.5) {
        // (a · 0.5) · x
        let m2 = v.sole_reader_if(p, is_mul)?;
        if v.other(m2, p)? != x {
            return None;
        }
        return Some((vec![add, m1, m2], v.output(m2, 0)?));
    }
    // (x · 0.5) · a
    let h = v.def(o)?;
    let (y, k) = v.scaled(h)?;
    if y != x || !super::pattern::close_to(k, 0.5) {
        return None;
    }
    Some((vec![h, add, m1], p))
}

#[cfg(test)]
// The exporters' literals (1.4142135, 0.70710677) are what the matcher must accept.
#[allow(clippy::approx_constant)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, count};
    use super::*;
    use crate::ops::{add::Add, div::Div, erf::Erf, mul::Mul, pow::Pow, tanh::Tanh};

    /// x · 0.5 · (1 + erf(x / c)) in the legacy exporter's form.
    fn erf_graph(c: f32, extra_reader: bool) -> Graph {
        let mut b = G::new(17);
        let x = b.input("x", &[2, 8]);
        let k = b.scalar(c);
        let d = b.node(Op::Div(Div), &[x, k]);
        let e = b.node(Op::Erf(Erf), &[d]);
        let one = b.scalar(1.0);
        let a = b.node(Op::Add(Add), &[e, one]);
        let m = b.node(Op::Mul(Mul), &[x, a]);
        let half = b.scalar(0.5);
        let y = b.node(Op::Mul(Mul), &[m, half]);
        let mut outs = vec![y];
        if extra_reader {
            outs.push(b.node(Op::Tanh(Tanh), &[e]));
        }
        b.finish(&outs)
    }

    #[test]
    fn erf_form_fuses() {
        let g = erf_graph(1.414_213_5, false);
        let f = check_rewrite(&g, run, 1, 4.0);
        assert_eq!(count(&f, "Gelu"), 1);
        assert_eq!(f.nodes.len(), 1);
    }

    #[test]
    fn half_first_and_mul_by_inverse_sqrt2_fuse() {
        // (x · 0.5) · (1 + erf(0.70710677 · x))
        let mut b = G::new(20);
        let x = b.input("x", &[3, 4]);
        let k = b.scalar(0.707_106_77);
        let d = b.node(Op::Mul(Mul), &[k, x]);
        let e = b.node(Op::Erf(Erf), &[d]);
        let one = b.scalar(1.0);
        let a = b.node(Op::Add(Add), &[one, e]);
        let half = b.scalar(0.5);
        let h = b.node(Op::Mul(Mul), &[x, half]);
        let y = b.node(Op::Mul(Mul), &[h, a]);
        let g = b.finish(&[y]);
        let f = check_rewrite(&g, run, 1, 4.0);
        assert_eq!(f.nodes.len(), 1);
        // (a · 0.5) · x
        let mut b = G::new(20);
        let x = b.input("x", &[3, 4]);
        let k = b.scalar(1.414_213_5);
        let d = b.node(Op::Div(Div), &[x, k]);
        let e = b.node(Op::Erf(Erf), &[d]);
        let one = b.scalar(1.0);
        let a = b.node(Op::Add(Add), &[e, one]);
        let half = b.scalar(0.5);
        let h = b.node(Op::Mul(Mul), &[a, half]);
        let y = b.node(Op::Mul(Mul), &[x, h]);
        let g = b.finish(&[y]);
        check_rewrite(&g, run, 1, 4.0);
    }

    #[test]
    fn tanh_form_fuses() {
        for pow in [true, false] {
            let mut b = G::new(17);
            let x = b.input("x", &[2, 16]);
            let cube = if pow {
                let three = b.scalar(3.0);
                b.node(Op::Pow(Pow), &[x, three])
            } else {
                let sq = b.node(Op::Mul(Mul), &[x, x]);
                b.node(Op::Mul(Mul), &[x, sq])
            };
            let c = b.scalar(0.044715);
            let w = b.node(Op::Mul(Mul), &[cube, c]);
            let s = b.node(Op::Add(Add), &[x, w]);
            let k = b.scalar(0.797_884_6);
            let t = b.node(Op::Mul(Mul), &[k, s]);
            let th = b.node(Op::Tanh(Tanh), &[t]);
            let one = b.scalar(1.0);
            let a = b.node(Op::Add(Add), &[th, one]);
            let m = b.node(Op::Mul(Mul), &[x, a]);
            let half = b.scalar(0.5);
            let y = b.node(Op::Mul(Mul), &[m, half]);
            let g = b.finish(&[y]);
            let f = check_rewrite(&g, run, 1, 4.0);
            assert_eq!(f.nodes.len(), 1);
            assert!(matches!(
                &f.nodes[0].op,
                Op::Gelu(Gelu {
                    approximate: Approximate::Tanh
                })
            ));
        }
    }

    #[test]
    fn does_not_fire_on_wrong_constant_or_shared_intermediate() {
        // sqrt(2) to 5 digits is outside the 1e-6 relative tolerance.
        check_rewrite(&erf_graph(1.4142, false), run, 0, 4.0);
        // The Erf output is read outside the pattern.
        let f = check_rewrite(&erf_graph(1.414_213_5, true), run, 0, 4.0);
        assert_eq!(count(&f, "Gelu"), 0);
    }
}
