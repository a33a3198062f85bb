//! Register-blocked matrix products: a GEMM on pre-packed `B` with a fused epilogue
//! ([`gemm_packed`]), and the strided engine behind [`crate::linalg`] and [`crate::attention()`].
//!
//! # Numerics
//!
//! Every output element is `Σ_k a[i][k]·b[k][j]`, accumulated from `+0.0` in ascending `k`,
//! each term added by [`mul_acc`]: one fused multiply-add (`a·b + acc`, rounded once) on builds
//! whose target has FMA ([`FUSED`]: x86-64 with the `fma` feature, which AVX2 and AVX-512
//! builds for current cores have), a multiply then an add elsewhere. No reassociation. The
//! epilogue then applies, in this order: `+ bias[j]`, the activation, `+ residual[i][j]`,
//! `+ out[i][j]` (with `accumulate`) — the order of the unfused `MatMul → Add → act → Add`.
//! Tiling, vector width and the target's SIMD change only which elements are computed
//! together, never any element's sequence of operations, so results are bit-identical run after
//! run and bit-identical to [`gemm_packed_portable`] (the plain reference loops on
//! [`mul_acc`], always compiled and tested). Builds with and without FMA differ in the last
//! bits; each is deterministic.
//!
//! The fused path uses the `core::arch` FMA intrinsics (AVX-512F, or AVX + FMA on 256-bit
//! halves) and the scalar FMA for [`mul_acc`], compiled only when the build enables those
//! features; the tests check [`mul_acc`] against the correctly rounded `libm::fmaf`.
//! Stable Rust has no portable vector FMA in `core`, and LLVM does not contract a separate
//! multiply and add on its own.
//!
//! # Packed `B`
//!
//! [`pack_b`] stores `b [k][n]` as `⌈n / NR⌉` column panels of [`NR`] = 16 columns; panel `p`
//! holds `b[kk][p·NR + j]` at `p·NR·k + kk·NR + j`, zero where `p·NR + j ≥ n`. The layout does
//! not depend on target features (the compiler packs on the host, the firmware reads it).
//!
//! # The kernel
//!
//! An `R × NR` tile of accumulators (`R ≤` [`MR`] rows, chosen from the compile-time target
//! features) is held in registers over the whole `k` loop, reading one packed row of `B` and `R`
//! values of `A` per step; fixed-size arrays let LLVM vectorise it for whatever SIMD the build
//! enables (SSE2, AVX2, AVX-512, NEON). Rows are split into
//! balanced tiles of at most [`MR`] rows (37 rows at `MR = 8` run as 8 + 8 + 7 + 7 + 7). With
//! AVX-512 a tile covers two panels (`R × 2·NR`, the last panel alone when their count is odd):
//! each value of `A` is then broadcast once for two multiply-adds, which a core with two
//! 512-bit FMA units needs to keep both busy. A full two-panel tile whose epilogue has no
//! activation (every tile of [`gemm_packed`] but a residual product with an activation) runs
//! as one function on `core::arch` AVX-512 intrinsics: the accumulators stay in registers from
//! the first step to the store, and the bounds are checked once for all the full panel pairs
//! a row tile meets (as the AVX2 tiles below), not once per tile. Its operations are those of
//! the generic tile, in their order. AVX2 + FMA builds without AVX-512 have the same
//! for one full panel (`R × NR` in two 256-bit halves, six rows: twelve accumulators; two
//! panels at three rows were slower on an AMD Zen core).
//! `k` is blocked by 256 (not in the one-function tiles, whose accumulators stay in
//! registers). `A` is read in place, never packed (its `R` rows, sixteen values of each per
//! block of steps): at the BLInD sizes a tile meets only a few panels, and packing cost more
//! than it saved. When `B` is larger than 24 KiB and there are several row tiles, the
//! panels are taken in blocks of at most that size, every row tile passing over one block
//! before the next, so that the block stays in the L1 data cache.

use crate::elementwise::UnOp;
use crate::strided::{sub, sub_mut};

/// Columns per packed panel of `B` (part of the packed format; independent of the target).
pub const NR: usize = 16;

/// Whether [`gemm_packed`] runs two panels per register tile: with AVX-512 (32 registers hold
/// `2·MR` accumulators), where a cycle can issue two 16-lane multiply-adds and one panel's
/// tile spends a load of `A` per multiply-add.
const TWO_PANELS: bool = cfg!(all(target_arch = "x86_64", target_feature = "avx512f"));

/// Depth of one `k` block (the strided path packs `B` panels of `NR·KC` floats on the stack).
const KC: usize = 256;

/// The `k` block for `k ≤ KC_SMALL`: smaller stack buffers, which are zeroed on every call.
const KC_SMALL: usize = 64;

/// Largest tile height any path uses (kernels exist for 1..=MAX_MR rows).
const MAX_MR: usize = 12;

/// Rows per register tile on this target, chosen from the compile-time target features:
/// 8 with AVX-512 (32 vector registers of 16 lanes: 16 accumulators for the two-panel tiles of
/// [`gemm_packed`], 8 elsewhere; at 10 rows LLVM unrolls the generic two-panel loop by two,
/// hoists its twenty broadcasts and spills accumulators to the stack on every step, which made
/// the products 1.5–2.8× slower on an AMD Zen 5 core; the intrinsics tile keeps them in
/// registers, see `ONE_TILE_MR`), 6 with AVX/AVX2 and on
/// AArch64 NEON (16 ymm: 12 accumulators; 32 q registers: 24), 2 otherwise (SSE2: 8 of 16
/// xmm registers hold the accumulators).
pub const MR: usize = if cfg!(target_feature = "avx512f") {
    8
} else if cfg!(any(
    target_feature = "avx2",
    target_feature = "avx",
    all(target_arch = "aarch64", target_feature = "neon")
)) {
    6
} else {
    2
};

/// Activation fused into a GEMM epilogue (applied after the bias). Each is computed exactly as
/// the corresponding [`UnOp`] (`Silu` as `x · sigmoid(x)`), so fusing changes no bit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Act {
    /// Identity.
    #[default]
    None,
    /// [`UnOp::Relu`].
    Relu,
    /// [`UnOp::Gelu`] (exact, erf).
    Gelu,
    /// [`UnOp::GeluTanh`].
    GeluTanh,
    /// [`UnOp::Sigmoid`].
    Sigmoid,
    /// [`UnOp::Tanh`].
    Tanh,
    /// `x · sigmoid(x)` (ONNX `Mul(x, Sigmoid(x))`).
    Silu,
}

impl Act {
    /// Applies the activation to every element of `x`.
    #[inline]
    pub fn apply_slice(self, x: &mut [f32]) {
        let op = match self {
            Act::None => return,
            Act::Relu => UnOp::Relu,
            Act::Gelu => UnOp::Gelu,
            Act::GeluTanh => UnOp::GeluTanh,
            Act::Sigmoid => UnOp::Sigmoid,
            Act::Tanh => UnOp::Tanh,
            Act::Silu => {
                for v in x.iter_mut() {
                    *v = *v * UnOp::Sigmoid.apply(*v);
                }
                return;
            }
        };
        crate::elementwise::unary_inplace(op, x);
    }
}

/// What [`gemm_packed`] does with each dot product before storing it (see the module docs for
/// the order).
#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue<'a> {
    /// `[n]`, added to every row.
    pub bias: Option<&'a [f32]>,
    /// Activation, after the bias.
    pub act: Act,
    /// `[m][n]`, added after the activation.
    pub residual: Option<&'a [f32]>,
    /// Add the value `out` holds on entry (after `residual`): `out` is an in-place residual.
    pub accumulate: bool,
}

impl<'a> Epilogue<'a> {
    /// No bias, no activation, no residual: a plain product.
    pub const fn none() -> Self {
        Epilogue {
            bias: None,
            act: Act::None,
            residual: None,
            accumulate: false,
        }
    }

    /// Only a bias.
    pub const fn bias(bias: &'a [f32]) -> Self {
        Epilogue {
            bias: Some(bias),
            act: Act::None,
            residual: None,
            accumulate: false,
        }
    }
}

/// Elements of `b` `[k][n]` packed for [`gemm_packed`]: `⌈n / NR⌉ · NR · k` (saturating).
pub const fn packed_len(k: usize, n: usize) -> usize {
    n.div_ceil(NR).saturating_mul(NR).saturating_mul(k)
}

/// Packs row-major `b` `[k][n]` into `out` (layout in the module docs; padding is zero).
///
/// Contract: `b.len() == k·n`, `out.len() == packed_len(k, n)`. Broken: `out` is partly written.
pub fn pack_b(b: &[f32], k: usize, n: usize, out: &mut [f32]) {
    contract!(b.len() == k.saturating_mul(n) && out.len() == packed_len(k, n));
    pack_with(k, n, out, |kk, j| {
        kk.checked_mul(n)
            .and_then(|s| s.checked_add(j))
            .and_then(|i| b.get(i))
            .copied()
    });
}

/// Packs `b` given transposed, row-major `bt` `[n][k]` (an ONNX `Gemm` with `transB = 1`, or
/// `GRU` weight rows), into the same layout as [`pack_b`] of its transpose.
///
/// Contract: `bt.len() == n·k`, `out.len() == packed_len(k, n)`.
pub fn pack_bt(bt: &[f32], k: usize, n: usize, out: &mut [f32]) {
    contract!(bt.len() == k.saturating_mul(n) && out.len() == packed_len(k, n));
    pack_with(k, n, out, |kk, j| {
        j.checked_mul(k)
            .and_then(|s| s.checked_add(kk))
            .and_then(|i| bt.get(i))
            .copied()
    });
}

