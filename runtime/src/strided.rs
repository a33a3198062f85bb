//! Allocation-free row-major walks over strided operands (crate-internal).
//!
//! A walk is described by a shape and, for each of `N` operands, a base offset and one element
//! stride per axis (0 broadcasts). Before walking, axes of extent 1 are dropped and neighbouring
//! axes that are contiguous with each other for every operand are merged, so a fully contiguous
//! operand, a scalar, or a row-broadcast all end up with one long innermost row. Offsets are
//! computed with wrapping arithmetic; readers turn them into indices with checked conversions,
//! so a caller that broke a size contract reads nothing rather than panicking.

pub(crate) const MAX_RANK: usize = 8;

/// Row-major iterator over every index of a (coalesced) shape, yielding the element offset of
/// each of `N` operands. Axes are right-aligned in fixed arrays; unused leading axes have extent 1.
#[derive(Clone, Debug)]
pub(crate) struct Offsets<const N: usize> {
    ext: [usize; MAX_RANK],
    st: [[isize; N]; MAX_RANK],
    idx: [usize; MAX_RANK],
    cur: [isize; N],
    remaining: usize,
}

impl<const N: usize> Iterator for Offsets<N> {
    type Item = [isize; N];

    #[inline]
    fn next(&mut self) -> Option<[isize; N]> {
        if self.remaining == 0 {
            return None;
        }
        self.remaining -= 1;
        let item = self.cur;
        for ((i, &n), st) in self.idx.iter_mut().zip(&self.ext).zip(&self.st).rev() {
            *i += 1;
            if *i < n {
                for (c, &s) in self.cur.iter_mut().zip(st) {
                    *c = c.wrapping_add(s);
                }
                return Some(item);
            }
            // Roll this axis back to 0 (it had advanced n - 1 times).
            let back = n.wrapping_sub(1) as isize;
            for (c, &s) in self.cur.iter_mut().zip(st) {
                *c = c.wrapping_sub(s.wrapping_mul(back));
            }
            *i = 0;
        }
        Some(item)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.remaining, Some(self.remaining))
    }
}

/// A walk split into rows: `outer` yields the offsets at the start of each row, every row has
/// `len` elements and operand `i` advances by `step[i]` within a row.
#[derive(Clone, Debug)]
pub(crate) struct Rows<const N: usize> {
    pub(crate) outer: Offsets<N>,
    pub(crate) len: usize,
    pub(crate) step: [isize; N],
}

/// Builds the row walk of `shape`, where `stride(op, axis)` is operand `op`'s stride along
/// `axis` and `base[op]` its starting offset. `None` when the rank exceeds [`MAX_RANK`].
pub(crate) fn rows<const N: usize>(
    shape: &[usize],
    base: [isize; N],
    stride: impl Fn(usize, usize) -> isize,
) -> Option<Rows<N>> {
    let (mut ext, mut st) = coalesce(shape, &stride)?;
    let mut len = 1;
    let mut step = [0; N];
    if let (Some(e), Some(s)) = (ext.last_mut(), st.last_mut()) {
        len = *e;
        step = *s;
        *e = 1;
        *s = [0; N];
    }
    Some(Rows {
        outer: offsets_from(ext, st, base),
        len,
        step,
    })
}

/// Iterator over every index of `shape` (see [`rows`] for the arguments).
pub(crate) fn offsets<const N: usize>(
    shape: &[usize],
    base: [isize; N],
    stride: impl Fn(usize, usize) -> isize,
) -> Option<Offsets<N>> {
    let (ext, st) = coalesce(shape, &stride)?;
    Some(offsets_from(ext, st, base))
}

fn offsets_from<const N: usize>(
    ext: [usize; MAX_RANK],
    st: [[isize; N]; MAX_RANK],
    base: [isize; N],
) -> Offsets<N> {
    let remaining = ext.iter().fold(1usize, |p, &e| p.saturating_mul(e));
    Offsets {
        ext,
        st,
        idx: [0; MAX_RANK],
        cur: base,
        remaining,
    }
}

type Coalesced<const N: usize> = ([usize; MAX_RANK], [[isize; N]; MAX_RANK]);

