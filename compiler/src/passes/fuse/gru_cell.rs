//! `gru_cell`: one step of PyTorch's `nn.GRUCell` as the exporters write it → the ONNX `GRU`
//! op over a sequence of one.
//!
//! ```text
//! gi = Gemm(x, W_ih, b_ih)    gh = Gemm(h, W_hh, b_hh)     each Split in 3 along axis 1
//! r  = Sigmoid(gh[a] + gi[a])
//! z  = Sigmoid(gh[b] + gi[b])
//! n  = Tanh(gi[c] + r ⊙ gh[c])
//! h' = (h - n) ⊙ z + n        or n - (n - h) ⊙ z, or (1 - z) ⊙ n + z ⊙ h
//! ```
//!
//! The gates are told apart by structure (the reset gate is the sigmoid that multiplies the
//! hidden candidate), not by position; PyTorch's order is r, z, n. The result is `GRU` with
//! `linear_before_reset = 1` (that is GRUCell's candidate) and `W`, `R`, `B` rebuilt at compile
//! time in ONNX gate order z, r, h (`transB` and `alpha`/`beta` folded in), between
//! `Unsqueeze`s of `x` and `h` to `[seq = 1, batch, ·]` and a `Squeeze` of `Y_h`
//! (`[dirs = 1, batch, hidden]`): aliases at run time.

use super::pattern::{Site, View, constant, fused_name, push_typed, rewrite_all};
use crate::error::Result;
use crate::ir::{DType, Graph, Tensor, ValueId};
use crate::ops::Op;
use crate::ops::gru::{Activation, Direction, GRU};
use crate::ops::squeeze::Squeeze;
use crate::ops::unsqueeze::Unsqueeze;

struct Match {
    nodes: Vec<usize>,
    x: ValueId,
    h: ValueId,
    out: ValueId,
    hidden: usize,
    w: Tensor,
    r: Tensor,
    b: Option<Tensor>,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "gru_cell");
        let w = constant(g, format!("{name}/W"), m.w);
        let r = constant(g, format!("{name}/R"), m.r);
        let b = m.b.map(|b| constant(g, format!("{name}/B"), b));
        let unsq = || {
            Op::Unsqueeze(Unsqueeze {
                axes: Some(vec![0]),
            })
        };
        let x3 = push_typed(g, &format!("{name}/x"), unsq(), vec![Some(m.x)], 1)[0];
        let h3 = push_typed(g, &format!("{name}/h"), unsq(), vec![Some(m.h)], 1)[0];
        let op = Op::GRU(GRU {
            hidden_size: Some(m.hidden),
            direction: Direction::Forward,
            activations: vec![(Activation::Sigmoid, Activation::Tanh)],
            clip: None,
            linear_before_reset: true,
            batch_major: false,
        });
        // Both outputs are declared (as exporters do): the FLOP count reads Y_h's type.
        let outs = push_typed(
            g,
            &name,
            op,
            vec![Some(x3), Some(w), Some(r), b, None, Some(h3)],
            2,
        );
        let sq = Op::Squeeze(Squeeze {
            axes_attr: Some(vec![0]),
        });
        let y = push_typed(g, &format!("{name}/y"), sq, vec![Some(outs[1])], 1)[0];
        g.replace_uses(m.out, y);
    }))
}

fn is_add(op: &Op) -> bool {
    matches!(op, Op::Add(_))
}

fn is_mul(op: &Op) -> bool {
    matches!(op, Op::Mul(_))
}

fn is_sigmoid(op: &Op) -> bool {
    matches!(op, Op::Sigmoid(_))
}

/// A value written by a 3-way `Split` along axis 1 of a rank-2 tensor: (split node, slot).
fn split_slot(v: &View, val: ValueId) -> Option<(usize, usize)> {
    let n = v.def_if(val, |o| matches!(o, Op::Split(_)))?;
    let Op::Split(s) = v.op(n) else { return None };
    let node = v.node(n);
    let rank = v.ty(v.input(n, 0)?)?.rank();
    if node.outputs.len() != 3 || rank != 2 || !(s.axis == 1 || s.axis == -1) {
        return None;
    }
    let k = node.outputs.iter().position(|o| *o == Some(val))?;
    Some((n, k))
}