/// Fills the panels from `get(kk, j)`; stops at the first element that is missing.
fn pack_with(k: usize, n: usize, out: &mut [f32], get: impl Fn(usize, usize) -> Option<f32>) {
    if k == 0 {
        return;
    }
    let Some(panel_len) = NR.checked_mul(k) else {
        return;
    };
    for (p, panel) in out.chunks_exact_mut(panel_len).enumerate() {
        for (kk, row) in panel.chunks_exact_mut(NR).enumerate() {
            for (jj, o) in row.iter_mut().enumerate() {
                let j = p.saturating_mul(NR).saturating_add(jj);
                *o = if j < n {
                    match get(kk, j) {
                        Some(v) => v,
                        None => return,
                    }
                } else {
                    0.0
                };
            }
        }
    }
}

/// `out[m][n] = act(a[m][k] · b + bias) (+ residual) (+ out)`, with `b` packed by [`pack_b`] or
/// [`pack_bt`] (order of operations in the module docs).
///
/// Stack use: a few hundred bytes (`A` is read in place, not packed).
///
/// Contract: `a.len() == m·k`, `b_packed.len() == packed_len(k, n)`, `bias.len() == n`,
/// `residual.len() == m·n`, `out.len() == m·n`. Broken: `out` is partly written.
pub fn gemm_packed(
    a: &[f32],
    m: usize,
    k: usize,
    b_packed: &[f32],
    n: usize,
    ep: Epilogue,
    out: &mut [f32],
) {
    contract!(packed_ok(a, m, k, b_packed, n, &ep, out));
    // An activation that nothing follows runs as one pass over the output: applied tile row by
    // tile row, each call covered only 16 values and cost more than the product. GELU on the
    // AVX-512 tile's accumulators before the store was slower still on a Zen 5 core
    // (`scripts/ab-runtime.sh`: encoder +1.0 %, and the AR head, which has no GELU, +4.6 %:
    // the larger epilogue cost the 20-accumulator tile its registers).
    let (tile_ep, act_after) = if ep.residual.is_none() && !ep.accumulate {
        (
            Epilogue {
                act: Act::None,
                ..ep
            },
            ep.act,
        )
    } else {
        (ep, Act::None)
    };
    run_packed_auto(&PackedGemm::dense(a, m, k, b_packed, n, &tile_ep), out);
    if act_after != Act::None
        && let Some(o) = out.get_mut(..m.saturating_mul(n))
    {
        act_after.apply_slice(o);
    }
}

fn packed_ok(
    a: &[f32],
    m: usize,
    k: usize,
    bp: &[f32],
    n: usize,
    ep: &Epilogue,
    out: &[f32],
) -> bool {
    let mn = m.saturating_mul(n);
    a.len() == m.saturating_mul(k)
        && bp.len() == packed_len(k, n)
        && ep.bias.is_none_or(|b| b.len() == n)
        && ep.residual.is_none_or(|r| r.len() == mn)
        && out.len() == mn
}

/// The reference path of [`gemm_packed`]: plain loops over the packed `B`, one element at a
/// time, in the documented order. Always compiled; the tests check that [`gemm_packed`] (every
/// tile height) gives bit-identical results. Same contract.
pub fn gemm_packed_portable(
    a: &[f32],
    m: usize,
    k: usize,
    b_packed: &[f32],
    n: usize,
    ep: Epilogue,
    out: &mut [f32],
) {
    contract!(packed_ok(a, m, k, b_packed, n, &ep, out));
    if n == 0 {
        return;
    }
    let Some(panel_len) = NR.checked_mul(k) else {
        return;
    };
    for (i, orow) in out.chunks_exact_mut(n).take(m).enumerate() {
        let Some(arow) = i.checked_mul(k).and_then(|s| sub(a, s, k)) else {
            return;
        };
        for (j, o) in orow.iter_mut().enumerate() {
            let (p, jj) = (j / NR, j % NR);
            let mut s = 0.0f32;
            for (kk, &av) in arow.iter().enumerate() {
                let at = p
                    .checked_mul(panel_len)
                    .and_then(|x| x.checked_add(kk.checked_mul(NR)?))
                    .and_then(|x| x.checked_add(jj));
                let Some(&bv) = at.and_then(|x| b_packed.get(x)) else {
                    return;
                };
                s = mul_acc(s, av, bv);
            }
            let mut v = [s];
            if let Some(&bv) = ep.bias.and_then(|b| b.get(j)) {
                v[0] += bv;
            }
            ep.act.apply_slice(&mut v);
            let at = i.checked_mul(n).and_then(|x| x.checked_add(j));
            if let Some(&r) = ep.residual.zip(at).and_then(|(r, x)| r.get(x)) {
                v[0] += r;
            }
            if ep.accumulate {
                v[0] += *o;
            }
            *o = v[0];
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Micro-kernels.

/// Whether products use fused multiply-adds on this build (see the module docs).
pub const FUSED: bool = cfg!(all(target_arch = "x86_64", target_feature = "fma"));

/// `acc + a·b` as every product in this module computes it: rounded once (the scalar FMA
/// instruction, the same bits as the correctly rounded `libm::fmaf`) when [`FUSED`],
/// `acc + a * b` otherwise. The scalar reference of the vector kernels.
#[inline(always)]
pub fn mul_acc(acc: f32, a: f32, b: f32) -> f32 {
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    {
        use core::arch::x86_64::{_mm_cvtss_f32, _mm_fmadd_ss, _mm_set_ss};
        // SAFETY: the build enables FMA (cfg above); no memory is touched.
        unsafe { _mm_cvtss_f32(_mm_fmadd_ss(_mm_set_ss(a), _mm_set_ss(b), _mm_set_ss(acc))) }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "fma")))]
    {
        acc + a * b
    }
}

/// `acc[j] = mul_acc(acc[j], a, b[j])` for one row of a tile: the only arithmetic of the
/// product.
#[inline(always)]
pub(crate) fn madd(acc: &mut [f32; NR], a: f32, b: &[f32; NR]) {
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "fma",
        target_feature = "avx512f"
    ))]
    {
        use core::arch::x86_64::{
            _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_storeu_ps,
        };
        // SAFETY: the build enables AVX-512F (cfg above); `acc` and `b` hold exactly the 16
        // floats each unaligned load and store touches.
        unsafe {
            let v = _mm512_fmadd_ps(
                _mm512_set1_ps(a),
                _mm512_loadu_ps(b.as_ptr()),
                _mm512_loadu_ps(acc.as_ptr()),
            );
            _mm512_storeu_ps(acc.as_mut_ptr(), v);
        }
    }
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "fma",
        not(target_feature = "avx512f")
    ))]
    {
        use core::arch::x86_64::{
            _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_storeu_ps,
        };
        // SAFETY: the build enables FMA, which implies AVX (cfg above); each half is 8 floats
        // inside the 16 of `acc` and `b`.
        unsafe {
            let va = _mm256_set1_ps(a);
            for h in [0usize, 8] {
                let v = _mm256_fmadd_ps(
                    va,
                    _mm256_loadu_ps(b.as_ptr().add(h)),
                    _mm256_loadu_ps(acc.as_ptr().add(h)),
                );
                _mm256_storeu_ps(acc.as_mut_ptr().add(h), v);
            }
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "fma")))]
    for (c, &bv) in acc.iter_mut().zip(b) {
        *c += a * bv;
    }
}

/// An `R × NR` register tile: `acc[r] += Σ_kk rows[r][kk] · b[kk]` over `b.len()` steps in
/// ascending order, `A` read in place (every row must hold `b.len()` values; the sum stops
/// early otherwise).
trait Micro<const R: usize> {
    fn run_rows(acc: &mut [[f32; NR]; R], rows: &[&[f32]; R], b: &[[f32; NR]]);

    /// Two panels side by side (`acc[q]` against `b[q]`, the `b`s of equal length): each value
    /// of `A` is loaded once for both, so a step issues `R + 2` loads for `2·R` multiply-adds
    /// instead of `R + 1` for `R`. Every element's sequence of operations is that of
    /// [`Micro::run_rows`].
    fn run_rows2(acc: &mut [[[f32; NR]; R]; 2], rows: &[&[f32]; R], b: [&[[f32; NR]]; 2]);
}

/// The micro-kernels, one per tile height (rows written out so that LLVM keeps every
/// accumulator in a register rather than vectorising across rows).
struct Kern;

