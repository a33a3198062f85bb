//! Latency of the compiled BLInD graphs and pipelines in f32 and int8, of tract and of the
//! reference interpreter on the same graphs, and this core's f32 FMA and int8 dot-product
//! peaks.
//!
//! `cargo bench --bench models` (add `-- --quick` for a faster, rougher run);
//! `scripts/bench-report.sh` runs it next to onnxruntime and turns criterion's JSON
//! (`target/criterion/<group>/<case>/new/{estimates,benchmark,sample}.json`) into one table.
//! Each case declares its FLOPs (the generated `FLOPS` consts) as criterion throughput, so the
//! report reads FLOPs and times from the same files. Inputs are golden test set 0 of each graph.
//! With `BENCH_WORK_JSON=FILE` the bench also writes each case's FLOPs and the part of them
//! done in int8 GEMMs (the generated `INT8_OPS` consts), which the report's int8 Orin estimate
//! needs.

// `tests/tract.rs` uses the rest of the module (the outputs, for the golden check).
#[allow(dead_code)]
#[path = "../tests/support/tract.rs"]
mod tract;

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use blind::models::{ar_head, ar_head_int8, encoder, encoder_int8, flow_head, flow_head_int8};
use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::{Graph, Tensor};
use blind_compiler::passes;
use blind_compiler::quant::{self, CalibSet, QuantConfig};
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

/// The encoder of generated module `$m` on golden set 0.
macro_rules! encoder_runner {
    ($name:ident, $m:ident) => {
        struct $name {
            arena: Box<$m::Arena>,
            inputs: Box<$m::Inputs>,
            outputs: Box<$m::Outputs>,
        }

        impl $name {
            fn new() -> Self {
                let set = golden("encoder");
                let mut inputs = Box::new($m::Inputs::zeroed());
                inputs.speed.copy_from_slice(f32s(&set, "speed"));
                inputs.curvature.copy_from_slice(f32s(&set, "curvature"));
                inputs.indicator.copy_from_slice(i64s(&set, "indicator"));
                inputs
                    .vehicle_type
                    .copy_from_slice(i64s(&set, "vehicle_type"));
                Self {
                    arena: Box::new($m::Arena::new()),
                    inputs,
                    outputs: Box::new($m::Outputs::zeroed()),
                }
            }

            fn run(&mut self) -> &[f32] {
                $m::run(&mut self.arena, &self.inputs, &mut self.outputs);
                &self.outputs.tokens
            }
        }
    };
}

/// The AR head of generated module `$m` on golden set 0.
macro_rules! ar_head_runner {
    ($name:ident, $m:ident) => {
        struct $name {
            arena: Box<$m::Arena>,
            inputs: Box<$m::Inputs>,
            outputs: Box<$m::Outputs>,
        }

        impl $name {
            fn new() -> Self {
                let set = golden("ar_head");
                let mut inputs = Box::new($m::Inputs::zeroed());
                inputs.tokens.copy_from_slice(f32s(&set, "tokens"));
                Self {
                    arena: Box::new($m::Arena::new()),
                    inputs,
                    outputs: Box::new($m::Outputs::zeroed()),
                }
            }

            fn run(&mut self) {
                $m::run(&mut self.arena, &self.inputs, &mut self.outputs);
            }
        }
    };
}

/// The flow head of generated module `$m` on golden set 0.
macro_rules! flow_head_runner {
    ($name:ident, $m:ident) => {
        struct $name {
            arena: Box<$m::Arena>,
            inputs: Box<$m::Inputs>,
            outputs: Box<$m::Outputs>,
        }

        impl $name {
            fn new() -> Self {
                let set = golden("flow_head");
                let mut inputs = Box::new($m::Inputs::zeroed());
                inputs.tokens.copy_from_slice(f32s(&set, "tokens"));
                inputs.x_t.copy_from_slice(f32s(&set, "x_t"));
                inputs.t.copy_from_slice(f32s(&set, "t"));
                Self {
                    arena: Box::new($m::Arena::new()),
                    inputs,
                    outputs: Box::new($m::Outputs::zeroed()),
                }
            }

            fn run(&mut self) {
                $m::run(&mut self.arena, &self.inputs, &mut self.outputs);
            }

            /// The generated sampler: x ← base, then 10 Euler steps (t = s/10, x ← x + 0.1·v)
            /// with the token-only part of the graph run once. Leaves the scaled trajectories
            /// in `inputs.x_t`.
            fn sample(&mut self, base: &[f32; K * 20]) {
                let out = &mut self.inputs.x_t;
                $m::sample(&mut self.arena, &self.inputs.tokens, base, out);
            }
        }
    };
}

