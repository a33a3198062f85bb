//! The int8 modules (`blind::models::*_int8`, compiled by this package's `build.rs` with
//! `Precision::Int8` on `data/calib/<graph>.npz`) on the golden inputs of
//! `models/blind/<graph>/test_data_set_*`:
//!
//! - they are the quantised graphs this test builds with the public API (same source, same
//!   weights), and match the reference interpreter running those graphs: integer outputs
//!   exactly, floats within one int8 step (the tolerance of `compiler/tests/quant.rs`: the f32
//!   ops around the GEMMs differ from the interpreter's loops by a few ulp, which can move a
//!   quantised activation by one step). A step moved in an early layer can carry further than
//!   one step to the output; the floats then match the interpreter on the same inputs moved
//!   by at most one ulp ([`check_float`]);
//! - they are bit-identical run after run;
//! - they stay within the stated tolerances of the f32 modules.

use std::path::{Path, PathBuf};

use blind::models::{ar_head, ar_head_int8, encoder, encoder_int8, flow_head, flow_head_int8};
use blind_compiler::builder;
use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::{Graph, Tensor};
use blind_compiler::passes;
use blind_compiler::quant::{self, CalibSet, QuantConfig};
use blind_compiler::testset::{self, TestSet, Tolerance};

/// Generated int8 code against the interpreter of the same quantised graph (see the module
/// docs): one int8 step, about clip · max|W| / 127.
const VS_INTERPRETER: Tolerance = Tolerance {
    atol: 3e-2,
    rtol: 1e-2,
};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn sets(graph: &str) -> Vec<TestSet> {
    let dirs = testset::default_dirs(&root().join(format!("models/blind/{graph}.onnx")));
    assert!(dirs.len() >= 3, "{graph}: golden sets");
    dirs.iter().map(|d| testset::load(d).unwrap()).collect()
}

/// What `build.rs` compiles into `<graph>_int8`: imported, optimised, calibrated on
/// `data/calib/<graph>.npz` with the default configuration and quantised.
fn quantized(graph: &str) -> Graph {
    let mut g = import::load(
        &root().join(format!("models/blind/{graph}.onnx")),
        &ImportOptions::default(),
    )
    .unwrap();
    passes::optimize(&mut g).unwrap();
    let set = CalibSet::load(&root().join(format!("data/calib/{graph}.npz")), &g).unwrap();
    quant::quantize_graph(&mut g, &set, &QuantConfig::default(), |_, _| {}).unwrap();
    g
}

fn input<'a>(set: &'a TestSet, name: &str) -> &'a Tensor {
    &set.inputs.iter().find(|(n, _)| n == name).unwrap().1
}

fn f32s<'a>(set: &'a TestSet, name: &str) -> &'a [f32] {
    input(set, name).view::<f32>().unwrap()
}

fn i64s<'a>(set: &'a TestSet, name: &str) -> &'a [i64] {
    input(set, name).view::<i64>().unwrap()
}

fn tensor<T: blind_compiler::ir::Elem>(shape: &[usize], v: &[T]) -> Tensor {
    Tensor::from_vec(shape.to_vec(), v.to_vec()).unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb)
}

/// Runs encoder module `$m` on a golden set: `Box<$m::Outputs>`.
macro_rules! run_encoder {
    ($m:ident, $set:expr) => {{
        let set: &TestSet = $set;
        let mut inputs = Box::new($m::Inputs::zeroed());
        inputs.speed.copy_from_slice(f32s(set, "speed"));
        inputs.curvature.copy_from_slice(f32s(set, "curvature"));
        inputs.indicator.copy_from_slice(i64s(set, "indicator"));
        inputs
            .vehicle_type
            .copy_from_slice(i64s(set, "vehicle_type"));
        let mut arena = Box::new($m::Arena::new());
        let mut out = Box::new($m::Outputs::zeroed());
        $m::run(&mut arena, &inputs, &mut out);
        out
    }};
}

