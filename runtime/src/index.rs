//! Data movement, generic over the element type: copy, gather, concat, transpose, slice, expand.
//!
//! Shapes are row-major with rank ≤ [`crate::MAX_RANK`]; inputs described by a shape are
//! contiguous unless strides are passed.

use crate::strided::{self, contiguous_strides, gather_strided, numel, sub, sub_mut, ustride};

/// `out = x` (ONNX `Identity`, `Reshape`, `Flatten`, `Squeeze`, `Unsqueeze` when a copy is
/// needed). Contract: `out.len() == x.len()` (otherwise the shorter length is copied).
pub fn copy<T: Copy>(x: &[T], out: &mut [T]) {
    contract!(out.len() == x.len());
    let n = x.len().min(out.len());
    if let (Some(o), Some(i)) = (out.get_mut(..n), x.get(..n)) {
        o.copy_from_slice(i);
    }
}

/// ONNX `Gather` along the middle axis: `data` is `[outer, axis_len, inner]`, `out` is
/// `[outer, indices.len(), inner]` with `out[o][j][..] = data[o][indices[j]][..]`.
///
/// A negative index counts from the end (`idx + axis_len`). An index still outside
/// `0..axis_len` (which ONNX makes an error and onnxruntime rejects at run time) writes
/// `T::default()` for that row: a model whose indices are computed at run time cannot crash the
/// firmware.
///
/// Contract: `data.len() == outer·axis_len·inner`, `out.len() == outer·indices.len()·inner`.
pub fn gather<T: Copy + Default>(
    data: &[T],
    indices: &[i64],
    out: &mut [T],
    outer: usize,
    axis_len: usize,
    inner: usize,
) {
    let n = indices.len();
    contract!(
        data.len() == outer.saturating_mul(axis_len).saturating_mul(inner)
            && out.len() == outer.saturating_mul(n).saturating_mul(inner)
    );
    let (Some(oslab), Some(dslab)) = (n.checked_mul(inner), axis_len.checked_mul(inner)) else {
        return;
    };
    if oslab == 0 {
        return;
    }
    for (o, os) in out.chunks_exact_mut(oslab).take(outer).enumerate() {
        let src = o
            .checked_mul(dslab)
            .and_then(|start| sub(data, start, dslab));
        for (row, &idx) in os.chunks_exact_mut(inner).zip(indices) {
            match src.and_then(|s| table_row(s, idx, axis_len, inner)) {
                Some(s) => row.copy_from_slice(s),
                None => row.fill(T::default()),
            }
        }
    }
}

/// `out[r][..] = x[r][..] + table[indices[r]][..]` for `[rows, d]` operands, `rows =
/// indices.len()`: a [`gather`] of rows of a `[vocab, d]` table (axis 0) and the `Add` that
/// reads it, in one pass. An index is resolved as in [`gather`]; a row it does not find adds
/// `0.0` (what `Add` of the zeros [`gather`] writes gives). Each element is the one addition
/// `x + t` of the pair.
///
/// Contract: `x.len() == out.len() == rows·d`, `table.len() == vocab·d`.
pub fn gather_add(
    x: &[f32],
    table: &[f32],
    indices: &[i64],
    out: &mut [f32],
    vocab: usize,
    d: usize,
) {
    let rows = indices.len();
    contract!(
        x.len() == rows.saturating_mul(d)
            && out.len() == x.len()
            && table.len() == vocab.saturating_mul(d)
    );
    if d == 0 {
        return;
    }
    for ((o, xr), &idx) in out.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(indices) {
        match table_row(table, idx, vocab, d) {
            Some(t) => {
                for ((o, &a), &b) in o.iter_mut().zip(xr).zip(t) {
                    *o = a + b;
                }
            }
            None => {
                for (o, &a) in o.iter_mut().zip(xr) {
                    *o = a + 0.0;
                }
            }
        }
    }
}

