//! Lowerings not yet moved into their op files, and ops without a lowering (they are always
//! folded away, or fail codegen with a clear error).

use proc_macro2::TokenStream;
use quote::quote;

use super::lower::{
    Lower, LowerCx, NodeView, Rule, broadcast_strides, elementwise_rule, f32_lit, lit, lower_binary,
    lower_unary, usizes,
};
use crate::ir::{DType, Tensor, TensorType};
use crate::ops::common::norm_axis;
use crate::ops::{OpError, OpResult};

impl Lower for crate::ops::sub::Sub {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_binary(cx, quote!(Sub))
    }
}

impl Lower for crate::ops::mul::Mul {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_binary(cx, quote!(Mul))
    }
}

impl Lower for crate::ops::div::Div {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_binary(cx, quote!(Div))
    }
}

impl Lower for crate::ops::pow::Pow {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        if cx.view.in_ty(0)?.dtype != DType::F32 || cx.view.in_ty(1)?.dtype != DType::F32 {
            return Err(OpError::new("only f32 base and exponent are lowered"));
        }
        lower_binary(cx, quote!(Pow))
    }
}

impl Lower for crate::ops::max::Max {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        if cx.view.inputs.len() != 2 {
            return Err(OpError::new("only the two-operand form is lowered"));
        }
        lower_binary(cx, quote!(Max))
    }
}

impl Lower for crate::ops::min::Min {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        if cx.view.inputs.len() != 2 {
            return Err(OpError::new("only the two-operand form is lowered"));
        }
        lower_binary(cx, quote!(Min))
    }
}

impl Lower for crate::ops::sqrt::Sqrt {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Sqrt))
    }
}

impl Lower for crate::ops::erf::Erf {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Erf))
    }
}

impl Lower for crate::ops::tanh::Tanh {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Tanh))
    }
}

impl Lower for crate::ops::sigmoid::Sigmoid {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Sigmoid))
    }
}

impl Lower for crate::ops::cos::Cos {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Cos))
    }
}

impl Lower for crate::ops::sin::Sin {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Sin))
    }
}

impl Lower for crate::ops::exp::Exp {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Exp))
    }
}

impl Lower for crate::ops::neg::Neg {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_unary(cx, quote!(Neg))
    }
}

impl Lower for crate::ops::clip::Clip {}
impl Lower for crate::ops::constant::Constant {}
impl Lower for crate::ops::constant_of_shape::ConstantOfShape {}
impl Lower for crate::ops::cumsum::CumSum {}
impl Lower for crate::ops::gru::GRU {}
impl Lower for crate::ops::modulo::Mod {}
impl Lower for crate::ops::range::Range {}
impl Lower for crate::ops::reduce_mean::ReduceMean {}
impl Lower for crate::ops::reduce_sum::ReduceSum {}
impl Lower for crate::ops::shape::Shape {}
impl Lower for crate::ops::slice::Slice {}
impl Lower for crate::ops::split::Split {}
impl Lower for crate::ops::topk::TopK {}

impl Lower for crate::ops::gelu::Gelu {
    fn rule(&self, n: &NodeView) -> Rule {
        elementwise_rule(n)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        match self.approximate {
            crate::ops::gelu::Approximate::None => lower_unary(cx, quote!(Gelu)),
            crate::ops::gelu::Approximate::Tanh => lower_unary(cx, quote!(GeluTanh)),
        }
    }
}

impl Lower for crate::ops::not::Not {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::elementwise::not(#x, #o)))
    }
}

/// Ops that only reinterpret the shape: no code when the output can share the input's
/// storage, a copy otherwise.
fn lower_alias(cx: &mut LowerCx) -> OpResult<TokenStream> {
    let x = cx.input(0)?;
    let o = cx.output(0)?;
    Ok(quote!(rt::index::copy(#x, #o)))
}

impl Lower for crate::ops::identity::Identity {
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::Alias
    }
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_alias(cx)
    }
}

impl Lower for crate::ops::squeeze::Squeeze {
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::Alias
    }
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_alias(cx)
    }
}