/// Runs AR-head module `$m` on tokens: `Box<$m::Outputs>`.
macro_rules! run_ar_head {
    ($m:ident, $tokens:expr) => {{
        let mut inputs = Box::new($m::Inputs::zeroed());
        inputs.tokens.copy_from_slice($tokens);
        let mut arena = Box::new($m::Arena::new());
        let mut out = Box::new($m::Outputs::zeroed());
        $m::run(&mut arena, &inputs, &mut out);
        out
    }};
}

/// Runs flow-head module `$m` (one velocity evaluation) on a golden set.
macro_rules! run_flow_head {
    ($m:ident, $set:expr) => {{
        let set: &TestSet = $set;
        let mut inputs = Box::new($m::Inputs::zeroed());
        inputs.tokens.copy_from_slice(f32s(set, "tokens"));
        inputs.x_t.copy_from_slice(f32s(set, "x_t"));
        inputs.t.copy_from_slice(f32s(set, "t"));
        let mut arena = Box::new($m::Arena::new());
        let mut out = Box::new($m::Outputs::zeroed());
        $m::run(&mut arena, &inputs, &mut out);
        out
    }};
}

/// Runs `$m::sample` on the tokens of a golden set from `bases`.
macro_rules! run_sample {
    ($m:ident, $set:expr, $bases:expr) => {{
        let mut tokens = [0.0f32; 2368];
        tokens.copy_from_slice(f32s($set, "tokens"));
        let mut arena = Box::new($m::Arena::new());
        let mut out = [0.0f32; 200];
        $m::sample(&mut arena, &tokens, $bases, &mut out);
        out
    }};
}

/// Flow bases [K,10,2]: candidate 0 zeros, the others a fixed spread in about [-1, 1].
fn bases() -> [f32; 200] {
    let mut b = [0.0f32; 200];
    for (i, x) in b.iter_mut().enumerate().skip(20) {
        *x = ((i as f32) * 0.37).sin();
    }
    b
}

fn generated_file(name: &str) -> PathBuf {
    Path::new(env!("OUT_DIR")).join(name)
}

/// The modules in the crate are what the public API makes of the quantised graphs this test
/// uses, so the comparisons below are against the right interpreter.
#[test]
fn int8_modules_are_the_quantized_graphs() {
    for graph in ["encoder", "ar_head", "flow_head"] {
        let module = format!("{graph}_int8");
        let q = quantized(graph);
        let generated = builder::generate(&q, &module).unwrap();
        let source = std::fs::read_to_string(generated_file(&format!("{module}.rs"))).unwrap();
        assert!(source == generated.source, "{module}.rs differs");
        let weights = std::fs::read(generated_file(&format!("{module}.weights.bin"))).unwrap();
        assert!(weights == generated.weights, "{module}.weights.bin differs");
        for (name, bytes) in &generated.extra_files {
            assert!(
                std::fs::read(generated_file(name)).unwrap() == *bytes,
                "{name} differs"
            );
        }
        // The default policy keeps every product of the AR head f32: its logits heads, its
        // recurrent inputs, and (first:2) its one remaining layer, the context projection.
        assert_eq!(
            source.contains("rt::qgemm::qgemm"),
            graph != "ar_head",
            "{module}: int8 GEMMs"
        );
    }
    // The FLOP counts the benches report are the quantised graphs' own.
    assert_eq!(encoder_int8::FLOPS, passes::flops(&quantized("encoder")));
    assert_eq!(ar_head_int8::FLOPS, passes::flops(&quantized("ar_head")));
    // The flow head's `run` is its three parts, the time part once per candidate.
    assert_eq!(
        flow_head_int8::FLOPS,
        passes::flops(&quantized("flow_head"))
    );
    const { assert!(flow_head_int8::time::T_SHAPE[0] == 1) };
    const { assert!(encoder_int8::INT8_OPS > encoder_int8::FLOPS / 2) };
    const { assert!(flow_head_int8::SAMPLE_INT8_OPS < flow_head_int8::SAMPLE_FLOPS) };
    // Every module has the const; the f32 ones, and an int8 one with no int8 layer, say 0.
    const { assert!(encoder::INT8_OPS == 0 && flow_head::SAMPLE_INT8_OPS == 0) };
    const { assert!(ar_head_int8::INT8_OPS == 0) };
}