/// [`gather_add`] with `x` in `out`: `out[r][..] += table[indices[r]][..]`.
///
/// Contract: `out.len() == indices.len()·d`, `table.len() == vocab·d`.
pub fn gather_add_inplace(table: &[f32], indices: &[i64], out: &mut [f32], vocab: usize, d: usize) {
    contract!(
        out.len() == indices.len().saturating_mul(d) && table.len() == vocab.saturating_mul(d)
    );
    if d == 0 {
        return;
    }
    for (o, &idx) in out.chunks_exact_mut(d).zip(indices) {
        match table_row(table, idx, vocab, d) {
            Some(t) => {
                for (o, &b) in o.iter_mut().zip(t) {
                    *o += b;
                }
            }
            None => {
                for o in o.iter_mut() {
                    *o += 0.0;
                }
            }
        }
    }
}

/// Row `idx` of a `[vocab, d]` table, a negative index counting from the end; `None` outside
/// (or when `table` is shorter than its shape).
#[inline(always)]
fn table_row<T>(table: &[T], idx: i64, vocab: usize, d: usize) -> Option<&[T]> {
    let len = i64::try_from(vocab).unwrap_or(i64::MAX);
    let r = if idx < 0 { idx.wrapping_add(len) } else { idx };
    usize::try_from(r)
        .ok()
        .filter(|&r| r < vocab)
        .and_then(|r| sub(table, r * d, d))
}

/// ONNX `Concat`: part `i` is `[outer, part_widths[i]]` (its extent along the axis times the
/// inner size), `out` is `[outer, Σ part_widths]` with the parts side by side in each row.
///
/// Contract: `parts.len() == part_widths.len()`, `parts[i].len() == outer·part_widths[i]`,
/// `out.len() == outer·Σ part_widths`.
pub fn concat<T: Copy>(parts: &[&[T]], part_widths: &[usize], outer: usize, out: &mut [T]) {
    let total = part_widths
        .iter()
        .try_fold(0usize, |acc, &w| acc.checked_add(w));
    contract!(
        parts.len() == part_widths.len()
            && parts
                .iter()
                .zip(part_widths)
                .all(|(p, &w)| p.len() == outer.saturating_mul(w))
            && total.is_some_and(|t| out.len() == outer.saturating_mul(t))
    );
    let Some(total) = total.filter(|&t| t > 0) else {
        return;
    };
    for (o, row) in out.chunks_exact_mut(total).take(outer).enumerate() {
        let mut col = 0;
        for (part, &w) in parts.iter().zip(part_widths) {
            let src = o.checked_mul(w).and_then(|start| sub(part, start, w));
            let (Some(src), Some(dst)) = (src, sub_mut(row, col, w)) else {
                return;
            };
            dst.copy_from_slice(src);
            col += w;
        }
    }
}

/// ONNX `Transpose`: `x` is contiguous with `in_shape`; `out` has shape
/// `[in_shape[perm[0]], …, in_shape[perm[r-1]]]` and `out[i…] = x[j…]` with `j[perm[d]] = i[d]`.
///
/// Contract: `perm` is a permutation of `0..in_shape.len()`, rank ≤ 8,
/// `x.len() == out.len() == Π in_shape`.
pub fn transpose<T: Copy>(x: &[T], in_shape: &[usize], perm: &[usize], out: &mut [T]) {
    let rank = in_shape.len();
    let is_perm =
        perm.len() == rank && (0..rank).all(|d| perm.iter().filter(|&&p| p == d).count() == 1);
    contract!(
        rank <= strided::MAX_RANK
            && is_perm
            && x.len() == numel(in_shape)
            && out.len() == numel(in_shape)
    );
    if rank > strided::MAX_RANK || perm.len() != rank {
        return;
    }
    let in_strides = contiguous_strides(in_shape);
    let mut out_shape = [0usize; strided::MAX_RANK];
    let mut strides = [0usize; strided::MAX_RANK];
    for ((os, st), &p) in out_shape.iter_mut().zip(strides.iter_mut()).zip(perm) {
        *os = in_shape.get(p).copied().unwrap_or(0);
        *st = in_strides.get(p).copied().unwrap_or(0);
    }
    let out_shape = out_shape.get(..rank).unwrap_or_default();
    gather_strided(x, 0, |axis| ustride(&strides, axis), out, out_shape);
}