/// The weights of `Gemm(a, B, C)` as `[3H, K]` rows and the bias `[3H]` (`None` without C).
struct Proj {
    node: usize,
    a: ValueId,
    w: Vec<f32>,
    k: usize,
    bias: Option<Vec<f32>>,
}

fn proj(v: &View, split: usize, rows: usize) -> Option<Proj> {
    let y = v.input(split, 0)?;
    let n = v.def_if(y, |o| matches!(o, Op::Gemm(_)))?;
    let Op::Gemm(gm) = v.op(n) else { return None };
    if gm.trans_a {
        return None;
    }
    let a = v.input(n, 0)?;
    let bt = v.konst(v.input(n, 1)?)?;
    if bt.dtype() != DType::F32 || bt.rank() != 2 {
        return None;
    }
    let bv = bt.view::<f32>().ok()?;
    let (r0, c0) = (bt.shape()[0], bt.shape()[1]);
    // Rows of W: output features.
    let (out, k) = if gm.trans_b { (r0, c0) } else { (c0, r0) };
    if out != rows {
        return None;
    }
    let mut w = vec![0.0f32; out * k];
    for o in 0..out {
        for i in 0..k {
            let src = if gm.trans_b { o * c0 + i } else { i * c0 + o };
            w[o * k + i] = gm.alpha * *bv.get(src)?;
        }
    }
    let bias = match v.input(n, 2) {
        None => None,
        Some(c) => {
            let ct = v.konst(c)?;
            // Broadcast over the batch only: [3H] or [1, 3H].
            let row_like =
                ct.shape().last() == Some(&rows) && ct.numel() == rows && ct.dtype() == DType::F32;
            if !row_like {
                return None;
            }
            Some(ct.view::<f32>().ok()?.iter().map(|b| gm.beta * b).collect())
        }
    };
    Some(Proj {
        node: n,
        a,
        w,
        k,
        bias,
    })
}

/// The `Add` feeding sigmoid node `sig`, and its operands.
fn gate(v: &View, sig: usize) -> Option<(usize, ValueId, ValueId)> {
    let add = v.def_if(v.input(sig, 0)?, is_add)?;
    let (p, q) = v.operands(add)?;
    Some((add, p, q))
}

