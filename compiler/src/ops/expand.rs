//! `Expand`: broadcasts the input against a constant `shape` (bidirectionally: a `1` in `shape`
//! keeps the input's dim, and `shape` may have a lower rank than the input).

use super::common::{broadcast_index, broadcast_shapes, const_ints, fact, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{Tensor, TensorType, numel};

#[derive(Clone, Debug, PartialEq)]
pub struct Expand;

impl ParseOp for Expand {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Expand)
    }
}

/// The output shape of expanding `input` to `spec`.
fn expanded(input: &[usize], spec: &[i64]) -> OpResult<Vec<usize>> {
    let target: Vec<usize> = spec
        .iter()
        .map(|&d| {
            usize::try_from(d)
                .map_err(|_| OpError::new(format!("input 'shape'={spec:?} has a negative entry")))
        })
        .collect::<OpResult<_>>()?;
    let out = broadcast_shapes(&[input, &target])
        .map_err(|e| OpError::new(format!("input 'shape'={spec:?}: {e}")))?;
    numel(&out)?;
    Ok(out)
}

impl Operator for Expand {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "input")?;
        let spec = const_ints(fact(inputs, 1, "shape")?, "shape")?;
        Ok(vec![TensorType::new(
            x.ty.dtype,
            expanded(&x.ty.shape, &spec)?,
        )?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "input")?;
        let spec = tensor(inputs, 1, "shape")?
            .to_i64_vec()
            .map_err(|e| OpError::new(format!("input 'shape': {e}")))?;
        let shape = expanded(x.shape(), &spec)?;
        let idx = broadcast_index(x.shape(), &shape);
        let out = for_each_dtype!(x.dtype(), T => {
            let src = x.view::<T>()?;
            let v = idx
                .iter()
                .map(|&i| src.get(i).copied())
                .collect::<Option<Vec<T>>>()
                .ok_or_else(|| OpError::new("input is smaller than its shape claims"))?;
            Tensor::from_vec(shape, v)?
        });
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bidirectional_broadcast() {
        assert_eq!(expanded(&[3, 1], &[2, 1, 6]).unwrap(), vec![2, 3, 6]);
        assert_eq!(expanded(&[3, 4], &[1]).unwrap(), vec![3, 4]);
        assert!(expanded(&[3], &[-1]).unwrap_err().0.contains("negative"));
        assert!(
            expanded(&[3], &[4])
                .unwrap_err()
                .0
                .contains("cannot be broadcast")
        );
        assert!(
            expanded(&[1], &[1 << 40, 1 << 40])
                .unwrap_err()
                .0
                .contains("more than")
        );
        let x = Tensor::from_vec(vec![2, 1], vec![1i8, 2]).unwrap();
        let s = Tensor::from_vec(vec![2], vec![2i64, 3]).unwrap();
        let out = Expand
            .eval(&[Some(&x), Some(&s)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].view::<i8>().unwrap(), &[1, 1, 1, 2, 2, 2]);
    }
}

/// Lowering to a `blind-runtime` call.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;
    use crate::codegen::lower::{Lower, LowerCx, broadcast_strides, usizes};
    use crate::ops::{OpResult};
    impl Lower for super::Expand {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let out = cx.view.out_ty(0)?.clone();
            let sx = usizes(&broadcast_strides(&cx.view.in_ty(0)?.shape, &out.shape));
            let shape = usizes(&out.shape);
            let x = cx.input(0)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::index::broadcast(#x, #sx, #o, #shape)))
        }
    }
}
