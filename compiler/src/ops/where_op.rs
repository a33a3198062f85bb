//! `Where`: `condition ? X : Y` elementwise, with numpy broadcasting of all three operands.
//!
//! Also holds the broadcasting helpers of the elementwise ops (`Sub`, `Mul`, `Div`, `Pow`,
//! `Mod`, `Equal`, `Less`, `Max`, `Min`, `Clip`): they check the size of the broadcast shape
//! before anything is allocated for it.

use super::common::{
    ALL, binary_map, broadcast_index, broadcast_shapes, check_dtype, fact, tensor,
};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{DType, Elem, Tensor, TensorType, numel};

/// Numpy broadcast of several shapes, refusing a result above the IR's size limit.
pub(crate) fn broadcast_checked(shapes: &[&[usize]]) -> OpResult<Vec<usize>> {
    let shape = broadcast_shapes(shapes)?;
    numel(&shape)?;
    Ok(shape)
}

/// The broadcast output shape of `shapes` and, per operand, the flat index of its element that
/// feeds each output element (row-major).
pub(crate) fn broadcast_indices(shapes: &[&[usize]]) -> OpResult<(Vec<usize>, Vec<Vec<usize>>)> {
    let shape = broadcast_checked(shapes)?;
    let idx = shapes.iter().map(|s| broadcast_index(s, &shape)).collect();
    Ok((shape, idx))
}

/// [`binary_map`] after checking the size of the broadcast shape.
pub(crate) fn binary_checked<A: Elem, O: Elem>(
    a: &Tensor,
    b: &Tensor,
    f: impl Fn(A, A) -> O,
) -> OpResult<Tensor> {
    broadcast_checked(&[a.shape(), b.shape()])?;
    binary_map(a, b, f)
}

/// Folds `f` elementwise over one or more broadcast operands of one element type.
pub(crate) fn nary_map<T: Elem>(operands: &[&Tensor], f: impl Fn(T, T) -> T) -> OpResult<Tensor> {
    let shapes: Vec<&[usize]> = operands.iter().map(|t| t.shape()).collect();
    let (shape, idx) = broadcast_indices(&shapes)?;
    let views = operands
        .iter()
        .map(|t| t.view::<T>())
        .collect::<Result<Vec<&[T]>, String>>()?;
    let n = numel(&shape)?;
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let mut acc: Option<T> = None;
        for (v, ix) in views.iter().zip(&idx) {
            let x = elem(v, ix, k)?;
            acc = Some(match acc {
                None => x,
                Some(a) => f(a, x),
            });
        }
        out.push(acc.ok_or_else(|| OpError::new("at least one input is required"))?);
    }
    Ok(Tensor::from_vec(shape, out)?)
}

/// `values[index[k]]`, or an error when a tensor disagrees with its shape.
fn elem<T: Copy>(values: &[T], index: &[usize], k: usize) -> OpResult<T> {
    index
        .get(k)
        .and_then(|&i| values.get(i))
        .copied()
        .ok_or_else(|| OpError::new("tensor data does not match its shape"))
}

#[derive(Clone, Debug, PartialEq)]
pub struct Where;

impl ParseOp for Where {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 9 {
            op_bail!(
                "Where does not exist before opset 9 (model has opset {})",
                ctx.opset
            );
        }
        Ok(Where)
    }
}

