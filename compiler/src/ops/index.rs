//! Index helpers shared by the data-movement ops (Gather, Split, Slice, Concat, Transpose,
//! CumSum, ArgMax, TopK, the reductions): axis decomposition, an N-d index odometer, strided
//! views with bounds-checked reads, and a total order on elements for sorting.

use std::cmp::Ordering;

use super::{OpError, OpResult};
use crate::ir::{Elem, ShapeDisplay};

/// `(outer, dim, inner)` of `shape` around `axis`: the product of the dims before the axis, the
/// axis dim and the product of the dims after it. A row-major element `(o, i, n)` is at
/// `(o * dim + i) * inner + n`.
pub fn around_axis(shape: &[usize], axis: usize) -> OpResult<(usize, usize, usize)> {
    let dim = *shape.get(axis).ok_or_else(|| {
        OpError::new(format!(
            "axis {axis} is out of range for shape {}",
            ShapeDisplay(shape)
        ))
    })?;
    let prod = |s: &[usize]| {
        s.iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| OpError::new(format!("shape {} overflows", ShapeDisplay(shape))))
    };
    Ok((prod(&shape[..axis])?, dim, prod(&shape[axis + 1..])?))
}

/// Calls `f` with every multi-index of `shape` in row-major order (once with `[]` for rank 0,
/// never when a dim is 0).
pub fn for_each_index(shape: &[usize], mut f: impl FnMut(&[usize])) {
    if shape.contains(&0) {
        return;
    }
    let mut idx = vec![0usize; shape.len()];
    loop {
        f(&idx);
        let mut a = shape.len();
        loop {
            if a == 0 {
                return;
            }
            a -= 1;
            idx[a] += 1;
            if idx[a] < shape[a] {
                break;
            }
            idx[a] = 0;
        }
    }
}

/// Reads a strided view of `src`: for every multi-index `i` of `shape` (row-major), the element
/// at `base + Σ i[a]·steps[a]`. A position outside `src` is an error, never a panic.
pub fn strided_take<T: Elem>(
    src: &[T],
    shape: &[usize],
    base: i64,
    steps: &[i64],
) -> OpResult<Vec<T>> {
    if steps.len() != shape.len() {
        return Err(OpError::new(format!(
            "internal: {} steps for a rank-{} view",
            steps.len(),
            shape.len()
        )));
    }
    let n = crate::ir::numel(shape)?;
    let mut out = Vec::with_capacity(n);
    let mut err = None;
    for_each_index(shape, |idx| {
        if err.is_some() {
            return;
        }
        let pos = idx.iter().zip(steps).try_fold(base, |acc, (&i, &s)| {
            i64::try_from(i)
                .ok()
                .and_then(|i| i.checked_mul(s))
                .and_then(|d| acc.checked_add(d))
        });
        match pos
            .and_then(|p| usize::try_from(p).ok())
            .and_then(|p| src.get(p))
        {
            Some(&v) => out.push(v),
            None => {
                err = Some(OpError::new(format!(
                    "index {idx:?} of the view reads outside the input of {} elements",
                    src.len()
                )))
            }
        }
    });
    match err {
        Some(e) => Err(e),
        None => Ok(out),
    }
}

/// Row-major strides of `shape` as `i64`, for [`strided_take`]. Fails only on overflow.
pub fn strides_i64(shape: &[usize]) -> OpResult<Vec<i64>> {
    let mut s = vec![1i64; shape.len()];
    for a in (0..shape.len().saturating_sub(1)).rev() {
        s[a] = i64::try_from(shape[a + 1])
            .ok()
            .and_then(|d| s[a + 1].checked_mul(d))
            .ok_or_else(|| OpError::new(format!("shape {} overflows", ShapeDisplay(shape))))?;
    }
    Ok(s)
}

/// A total order on elements: the type's own order, with NaN above everything (and NaNs equal
/// to each other), so that sorting never sees an inconsistent comparison.
#[allow(clippy::eq_op)]
pub fn total_cmp<T: Elem>(a: &T, b: &T) -> Ordering {
    match a.partial_cmp(b) {
        Some(o) => o,
        None => {
            let a_nan = a != a;
            let b_nan = b != b;
            match (a_nan, b_nan) {
                (true, false) => Ordering::Greater,
                (false, true) => Ordering::Less,
                _ => Ordering::Equal,
            }
        }
    }
}

/// Normalises a list of axes of a rank-`rank` tensor, rejecting out-of-range and repeated axes.
pub fn norm_axes(axes: &[i64], rank: usize, what: &str) -> OpResult<Vec<usize>> {
    let mut out = Vec::with_capacity(axes.len());
    for &a in axes {
        let n =
            super::common::norm_axis(a, rank).map_err(|e| OpError::new(format!("{what}: {e}")))?;
        if out.contains(&n) {
            return Err(OpError::new(format!(
                "{what}: axis {a} is given more than once ({axes:?})"
            )));
        }
        out.push(n);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometer_and_strided_take() {
        let mut seen = Vec::new();
        for_each_index(&[2, 3], |i| seen.push(i.to_vec()));
        assert_eq!(seen.len(), 6);
        assert_eq!(seen[4], vec![1, 1]);
        let mut n = 0;
        for_each_index(&[], |_| n += 1);
        assert_eq!(n, 1);
        for_each_index(&[3, 0], |_| n += 1);
        assert_eq!(n, 1);

        let src: Vec<i32> = (0..6).collect();
        // Transpose of a [2,3] tensor.
        assert_eq!(
            strided_take(&src, &[3, 2], 0, &[1, 3]).unwrap(),
            vec![0, 3, 1, 4, 2, 5]
        );
        // Reversed.
        assert_eq!(
            strided_take(&src, &[6], 5, &[-1]).unwrap(),
            vec![5, 4, 3, 2, 1, 0]
        );
        assert!(strided_take(&src, &[7], 0, &[1]).is_err());
        assert!(strided_take(&src, &[2], 0, &[i64::MAX]).is_err());
    }

    #[test]
    fn nan_sorts_last() {
        let mut v = [2.0f32, f32::NAN, -1.0, f32::NAN, 0.5];
        v.sort_by(total_cmp);
        assert_eq!(&v[..3], &[-1.0, 0.5, 2.0]);
        assert!(v[3].is_nan() && v[4].is_nan());
    }
}
