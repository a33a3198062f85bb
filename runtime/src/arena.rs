//! Disjoint views of one pool.
//!
//! Generated code keeps every intermediate tensor in one scratch pool (`[T]`) at offsets the
//! memory planner fixed at compile time. Each fused op borrows its outputs mutably and its inputs
//! shared from that pool with [`split`]; [`view`] and [`view_mut`] borrow a single region.
//! Regions are `(offset, len)` pairs in elements.

/// The region `pool[off..off + len]`, or an empty slice if it does not lie inside `pool`.
#[inline]
pub fn view<T>(pool: &[T], off: usize, len: usize) -> &[T] {
    contract!(off.checked_add(len).is_some_and(|end| end <= pool.len()));
    match off.checked_add(len) {
        Some(end) => pool.get(off..end).unwrap_or(&[]),
        None => &[],
    }
}

/// The region `pool[off..off + len]` mutably, or an empty slice if it does not lie inside `pool`.
#[inline]
pub fn view_mut<T>(pool: &mut [T], off: usize, len: usize) -> &mut [T] {
    contract!(off.checked_add(len).is_some_and(|end| end <= pool.len()));
    match off.checked_add(len) {
        Some(end) => pool.get_mut(off..end).unwrap_or_default(),
        None => Default::default(),
    }
}

