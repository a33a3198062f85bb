//! `Gather`: picks entries of `data` along `axis` at the given `indices` (i32/i64). The output
//! shape is `data.shape[..axis] ++ indices.shape ++ data.shape[axis+1..]`. Negative indices count
//! from the end; an index outside `[-n, n)` is an error (at inference time already when the
//! indices are constant).

use super::common::{check_dtype, fact, norm_axis, tensor};
use super::index::around_axis;
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Gather {
    pub axis: i64,
}

impl ParseOp for Gather {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Gather {
            axis: ctx.attrs.int_or("axis", 0)?,
        })
    }
}

impl Gather {
    /// The normalised axis and the output shape.
    fn out_shape(&self, data: &[usize], indices: &[usize]) -> OpResult<(usize, Vec<usize>)> {
        if data.is_empty() {
            return Err(OpError::new(
                "input 'data' must have rank >= 1, found a scalar",
            ));
        }
        let axis = norm_axis(self.axis, data.len())
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        let mut shape = data[..axis].to_vec();
        shape.extend_from_slice(indices);
        shape.extend_from_slice(&data[axis + 1..]);
        Ok((axis, shape))
    }
}

/// Each index normalised to `[0, n)`; out-of-range indices are an error naming the value.
pub(crate) fn norm_indices(indices: &[i64], n: usize, axis: usize) -> OpResult<Vec<usize>> {
    let ni = n as i64;
    indices
        .iter()
        .map(|&i| {
            let j = if i < 0 { i.checked_add(ni) } else { Some(i) };
            match j {
                Some(j) if (0..ni).contains(&j) => Ok(j as usize),
                _ => Err(OpError::new(format!(
                    "index {i} is out of range for axis {axis} of size {n} (valid: {} to {})",
                    -ni,
                    ni - 1
                ))),
            }
        })
        .collect()
}

impl Operator for Gather {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let data = fact(inputs, 0, "data")?;
        let indices = fact(inputs, 1, "indices")?;
        check_dtype(indices.ty.dtype, &[DType::I32, DType::I64], "indices")?;
        let (axis, shape) = self.out_shape(&data.ty.shape, &indices.ty.shape)?;
        if let Some(v) = indices.value {
            norm_indices(&v.to_i64_vec()?, data.ty.shape[axis], axis)?;
        }
        Ok(vec![TensorType::new(data.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let data = tensor(inputs, 0, "data")?;
        let indices = tensor(inputs, 1, "indices")?;
        let (axis, shape) = self.out_shape(data.shape(), indices.shape())?;
        let (outer, n, inner) = around_axis(data.shape(), axis)?;
        let idx = norm_indices(&indices.to_i64_vec()?, n, axis)?;
        let out = for_each_dtype!(data.dtype(), T => {
            let src = data.view::<T>()?;
            let total = crate::ir::numel(&shape)?;
            let mut out: Vec<T> = Vec::with_capacity(total);
            for o in 0..outer {
                for &j in &idx {
                    let start = (o * n + j) * inner;
                    let chunk = src.get(start..start + inner).ok_or_else(|| {
                        OpError::new("input 'data' is smaller than its shape claims")
                    })?;
                    out.extend_from_slice(chunk);
                }
            }
            Tensor::from_vec(shape, out)?
        });
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ir::TensorType;

    #[test]
    fn negative_indices_wrap_and_out_of_range_is_an_error() {
        let g = Gather { axis: 1 };
        let data = Tensor::from_vec(vec![2, 3], vec![0i64, 1, 2, 3, 4, 5]).unwrap();
        let idx = Tensor::from_vec(vec![2], vec![-1i64, 0]).unwrap();
        let out = g
            .eval(&[Some(&data), Some(&idx)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].shape(), &[2, 2]);
        assert_eq!(out[0].view::<i64>().unwrap(), &[2, 0, 5, 3]);

        let bad = Tensor::from_vec(vec![1], vec![3i32]).unwrap();
        let err = g
            .eval(&[Some(&data), Some(&bad)], &EvalCtx::default())
            .unwrap_err();
        assert!(
            err.0.contains("index 3") && err.0.contains("size 3"),
            "{err}"
        );

        // Constant indices are checked by inference, with non-constant data.
        let dty = TensorType::new(DType::F32, vec![2, 3]).unwrap();
        let bad = Tensor::from_vec(vec![1], vec![-4i64]).unwrap();
        let bty = bad.ty();
        let err = g
            .infer(&[
                Some(Fact {
                    ty: &dty,
                    value: None,
                }),
                Some(Fact {
                    ty: &bty,
                    value: Some(&bad),
                }),
            ])
            .unwrap_err();
        assert!(
            err.0.contains("index -4") && err.0.contains("axis 1 of size 3"),
            "{err}"
        );
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, lit, around};
    use crate::ir::{DType};
    use crate::ops::{OpError, OpResult};
    use crate::ops::common::norm_axis;
    impl Lower for super::Gather {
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
}
