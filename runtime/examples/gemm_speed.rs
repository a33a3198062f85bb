//! Times the GEMM kernels on the BLInD shapes and an FMA-bound peak loop (std example, not a
//! test): `cargo run --release -p blind-runtime --example gemm_speed`, with and without
//! `RUSTFLAGS="-C target-cpu=native"`. Prints GFLOP/s (best of several timed batches) and the
//! share of the measured peak. A single argument filters the shapes by name. The GEMM columns:
//! time and GFLOP/s of `gemm_packed` (B hot in L1), then GFLOP/s of the strided
//! `linalg::gemm`, of the portable packed kernel, and of `gemm_packed` with B streaming from L2
//! (twelve copies used in turn, as a model's layers).

use std::hint::black_box;
use std::time::Instant;

use blind_runtime::attention::{self, AttnDims, Layout, Mask};
use blind_runtime::gemm::{self, Act, Epilogue};
use blind_runtime::linalg;

/// Seconds per call: the best of 40 batches of at least 3 ms each (the best batch is the one
/// least disturbed by other processes on a shared machine).
fn time(mut f: impl FnMut()) -> f64 {
    for _ in 0..10 {
        f();
    }
    let mut best = f64::MAX;
    for _ in 0..40 {
        let t = Instant::now();
        let mut it = 0u32;
        while t.elapsed().as_secs_f64() < 0.003 {
            f();
            it += 1;
        }
        best = best.min(t.elapsed().as_secs_f64() / f64::from(it));
    }
    best
}

/// `C` independent chains of `L`-lane `x = x·c + d`, as FMA (`f32::mul_add`) or separate
/// multiply and add; 2 flops per lane and step.
#[inline(never)]
fn peak<const FMA: bool, const L: usize, const C: usize>(steps: usize) -> f32 {
    let mut acc = [[0.0f32; L]; C];
    for (r, row) in acc.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (r * L + j) as f32 * 1e-3;
        }
    }
    let c = black_box(0.999_9f32);
    let d = black_box(1e-4f32);
    macro_rules! step {
        ($($r:literal)*) => {$(
            if let Some(row) = acc.get_mut($r) {
                for v in row.iter_mut() {
                    *v = if FMA { v.mul_add(c, d) } else { *v * c + d };
                }
            }
        )*};
    }
    for _ in 0..steps {
        step!(0 1 2 3 4 5 6 7 8 9 10 11);
    }
    acc.iter().flatten().sum()
}

fn peak_gflops<const FMA: bool, const L: usize, const C: usize>() -> f64 {
    let steps = 10_000;
    let s = time(|| {
        black_box(peak::<FMA, L, C>(black_box(steps)));
    });
    (steps * L * C * 2) as f64 / s / 1e9
}

/// The best of a few register-friendly chain shapes (12 chains of 4, 8 or 16 lanes).
fn peak_best<const FMA: bool>() -> f64 {
    peak_gflops::<FMA, 4, 12>()
        .max(peak_gflops::<FMA, 8, 12>())
        .max(peak_gflops::<FMA, 16, 12>())
}

struct Rng(u64);
impl Rng {
    fn f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f32()).collect()
    }
}

