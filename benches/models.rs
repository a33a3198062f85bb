//! Latency of the compiled BLInD graphs and pipelines, and this core's f32 FMA peak.
//!
//! `cargo bench --bench models` (add `-- --quick` for a faster, rougher run);
//! `scripts/bench-report.sh` runs it next to onnxruntime and turns criterion's JSON
//! (`target/criterion/<group>/<case>/new/{estimates,benchmark,sample}.json`) into one table.
//! Each case declares its FLOPs (the generated `FLOPS` consts) as criterion throughput, so the
//! report reads FLOPs and times from the same files. Inputs are golden test set 0 of each graph.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use blind::models::{ar_head, encoder, flow_head};
use blind_compiler::testset::{self, TestSet};
use criterion::measurement::WallTime;
use criterion::{
    BenchmarkGroup, Criterion, SamplingMode, Throughput, criterion_group, criterion_main,
};

/// Flow candidates, as the predictor uses them.
const K: usize = flow_head::meta::K;

fn golden(graph: &str) -> TestSet {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("models/blind/{graph}/test_data_set_0"));
    testset::load(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

fn f32s<'a>(set: &'a TestSet, name: &str) -> &'a [f32] {
    let (_, t) = set.inputs.iter().find(|(n, _)| n == name).unwrap();
    t.view::<f32>().unwrap()
}

fn i64s<'a>(set: &'a TestSet, name: &str) -> &'a [i64] {
    let (_, t) = set.inputs.iter().find(|(n, _)| n == name).unwrap();
    t.view::<i64>().unwrap()
}

struct Encoder {
    arena: Box<encoder::Arena>,
    inputs: Box<encoder::Inputs>,
    outputs: Box<encoder::Outputs>,
}

impl Encoder {
    fn new() -> Self {
        let set = golden("encoder");
        let mut inputs = Box::new(encoder::Inputs::zeroed());
        inputs.speed.copy_from_slice(f32s(&set, "speed"));
        inputs.curvature.copy_from_slice(f32s(&set, "curvature"));
        inputs.indicator.copy_from_slice(i64s(&set, "indicator"));
        inputs
            .vehicle_type
            .copy_from_slice(i64s(&set, "vehicle_type"));
        Self {
            arena: Box::new(encoder::Arena::new()),
            inputs,
            outputs: Box::new(encoder::Outputs::zeroed()),
        }
    }

    fn run(&mut self) -> &[f32] {
        encoder::run(&mut self.arena, &self.inputs, &mut self.outputs);
        &self.outputs.tokens
    }
}

struct ArHead {
    arena: Box<ar_head::Arena>,
    inputs: Box<ar_head::Inputs>,
    outputs: Box<ar_head::Outputs>,
}

impl ArHead {
    fn new() -> Self {
        let set = golden("ar_head");
        let mut inputs = Box::new(ar_head::Inputs::zeroed());
        inputs.tokens.copy_from_slice(f32s(&set, "tokens"));
        Self {
            arena: Box::new(ar_head::Arena::new()),
            inputs,
            outputs: Box::new(ar_head::Outputs::zeroed()),
        }
    }

    fn run(&mut self) {
        ar_head::run(&mut self.arena, &self.inputs, &mut self.outputs);
    }
}

struct FlowHead {
    arena: Box<flow_head::Arena>,
    inputs: Box<flow_head::Inputs>,
    outputs: Box<flow_head::Outputs>,
}

impl FlowHead {
    fn new() -> Self {
        let set = golden("flow_head");
        let mut inputs = Box::new(flow_head::Inputs::zeroed());
        inputs.tokens.copy_from_slice(f32s(&set, "tokens"));
        inputs.x_t.copy_from_slice(f32s(&set, "x_t"));
        inputs.t.copy_from_slice(f32s(&set, "t"));
        Self {
            arena: Box::new(flow_head::Arena::new()),
            inputs,
            outputs: Box::new(flow_head::Outputs::zeroed()),
        }
    }

    fn run(&mut self) {
        flow_head::run(&mut self.arena, &self.inputs, &mut self.outputs);
    }

    /// The generated sampler: x ← base, then 10 Euler steps (t = s/10, x ← x + 0.1·v) with the
    /// token-only part of the graph run once. Leaves the scaled trajectories in `inputs.x_t`.
    fn sample(&mut self, base: &[f32; K * 20]) {
        let out = &mut self.inputs.x_t;
        flow_head::sample(&mut self.arena, &self.inputs.tokens, base, out);
    }
}

