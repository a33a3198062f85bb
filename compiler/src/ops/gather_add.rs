//! `GatherAdd` (internal, made by the `gather_add` rewrite): `x + Gather(table, indices)` along
//! axis 0 of a `[vocab, d]` table, in one pass. Inputs: `x` `[.., d]`, `table` `[vocab, d]` of
//! the same float type, `indices` (i64) of `x`'s shape without its last axis. Output: `x`'s
//! type, `out[r] = x[r] + table[indices[r]]` row by row (a negative index counts from the end;
//! one outside the table is an error, as in `Gather`). Each element is the one addition of the
//! `Add` it replaces, so the rewrite changes no bit.

use super::common::{check_dtype, fact, numel_u64, tensor};
use super::gather::norm_indices;
use super::{EvalCtx, Fact, OpError, OpResult, Operator};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct GatherAdd;

/// `(vocab, d)` of the table, checked against `x` `[.., d]` and `indices` `x.shape[..-1]`.
fn dims(x: &[usize], table: &[usize], indices: &[usize]) -> OpResult<(usize, usize)> {
    let ([vocab, d], Some((&xd, lead))) = (table, x.split_last()) else {
        return Err(OpError::new(format!(
            "table must be [vocab, d] and x of rank >= 1, found table {table:?}, x {x:?}"
        )));
    };
    if xd != *d || lead != indices {
        return Err(OpError::new(format!(
            "x {x:?} must be indices {indices:?} followed by the table's row length {d}"
        )));
    }
    Ok((*vocab, *d))
}

impl Operator for GatherAdd {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "x")?;
        let table = fact(inputs, 1, "table")?;
        let idx = fact(inputs, 2, "indices")?;
        check_dtype(x.ty.dtype, &[DType::F32, DType::F64], "x")?;
        if table.ty.dtype != x.ty.dtype {
            return Err(OpError::new(format!(
                "table has type {}, x {}",
                table.ty.dtype, x.ty.dtype
            )));
        }
        check_dtype(idx.ty.dtype, &[DType::I64], "indices")?;
        let (vocab, _) = dims(&x.ty.shape, &table.ty.shape, &idx.ty.shape)?;
        if let Some(v) = idx.value {
            norm_indices(&v.to_i64_vec()?, vocab, 0)?;
        }
        Ok(vec![x.ty.clone()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "x")?;
        let table = tensor(inputs, 1, "table")?;
        let idx = tensor(inputs, 2, "indices")?;
        let (vocab, d) = dims(x.shape(), table.shape(), idx.shape())?;
        let rows = norm_indices(&idx.to_i64_vec()?, vocab, 0)?;
        fn add<T: Copy + core::ops::Add<Output = T>>(x: &[T], t: &[T], rows: &[usize], d: usize) -> Vec<T> {
            let mut out = x.to_vec();
            if d > 0 {
                for (o, &r) in out.chunks_exact_mut(d).zip(rows) {
                    for (o, &v) in o.iter_mut().zip(&t[r * d..(r + 1) * d]) {
                        *o = *o + v;
                    }
                }
            }
            out
        }
        let shape = x.shape().to_vec();
        let out = match x.dtype() {
            DType::F32 => Tensor::from_vec(shape, add(x.view::<f32>()?, table.view::<f32>()?, &rows, d))?,
            DType::F64 => Tensor::from_vec(shape, add(x.view::<f64>()?, table.view::<f64>()?, &rows, d))?,
            other => return Err(OpError::new(format!("x has type {other}"))),
        };
        Ok(vec![out])
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        numel_u64(&outputs[0])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adds_table_rows_and_rejects_bad_shapes_and_indices() {
        let x = Tensor::from_vec(vec![1, 2, 2], vec![1.0f32, 2.0, 3.0, 4.0]).unwrap();
        let t = Tensor::from_vec(vec![3, 2], vec![10.0f32, 20.0, 30.0, 40.0, 50.0, 60.0]).unwrap();
        let i = Tensor::from_vec(vec![1, 2], vec![2i64, -3]).unwrap();
        let out = GatherAdd
            .eval(&[Some(&x), Some(&t), Some(&i)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<f32>().unwrap(), &[51.0, 62.0, 13.0, 24.0]);

        let bad = Tensor::from_vec(vec![1, 2], vec![0i64, 3]).unwrap();
        let err = GatherAdd
            .eval(&[Some(&x), Some(&t), Some(&bad)], &EvalCtx::default())
            .unwrap_err();
        assert!(err.0.contains("index 3") && err.0.contains("size 3"), "{err}");

        let short = Tensor::from_vec(vec![2], vec![0i64, 1]).unwrap();
        let err = GatherAdd
            .eval(&[Some(&x), Some(&t), Some(&short)], &EvalCtx::default())
            .unwrap_err();
        assert!(err.0.contains("must be indices"), "{err}");
    }
}

/// Lowering: `rt::index::gather_add`, or `gather_add_inplace` when the output takes `x`'s
/// storage.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, NodeView, Rule, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::GatherAdd {
        fn rule(&self, n: &NodeView) -> Rule {
            match (n.inputs.first(), n.out_ty(0)) {
                (Some(Some(x)), Ok(out)) if x.value.is_none() && x.ty == out => Rule::InPlace(0),
                _ => Rule::Kernel,
            }
        }

        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            if cx.view.in_ty(0)?.dtype != DType::F32 {
                return Err(OpError::new("only f32 operands are lowered"));
            }
            let t = cx.view.in_ty(1)?.clone();
            let [vocab, d] = t.shape[..] else {
                return Err(OpError::new("the table must be [vocab, d]"));
            };
            let (vocab, d) = (lit(vocab), lit(d));
            let table = cx.input(1)?;
            let idx = cx.input(2)?;
            if cx.inplace() == Some(0) {
                let o = cx.output(0)?;
                Ok(quote!(rt::index::gather_add_inplace(#table, #idx, #o, #vocab, #d)))
            } else {
                let x = cx.input(0)?;
                let o = cx.output(0)?;
                Ok(quote!(rt::index::gather_add(#x, #table, #idx, #o, #vocab, #d)))
            }
        }
    }
}
