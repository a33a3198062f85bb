//! `attention`: scaled dot-product attention as the exporters write it → one ONNX `Attention`.
//!
//! ```text
//! s = MatMul(q · c_q, kᵀ · c_k) · c_s       each scale optional: Mul or Div by constant scalars
//! o = MatMul(Softmax(s, axis = -1), v)      q, v: [B, H, L, d]; kᵀ: [B, H, d, L]
//! ```
//!
//! (dynamo at opset 20 writes `c_q = c_k = √(1/√d)`; the legacy exporter computes the same
//! constants through `Shape → … → Sqrt → Div`, which folding has turned into constants.) The
//! result has `scale` = the product of the constants, no mask, `is_causal` 0.
//!
//! Head-split layouts are absorbed when that is clean: the `Reshape` / `Transpose` runs before
//! q, kᵀ and v and after o are traced by index propagation ([`super::pattern::layout_source`]);
//! when q, k and v are each a plain reshape of a `[B, L, H·d]` tensor and o is followed by ops
//! that only turn it into a reshape of `[B, L, H·dv]`, the op uses the 3-D form
//! (`q_num_heads` = `kv_num_heads` = H) and those transposes disappear. Otherwise it uses the
//! 4-D form on q and v as they are, and k is recovered from kᵀ (a view of an earlier value
//! when there is one, else a `Transpose`).

use super::pattern::{
    Site, View, fused_name, layout_sink, layout_source, permuted_index, push_typed, reshape_to,
    rewrite_all,
};
use crate::error::Result;
use crate::ir::{DType, Graph, ValueId};
use crate::ops::Op;
use crate::ops::attention::Attention;
use crate::ops::transpose::Transpose;

enum Form {
    /// Sources viewed as `[B, L, H·d]`, the sink to replace and its shape.
    ThreeD {
        q: ValueId,
        k: ValueId,
        v: ValueId,
        sink: ValueId,
        sink_shape: Vec<usize>,
    },
    /// q and v as they are, k as `k`.
    FourD {
        q: ValueId,
        k: K4,
        v: ValueId,
        out: ValueId,
    },
}

/// Where the 4-D form gets k (`[B, H, L, d]`) from.
enum K4 {
    /// A value that is k laid out as `[B, H, L, d]` (a reshape away).
    View(ValueId),
    /// A value that is k laid out as `[B, L, H·d]`: reshape, then one transpose.
    Rows(ValueId),
    /// Only kᵀ: transposed back.
    Transposed(ValueId),
}

struct Match {
    nodes: Vec<usize>,
    scale: f32,
    /// B, H, Lq, Lk, d, dv.
    dims: [usize; 6],
    form: Form,
}

impl Site for Match {
    fn nodes(&self) -> &[usize] {
        &self.nodes
    }
}

fn attention(scale: f32, heads: Option<usize>) -> Op {
    Op::Attention(Attention {
        is_causal: false,
        scale: Some(scale),
        q_num_heads: heads,
        kv_num_heads: heads,
        softmax_precision: None,
        softcap: 0.0,
        qk_matmul_output_mode: 0,
        left_window_size: -1,
        right_window_size: -1,
        strict_heads: false,
        packed_qkv: None,
    })
}

pub fn run(g: &mut Graph) -> Result<usize> {
    Ok(rewrite_all(g, find, |g, m| {
        let name = fused_name(g, &m.nodes, "attention");
        let [b, h, lq, lk, d, dv] = m.dims;
        match m.form {
            Form::ThreeD {
                q,
                k,
                v,
                sink,
                sink_shape,
            } => {
                let q = reshape_to(g, &format!("{name}/q"), q, &[b, lq, h * d]);
                let k = reshape_to(g, &format!("{name}/k"), k, &[b, lk, h * d]);
                let v = reshape_to(g, &format!("{name}/v"), v, &[b, lk, h * dv]);
                let op = attention(m.scale, Some(h));
                let o = push_typed(g, &name, op, vec![Some(q), Some(k), Some(v)], 1)[0];
                let y = reshape_to(g, &format!("{name}/out"), o, &sink_shape);
                g.replace_uses(sink, y);
            }
            Form::FourD { q, k, v, out } => {
                let transpose = |g: &mut Graph, x: ValueId, perm: Vec<i64>| {
                    let op = Op::Transpose(Transpose { perm: Some(perm) });
                    push_typed(g, &format!("{name}/k"), op, vec![Some(x)], 1)[0]
                };
                let k = match k {
                    K4::View(s) => reshape_to(g, &format!("{name}/k"), s, &[b, h, lk, d]),
                    K4::Rows(s) => {
                        let s = reshape_to(g, &format!("{name}/k_rows"), s, &[b, lk, h, d]);
                        transpose(g, s, vec![0, 2, 1, 3])
                    }
                    K4::Transposed(kt) => transpose(g, kt, vec![0, 1, 3, 2]),
                };
                let op = attention(m.scale, None);
                let o = push_typed(g, &name, op, vec![Some(q), Some(k), Some(v)], 1)[0];
                g.replace_uses(out, o);
            }
        }
    }))
}