impl Operator for Where {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let c = fact(inputs, 0, "condition")?;
        let x = fact(inputs, 1, "X")?;
        let y = fact(inputs, 2, "Y")?;
        check_dtype(c.ty.dtype, &[DType::Bool], "condition")?;
        check_dtype(x.ty.dtype, ALL, "X")?;
        if x.ty.dtype != y.ty.dtype {
            op_bail!(
                "inputs 'X' and 'Y' have different types: {} and {}",
                x.ty,
                y.ty
            );
        }
        let shape = broadcast_checked(&[&c.ty.shape, &x.ty.shape, &y.ty.shape])?;
        Ok(vec![TensorType::new(x.ty.dtype, shape)?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let c = tensor(inputs, 0, "condition")?;
        let x = tensor(inputs, 1, "X")?;
        let y = tensor(inputs, 2, "Y")?;
        if x.dtype() != y.dtype() {
            op_bail!(
                "inputs 'X' and 'Y' have different types: {} and {}",
                x.ty(),
                y.ty()
            );
        }
        let cv = c
            .view::<bool>()
            .map_err(|e| OpError::new(format!("input 'condition': {e}")))?;
        let (shape, idx) = broadcast_indices(&[c.shape(), x.shape(), y.shape()])?;
        let [ic, ix, iy] = &idx[..] else {
            op_bail!("internal error: expected three broadcast indices");
        };
        let n = numel(&shape)?;
        for_each_dtype!(x.dtype(), T => {
            let xv = x.view::<T>()?;
            let yv = y.view::<T>()?;
            let mut out = Vec::with_capacity(n);
            for k in 0..n {
                out.push(if elem(cv, ic, k)? {
                    elem(xv, ix, k)?
                } else {
                    elem(yv, iy, k)?
                });
            }
            Ok(vec![Tensor::from_vec(shape, out)?])
        })
    }

    fn flops(&self, _inputs: &[Option<&TensorType>], outputs: &[TensorType]) -> u64 {
        outputs.first().map_or(0, |t| t.numel() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(c: Tensor, x: Tensor, y: Tensor) -> OpResult<Tensor> {
        let mut out = Where.eval(&[Some(&c), Some(&x), Some(&y)], &EvalCtx::default())?;
        Ok(out.remove(0))
    }

    #[test]
    fn three_way_broadcast() {
        let c = Tensor::from_vec(vec![2, 1], vec![true, false]).unwrap();
        let x = Tensor::from_vec(vec![3], vec![1i64, 2, 3]).unwrap();
        let y = Tensor::scalar(9i64);
        let out = run(c, x, y).unwrap();
        assert_eq!(out.shape(), &[2, 3]);
        assert_eq!(out.view::<i64>().unwrap(), &[1, 2, 3, 9, 9, 9]);
    }

    #[test]
    fn errors() {
        let c = Tensor::from_vec(vec![2], vec![1.0f32, 0.0]).unwrap();
        let x = Tensor::scalar(1.0f32);
        let err = Where.infer(&[
            Some(Fact {
                ty: &c.ty(),
                value: None,
            }),
            Some(Fact {
                ty: &x.ty(),
                value: None,
            }),
            Some(Fact {
                ty: &x.ty(),
                value: None,
            }),
        ]);
        assert_eq!(
            err.unwrap_err().0,
            "input 'condition' has type f32; supported: bool"
        );
        let c = Tensor::from_vec(vec![2], vec![true, false]).unwrap();
        let y = Tensor::scalar(1i64);
        let err = run(c.clone(), x.clone(), y).unwrap_err();
        assert!(err.0.contains("different types"), "{err}");
        let x = Tensor::from_vec(vec![3], vec![1.0f32; 3]).unwrap();
        let err = run(c, x.clone(), x).unwrap_err();
        assert!(err.0.contains("cannot be broadcast"), "{err}");
    }

    #[test]
    fn nary_map_folds_left() {
        let a = Tensor::from_vec(vec![2], vec![1i32, 5]).unwrap();
        let b = Tensor::from_vec(vec![2, 1], vec![3i32, 4]).unwrap();
        let out = nary_map::<i32>(&[&a, &b], |x, y| x.max(y)).unwrap();
        assert_eq!(out.shape(), &[2, 2]);
        assert_eq!(out.view::<i32>().unwrap(), &[3, 5, 4, 5]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, broadcast_strides, usizes};
    use crate::ops::{OpResult};
    impl Lower for super::Where {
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
}