fn find(v: &View, at: usize) -> Option<Match> {
    // Anchor: n = Tanh(gi[c] + r ⊙ gh[c]).
    if !matches!(v.op(at), Op::Tanh(_)) {
        return None;
    }
    let n_val = v.output(at, 0)?;
    let pre = v.def_if(v.input(at, 0)?, is_add)?;
    let (p, q) = v.operands(pre)?;
    let (i_c, rm) = [(p, q), (q, p)]
        .into_iter()
        .find(|&(_, m)| v.def_if(m, is_mul).is_some())?;
    let rm_node = v.def_if(rm, is_mul)?;
    let (s, t) = v.operands(rm_node)?;
    let (h_c, r_val) = [(s, t), (t, s)]
        .into_iter()
        .find(|&(_, r)| v.def_if(r, is_sigmoid).is_some())?;
    let (split_i, c) = split_slot(v, i_c)?;
    let (split_h, c2) = split_slot(v, h_c)?;
    if c != c2 || split_i == split_h {
        return None;
    }
    // The reset gate: Sigmoid(gh[a] + gi[a]).
    let r_sig = v.def_if(r_val, is_sigmoid)?;
    let (r_add, r1, r2) = gate(v, r_sig)?;
    let a = slot_pair(v, r1, r2, split_i, split_h)?;
    // The update gate reads the remaining slot.
    if a == c {
        return None;
    }
    let b = 3 - a - c;
    let gi_b = v.output(split_i, b)?;
    let z_add = v.sole_reader_if(gi_b, is_add)?;
    let (z1, z2) = v.operands(z_add)?;
    if slot_pair(v, z1, z2, split_i, split_h)? != b {
        return None;
    }
    let z_sig = v.sole_reader_if(v.output(z_add, 0)?, is_sigmoid)?;
    let z_val = v.output(z_sig, 0)?;
    // Shapes: gi, gh [batch, 3H]; every slot [batch, H].
    let gt = v.ty(v.input(split_i, 0)?)?;
    let (batch, three_h) = (gt.shape[0], gt.shape[1]);
    if gt.dtype != DType::F32 || three_h % 3 != 0 || v.ty(v.input(split_h, 0)?) != Some(gt) {
        return None;
    }
    let hidden = three_h / 3;
    for sp in [split_i, split_h] {
        for k in 0..3 {
            let ok = v
                .ty(v.output(sp, k)?)
                .is_some_and(|t| t.shape == [batch, hidden]);
            if !ok {
                return None;
            }
        }
    }
    let pi = proj(v, split_i, three_h)?;
    let ph = proj(v, split_h, three_h)?;
    let (x, h) = (pi.a, ph.a);
    if ph.k != hidden || v.ty(h).is_none_or(|t| t.shape != [batch, hidden]) {
        return None;
    }
    if v.ty(x)
        .is_none_or(|t| t.shape != [batch, pi.k] || t.dtype != DType::F32)
    {
        return None;
    }
    let (mut tail, out) = blend(v, n_val, z_val, h)?;
    let mut nodes = vec![
        pi.node, ph.node, split_i, split_h, r_add, r_sig, z_add, z_sig, rm_node, pre, at,
    ];
    nodes.append(&mut tail);
    if !v.same_type(h, out) || !v.closed(&nodes, out) {
        return None;
    }
    // ONNX order z, r, h from slots b, a, c.
    let order = [b, a, c];
    let chunks = |w: &[f32], k: usize| -> Vec<f32> {
        order
            .iter()
            .flat_map(|&s| w[s * hidden * k..(s + 1) * hidden * k].iter().copied())
            .collect()
    };
    let w = Tensor::from_vec(vec![1, three_h, pi.k], chunks(&pi.w, pi.k)).ok()?;
    let r = Tensor::from_vec(vec![1, three_h, hidden], chunks(&ph.w, hidden)).ok()?;
    let b = match (&pi.bias, &ph.bias) {
        (None, None) => None,
        (bi, bh) => {
            let zeros = vec![0.0f32; three_h];
            let mut all = chunks(bi.as_deref().unwrap_or(&zeros), 1);
            all.extend(chunks(bh.as_deref().unwrap_or(&zeros), 1));
            Some(Tensor::from_vec(vec![1, 2 * three_h], all).ok()?)
        }
    };
    Some(Match {
        nodes,
        x,
        h,
        out,
        hidden,
        w,
        r,
        b,
    })
}

/// `p + q` (either order) with one from the input split and one from the hidden split at the
/// same slot: that slot.
fn slot_pair(v: &View, p: ValueId, q: ValueId, split_i: usize, split_h: usize) -> Option<usize> {
    let (sp, kp) = split_slot(v, p)?;
    let (sq, kq) = split_slot(v, q)?;
    let ok = kp == kq && ((sp, sq) == (split_h, split_i) || (sp, sq) == (split_i, split_h));
    ok.then_some(kp)
}

/// The final blend of candidate `n`, update gate `z` and state `h`: returns its nodes and the
/// new state.
fn blend(v: &View, n: ValueId, z: ValueId, h: ValueId) -> Option<(Vec<usize>, ValueId)> {
    let Some(zr) = v.sole_reader_if(z, is_mul) else {
        return one_minus_blend(v, n, z, h);
    };
    // (h - n) ⊙ z + n, or n - (n - h) ⊙ z
    let u = v.other(zr, z)?;
    let sub = v.def_if(u, |o| matches!(o, Op::Sub(_)))?;
    let w = v.output(zr, 0)?;
    let last = v.sole_reader(w)?;
    let ok = match v.op(last) {
        Op::Add(_) => v.operands(sub)? == (h, n) && v.other(last, w)? == n,
        Op::Sub(_) => v.operands(sub)? == (n, h) && v.operands(last)? == (n, w),
        _ => false,
    };
    let out = v.output(last, 0)?;
    ok.then_some((vec![sub, zr, last], out))
}