macro_rules! micro {
    ($($r:literal: [$(($i:literal $a:ident))*];)*) => {$(
        impl Micro<$r> for Kern {
            #[inline(always)]
            fn run_rows(acc: &mut [[f32; NR]; $r], rows: &[&[f32]; $r], b: &[[f32; NR]]) {
                let mut t = *acc;
                let (blocks, tail) = b.as_chunks::<16>();
                let mut c = 0;
                for bblk in blocks {
                    // Sixteen steps per block: one checked 16-value window of each row.
                    let ($(Some($a),)*) =
                        ($(sub(rows[$i], c, 16).and_then(|x| x.first_chunk::<16>()),)*)
                    else {
                        *acc = t;
                        return;
                    };
                    for (j, bv) in bblk.iter().enumerate() {
                        $(madd(&mut t[$i], $a.get(j).copied().unwrap_or(0.0), bv);)*
                    }
                    c += 16;
                }
                for (j, bv) in tail.iter().enumerate() {
                    let ($(Some(&$a),)*) = ($(rows[$i].get(c + j),)*) else {
                        break;
                    };
                    $(madd(&mut t[$i], $a, bv);)*
                }
                *acc = t;
            }

            #[inline(always)]
            fn run_rows2(
                acc: &mut [[[f32; NR]; $r]; 2],
                rows: &[&[f32]; $r],
                [b0, b1]: [&[[f32; NR]]; 2],
            ) {
                let [mut t0, mut t1] = *acc;
                let (blocks0, tail0) = b0.as_chunks::<16>();
                let (blocks1, tail1) = b1.as_chunks::<16>();
                let mut c = 0;
                for (bblk0, bblk1) in blocks0.iter().zip(blocks1) {
                    let ($(Some($a),)*) =
                        ($(sub(rows[$i], c, 16).and_then(|x| x.first_chunk::<16>()),)*)
                    else {
                        *acc = [t0, t1];
                        return;
                    };
                    for (j, (bv0, bv1)) in bblk0.iter().zip(bblk1).enumerate() {
                        $(
                            let x = $a.get(j).copied().unwrap_or(0.0);
                            madd(&mut t0[$i], x, bv0);
                            madd(&mut t1[$i], x, bv1);
                        )*
                    }
                    c += 16;
                }
                for (j, (bv0, bv1)) in tail0.iter().zip(tail1).enumerate() {
                    let ($(Some(&$a),)*) = ($(rows[$i].get(c + j),)*) else {
                        break;
                    };
                    $(
                        madd(&mut t0[$i], $a, bv0);
                        madd(&mut t1[$i], $a, bv1);
                    )*
                }
                *acc = [t0, t1];
            }
        }
    )*};
}

micro! {
    1: [(0 a0)];
    2: [(0 a0) (1 a1)];
    3: [(0 a0) (1 a1) (2 a2)];
    4: [(0 a0) (1 a1) (2 a2) (3 a3)];
    5: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4)];
    6: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5)];
    7: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6)];
    8: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6) (7 a7)];
    9: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6) (7 a7) (8 a8)];
    10: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6) (7 a7) (8 a8) (9 a9)];
    11: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6) (7 a7) (8 a8) (9 a9) (10 a10)];
    12: [(0 a0) (1 a1) (2 a2) (3 a3) (4 a4) (5 a5) (6 a6) (7 a7) (8 a8) (9 a9) (10 a10) (11 a11)];
}

/// Calls `$f::<R>($args)` for the runtime tile height `$r` (`1 ≤ $r ≤ $mr ≤ MAX_MR`); arms
/// above the const `$mr` are removed at compile time.
macro_rules! with_rows {
    ($r:expr, $mr:expr, $f:ident($($arg:expr),* $(,)?)) => {
        match $r {
            1 => $f::<1>($($arg),*),
            2 if $mr >= 2 => $f::<2>($($arg),*),
            3 if $mr >= 3 => $f::<3>($($arg),*),
            4 if $mr >= 4 => $f::<4>($($arg),*),
            5 if $mr >= 5 => $f::<5>($($arg),*),
            6 if $mr >= 6 => $f::<6>($($arg),*),
            7 if $mr >= 7 => $f::<7>($($arg),*),
            8 if $mr >= 8 => $f::<8>($($arg),*),
            9 if $mr >= 9 => $f::<9>($($arg),*),
            10 if $mr >= 10 => $f::<10>($($arg),*),
            11 if $mr >= 11 => $f::<11>($($arg),*),
            12 if $mr >= 12 => $f::<12>($($arg),*),
            _ => {}
        }
    };
}

/// Balanced row tiles: `(first row, rows)` with at most `mr` rows each.
pub(crate) fn row_tiles(m: usize, mr: usize) -> impl Iterator<Item = (usize, usize)> {
    let mr = mr.clamp(1, MAX_MR);
    let tiles = m.div_ceil(mr);
    let base = m.checked_div(tiles).unwrap_or(0);
    let extra = m.checked_rem(tiles).unwrap_or(0);
    (0..tiles).map(move |t| {
        let first = t.saturating_mul(base).saturating_add(t.min(extra));
        (first, base + usize::from(t < extra))
    })
}

/// `dst[kk][r] = rows[r][kk]` for `kk < kc` (a row shorter than `kc` reads as zeros). Sixteen
/// columns at a time: contiguous loads from each row, then one transposed block out.
#[inline]
pub(crate) fn transpose_rows<const R: usize>(rows: &[&[f32]; R], kc: usize, dst: &mut [[f32; R]]) {
    let (blocks, tail) = dst.as_chunks_mut::<16>();
    let mut c = 0;
    for blk in blocks.iter_mut().take(kc / 16) {
        #[cfg(all(
            target_arch = "x86_64",
            target_feature = "avx512f",
            target_feature = "fma"
        ))]
        if let (Ok(rows16), Some(out)) = (
            <&[&[f32]; 16]>::try_from(&rows[..]),
            blk.as_flattened_mut()
                .as_chunks_mut::<16>()
                .0
                .first_chunk_mut::<16>(),
        ) {
            wide::transpose16(rows16, c, out);
            c += 16;
            continue;
        }
        let mut t = [[0.0f32; 16]; R];
        for (tr, row) in t.iter_mut().zip(rows) {
            if let Some(x) = sub(row, c, 16).and_then(|x| x.first_chunk::<16>()) {
                *tr = *x;
            }
        }
        for (j, d) in blk.iter_mut().enumerate() {
            for (dr, tr) in d.iter_mut().zip(&t) {
                *dr = tr.get(j).copied().unwrap_or(0.0);
            }
        }
        c += 16;
    }
    let rest = blocks
        .get_mut(kc / 16..)
        .map(|b| b.as_flattened_mut())
        .unwrap_or_default();
    for (j, d) in rest
        .iter_mut()
        .chain(tail.iter_mut())
        .enumerate()
        .take(kc - c)
    {
        for (dr, row) in d.iter_mut().zip(rows) {
            *dr = row.get(c + j).copied().unwrap_or(0.0);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Packed B.

/// [`gemm_packed`] with tiles of at most `MRX` rows and `k` blocks of `KCX`, for the tests
/// of every height.
#[cfg(test)]
pub(crate) fn drive_packed<const MRX: usize, const KCX: usize>(
    a: &[f32],
    m: usize,
    k: usize,
    bp: &[f32],
    n: usize,
    ep: &Epilogue,
    out: &mut [f32],
) {
    run_packed::<MRX>(&PackedGemm::dense(a, m, k, bp, n, ep), out, KCX);
}

/// `out = a · b_packed` (no epilogue) with row strides `lda` and `ldo`: the packed engine for
/// other kernels (GRU gates). Stops early when an operand is too short.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_packed_strided(
    a: &[f32],
    lda: usize,
    m: usize,
    k: usize,
    b_packed: &[f32],
    n: usize,
    out: &mut [f32],
    ldo: usize,
) {
    let ep = Epilogue::none();
    let g = PackedGemm {
        a,
        lda,
        m,
        k,
        panels: b_packed.as_chunks::<NR>().0,
        n,
        ldo,
        ep: &ep,
    };
    run_packed_auto(&g, out);
}

/// [`run_packed`] with the tile height and `k` block that the product's size takes: one tile
/// of [`ONE_TILE_MR`] rows where [`one_tile`] says so, else tiles of [`MR`]; blocks of
/// [`KC_SMALL`] for a short `k`, else [`KC`]. Inlined into both callers: as a call of its
/// own the AR head took 2 % longer (`scripts/ab-runtime.sh`, 60 rounds).
#[inline(always)]
fn run_packed_auto(g: &PackedGemm, out: &mut [f32]) {
    let kcb = if g.k <= KC_SMALL { KC_SMALL } else { KC };
    if one_tile(g.m) {
        run_packed::<ONE_TILE_MR>(g, out, kcb);
    } else {
        run_packed::<MR>(g, out, kcb);
    }
}

/// The most rows the packed products of AVX-512 builds run as one register tile, above
/// [`MR`]: the AR head's ten decode rows as one `10 × 32` tile (twenty accumulators, which
/// the intrinsics tile keeps in registers as long as it is not inlined, see
/// `wide::tile2_avx512`) instead of two of five rows, which read each panel
/// row twice and pay the per-tile cost twice: the AR head −3.9 % on a Zen 5 core
/// (`scripts/ab-runtime.sh 1df60a9 c046129 200`). The encoder's 37 and the flow head's 100
/// rows keep [`MR`]: 10-row tiles did not speed up those products.
const ONE_TILE_MR: usize = if TWO_PANELS { 10 } else { MR };

/// Whether a product of `m` rows runs as one tile of [`ONE_TILE_MR`] rows (never where that
/// is [`MR`]).
#[allow(clippy::impossible_comparisons)]
fn one_tile(m: usize) -> bool {
    m > MR && m <= ONE_TILE_MR
}

/// A product on packed panels: `a[i][kk]` at `i·lda + kk`, `out[i][j]` at `i·ldo + j`
/// (the residual of the epilogue is contiguous, `[m][n]`).
struct PackedGemm<'a, 'e> {
    a: &'a [f32],
    lda: usize,
    m: usize,
    k: usize,
    panels: &'a [[f32; NR]],
    n: usize,
    ldo: usize,
    ep: &'a Epilogue<'e>,
}

impl<'a, 'e> PackedGemm<'a, 'e> {
    /// Contiguous `a` `[m][k]` and `out` `[m][n]`.
    fn dense(
        a: &'a [f32],
        m: usize,
        k: usize,
        bp: &'a [f32],
        n: usize,
        ep: &'a Epilogue<'e>,
    ) -> Self {
        Self {
            a,
            lda: k,
            m,
            k,
            panels: bp.as_chunks::<NR>().0,
            n,
            ldo: n,
            ep,
        }
    }
}

/// Bytes of packed `B` that the row tiles of [`run_packed`] pass over before moving on to the
/// next panels: what stays in a 32 KiB or larger L1 data cache beside the rows of `A`.
const PANEL_BLOCK_BYTES: usize = 24 * 1024;

/// Panels per block of [`run_packed`]: all of them when one row tile reads each panel once or
/// `B` fits [`PANEL_BLOCK_BYTES`], else as many as fit (an even count of at least two, for the
/// two-panel tiles).
fn panels_per_block(m: usize, mr: usize, k: usize, panels: usize) -> usize {
    let per_panel = k.saturating_mul(NR * core::mem::size_of::<f32>()).max(1);
    if m <= mr || panels.saturating_mul(per_panel) <= PANEL_BLOCK_BYTES {
        return panels;
    }
    (PANEL_BLOCK_BYTES / per_panel).max(2) & !1
}

/// Blocks of panels outside (see [`panels_per_block`]), row tiles inside, `k` in blocks of
/// `kcb`. The order of the tiles changes no element's operations.
fn run_packed<const MRX: usize>(g: &PackedGemm, out: &mut [f32], kcb: usize) {
    if g.n == 0 || g.m == 0 {
        return;
    }
    let panels = g.n.div_ceil(NR);
    let per_block = panels_per_block(g.m, MRX, g.k, panels).max(1);
    let mut first = 0;
    while first < panels {
        let end = first.saturating_add(per_block).min(panels);
        for (i0, rows) in row_tiles(g.m, MRX) {
            let (Some(a0), Some(o0)) = (i0.checked_mul(g.lda), i0.checked_mul(g.ldo)) else {
                return;
            };
            let (Some(at), Some(ot)) = (g.a.get(a0..), out.get_mut(o0..)) else {
                return;
            };
            let tile = PackedTile {
                g,
                row0: i0,
                kcb,
                panels: first..end,
            };
            with_rows!(rows, MRX, tile_packed(&tile, at, ot));
        }
        first = end;
    }
}

struct PackedTile<'a, 'b, 'e> {
    g: &'a PackedGemm<'b, 'e>,
    row0: usize,
    /// `k` block.
    kcb: usize,
    /// The panels this tile covers.
    panels: core::ops::Range<usize>,
}

