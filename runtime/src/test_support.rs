//! Test helpers: contract-violation counting, a deterministic generator, float comparison.

use std::cell::Cell;
use std::vec::Vec;

std::thread_local! {
    static VIOLATIONS: Cell<usize> = const { Cell::new(0) };
}

/// Called by `contract!` when a size contract does not hold.
pub(crate) fn violated() {
    VIOLATIONS.with(|v| v.set(v.get() + 1));
}

/// Runs `f` and returns its result with the number of contract violations it reported.
pub(crate) fn count_violations<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let before = VIOLATIONS.with(Cell::get);
    let r = f();
    (r, VIOLATIONS.with(Cell::get) - before)
}

/// Runs `f`, asserting it keeps every size contract.
#[track_caller]
pub(crate) fn ok<R>(f: impl FnOnce() -> R) -> R {
    let (r, n) = count_violations(f);
    assert_eq!(n, 0, "a valid call reported {n} contract violation(s)");
    r
}

/// Runs `f`, asserting it reports at least one contract violation (and did not panic).
#[track_caller]
pub(crate) fn violates<R>(f: impl FnOnce() -> R) -> R {
    let (r, n) = count_violations(f);
    assert!(n > 0, "an invalid call reported no contract violation");
    r
}

/// Small deterministic generator (xorshift64*), for test data only.
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [-1, 1).
    pub(crate) fn f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    pub(crate) fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f32()).collect()
    }

    pub(crate) fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

/// Asserts `got` and `want` agree elementwise within `tol` (absolute + relative); NaNs must match.
#[track_caller]
pub(crate) fn assert_close(got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if w.is_nan() {
            assert!(g.is_nan(), "[{i}]: got {g}, want NaN");
            continue;
        }
        let ok = g == w || (g - w).abs() <= tol * (1.0 + w.abs());
        assert!(
            ok,
            "[{i}]: got {g}, want {w} (tol {tol})\n got {got:?}\nwant {want:?}"
        );
    }
}

/// Row-major strides of `shape`.
pub(crate) fn strides_of(shape: &[usize]) -> Vec<usize> {
    let mut s = std::vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        s[d] = s[d + 1] * shape[d + 1];
    }
    s
}

/// All indices of `shape` in row-major order.
pub(crate) fn indices(shape: &[usize]) -> Vec<Vec<usize>> {
    let n: usize = shape.iter().product();
    (0..n)
        .map(|mut flat| {
            let mut idx = std::vec![0; shape.len()];
            for d in (0..shape.len()).rev() {
                idx[d] = flat % shape[d];
                flat /= shape[d];
            }
            idx
        })
        .collect()
}

/// Σ idx·stride.
pub(crate) fn dot_idx(idx: &[usize], strides: &[usize]) -> usize {
    idx.iter().zip(strides).map(|(i, s)| i * s).sum()
}