/// `(1 - z) ⊙ n + z ⊙ h` (every product and sum in either order).
fn one_minus_blend(v: &View, n: ValueId, z: ValueId, h: ValueId) -> Option<(Vec<usize>, ValueId)> {
    let readers = v.readers(z);
    if readers.len() != 2 || v.is_output(z) {
        return None;
    }
    let (mut one_minus, mut zh) = (None, None);
    for &r in readers {
        match v.op(r) {
            Op::Sub(_)
                if v.operands(r)
                    .is_some_and(|(a, b)| b == z && v.scalar_is(a, 1.0)) =>
            {
                one_minus = Some(r)
            }
            Op::Mul(_) if v.other(r, z) == Some(h) => zh = Some(r),
            _ => {}
        }
    }
    let (om, zh) = (one_minus?, zh?);
    let om_val = v.output(om, 0)?;
    let pn = v.sole_reader_if(om_val, is_mul)?;
    if v.other(pn, om_val)? != n {
        return None;
    }
    let (pv, qv) = (v.output(pn, 0)?, v.output(zh, 0)?);
    let last = v.sole_reader_if(pv, is_add)?;
    if v.other(last, pv)? != qv {
        return None;
    }
    Some((vec![om, pn, zh, last], v.output(last, 0)?))
}

#[cfg(test)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, count};
    use super::*;
    use crate::ops::gemm::Gemm;
    use crate::ops::split::Split;
    use crate::ops::{add::Add, mul::Mul, sigmoid::Sigmoid, sub::Sub, tanh::Tanh};

    fn gemm(trans_b: bool) -> Op {
        Op::Gemm(Gemm {
            alpha: 1.0,
            beta: 1.0,
            trans_a: false,
            trans_b,
            broadcast: true,
            c_required: false,
        })
    }

    fn split() -> Op {
        Op::Split(Split {
            axis: 1,
            split: None,
            num_outputs: None,
            n_outputs: 3,
        })
    }

    /// One GRUCell step in PyTorch's gate order (r, z, n); `steps` chained steps.
    fn cell(
        b: &mut G,
        x: ValueId,
        h: ValueId,
        w: (ValueId, ValueId, ValueId, ValueId),
        one_minus: bool,
    ) -> ValueId {
        let gi = b.node(gemm(true), &[x, w.0, w.1]);
        let gh = b.node(gemm(true), &[h, w.2, w.3]);
        let si = b.node_n(split(), &[gi], 3);
        let sh = b.node_n(split(), &[gh], 3);
        let ra = b.node(Op::Add(Add), &[sh[0], si[0]]);
        let r = b.node(Op::Sigmoid(Sigmoid), &[ra]);
        let za = b.node(Op::Add(Add), &[si[1], sh[1]]);
        let z = b.node(Op::Sigmoid(Sigmoid), &[za]);
        let rn = b.node(Op::Mul(Mul), &[sh[2], r]);
        let na = b.node(Op::Add(Add), &[si[2], rn]);
        let n = b.node(Op::Tanh(Tanh), &[na]);
        if one_minus {
            let one = b.scalar(1.0);
            let om = b.node(Op::Sub(Sub), &[one, z]);
            let p = b.node(Op::Mul(Mul), &[om, n]);
            let q = b.node(Op::Mul(Mul), &[z, h]);
            b.node(Op::Add(Add), &[p, q])
        } else {
            let u = b.node(Op::Sub(Sub), &[h, n]);
            let m = b.node(Op::Mul(Mul), &[u, z]);
            b.node(Op::Add(Add), &[m, n])
        }
    }

    fn graph(steps: usize, one_minus: bool, extra_reader: bool) -> Graph {
        let mut b = G::new(17);
        let x = b.input("x", &[3, 5]);
        let mut h = b.input("h", &[3, 4]);
        let w = (
            b.konst(&[12, 5], 1),
            b.konst(&[12], 2),
            b.konst(&[12, 4], 3),
            b.konst(&[12], 4),
        );
        let mut outs = Vec::new();
        for _ in 0..steps {
            h = cell(&mut b, x, h, w, one_minus);
        }
        outs.push(h);
        if extra_reader {
            // Read the update gate's pre-activation of the last step elsewhere.
            let za =
                b.0.nodes
                    .iter()
                    .rev()
                    .find(|n| matches!(n.op, Op::Sigmoid(_)))
                    .unwrap()
                    .inputs[0]
                    .unwrap();
            outs.push(b.node(Op::Tanh(Tanh), &[za]));
        }
        b.finish(&outs)
    }

    #[test]
    fn cells_fuse_into_gru() {
        for one_minus in [false, true] {
            let f = check_rewrite(&graph(3, one_minus, false), run, 3, 2.0);
            assert_eq!(count(&f, "GRU"), 3);
            assert_eq!(
                count(&f, "Gemm") + count(&f, "Sigmoid") + count(&f, "Tanh"),
                0
            );
        }
    }

    #[test]
    fn untransposed_weights_fuse() {
        let mut b = G::new(17);
        let x = b.input("x", &[2, 5]);
        let h = b.input("h", &[2, 4]);
        let w = (
            b.konst(&[5, 12], 1),
            b.konst(&[1, 12], 2),
            b.konst(&[4, 12], 3),
            b.konst(&[12], 4),
        );
        let gi = b.node(gemm(false), &[x, w.0, w.1]);
        let gh = b.node(gemm(false), &[h, w.2, w.3]);
        let si = b.node_n(split(), &[gi], 3);
        let sh = b.node_n(split(), &[gh], 3);
        // Slots permuted: z first, then r, then n.
        let za = b.node(Op::Add(Add), &[sh[0], si[0]]);
        let z = b.node(Op::Sigmoid(Sigmoid), &[za]);
        let ra = b.node(Op::Add(Add), &[si[1], sh[1]]);
        let r = b.node(Op::Sigmoid(Sigmoid), &[ra]);
        let rn = b.node(Op::Mul(Mul), &[r, sh[2]]);
        let na = b.node(Op::Add(Add), &[rn, si[2]]);
        let n = b.node(Op::Tanh(Tanh), &[na]);
        let u = b.node(Op::Sub(Sub), &[n, h]);
        let m = b.node(Op::Mul(Mul), &[z, u]);
        let y = b.node(Op::Sub(Sub), &[n, m]);
        let g = b.finish(&[y]);
        check_rewrite(&g, run, 1, 2.0);
    }

    #[test]
    fn does_not_fire_when_a_gate_is_read_elsewhere() {
        let f = check_rewrite(&graph(1, false, true), run, 0, 2.0);
        assert_eq!(count(&f, "GRU"), 0);
    }

    #[test]
    fn does_not_fire_on_a_wrong_blend() {
        // z ⊙ n + (h - n): not a GRU update.
        let mut b = G::new(17);
        let x = b.input("x", &[2, 5]);
        let h = b.input("h", &[2, 4]);
        let w = (
            b.konst(&[12, 5], 1),
            b.konst(&[12], 2),
            b.konst(&[12, 4], 3),
            b.konst(&[12], 4),
        );
        let gi = b.node(gemm(true), &[x, w.0, w.1]);
        let gh = b.node(gemm(true), &[h, w.2, w.3]);
        let si = b.node_n(split(), &[gi], 3);
        let sh = b.node_n(split(), &[gh], 3);
        let ra = b.node(Op::Add(Add), &[sh[0], si[0]]);
        let r = b.node(Op::Sigmoid(Sigmoid), &[ra]);
        let za = b.node(Op::Add(Add), &[si[1], sh[1]]);
        let z = b.node(Op::Sigmoid(Sigmoid), &[za]);
        let rn = b.node(Op::Mul(Mul), &[sh[2], r]);
        let na = b.node(Op::Add(Add), &[si[2], rn]);
        let n = b.node(Op::Tanh(Tanh), &[na]);
        let u = b.node(Op::Sub(Sub), &[h, n]);
        let m = b.node(Op::Mul(Mul), &[z, n]);
        let y = b.node(Op::Add(Add), &[m, u]);
        let g = b.finish(&[y]);
        check_rewrite(&g, run, 0, 2.0);
    }
}
