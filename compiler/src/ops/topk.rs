//! `TopK`: the `K` largest (or smallest, `largest=0`) elements along `axis` and their i64
//! indices. `K` is an attribute before opset 10 and a constant one-element input from 10; it
//! fixes the output shape. Equal values keep the lower index first (as onnxruntime does);
//! NaN counts as larger than every number. The output is always sorted, which `sorted=0`
//! (order unspecified) also allows.

use super::common::{const_ints, fact, norm_axis, tensor};
use super::index::{around_axis, total_cmp};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{DType, Elem, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct TopK {
    pub axis: i64,
    /// The `k` attribute (opset < 10); from 10 `K` is input 1.
    pub k: Option<i64>,
    pub largest: bool,
    pub sorted: bool,
}

impl ParseOp for TopK {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        let k = if ctx.opset < 10 {
            Some(ctx.attrs.required("k", |a, n| a.int(n))?)
        } else {
            None
        };
        let (largest, sorted) = if ctx.opset >= 11 {
            (
                ctx.attrs.int_or("largest", 1)? != 0,
                ctx.attrs.int_or("sorted", 1)? != 0,
            )
        } else {
            (true, true)
        };
        Ok(TopK {
            axis: ctx.attrs.int_or("axis", -1)?,
            k,
            largest,
            sorted,
        })
    }
}

impl TopK {
    /// The normalised axis, `K` and the output shape. `k_input` is input 1's value.
    fn plan(
        &self,
        shape: &[usize],
        k_input: Option<&[i64]>,
    ) -> OpResult<(usize, usize, Vec<usize>)> {
        let k = match (self.k, k_input) {
            (Some(k), _) => k,
            (None, Some([k])) => *k,
            (None, Some(v)) => {
                return Err(OpError::new(format!(
                    "input 'K' must hold one value, found {}",
                    v.len()
                )));
            }
            (None, None) => return Err(OpError::new("missing required input 1 ('K')")),
        };
        let axis = norm_axis(self.axis, shape.len())
            .map_err(|e| OpError::new(format!("attribute 'axis': {e}")))?;
        let dim = shape[axis];
        let k = usize::try_from(k)
            .ok()
            .filter(|&k| k <= dim)
            .ok_or_else(|| {
                OpError::new(format!(
                    "K={k} is out of range for axis {axis} of size {dim} (valid: 0 to {dim})"
                ))
            })?;
        let mut out = shape.to_vec();
        out[axis] = k;
        Ok((axis, k, out))
    }
}

fn topk<T: Elem>(
    x: &Tensor,
    axis: usize,
    k: usize,
    largest: bool,
    shape: Vec<usize>,
) -> OpResult<Vec<Tensor>> {
    let src = x.view::<T>()?;
    let (outer, n, inner) = around_axis(x.shape(), axis)?;
    let total = crate::ir::numel(&shape)?;
    let mut values = vec![T::default(); total];
    let mut indices = vec![0i64; total];
    let mut row: Vec<(T, usize)> = Vec::with_capacity(n);
    for o in 0..outer {
        for i in 0..inner {
            row.clear();
            for j in 0..n {
                let v = *src
                    .get((o * n + j) * inner + i)
                    .ok_or_else(|| OpError::new("input 'X' is smaller than its shape claims"))?;
                row.push((v, j));
            }
            // Stable sort: equal values keep the lower index first.
            if largest {
                row.sort_by(|a, b| total_cmp(&b.0, &a.0));
            } else {
                row.sort_by(|a, b| total_cmp(&a.0, &b.0));
            }
            for (r, &(v, j)) in row.iter().take(k).enumerate() {
                let p = (o * k + r) * inner + i;
                values[p] = v;
                indices[p] = j as i64;
            }
        }
    }
    Ok(vec![
        Tensor::from_vec(shape.clone(), values)?,
        Tensor::from_vec(shape, indices)?,
    ])
}

impl Operator for TopK {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "X")?;
        if x.ty.dtype == DType::Bool {
            return Err(OpError::new(
                "input 'X' has type bool; a numeric type is required",
            ));
        }
        let k = match self.k {
            Some(_) => None,
            None => Some(const_ints(fact(inputs, 1, "K")?, "K")?),
        };
        let (_, _, shape) = self.plan(&x.ty.shape, k.as_deref())?;
        Ok(vec![
            TensorType::new(x.ty.dtype, shape.clone())?,
            TensorType::new(DType::I64, shape)?,
        ])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "X")?;
        let k = match self.k {
            Some(_) => None,
            None => Some(
                tensor(inputs, 1, "K")?
                    .to_i64_vec()
                    .map_err(|e| OpError::new(format!("input 'K': {e}")))?,
            ),
        };
        let (axis, k, shape) = self.plan(x.shape(), k.as_deref())?;
        for_each_num!(x.dtype(), "X", T => topk::<T>(x, axis, k, self.largest, shape))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_keep_lower_index_and_k_is_checked() {
        let x = Tensor::from_vec(vec![5], vec![3i32, 7, 3, 7, 1]).unwrap();
        let run = |largest, k: i64| {
            let op = TopK {
                axis: -1,
                k: None,
                largest,
                sorted: true,
            };
            let kt = Tensor::from_vec(vec![1], vec![k]).unwrap();
            op.eval(&[Some(&x), Some(&kt)], &EvalCtx::default())
        };
        let out = run(true, 3).unwrap();
        assert_eq!(out[0].view::<i32>().unwrap(), &[7, 7, 3]);
        assert_eq!(out[1].view::<i64>().unwrap(), &[1, 3, 0]);
        let out = run(false, 2).unwrap();
        assert_eq!(out[1].view::<i64>().unwrap(), &[4, 0]);
        assert!(run(true, 6).unwrap_err().0.contains("K=6 is out of range"));
        assert!(run(true, -1).is_err());

        // Opset 1 reads `k` as an attribute and no `largest`/`sorted`.
        use crate::ops::{Attr, Attrs};
        let attrs = Attrs::new([("k".to_string(), Attr::Int(2))].into_iter().collect());
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 9,
            n_inputs: 1,
            n_outputs: 2,
        };
        let op = TopK::parse(&ctx).unwrap();
        assert_eq!(op.k, Some(2));
        let out = op.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[1].view::<i64>().unwrap(), &[1, 3]);
    }
}

/// Lowering: values and indices in one selection kernel (always sorted).
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use crate::codegen::lower::{Lower, LowerCx, around, lit};
    use crate::ir::DType;
    use crate::ops::{OpError, OpResult};

    impl Lower for super::TopK {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            if x.dtype != DType::F32 {
                return Err(OpError::new("only f32 inputs are lowered"));
            }
            let k_in = cx.view.const_input(1).map(|t| t.to_i64_vec()).transpose()?;
            let (axis, k, _) = self.plan(&x.shape, k_in.as_deref())?;
            let (o, a, i) = around(&x.shape, axis);
            let (o, a, i, k) = (lit(o), lit(a), lit(i), lit(k));
            let largest = self.largest;
            let xi = cx.input(0)?;
            let values = cx.output(0)?;
            let indices = cx.output(1)?;
            Ok(quote!(rt::reduce::topk(#xi, #values, #indices, #o, #a, #i, #k, #largest)))
        }
    }
}