/// ONNX `Slice` with normalised parameters: `x` is contiguous with `in_shape`, and
/// `out[i…] = x[starts[d] + i[d]·steps[d] …]` for every index `i` of `out_shape`. The compiler
/// has already clamped `starts` and computed `out_shape`; a negative step walks backwards.
///
/// Contract: all slices have length `in_shape.len()` (rank ≤ 8), `out.len() == Π out_shape`,
/// and on every axis with `out_shape[d] > 0` both `starts[d]` and
/// `starts[d] + (out_shape[d] − 1)·steps[d]` lie in `0..in_shape[d]`.
pub fn slice<T: Copy>(
    x: &[T],
    in_shape: &[usize],
    starts: &[usize],
    steps: &[isize],
    out_shape: &[usize],
    out: &mut [T],
) {
    let rank = in_shape.len();
    let in_range = |d: usize| {
        let (Some(&n), Some(&s), Some(&st), Some(&e)) = (
            in_shape.get(d),
            starts.get(d),
            steps.get(d),
            out_shape.get(d),
        ) else {
            return false;
        };
        if e == 0 {
            return true;
        }
        let last = (e as i128 - 1)
            .saturating_mul(st as i128)
            .saturating_add(s as i128);
        s < n && (0..n as i128).contains(&last)
    };
    contract!(
        rank <= strided::MAX_RANK
            && starts.len() == rank
            && steps.len() == rank
            && out_shape.len() == rank
            && x.len() == numel(in_shape)
            && out.len() == numel(out_shape)
            && (0..rank).all(in_range)
    );
    if rank > strided::MAX_RANK {
        return;
    }
    let in_strides = contiguous_strides(in_shape);
    let base = in_strides
        .iter()
        .zip(starts)
        .fold(0isize, |acc, (&st, &s)| {
            acc.wrapping_add((st as isize).wrapping_mul(s as isize))
        });
    let stride = |axis: usize| {
        let st = in_strides.get(axis).map_or(0, |&v| v as isize);
        steps.get(axis).map_or(0, |&v| v.wrapping_mul(st))
    };
    gather_strided(x, base, stride, out, out_shape);
}