/// The f32 inputs of `set` for `q`, each element moved by −1, 0 or +1 ulp (from a hash of its
/// index and `trial`; trial 0 moves none).
fn nudged_inputs(q: &Graph, set: &TestSet, trial: u32) -> Vec<Tensor> {
    let mut ins = testset::inputs_for(q, set).unwrap();
    if trial == 0 {
        return ins;
    }
    for t in ins.iter_mut() {
        if let Ok(v) = t.view::<f32>() {
            let nudged: Vec<f32> = v
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    let h = (i as u32)
                        .wrapping_mul(2_654_435_761)
                        .wrapping_add(trial.wrapping_mul(40_503));
                    let ulps = ((h >> 7) % 3) as i32 - 1;
                    f32::from_bits(x.to_bits().wrapping_add_signed(ulps))
                })
                .collect();
            *t = tensor(t.shape(), &nudged);
        }
    }
    ins
}

/// Float output `index` of the generated module (`got`) against the interpreter of the same
/// quantised graph: within one int8 step of the interpreter's output on `set`, or, where a
/// quantised activation rounded the other way early on (the module docs), of its output on
/// the inputs moved by one ulp in one of 63 further trials. On the stage 6 encoder's golden
/// set 3 the module's tokens are 7.3e-2 from the interpreter's, and the interpreter's own
/// tokens move by the same 7.3e-2 when its inputs move by one ulp; a wrong kernel misses
/// every trial.
fn check_float(
    what: &str,
    q: &Graph,
    interp: &Interpreter,
    set: &TestSet,
    index: usize,
    got: Tensor,
) {
    let mut first = None;
    for trial in 0..64 {
        let want = interp.run(&nudged_inputs(q, set, trial)).unwrap();
        let c = testset::compare(&want[index], &got, VS_INTERPRETER);
        if c.ok() {
            let nudged = if trial == 0 {
                String::new()
            } else {
                format!(", inputs moved by one ulp in trial {trial}")
            };
            println!(
                "{what} vs interpreter on {}{nudged}: max abs {:e}",
                set.dir.display(),
                c.max_abs
            );
            return;
        }
        first.get_or_insert(c);
    }
    panic!("{what} on {}: {:?}", set.dir.display(), first.unwrap());
}

fn check(what: &str, set: &TestSet, want: &Tensor, got: Tensor) {
    let c = testset::compare(want, &got, VS_INTERPRETER);
    println!(
        "{what} vs interpreter on {}: max abs {:e}",
        set.dir.display(),
        c.max_abs
    );
    assert!(c.ok(), "{what} on {}: {c:?}", set.dir.display());
}

#[test]
fn encoder_int8_matches_the_interpreter() {
    let q = quantized("encoder");
    let interp = Interpreter::new(&q).unwrap();
    for set in sets("encoder") {
        let out = run_encoder!(encoder_int8, &set);
        check_float(
            "tokens",
            &q,
            &interp,
            &set,
            0,
            tensor(&encoder_int8::TOKENS_SHAPE, &out.tokens),
        );
    }
}

#[test]
fn ar_head_int8_matches_the_interpreter() {
    let q = quantized("ar_head");
    let interp = Interpreter::new(&q).unwrap();
    let names: Vec<&str> = q
        .outputs
        .iter()
        .map(|&o| q.values[o].name.as_str())
        .collect();
    assert_eq!(names, ["mode_prob", "speed_bin", "curvature_bin"]);
    for set in sets("ar_head") {
        let want = interp.run(&testset::inputs_for(&q, &set).unwrap()).unwrap();
        let out = run_ar_head!(ar_head_int8, f32s(&set, "tokens"));
        check(
            "mode_prob",
            &set,
            &want[0],
            tensor(&ar_head_int8::MODE_PROB_SHAPE, &out.mode_prob),
        );
        check(
            "speed_bin",
            &set,
            &want[1],
            tensor(&ar_head_int8::SPEED_BIN_SHAPE, &out.speed_bin),
        );
        check(
            "curvature_bin",
            &set,
            &want[2],
            tensor(&ar_head_int8::CURVATURE_BIN_SHAPE, &out.curvature_bin),
        );
    }
}