impl Lower for crate::ops::unsqueeze::Unsqueeze {
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::Alias
    }
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_alias(cx)
    }
}

impl Lower for crate::ops::reshape::Reshape {
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::Alias
    }
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_alias(cx)
    }
}

impl Lower for crate::ops::cast::Cast {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::elementwise::cast(#x, #o)))
    }
}

fn lower_compare(cx: &mut LowerCx, op: TokenStream) -> OpResult<TokenStream> {
    let out = cx.view.out_ty(0)?.clone();
    let sa = usizes(&broadcast_strides(&cx.view.in_ty(0)?.shape, &out.shape));
    let sb = usizes(&broadcast_strides(&cx.view.in_ty(1)?.shape, &out.shape));
    let shape = usizes(&out.shape);
    let a = cx.input(0)?;
    let b = cx.input(1)?;
    let o = cx.output(0)?;
    Ok(quote!(rt::elementwise::compare(rt::elementwise::CmpOp::#op, #a, #sa, #b, #sb, #o, #shape)))
}

impl Lower for crate::ops::equal::Equal {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_compare(cx, quote!(Equal))
    }
}

impl Lower for crate::ops::less::Less {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        lower_compare(cx, quote!(Less))
    }
}

impl Lower for crate::ops::where_op::Where {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let out = cx.view.out_ty(0)?.clone();
        let st = |cx: &LowerCx, i: usize| -> OpResult<TokenStream> {
            Ok(usizes(&broadcast_strides(&cx.view.in_ty(i)?.shape, &out.shape)))
        };
        let (sc, sx, sy) = (st(cx, 0)?, st(cx, 1)?, st(cx, 2)?);
        let shape = usizes(&out.shape);
        let c = cx.input(0)?;
        let x = cx.input(1)?;
        let y = cx.input(2)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::elementwise::select(#c, #sc, #x, #sx, #y, #sy, #o, #shape)))
    }
}

impl Lower for crate::ops::expand::Expand {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let out = cx.view.out_ty(0)?.clone();
        let sx = usizes(&broadcast_strides(&cx.view.in_ty(0)?.shape, &out.shape));
        let shape = usizes(&out.shape);
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::index::broadcast(#x, #sx, #o, #shape)))
    }
}

/// `[outer, axis, inner]` view of `shape` around `axis`.
fn around(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    let outer = shape[..axis].iter().product();
    let len = shape.get(axis).copied().unwrap_or(1);
    let inner = shape.get(axis + 1..).map_or(1, |s| s.iter().product());
    (outer, len, inner)
}

impl Lower for crate::ops::argmax::ArgMax {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let ty = cx.view.in_ty(0)?.clone();
        if ty.dtype != DType::F32 {
            return Err(OpError::new("only f32 inputs are lowered"));
        }
        let axis = norm_axis(self.axis, ty.rank())?;
        let (o, a, i) = around(&ty.shape, axis);
        let (o, a, i) = (lit(o), lit(a), lit(i));
        let last = self.select_last_index;
        let x = cx.input(0)?;
        let out = cx.output(0)?;
        Ok(quote!(rt::reduce::argmax(#x, #out, #o, #a, #i, #last)))
    }
}

impl Lower for crate::ops::gather::Gather {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let ty = cx.view.in_ty(0)?.clone();
        let idx = cx.view.in_ty(1)?.clone();
        if idx.dtype != DType::I64 {
            return Err(OpError::new("only i64 indices are lowered"));
        }
        let axis = norm_axis(self.axis, ty.rank())?;
        let (o, a, i) = around(&ty.shape, axis);
        let (o, a, i) = (lit(o), lit(a), lit(i));
        let data = cx.input(0)?;
        let ind = cx.input(1)?;
        let out = cx.output(0)?;
        Ok(quote!(rt::index::gather(#data, #ind, #out, #o, #a, #i)))
    }
}

impl Lower for crate::ops::concat::Concat {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let out = cx.view.out_ty(0)?.clone();
        let axis = norm_axis(self.axis, out.rank())?;
        let outer: usize = out.shape[..axis].iter().product();
        let mut parts = Vec::new();
        let mut widths = Vec::new();
        for i in 0..cx.view.inputs.len() {
            let t = cx.view.in_ty(i)?.clone();
            let w: usize = t.shape[axis..].iter().product();
            if w == 0 {
                continue;
            }
            widths.push(w);
            parts.push(cx.input(i)?);
        }
        let widths = usizes(&widths);
        let outer = lit(outer);
        let o = cx.output(0)?;
        Ok(quote!(rt::index::concat(&[#(#parts),*], #widths, #outer, #o)))
    }
}

impl Lower for crate::ops::transpose::Transpose {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let ty = cx.view.in_ty(0)?.clone();
        let perm: Vec<usize> = match &self.perm {
            Some(p) => p
                .iter()
                .map(|&a| norm_axis(a, ty.rank()))
                .collect::<OpResult<_>>()?,
            None => (0..ty.rank()).rev().collect(),
        };
        let shape = usizes(&ty.shape);
        let perm = usizes(&perm);
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::index::transpose(#x, #shape, #perm, #o)))
    }
}

impl Lower for crate::ops::softmax::Softmax {
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::InPlace(0)
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let ty = cx.view.in_ty(0)?.clone();
        if ty.dtype != DType::F32 {
            return Err(OpError::new("only f32 inputs are lowered"));
        }
        let axis = norm_axis(self.axis, ty.rank())?;
        let (o, a, i) = if self.flatten {
            let outer: usize = ty.shape[..axis].iter().product();
            (outer, ty.numel() / outer.max(1), 1)
        } else {
            around(&ty.shape, axis)
        };
        let (o, a, i) = (lit(o), lit(a), lit(i));
        if cx.inplace() == Some(0) {
            let out = cx.output(0)?;
            Ok(quote!(rt::norm::softmax_inplace(#out, #o, #a, #i)))
        } else {
            let x = cx.input(0)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::norm::softmax(#x, #out, #o, #a, #i)))
        }
    }
}

/// A constant broadcast to `shape` (e.g. a LayerNorm scale of shape [1] over [64]).
fn expanded(t: &Tensor, shape: &[usize]) -> OpResult<Tensor> {
    if t.shape() == shape {
        return Ok(t.clone());
    }
    let idx = crate::ops::common::broadcast_index(t.shape(), shape);
    let v = t.view::<f32>()?;
    let data: Vec<f32> = idx.iter().map(|&i| v.get(i).copied().unwrap_or(0.0)).collect();
    Ok(Tensor::from_vec(shape.to_vec(), data)?)
}

impl Lower for crate::ops::layer_normalization::LayerNormalization {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let ty = cx.view.in_ty(0)?.clone();
        if ty.dtype != DType::F32 {
            return Err(OpError::new("only f32 inputs are lowered"));
        }
        if cx.view.has_output(1) || cx.view.has_output(2) {
            return Err(OpError::new("the Mean and InvStdDev outputs are not lowered"));
        }
        let axis = norm_axis(self.axis, ty.rank())?;
        let rows: usize = ty.shape[..axis].iter().product();
        let cols: usize = ty.shape[axis..].iter().product();
        let trailing = ty.shape[axis..].to_vec();
        let operand = |cx: &mut LowerCx, i: usize| -> OpResult<TokenStream> {
            if !cx.view.has_input(i) {
                return Ok(quote!(None));
            }
            match cx.view.const_input(i) {
                Some(t) => {
                    let t = expanded(t, &trailing)?;
                    let w = cx.weight(&t);
                    Ok(quote!(Some(#w)))
                }
                None if cx.view.in_ty(i)?.numel() == cols => {
                    let x = cx.input(i)?;
                    Ok(quote!(Some(#x)))
                }
                None => Err(OpError::new(format!(
                    "input {i} must be a constant or have the normalised shape"
                ))),
            }
        };
        let scale = operand(cx, 1)?;
        let bias = operand(cx, 2)?;
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        let (rows, cols) = (lit(rows), lit(cols));
        let eps = f32_lit(self.epsilon);
        Ok(quote!(rt::norm::layer_norm(#x, #scale, #bias, #o, #rows, #cols, #eps)))
    }
}

/// The numpy matmul batch layout: operand batch strides over the broadcast batch shape.
fn batch_strides(shape: &[usize], batch: &[usize]) -> Vec<usize> {
    let r = shape.len();
    let own = if r >= 2 { &shape[..r - 2] } else { &[][..] };
    let mat: usize = if r >= 2 { shape[r - 2] * shape[r - 1] } else { shape.iter().product() };
    let s: Vec<usize> = crate::ir::strides(own).iter().map(|x| x * mat).collect();
    let off = batch.len().saturating_sub(own.len());
    (0..batch.len())
        .map(|a| if a < off || own[a - off] == 1 { 0 } else { s[a - off] })
        .collect()
}

impl Lower for crate::ops::matmul::MatMul {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let a = cx.view.in_ty(0)?.clone();
        let b = cx.view.in_ty(1)?.clone();
        let out = cx.view.out_ty(0)?.clone();
        if a.dtype != DType::F32 || a.rank() < 2 || b.rank() < 2 {
            return Err(OpError::new("only f32 operands of rank >= 2 are lowered"));
        }
        let (m, k) = (a.shape[a.rank() - 2], a.shape[a.rank() - 1]);
        let n = b.shape[b.rank() - 1];
        if b.rank() == 2 {
            // A constant or shared right operand: one GEMM over all rows of A.
            let rows = lit(a.numel() / k.max(1));
            let (k, n) = (lit(k), lit(n));
            let x = cx.input(0)?;
            let w = cx.input(1)?;
            let o = cx.output(0)?;
            return Ok(quote!(rt::linalg::gemm(#x, #w, None, #o, #rows, #k, #n)));
        }
        let batch = out.shape[..out.rank() - 2].to_vec();
        let sa = usizes(&batch_strides(&a.shape, &batch));
        let sb = usizes(&batch_strides(&b.shape, &batch));
        let bs = usizes(&batch);
        let (m, k, n) = (lit(m), lit(k), lit(n));
        let x = cx.input(0)?;
        let y = cx.input(1)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::linalg::matmul(#x, #sa, #y, #sb, #o, #bs, #m, #k, #n)))
    }
}

/// `t` (2-D) transposed.
fn transposed(t: &Tensor) -> OpResult<Tensor> {
    let (r, c) = (t.shape()[0], t.shape()[1]);
    let v = t.view::<f32>()?;
    let mut out = vec![0.0f32; r * c];
    for i in 0..r {
        for j in 0..c {
            out[j * r + i] = v[i * c + j];
        }
    }
    Ok(Tensor::from_vec(vec![c, r], out)?)
}

fn scaled(t: &Tensor, s: f32) -> OpResult<Tensor> {
    let v: Vec<f32> = t.view::<f32>()?.iter().map(|x| x * s).collect();
    Ok(Tensor::from_vec(t.shape().to_vec(), v)?)
}

impl Lower for crate::ops::gemm::Gemm {
    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        let a = cx.view.in_ty(0)?.clone();
        let out: TensorType = cx.view.out_ty(0)?.clone();
        if a.dtype != DType::F32 {
            return Err(OpError::new("only f32 operands are lowered"));
        }
        if self.trans_a {
            return Err(OpError::new("transA=1 with a run-time A is not lowered"));
        }
        let (m, n) = (out.shape[0], out.shape[1]);
        let k = a.shape[1];
        let (ml, kl, nl) = (lit(m), lit(k), lit(n));
        // beta·C: folded into the GEMM's bias when it is a constant row, else added after.
        let c_const = cx.view.const_input(2).cloned();
        let c_row = match &c_const {
            Some(c) if c.numel() == n || c.numel() == 1 => {
                let row = expanded(&c.clone().reshaped(vec![c.numel()])?, &[n])?;
                Some(if self.beta != 1.0 { scaled(&row, self.beta)? } else { row })
            }
            _ => None,
        };
        let x = cx.input(0)?;
        let product = match cx.view.const_input(1) {
            Some(b) => {
                // The weight is packed [k][n] with alpha folded in.
                let mut bp = if self.trans_b { transposed(b)? } else { b.clone() };
                if self.alpha != 1.0 {
                    bp = scaled(&bp, self.alpha)?;
                }
                let w = cx.weight(&bp);
                let bias = match &c_row {
                    Some(t) => {
                        let b = cx.weight(t);
                        quote!(Some(#b))
                    }
                    None => quote!(None),
                };
                let o = cx.output(0)?;
                quote!(rt::linalg::gemm(#x, #w, #bias, #o, #ml, #kl, #nl))
            }
            None => {
                if self.alpha != 1.0 {
                    return Err(OpError::new("alpha != 1 with a run-time B is not lowered"));
                }
                let y = cx.input(1)?;
                let o = cx.output(0)?;
                let mm = if self.trans_b {
                    quote!(rt::linalg::matmul_bt(#x, &[], #y, &[], #o, &[], #ml, #kl, #nl))
                } else {
                    quote!(rt::linalg::matmul(#x, &[], #y, &[], #o, &[], #ml, #kl, #nl))
                };
                if let Some(row) = &c_row {
                    let w = cx.weight(row);
                    let sh = usizes(&[m, n]);
                    return Ok(quote!({
                        #mm;
                        rt::elementwise::binary_inplace(rt::elementwise::BinOp::Add, #o, #w, &[0, 1], #sh, true)
                    }));
                }
                mm
            }
        };
        if !cx.view.has_input(2) || (c_row.is_some() && cx.view.const_input(1).is_some()) {
            return Ok(product);
        }
        // A full [m,n] (or run-time) C, added after the product.
        let c_ty = cx.view.in_ty(2)?.clone();
        let c = match c_const {
            Some(c) => {
                let t = if self.beta != 1.0 { scaled(&c, self.beta)? } else { c };
                cx.weight(&t)
            }
            None if self.beta == 1.0 => cx.input(2)?,
            None => return Err(OpError::new("beta != 1 with a run-time C is not lowered")),
        };
        let o = cx.output(0)?;
        let sc = usizes(&broadcast_strides(&c_ty.shape, &[m, n]));
        let sh = usizes(&[m, n]);
        Ok(quote!({
            #product;
            rt::elementwise::binary_inplace(rt::elementwise::BinOp::Add, #o, #c, #sc, #sh, true)
        }))
    }
}

/// Layout of a Q/K/V/output operand: 4-D `[B, heads, len, dim]` or 3-D `[B, len, heads·dim]`.
fn attn_layout(t: &TensorType, heads: usize) -> OpResult<(TokenStream, usize, usize, usize)> {
    match t.shape.as_slice() {
        [b, h, l, d] => {
            let (hl, ll, dl) = (lit(*h), lit(*l), lit(*d));
            Ok((quote!(rt::attention::Layout::bhld(#hl, #ll, #dl)), *b, *l, *d))
        }
        [b, l, hd] if heads > 0 && hd % heads == 0 => {
            let d = hd / heads;
            let (hl, ll, dl) = (lit(heads), lit(*l), lit(d));
            Ok((quote!(rt::attention::Layout::blhd(#hl, #ll, #dl)), *b, *l, d))
        }
        _ => Err(OpError::new(format!("unsupported operand shape {t}"))),
    }
}

impl Lower for crate::ops::attention::Attention {
    fn scratch(&self, n: &NodeView) -> Vec<(DType, usize)> {
        let kv_len = n
            .inputs
            .get(1)
            .copied()
            .flatten()
            .map_or(0, |f| f.ty.shape[f.ty.rank().saturating_sub(2)]);
        let kv_len = match n.inputs.get(1).copied().flatten().map(|f| f.ty.rank()) {
            Some(3) => n.inputs[1].map_or(0, |f| f.ty.shape[1]),
            _ => kv_len,
        };
        vec![(DType::F32, kv_len)]
    }

    fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
        for i in 4..cx.view.inputs.len() {
            if cx.view.has_input(i) {
                return Err(OpError::new("past key/value and nonpad_kv_seqlen are not lowered"));
            }
        }
        for j in 1..cx.view.outputs.len() {
            if cx.view.has_output(j) {
                return Err(OpError::new("only output 0 is lowered"));
            }
        }
        if self.left_window_size >= 0 || self.right_window_size >= 0 {
            return Err(OpError::new("sliding windows are not lowered"));
        }
        if matches!(self.softmax_precision, Some(d) if d != DType::F32) {
            return Err(OpError::new("only an f32 softmax is lowered"));
        }
        let q = cx.view.in_ty(0)?.clone();
        let k = cx.view.in_ty(1)?.clone();
        let v = cx.view.in_ty(2)?.clone();
        let out = cx.view.out_ty(0)?.clone();
        if q.dtype != DType::F32 {
            return Err(OpError::new("only f32 operands are lowered"));
        }
        let (qh, kvh) = if q.rank() == 4 {
            (q.shape[1], k.shape[1])
        } else {
            (self.q_num_heads.unwrap_or(0), self.kv_num_heads.unwrap_or(0))
        };
        let (ql, batch, q_len, head_dim) = attn_layout(&q, qh)?;
        let (kl, _, kv_len, _) = attn_layout(&k, kvh)?;
        let (vl, _, _, v_dim) = attn_layout(&v, kvh)?;
        let (ol, _, _, _) = attn_layout(&out, qh)?;
        let mask = if cx.view.has_input(3) {
            let m = cx.view.in_ty(3)?.clone();
            if m.shape.last() != Some(&kv_len) {
                return Err(OpError::new("a mask shorter than the key length is not lowered"));
            }
            let st = broadcast_strides(&m.shape, &[batch, qh, q_len, kv_len]);
            let st: Vec<TokenStream> = st.iter().map(|&x| lit(x)).collect();
            let x = cx.input(3)?;
            match m.dtype {
                DType::Bool => quote!(rt::attention::Mask::Keep(#x, [#(#st),*])),
                DType::F32 => quote!(rt::attention::Mask::Additive(#x, [#(#st),*])),
                d => return Err(OpError::new(format!("a {d} mask is not lowered"))),
            }
        } else {
            quote!(rt::attention::Mask::None)
        };
        let scale = f32_lit(self.scale.unwrap_or(1.0 / (head_dim as f32).sqrt()));
        let softcap = f32_lit(self.softcap);
        let causal = if self.is_causal { quote!(Some(0)) } else { quote!(None) };
        let dims = {
            let (b, qh, kvh, lq, lk, d, dv) = (
                lit(batch),
                lit(qh),
                lit(kvh),
                lit(q_len),
                lit(kv_len),
                lit(head_dim),
                lit(v_dim),
            );
            quote!(rt::attention::AttnDims {
                batch: #b, q_heads: #qh, kv_heads: #kvh, q_len: #lq, kv_len: #lk,
                head_dim: #d, v_head_dim: #dv,
            })
        };
        let qi = cx.input(0)?;
        let ki = cx.input(1)?;
        let vi = cx.input(2)?;
        let o = cx.output(0)?;
        let s = cx.scratch(0)?;
        Ok(quote!(rt::attention::attention(
            #qi, #ql, #ki, #kl, #vi, #vl, #o, #ol, #mask, #s, #dims, #scale, #causal, #softcap
        )))
    }
}