/// ONNX `Expand` (and any strided read into a contiguous output): `out` has `shape`, and
/// `out[i…] = x[Σ i[d]·x_strides[d]]` (stride 0 broadcasts).
///
/// Contract: `x_strides.len() == shape.len()` (rank ≤ 8), `out.len() == Π shape`, and every
/// offset the strides reach lies inside `x`.
pub fn broadcast<T: Copy>(x: &[T], x_strides: &[usize], out: &mut [T], shape: &[usize]) {
    contract!(
        shape.len() <= strided::MAX_RANK
            && x_strides.len() == shape.len()
            && out.len() == numel(shape)
            && (shape.contains(&0)
                || shape.iter().zip(x_strides).fold(0usize, |a, (&e, &s)| a
                    .saturating_add((e - 1).saturating_mul(s)))
                    < x.len())
    );
    gather_strided(x, 0, |axis| ustride(x_strides, axis), out, shape);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{dot_idx, indices, ok, strides_of, violates};
    use std::vec;
    use std::vec::Vec;

    fn iota(n: usize) -> Vec<i32> {
        (0..n as i32).collect()
    }

    #[test]
    fn copy_exact_and_short() {
        let mut out = [0; 4];
        ok(|| copy(&[1, 2, 3, 4], &mut out));
        assert_eq!(out, [1, 2, 3, 4]);
        violates(|| copy(&[9, 9], &mut out));
        assert_eq!(out, [9, 9, 3, 4]);
        violates(|| copy(&[7, 7, 7, 7, 7], &mut out));
        assert_eq!(out, [7; 4]);
    }

    /// Each row is `x + table[idx]` (an index outside the table adds `0.0`), bit for bit as
    /// `gather` followed by the addition; in place the same.
    #[test]
    fn gather_add_equals_gather_then_add() {
        let (vocab, d) = (5, 19);
        let table: Vec<f32> = (0..vocab * d)
            .map(|i| (i as f32 * 0.37).sin() * 3.0)
            .collect();
        let idx = [4i64, -1, 0, 7, -6, 2];
        let rows = idx.len();
        let mut x: Vec<f32> = (0..rows * d).map(|i| (i as f32 * 0.11).cos()).collect();
        x[d] = -0.0;
        let mut g = vec![0.0f32; rows * d];
        ok(|| gather(&table, &idx, &mut g, 1, vocab, d));
        let want: Vec<u32> = x.iter().zip(&g).map(|(a, b)| (a + b).to_bits()).collect();
        let mut out = vec![f32::NAN; rows * d];
        ok(|| gather_add(&x, &table, &idx, &mut out, vocab, d));
        assert_eq!(out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        let mut io = x.clone();
        ok(|| gather_add_inplace(&table, &idx, &mut io, vocab, d));
        assert_eq!(io.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        // -0 + 0 is +0 for the row an index misses, as the addition of gather's zero.
        let miss = 3 * d;
        let mut z = x.clone();
        z[miss] = -0.0;
        ok(|| gather_add_inplace(&table, &idx, &mut z, vocab, d));
        assert_eq!(z[miss].to_bits(), 0.0f32.to_bits());
        violates(|| gather_add(&x[1..], &table, &idx, &mut out, vocab, d));
        violates(|| gather_add_inplace(&table[1..], &idx, &mut io, vocab, d));
    }

    #[test]
    fn gather_wraps_and_defaults() {
        // data [2, 3, 2]
        let data = iota(12);
        let idx = [2, -1, 0, 3, -4, -3];
        let mut out = vec![-1; 2 * idx.len() * 2];
        ok(|| gather(&data, &idx, &mut out, 2, 3, 2));
        assert_eq!(
            out,
            [
                4, 5, 4, 5, 0, 1, 0, 0, 0, 0, 0, 1, 10, 11, 10, 11, 6, 7, 0, 0, 0, 0, 6, 7
            ]
        );
        // Embedding lookup: outer 1, inner = width.
        let table = [0.0f32, 0.5, 1.0, 1.5, 2.0, 2.5];
        let mut e = [9.0f32; 4];
        ok(|| gather(&table, &[2, i64::MIN], &mut e, 1, 3, 2));
        assert_eq!(e, [2.0, 2.5, 0.0, 0.0]);
        // Scalar-like inner 1, empty indices.
        let mut none: [i32; 0] = [];
        ok(|| gather(&data, &[], &mut none, 2, 6, 1));
    }

    #[test]
    fn concat_rows() {
        let a = [1, 2, 3, 4]; // [2, 2]
        let b = [5, 6]; // [2, 1]
        let c: [i32; 0] = []; // [2, 0]
        let mut out = [0; 6];
        ok(|| concat(&[&a, &b, &c], &[2, 1, 0], 2, &mut out));
        assert_eq!(out, [1, 2, 5, 3, 4, 6]);
        ok(|| concat::<i32>(&[], &[], 3, &mut []));
    }

    fn naive_transpose(x: &[i32], shape: &[usize], perm: &[usize]) -> Vec<i32> {
        let out_shape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
        let s = strides_of(shape);
        indices(&out_shape)
            .iter()
            .map(|i| {
                let mut j = vec![0; shape.len()];
                for d in 0..perm.len() {
                    j[perm[d]] = i[d];
                }
                x[dot_idx(&j, &s)]
            })
            .collect()
    }

    #[test]
    fn transpose_all_perms() {
        let shapes: [&[usize]; 5] = [&[], &[5], &[2, 3], &[2, 3, 4], &[2, 1, 3, 2]];
        for shape in shapes {
            let n: usize = shape.iter().product();
            let x = iota(n);
            // Every permutation of the axes (Heap's algorithm, iteratively).
            let r = shape.len();
            let mut perm: Vec<usize> = (0..r).collect();
            let mut c = vec![0; r];
            let check = |perm: &[usize]| {
                let mut out = vec![-1; n];
                ok(|| transpose(&x, shape, perm, &mut out));
                assert_eq!(out, naive_transpose(&x, shape, perm), "{shape:?} {perm:?}");
            };
            check(&perm);
            let mut i = 0;
            while i < r {
                if c[i] < i {
                    if i % 2 == 0 {
                        perm.swap(0, i)
                    } else {
                        perm.swap(c[i], i)
                    }
                    check(&perm);
                    c[i] += 1;
                    i = 0;
                } else {
                    c[i] = 0;
                    i += 1;
                }
            }
        }
        // Attention's [B, L, H, d] → [B, H, L, d].
        let x = iota(2 * 3 * 4 * 5);
        let mut out = vec![0; x.len()];
        transpose(&x, &[2, 3, 4, 5], &[0, 2, 1, 3], &mut out);
        assert_eq!(out, naive_transpose(&x, &[2, 3, 4, 5], &[0, 2, 1, 3]));
    }

    #[test]
    fn slice_steps_positive_and_negative() {
        let x = iota(24); // [2, 3, 4]
        let shape = [2, 3, 4];
        let s = strides_of(&shape);
        let cases: [([usize; 3], [isize; 3], [usize; 3]); 6] = [
            ([0, 0, 0], [1, 1, 1], [2, 3, 4]),
            ([1, 0, 1], [1, 2, 2], [1, 2, 2]),
            ([0, 2, 3], [1, -1, -1], [2, 3, 4]),
            ([1, 2, 3], [-1, -2, -3], [2, 2, 2]),
            ([0, 1, 0], [1, 1, 1], [2, 0, 4]),
            ([1, 1, 2], [5, 7, 9], [1, 1, 1]),
        ];
        for (starts, steps, out_shape) in cases {
            let want: Vec<i32> = indices(&out_shape)
                .iter()
                .map(|i| {
                    let j: Vec<usize> = (0..3)
                        .map(|d| (starts[d] as isize + i[d] as isize * steps[d]) as usize)
                        .collect();
                    x[dot_idx(&j, &s)]
                })
                .collect();
            let mut out = vec![-1; want.len()];
            ok(|| slice(&x, &shape, &starts, &steps, &out_shape, &mut out));
            assert_eq!(out, want, "{starts:?} {steps:?} {out_shape:?}");
        }
    }

    #[test]
    fn broadcast_expand() {
        let mut out = [0; 6];
        ok(|| broadcast(&[1, 2, 3], &[0, 1], &mut out, &[2, 3]));
        assert_eq!(out, [1, 2, 3, 1, 2, 3]);
        ok(|| broadcast(&[1, 2], &[1, 0], &mut out, &[2, 3]));
        assert_eq!(out, [1, 1, 1, 2, 2, 2]);
        ok(|| broadcast(&[7], &[0, 0], &mut out, &[2, 3]));
        assert_eq!(out, [7; 6]);
        let mut one = [0];
        ok(|| broadcast(&[4], &[], &mut one, &[]));
        assert_eq!(one, [4]);
    }

    #[test]
    fn short_slices_do_not_panic() {
        let x = iota(12);
        let mut out = [0; 12];
        violates(|| gather(&x[..5], &[0, 1, 2], &mut out[..6], 2, 3, 1));
        violates(|| gather(&x, &[0, 1], &mut out[..3], 2, 3, 2));
        violates(|| gather(&x, &[0], &mut out, usize::MAX, usize::MAX, 2));
        violates(|| gather(&x, &[0], &mut out, 1, 0, 2));
        violates(|| concat(&[&x[..3], &x], &[2, 2], 3, &mut out));
        violates(|| concat(&[&x], &[4, 4], 3, &mut out));
        violates(|| concat(&[&x, &x], &[usize::MAX, 2], 3, &mut out));
        violates(|| transpose(&x[..4], &[3, 4], &[1, 0], &mut out));
        violates(|| transpose(&x, &[3, 4], &[1, 1], &mut out));
        violates(|| transpose(&x, &[3, 4], &[5, 0], &mut out));
        violates(|| transpose(&x, &[3, 4], &[0], &mut out));
        violates(|| transpose(&x, &[1; 9], &[0; 9], &mut out));
        violates(|| slice(&x, &[3, 4], &[2, 3], &[1, 1], &[2, 2], &mut out[..4]));
        violates(|| slice(&x, &[3, 4], &[0, 0], &[-1, 1], &[2, 2], &mut out[..4]));
        violates(|| slice(&x[..2], &[3, 4], &[0, 0], &[1, 1], &[3, 4], &mut out));
        violates(|| slice(&x, &[3, 4], &[0], &[1, 1], &[3, 4], &mut out));
        violates(|| {
            slice(
                &x,
                &[3, 4],
                &[0, usize::MAX],
                &[isize::MIN, 1],
                &[3, 4],
                &mut out,
            )
        });
        violates(|| broadcast(&x[..2], &[4, 1], &mut out, &[3, 4]));
        violates(|| broadcast(&x, &[4], &mut out, &[3, 4]));
        violates(|| broadcast(&x, &[usize::MAX, usize::MAX], &mut out, &[3, 4]));
    }
}
