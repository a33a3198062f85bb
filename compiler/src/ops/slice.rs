//! `Slice`: a strided window of the input. `starts`, `ends` and `axes` are attributes before
//! opset 10 and constant inputs (plus `steps`) from 10. Per axis, negative starts/ends count
//! from the end and are then clamped: to `[0, dim]` for positive steps, to `[0, dim-1]`
//! (starts) and `[-1, dim-1]` (ends) for negative steps, so `INT64_MAX`/`INT64_MIN` mean "to the
//! end" in either direction. Omitted axes take the whole dim.

use super::common::{const_ints, fact, opt_fact, opt_tensor, tensor};
use super::index::{norm_axes, strided_take, strides_i64};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_dtype;
use crate::ir::{Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub enum Slice {
    /// Opset < 10: everything in attributes, steps of 1.
    Attrs {
        starts: Vec<i64>,
        ends: Vec<i64>,
        axes: Option<Vec<i64>>,
    },
    /// Opset >= 10: `starts`, `ends`, `axes`, `steps` are inputs 1 to 4.
    Inputs,
}

impl ParseOp for Slice {
    fn parse(ctx: &ParseCtx) -> OpResult<Self> {
        if ctx.opset < 10 {
            Ok(Slice::Attrs {
                starts: ctx.attrs.required("starts", |a, n| a.ints(n))?,
                ends: ctx.attrs.required("ends", |a, n| a.ints(n))?,
                axes: ctx.attrs.ints("axes")?,
            })
        } else {
            Ok(Slice::Inputs)
        }
    }
}

/// The window on one input axis: first element, step and length.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Window {
    start: i64,
    step: i64,
    len: usize,
}

/// Windows for every axis of `shape`.
fn windows(
    shape: &[usize],
    starts: &[i64],
    ends: &[i64],
    axes: Option<&[i64]>,
    steps: Option<&[i64]>,
) -> OpResult<Vec<Window>> {
    let rank = shape.len();
    let n = starts.len();
    if ends.len() != n {
        return Err(OpError::new(format!(
            "'starts' has {n} entries but 'ends' has {}",
            ends.len()
        )));
    }
    let axes: Vec<usize> = match axes {
        Some(a) => {
            if a.len() != n {
                return Err(OpError::new(format!(
                    "'starts' has {n} entries but 'axes' has {}",
                    a.len()
                )));
            }
            norm_axes(a, rank, "'axes'")?
        }
        None => {
            if n > rank {
                return Err(OpError::new(format!(
                    "'starts' has {n} entries but the input has rank {rank}"
                )));
            }
            (0..n).collect()
        }
    };
    if let Some(s) = steps
        && s.len() != n
    {
        return Err(OpError::new(format!(
            "'starts' has {n} entries but 'steps' has {}",
            s.len()
        )));
    }
    let mut out: Vec<Window> = shape
        .iter()
        .map(|&d| Window {
            start: 0,
            step: 1,
            len: d,
        })
        .collect();
    for (k, &axis) in axes.iter().enumerate() {
        let step = steps.map_or(1, |s| s[k]);
        if step == 0 {
            return Err(OpError::new(format!("'steps' entry {k} is 0")));
        }
        // i128 so that INT64_MIN/INT64_MAX plus a dim cannot overflow.
        let dim = shape[axis] as i128;
        let (s, e, step) = (starts[k] as i128, ends[k] as i128, step as i128);
        let s = if s < 0 { s + dim } else { s };
        let e = if e < 0 { e + dim } else { e };
        let (s, e) = if step > 0 {
            (s.clamp(0, dim), e.clamp(0, dim))
        } else {
            (s.clamp(0, (dim - 1).max(0)), e.clamp(-1, dim - 1))
        };
        let span = if step > 0 { e - s } else { s - e };
        let astep = step.abs();
        let len = if span <= 0 || dim == 0 {
            0
        } else {
            (span + astep - 1) / astep
        };
        out[axis] = Window {
            start: if len == 0 { 0 } else { s as i64 },
            step: step as i64,
            len: len as usize,
        };
    }
    Ok(out)
}

