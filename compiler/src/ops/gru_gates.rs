//! `GruGates` (internal, made by the `gru_input` rewrite): one GRU step whose input products
//! are given. Inputs: `gates` `[B, 3H]` = `x·Wᵀ + Wb` in the ONNX gate order z, r, h; the state
//! `h` `[B, H]`; the constant `R` `[3H, H]`; an optional constant `Rb` `[3H]`. Output `h'` `[B, H]`:
//!
//! ```text
//! z = σ(gates_z + h·R_zᵀ + Rb_z)        r likewise
//! h̃ = tanh(gates_h + r ⊙ (h·R_hᵀ + Rb_h))        linear_before_reset = 1
//! h̃ = tanh(gates_h + (r ⊙ h)·R_hᵀ + Rb_h)        linear_before_reset = 0
//! h' = (1 − z) ⊙ h̃ + z ⊙ h
//! ```
//!
//! Splitting the input product off the step lets other rewrites compute it differently (as a
//! table lookup when `x` is an embedding, once per prediction when it does not change).

use super::common::{fact, opt_fact, opt_tensor, tensor};
use super::matmul::Float;
use super::{EvalCtx, Fact, OpError, OpResult, Operator};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct GruGates {
    pub linear_before_reset: bool,
}

impl GruGates {
    fn compute<T: Float + Copy>(
        &self,
        [gates, h, r]: [&[T]; 3],
        rb: Option<&[T]>,
        batch: usize,
        hidden: usize,
        wide: bool,
    ) -> Vec<T> {
        let h3 = 3 * hidden;
        let sig = |x: T| T::ONE / (T::ONE + (-x).exp());
        let rbias = |i: usize| rb.map_or(T::ZERO, |b| b[i]);
        let mut out = vec![T::ZERO; batch * hidden];
        for b in 0..batch {
            let hrow = &h[b * hidden..(b + 1) * hidden];
            let grow = &gates[b * h3..(b + 1) * h3];
            let hr = |row: usize, v: &[T]| T::dot(hidden, wide, |c| (v[c], r[row * hidden + c]));
            let z: Vec<T> = (0..hidden)
                .map(|j| sig(grow[j] + hr(j, hrow) + rbias(j)))
                .collect();
            let rg: Vec<T> = (0..hidden)
                .map(|j| sig(grow[hidden + j] + hr(hidden + j, hrow) + rbias(hidden + j)))
                .collect();
            let rh: Vec<T> = hrow.iter().zip(&rg).map(|(&a, &b)| a * b).collect();
            for j in 0..hidden {
                let row = 2 * hidden + j;
                let pre = if self.linear_before_reset {
                    grow[row] + rg[j] * (hr(row, hrow) + rbias(row))
                } else {
                    grow[row] + hr(row, &rh) + rbias(row)
                };
                let cand = pre.tanh();
                out[b * hidden + j] = (T::ONE - z[j]) * cand + z[j] * hrow[j];
            }
        }
        out
    }
}

impl Operator for GruGates {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let g = fact(inputs, 0, "gates")?;
        let h = fact(inputs, 1, "h")?;
        let r = fact(inputs, 2, "R")?;
        let [batch, hidden] = h.ty.shape[..] else {
            return Err(OpError::new(format!("h must be [B, H], found {}", h.ty)));
        };
        if g.ty.shape != [batch, 3 * hidden] || r.ty.shape != [3 * hidden, hidden] {
            return Err(OpError::new(format!(
                "gates {} and R {} do not match h {}",
                g.ty, r.ty, h.ty
            )));
        }
        if let Some(b) = opt_fact(inputs, 3)
            && b.ty.shape != [3 * hidden]
        {
            return Err(OpError::new(format!("Rb {} is not [3H]", b.ty)));
        }
        for f in [&g, &h, &r] {
            if f.ty.dtype != DType::F32 && f.ty.dtype != DType::F64 || f.ty.dtype != h.ty.dtype {
                return Err(OpError::new("operands must all be f32 or all f64"));
            }
        }
        Ok(vec![h.ty.clone()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let (g, h, r) = (
            tensor(inputs, 0, "gates")?,
            tensor(inputs, 1, "h")?,
            tensor(inputs, 2, "R")?,
        );
        let rb = opt_tensor(inputs, 3);
        let [batch, hidden] = h.shape()[..] else {
            return Err(OpError::new("h must be [B, H]"));
        };
        let shape = h.shape().to_vec();
        let wide = ctx.accumulate_f64;
        let out = match h.dtype() {
            DType::F32 => {
                let rb = rb.map(|t| t.view::<f32>()).transpose()?;
                let v = [g.view::<f32>()?, h.view::<f32>()?, r.view::<f32>()?];
                Tensor::from_vec(shape, self.compute(v, rb, batch, hidden, wide))?
            }
            DType::F64 => {
                let rb = rb.map(|t| t.view::<f64>()).transpose()?;
                let v = [g.view::<f64>()?, h.view::<f64>()?, r.view::<f64>()?];
                Tensor::from_vec(shape, self.compute(v, rb, batch, hidden, wide))?
            }
            other => return Err(OpError::new(format!("h has type {other}"))),
        };
        Ok(vec![out])
    }

    /// The state's product with `R` plus about ten elementwise operations per unit.
    fn flops(&self, inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        let Some(Some(h)) = inputs.get(1) else {
            return 0;
        };
        let (b, hd) = (h.shape[0] as u64, h.shape[1] as u64);
        b * (6 * hd * hd + 10 * hd)
    }
}

/// Lowering: one `rt::gru::gru_gates_packed` call, `R` packed at compile time.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, NodeView, lit};
    use crate::ir::{DType, Tensor};
    use crate::ops::{OpError, OpResult};

    fn dims(n: &NodeView) -> OpResult<(usize, usize)> {
        let h = n.in_ty(1)?;
        Ok((h.shape[0], h.shape[1]))
    }

    impl Lower for super::GruGates {
        fn scratch(&self, n: &NodeView) -> Vec<(DType, usize)> {
            match dims(n) {
                Ok((b, h)) => vec![(
                    DType::F32,
                    blind_runtime::gru::gru_cell_scratch_len_batched(b, h),
                )],
                Err(_) => Vec::new(),
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if cx.view.in_ty(1)?.dtype != DType::F32 {
                return Err(OpError::new("only f32 operands are lowered"));
            }
            let (batch, hidden) = dims(&cx.view)?;
            let r = cx
                .view
                .const_input(2)
                .ok_or_else(|| OpError::new("a run-time R is not lowered"))?;
            let mut packed = vec![0.0f32; blind_runtime::gru::gru_r_packed_len(hidden)];
            blind_runtime::gru::pack_gru_r(r.view::<f32>()?, hidden, &mut packed);
            let rp = cx.weight(&Tensor::from_vec(vec![packed.len()], packed)?);
            let rb = match (cx.view.const_input(3).cloned(), cx.view.has_input(3)) {
                (Some(b), _) => {
                    let b = cx.weight(&b);
                    quote!(Some(#b))
                }
                (None, false) => quote!(None),
                (None, true) => return Err(OpError::new("a run-time Rb is not lowered")),
            };
            let gates = cx.input(0)?;
            let h = cx.input(1)?;
            let s = cx.scratch(0)?;
            let o = cx.output(0)?;
            let lbr = self.linear_before_reset;
            let (bl, hl) = (lit(batch), lit(hidden));
            Ok(quote!(rt::gru::gru_gates_packed(
                #gates, #h, #rp, #rb, #o, #s, #bl, #hl, #lbr
            )))
        }
    }
}