fn main() {
    let filter = std::env::args().nth(1);
    let features: Vec<&str> = [
        ("sse2", cfg!(target_feature = "sse2")),
        ("avx", cfg!(target_feature = "avx")),
        ("avx2", cfg!(target_feature = "avx2")),
        ("fma", cfg!(target_feature = "fma")),
        ("avx512f", cfg!(target_feature = "avx512f")),
        ("neon", cfg!(target_feature = "neon")),
    ]
    .iter()
    .filter(|f| f.1)
    .map(|f| f.0)
    .collect();
    println!(
        "target features: {features:?}; tile MR = {} rows × NR = {}",
        gemm::MR,
        gemm::NR
    );
    let fma = peak_best::<true>();
    let muladd = peak_best::<false>();
    println!("peak loop: FMA {fma:.1} GFLOP/s, separate mul+add {muladd:.1} GFLOP/s");
    let peak = fma.max(muladd);
    println!(
        "{:<34} {:>9} {:>8} {:>7} {:>9} {:>9} {:>9}",
        "shape m×k·k×n", "µs/call", "GFLOP/s", "%peak", "strided", "portable", "B from L2"
    );
    let shapes: &[(&str, usize, usize, usize)] = &[
        ("encoder qkv", 37, 64, 192),
        ("encoder out-proj", 37, 64, 64),
        ("encoder ffn1", 37, 64, 256),
        ("encoder ffn2", 37, 256, 64),
        ("ar gru input-proj", 10, 256, 192),
        ("ar gru recurrent", 10, 64, 192),
        ("ar logits", 10, 128, 256),
        ("flow proj", 100, 64, 64),
        ("flow ffn1", 100, 64, 256),
        ("flow ffn2", 100, 256, 64),
        ("flow k/v proj", 370, 64, 64),
        ("large", 256, 256, 256),
    ];
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    for &(name, m, k, n) in shapes {
        if filter.as_deref().is_some_and(|f| !name.contains(f)) {
            continue;
        }
        let a = rng.vec(m * k);
        let b = rng.vec(k * n);
        let bias = rng.vec(n);
        let mut bp = vec![0.0; gemm::packed_len(k, n)];
        gemm::pack_b(&b, k, n, &mut bp);
        let mut out = vec![0.0; m * n];
        let ep = Epilogue {
            bias: Some(&bias),
            act: Act::None,
            residual: None,
            accumulate: false,
        };
        let flops = 2.0 * (m * k * n) as f64;
        let t = time(|| {
            gemm::gemm_packed(black_box(&a), m, k, &bp, n, ep, &mut out);
            black_box(&out);
        });
        let ts = time(|| {
            linalg::gemm(black_box(&a), &b, Some(&bias), &mut out, m, k, n);
            black_box(&out);
        });
        let tp = time(|| {
            gemm::gemm_packed_portable(black_box(&a), m, k, &bp, n, ep, &mut out);
            black_box(&out);
        });
        // As in a model, where every layer has its own weights: 12 copies of B used in turn
        // (together beyond L1 and most of L2), so B streams from L2 or further.
        let copies: Vec<Vec<f32>> = (0..12).map(|_| bp.clone()).collect();
        let mut turn = 0;
        let tc = time(|| {
            turn = (turn + 1) % copies.len();
            gemm::gemm_packed(black_box(&a), m, k, &copies[turn], n, ep, &mut out);
            black_box(&out);
        });
        let g = flops / t / 1e9;
        println!(
            "{:<34} {:>9.2} {:>8.1} {:>6.0}% {:>8.1}G {:>8.1}G {:>8.1}G",
            format!("{name} {m}×{k}·{k}×{n}"),
            t * 1e6,
            g,
            100.0 * g / peak,
            flops / ts / 1e9,
            flops / tp / 1e9,
            flops / tc / 1e9
        );
    }
    attention_speed(filter.as_deref());
    kernels_speed(filter.as_deref());
}

/// Times the other hot kernels on BLInD shapes (µs per call).
fn kernels_speed(filter: Option<&str>) {
    use blind_runtime::elementwise::{self, BinOp};
    use blind_runtime::gru::{self, GruDims};
    use blind_runtime::norm;
    let mut rng = Rng(0x1234_5678_9ABC_DEF1);
    let report = |name: &str, t: f64| {
        if filter.is_none_or(|f| name.contains(f)) {
            println!("{name:<44} {:>9.2} µs", t * 1e6);
        }
    };
    let x = rng.vec(37 * 64);
    let (g, b) = (rng.vec(64), rng.vec(64));
    let mut y = vec![0.0; x.len()];
    report(
        "layer_norm 37×64",
        time(|| {
            norm::layer_norm(black_box(&x), Some(&g), Some(&b), &mut y, 37, 64, 1e-5);
            black_box(&y);
        }),
    );
    let mut s = rng.vec(4 * 37 * 37);
    report(
        "softmax 4×37×37 (last axis)",
        time(|| {
            norm::softmax_inplace(black_box(&mut s), 4 * 37, 37, 1);
        }),
    );
    let xs: Vec<f32> = rng.vec(4 * 37 * 37).iter().map(|v| v * 8.0 - 8.0).collect();
    let mut ys = vec![0.0; xs.len()];
    // One loop per function (a function pointer would keep every call scalar).
    macro_rules! per_element {
        ($($name:literal: $f:path;)*) => {$(
            report(
                $name,
                time(|| {
                    for (y, &x) in ys.iter_mut().zip(black_box(&xs)) {
                        *y = $f(x);
                    }
                    black_box(&ys);
                }),
            );
        )*};
    }
    per_element! {
        "expf ×5476 (libm's bits)": blind_runtime::math::expf;
        "exp_fast ×5476": blind_runtime::math::exp_fast;
        "sigmoid ×5476": blind_runtime::math::sigmoid;
        "tanh ×5476": blind_runtime::math::tanh;
        "erf ×5476": blind_runtime::math::erf;
    }
    let mut acc = rng.vec(37 * 192);
    let bias = rng.vec(192);
    report(
        "binary_inplace add row bias [37,192]+[192]",
        time(|| {
            elementwise::binary_inplace(
                BinOp::Add,
                black_box(&mut acc),
                &bias,
                &[0, 1],
                &[37, 192],
                true,
            );
        }),
    );
    report(
        "binary_inplace mul scalar [37,192]·[]",
        time(|| {
            elementwise::binary_inplace(
                BinOp::Mul,
                black_box(&mut acc),
                &bias[..1],
                &[0, 0],
                &[37, 192],
                true,
            );
        }),
    );
    let a2 = rng.vec(37 * 192);
    let mut o2 = vec![0.0; 37 * 192];
    report(
        "binary add [37,192]+[37,192]",
        time(|| {
            elementwise::binary(
                BinOp::Add,
                black_box(&a2),
                &[192, 1],
                &acc,
                &[192, 1],
                &mut o2,
                &[37, 192],
            );
            black_box(&o2);
        }),
    );
    let d = GruDims {
        seq: 1,
        batch: 10,
        input: 256,
        hidden: 64,
    };
    let xg = rng.vec(10 * 256);
    let w = rng.vec(3 * 64 * 256);
    let r = rng.vec(3 * 64 * 64);
    let bb = rng.vec(6 * 64);
    let h0 = rng.vec(10 * 64);
    let mut yh = vec![0.0; 10 * 64];
    let mut scratch = vec![0.0; gru::gru_scratch_len(&d)];
    report(
        "gru step batch 10, input 256, hidden 64",
        time(|| {
            gru::gru(
                black_box(&xg),
                &w,
                &r,
                Some(&bb),
                Some(&h0),
                None,
                0,
                Some(&mut yh),
                &mut scratch,
                d,
                false,
                false,
                None,
            );
            black_box(&yh);
        }),
    );
    let mut wp = vec![0.0; gru::gru_w_packed_len(256, 64)];
    let mut rp = vec![0.0; gru::gru_r_packed_len(64)];
    gru::pack_gru_w(&w, 256, 64, &mut wp);
    gru::pack_gru_r(&r, 64, &mut rp);
    report(
        "gru_packed step batch 10, input 256, hidden 64",
        time(|| {
            gru::gru_packed(
                black_box(&xg),
                &wp,
                &rp,
                Some(&bb),
                Some(&h0),
                None,
                0,
                Some(&mut yh),
                &mut scratch,
                d,
                false,
                false,
                None,
            );
            black_box(&yh);
        }),
    );
}