impl Slice {
    /// Windows from the attributes or from the (integer) values of inputs 1 to 4.
    fn plan(&self, shape: &[usize], vals: [Option<Vec<i64>>; 4]) -> OpResult<Vec<Window>> {
        match self {
            Slice::Attrs { starts, ends, axes } => {
                windows(shape, starts, ends, axes.as_deref(), None)
            }
            Slice::Inputs => {
                let [starts, ends, axes, steps] = vals;
                let starts =
                    starts.ok_or_else(|| OpError::new("missing required input 1 ('starts')"))?;
                let ends = ends.ok_or_else(|| OpError::new("missing required input 2 ('ends')"))?;
                windows(shape, &starts, &ends, axes.as_deref(), steps.as_deref())
            }
        }
    }
}

const NAMES: [&str; 4] = ["starts", "ends", "axes", "steps"];

impl Operator for Slice {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let x = fact(inputs, 0, "data")?;
        let mut vals: [Option<Vec<i64>>; 4] = Default::default();
        if let Slice::Inputs = self {
            for (k, v) in vals.iter_mut().enumerate() {
                if let Some(f) = opt_fact(inputs, k + 1) {
                    *v = Some(const_ints(f, NAMES[k])?);
                }
            }
        }
        let w = self.plan(&x.ty.shape, vals)?;
        Ok(vec![TensorType::new(
            x.ty.dtype,
            w.iter().map(|w| w.len).collect(),
        )?])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let x = tensor(inputs, 0, "data")?;
        let mut vals: [Option<Vec<i64>>; 4] = Default::default();
        if let Slice::Inputs = self {
            for (k, v) in vals.iter_mut().enumerate() {
                if let Some(t) = opt_tensor(inputs, k + 1) {
                    *v = Some(
                        t.to_i64_vec()
                            .map_err(|e| OpError::new(format!("input '{}': {e}", NAMES[k])))?,
                    );
                }
            }
        }
        let w = self.plan(x.shape(), vals)?;
        let strides = strides_i64(x.shape())?;
        let shape: Vec<usize> = w.iter().map(|w| w.len).collect();
        let mut base = 0i64;
        let mut steps = Vec::with_capacity(w.len());
        for (w, &st) in w.iter().zip(&strides) {
            base = w
                .start
                .checked_mul(st)
                .and_then(|o| base.checked_add(o))
                .ok_or_else(|| OpError::new("slice offset overflows"))?;
            steps.push(
                w.step
                    .checked_mul(st)
                    .ok_or_else(|| OpError::new("slice step overflows"))?,
            );
        }
        let out = for_each_dtype!(x.dtype(), T => {
            let v = strided_take(x.view::<T>()?, &shape, base, &steps)?;
            Tensor::from_vec(shape, v)?
        });
        Ok(vec![out])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens(shape: &[usize], s: &[i64], e: &[i64], steps: &[i64]) -> Vec<(i64, usize)> {
        windows(shape, s, e, None, Some(steps))
            .unwrap()
            .iter()
            .map(|w| (w.start, w.len))
            .collect()
    }