/// Strips `Mul` / `Div` by constant scalars off `val` (each read only by the next node):
/// returns the unscaled value and multiplies the factors into `scale`.
fn peel(v: &View, mut val: ValueId, nodes: &mut Vec<usize>, scale: &mut f64) -> ValueId {
    while let (Some(n), Some(_)) = (v.def(val), v.sole_reader(val)) {
        let Some((x, k)) = v.scaled(n) else { break };
        *scale *= k;
        nodes.push(n);
        val = x;
    }
    val
}

fn rank4(v: &View, val: ValueId) -> Option<[usize; 4]> {
    let t = v.ty(val)?;
    if t.dtype != DType::F32 {
        return None;
    }
    t.shape.as_slice().try_into().ok()
}

fn find(v: &View, at: usize) -> Option<Match> {
    let Op::Softmax(sm) = v.op(at) else {
        return None;
    };
    let s_out = v.output(at, 0)?;
    let rank = v.ty(s_out)?.rank() as i64;
    let axis = if sm.axis < 0 { sm.axis + rank } else { sm.axis };
    if rank != 4 || axis != 3 {
        return None;
    }
    let mut nodes = Vec::new();
    let mut scale = 1.0f64;
    let scores = peel(v, v.input(at, 0)?, &mut nodes, &mut scale);
    let mm1 = v.def_if(scores, |o| matches!(o, Op::MatMul(_)))?;
    v.sole_reader(scores)?;
    let (qs, kts) = v.operands(mm1)?;
    if qs == kts {
        return None;
    }
    let q = peel(v, qs, &mut nodes, &mut scale);
    let kt = peel(v, kts, &mut nodes, &mut scale);
    let mm2 = v.sole_reader_if(s_out, |o| matches!(o, Op::MatMul(_)))?;
    if v.input(mm2, 0)? != s_out {
        return None;
    }
    let vv = v.input(mm2, 1)?;
    let o4 = v.output(mm2, 0)?;
    nodes.extend([mm1, at, mm2]);
    let [b, h, lq, d] = rank4(v, q)?;
    let [b2, h2, d2, lk] = rank4(v, kt)?;
    let [b3, h3, lk3, dv] = rank4(v, vv)?;
    if (b2, h2, d2) != (b, h, d) || (b3, h3, lk3) != (b, h, lk) {
        return None;
    }
    if rank4(v, o4)? != [b, h, lq, dv] || !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let dims = [b, h, lq, lk, d, dv];
    let k_rows =
        permuted_index(&[b, lk, h, d], &[0, 2, 3, 1]).and_then(|want| layout_source(v, kt, &want));
    let three_d = (|| {
        let qs = layout_source(v, q, &permuted_index(&[b, lq, h, d], &[0, 2, 1, 3])?)?;
        let ks = k_rows?;
        let vs = layout_source(v, vv, &permuted_index(&[b, lk, h, dv], &[0, 2, 1, 3])?)?;
        let (sink, tail) = layout_sink(v, o4, &permuted_index(&[b, h, lq, dv], &[0, 2, 1, 3])?)?;
        let sink_shape = v.ty(sink)?.shape.clone();
        Some((qs, ks, vs, sink, sink_shape, tail))
    })();
    let form = match three_d {
        Some((qs, ks, vs, sink, sink_shape, tail)) => {
            nodes.extend(tail);
            if !v.closed(&nodes, sink) {
                return None;
            }
            Form::ThreeD {
                q: qs,
                k: ks,
                v: vs,
                sink,
                sink_shape,
            }
        }
        None => {
            if !v.closed(&nodes, o4) {
                return None;
            }
            let k_view = permuted_index(&[b, h, lk, d], &[0, 1, 3, 2])
                .and_then(|want| layout_source(v, kt, &want));
            let k = match (k_view, k_rows) {
                (Some(s), _) => K4::View(s),
                (None, Some(s)) => K4::Rows(s),
                (None, None) => K4::Transposed(kt),
            };
            Form::FourD {
                q,
                k,
                v: vv,
                out: o4,
            }
        }
    };
    let scale = scale as f32;
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    Some(Match {
        nodes,
        scale,
        dims,
        form,
    })
}

#[cfg(test)]
mod tests {
    use super::super::pattern::testing::{G, check_rewrite, count};
    use super::*;
    use crate::ops::reshape::Reshape;
    use crate::ops::softmax::Softmax;
    use crate::ops::{matmul::MatMul, mul::Mul, tanh::Tanh};

    fn transpose(p: &[i64]) -> Op {
        Op::Transpose(Transpose {
            perm: Some(p.to_vec()),
        })
    }

    fn reshape() -> Op {
        Op::Reshape(Reshape { allowzero: false })
    }