/// One row tile against the panels of `t`: `a` and `out` start at the tile's first row. `A`
/// is read in place (its rows are contiguous in `k`): packing it cost more than it saved at
/// the BLInD sizes, where each tile meets only a few panels.
fn tile_packed<const R: usize>(t: &PackedTile, a: &[f32], out: &mut [f32])
where
    Kern: Micro<R>,
{
    let g = t.g;
    let k = g.k;
    let mut rows: [&[f32]; R] = [&[]; R];
    for (r, row) in rows.iter_mut().enumerate() {
        let Some(x) = r.checked_mul(g.lda).and_then(|s| sub(a, s, k)) else {
            return;
        };
        *row = x;
    }
    let kcb = t.kcb.max(1);
    let panels = t.panels.end;
    let dst = |p: usize| Dst {
        ep: g.ep,
        row0: t.row0,
        c0: p.saturating_mul(NR),
        n: g.n,
        ldo: g.ldo,
    };
    let panel = |p: usize| p.checked_mul(k).and_then(|s| sub(g.panels, s, k));
    let mut p = t.panels.start;
    // The full panels in one call where the build has the AVX2 tile or the AVX-512 two-panel
    // tile; the rest (a panel that `n` cuts short, an odd last panel, an epilogue with an
    // activation) below.
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    ))]
    {
        p = wide::tiles2(&rows, g.panels, k, p..panels, &dst(p), out);
    }
    #[cfg(all(
        target_arch = "x86_64",
        target_feature = "avx2",
        target_feature = "fma",
        not(target_feature = "avx512f")
    ))]
    {
        p = avx2::tiles(&rows, g.panels, k, p..panels, &dst(p), out);
    }
    while p < panels {
        // The generic two-panel tile up to `MR` rows (above, its accumulators spill: see
        // `MR`); taller tiles take their panels one at a time.
        if TWO_PANELS && R <= MR && p + 1 < panels {
            let (Some(panel0), Some(panel1)) = (panel(p), panel(p + 1)) else {
                return;
            };
            let mut acc = [[[0.0f32; NR]; R]; 2];
            let mut k0 = 0;
            while k0 < k {
                let kc = kcb.min(k - k0);
                let blk = rows.map(|r| sub(r, k0, kc).unwrap_or_default());
                let (Some(bp0), Some(bp1)) = (sub(panel0, k0, kc), sub(panel1, k0, kc)) else {
                    return;
                };
                Kern::run_rows2(&mut acc, &blk, [bp0, bp1]);
                k0 += kc;
            }
            if !store_tile(&acc[0], &dst(p), out) || !store_tile(&acc[1], &dst(p + 1), out) {
                return;
            }
            p += 2;
            continue;
        }
        let Some(panel) = panel(p) else {
            return;
        };
        let mut acc = [[0.0f32; NR]; R];
        let mut k0 = 0;
        while k0 < k {
            let kc = kcb.min(k - k0);
            let blk = rows.map(|r| sub(r, k0, kc).unwrap_or_default());
            let Some(bp) = sub(panel, k0, kc) else {
                return;
            };
            Kern::run_rows(&mut acc, &blk, bp);
            k0 += kc;
        }
        if !store_tile(&acc, &dst(p), out) {
            return;
        }
        p += 1;
    }
}

/// The two-panel tile in 512-bit registers, from the first step of `k` to the stored result:
/// the accumulators never leave the registers, and every operand's bounds are checked once
/// before the loop. The multiply-adds and the epilogue's additions are those of
/// [`Micro::run_rows2`] and [`store_tile`], in their order, so the bits are the same.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx512f",
    target_feature = "fma"
))]
pub(crate) mod wide {
    use super::{Dst, NR};
    use core::arch::x86_64::*;

    /// Columns of a two-panel tile.
    const W: usize = 2 * NR;

    /// One 16 × 16 block of [`super::transpose_rows`] on sixteen rows: `out[j][r] =
    /// rows[r][c + j]`, a row shorter than `c + 16` read as zeros. In registers (unpacks and
    /// 128-bit lane shuffles) where the generic loop compiles to scatters.
    #[inline(always)]
    pub(super) fn transpose16(rows: &[&[f32]; 16], c: usize, out: &mut [[f32; 16]; 16]) {
        // SAFETY: the build enables AVX-512F (cfg above); each load reads a checked 16-value
        // window, each store writes one row of `out`.
        unsafe {
            let r: [__m512; 16] = core::array::from_fn(|i| match super::sub(rows[i], c, 16) {
                Some(x) => _mm512_loadu_ps(x.as_ptr()),
                None => _mm512_setzero_ps(),
            });
            let t = transpose16_avx512(r);
            for (o, v) in out.iter_mut().zip(t) {
                _mm512_storeu_ps(o.as_mut_ptr(), v);
            }
        }
    }