encoder_runner!(Encoder, encoder);
encoder_runner!(EncoderInt8, encoder_int8);
ar_head_runner!(ArHead, ar_head);
ar_head_runner!(ArHeadInt8, ar_head_int8);
flow_head_runner!(FlowHead, flow_head);
flow_head_runner!(FlowHeadInt8, flow_head_int8);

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

/// graph/{encoder,ar_head,flow_step}: one `run` of each module; `$sfx` names the precision.
macro_rules! graph_cases {
    ($g:ident, $sfx:literal, $enc:ident: $em:ident, $ar:ident: $am:ident, $flow:ident: $fm:ident) => {{
        let mut enc = $enc::new();
        $g.throughput(Throughput::Elements($em::FLOPS));
        $g.bench_function(concat!("encoder", $sfx), |b| {
            b.iter(|| black_box(enc.run()[0]))
        });
        let mut ar = $ar::new();
        $g.throughput(Throughput::Elements($am::FLOPS));
        $g.bench_function(concat!("ar_head", $sfx), |b| {
            b.iter(|| {
                ar.run();
                black_box(ar.outputs.speed_bin[0])
            })
        });
        let mut flow = $flow::new();
        $g.throughput(Throughput::Elements($fm::FLOPS));
        $g.bench_function(concat!("flow_step", $sfx), |b| {
            b.iter(|| {
                flow.run();
                black_box(flow.outputs.velocity[0])
            })
        });
    }};
}

/// pipeline/{ar,flow}: encoder + AR head; encoder + the generated sampler (10 Euler steps).
macro_rules! pipeline_cases {
    ($g:ident, $sfx:literal, $enc:ident: $em:ident, $ar:ident: $am:ident, $flow:ident: $fm:ident) => {{
        let mut enc = $enc::new();
        let mut ar = $ar::new();
        $g.throughput(Throughput::Elements($em::FLOPS + $am::FLOPS));
        $g.bench_function(concat!("ar", $sfx), |b| {
            b.iter(|| {
                ar.inputs.tokens.copy_from_slice(enc.run());
                ar.run();
                black_box(ar.outputs.speed_bin[0])
            })
        });
        let mut flow = $flow::new();
        let base = flow_bases($fm::meta::SEED as u64);
        $g.throughput(Throughput::Elements($em::FLOPS + $fm::SAMPLE_FLOPS));
        $g.bench_function(concat!("flow", $sfx), |b| {
            b.iter(|| {
                flow.inputs.tokens.copy_from_slice(enc.run());
                flow.sample(&base);
                black_box(flow.inputs.x_t[0])
            })
        });
    }};
}

fn graphs(c: &mut Criterion) {
    let mut g = group(c, "graph");
    graph_cases!(g, "", Encoder: encoder, ArHead: ar_head, FlowHead: flow_head);
    graph_cases!(g, "_int8", EncoderInt8: encoder_int8, ArHeadInt8: ar_head_int8,
        FlowHeadInt8: flow_head_int8);
    g.finish();
}

fn pipelines(c: &mut Criterion) {
    let mut g = group(c, "pipeline");
    pipeline_cases!(g, "", Encoder: encoder, ArHead: ar_head, FlowHead: flow_head);
    pipeline_cases!(g, "_int8", EncoderInt8: encoder_int8, ArHeadInt8: ar_head_int8,
        FlowHeadInt8: flow_head_int8);
    g.finish();
}

