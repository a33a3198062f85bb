//! `ExpectedBin` (internal, made by the `expected_bin` rewrite): per row of logits, the index of
//! the bin centre nearest the centres' expectation under the row's softmax. Inputs: `logits`
//! `[.., n]` (f32 or f64) and `centers` `[n]`, a constant of the same type, ascending, finite.
//! Output: i64, `logits`' shape without its last axis (`keepdims`: with it as 1).
//!
//! It is the decode the AR head exports for its curvature bins (`blind.curvature_decode =
//! expected`), seven ONNX nodes along the last axis:
//!
//! ```text
//! ArgMax(Neg(d · d)),  d = c − ReduceSum(Softmax(logits) · c, keepdims)
//! ```
//!
//! and the reference evaluation is exactly those seven ops' (the same bits as the unfused
//! graph in the interpreter). The generated code calls `rt::reduce::expected_bin`, which
//! divides the softmax's sum once instead of every element and finds the nearest centre among
//! the two around it: the index can differ from the reference only where the expectation lies
//! within rounding of the midpoint of two centres (the AR head's golden sets keep every
//! expectation at least 1e-6 1/m from one, `models/python/make_goldens.py`).

use super::argmax::ArgMax;
use super::common::{FLOATS, check_dtype, fact, numel_u64, tensor};
use super::mul::Mul;
use super::neg::Neg;
use super::reduce_sum::{Reduce, ReduceSum};
use super::softmax::Softmax;
use super::sub::Sub;
use super::{EvalCtx, Fact, OpError, OpResult, Operator};
use crate::ir::{DType, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct ExpectedBin {
    /// Whether the output keeps the bin axis as size 1 (the `ArgMax`'s `keepdims`).
    pub keepdims: bool,
}

/// Whether `c` can be the centres of an `ExpectedBin`: finite and strictly ascending.
pub fn centres_ok(c: &[f64]) -> bool {
    c.iter().all(|v| v.is_finite()) && c.windows(2).all(|w| w[0] < w[1])
}

impl ExpectedBin {
    fn out_shape(&self, logits: &[usize]) -> OpResult<Vec<usize>> {
        let Some((_, lead)) = logits.split_last() else {
            return Err(OpError::new("input 'logits' must have rank >= 1"));
        };
        let mut out = lead.to_vec();
        if self.keepdims {
            out.push(1);
        }
        Ok(out)
    }
}

impl Operator for ExpectedBin {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "logits")?;
        let c = fact(inputs, 1, "centers")?;
        check_dtype(x.ty.dtype, FLOATS, "logits")?;
        if c.ty.dtype != x.ty.dtype {
            return Err(OpError::new(format!(
                "centers have type {}, logits {}",
                c.ty.dtype, x.ty.dtype
            )));
        }
        let n = x.ty.shape.last().copied().unwrap_or(0);
        if c.ty.shape != [n] || n == 0 {
            return Err(OpError::new(format!(
                "centers must be [n] for logits [.., n] with n > 0, found centers {:?}, logits {:?}",
                c.ty.shape, x.ty.shape
            )));
        }
        if let Some(v) = c.value
            && !centres_ok(&v.to_f64_vec())
        {
            return Err(OpError::new("centers must be finite and strictly ascending"));
        }
        Ok(vec![TensorType {
            dtype: DType::I64,
            shape: self.out_shape(&x.ty.shape)?,
        }])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "logits")?;
        let c = tensor(inputs, 1, "centers")?;
        let one = |out: OpResult<Vec<Tensor>>| -> OpResult<Tensor> {
            out?.into_iter()
                .next()
                .ok_or_else(|| OpError::new("a step of the decode gave no output"))
        };
        let p = one(Softmax {
            axis: -1,
            flatten: false,
        }
        .eval(&[Some(x)], ctx))?;
        let pc = one(Mul.eval(&[Some(&p), Some(c)], ctx))?;
        let sum = ReduceSum(Reduce {
            axes_attr: None,
            axes_input: true,
            keepdims: true,
            noop_with_empty_axes: false,
        });
        let axes = Tensor::from_vec(vec![1], vec![-1i64])?;
        let e = one(sum.eval(&[Some(&pc), Some(&axes)], ctx))?;
        let d = one(Sub.eval(&[Some(c), Some(&e)], ctx))?;
        let d2 = one(Mul.eval(&[Some(&d), Some(&d)], ctx))?;
        let neg = one(Neg.eval(&[Some(&d2)], ctx))?;
        let arg = ArgMax {
            axis: -1,
            keepdims: self.keepdims,
            select_last_index: false,
        };
        Ok(vec![one(arg.eval(&[Some(&neg)], ctx))?])
    }

    /// Per element: the subtraction of the maximum, the exponential, two additions and a
    /// product (and a comparison with each centre, to find the nearest).
    fn flops(&self, inputs: &[Option<&TensorType>], _outputs: &[TensorType]) -> u64 {
        inputs
            .first()
            .copied()
            .flatten()
            .map_or(0, |x| 5 * numel_u64(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts<'a>(x: &'a TensorType, c: &'a TensorType, v: Option<&'a Tensor>) -> [Option<Fact<'a>>; 2] {
        [Some(Fact { ty: x, value: None }), Some(Fact { ty: c, value: v })]
    }

    #[test]
    fn picks_the_centre_nearest_the_expectation() {
        let x = Tensor::from_vec(
            vec![3, 4],
            vec![
                0.0f32, 0.0, -1e9, -1e9, // e = 0.5: a tie, the first
                -1e9, 0.0, 0.0, -1e9, // e = 1.5: bin 1
                0.0, 0.0, 0.0, 0.0, // e = 1.75: bin 2
            ],
        )
        .unwrap();
        let c = Tensor::from_vec(vec![4], vec![0.0f32, 1.0, 2.0, 4.0]).unwrap();
        let out = ExpectedBin { keepdims: false }
            .eval(&[Some(&x), Some(&c)], &EvalCtx::default())
            .unwrap();
        assert_eq!(out[0].shape(), &[3]);
        assert_eq!(out[0].view::<i64>().unwrap(), &[0, 1, 2]);
        let kept = ExpectedBin { keepdims: true }
            .eval(&[Some(&x), Some(&c)], &EvalCtx::default())
            .unwrap();
        assert_eq!(kept[0].shape(), &[3, 1]);
    }

    #[test]
    fn rejects_bad_centres() {
        let x = TensorType { dtype: DType::F32, shape: vec![2, 3] };
        let c3 = TensorType { dtype: DType::F32, shape: vec![3] };
        let op = ExpectedBin { keepdims: false };
        let tys = op.infer(&facts(&x, &c3, None)).unwrap();
        assert_eq!(tys, vec![TensorType { dtype: DType::I64, shape: vec![2] }]);
        let c4 = TensorType { dtype: DType::F32, shape: vec![4] };
        let err = op.infer(&facts(&x, &c4, None)).unwrap_err();
        assert!(err.0.contains("centers must be [n]"), "{err}");
        let unsorted = Tensor::from_vec(vec![3], vec![0.0f32, 2.0, 1.0]).unwrap();
        let err = op.infer(&facts(&x, &c3, Some(&unsorted))).unwrap_err();
        assert!(err.0.contains("strictly ascending"), "{err}");
        let c64 = TensorType { dtype: DType::F64, shape: vec![3] };
        let err = op.infer(&facts(&x, &c64, None)).unwrap_err();
        assert!(err.0.contains("centers have type"), "{err}");
    }
}

/// Lowering: `rt::reduce::expected_bin` over the rows.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::ExpectedBin {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let ty = cx.view.in_ty(0)?.clone();
            if ty.dtype != DType::F32 {
                return Err(OpError::new("only f32 logits are lowered"));
            }
            let n = ty.shape.last().copied().unwrap_or(0);
            let rows = ty.numel().checked_div(n).unwrap_or(0);
            let (rows, n) = (lit(rows), lit(n));
            let x = cx.input(0)?;
            let c = cx.input(1)?;
            let out = cx.output(0)?;
            Ok(quote!(rt::reduce::expected_bin(#x, #c, #out, #rows, #n)))
        }
    }
}