    /// The transpose of the 16 × 16 matrix whose rows are `r`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn transpose16_avx512(r: [__m512; 16]) -> [__m512; 16] {
        // Within each 128-bit lane: pairs of rows interleaved, then quadruples, so that lane
        // `L` of `b[4i + j]` holds column `4L + j` of rows `4i .. 4i + 4`.
        let a: [__m512; 16] = core::array::from_fn(|i| {
            let (x, y) = (r[i & !1], r[i | 1]);
            if i % 2 == 0 {
                _mm512_unpacklo_ps(x, y)
            } else {
                _mm512_unpackhi_ps(x, y)
            }
        });
        let b: [__m512; 16] = core::array::from_fn(|i| {
            let q = i / 4 * 4;
            let (x, y) = (
                _mm512_castps_pd(a[q + (i % 4) / 2]),
                _mm512_castps_pd(a[q + 2 + (i % 4) / 2]),
            );
            _mm512_castpd_ps(if i % 2 == 0 {
                _mm512_unpacklo_pd(x, y)
            } else {
                _mm512_unpackhi_pd(x, y)
            })
        });
        // Gather the four lanes of each column: c[j] and c[j + 4] take lanes (0, 2) and (1, 3)
        // of rows 0..8, c[j + 8] and c[j + 12] those of rows 8..16.
        let c: [__m512; 16] = core::array::from_fn(|i| {
            let j = i % 4;
            let h = if i < 8 { 0 } else { 8 };
            let (x, y) = (b[h + j], b[h + 4 + j]);
            if i % 8 < 4 {
                _mm512_shuffle_f32x4::<0x88>(x, y)
            } else {
                _mm512_shuffle_f32x4::<0xdd>(x, y)
            }
        });
        core::array::from_fn(|col| {
            let (l, j) = (col / 4, col % 4);
            let (x, y) = if l % 2 == 0 {
                (c[j], c[j + 8])
            } else {
                (c[j + 4], c[j + 12])
            };
            if l < 2 {
                _mm512_shuffle_f32x4::<0x88>(x, y)
            } else {
                _mm512_shuffle_f32x4::<0xdd>(x, y)
            }
        })
    }

    /// Runs the tile of `rows` (each `k` long) against the full panel pairs of `p` (panel `q`
    /// is `panels[q·k..(q + 1)·k]`) into `out`, as [`super::tile_packed`] would, with one
    /// check of every operand for all of them; `d` is the destination of panel `p.start`.
    /// Returns the first panel it did not run: `p.start`, with nothing written, when a check
    /// fails; an odd last panel and one that `n` cuts short are left to the caller.
    #[inline(always)]
    pub(super) fn tiles2<const R: usize>(
        rows: &[&[f32]; R],
        panels: &[[f32; NR]],
        k: usize,
        p: core::ops::Range<usize>,
        d: &Dst,
        out: &mut [f32],
    ) -> usize {
        let full = p.end.min(d.n / NR);
        let pairs = full.saturating_sub(p.start) / 2;
        if pairs == 0 {
            return p.start;
        }
        let end = p.start + 2 * pairs;
        if !super::strip_fits(rows, panels, k, p.start..end, d, out.len()) {
            return p.start;
        }
        // SAFETY: the build enables AVX-512F and FMA (cfg above); every pointer the kernel
        // reads or writes was checked above to lie inside its slice.
        unsafe { tiles2_avx512(rows, panels.as_ptr().add(p.start * k), k, pairs, d, out) };
        end
    }

    /// `pairs` panel pairs from `b`, the first one's columns at `d.c0`: [`tile2_avx512`]'s
    /// operations on each pair.
    #[inline]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn tiles2_avx512<const R: usize>(
        rows: &[&[f32]; R],
        b: *const [f32; NR],
        k: usize,
        pairs: usize,
        d: &Dst,
        out: &mut [f32],
    ) {
        for q in 0..pairs {
            // SAFETY (every access): offsets checked by `tiles2`.
            let (b0, b1) = unsafe {
                (
                    core::slice::from_raw_parts(b.add(2 * q * k), k),
                    core::slice::from_raw_parts(b.add((2 * q + 1) * k), k),
                )
            };
            let dq = Dst {
                c0: d.c0 + q * W,
                ..*d
            };
            unsafe { tile2_avx512(rows, [b0, b1], &dq, out) };
        }
    }

    /// One two-panel tile: `rows` against panels `b0`, `b1` through the epilogue of `d` into
    /// `out`. The caller has checked every offset it reads or writes.
    ///
    /// Never inlined: inlined into the pair loop of [`tiles2_avx512`] (and so into
    /// `run_packed`), LLVM unrolls the `k` loop by two and hoists both steps' broadcasts, which
    /// at 10 rows needs 20 accumulators, 4 panel rows and 20 broadcasts, more than the 32
    /// registers: it spilled the accumulators on every step, and `10 × 64 · 64 × 256` took
    /// 2.4× as long as with the tile out of line (`gemm_packed` timed alone on a Zen 5 core;
    /// the kernel bench `linear/f32/10x64x256` times that product). Out of line, the 37- and
    /// 100-row products of the encoder and the flow head ran as fast as before.
    #[inline(never)]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn tile2_avx512<const R: usize>(
        rows: &[&[f32]; R],
        [b0, b1]: [&[[f32; NR]]; 2],
        d: &Dst,
        out: &mut [f32],
    ) {
        let mut t0 = [_mm512_setzero_ps(); R];
        let mut t1 = [_mm512_setzero_ps(); R];
        let a = rows.map(|r| r.as_ptr());
        for (kk, (p0, p1)) in b0.iter().zip(b1).enumerate() {
            let v0 = unsafe { _mm512_loadu_ps(p0.as_ptr()) };
            let v1 = unsafe { _mm512_loadu_ps(p1.as_ptr()) };
            for ((x0, x1), ar) in t0.iter_mut().zip(t1.iter_mut()).zip(&a) {
                // SAFETY: `kk <` the panels' length `≤` the row's length.
                let x = _mm512_set1_ps(unsafe { *ar.add(kk) });
                *x0 = _mm512_fmadd_ps(x, v0, *x0);
                *x1 = _mm512_fmadd_ps(x, v1, *x1);
            }
        }
        let ep = d.ep;
        let o = out.as_mut_ptr();
        for (r, (x0, x1)) in t0.into_iter().zip(t1).enumerate() {
            let (mut x0, mut x1) = (x0, x1);
            // SAFETY (all loads and stores below): offsets checked by `tiles2` (via `strip_fits`).
            unsafe {
                if let Some(b) = ep.bias {
                    let b = b.as_ptr().add(d.c0);
                    x0 = _mm512_add_ps(x0, _mm512_loadu_ps(b));
                    x1 = _mm512_add_ps(x1, _mm512_loadu_ps(b.add(NR)));
                }
                if let Some(res) = ep.residual {
                    let x = res.as_ptr().add((d.row0 + r) * d.n + d.c0);
                    x0 = _mm512_add_ps(x0, _mm512_loadu_ps(x));
                    x1 = _mm512_add_ps(x1, _mm512_loadu_ps(x.add(NR)));
                }
                let dst = o.add(r * d.ldo + d.c0);
                if ep.accumulate {
                    x0 = _mm512_add_ps(x0, _mm512_loadu_ps(dst));
                    x1 = _mm512_add_ps(x1, _mm512_loadu_ps(dst.add(NR)));
                }
                _mm512_storeu_ps(dst, x0);
                _mm512_storeu_ps(dst.add(NR), x1);
            }
        }
    }
}

/// The one-panel tile in 256-bit registers (AVX2 + FMA builds without AVX-512), from the first
/// step of `k` to the stored result, as the two-panel AVX-512 tile: the accumulators never
/// leave the registers and every operand's bounds are checked once before the loop (the
/// generic tile checks them every sixteen steps and reloads its accumulators from memory on
/// each call, a cost that counts at the BLInD sizes, 64 steps a tile). The
/// multiply-adds and the epilogue's additions are those of [`Micro::run_rows`] and
/// [`store_tile`], in their order, so the bits are the same.
#[cfg(all(
    target_arch = "x86_64",
    target_feature = "avx2",
    target_feature = "fma",
    not(target_feature = "avx512f")
))]
pub(crate) mod avx2 {
    use super::{Dst, NR};
    use core::arch::x86_64::*;

    /// The transpose of an 8 × 8 block held as eight rows.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        // Columns c | c + 4 of rows 0–3 (u0..u3) and of rows 4–7 (u4..u7).
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ]
    }

    /// Runs the tile of `rows` (each `k` long) against the full panels of `p` (panel `q` is
    /// `panels[q·k..(q + 1)·k]`) into `out`, as [`super::tile_packed`] would, when the epilogue
    /// has no activation (which [`super::gemm_packed`] applies after the product) and every
    /// operand holds what the tiles read; `d` is the destination of panel `p.start`. Returns the
    /// first panel it did not run: `p.start`, with nothing written, when a check fails, and
    /// never a panel that `n` cuts short.
    #[inline(always)]
    pub(super) fn tiles<const R: usize>(
        rows: &[&[f32]; R],
        panels: &[[f32; NR]],
        k: usize,
        p: core::ops::Range<usize>,
        d: &Dst,
        out: &mut [f32],
    ) -> usize {
        let full = p.end.min(d.n / NR);
        let Some(count) = full.checked_sub(p.start).filter(|&c| c > 0) else {
            return p.start;
        };
        if !super::strip_fits(rows, panels, k, p.start..full, d, out.len()) {
            return p.start;
        }
        // SAFETY: the build enables AVX2 and FMA (cfg above); every pointer the kernel reads
        // or writes was checked above to lie inside its slice.
        unsafe { tiles_avx2(rows, panels.as_ptr().add(p.start * k), k, count, d, out) };
        full
    }

    /// `count` panels from `b`, the first one's columns at `d.c0`.
    // Not inlined: inside the driver's loops LLVM ran out of general registers and rebuilt
    // the six row pointers from a spilled stride on every step of `k` (14 loads per 12
    // multiply-adds); on its own the loop keeps them in registers (the BLInD-sized products
    // of `benches/kernels.rs` take 7–13 % less time).
    #[inline(never)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tiles_avx2<const R: usize>(
        rows: &[&[f32]; R],
        b: *const [f32; NR],
        k: usize,
        count: usize,
        d: &Dst,
        out: &mut [f32],
    ) {
        let a = rows.map(|r| r.as_ptr());
        let ep = d.ep;
        let o = out.as_mut_ptr();
        for q in 0..count {
            // SAFETY (every access below): offsets checked by `tiles`.
            let panel = unsafe { b.add(q * k) };
            let c0 = d.c0 + q * NR;
            let mut t0 = [_mm256_setzero_ps(); R];
            let mut t1 = [_mm256_setzero_ps(); R];
            for kk in 0..k {
                let p = unsafe { panel.add(kk) }.cast::<f32>();
                let (v0, v1) = unsafe { (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))) };
                for ((x0, x1), ar) in t0.iter_mut().zip(t1.iter_mut()).zip(&a) {
                    let x = _mm256_set1_ps(unsafe { *ar.add(kk) });
                    *x0 = _mm256_fmadd_ps(x, v0, *x0);
                    *x1 = _mm256_fmadd_ps(x, v1, *x1);
                }
            }
            for (r, (x0, x1)) in t0.into_iter().zip(t1).enumerate() {
                let (mut x0, mut x1) = (x0, x1);
                unsafe {
                    if let Some(b) = ep.bias {
                        let b = b.as_ptr().add(c0);
                        x0 = _mm256_add_ps(x0, _mm256_loadu_ps(b));
                        x1 = _mm256_add_ps(x1, _mm256_loadu_ps(b.add(8)));
                    }
                    if let Some(res) = ep.residual {
                        let x = res.as_ptr().add((d.row0 + r) * d.n + c0);
                        x0 = _mm256_add_ps(x0, _mm256_loadu_ps(x));
                        x1 = _mm256_add_ps(x1, _mm256_loadu_ps(x.add(8)));
                    }
                    let dst = o.add(r * d.ldo + c0);
                    if ep.accumulate {
                        x0 = _mm256_add_ps(x0, _mm256_loadu_ps(dst));
                        x1 = _mm256_add_ps(x1, _mm256_loadu_ps(dst.add(8)));
                    }
                    _mm256_storeu_ps(dst, x0);
                    _mm256_storeu_ps(dst.add(8), x1);
                }
            }
        }
    }
}

