//! Lowering: each op turns its node into one call into `blind-runtime`. An op's lowering lives
//! in its own file under `ops/` (`impl Lower for ...`), next to its shape rule and reference.
//!
//! A lowering asks [`LowerCx`] for its operands (`input`, `output`, `scratch`, `weight`) and
//! returns the kernel call; the context binds every operand to a local slice in a prelude
//! (splitting the arena pools into disjoint views), so the call itself reads like
//! `rt::linalg::gemm(i0, w0, Some(w1), o0, 37, 64, 192);`.

use proc_macro2::{Ident, Span, TokenStream};
use quote::{format_ident, quote};

use super::plan::{Plan, Region, Storage};
use super::weights::WeightBlob;
use crate::ir::{DType, Graph, Node, Tensor, TensorType};
use crate::ops::{Fact, OpError, OpResult};

/// How a node's outputs are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// A kernel writes fresh output storage.
    Kernel,
    /// Output 0 is input 0 under another shape: no code when the planner can share storage
    /// (else the lowering's copy runs).
    Alias,
    /// Output 0 may overwrite input `i` when that input dies here (elementwise ops).
    InPlace(usize),
}

/// Types and constants of one node, for rules and scratch sizes.
pub struct NodeView<'a> {
    pub inputs: Vec<Option<Fact<'a>>>,
    pub outputs: Vec<Option<&'a TensorType>>,
}

impl<'a> NodeView<'a> {
    pub fn new(g: &'a Graph, n: &'a Node) -> NodeView<'a> {
        NodeView {
            inputs: n
                .inputs
                .iter()
                .map(|i| {
                    i.and_then(|i| {
                        let v = &g.values[i];
                        v.ty.as_ref().map(|ty| Fact {
                            ty,
                            value: v.konst.as_deref(),
                        })
                    })
                })
                .collect(),
            outputs: n
                .outputs
                .iter()
                .map(|o| o.and_then(|o| g.values[o].ty.as_ref()))
                .collect(),
        }
    }

    /// Type of input `i`.
    pub fn in_ty(&self, i: usize) -> OpResult<&'a TensorType> {
        self.inputs
            .get(i)
            .copied()
            .flatten()
            .map(|f| f.ty)
            .ok_or_else(|| OpError::new(format!("missing input {i}")))
    }

    /// Type of output `j`.
    pub fn out_ty(&self, j: usize) -> OpResult<&'a TensorType> {
        self.outputs
            .get(j)
            .copied()
            .flatten()
            .ok_or_else(|| OpError::new(format!("missing output {j}")))
    }

    /// The value of input `i` when it is a compile-time constant.
    pub fn const_input(&self, i: usize) -> Option<&'a Tensor> {
        self.inputs.get(i).copied().flatten().and_then(|f| f.value)
    }

    pub fn has_input(&self, i: usize) -> bool {
        self.inputs.get(i).copied().flatten().is_some()
    }

    pub fn has_output(&self, j: usize) -> bool {
        self.outputs.get(j).copied().flatten().is_some()
    }
}

/// The lowering facet of an op.
pub trait Lower {
    /// How the outputs are stored (default: a kernel writes fresh storage).
    fn rule(&self, _n: &NodeView) -> Rule {
        Rule::Kernel
    }

    /// Scratch buffers the kernel needs, as (dtype, elements).
    fn scratch(&self, _n: &NodeView) -> Vec<(DType, usize)> {
        Vec::new()
    }

    /// The kernel call.
    fn lower(&self, _cx: &mut LowerCx) -> OpResult<TokenStream> {
        Err(OpError::new(
            "this op has no lowering to generated code yet",
        ))
    }
}

/// Where one bound operand comes from.
#[derive(Clone, Debug)]
enum Src {
    Arena(Region),
    Input(usize),
    Output(usize),
    Weight(Region),
}

struct Binding {
    ident: Ident,
    src: Src,
    mutable: bool,
}

/// Pool names in the arena and weight structs, per dtype.
pub fn pool_field(d: DType) -> Ident {
    format_ident!("{}", d.to_string())
}

