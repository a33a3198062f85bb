//! `Range`: `start, start + delta, ...` up to (excluding) `limit`, from three scalar inputs of
//! one numeric type. The length `max(ceil((limit - start) / delta), 0)` fixes the output shape,
//! so the inputs must be constant for inference; it is checked against `MAX_ELEMENTS` before
//! anything is allocated.

use super::common::{NUMERIC, Num, check_dtype, fact, tensor};
use super::{EvalCtx, Fact, OpError, OpResult, Operator, ParseCtx, ParseOp};
use crate::for_each_num;
use crate::ir::{MAX_ELEMENTS, Tensor, TensorType};

#[derive(Clone, Debug, PartialEq)]
pub struct Range;

impl ParseOp for Range {
    fn parse(_ctx: &ParseCtx) -> OpResult<Self> {
        Ok(Range)
    }
}

const NAMES: [&str; 3] = ["start", "limit", "delta"];

/// The single element of a scalar operand.
fn scalar<T: Num>(t: &Tensor, what: &str) -> OpResult<T> {
    match t
        .view::<T>()
        .map_err(|e| OpError::new(format!("input '{what}': {e}")))?
    {
        [v] => Ok(*v),
        v => Err(OpError::new(format!(
            "input '{what}' must be a scalar, found {} elements",
            v.len()
        ))),
    }
}

/// The output length, refused above [`MAX_ELEMENTS`].
fn length<T: Num>(start: T, limit: T, delta: T) -> OpResult<usize> {
    let n: i128 = if T::DTYPE.is_float() {
        // As onnxruntime: the difference in the element type, the division in f64.
        let q = (limit.sub(start).to_f64() / delta.to_f64()).ceil();
        if delta.to_f64() == 0.0 || !q.is_finite() {
            return Err(OpError::new(format!(
                "start={start:?}, limit={limit:?}, delta={delta:?} give no finite length"
            )));
        }
        if q > MAX_ELEMENTS as f64 {
            i128::MAX
        } else {
            q as i128
        }
    } else {
        let (s, l, d) = (
            start.to_i64() as i128,
            limit.to_i64() as i128,
            delta.to_i64() as i128,
        );
        if d == 0 {
            return Err(OpError::new("input 'delta' is 0"));
        }
        let (q, r) = ((l - s) / d, (l - s) % d);
        q + i128::from(r != 0 && ((r > 0) == (d > 0)))
    };
    let n = n.max(0);
    if n > MAX_ELEMENTS as i128 {
        return Err(OpError::new(format!(
            "start={start:?}, limit={limit:?}, delta={delta:?} give more than {MAX_ELEMENTS} elements"
        )));
    }
    Ok(n as usize)
}

fn range<T: Num>(inputs: &[&Tensor; 3]) -> OpResult<Tensor> {
    let start = scalar::<T>(inputs[0], NAMES[0])?;
    let limit = scalar::<T>(inputs[1], NAMES[1])?;
    let delta = scalar::<T>(inputs[2], NAMES[2])?;
    let n = length(start, limit, delta)?;
    let v: Vec<T> = if T::DTYPE.is_float() {
        (0..n)
            .map(|i| start.add(T::from_i64(i as i64).mul(delta)))
            .collect()
    } else {
        let (s, d) = (start.to_i64() as i128, delta.to_i64() as i128);
        (0..n)
            .map(|i| T::from_i64((s + i as i128 * d) as i64))
            .collect()
    };
    Ok(Tensor::from_vec(vec![n], v)?)
}

impl Operator for Range {
    fn infer(&self, inputs: &[Option<Fact>]) -> OpResult<Vec<TensorType>> {
        let mut ts = Vec::with_capacity(3);
        for (i, what) in NAMES.iter().enumerate() {
            let f = fact(inputs, i, what)?;
            let v = f.value.ok_or_else(|| {
                OpError::new(format!(
                    "input '{what}' must be a constant once shapes are fixed (the output length \
                     depends on it)"
                ))
            })?;
            ts.push(Some(v));
        }
        let out = self.eval(&ts, &EvalCtx::default())?;
        Ok(vec![out[0].ty()])
    }

    fn eval(&self, inputs: &[Option<&Tensor>], _ctx: &EvalCtx) -> OpResult<Vec<Tensor>> {
        let ts = [
            tensor(inputs, 0, NAMES[0])?,
            tensor(inputs, 1, NAMES[1])?,
            tensor(inputs, 2, NAMES[2])?,
        ];
        let dtype = ts[0].dtype();
        check_dtype(dtype, NUMERIC, NAMES[0])?;
        for (t, what) in ts.iter().zip(NAMES) {
            if t.dtype() != dtype {
                return Err(OpError::new(format!(
                    "input '{what}' has type {} but 'start' has {dtype}",
                    t.dtype()
                )));
            }
        }
        for_each_num!(dtype, "start", T => Ok(vec![range::<T>(&ts)?]))
    }
}

/// Always folded: every input is known at compile time once shapes are static.
impl crate::codegen::Lower for Range {}

#[cfg(test)]
mod tests {
    use super::*;

    fn run<T: Num>(s: T, l: T, d: T) -> OpResult<Vec<T>> {
        let ts = [Tensor::scalar(s), Tensor::scalar(l), Tensor::scalar(d)];
        let out = Range.eval(
            &[Some(&ts[0]), Some(&ts[1]), Some(&ts[2])],
            &EvalCtx::default(),
        )?;
        Ok(out[0].view::<T>()?.to_vec())
    }

    #[test]
    fn lengths_and_limits() {
        assert_eq!(run(10i32, 4, -3).unwrap(), vec![10, 7]);
        assert_eq!(run(0i64, 5, 2).unwrap(), vec![0, 2, 4]);
        assert_eq!(run(0i64, -5, 2).unwrap(), Vec::<i64>::new());
        assert_eq!(run(1.0f32, 2.0, 0.25).unwrap(), vec![1.0, 1.25, 1.5, 1.75]);
        assert_eq!(run(i64::MIN, i64::MAX, i64::MAX).unwrap().len(), 3);
        assert!(run(0i64, 1, 0).unwrap_err().0.contains("'delta' is 0"));
        let err = run(0i64, i64::MAX, 1).unwrap_err();
        assert!(err.0.contains("more than"), "{err}");
        let err = run(0.0f64, 1.0e300, 1.0e-300).unwrap_err();
        assert!(
            err.0.contains("no finite length") || err.0.contains("more than"),
            "{err}"
        );
        assert!(run(0.0f32, 1.0, 0.0).is_err());
        assert!(run(0.0f32, f32::NAN, 1.0).is_err());
    }
}