/// Right-aligned extents and strides with unit axes dropped and mergeable axes merged. An empty
/// shape gives one element. A zero extent is kept, so the walk is empty.
fn coalesce<const N: usize>(
    shape: &[usize],
    stride: &impl Fn(usize, usize) -> isize,
) -> Option<Coalesced<N>> {
    if shape.len() > MAX_RANK {
        return None;
    }
    let mut ext = [1usize; MAX_RANK];
    let mut st = [[0isize; N]; MAX_RANK];
    // `top` is the slot of the outermost axis placed so far (MAX_RANK: none yet).
    let mut top = MAX_RANK;
    for (axis, &e) in shape.iter().enumerate().rev() {
        if e == 1 {
            continue;
        }
        let mut s = [0isize; N];
        for (op, v) in s.iter_mut().enumerate() {
            *v = stride(op, axis);
        }
        let merged = match (ext.get_mut(top), st.get(top)) {
            (Some(te), Some(ts))
                if e != 0
                    && *te != 0
                    && s.iter()
                        .zip(ts)
                        .all(|(&o, &i)| o == i.wrapping_mul(*te as isize)) =>
            {
                *te = te.saturating_mul(e);
                true
            }
            _ => false,
        };
        if !merged {
            top = top.wrapping_sub(1);
            if let (Some(te), Some(ts)) = (ext.get_mut(top), st.get_mut(top)) {
                *te = e;
                *ts = s;
            }
        }
    }
    Some((ext, st))
}

/// Operand stride `s[axis]` as a signed offset (0 when missing: a broken contract).
#[inline]
pub(crate) fn ustride(s: &[usize], axis: usize) -> isize {
    s.get(axis).map_or(0, |&v| v as isize)
}

/// Row-major contiguous strides of `shape` (`out[d]` for axis `d`; unused slots 0).
pub(crate) fn contiguous_strides(shape: &[usize]) -> [usize; MAX_RANK] {
    let mut out = [0usize; MAX_RANK];
    let mut acc = 1usize;
    for (o, &e) in out.iter_mut().zip(shape).rev() {
        *o = acc;
        acc = acc.saturating_mul(e);
    }
    out
}

/// Product of the extents (saturating: a product that does not fit is a broken contract).
#[inline]
pub(crate) fn numel(shape: &[usize]) -> usize {
    shape.iter().fold(1usize, |p, &e| p.saturating_mul(e))
}

/// Element at a signed offset, `None` when outside `x`.
#[inline]
pub(crate) fn at<T: Copy>(x: &[T], off: isize) -> Option<T> {
    usize::try_from(off).ok().and_then(|o| x.get(o)).copied()
}

/// `len` elements of `x` starting at a signed offset, `None` when outside `x`.
#[inline]
pub(crate) fn lane<T>(x: &[T], off: isize, len: usize) -> Option<&[T]> {
    let start = usize::try_from(off).ok()?;
    x.get(start..start.checked_add(len)?)
}

/// `len` elements of `x` from `start`, `None` when outside `x`.
#[inline]
pub(crate) fn sub<T>(x: &[T], start: usize, len: usize) -> Option<&[T]> {
    x.get(start..start.checked_add(len)?)
}

/// Mutable `len` elements of `x` from `start`, `None` when outside `x`.
#[inline]
pub(crate) fn sub_mut<T>(x: &mut [T], start: usize, len: usize) -> Option<&mut [T]> {
    x.get_mut(start..start.checked_add(len)?)
}