/// Borrows `M` output regions mutably and `N` input regions shared from one pool at once.
///
/// Contract: every region lies inside `pool`; outputs are pairwise disjoint and disjoint from
/// every input; inputs may overlap each other (they are shared borrows). Zero-length regions
/// overlap nothing.
///
/// A region that breaks the contract comes back empty (never a panic): outputs are taken in
/// array order, and one that is out of range or overlaps an output taken before it is empty;
/// then an input that is out of range or overlaps any output that was taken is empty.
///
/// ```
/// let mut pool = [0.0f32; 10];
/// let ([y], [a, b]) = blind_runtime::split(&mut pool, [(4, 2)], [(0, 4), (2, 2)]);
/// y[0] = a[0] + b[1];
/// ```
pub fn split<'a, T, const M: usize, const N: usize>(
    pool: &'a mut [T],
    outs: [(usize, usize); M],
    ins: [(usize, usize); N],
) -> ([&'a mut [T]; M], [&'a [T]; N]) {
    let pool_len = pool.len();
    let end_of = |(off, len): (usize, usize)| off.checked_add(len).filter(|&e| e <= pool_len);

    // Outputs taken, in array order; zero-length ones need no piece of the pool.
    let mut taken = [false; M];
    for (i, &region) in outs.iter().enumerate() {
        let ok = region.1 > 0
            && end_of(region).is_some()
            && outs
                .iter()
                .zip(&taken)
                .take(i)
                .all(|(&other, &t)| !t || disjoint(region, other));
        if let Some(t) = taken.get_mut(i) {
            *t = ok;
        }
    }
    let valid_in = |region: (usize, usize)| {
        region.1 > 0
            && end_of(region).is_some()
            && outs
                .iter()
                .zip(&taken)
                .all(|(&o, &t)| !t || disjoint(region, o))
    };
    contract!(
        outs.iter()
            .zip(&taken)
            .all(|(&o, &t)| t || (o.1 == 0 && o.0 <= pool_len))
            && ins
                .iter()
                .all(|&r| valid_in(r) || (r.1 == 0 && r.0 <= pool_len))
    );

    let mut out_views: [&'a mut [T]; M] = core::array::from_fn(|_| Default::default());
    let mut in_views: [&'a [T]; N] = core::array::from_fn(|_| &[][..]);

    // Walk the pool, cutting each output out; every input lies inside one gap between outputs.
    let mut rest: &'a mut [T] = pool;
    let mut cursor = 0usize;
    // Taken outputs in ascending offset (they are disjoint and non-empty, so offsets differ):
    // each round picks the lowest taken offset at or after the cursor. O(M²), M is tiny.
    for _ in 0..M {
        let next = outs
            .iter()
            .zip(&taken)
            .enumerate()
            .filter(|&(_, (r, &t))| t && r.0 >= cursor)
            .min_by_key(|&(_, (r, _))| r.0);
        let Some((i, &(off, len))) = next.map(|(i, (r, _))| (i, r)) else {
            break;
        };
        // Cannot fail for taken outputs (in range, disjoint, visited in offset order).
        let Some(gap_len) = off.checked_sub(cursor) else {
            break;
        };
        let Some((gap, tail)) = core::mem::take(&mut rest).split_at_mut_checked(gap_len) else {
            break;
        };
        let Some((region, tail)) = tail.split_at_mut_checked(len) else {
            break;
        };
        fill_inputs(gap, cursor, &ins, &valid_in, &mut in_views);
        if let Some(v) = out_views.get_mut(i) {
            *v = region;
        }
        rest = tail;
        cursor = off + len;
    }
    fill_inputs(rest, cursor, &ins, &valid_in, &mut in_views);
    (out_views, in_views)
}

/// Whether two non-empty regions share no element (an empty region overlaps nothing).
#[inline]
fn disjoint(a: (usize, usize), b: (usize, usize)) -> bool {
    a.1 == 0 || b.1 == 0 || a.0.saturating_add(a.1) <= b.0 || b.0.saturating_add(b.1) <= a.0
}

/// Hands every valid input that lies inside `gap` (which starts at pool offset `start`) its view.
fn fill_inputs<'a, T, const N: usize>(
    gap: &'a [T],
    start: usize,
    ins: &[(usize, usize); N],
    valid: &impl Fn((usize, usize)) -> bool,
    views: &mut [&'a [T]; N],
) {
    for (&(off, len), v) in ins.iter().zip(views.iter_mut()) {
        if !valid((off, len)) {
            continue;
        }
        if let Some(rel) = off.checked_sub(start)
            && let Some(s) = rel.checked_add(len).and_then(|e| gap.get(rel..e))
        {
            *v = s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{ok, violates};

    fn pool() -> [u32; 16] {
        core::array::from_fn(|i| i as u32)
    }

    #[test]
    fn view_in_and_out_of_range() {
        let mut p = pool();
        assert_eq!(ok(|| view(&p, 3, 2)), &[3, 4]);
        assert_eq!(ok(|| view(&p, 16, 0)), &[] as &[u32]);
        assert!(violates(|| view(&p, 15, 2)).is_empty());
        assert!(violates(|| view(&p, usize::MAX, 2)).is_empty());
        ok(|| view_mut(&mut p, 0, 2)).copy_from_slice(&[7, 8]);
        assert_eq!(&p[..3], &[7, 8, 2]);
        assert!(violates(|| view_mut(&mut p, 10, 7)).is_empty());
        assert!(violates(|| view_mut(&mut p, 1, usize::MAX)).is_empty());
    }

    #[test]
    fn split_any_order_and_adjacent() {
        let mut p = pool();
        let ([a, b, c], [x, y]) = ok(|| split(&mut p, [(10, 3), (2, 2), (4, 1)], [(0, 2), (5, 5)]));
        assert_eq!((&*a, &*b, &*c), (&[10, 11, 12][..], &[2, 3][..], &[4][..]));
        assert_eq!((x, y), (&[0, 1][..], &[5, 6, 7, 8, 9][..]));
        a[0] = 100;
        b[1] = 200;
        c[0] = 300;
        assert_eq!((p[10], p[3], p[4]), (100, 200, 300));
    }

    #[test]
    fn split_inputs_may_overlap_and_trail() {
        let mut p = pool();
        let ([o], [a, b, c, d]) = ok(|| split(&mut p, [(4, 4)], [(0, 4), (1, 2), (8, 8), (0, 4)]));
        assert_eq!(o, &[4, 5, 6, 7]);
        assert_eq!(
            (a, b, c, d),
            (
                &[0, 1, 2, 3][..],
                &[1, 2][..],
                &p_tail()[..],
                &[0, 1, 2, 3][..]
            )
        );
    }

    fn p_tail() -> [u32; 8] {
        core::array::from_fn(|i| 8 + i as u32)
    }

    #[test]
    fn split_whole_pool_and_empty_regions() {
        let mut p = pool();
        let ([o, e], [i]) = ok(|| split(&mut p, [(0, 16), (5, 0)], [(16, 0)]));
        assert_eq!(o.len(), 16);
        assert!(e.is_empty() && i.is_empty());
        // No regions at all.
        let ([], []) = ok(|| split::<u32, 0, 0>(&mut p, [], []));
        // An empty output inside an input splits nothing.
        let ([e], [i]) = ok(|| split(&mut p, [(3, 0)], [(0, 8)]));
        assert!(e.is_empty());
        assert_eq!(i.len(), 8);
    }

    #[test]
    fn split_violations_give_empty_regions() {
        let mut p = pool();
        // Overlapping outputs: the later one in array order is refused.
        let ([a, b], [x]) = violates(|| split(&mut p, [(0, 4), (3, 2)], [(8, 2)]));
        assert_eq!((a.len(), b.len(), x), (4, 0, &[8, 9][..]));
        // Identical outputs.
        let ([a, b], []) = violates(|| split(&mut p, [(2, 2), (2, 2)], []));
        assert_eq!((a.len(), b.len()), (2, 0));
        // An input overlapping an output.
        let ([a], [x, y]) = violates(|| split(&mut p, [(4, 4)], [(6, 4), (0, 4)]));
        assert_eq!((a.len(), x.len(), y.len()), (4, 0, 4));
        // Out of range, including overflow.
        let ([a, b], [x, y]) = violates(|| {
            split(
                &mut p,
                [(14, 3), (usize::MAX, 2)],
                [(0, 17), (usize::MAX, 1)],
            )
        });
        assert!(a.is_empty() && b.is_empty() && x.is_empty() && y.is_empty());
        // A refused output frees its inputs: they overlap nothing that was handed out.
        let ([a, b], [x]) = violates(|| split(&mut p, [(0, 8), (4, 8)], [(8, 4)]));
        assert_eq!((a.len(), b.len(), x), (8, 0, &[8, 9, 10, 11][..]));
        // An empty pool.
        let ([a], [x]) = violates(|| split::<u32, 1, 1>(&mut [], [(0, 1)], [(0, 1)]));
        assert!(a.is_empty() && x.is_empty());
    }

    #[test]
    fn split_exhaustive_small() {
        // Every pair of outputs and one input over a pool of 6: the views handed out are what the
        // regions name, and exactly the contract-breaking ones come back empty.
        let regions: std::vec::Vec<(usize, usize)> =
            (0..=7).flat_map(|o| (0..=3).map(move |l| (o, l))).collect();
        for &r0 in &regions {
            for &r1 in &regions {
                for &ri in &regions {
                    let mut p: [u8; 6] = core::array::from_fn(|i| i as u8);
                    let inside = |r: (usize, usize)| r.0 + r.1 <= 6;
                    let ov = |a: (usize, usize), b: (usize, usize)| !disjoint(a, b);
                    let t0 = r0.1 > 0 && inside(r0);
                    let t1 = r1.1 > 0 && inside(r1) && !(t0 && ov(r0, r1));
                    let ti = ri.1 > 0 && inside(ri) && !(t0 && ov(ri, r0)) && !(t1 && ov(ri, r1));
                    let ([a, b], [x]) =
                        crate::test_support::count_violations(|| split(&mut p, [r0, r1], [ri])).0;
                    let want = |t: bool, r: (usize, usize)| -> std::vec::Vec<u8> {
                        if t {
                            (r.0..r.0 + r.1).map(|v| v as u8).collect()
                        } else {
                            std::vec![]
                        }
                    };
                    assert_eq!(&*a, &want(t0, r0)[..], "{r0:?} {r1:?} {ri:?}");
                    assert_eq!(&*b, &want(t1, r1)[..], "{r0:?} {r1:?} {ri:?}");
                    assert_eq!(x, &want(ti, ri)[..], "{r0:?} {r1:?} {ri:?}");
                }
            }
        }
    }
}