/// Whether the one-function tiles (`wide::tiles2`, `avx2::tiles`) can run panels `p` of the
/// row tile `rows` at `d` (the destination of panel `p.start`), one check for all of them:
/// every row holds `k` values, the epilogue has no activation, the panels exist, their columns
/// lie inside `n`, and the bias, the output and the residual hold what the tiles read and
/// write.
#[cfg(any(
    all(
        target_arch = "x86_64",
        target_feature = "avx512f",
        target_feature = "fma"
    ),
    all(
        target_arch = "x86_64",
        target_feature = "avx2",
        target_feature = "fma"
    )
))]
fn strip_fits<const R: usize>(
    rows: &[&[f32]; R],
    panels: &[[f32; NR]],
    k: usize,
    p: core::ops::Range<usize>,
    d: &Dst,
    out_len: usize,
) -> bool {
    let w = p.end.saturating_sub(p.start).saturating_mul(NR);
    let ep = d.ep;
    let fits =
        |len: usize, s: Option<usize>| s.and_then(|s| s.checked_add(w)).is_some_and(|e| e <= len);
    let res_at = |r: usize| d.row0.checked_add(r).and_then(|i| at(i, d.n, d.c0));
    rows.iter().all(|r| r.len() >= k)
        && ep.act == Act::None
        && p.end.checked_mul(k).is_some_and(|e| e <= panels.len())
        && d.c0.checked_add(w).is_some_and(|e| e <= d.n)
        && ep.bias.is_none_or(|b| fits(b.len(), Some(d.c0)))
        && (0..R).all(|r| fits(out_len, at(r, d.ldo, d.c0)))
        && ep
            .residual
            .is_none_or(|x| (0..R).all(|r| fits(x.len(), res_at(r))))
}

/// Where a tile goes: rows `row0..` (global index, for the residual), columns `c0..c0 + NR`
/// clipped to `n`, `out` starting at row `row0` with row stride `ldo`.
struct Dst<'a, 'e> {
    ep: &'a Epilogue<'e>,
    row0: usize,
    c0: usize,
    n: usize,
    ldo: usize,
}

/// Writes tile `acc` through the epilogue. `false` when `out` is too short.
#[inline]
fn store_tile<const R: usize>(acc: &[[f32; NR]; R], d: &Dst, out: &mut [f32]) -> bool {
    // A full panel gets its own copy of the body with constant widths (no calls to memcpy).
    let w = d.n.saturating_sub(d.c0);
    if w >= NR {
        store_full(acc, d, out)
    } else {
        store_part(acc, d, w, out)
    }
}

/// Offset of element `(row, c0)` of a row-major matrix with row stride `ld`.
#[inline(always)]
fn at(row: usize, ld: usize, c0: usize) -> Option<usize> {
    row.checked_mul(ld).and_then(|s| s.checked_add(c0))
}

/// The epilogue on one row segment `v` (the accumulators), in the documented order; `old` is
/// what `out` holds (used with `accumulate`).
#[inline(always)]
fn epilogue_row<const W: usize>(
    mut v: [f32; W],
    w: usize,
    bias: Option<&[f32]>,
    ep: &Epilogue,
    res: Option<&[f32]>,
    old: &[f32],
) -> [f32; W] {
    if let Some(b) = bias {
        for (x, &y) in v.iter_mut().zip(b) {
            *x += y;
        }
    }
    if ep.act != Act::None {
        // The activations are calls on a slice: keep that copy off the plain path.
        let mut t = v;
        ep.act.apply_slice(t.get_mut(..w).unwrap_or_default());
        v = t;
    }
    if let Some(r) = res {
        for (x, &y) in v.iter_mut().zip(r) {
            *x += y;
        }
    }
    if ep.accumulate {
        for (x, &y) in v.iter_mut().zip(old) {
            *x += y;
        }
    }
    v
}

/// [`store_tile`] for a full panel (every length a constant).
#[inline(always)]
fn store_full<const R: usize>(acc: &[[f32; NR]; R], d: &Dst, out: &mut [f32]) -> bool {
    let ep = d.ep;
    let bias = ep
        .bias
        .and_then(|b| sub(b, d.c0, NR))
        .and_then(|b| b.first_chunk::<NR>());
    for (r, accr) in acc.iter().enumerate() {
        let Some(o) = at(r, d.ldo, d.c0)
            .and_then(|s| sub_mut(out, s, NR))
            .and_then(|o| o.first_chunk_mut::<NR>())
        else {
            return false;
        };
        let res = ep
            .residual
            .zip(d.row0.checked_add(r).and_then(|i| at(i, d.n, d.c0)))
            .and_then(|(x, s)| sub(x, s, NR))
            .and_then(|x| x.first_chunk::<NR>());
        *o = epilogue_row(
            *accr,
            NR,
            bias.map(|b| &b[..]),
            ep,
            res.map(|x| &x[..]),
            &o[..],
        );
    }
    true
}

/// [`store_tile`] for the last, partial panel (`w < NR` columns).
#[inline(never)]
fn store_part<const R: usize>(acc: &[[f32; NR]; R], d: &Dst, w: usize, out: &mut [f32]) -> bool {
    let ep = d.ep;
    let w = w.min(NR);
    let bias = ep.bias.and_then(|b| sub(b, d.c0, w));
    for (r, accr) in acc.iter().enumerate() {
        let Some(o) = at(r, d.ldo, d.c0).and_then(|s| sub_mut(out, s, w)) else {
            return false;
        };
        let res = ep
            .residual
            .zip(d.row0.checked_add(r).and_then(|i| at(i, d.n, d.c0)))
            .and_then(|(x, s)| sub(x, s, w));
        let v = epilogue_row(*accr, w, bias, ep, res, o);
        for (x, &y) in o.iter_mut().zip(&v) {
            *x = y;
        }
    }
    true
}

// ---------------------------------------------------------------------------------------------
// Unpacked (strided) B, for activations × activations.

/// `B` of a strided product, `[k][n]` logically.
#[derive(Clone, Copy)]
pub(crate) enum BSrc<'a> {
    /// `b[kk][j]` at `kk·ld + j`.
    Rows(&'a [f32], usize),
    /// `b[kk][j]` at `j·ld + kk` (`B` stored transposed, e.g. the keys of `q·kᵀ`).
    Cols(&'a [f32], usize),
}

/// Operands of [`gemm_strided`]: `out[i][j]` at `i·ldo + j`, `a[i][kk]` at `i·lda + kk`.
pub(crate) struct Strided<'a> {
    pub(crate) a: &'a [f32],
    pub(crate) lda: usize,
    pub(crate) b: BSrc<'a>,
    pub(crate) bias: Option<&'a [f32]>,
    pub(crate) m: usize,
    pub(crate) k: usize,
    pub(crate) n: usize,
    pub(crate) ldo: usize,
}

/// `out = a · b (+ bias)` with strided operands, in the documented order. Panels of `B` are
/// packed on the stack (`NR·256` floats) once per `k` block and reused by every row tile;
/// for `k > 256`, partial sums go through `out` (stored and reloaded as `f32`, which changes no
/// bit). Stops early when an operand is shorter than the shape says.
pub(crate) fn gemm_strided(s: &Strided, out: &mut [f32]) {
    if s.k <= KC_SMALL {
        drive_strided::<MR, KC_SMALL>(s, out);
    } else {
        drive_strided::<MR, KC>(s, out);
    }
}

pub(crate) fn drive_strided<const MRX: usize, const KCX: usize>(s: &Strided, out: &mut [f32]) {
    if s.n == 0 || s.m == 0 {
        return;
    }
    let mut bbuf = [[0.0f32; NR]; KCX];
    let np = s.n.div_ceil(NR);
    if s.k.saturating_mul(np) <= KCX {
        // All of B fits in the stack buffer as panels: pack it once, then run the packed
        // driver (A read in place).
        for p in 0..np {
            let c0 = p * NR;
            let w = NR.min(s.n - c0);
            let Some(dst) = bbuf.get_mut(p * s.k..(p + 1) * s.k) else {
                return;
            };
            if !pack_b_block(s.b, 0, c0, w, dst) {
                return;
            }
        }
        let ep = Epilogue {
            bias: s.bias,
            ..Epilogue::none()
        };
        let g = PackedGemm {
            a: s.a,
            lda: s.lda,
            m: s.m,
            k: s.k,
            panels: &bbuf,
            n: s.n,
            ldo: s.ldo,
            ep: &ep,
        };
        run_packed::<MRX>(&g, out, KCX);
        return;
    }
    for p in 0..np {
        let c0 = p.saturating_mul(NR);
        let w = NR.min(s.n.saturating_sub(c0));
        let mut k0 = 0;
        loop {
            let kc = KCX.min(s.k - k0);
            let Some(bp) = bbuf.get_mut(..kc) else {
                return;
            };
            if !pack_b_block(s.b, k0, c0, w, bp) {
                return;
            }
            let blk = StridedBlock {
                s,
                bp,
                k0,
                c0,
                w,
                first: k0 == 0,
                last: k0 + kc == s.k,
            };
            for (i0, rows) in row_tiles(s.m, MRX) {
                with_rows!(rows, MRX, tile_strided(&blk, i0, out));
            }
            k0 += kc;
            if k0 >= s.k {
                break;
            }
        }
    }
}