/// Strided source reads for one row: element `j` of the row is at `base + j * step`.
#[derive(Clone, Copy)]
pub(crate) enum Lane<'a, T> {
    /// `step == 1`: a plain slice.
    Slice(&'a [T]),
    /// `step == 0`: one value repeated.
    Splat(T),
    /// Any other step: read element by element.
    Strided(&'a [T], isize, isize),
}

impl<'a, T: Copy> Lane<'a, T> {
    /// The row of `len` elements of `x` at `base` with `step`; `None` when it starts or (for
    /// contiguous rows) ends outside `x`.
    #[inline]
    pub(crate) fn new(x: &'a [T], base: isize, step: isize, len: usize) -> Option<Self> {
        match step {
            1 => lane(x, base, len).map(Lane::Slice),
            0 => at(x, base).map(Lane::Splat),
            _ => Some(Lane::Strided(x, base, step)),
        }
    }

    /// Element `j` of the row.
    #[inline]
    pub(crate) fn get(&self, j: usize) -> Option<T> {
        match *self {
            Lane::Slice(s) => s.get(j).copied(),
            Lane::Splat(v) => Some(v),
            Lane::Strided(x, base, step) => at(x, base.wrapping_add(step.wrapping_mul(j as isize))),
        }
    }
}

/// Fills `out` from `x` read through a strided walk of `shape` (the shared body of broadcast,
/// transpose and slice). Stops early if a read falls outside `x`.
pub(crate) fn gather_strided<T: Copy>(
    x: &[T],
    base: isize,
    stride: impl Fn(usize) -> isize,
    out: &mut [T],
    shape: &[usize],
) {
    let Some(r) = rows(shape, [base], |_, axis| stride(axis)) else {
        return;
    };
    if r.len == 0 {
        return;
    }
    for (orow, [off]) in out.chunks_exact_mut(r.len).zip(r.outer) {
        let Some(src) = Lane::new(x, off, r.step[0], r.len) else {
            return;
        };
        match src {
            Lane::Slice(s) => orow.copy_from_slice(s),
            Lane::Splat(v) => orow.fill(v),
            Lane::Strided(..) => {
                for (j, o) in orow.iter_mut().enumerate() {
                    let Some(v) = src.get(j) else {
                        return;
                    };
                    *o = v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    fn collect<const N: usize>(it: Offsets<N>) -> Vec<[isize; N]> {
        it.collect()
    }

    #[test]
    fn offsets_walk_row_major() {
        let shape = [2, 3];
        let it = offsets(&shape, [0, 100], |op, axis| [[3, 1], [1, 2]][op][axis]).unwrap();
        let got: Vec<[isize; 2]> = collect(it);
        assert_eq!(
            got,
            [[0, 100], [1, 102], [2, 104], [3, 101], [4, 103], [5, 105]]
        );
    }

    #[test]
    fn coalesce_merges_contiguous_and_broadcast() {
        // Contiguous [2,3,4] merges into one row of 24.
        let s = contiguous_strides(&[2, 3, 4]);
        let r = rows(&[2, 3, 4], [0], |_, a| s[a] as isize).unwrap();
        assert_eq!((r.len, r.step, r.outer.count()), (24, [1], 1));
        // A scalar broadcast merges too.
        let r = rows(&[2, 3, 4], [0], |_, _| 0).unwrap();
        assert_eq!((r.len, r.step, r.outer.count()), (24, [0], 1));
        // Row broadcast [0, 1] over [5, 4] stays 5 rows of 4.
        let r = rows(&[5, 4], [0], |_, a| [0, 1][a]).unwrap();
        assert_eq!((r.len, r.step, r.outer.count()), (4, [1], 5));
        // Unit axes are dropped whatever their stride.
        let r = rows(&[1, 4, 1], [0], |_, a| [99, 1, 77][a]).unwrap();
        assert_eq!((r.len, r.step, r.outer.count()), (4, [1], 1));
    }

    #[test]
    fn empty_and_scalar_shapes() {
        let r = rows::<1>(&[], [7], |_, _| 0).unwrap();
        assert_eq!(r.len, 1);
        assert_eq!(r.outer.collect::<Vec<_>>(), [[7]]);
        let r = rows::<1>(&[3, 0, 2], [0], |_, _| 1).unwrap();
        assert_eq!(r.outer.count() * r.len, 0);
        assert!(rows::<1>(&[1; 9], [0], |_, _| 0).is_none());
    }

    #[test]
    fn negative_strides() {
        let got: Vec<[isize; 1]> = offsets(&[2, 3], [5], |_, a| [-3, -1][a]).unwrap().collect();
        assert_eq!(got, [[5], [4], [3], [2], [1], [0]]);
    }
}