/// splitmix64: the same generator as `models/python/bench_ort.py`, so both sides integrate
/// from the same bases.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Flow bases [K,10,2]: candidate 0 zeros, the others N(0,1) by Box–Muller from `seed`.
fn flow_bases(seed: u64) -> [f32; K * 20] {
    let mut state = seed;
    let mut uniform = || ((splitmix64(&mut state) >> 11) + 1) as f64 / (1u64 << 53) as f64;
    let mut base = [0.0f32; K * 20];
    for x in &mut base[20..] {
        let (u1, u2) = (uniform(), uniform());
        *x = ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
    }
    base
}

fn graphs(c: &mut Criterion) {
    let mut g = group(c, "graph");
    let mut enc = Encoder::new();
    g.throughput(Throughput::Elements(encoder::FLOPS));
    g.bench_function("encoder", |b| b.iter(|| black_box(enc.run()[0])));
    let mut ar = ArHead::new();
    g.throughput(Throughput::Elements(ar_head::FLOPS));
    g.bench_function("ar_head", |b| {
        b.iter(|| {
            ar.run();
            black_box(ar.outputs.speed_bin[0])
        })
    });
    let mut flow = FlowHead::new();
    g.throughput(Throughput::Elements(flow_head::FLOPS));
    g.bench_function("flow_step", |b| {
        b.iter(|| {
            flow.run();
            black_box(flow.outputs.velocity[0])
        })
    });
    g.finish();
}

fn pipelines(c: &mut Criterion) {
    let mut g = group(c, "pipeline");
    let mut enc = Encoder::new();
    let mut ar = ArHead::new();
    g.throughput(Throughput::Elements(encoder::FLOPS + ar_head::FLOPS));
    g.bench_function("ar", |b| {
        b.iter(|| {
            ar.inputs.tokens.copy_from_slice(enc.run());
            ar.run();
            black_box(ar.outputs.speed_bin[0])
        })
    });
    let mut flow = FlowHead::new();
    let base = flow_bases(flow_head::meta::SEED as u64);
    g.throughput(Throughput::Elements(
        encoder::FLOPS + flow_head::SAMPLE_FLOPS,
    ));
    g.bench_function("flow", |b| {
        b.iter(|| {
            flow.inputs.tokens.copy_from_slice(enc.run());
            flow.sample(&base);
            black_box(flow.inputs.x_t[0])
        })
    });
    g.finish();
}

/// Peak probe: 12 independent accumulator vectors of `L` lanes, each updated x ← x·m + c per
/// iteration (fused where `FUSED`), so the loop is bound by FMA throughput, not latency:
/// 24·L FLOP per iteration. Named locals, not an array of arrays, and summed one by one: that
/// shape is what LLVM kept in registers as one vector each (checked in the x86 assembly).
const ACCS: usize = 12;
const PEAK_ITERS: usize = 1 << 13;

#[inline(always)]
fn update<const L: usize, const FUSED: bool>(a: &mut [f32; L], m: f32, c: f32) {
    for x in a.iter_mut() {
        *x = if FUSED { x.mul_add(m, c) } else { *x * m + c };
    }
}

#[inline(always)]
fn fma_loop<const L: usize, const FUSED: bool>(iters: usize) -> f32 {
    let (m, c) = (black_box(0.999_9f32), black_box(1e-4f32));
    let [
        mut a0,
        mut a1,
        mut a2,
        mut a3,
        mut a4,
        mut a5,
        mut a6,
        mut a7,
        mut a8,
        mut a9,
        mut a10,
        mut a11,
    ] = std::array::from_fn::<[f32; L], ACCS, _>(|i| [i as f32; L]);
    for _ in 0..iters {
        update::<L, FUSED>(&mut a0, m, c);
        update::<L, FUSED>(&mut a1, m, c);
        update::<L, FUSED>(&mut a2, m, c);
        update::<L, FUSED>(&mut a3, m, c);
        update::<L, FUSED>(&mut a4, m, c);
        update::<L, FUSED>(&mut a5, m, c);
        update::<L, FUSED>(&mut a6, m, c);
        update::<L, FUSED>(&mut a7, m, c);
        update::<L, FUSED>(&mut a8, m, c);
        update::<L, FUSED>(&mut a9, m, c);
        update::<L, FUSED>(&mut a10, m, c);
        update::<L, FUSED>(&mut a11, m, c);
    }
    let mut total = 0.0;
    for a in [a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11] {
        total += a.iter().sum::<f32>();
    }
    total
}