/// The local variable the arena pool of `d` is bound to in `run`.
pub fn pool_var(d: DType) -> Ident {
    format_ident!("a_{}", d.to_string())
}

/// The Rust element type of `d`.
pub fn rust_type(d: DType) -> TokenStream {
    match d {
        DType::F32 => quote!(f32),
        DType::F64 => quote!(f64),
        DType::I8 => quote!(i8),
        DType::U8 => quote!(u8),
        DType::I32 => quote!(i32),
        DType::I64 => quote!(i64),
        DType::Bool => quote!(bool),
    }
}

/// A `usize` literal.
pub fn lit(n: usize) -> TokenStream {
    let l = proc_macro2::Literal::usize_unsuffixed(n);
    quote!(#l)
}

/// `&[a, b, c]` of usize literals.
pub fn usizes(v: &[usize]) -> TokenStream {
    let items = v.iter().map(|&n| lit(n));
    quote!(&[#(#items),*])
}

/// An f32 literal that round-trips exactly (with the non-finite values spelled out).
pub fn f32_lit(v: f32) -> TokenStream {
    if v.is_nan() {
        quote!(f32::NAN)
    } else if v == f32::INFINITY {
        quote!(f32::INFINITY)
    } else if v == f32::NEG_INFINITY {
        quote!(f32::NEG_INFINITY)
    } else {
        let l = proc_macro2::Literal::f32_suffixed(v);
        quote!(#l)
    }
}

/// The lowering context of one node.
pub struct LowerCx<'a> {
    pub view: NodeView<'a>,
    g: &'a Graph,
    node: &'a Node,
    plan: &'a Plan,
    t: usize,
    weights: &'a mut WeightBlob,
    bindings: Vec<Binding>,
    /// Operands already bound: ('i' | 'o', slot) → ident.
    bound: Vec<(char, usize, TokenStream)>,
    /// Which of `inputs`, `outputs`, and which pools the emitted code touches.
    pub(super) uses_inputs: bool,
    pub(super) uses_outputs: bool,
    pub(super) uses_weights: bool,
    pub(super) pools_used: Vec<DType>,
}

impl<'a> LowerCx<'a> {
    pub(super) fn new(
        g: &'a Graph,
        t: usize,
        plan: &'a Plan,
        weights: &'a mut WeightBlob,
    ) -> LowerCx<'a> {
        let node = &g.nodes[t];
        LowerCx {
            view: NodeView::new(g, node),
            g,
            node,
            plan,
            t,
            weights,
            bindings: Vec::new(),
            bound: Vec::new(),
            uses_inputs: false,
            uses_outputs: false,
            uses_weights: false,
            pools_used: Vec::new(),
        }
    }

    /// Input `i` of the kernel is shared with output 0 (the planner chose in-place).
    pub fn inplace(&self) -> Option<usize> {
        match self.plan.rules.get(self.t) {
            Some(Rule::InPlace(i)) => Some(*i),
            _ => None,
        }
    }

    fn bind(&mut self, prefix: &str, src: Src, mutable: bool) -> TokenStream {
        let ident = format_ident!("{}{}", prefix, self.bindings.len());
        self.bindings.push(Binding {
            ident: ident.clone(),
            src,
            mutable,
        });
        quote!(#ident)
    }

    fn src_of(&mut self, v: usize, what: &str) -> OpResult<Src> {
        Ok(match self.plan.storage[v] {
            Storage::Arena(r) => Src::Arena(r),
            Storage::Input(i) => Src::Input(i),
            Storage::Output(j) => Src::Output(j),
            Storage::Const => {
                let t = self.g.values[v]
                    .konst
                    .as_deref()
                    .ok_or_else(|| OpError::new(format!("{what} has no value")))?;
                Src::Weight(self.weights.add(t))
            }
            Storage::Unused => return Err(OpError::new(format!("{what} has no storage"))),
        })
    }

    fn memo(&self, kind: char, slot: usize) -> Option<TokenStream> {
        self.bound
            .iter()
            .find(|(k, s, _)| *k == kind && *s == slot)
            .map(|(_, _, t)| t.clone())
    }

    /// A shared slice of input `i` (the same binding when asked again).
    pub fn input(&mut self, i: usize) -> OpResult<TokenStream> {
        if let Some(t) = self.memo('i', i) {
            return Ok(t);
        }
        let v = self
            .node
            .inputs
            .get(i)
            .copied()
            .flatten()
            .ok_or_else(|| OpError::new(format!("missing input {i}")))?;
        let src = self.src_of(v, &format!("input {i}"))?;
        let t = self.bind("i", src, false);
        self.bound.push(('i', i, t.clone()));
        Ok(t)
    }

    /// `Some(slice)` for an optional input that is present, else `None`.
    pub fn opt_input(&mut self, i: usize) -> OpResult<TokenStream> {
        if self.view.has_input(i) {
            let x = self.input(i)?;
            Ok(quote!(Some(#x)))
        } else {
            Ok(quote!(None))
        }
    }

    /// A mutable slice of output `j` (the same binding when asked again).
    pub fn output(&mut self, j: usize) -> OpResult<TokenStream> {
        if let Some(t) = self.memo('o', j) {
            return Ok(t);
        }
        let v = self
            .node
            .outputs
            .get(j)
            .copied()
            .flatten()
            .ok_or_else(|| OpError::new(format!("missing output {j}")))?;
        let src = match self.plan.storage[v] {
            Storage::Arena(r) => Src::Arena(r),
            Storage::Output(k) => Src::Output(k),
            other => {
                return Err(OpError::new(format!(
                    "output {j} cannot be written (storage {other:?})"
                )));
            }
        };
        let t = self.bind("o", src, true);
        self.bound.push(('o', j, t.clone()));
        Ok(t)
    }

    /// `Some(slice)` for an optional output that is present, else `None`.
    pub fn opt_output(&mut self, j: usize) -> OpResult<TokenStream> {
        if self.view.has_output(j) {
            let x = self.output(j)?;
            Ok(quote!(Some(#x)))
        } else {
            Ok(quote!(None))
        }
    }

    /// Scratch buffer `k` (as declared by [`Lower::scratch`]).
    pub fn scratch(&mut self, k: usize) -> OpResult<TokenStream> {
        let r = *self
            .plan
            .scratch
            .get(self.t)
            .and_then(|s| s.get(k))
            .ok_or_else(|| OpError::new(format!("no scratch buffer {k}")))?;
        Ok(self.bind("s", Src::Arena(r), true))
    }

    /// A constant computed at compile time (e.g. a transposed weight), packed into the blob.
    pub fn weight(&mut self, t: &Tensor) -> TokenStream {
        let r = self.weights.add(t);
        self.bind("w", Src::Weight(r), false)
    }

    /// Wraps the kernel call in the prelude that binds its operands.
    pub(super) fn finish(&mut self, call: TokenStream) -> OpResult<TokenStream> {
        let mut lets = Vec::new();
        // Pools with mutable regions are split once for all of this node's regions in them.
        let mut pools: Vec<DType> = Vec::new();
        for b in &self.bindings {
            if let Src::Arena(r) = b.src
                && !pools.contains(&r.dtype)
            {
                pools.push(r.dtype);
            }
        }
        pools.sort();
        for d in pools {
            let var = pool_var(d);
            if !self.pools_used.contains(&d) {
                self.pools_used.push(d);
            }
            let outs: Vec<&Binding> = self
                .bindings
                .iter()
                .filter(|b| b.mutable && matches!(b.src, Src::Arena(r) if r.dtype == d))
                .collect();
            let ins: Vec<&Binding> = self
                .bindings
                .iter()
                .filter(|b| !b.mutable && matches!(b.src, Src::Arena(r) if r.dtype == d))
                .collect();
            let region = |b: &&Binding| match b.src {
                Src::Arena(r) => {
                    let (o, l) = (lit(r.offset), lit(r.len));
                    quote!((#o, #l))
                }
                _ => quote!(),
            };
            if outs.is_empty() {
                for b in ins {
                    let id = &b.ident;
                    let Src::Arena(r) = b.src else { continue };
                    let (o, l) = (lit(r.offset), lit(r.len));
                    lets.push(quote!(let #id = rt::arena::view(&#var[..], #o, #l);));
                }
            } else if outs.len() == 1 && ins.is_empty() {
                let id = &outs[0].ident;
                let Src::Arena(r) = outs[0].src else { continue };
                let (o, l) = (lit(r.offset), lit(r.len));
                lets.push(quote!(let #id = rt::arena::view_mut(&mut #var[..], #o, #l);));
            } else {
                let oi: Vec<&Ident> = outs.iter().map(|b| &b.ident).collect();
                let ii: Vec<&Ident> = ins.iter().map(|b| &b.ident).collect();
                let orr: Vec<TokenStream> = outs.iter().map(region).collect();
                let irr: Vec<TokenStream> = ins.iter().map(region).collect();
                lets.push(quote!(
                    let ([#(#oi),*], [#(#ii),*]) =
                        rt::arena::split(&mut #var[..], [#(#orr),*], [#(#irr),*]);
                ));
            }
        }
        for b in &self.bindings {
            let id = &b.ident;
            match &b.src {
                Src::Arena(_) => {}
                Src::Input(i) => {
                    self.uses_inputs = true;
                    let f = super::names::field(self.g, self.g.inputs[*i], &self.g.inputs);
                    lets.push(quote!(let #id = &inputs.#f[..];));
                }
                Src::Output(j) => {
                    self.uses_outputs = true;
                    let f = super::names::field(self.g, self.g.outputs[*j], &self.g.outputs);
                    if b.mutable {
                        lets.push(quote!(let #id = &mut outputs.#f[..];));
                    } else {
                        lets.push(quote!(let #id = &outputs.#f[..];));
                    }
                }
                Src::Weight(r) => {
                    self.uses_weights = true;
                    let p = pool_field(r.dtype);
                    let (o, l) = (lit(r.offset), lit(r.len));
                    lets.push(quote!(let #id = rt::arena::view(&WEIGHTS.#p[..], #o, #l);));
                }
            }
        }
        Ok(quote!({
            #(#lets)*
            #call;
        }))
    }
}

/// `Ident` for a Rust name.
pub fn ident(s: &str) -> Ident {
    Ident::new(s, Span::call_site())
}

/// Element strides of an operand of `in_shape` broadcast to `out_shape` (0 where it broadcasts).
pub fn broadcast_strides(in_shape: &[usize], out_shape: &[usize]) -> Vec<usize> {
    let off = out_shape.len().saturating_sub(in_shape.len());
    let s = crate::ir::strides(in_shape);
    (0..out_shape.len())
        .map(|a| {
            if a < off || in_shape[a - off] == 1 {
                0
            } else {
                s[a - off]
            }
        })
        .collect()
}

/// In-place rule of a broadcasting elementwise op: the first operand with the output's type.
pub fn elementwise_rule(n: &NodeView) -> Rule {
    let Ok(out) = n.out_ty(0) else {
        return Rule::Kernel;
    };
    for (i, f) in n.inputs.iter().enumerate() {
        if let Some(f) = f
            && f.value.is_none()
            && f.ty == out
        {
            return Rule::InPlace(i);
        }
    }
    Rule::Kernel
}

/// A broadcasting binary op on f32 (`rt::elementwise::binary`) or i64 (`binary_i64`).
pub fn lower_binary(cx: &mut LowerCx, op: TokenStream) -> OpResult<TokenStream> {
    let out = cx.view.out_ty(0)?.clone();
    let a_ty = cx.view.in_ty(0)?.clone();
    let b_ty = cx.view.in_ty(1)?.clone();
    let shape = usizes(&out.shape);
    let sa = usizes(&broadcast_strides(&a_ty.shape, &out.shape));
    let sb = usizes(&broadcast_strides(&b_ty.shape, &out.shape));
    let op = quote!(rt::elementwise::BinOp::#op);
    match (out.dtype, cx.inplace()) {
        (DType::F32, Some(0)) => {
            let o = cx.output(0)?;
            let b = cx.input(1)?;
            Ok(quote!(rt::elementwise::binary_inplace(#op, #o, #b, #sb, #shape, true)))
        }
        (DType::F32, Some(1)) => {
            let o = cx.output(0)?;
            let a = cx.input(0)?;
            Ok(quote!(rt::elementwise::binary_inplace(#op, #o, #a, #sa, #shape, false)))
        }
        (DType::F32, _) => {
            let a = cx.input(0)?;
            let b = cx.input(1)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::elementwise::binary(#op, #a, #sa, #b, #sb, #o, #shape)))
        }
        (DType::I64, None) => {
            let a = cx.input(0)?;
            let b = cx.input(1)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::elementwise::binary_i64(#op, #a, #sa, #b, #sb, #o, #shape)))
        }
        (d, _) => Err(OpError::new(format!("no kernel for {d} operands"))),
    }
}

/// A unary f32 op (`rt::elementwise::unary`, in place when the planner allows).
pub fn lower_unary(cx: &mut LowerCx, op: TokenStream) -> OpResult<TokenStream> {
    let d = cx.view.out_ty(0)?.dtype;
    if d != DType::F32 {
        return Err(OpError::new(format!("no kernel for {d} operands")));
    }
    let op = quote!(rt::elementwise::UnOp::#op);
    if cx.inplace() == Some(0) {
        let o = cx.output(0)?;
        Ok(quote!(rt::elementwise::unary_inplace(#op, #o)))
    } else {
        let x = cx.input(0)?;
        let o = cx.output(0)?;
        Ok(quote!(rt::elementwise::unary(#op, #x, #o)))
    }
}

/// Ops that only reinterpret the shape: no code when the output can share the input's
/// storage, a copy otherwise.
pub fn lower_alias(cx: &mut LowerCx) -> OpResult<TokenStream> {
    let x = cx.input(0)?;
    let o = cx.output(0)?;
    Ok(quote!(rt::index::copy(#x, #o)))
}

pub fn lower_compare(cx: &mut LowerCx, op: TokenStream) -> OpResult<TokenStream> {
    let out = cx.view.out_ty(0)?.clone();
    let sa = usizes(&broadcast_strides(&cx.view.in_ty(0)?.shape, &out.shape));
    let sb = usizes(&broadcast_strides(&cx.view.in_ty(1)?.shape, &out.shape));
    let shape = usizes(&out.shape);
    let a = cx.input(0)?;
    let b = cx.input(1)?;
    let o = cx.output(0)?;
    Ok(quote!(rt::elementwise::compare(rt::elementwise::CmpOp::#op, #a, #sa, #b, #sb, #o, #shape)))
}

/// `[outer, axis, inner]` view of `shape` around `axis`.
pub fn around(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    let outer = shape[..axis].iter().product();
    let len = shape.get(axis).copied().unwrap_or(1);
    let inner = shape.get(axis + 1..).map_or(1, |s| s.iter().product());
    (outer, len, inner)
}

/// A constant broadcast to `shape` (e.g. a LayerNorm scale of shape `[1]` over `[64]`).
pub fn expanded(t: &Tensor, shape: &[usize]) -> OpResult<Tensor> {
    if t.shape() == shape {
        return Ok(t.clone());
    }
    let idx = crate::ops::common::broadcast_index(t.shape(), shape);
    let v = t.view::<f32>()?;
    let data: Vec<f32> = idx
        .iter()
        .map(|&i| v.get(i).copied().unwrap_or(0.0))
        .collect();
    Ok(Tensor::from_vec(shape.to_vec(), data)?)
}

/// `t` (2-D) transposed.
pub fn transposed(t: &Tensor) -> OpResult<Tensor> {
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

pub fn scaled(t: &Tensor, s: f32) -> OpResult<Tensor> {
    let v: Vec<f32> = t.view::<f32>()?.iter().map(|x| x * s).collect();
    Ok(Tensor::from_vec(t.shape().to_vec(), v)?)
}