/// Times [`attention::attention`] on the BLInD attention shapes (4 heads of 16), with the full
/// scratch (`q_len·kv_len`) and with one row of scratch (`kv_len`).
fn attention_speed(filter: Option<&str>) {
    let cases: &[(&str, usize, usize, usize)] = &[
        ("attn encoder self 37×37", 1, 37, 37),
        ("attn flow cross 10×37 ×10", 10, 10, 37),
        // The flow head's hoisted keys and values are shared by the 10 candidates: their 100
        // query rows meet one set of keys (the kernel merges the batch into the rows).
        ("attn flow cross 100×37 shared K/V", 1, 100, 37),
        ("attn flow self 10×10 ×10", 10, 10, 10),
    ];
    let mut rng = Rng(0x2545_F491_4F6C_DD1D);
    println!(
        "{:<34} {:>9} {:>8} {:>12}",
        "attention (4 heads × 16)", "µs/call", "GFLOP/s", "µs 1-row"
    );
    for &(name, batch, q_len, kv_len) in cases {
        if filter.is_some_and(|f| !name.contains(f)) {
            continue;
        }
        let (heads, hd) = (4, 16);
        let d = AttnDims {
            batch,
            q_heads: heads,
            kv_heads: heads,
            q_len,
            kv_len,
            head_dim: hd,
            v_head_dim: hd,
        };
        let q = rng.vec(batch * q_len * heads * hd);
        let k = rng.vec(batch * kv_len * heads * hd);
        let v = rng.vec(batch * kv_len * heads * hd);
        let mut out = vec![0.0; q.len()];
        let (ql, kl) = (
            Layout::blhd(heads, q_len, hd),
            Layout::blhd(heads, kv_len, hd),
        );
        let run = |scratch: usize, out: &mut [f32]| {
            let mut s = vec![0.0; scratch];
            time(|| {
                attention::attention(
                    black_box(&q),
                    ql,
                    &k,
                    kl,
                    &v,
                    kl,
                    out,
                    ql,
                    Mask::None,
                    &mut s,
                    d,
                    0.25,
                    None,
                    0.0,
                );
                black_box(&out);
            })
        };
        let t = run(attention::attention_scratch_len(&d), &mut out);
        let t1 = run(kv_len, &mut out);
        let flops = 4.0 * (batch * heads * q_len * kv_len * hd) as f64;
        println!(
            "{:<34} {:>9.2} {:>8.1} {:>12.2}",
            name,
            t * 1e6,
            flops / t / 1e9,
            t1 * 1e6
        );
    }
}