    /// Batch-first multi-head attention on `[B, L, E]` inputs, heads split by
    /// Reshape + Transpose, merged back after; `c` scales q and kᵀ.
    fn graph(c: f32, extra_reader: bool, merge: bool) -> Graph {
        let (bsz, l, hh, d) = (2usize, 5usize, 2usize, 4usize);
        let mut g = G::new(17);
        let x = g.input("x", &[bsz, l, hh * d]);
        let y = g.input("y", &[bsz, l, hh * d]);
        let split = g.ints(&[bsz as i64, l as i64, hh as i64, d as i64]);
        let q = g.node(reshape(), &[x, split]);
        let q = g.node(transpose(&[0, 2, 1, 3]), &[q]);
        let k = g.node(reshape(), &[y, split]);
        let kt = g.node(transpose(&[0, 2, 3, 1]), &[k]);
        let v = g.node(reshape(), &[x, split]);
        let v = g.node(transpose(&[0, 2, 1, 3]), &[v]);
        let cq = g.scalar(c);
        let qs = g.node(Op::Mul(Mul), &[q, cq]);
        let ck = g.scalar(c);
        let ks = g.node(Op::Mul(Mul), &[ck, kt]);
        let s = g.node(Op::MatMul(MatMul), &[qs, ks]);
        let p = g.node(
            Op::Softmax(Softmax {
                axis: -1,
                flatten: false,
            }),
            &[s],
        );
        let o = g.node(Op::MatMul(MatMul), &[p, v]);
        let mut outs = vec![o];
        if merge {
            let t = g.node(transpose(&[0, 2, 1, 3]), &[o]);
            let merged = g.ints(&[bsz as i64, l as i64, (hh * d) as i64]);
            outs = vec![g.node(reshape(), &[t, merged])];
        }
        if extra_reader {
            outs.push(g.node(Op::Tanh(Tanh), &[s]));
        }
        g.finish(&outs)
    }

    #[test]
    fn head_split_attention_fuses_in_the_3d_form() {
        let g = graph(0.5, false, true);
        let f = check_rewrite(&g, run, 1, 2.0);
        assert_eq!(count(&f, "Attention"), 1);
        assert_eq!(
            count(&f, "Transpose") + count(&f, "MatMul") + count(&f, "Softmax"),
            0
        );
        let a = f.nodes.iter().find(|n| n.op_type() == "Attention").unwrap();
        let Op::Attention(at) = &a.op else {
            unreachable!()
        };
        assert_eq!((at.scale, at.q_num_heads), (Some(0.25), Some(2)));
    }

    #[test]
    fn without_a_merge_it_fuses_in_the_4d_form() {
        let g = graph(0.5, false, false);
        let f = check_rewrite(&g, run, 1, 2.0);
        let a = f.nodes.iter().find(|n| n.op_type() == "Attention").unwrap();
        let Op::Attention(at) = &a.op else {
            unreachable!()
        };
        assert_eq!(at.q_num_heads, None);
        // k is transposed once from the projection; kᵀ's transpose is gone.
        assert_eq!(count(&f, "Transpose"), 3);
    }

    #[test]
    fn scaled_scores_on_4d_inputs_fuse_without_transposes() {
        // softmax(q @ kᵀ / 2) @ v with q, k, v given as [B, H, L, d].
        let mut g = G::new(17);
        let q = g.input("q", &[1, 2, 3, 4]);
        let k = g.input("k", &[1, 2, 5, 4]);
        let v = g.input("v", &[1, 2, 5, 6]);
        let kt = g.node(transpose(&[0, 1, 3, 2]), &[k]);
        let s = g.node(Op::MatMul(MatMul), &[q, kt]);
        let two = g.scalar(2.0);
        let s = g.node(Op::Div(crate::ops::div::Div), &[s, two]);
        let p = g.node(
            Op::Softmax(Softmax {
                axis: 3,
                flatten: false,
            }),
            &[s],
        );
        let o = g.node(Op::MatMul(MatMul), &[p, v]);
        let g = g.finish(&[o]);
        let f = check_rewrite(&g, run, 1, 2.0);
        assert_eq!(f.nodes.len(), 1);
        let Op::Attention(at) = &f.nodes[0].op else {
            panic!("{:?}", f.nodes[0].op)
        };
        assert_eq!((at.scale, at.q_num_heads), (Some(0.5), None));
    }

    #[test]
    fn does_not_fire_when_scores_are_read_elsewhere_or_the_scale_is_wrong() {
        check_rewrite(&graph(0.5, true, true), run, 0, 2.0);
        check_rewrite(&graph(-0.5, false, true), run, 1, 2.0);
        // A negative product is fine (0.25), a negative scale is not: -0.5 · 0.5.
        let mut g = graph(0.5, false, true);
        let c = g
            .values
            .iter()
            .position(|v| {
                v.konst
                    .as_ref()
                    .is_some_and(|t| t.numel() == 1 && t.dtype() == DType::F32)
            })
            .unwrap();
        g.values[c].konst = Some(std::sync::Arc::new(
            crate::ir::Tensor::from_vec(vec![], vec![-0.5f32]).unwrap(),
        ));
        check_rewrite(&g, run, 0, 2.0);
    }
}