fn model_path(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// The shipped ONNX graph `graph` as imported.
fn imported(graph: &str) -> Graph {
    let path = model_path(&format!("models/blind/{graph}.onnx"));
    import::load(&path, &ImportOptions::default())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The graph the generated f32 module was made from (imported and optimised).
fn optimized(graph: &str) -> Graph {
    let mut g = imported(graph);
    passes::optimize(&mut g).unwrap_or_else(|e| panic!("{graph}: {e}"));
    g
}

/// The FLOPs of a graph after folding, before the fusion rewrites (the first figure of
/// `blindc inspect`'s FLOPs line): what an implementation without our algebra rewrites and
/// hoisting computes, as onnxruntime and tract do.
fn folded_flops(graph: &str) -> u64 {
    let mut g = imported(graph);
    passes::simplify(&mut g).unwrap_or_else(|e| panic!("{graph}: {e}"));
    passes::flops(&g)
}

/// The graph the generated int8 module was made from: `optimized`, then quantised as
/// `build.rs` does it (calibrated on `data/calib/<graph>.npz`, the default method).
fn quantized(graph: &str) -> Graph {
    let mut g = optimized(graph);
    let calib = model_path(&format!("data/calib/{graph}.npz"));
    let set = CalibSet::load(&calib, &g).unwrap_or_else(|e| panic!("{}: {e}", calib.display()));
    quant::quantize_graph(&mut g, &set, &QuantConfig::default(), |_, _| {})
        .unwrap_or_else(|e| panic!("{graph}: {e}"));
    g
}

fn slot(g: &Graph, name: &str) -> usize {
    g.inputs
        .iter()
        .position(|&i| g.values[i].name == name)
        .unwrap_or_else(|| panic!("{}: no input '{name}'", g.source))
}

fn run_interp(interp: &Interpreter, inputs: &[Tensor]) -> Vec<Tensor> {
    interp
        .run(inputs)
        .unwrap_or_else(|e| panic!("interpreter: {e}"))
}

/// The reference interpreter (the compiler's oracle, one op at a time on heap tensors) on the
/// graphs the modules were generated from: the f32 graphs and the quantised ones. The flow
/// pipeline runs the whole flow graph per Euler step (the interpreter does not hoist), so its
/// FLOPs are the encoder's plus 10 × the flow head's.
fn interpreter(c: &mut Criterion) {
    let mut g = group(c, "interp");
    // A flow pipeline takes tenths of a second here: criterion's smallest sample count.
    g.sample_size(10);
    let (enc_set, ar_set, flow_set) = (golden("encoder"), golden("ar_head"), golden("flow_head"));
    for (sfx, make) in [("", optimized as fn(&str) -> Graph), ("_int8", quantized)] {
        let (enc_g, ar_g, flow_g) = (make("encoder"), make("ar_head"), make("flow_head"));
        let (enc, ar, flow) = (
            Interpreter::new(&enc_g).unwrap(),
            Interpreter::new(&ar_g).unwrap(),
            Interpreter::new(&flow_g).unwrap(),
        );
        let enc_in = testset::inputs_for(&enc_g, &enc_set).unwrap();
        let ar_in = testset::inputs_for(&ar_g, &ar_set).unwrap();
        let flow_in = testset::inputs_for(&flow_g, &flow_set).unwrap();
        let (enc_f, ar_f, flow_f) = (
            passes::flops(&enc_g),
            passes::flops(&ar_g),
            passes::flops(&flow_g),
        );
        g.throughput(Throughput::Elements(enc_f));
        g.bench_function(format!("encoder{sfx}"), |b| {
            b.iter(|| run_interp(&enc, &enc_in))
        });
        g.throughput(Throughput::Elements(ar_f));
        g.bench_function(format!("ar_head{sfx}"), |b| {
            b.iter(|| run_interp(&ar, &ar_in))
        });
        g.throughput(Throughput::Elements(flow_f));
        g.bench_function(format!("flow_step{sfx}"), |b| {
            b.iter(|| run_interp(&flow, &flow_in))
        });

        let ar_tokens = slot(&ar_g, "tokens");
        g.throughput(Throughput::Elements(enc_f + ar_f));
        g.bench_function(format!("pipeline_ar{sfx}"), |b| {
            b.iter(|| {
                let tokens = run_interp(&enc, &enc_in).swap_remove(0);
                let mut ins = ar_in.clone();
                ins[ar_tokens] = tokens;
                run_interp(&ar, &ins)
            })
        });
        let (tok, x_t, t) = (
            slot(&flow_g, "tokens"),
            slot(&flow_g, "x_t"),
            slot(&flow_g, "t"),
        );
        let base = flow_bases(flow_head::meta::SEED as u64);
        let steps = flow_head::EULER_STEPS;
        g.throughput(Throughput::Elements(enc_f + steps as u64 * flow_f));
        g.bench_function(format!("pipeline_flow{sfx}"), |b| {
            b.iter(|| {
                let mut ins = flow_in.clone();
                ins[tok] = run_interp(&enc, &enc_in).swap_remove(0);
                let mut x = base.to_vec();
                for i in 0..steps {
                    ins[x_t] = Tensor::from_vec(vec![K, 10, 2], x.clone()).unwrap();
                    ins[t] = Tensor::from_vec(vec![K], vec![i as f32 / steps as f32; K]).unwrap();
                    let v = run_interp(&flow, &ins);
                    let v = v[0].view::<f32>().unwrap();
                    for (x, v) in x.iter_mut().zip(v) {
                        *x += 0.1 * *v;
                    }
                }
                black_box(x[0])
            })
        });
    }
    g.finish();
}

/// tract (`tract-onnx`, its optimised plan; see `tests/support/tract.rs`) on the same ONNX
/// files and golden inputs. Like onnxruntime it runs the whole flow graph per Euler step (the
/// cross-attention keys and values included) with the Euler update outside, so its flow
/// pipeline's FLOPs are the encoder's plus 10 × the flow head's.
fn tract(c: &mut Criterion) {
    let load = |graph: &str| {
        let plan = tract::load(&model_path(&format!("models/blind/{graph}.onnx")))
            .unwrap_or_else(|e| panic!("{e}"));
        let inputs = plan
            .inputs_of(&golden(graph))
            .unwrap_or_else(|e| panic!("{graph}: {e}"));
        (plan, inputs)
    };
    let (enc, enc_in) = load("encoder");
    let (ar, ar_in) = load("ar_head");
    let (flow, flow_in) = load("flow_head");
    let flops = |graph: &str| passes::flops(&optimized(graph));
    let (enc_f, ar_f, flow_f) = (flops("encoder"), flops("ar_head"), flops("flow_head"));

    let mut g = group(c, "tract");
    g.throughput(Throughput::Elements(enc_f));
    g.bench_function("encoder", |b| b.iter(|| enc.run(enc_in.clone())));
    g.throughput(Throughput::Elements(ar_f));
    g.bench_function("ar_head", |b| b.iter(|| ar.run(ar_in.clone())));
    g.throughput(Throughput::Elements(flow_f));
    g.bench_function("flow_step", |b| b.iter(|| flow.run(flow_in.clone())));

    let ar_tokens = ar.input("tokens");
    g.throughput(Throughput::Elements(enc_f + ar_f));
    g.bench_function("pipeline_ar", |b| {
        b.iter(|| {
            let mut ins = ar_in.clone();
            ins[ar_tokens] = enc.run(enc_in.clone()).swap_remove(0);
            ar.run(ins)
        })
    });
    let (tok, x_t, t) = (flow.input("tokens"), flow.input("x_t"), flow.input("t"));
    let base = flow_bases(flow_head::meta::SEED as u64);
    let steps = flow_head::EULER_STEPS;
    let value = |shape: Vec<usize>, v: Vec<f32>| {
        tract::to_tract(&Tensor::from_vec(shape, v).unwrap()).unwrap()
    };
    g.throughput(Throughput::Elements(enc_f + steps as u64 * flow_f));
    g.bench_function("pipeline_flow", |b| {
        b.iter(|| {
            let mut ins = flow_in.clone();
            ins[tok] = enc.run(enc_in.clone()).swap_remove(0);
            let mut x = base.to_vec();
            for i in 0..steps {
                ins[x_t] = value(vec![K, 10, 2], x.clone());
                ins[t] = value(vec![K], vec![i as f32 / steps as f32; K]);
                let v = flow.run(ins.clone());
                let v = tract::elements::<f32>(&v[0]).unwrap();
                for (x, v) in x.iter_mut().zip(v) {
                    *x += 0.1 * *v;
                }
            }
            black_box(x[0])
        })
    });
    g.finish();
}

/// With `BENCH_WORK_JSON=FILE`: each module case's FLOPs and the part done in int8 GEMMs
/// (`graph/<case>` and `pipeline/<case>` as in criterion's folders), and for the f32 cases
/// their FLOPs after folding ([`folded_flops`]; the flow pipeline: the encoder's and ten times
/// the whole flow graph's, as onnxruntime runs it).
fn work(_: &mut Criterion) {
    let Some(path) = std::env::var_os("BENCH_WORK_JSON") else {
        return;
    };
    let (enc_f, ar_f, flow_f) = (
        folded_flops("encoder"),
        folded_flops("ar_head"),
        folded_flops("flow_head"),
    );
    let steps = flow_head::EULER_STEPS as u64;
    let folded = [
        ("graph/encoder", enc_f),
        ("graph/ar_head", ar_f),
        ("graph/flow_step", flow_f),
        ("pipeline/ar", enc_f + ar_f),
        ("pipeline/flow", enc_f + steps * flow_f),
    ];
    let cases: [(&str, u64, u64); 10] = [
        ("graph/encoder", encoder::FLOPS, 0),
        ("graph/ar_head", ar_head::FLOPS, 0),
        ("graph/flow_step", flow_head::FLOPS, 0),
        ("pipeline/ar", encoder::FLOPS + ar_head::FLOPS, 0),
        ("pipeline/flow", encoder::FLOPS + flow_head::SAMPLE_FLOPS, 0),
        (
            "graph/encoder_int8",
            encoder_int8::FLOPS,
            encoder_int8::INT8_OPS,
        ),
        (
            "graph/ar_head_int8",
            ar_head_int8::FLOPS,
            ar_head_int8::INT8_OPS,
        ),
        (
            "graph/flow_step_int8",
            flow_head_int8::FLOPS,
            flow_head_int8::INT8_OPS,
        ),
        (
            "pipeline/ar_int8",
            encoder_int8::FLOPS + ar_head_int8::FLOPS,
            encoder_int8::INT8_OPS + ar_head_int8::INT8_OPS,
        ),
        (
            "pipeline/flow_int8",
            encoder_int8::FLOPS + flow_head_int8::SAMPLE_FLOPS,
            encoder_int8::INT8_OPS + flow_head_int8::SAMPLE_INT8_OPS,
        ),
    ];
    let rows: Vec<String> = cases
        .iter()
        .map(|(case, flops, int8)| {
            let folded = folded
                .iter()
                .find(|(c, _)| c == case)
                .map_or(String::new(), |(_, f)| format!(", \"folded_flops\": {f}"));
            format!("  \"{case}\": {{\"flops\": {flops}, \"int8_ops\": {int8}{folded}}}")
        })
        .collect();
    let json = format!("{{\n{}\n}}\n", rows.join(",\n"));
    if let Err(e) = std::fs::write(&path, json) {
        eprintln!("BENCH_WORK_JSON: {}: {e}", PathBuf::from(path).display());
    }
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

/// int8 peak probes: `ACCS` independent i32 accumulator vectors, each taking the dot products
/// of four u8 × i8 pairs per lane per iteration (what `vpdpbusd` and the qgemm tile compute),
/// so the loop is bound by the dot-product throughput: 2·4·lanes ops per accumulator.
fn peak_int8_ops(lanes: usize) -> u64 {
    (2 * 4 * ACCS * lanes * PEAK_ITERS) as u64
}

/// Portable int8 probe, for targets without those below: 16-lane i32 accumulators, each
/// lane adding the dot product of its own four bytes (as u8) with four i8 weights, in plain
/// Rust (what LLVM makes of it for the enabled features). The operands come from the
/// accumulator itself, so nothing is loop-invariant and nothing can be hoisted.
fn probe_int8_portable(iters: usize) -> i32 {
    const L: usize = 16;
    let w: [i8; 4] = black_box([3, -5, 7, -2]);
    let mut acc: [[i32; L]; ACCS] =
        std::array::from_fn(|j| std::array::from_fn(|l| (j + l) as i32));
    for _ in 0..iters {
        for accj in &mut acc {
            for x in accj.iter_mut() {
                let a = x.to_le_bytes();
                let mut s = 0i32;
                for q in 0..4 {
                    s += a[q] as i32 * w[q] as i32;
                }
                *x = x.wrapping_add(s);
            }
        }
    }
    acc.iter().flatten().fold(0i32, |s, &x| s.wrapping_add(x))
}

/// AVX-512 VNNI: one `vpdpbusd` (64 u8 × i8 multiply-adds into 16 i32) per accumulator and
/// iteration: the instruction the qgemm tile is built on.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
fn probe_int8_avx512vnni(iters: usize) -> i32 {
    use std::arch::x86_64::*;
    let a = _mm512_set1_epi32(black_box(0x0102_0304));
    let b = _mm512_set1_epi32(black_box(0x01ff_02fe));
    let mut acc: [__m512i; ACCS] = std::array::from_fn(|i| _mm512_set1_epi32(i as i32));
    for _ in 0..iters {
        for x in &mut acc {
            *x = _mm512_dpbusd_epi32(*x, a, b);
        }
    }
    let total = acc
        .into_iter()
        .fold(_mm512_setzero_si512(), |s, x| _mm512_add_epi32(s, x));
    let mut out = [0i32; 16];
    // SAFETY: `out` holds exactly one vector of i32.
    unsafe { _mm512_storeu_si512(out.as_mut_ptr().cast(), total) };
    out.iter().fold(0i32, |s, &x| s.wrapping_add(x))
}

/// AVX2: one `vpmaddwd` (16 i16 × i16 multiply-adds into 8 i32) and one `vpaddd` per
/// accumulator and iteration: the pair the qgemm AVX2 tile is built on (its u8 and i8 operands
/// widened to i16), 32 ops per accumulator and iteration (`peak_int8_ops(4)`). The product
/// takes the accumulator as an operand, so it cannot be hoisted out of the loop; the `ACCS`
/// independent chains cover its latency.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn probe_int8_avx2(iters: usize) -> i32 {
    use std::arch::x86_64::*;
    let b = _mm256_set1_epi32(black_box(0x0003_fffe));
    let mut acc: [__m256i; ACCS] = std::array::from_fn(|i| _mm256_set1_epi32(i as i32));
    for _ in 0..iters {
        for x in &mut acc {
            *x = _mm256_add_epi32(*x, _mm256_madd_epi16(*x, b));
        }
    }
    let total = acc
        .into_iter()
        .fold(_mm256_setzero_si256(), |s, x| _mm256_add_epi32(s, x));
    let mut out = [0i32; 8];
    // SAFETY: `out` holds exactly one vector of i32.
    unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), total) };
    out.iter().fold(0i32, |s, &x| s.wrapping_add(x))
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