/// Copies `B` rows `k0..k0 + dst.len()`, columns `c0..c0 + w` into `dst` (lanes `w..` keep what
/// they held: they only feed columns that are never stored). `false` when `B` is too short.
fn pack_b_block(b: BSrc, k0: usize, c0: usize, w: usize, dst: &mut [[f32; NR]]) -> bool {
    let kc = dst.len();
    if kc == 0 {
        return true;
    }
    match b {
        BSrc::Rows(b, ld) => {
            for (kk, d) in dst.iter_mut().enumerate() {
                let Some(row) = k0
                    .checked_add(kk)
                    .and_then(|r| r.checked_mul(ld))
                    .and_then(|s| s.checked_add(c0))
                    .and_then(|s| sub(b, s, w))
                else {
                    return false;
                };
                for (x, &v) in d.iter_mut().zip(row) {
                    *x = v;
                }
            }
        }
        BSrc::Cols(b, ld) => {
            let mut rows: [&[f32]; NR] = [&[]; NR];
            for (jj, row) in rows.iter_mut().enumerate().take(w) {
                let Some(x) = c0
                    .checked_add(jj)
                    .and_then(|j| j.checked_mul(ld))
                    .and_then(|s| s.checked_add(k0))
                    .and_then(|s| sub(b, s, kc))
                else {
                    return false;
                };
                *row = x;
            }
            transpose_rows(&rows, kc, dst);
        }
    }
    true
}

struct StridedBlock<'a, 'b> {
    s: &'a Strided<'b>,
    bp: &'a [[f32; NR]],
    k0: usize,
    c0: usize,
    w: usize,
    first: bool,
    last: bool,
}

fn tile_strided<const R: usize>(blk: &StridedBlock, i0: usize, out: &mut [f32])
where
    Kern: Micro<R>,
{
    let s = blk.s;
    let kc = blk.bp.len();
    // A is read in place (packing it again for every panel cost more than it saved).
    let mut rows: [&[f32]; R] = [&[]; R];
    for (r, row) in rows.iter_mut().enumerate() {
        let Some(x) = i0
            .checked_add(r)
            .and_then(|i| i.checked_mul(s.lda))
            .and_then(|x| x.checked_add(blk.k0))
            .and_then(|x| sub(s.a, x, kc))
        else {
            return;
        };
        *row = x;
    }
    let mut acc = [[0.0f32; NR]; R];
    if !blk.first {
        if blk.w == NR {
            load_rows(&mut acc, s, i0, blk.c0, NR, out);
        } else {
            load_rows(&mut acc, s, i0, blk.c0, blk.w, out);
        }
    }
    Kern::run_rows(&mut acc, &rows, blk.bp);
    let bias = if blk.last { s.bias } else { None };
    if blk.w == NR {
        store_strided(&acc, s, bias, i0, blk.c0, NR, out);
    } else {
        store_strided(&acc, s, bias, i0, blk.c0, blk.w, out);
    }
}

/// Offset of `out[i0 + r][c0]`.
#[inline(always)]
fn out_at(s: &Strided, i0: usize, r: usize, c0: usize) -> Option<usize> {
    i0.checked_add(r)
        .and_then(|i| i.checked_mul(s.ldo))
        .and_then(|x| x.checked_add(c0))
}

/// Reloads the partial sums of a tile (`k` blocks after the first).
#[inline(always)]
fn load_rows<const R: usize>(
    acc: &mut [[f32; NR]; R],
    s: &Strided,
    i0: usize,
    c0: usize,
    w: usize,
    out: &[f32],
) {
    for (r, accr) in acc.iter_mut().enumerate() {
        if let Some(o) = out_at(s, i0, r, c0).and_then(|x| sub(out, x, w)) {
            for (x, &v) in accr.iter_mut().zip(o) {
                *x = v;
            }
        }
    }
}