#[test]
fn flow_head_int8_matches_the_interpreter() {
    let q = quantized("flow_head");
    let interp = Interpreter::new(&q).unwrap();
    for set in sets("flow_head") {
        let out = run_flow_head!(flow_head_int8, &set);
        check_float(
            "velocity",
            &q,
            &interp,
            &set,
            0,
            tensor(&flow_head_int8::VELOCITY_SHAPE, &out.velocity),
        );
    }
    // The sampler against the interpreter's Euler loop over the same quantised graph: one
    // int8 step per velocity evaluation, carried on by later steps.
    let set = &sets("flow_head")[1];
    let b = bases();
    let got = run_sample!(flow_head_int8, set, &b);
    let pos = |name: &str| {
        q.inputs
            .iter()
            .position(|&i| q.values[i].name == name)
            .unwrap()
    };
    let mut ins = testset::inputs_for(&q, set).unwrap();
    let mut x = b.to_vec();
    for (&t, &dt) in flow_head_int8::EULER_TIMES
        .iter()
        .zip(&flow_head_int8::EULER_DT)
    {
        ins[pos("x_t")] = tensor(&[10, 10, 2], &x);
        ins[pos("t")] = tensor(&[10], &[t; 10]);
        let v = interp.run(&ins).unwrap();
        for (x, v) in x.iter_mut().zip(v[0].view::<f32>().unwrap()) {
            *x += dt * *v;
        }
    }
    let worst = max_abs(&x, &got);
    println!("flow_head_int8::sample vs interpreter: max abs {worst:e}");
    assert!(worst < 3e-2, "sample vs interpreter: max abs {worst:e}");
}

#[test]
fn int8_modules_are_bit_identical_run_after_run() {
    for set in sets("encoder") {
        let (a, b) = (
            run_encoder!(encoder_int8, &set),
            run_encoder!(encoder_int8, &set),
        );
        assert_eq!(bits(&a.tokens), bits(&b.tokens));
    }
    for set in sets("ar_head") {
        let tokens = f32s(&set, "tokens");
        let a = run_ar_head!(ar_head_int8, tokens);
        // The same arena again, after a run on other tokens: nothing carries over.
        let mut inputs = Box::new(ar_head_int8::Inputs::zeroed());
        let mut arena = Box::new(ar_head_int8::Arena::new());
        let mut out = Box::new(ar_head_int8::Outputs::zeroed());
        inputs.tokens.iter_mut().for_each(|x| *x = 0.5);
        ar_head_int8::run(&mut arena, &inputs, &mut out);
        inputs.tokens.copy_from_slice(tokens);
        ar_head_int8::run(&mut arena, &inputs, &mut out);
        assert_eq!(bits(&a.mode_prob), bits(&out.mode_prob));
        assert_eq!(a.speed_bin, out.speed_bin);
        assert_eq!(a.curvature_bin, out.curvature_bin);
    }
    for set in sets("flow_head") {
        let (a, b) = (
            run_flow_head!(flow_head_int8, &set),
            run_flow_head!(flow_head_int8, &set),
        );
        assert_eq!(bits(&a.velocity), bits(&b.velocity));
        let (a, b) = (
            run_sample!(flow_head_int8, &set, &bases()),
            run_sample!(flow_head_int8, &set, &bases()),
        );
        assert_eq!(bits(&a), bits(&b));
    }
}