    #[test]
    fn clamping_and_negative_steps() {
        // To the end either way with the extreme values.
        assert_eq!(lens(&[5], &[0], &[i64::MAX], &[1]), vec![(0, 5)]);
        assert_eq!(lens(&[5], &[-1], &[i64::MIN], &[-1]), vec![(4, 5)]);
        assert_eq!(lens(&[5], &[i64::MAX], &[i64::MIN], &[-2]), vec![(4, 3)]);
        assert_eq!(lens(&[5], &[10], &[20], &[1]), vec![(0, 0)]);
        assert_eq!(lens(&[5], &[-100], &[2], &[1]), vec![(0, 2)]);
        assert_eq!(lens(&[5], &[3], &[3], &[-1]), vec![(0, 0)]);
        assert_eq!(lens(&[0], &[0], &[i64::MIN], &[-1]), vec![(0, 0)]);

        let x = Tensor::from_vec(vec![2, 3], (0..6).collect::<Vec<i32>>()).unwrap();
        let i = |v: Vec<i64>| Tensor::from_vec(vec![v.len()], v).unwrap();
        let (s, e, a, st) = (i(vec![-1]), i(vec![i64::MIN]), i(vec![-1]), i(vec![-2]));
        let out = Slice::Inputs
            .eval(
                &[Some(&x), Some(&s), Some(&e), Some(&a), Some(&st)],
                &EvalCtx::default(),
            )
            .unwrap();
        assert_eq!(out[0].shape(), &[2, 2]);
        assert_eq!(out[0].view::<i32>().unwrap(), &[2, 0, 5, 3]);
        let zero = i(vec![0]);
        let err = Slice::Inputs
            .eval(
                &[Some(&x), Some(&s), Some(&e), Some(&a), Some(&zero)],
                &EvalCtx::default(),
            )
            .unwrap_err();
        assert!(err.0.contains("'steps' entry 0 is 0"), "{err}");
    }

    #[test]
    fn opset_9_reads_attributes() {
        use crate::ops::{Attr, Attrs};
        let attrs = Attrs::new(
            [
                ("starts".to_string(), Attr::Ints(vec![1])),
                ("ends".to_string(), Attr::Ints(vec![-1])),
            ]
            .into_iter()
            .collect(),
        );
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 9,
            n_inputs: 1,
            n_outputs: 1,
        };
        let s = Slice::parse(&ctx).unwrap();
        let x = Tensor::from_vec(vec![4], vec![1.0f32, 2.0, 3.0, 4.0]).unwrap();
        let out = s.eval(&[Some(&x)], &EvalCtx::default()).unwrap();
        assert_eq!(out[0].view::<f32>().unwrap(), &[2.0, 3.0]);
        let ctx = ParseCtx {
            attrs: &attrs,
            opset: 10,
            n_inputs: 3,
            n_outputs: 1,
        };
        assert_eq!(Slice::parse(&ctx).unwrap(), Slice::Inputs);
    }
}

/// Lowering: a strided copy with the windows resolved at compile time.
mod lower {
    use proc_macro2::TokenStream;
    use quote::quote;

    use super::NAMES;
    use crate::codegen::lower::{Lower, LowerCx, usizes};
    use crate::ops::{OpError, OpResult};

    impl Lower for super::Slice {
        fn lower(&self, cx: &mut LowerCx) -> OpResult<TokenStream> {
            let x = cx.view.in_ty(0)?.clone();
            let mut vals: [Option<Vec<i64>>; 4] = Default::default();
            if let super::Slice::Inputs = self {
                for (k, v) in vals.iter_mut().enumerate() {
                    if cx.view.has_input(k + 1) {
                        let t = cx.view.const_input(k + 1).ok_or_else(|| {
                            OpError::new(format!("input '{}' must be a constant", NAMES[k]))
                        })?;
                        *v = Some(t.to_i64_vec()?);
                    }
                }
            }
            let w = self.plan(&x.shape, vals)?;
            let starts: Vec<usize> = w.iter().map(|w| w.start.max(0) as usize).collect();
            let steps = w.iter().map(|w| {
                let s = proc_macro2::Literal::i64_unsuffixed(w.step);
                quote!(#s)
            });
            let out: Vec<usize> = w.iter().map(|w| w.len).collect();
            let (shape, st, os) = (usizes(&x.shape), usizes(&starts), usizes(&out));
            let xi = cx.input(0)?;
            let o = cx.output(0)?;
            Ok(quote!(rt::index::slice(#xi, #shape, #st, &[#(#steps),*], #os, #o)))
        }
    }
}
