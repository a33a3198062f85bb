//! The kernels of BLInD's layers on their own, one shape at a time:
//!
//! - `linear/*`: the matrix products in the three forms the compiler emits for a `Linear`:
//!   f32 (`gemm_packed`), int8 weights with 8-bit dynamic rows (`qgemm_dynamic`, the default
//!   int8 build) and with 16-bit rows (`qgemm_dynamic16`, `--granularity row16`). Same inputs,
//!   same bias epilogue; criterion's throughput is the product's `2 · M · N · K`.
//! - `attention/*`: the fused attention calls of the generated modules, with their layouts:
//!   the encoder's self-attention (37 tokens), the flow step's cross-attention (10 candidates ×
//!   10 waypoints against the 37 tokens) and its self-attention (10 waypoints per candidate).
//!   Throughput: `4 · queries · keys · head_dim` per head (the two products).
//!
//! `cargo bench --bench kernels` (add `-- --quick` for a faster, rougher run). Build with the
//! target features the firmware uses to see its kernels (e.g. `RUSTFLAGS="-C
//! target-cpu=native"`).

use std::hint::black_box;

use blind_compiler::ir::Tensor;
use blind_compiler::quant::quantize::quantize_weight;
use blind_runtime::attention::{self, AttnDims, Layout, Mask};
use blind_runtime::gemm::{self, Epilogue};
use blind_runtime::qgemm::{self, QEpilogue};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

/// `(M, K, N)` of the flow step's FFN (both layers), of the encoder's QKV projection and of
/// the AR head's curvature logits (ten modes a decode step).
const SHAPES: [(usize, usize, usize); 4] =
    [(100, 64, 256), (100, 256, 64), (37, 64, 192), (10, 64, 256)];

/// A deterministic value in [-1, 1) (SplitMix64).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn products(c: &mut Criterion) {
    let mut g = c.benchmark_group("linear");
    for (m, k, n) in SHAPES {
        let x = values(m * k, 1);
        let w = values(k * n, 2);
        let bias = values(n, 3);
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        let shape = format!("{m}x{k}x{n}");

        let mut wp = vec![0.0f32; gemm::packed_len(k, n)];
        gemm::pack_b(&w, k, n, &mut wp);
        let mut out = vec![0.0f32; m * n];
        g.bench_function(format!("f32/{shape}"), |b| {
            b.iter(|| {
                gemm::gemm_packed(black_box(&x), m, k, &wp, n, Epilogue::bias(&bias), &mut out)
            })
        });

        // Symmetric per-channel int8 weights, by the quantiser itself.
        let wt = Tensor::from_vec(vec![k, n], w.clone()).unwrap();
        let (w8, ws) = quantize_weight(&wt).unwrap();
        let w8 = w8.view::<i8>().unwrap();
        let mut ws = ws.view::<f32>().unwrap().to_vec();
        ws.resize(qgemm::corr_len(n), 0.0);
        let mut packed = vec![0i8; qgemm::packed_len(k, n)];
        qgemm::pack_b(w8, k, n, &mut packed);
        let mut sums = vec![0i32; qgemm::corr_len(n)];
        qgemm::column_sums(w8, k, n, &mut sums);
        let ep = QEpilogue {
            scale: &ws,
            bias: Some(&bias),
            act: gemm::Act::None,
            residual: None,
            accumulate: false,
        };
        let mut rows = vec![0.0f32; qgemm::row_params_len(m)];
        let mut s8 = vec![0u8; qgemm::scratch_len(m, k)];
        g.bench_function(format!("int8-rows8/{shape}"), |b| {
            b.iter(|| {
                qgemm::qgemm_dynamic(
                    black_box(&x),
                    m,
                    k,
                    true,
                    &packed,
                    &sums,
                    n,
                    ep,
                    &mut s8,
                    &mut rows,
                    &mut out,
                )
            })
        });
        let mut s16 = vec![0u8; qgemm::scratch16_len(m, k)];
        g.bench_function(format!("int8-rows16/{shape}"), |b| {
            b.iter(|| {
                qgemm::qgemm_dynamic16(
                    black_box(&x),
                    m,
                    k,
                    &packed,
                    n,
                    ep,
                    &mut s16,
                    &mut rows,
                    &mut out,
                )
            })
        });
    }
    g.finish();
}

/// One attention call as the generated code makes it: `q`, `k`, `v` in their layouts (`kv`
/// a QKV row block when `packed`), `dims`, the scale `1/√16`.
struct AttnCase {
    name: &'static str,
    dims: AttnDims,
    q: Layout,
    kv: Layout,
    /// Q, K and V are column blocks 0, 64 and 128 of one `[rows, 192]` tensor.
    packed: bool,
}

fn attention_calls(c: &mut Criterion) {
    let dims = |batch, q_len, kv_len| AttnDims {
        batch,
        q_heads: 4,
        kv_heads: 4,
        q_len,
        kv_len,
        head_dim: 16,
        v_head_dim: 16,
    };
    let qkv = |rows: usize| Layout {
        batch: rows * 192,
        head: 16,
        row: 192,
    };
    let cases = [
        AttnCase {
            name: "encoder-self-37x37",
            dims: dims(1, 37, 37),
            q: qkv(37),
            kv: qkv(37),
            packed: true,
        },
        AttnCase {
            name: "flow-cross-100x37",
            dims: dims(10, 10, 37),
            q: Layout::blhd(4, 10, 16),
            kv: Layout::blhd(4, 37, 16).broadcast(),
            packed: false,
        },
        AttnCase {
            name: "flow-self-10x(10x10)",
            dims: dims(10, 10, 10),
            q: qkv(10),
            kv: qkv(10),
            packed: true,
        },
    ];
    let mut g = c.benchmark_group("attention");
    for case in cases {
        let d = case.dims;
        let rows = d.batch * d.q_len;
        let (q, k, v) = if case.packed {
            let x = values(rows * 192, 4);
            (x.clone(), x[64..].to_vec(), x[128..].to_vec())
        } else {
            (values(rows * 64, 4), values(37 * 64, 5), values(37 * 64, 6))
        };
        let mut out = vec![0.0f32; rows * 64];
        let mut scores = vec![0.0f32; attention::attention_scratch_len(&d)];
        let work = 4 * d.batch * d.q_heads * d.q_len * d.kv_len * d.head_dim;
        g.throughput(Throughput::Elements(work as u64));
        g.bench_function(case.name, |b| {
            b.iter(|| {
                attention::attention(
                    black_box(&q),
                    case.q,
                    &k,
                    case.kv,
                    &v,
                    case.kv,
                    &mut out,
                    Layout::blhd(4, d.q_len, 16),
                    Mask::None,
                    &mut scores,
                    d,
                    0.25,
                    None,
                    0.0,
                )
            })
        });
    }
    g.finish();
}

criterion_group!(benches, products, attention_calls);
criterion_main!(benches);