/// Portable probe for targets without one below: 4 lanes, fused only where the target's
/// baseline has FMA (aarch64 NEON: the Cortex-A78AE's own peak loop).
fn probe_portable(iters: usize) -> f32 {
    fma_loop::<4, { cfg!(any(target_arch = "aarch64", target_feature = "fma")) }>(iters)
}

/// x86 probes use the FMA intrinsics: the autovectorised loop above is kept in registers or
/// not depending on details as small as how the result is summed, and a peak measured on
/// scalar code would make every other number wrong.
#[cfg(target_arch = "x86_64")]
macro_rules! x86_probe {
    ($name:ident, $feature:literal, $set1:ident, $fmadd:ident, $add:ident, $store:ident,
     $lanes:literal) => {
        #[target_feature(enable = $feature)]
        fn $name(iters: usize) -> f32 {
            use std::arch::x86_64::*;
            let (m, c) = ($set1(black_box(0.999_9f32)), $set1(black_box(1e-4f32)));
            let mut a: [_; ACCS] = std::array::from_fn(|i| $set1(i as f32));
            for _ in 0..iters {
                // A fixed-length loop over a register-sized array: fully unrolled.
                for x in &mut a {
                    *x = $fmadd(*x, m, c);
                }
            }
            let total = a.into_iter().fold($set1(0.0), |s, x| $add(s, x));
            let mut out = [0.0f32; $lanes];
            // SAFETY: `out` holds exactly one vector of f32.
            unsafe { $store(out.as_mut_ptr(), total) };
            out.iter().sum()
        }
    };
}

#[cfg(target_arch = "x86_64")]
x86_probe!(
    probe_avx2_fma,
    "avx2,fma",
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    _mm256_storeu_ps,
    8
);

#[cfg(target_arch = "x86_64")]
x86_probe!(
    probe_avx512f,
    "avx512f",
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    _mm512_storeu_ps,
    16
);

fn peak_flops(lanes: usize) -> u64 {
    (2 * ACCS * lanes * PEAK_ITERS) as u64
}

/// The x86 probes this CPU can run; false when none.
#[cfg(target_arch = "x86_64")]
fn x86_peaks(g: &mut BenchmarkGroup<'_, WallTime>) -> bool {
    let mut probed = false;
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        g.throughput(Throughput::Elements(peak_flops(8)));
        // SAFETY: avx2 and fma were detected on this CPU just above.
        g.bench_function("avx2_fma", |b| {
            b.iter(|| unsafe { probe_avx2_fma(black_box(PEAK_ITERS)) })
        });
        probed = true;
    }
    if is_x86_feature_detected!("avx512f") {
        g.throughput(Throughput::Elements(peak_flops(16)));
        // SAFETY: avx512f was detected on this CPU just above.
        g.bench_function("avx512f", |b| {
            b.iter(|| unsafe { probe_avx512f(black_box(PEAK_ITERS)) })
        });
        probed = true;
    }
    probed
}

/// `peak/<isa>`: the report takes the fastest as this core's peak.
fn peak(c: &mut Criterion) {
    let mut g = group(c, "peak");
    #[cfg(target_arch = "x86_64")]
    let probed = x86_peaks(&mut g);
    #[cfg(not(target_arch = "x86_64"))]
    let probed = false;
    if !probed {
        g.throughput(Throughput::Elements(peak_flops(4)));
        g.bench_function("portable", |b| {
            b.iter(|| probe_portable(black_box(PEAK_ITERS)))
        });
    }
    g.finish();
}

/// Flat sampling (every sample the same number of iterations) with many short samples: on a
/// shared machine the median then skips the moments another process holds the core.
fn group<'a>(c: &'a mut Criterion, name: &str) -> BenchmarkGroup<'a, WallTime> {
    let mut g = c.benchmark_group(name);
    g.sampling_mode(SamplingMode::Flat);
    g
}

/// Short by design (2 shared cores): 40 samples, 0.5 s warm-up, 2 s measurement per case.
/// Command-line flags (`--quick`, `--sample-size`, `--measurement-time`, a filter) override.
fn config() -> Criterion {
    Criterion::default()
        .sample_size(40)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .nresamples(20_000)
        .without_plots()
}

criterion_group! {
    name = benches;
    config = config();
    targets = peak, graphs, pipelines
}
criterion_main!(benches);
