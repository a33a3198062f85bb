//! `Concat`: joins tensors of one dtype and rank along `axis`; every other dim must agree.

use super::common::norm_axis;
use super::index::around_axis;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{DType, ShapeDisplay, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Concat {
    pub axis: i64,
}

impl ParseOp for Concat {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Concat {
            axis: ctx.attrs.required("axis", |a, n| a.int(n))?,
        })
    }
}

impl Concat {
    /// The normalised axis and the output type, from the inputs' types.
    fn plan(&self, inputs: &[Option<&TensorType>]) -> OpResult<(usize, TensorType)> {
        let tys: Vec<&TensorType> = inputs
            .iter()
            .enumerate()
            .map(|(i, t)| t.ok_or_else(|| OpError::new(format!("input {i} is missing"))))
            .collect::<OpResult<_>>()?;
        let first = *tys
            .first()
            .ok_or_else(|| OpError::new("Concat needs at least one input"))?;
        let rank = first.rank();
        if rank == 0 {
            return Err(OpError::new(
                "inputs must have rank >= 1, input 0 is a scalar",
            ));
        }
        let axis = norm_axis(self.axis, rank)
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        let mut shape = first.shape.clone();
        shape[axis] = 0;
        for (i, t) in tys.iter().enumerate() {
            let ok_dims =
                t.rank() == rank && (0..rank).all(|a| a == axis || t.shape[a] == first.shape[a]);
            if t.dtype != first.dtype || !ok_dims {
                return Err(OpError::new(format!(
                    "input {i} is {t} but input 0 is {first}: all inputs need one dtype and the \
                     same dims except on axis {axis}"
                )));
            }
            shape[axis] = shape[axis].checked_add(t.shape[axis]).ok_or_else(|| {
                OpError::new(format!(
                    "concatenated axis overflows ({})",
                    ShapeDisplay(&t.shape)
                ))
            })?;
        }
        Ok((axis, TensorType::new(first.dtype, shape)?))
    }
}

fn concat<T: crate::ir::Elem>(xs: &[&Tensor], axis: usize, ty: TensorType) -> OpResult<Tensor> {
    let (outer, _, _) = around_axis(&ty.shape, axis)?;
    let mut parts = Vec::with_capacity(xs.len());
    for x in xs {
        let (_, d, inner) = around_axis(x.shape(), axis)?;
        parts.push((x.view::<T>()?, d * inner));
    }
    let mut out: Vec<T> = Vec::with_capacity(ty.numel());
    for o in 0..outer {
        for (src, chunk) in &parts {
            let start = o * chunk;
            let s = src
                .get(start..start + chunk)
                .ok_or_else(|| OpError::new("an input is smaller than its shape claims"))?;
            out.extend_from_slice(s);
        }
    }
    Ok(Tensor::from_vec(ty.shape, out)?)
}

impl Operator for Concat {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let tys: Vec<Option<&TensorType>> = inputs.iter().map(|f| f.map(|f| f.ty)).collect();
        Ok(vec![self.plan(&tys)?.1])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let owned: Vec<Option<TensorType>> = inputs.iter().map(|t| t.map(|t| t.ty())).collect();
        let tys: Vec<Option<&TensorType>> = owned.iter().map(|t| t.as_ref()).collect();
        let (axis, ty) = self.plan(&tys)?;
        let xs: Vec<&Tensor> = inputs.iter().flatten().copied().collect();
        let dtype: DType = ty.dtype;
        let out = for_each_dtype!(dtype, T => concat::<T>(&xs, axis, ty)?);
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joins_along_axis_and_checks_dims() {
        let c = Concat { axis: -1 };
        let a = Tensor::from_vec(vec![2, 1], vec![1i32, 2]).unwrap();
        let b = Tensor::from_vec(vec![2, 2], vec![3i32, 4, 5, 6]).unwrap();
        let out = c.eval(&[Some(&a), Some(&b)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].shape(), &[2, 3]);
        assert_eq!(out[0].view::<i32>().unwrap(), &[1, 3, 4, 2, 5, 6]);
        let c0 = Concat { axis: 0 };
        let err = c0
            .eval(&[Some(&a), Some(&b)], &EvalCtx::default())
            .unwrap_err();
        assert!(err.0.contains("input 1 is i32[2,2]"), "{err}");
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lit, usizes};
    use crate::ops::{OpResult};
    use crate::ops::common::norm_axis;
    impl Lower for super::Concat {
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
}
