//! `Transpose`: permutes the axes; output axis `i` is input axis `perm[i]`. Without `perm` the
//! axes are reversed.

use super::common::{fact, tensor};
use super::index::{strided_take, strides_i64};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Transpose {
    pub perm: Option<Vec<i64>>,
}

impl ParseOp for Transpose {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Transpose {
            perm: ctx.attrs.ints("perm")?,
        })
    }
}

impl Transpose {
    /// The permutation for a rank-`rank` input, checked.
    fn perm(&self, rank: usize) -> OpResult<Vec<usize>> {
        let Some(p) = &self.perm else {
            return Ok((0..rank).rev().collect());
        };
        let mut seen = vec![false; rank];
        let mut out = Vec::with_capacity(rank);
        for &a in p {
            match usize::try_from(a).ok().filter(|&a| a < rank) {
                Some(a) if !seen[a] => {
                    seen[a] = true;
                    out.push(a);
                }
                _ => {
                    return Err(OpError::new(format!(
                        "attribute 'perm'={p:?} is not a permutation of 0..{rank}"
                    )));
                }
            }
        }
        if out.len() != rank {
            return Err(OpError::new(format!(
                "attribute 'perm'={p:?} is not a permutation of 0..{rank}"
            )));
        }
        Ok(out)
    }
}

impl Operator for Transpose {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        let perm = self.perm(x.ty.rank())?;
        let shape = perm.iter().map(|&a| x.ty.shape[a]).collect();
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let perm = self.perm(x.rank())?;
        let in_strides = strides_i64(x.shape())?;
        let shape: Vec<usize> = perm.iter().map(|&a| x.shape()[a]).collect();
        let steps: Vec<i64> = perm.iter().map(|&a| in_strides[a]).collect();
        let out = for_each_dtype!(x.dtype(), T => {
            let v = strided_take(x.view::<T>()?, &shape, 0, &steps)?;
            Tensor::from_vec(shape, v)?
        });
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_reverses_and_bad_perm_is_an_error() {
        let x = Tensor::from_vec(vec![2, 3], vec![0u8, 1, 2, 3, 4, 5]).unwrap();
        let t = Transpose { perm: None };
        let out = t.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].shape(), &[3, 2]);
        assert_eq!(out[0].view::<u8>().unwrap(), &[0, 3, 1, 4, 2, 5]);
        for p in [vec![0, 0], vec![0], vec![0, 2], vec![-1, 0]] {
            let t = Transpose { perm: Some(p) };
            let err = t.eval(&[Some(&x)], &EvalCtx::default()).unwrap_err();
            assert!(err.0.contains("not a permutation"), "{err}");
        }
    }
}

/// Lowering to a `blind-runtime` call. A permutation that only moves axes of size 1 keeps the
/// elements in memory order: the output aliases the input (a copy where the plan cannot alias).
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lower_alias, usizes};
    use crate::ir::TensorType;
    use crate::ops::{OpResult};
    use crate::ops::common::norm_axis;

    impl super::Transpose {
        fn perm_for(&self, ty: &TensorType) -> OpResult<Vec<usize>> {
            match &self.perm {
                Some(p) => p.iter().map(|&a| norm_axis(a, ty.rank())).collect(),
                None => Ok((0..ty.rank()).rev().collect()),
            }
        }

        /// Whether the axes longer than 1 stay in their order (the memory order is unchanged).
        fn is_relabel(&self, ty: &TensorType) -> bool {
            let Ok(perm) = self.perm_for(ty) else {
                return false;
            };
            let long: Vec<usize> = perm
                .into_iter()
                .filter(|&a| ty.shape.get(a).is_some_and(|&d| d > 1))
                .collect();
            long.windows(2).all(|w| w[0] < w[1])
        }
    }

    impl Lower for super::Transpose {
        fn rule(&self, n: &NodeView) -> Rule {
            match n.in_ty(0) {
                Ok(ty) if self.is_relabel(ty) => Rule::Alias,
                _ => Rule::Kernel,
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let ty = cx.view.in_ty(0)?.clone();
            if self.is_relabel(&ty) {
                return lower_alias(cx);
            }
            let perm = self.perm_for(&ty)?;
            let shape = usizes(&ty.shape);
            let perm = usizes(&perm);
            let x = cx.input(0)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::index::transpose(#x, #shape, #perm, #o)))
        }
    }
}