/// How many of the decoded modes (speed and curvature bins over the horizon, one row per
/// mode) of `b` are also decoded modes of `a`, whatever their rank: two modes of nearly equal
/// probability may swap ranks.
fn shared_modes(a: &ar_head::Outputs, b: &ar_head_int8::Outputs) -> usize {
    let steps = ar_head::SPEED_BIN_SHAPE[2];
    let rows = |s: &[i64], c: &[i64]| -> Vec<(Vec<i64>, Vec<i64>)> {
        s.chunks(steps)
            .zip(c.chunks(steps))
            .map(|(s, c)| (s.to_vec(), c.to_vec()))
            .collect()
    };
    let mut left = rows(&a.speed_bin, &a.curvature_bin);
    let mut shared = 0;
    for row in rows(&b.speed_bin, &b.curvature_bin) {
        if let Some(i) = left.iter().position(|r| *r == row) {
            left.swap_remove(i);
            shared += 1;
        }
    }
    shared
}

/// int8 against f32 on the golden inputs: the accuracy cost of quantisation, bounded. Measured
/// on the committed weights (stage 6) and calibration sets (worst set): encoder tokens max |Δ|
/// 0.139 (set 3, where one activation rounding the other way carries 7.3e-2 of it, see
/// [`check_float`]), cosine 0.99990; AR head mode probabilities equal on equal tokens (its
/// int8 build keeps every layer f32 under the default policy), all 10 decoded modes shared;
/// flow velocity max |Δ| 8.6e-2, sampled final waypoints (10 Euler steps) 0.11 m apart at
/// most. The bounds leave at least twice that (the mode and flow bounds date from earlier
/// weights and calibrations, which measured mode probabilities 1.2e-2 apart, velocity 0.21,
/// waypoints 0.62 m).
#[test]
fn int8_modules_stay_close_to_f32() {
    for set in sets("encoder") {
        let (a, b) = (
            run_encoder!(encoder, &set),
            run_encoder!(encoder_int8, &set),
        );
        let (d, c) = (max_abs(&a.tokens, &b.tokens), cosine(&a.tokens, &b.tokens));
        println!("encoder int8 vs f32: max abs {d:.3e}, cosine {c:.6}");
        assert!(
            d < 0.3 && c > 0.9995,
            "{}: tokens max abs {d}, cosine {c}",
            set.dir.display()
        );
    }
    for set in sets("ar_head") {
        let tokens = f32s(&set, "tokens");
        let (a, b) = (
            run_ar_head!(ar_head, tokens),
            run_ar_head!(ar_head_int8, tokens),
        );
        let d = max_abs(&a.mode_prob, &b.mode_prob);
        let shared = shared_modes(&a, &b);
        println!(
            "ar_head int8 vs f32: mode_prob max abs {d:.3e}, decoded modes shared {shared}/10"
        );
        assert!(d < 0.03, "{}: mode_prob max abs {d}", set.dir.display());
        assert!(
            shared >= 9,
            "{}: {shared} of 10 decoded modes shared",
            set.dir.display()
        );
    }
    for set in sets("flow_head") {
        let (a, b) = (
            run_flow_head!(flow_head, &set),
            run_flow_head!(flow_head_int8, &set),
        );
        let d = max_abs(&a.velocity, &b.velocity);
        let (sa, sb) = (
            run_sample!(flow_head, &set, &bases()),
            run_sample!(flow_head_int8, &set, &bases()),
        );
        // Final waypoint of each candidate, in metres.
        let scale = flow_head::meta::TRAJ_SCALE;
        let shift = (0..10)
            .map(|k| {
                let i = k * 20 + 18;
                let dx = (sa[i] - sb[i]) * scale[0];
                let dy = (sa[i + 1] - sb[i + 1]) * scale[1];
                (dx * dx + dy * dy).sqrt()
            })
            .fold(0.0f32, f32::max);
        println!(
            "flow_head int8 vs f32: velocity max abs {d:.3e}, final waypoint shift {shift:.3} m"
        );
        assert!(d < 0.4, "{}: velocity max abs {d}", set.dir.display());
        assert!(
            shift < 1.25,
            "{}: final waypoints {shift} m apart",
            set.dir.display()
        );
    }
}
