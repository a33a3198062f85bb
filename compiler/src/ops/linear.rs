//! `Linear` (fused, made by the `linear` rewrite): `act(x · W + b) + r`, one GEMM with its
//! epilogue. Inputs: `x` `[.., K]`, the constant weight `W` `[K, N]`, an optional constant bias
//! `b` `[N]` and an optional residual `r` of the output's shape. The reference evaluation runs the
//! ops it replaces (MatMul, Add, the activation, Add) one after the other, so the fused graph
//! evaluates exactly like the unfused one.

use super::common::{fact, opt_fact, opt_tensor, tensor};
use super::gelu::{Approximate, Gelu};
use super::{EvalCtx, Fact, OpError, OpResult, Operator};
use crate::ir::{DType, Tensor, TensorType};

/// The activation of the epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Gelu,
    GeluTanh,
    Sigmoid,
    Tanh,
}

impl Act {
    pub(crate) fn op(self) -> Option<super::Op> {
        use super::Op;
        Some(match self {
            Act::None => return None,
            Act::Relu => Op::Relu(super::relu::Relu),
            Act::Gelu => Op::Gelu(Gelu {
                approximate: Approximate::None,
            }),
            Act::GeluTanh => Op::Gelu(Gelu {
                approximate: Approximate::Tanh,
            }),
            Act::Sigmoid => Op::Sigmoid(super::sigmoid::Sigmoid),
            Act::Tanh => Op::Tanh(super::tanh::Tanh),
        })
    }

    /// The activation an op applies, if it is one `Linear` can fuse.
    pub fn of(op: &super::Op) -> Option<Act> {
        use super::Op;
        match op {
            Op::Relu(_) => Some(Act::Relu),
            Op::Gelu(g) if g.approximate == Approximate::None => Some(Act::Gelu),
            Op::Gelu(_) => Some(Act::GeluTanh),
            Op::Sigmoid(_) => Some(Act::Sigmoid),
            Op::Tanh(_) => Some(Act::Tanh),
            _ => None,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub act: Act,
}

impl Operator for Linear {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        let w = fact(inputs, 1, "W")?;
        if x.ty.dtype != DType::F32 || w.ty.dtype != DType::F32 {
            return Err(OpError::new("x and W must be f32"));
        }
        let (&k, rows) = x
            .ty
            .shape
            .split_last()
            .ok_or_else(|| OpError::new("x must have rank >= 1"))?;
        let [wk, n] = w.ty.shape[..] else {
            return Err(OpError::new(format!("W must be [K, N], found {}", w.ty)));
        };
        if wk != k {
            return Err(OpError::new(format!("x is {} but W is {}", x.ty, w.ty)));
        }
        if let Some(b) = opt_fact(inputs, 2)
            && b.ty.numel() != n
        {
            return Err(OpError::new(format!("bias {} does not match N = {n}", b.ty)));
        }
        let mut shape = rows.to_vec();
        shape.push(n);
        let out = TensorType::new(DType::F32, shape)?;
        if let Some(r) = opt_fact(inputs, 3)
            && *r.ty != out
        {
            return Err(OpError::new(format!(
                "residual {} does not match the output {out}",
                r.ty
            )));
        }
        Ok(vec![out])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        use super::Op;
        let x = tensor(inputs, 0, "x")?;
        let w = tensor(inputs, 1, "W")?;
        let one = |op: Op, args: &[Option<&Tensor>]| -> OpResult<Tensor> {
            op.operator()
                .eval(args, ctx)?
                .into_iter()
                .next()
                .ok_or_else(|| OpError::new("no output"))
        };
        let mut y = one(Op::MatMul(super::matmul::MatMul), &[Some(x), Some(w)])?;
        if let Some(b) = opt_tensor(inputs, 2) {
            y = one(Op::Add(super::add::Add), &[Some(&y), Some(b)])?;
        }
        if let Some(op) = self.act.op() {
            y = one(op, &[Some(&y)])?;
        }
        if let Some(r) = opt_tensor(inputs, 3) {
            y = one(Op::Add(super::add::Add), &[Some(&y), Some(r)])?;
        }
        Ok(vec![y])
    }

    fn flops(&self, inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        let (Some(Some(x)), Some(o)) = (inputs.first(), outputs.first()) else {
            return 0;
        };
        let k = x.shape.last().copied().unwrap_or(0) as u64;
        let mn = o.numel() as u64;
        let extra = inputs.get(2).is_some_and(|b| b.is_some()) as u64
            + (self.act != Act::None) as u64
            + inputs.get(3).is_some_and(|r| r.is_some()) as u64;
        2 * mn * k + extra * mn
    }
}

/// Lowering: one `rt::gemm::gemm_packed` call, the weight panel-packed at compile time, the bias,
/// activation and residual in its epilogue. The residual is accumulated in place when it dies
/// here.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::Act;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lit};
    use crate::ir::Tensor;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::Linear {
        fn rule(&self, n: &NodeView) -> Rule {
            if n.has_input(3) && n.const_input(3).is_none() {
                Rule::InPlace(3)
            } else {
                Rule::Kernel
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let w = cx
                .view
                .const_input(1)
                .ok_or_else(|| OpError::new("W must be a constant"))?
                .clone();
            let out = cx.view.out_ty(0)?.clone();
            let (k, n) = (w.shape()[0], w.shape()[1]);
            let m = out.numel() / n.max(1);
            let mut packed = vec![0.0f32; blind_runtime::gemm::packed_len(k, n)];
            blind_runtime::gemm::pack_b(w.view::<f32>()?, k, n, &mut packed);
            let packed = Tensor::from_vec(vec![packed.len()], packed)?;
            let x = cx.input(0)?;
            let wp = cx.weight(&packed);
            let bias = cx.opt_input(2)?;
            let act = match self.act {
                Act::None => quote!(None),
                Act::Relu => quote!(Relu),
                Act::Gelu => quote!(Gelu),
                Act::GeluTanh => quote!(GeluTanh),
                Act::Sigmoid => quote!(Sigmoid),
                Act::Tanh => quote!(Tanh),
            };
            let (residual, accumulate) = match cx.inplace() {
                Some(3) => (quote!(None), true),
                _ => (cx.opt_input(3)?, false),
            };
            let o = cx.output(0)?;
            let (ml, kl, nl) = (lit(m), lit(k), lit(n));
            Ok(quote!(rt::gemm::gemm_packed(
                #x, #ml, #kl, #wp, #nl,
                rt::gemm::Epilogue {
                    bias: #bias,
                    act: rt::gemm::Act::#act,
                    residual: #residual,
                    accumulate: #accumulate,
                },
                #o
            )))
        }
    }
}