/// Stores a tile, adding the bias (after the last `k` block).
#[inline(always)]
fn store_strided<const R: usize>(
    acc: &[[f32; NR]; R],
    s: &Strided,
    bias: Option<&[f32]>,
    i0: usize,
    c0: usize,
    w: usize,
    out: &mut [f32],
) {
    let bias = bias.and_then(|b| sub(b, c0, w));
    for (r, accr) in acc.iter().enumerate() {
        let Some(o) = out_at(s, i0, r, c0).and_then(|x| sub_mut(out, x, w)) else {
            return;
        };
        match bias {
            Some(b) => {
                for ((x, &v), &y) in o.iter_mut().zip(accr.iter()).zip(b) {
                    *x = v + y;
                }
            }
            None => {
                for (x, &v) in o.iter_mut().zip(accr.iter()) {
                    *x = v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{Rng, ok, violates};
    use std::vec;
    use std::vec::Vec;

    /// Naive `a·b` in the documented order, with the epilogue, from row-major `b`.
    fn naive(
        a: &[f32],
        b: &[f32],
        m: usize,
        k: usize,
        n: usize,
        ep: &Epilogue,
        out0: &[f32],
    ) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f32;
                for kk in 0..k {
                    s = mul_acc(s, a[i * k + kk], b[kk * n + j]);
                }
                if let Some(bias) = ep.bias {
                    s += bias[j];
                }
                let mut v = [s];
                ep.act.apply_slice(&mut v);
                let mut s = v[0];
                if let Some(r) = ep.residual {
                    s += r[i * n + j];
                }
                if ep.accumulate {
                    s += out0[i * n + j];
                }
                out[i * n + j] = s;
            }
        }
        out
    }

    fn bits(x: &[f32]) -> Vec<u32> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    const ACTS: [Act; 7] = [
        Act::None,
        Act::Relu,
        Act::Gelu,
        Act::GeluTanh,
        Act::Sigmoid,
        Act::Tanh,
        Act::Silu,
    ];

    /// Runs `drive_packed` with every tile height.
    fn all_heights(
        a: &[f32],
        m: usize,
        k: usize,
        bp: &[f32],
        n: usize,
        ep: &Epilogue,
        out0: &[f32],
    ) -> Vec<Vec<f32>> {
        let mut res = Vec::new();
        macro_rules! h {
            ($($h:literal)*) => {$({
                let mut o = out0.to_vec();
                drive_packed::<$h, KC>(a, m, k, bp, n, ep, &mut o);
                res.push(o);
                let mut o = out0.to_vec();
                drive_packed::<$h, KC_SMALL>(a, m, k, bp, n, ep, &mut o);
                res.push(o);
            })*};
        }
        h!(1 2 3 4 5 6 7 8 9 10 11 12);
        res
    }

    fn shapes(rng: &mut Rng) -> Vec<(usize, usize, usize)> {
        let mut v = vec![
            (1, 1, 1),
            (1, 7, 1),
            (5, 1, 3),
            (1, 64, 256),
            (37, 64, 192),
            (10, 256, 64),
            // One tile of `ONE_TILE_MR` rows on AVX-512 builds: full pairs, an odd last panel,
            // a partial one.
            (10, 64, 256),
            (9, 64, 48),
            (10, 40, 33),
            (13, 300, 17),
            (3, 0, 5),
            (4, 520, 33),
            (25, 33, 16),
            (11, 2, 47),
            // Several blocks of panels (`panels_per_block`), the last one odd or partial.
            (25, 128, 80),
            (23, 200, 70),
        ];
        for _ in 0..12 {
            v.push((
                1 + rng.below(30) as usize,
                1 + rng.below(70) as usize,
                1 + rng.below(70) as usize,
            ));
        }
        v
    }

    #[test]
    fn packed_matches_naive_and_portable_bit_for_bit() {
        let mut rng = Rng::new(70);
        for (m, k, n) in shapes(&mut rng) {
            let a = rng.vec(m * k);
            let b = rng.vec(k * n);
            let bias = rng.vec(n);
            let res = rng.vec(m * n);
            let out0 = rng.vec(m * n);
            let mut bp = vec![f32::NAN; packed_len(k, n)];
            ok(|| pack_b(&b, k, n, &mut bp));
            // Every combination of bias, residual and accumulate without an activation (the
            // AVX-512 two-panel tiles apply these from registers), then each activation.
            let mut eps = Vec::new();
            for t in 0..8 {
                eps.push(Epilogue {
                    bias: (t & 1 != 0).then_some(&bias[..]),
                    act: Act::None,
                    residual: (t & 2 != 0).then_some(&res[..]),
                    accumulate: t & 4 != 0,
                });
            }
            for (t, act) in ACTS.into_iter().enumerate() {
                eps.push(Epilogue {
                    bias: (t % 2 == 0).then_some(&bias[..]),
                    act,
                    residual: (t % 3 != 1).then_some(&res[..]),
                    accumulate: t % 2 == 1,
                });
            }
            for ep in &eps {
                let want = naive(&a, &b, m, k, n, ep, &out0);
                let mut got = out0.clone();
                ok(|| gemm_packed(&a, m, k, &bp, n, *ep, &mut got));
                assert_eq!(bits(&got), bits(&want), "{m}x{k}x{n} {ep:?}");
                let mut port = out0.clone();
                ok(|| gemm_packed_portable(&a, m, k, &bp, n, *ep, &mut port));
                assert_eq!(bits(&port), bits(&want), "portable {m}x{k}x{n}");
                for (h, o) in all_heights(&a, m, k, &bp, n, ep, &out0).iter().enumerate() {
                    assert_eq!(bits(o), bits(&port), "height {} {m}x{k}x{n}", h / 2 + 1);
                }
            }
        }
    }

    #[test]
    fn mul_acc_rounds_as_documented() {
        let mut rng = Rng::new(7);
        let mut cases: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                [
                    rng.f32() * 8.0 - 4.0,
                    rng.f32() * 8.0 - 4.0,
                    rng.f32() * 8.0 - 4.0,
                ]
            })
            .collect();
        // a·b + c where the separate product's rounding shows, and the special values.
        let e = f32::EPSILON;
        cases.extend([
            [1.0 + e, 1.0 - e, -1.0],
            [f32::MAX, 2.0, -f32::MAX],
            [f32::INFINITY, 0.0, 1.0],
            [f32::NAN, 1.0, 1.0],
            [-0.0, 0.0, -0.0],
            [1e-30, 1e-30, 0.0],
        ]);
        for [a, b, c] in cases {
            let got = mul_acc(c, a, b);
            let want = if FUSED {
                libm::fmaf(a, b, c)
            } else {
                c + a * b
            };
            assert!(
                got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                "mul_acc({c:e}, {a:e}, {b:e}) = {got:e}, want {want:e}"
            );
        }
        if FUSED {
            // The fused result differs from the separate one here (one rounding, not two).
            assert_ne!(mul_acc(-1.0, 1.0 + e, 1.0 - e), (1.0 + e) * (1.0 - e) - 1.0);
        }
    }

    #[test]
    fn pack_layout_and_bt() {
        // b [2][3] → one panel: rows of 16 with zero padding.
        let b = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut p = vec![9.0; packed_len(2, 3)];
        assert_eq!(p.len(), 32);
        ok(|| pack_b(&b, 2, 3, &mut p));
        let mut want = vec![0.0; 32];
        want[..3].copy_from_slice(&[1.0, 2.0, 3.0]);
        want[16..19].copy_from_slice(&[4.0, 5.0, 6.0]);
        assert_eq!(p, want);
        let bt = [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]; // [3][2]
        let mut q = vec![9.0; 32];
        ok(|| pack_bt(&bt, 2, 3, &mut q));
        assert_eq!(q, want);
        let mut rng = Rng::new(71);
        for (k, n) in [(5, 33), (1, 1), (17, 16), (3, 40)] {
            let b = rng.vec(k * n);
            let mut bt = vec![0.0; k * n];
            for kk in 0..k {
                for j in 0..n {
                    bt[j * k + kk] = b[kk * n + j];
                }
            }
            let mut p1 = vec![0.0; packed_len(k, n)];
            let mut p2 = vec![1.0; packed_len(k, n)];
            pack_b(&b, k, n, &mut p1);
            pack_bt(&bt, k, n, &mut p2);
            assert_eq!(p1, p2);
        }
        assert_eq!(packed_len(0, 5), 0);
        assert_eq!(packed_len(4, 0), 0);
        assert_eq!(packed_len(3, 17), 96);
        assert_eq!(packed_len(usize::MAX, 17), usize::MAX);
    }

    #[test]
    fn strided_matches_naive_all_heights() {
        let mut rng = Rng::new(72);
        for (m, k, n) in shapes(&mut rng) {
            // Row strides larger than the width.
            let (lda, ldb, ldo) = (k + 3, n + 2, n + 5);
            let a = rng.vec(m * lda);
            let b = rng.vec(k * ldb);
            let bias = rng.vec(n);
            let dense_a: Vec<f32> = (0..m * k).map(|x| a[(x / k) * lda + x % k]).collect();
            let dense_b: Vec<f32> = (0..k * n).map(|x| b[(x / n) * ldb + x % n]).collect();
            let want = naive(&dense_a, &dense_b, m, k, n, &Epilogue::bias(&bias), &[]);
            // The same B stored transposed with its own stride.
            let ldt = k + 1;
            let mut bt = vec![0.0; n * ldt];
            for kk in 0..k {
                for j in 0..n {
                    bt[j * ldt + kk] = dense_b[kk * n + j];
                }
            }
            for src in [BSrc::Rows(&b, ldb), BSrc::Cols(&bt, ldt)] {
                let s = Strided {
                    a: &a,
                    lda,
                    b: src,
                    bias: Some(&bias),
                    m,
                    k,
                    n,
                    ldo,
                };
                macro_rules! h {
                    ($($h:literal)*) => {$({
                        let mut o = vec![f32::NAN; m * ldo];
                        drive_strided::<$h, KC>(&s, &mut o);
                        let mut o2 = vec![f32::NAN; m * ldo];
                        drive_strided::<$h, KC_SMALL>(&s, &mut o2);
                        assert_eq!(bits(&o), bits(&o2));
                        let got: Vec<f32> = (0..m * n).map(|x| o[(x / n) * ldo + x % n]).collect();
                        assert_eq!(bits(&got), bits(&want), "height {} {m}x{k}x{n}", $h);
                        // Padding between rows is untouched.
                        for i in 0..m {
                            assert!(o[i * ldo + n..(i + 1) * ldo].iter().all(|v| v.is_nan()));
                        }
                    })*};
                }
                h!(1 2 3 4 5 6 7 8 9 10 11 12);
            }
        }
    }

    #[test]
    fn row_tiles_are_balanced() {
        let t: Vec<_> = row_tiles(37, 10).collect();
        assert_eq!(t, [(0, 10), (10, 9), (19, 9), (28, 9)]);
        let t: Vec<_> = row_tiles(10, 6).collect();
        assert_eq!(t, [(0, 5), (5, 5)]);
        assert_eq!(row_tiles(0, 6).count(), 0);
        for m in 1..60 {
            for mr in 1..=MAX_MR {
                let t: Vec<_> = row_tiles(m, mr).collect();
                assert_eq!(t.iter().map(|x| x.1).sum::<usize>(), m);
                assert!(t.iter().all(|x| x.1 >= 1 && x.1 <= mr));
                assert!(t.windows(2).all(|w| w[0].0 + w[0].1 == w[1].0));
            }
        }
        const { assert!(MR >= 1 && MR <= ONE_TILE_MR && ONE_TILE_MR <= MAX_MR) };
    }

    #[test]
    fn special_values_propagate_like_naive() {
        let (m, k, n) = (3, 4, 18);
        let mut a = vec![1.0; m * k];
        a[1] = f32::NAN;
        a[6] = f32::INFINITY;
        let mut b = vec![0.5; k * n];
        b[3] = -0.0;
        b[20] = f32::NEG_INFINITY;
        let mut bp = vec![0.0; packed_len(k, n)];
        pack_b(&b, k, n, &mut bp);
        let want = naive(&a, &b, m, k, n, &Epilogue::none(), &[]);
        let mut got = vec![0.0; m * n];
        ok(|| gemm_packed(&a, m, k, &bp, n, Epilogue::none(), &mut got));
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn broken_contracts_do_not_panic() {
        let a = [1.0f32; 64];
        let mut bp = [0.0f32; 64];
        let mut out = [0.0f32; 16];
        violates(|| pack_b(&a[..5], 2, 3, &mut bp[..32]));
        violates(|| pack_b(&a[..6], 2, 3, &mut bp[..31]));
        violates(|| pack_bt(&a[..6], 2, 3, &mut bp[..3]));
        let ep = Epilogue::none();
        violates(|| gemm_packed(&a[..3], 2, 2, &bp[..32], 3, ep, &mut out[..6]));
        violates(|| gemm_packed(&a[..4], 2, 2, &bp[..20], 3, ep, &mut out[..6]));
        violates(|| gemm_packed(&a[..4], 2, 2, &bp[..32], 3, ep, &mut out[..5]));
        violates(|| {
            gemm_packed(
                &a[..4],
                2,
                2,
                &bp[..32],
                3,
                Epilogue::bias(&a[..2]),
                &mut out[..6],
            )
        });
        let res = Epilogue {
            residual: Some(&a[..2]),
            ..Epilogue::none()
        };
        violates(|| gemm_packed(&a[..4], 2, 2, &bp[..32], 3, res, &mut out[..6]));
        violates(|| gemm_packed(&a, usize::MAX, 2, &bp, 3, ep, &mut out));
        violates(|| gemm_packed(&a, 2, usize::MAX, &bp, usize::MAX, ep, &mut out));
        violates(|| gemm_packed_portable(&a[..3], 2, 2, &bp[..32], 3, ep, &mut out[..6]));
        violates(|| gemm_packed_portable(&a, 3, usize::MAX, &bp, 5, ep, &mut out));
        // The strided engine with operands shorter than the shape.
        let s = Strided {
            a: &a[..5],
            lda: 4,
            b: BSrc::Cols(&a[..3], 4),
            bias: None,
            m: 2,
            k: 4,
            n: 3,
            ldo: 3,
        };
        gemm_strided(&s, &mut out);
        let s = Strided {
            a: &a,
            lda: usize::MAX,
            b: BSrc::Rows(&a, usize::MAX),
            bias: Some(&a[..1]),
            m: 3,
            k: 300,
            n: 40,
            ldo: usize::MAX,
        };
        gemm_strided(&s, &mut out);
    }
}