/// The x86 int8 probes this CPU can run (AVX2 `vpmaddwd`, AVX-512 VNNI `vpdpbusd`); false
/// when none.
#[cfg(target_arch = "x86_64")]
fn x86_int8_peaks(g: &mut BenchmarkGroup<'_, WallTime>) -> bool {
    let mut probed = false;
    if is_x86_feature_detected!("avx2") {
        g.throughput(Throughput::Elements(peak_int8_ops(4)));
        // SAFETY: avx2 was detected on this CPU just above.
        g.bench_function("int8_avx2", |b| {
            b.iter(|| unsafe { probe_int8_avx2(black_box(PEAK_ITERS)) })
        });
        probed = true;
    }
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vnni") {
        g.throughput(Throughput::Elements(peak_int8_ops(16)));
        // SAFETY: avx512f and avx512vnni were detected on this CPU just above.
        g.bench_function("int8_avx512vnni", |b| {
            b.iter(|| unsafe { probe_int8_avx512vnni(black_box(PEAK_ITERS)) })
        });
        probed = true;
    }
    probed
}

/// `peak/<isa>` (f32) and `peak/int8_<isa>`: the report takes the fastest of each kind as this
/// core's peak.
fn peak(c: &mut Criterion) {
    let mut g = group(c, "peak");
    #[cfg(target_arch = "x86_64")]
    let (probed, probed_int8) = (x86_peaks(&mut g), x86_int8_peaks(&mut g));
    #[cfg(not(target_arch = "x86_64"))]
    let (probed, probed_int8) = (false, false);
    if !probed {
        g.throughput(Throughput::Elements(peak_flops(4)));
        g.bench_function("portable", |b| {
            b.iter(|| probe_portable(black_box(PEAK_ITERS)))
        });
    }
    if !probed_int8 {
        g.throughput(Throughput::Elements(peak_int8_ops(16)));
        g.bench_function("int8_portable", |b| {
            b.iter(|| probe_int8_portable(black_box(PEAK_ITERS)))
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
    targets = work, peak, graphs, pipelines, interpreter, tract
}
criterion_main!(benches);
