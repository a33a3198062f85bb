//! The generated code of the shipped models (compiled by this package's `build.rs`) against
//! the onnxruntime golden outputs: f32 within atol 1e-5 + rtol 1e-4, integers exactly. Running
//! twice gives bit-identical outputs.

use std::path::PathBuf;

use blind::models::{ar_head, encoder, flow_head};
use blind_compiler::ir::Tensor;
use blind_compiler::testset::{self, TestSet, Tolerance};

fn sets(model: &str) -> Vec<TestSet> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dirs = testset::default_dirs(&root.join(format!("models/blind/{model}.onnx")));
    assert!(dirs.len() >= 3, "{model}: golden sets");
    dirs.iter().map(|d| testset::load(d).unwrap()).collect()
}

fn input<'a>(set: &'a TestSet, name: &str) -> &'a Tensor {
    &set.inputs.iter().find(|(n, _)| n == name).unwrap().1
}

fn output<'a>(set: &'a TestSet, name: &str) -> &'a Tensor {
    &set.outputs.iter().find(|(n, _)| n == name).unwrap().1
}

fn check(what: &str, set: &TestSet, got: Tensor, want: &Tensor) {
    let c = testset::compare(want, &got, Tolerance::default());
    assert!(c.ok(), "{what} on {}: {c:?}", set.dir.display());
}

fn f32s(shape: &[usize], v: &[f32]) -> Tensor {
    Tensor::from_vec(shape.to_vec(), v.to_vec()).unwrap()
}

fn i64s(shape: &[usize], v: &[i64]) -> Tensor {
    Tensor::from_vec(shape.to_vec(), v.to_vec()).unwrap()
}

fn run_encoder(set: &TestSet) -> Box<encoder::Outputs> {
    let mut inputs = Box::new(encoder::Inputs::zeroed());
    inputs
        .speed
        .copy_from_slice(input(set, "speed").view::<f32>().unwrap());
    inputs
        .curvature
        .copy_from_slice(input(set, "curvature").view::<f32>().unwrap());
    inputs
        .indicator
        .copy_from_slice(input(set, "indicator").view::<i64>().unwrap());
    inputs
        .vehicle_type
        .copy_from_slice(input(set, "vehicle_type").view::<i64>().unwrap());
    let mut arena = Box::new(encoder::Arena::new());
    let mut out = Box::new(encoder::Outputs::zeroed());
    encoder::run(&mut arena, &inputs, &mut out);
    out
}

#[test]
fn encoder_matches_onnxruntime() {
    for set in sets("encoder") {
        let out = run_encoder(&set);
        check(
            "tokens",
            &set,
            f32s(&encoder::TOKENS_SHAPE, &out.tokens),
            output(&set, "tokens"),
        );
        let again = run_encoder(&set);
        assert!(
            out.tokens
                .iter()
                .zip(&again.tokens)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
    }
}

#[test]
fn ar_head_matches_onnxruntime() {
    for set in sets("ar_head") {
        let mut inputs = Box::new(ar_head::Inputs::zeroed());
        inputs
            .tokens
            .copy_from_slice(input(&set, "tokens").view::<f32>().unwrap());
        let mut arena = Box::new(ar_head::Arena::new());
        let mut out = Box::new(ar_head::Outputs::zeroed());
        ar_head::run(&mut arena, &inputs, &mut out);
        check(
            "mode_prob",
            &set,
            f32s(&ar_head::MODE_PROB_SHAPE, &out.mode_prob),
            output(&set, "mode_prob"),
        );
        check(
            "speed_bin",
            &set,
            i64s(&ar_head::SPEED_BIN_SHAPE, &out.speed_bin),
            output(&set, "speed_bin"),
        );
        check(
            "curvature_bin",
            &set,
            i64s(&ar_head::CURVATURE_BIN_SHAPE, &out.curvature_bin),
            output(&set, "curvature_bin"),
        );
        let mut again = Box::new(ar_head::Outputs::zeroed());
        ar_head::run(&mut arena, &inputs, &mut again);
        assert_eq!(out, again);
    }
}

#[test]
fn flow_head_matches_onnxruntime() {
    for set in sets("flow_head") {
        let mut inputs = Box::new(flow_head::Inputs::zeroed());
        inputs
            .tokens
            .copy_from_slice(input(&set, "tokens").view::<f32>().unwrap());
        inputs
            .x_t
            .copy_from_slice(input(&set, "x_t").view::<f32>().unwrap());
        inputs
            .t
            .copy_from_slice(input(&set, "t").view::<f32>().unwrap());
        let mut arena = Box::new(flow_head::Arena::new());
        let mut out = Box::new(flow_head::Outputs::zeroed());
        flow_head::run(&mut arena, &inputs, &mut out);
        check(
            "velocity",
            &set,
            f32s(&flow_head::VELOCITY_SHAPE, &out.velocity),
            output(&set, "velocity"),
        );
    }
}

#[test]
fn metadata_travels_as_typed_consts() {
    assert_eq!(ar_head::meta::SPEED_BIN_CENTERS.len(), 64);
    assert_eq!(ar_head::meta::CURVATURE_BIN_CENTERS.len(), 256);
    assert_eq!(ar_head::meta::K, 10);
    assert_eq!(flow_head::meta::EULER_STEPS, 10);
    // The sampler's grid, t_i = 1 − (1 − i/10)², from `blind.euler_schedule`.
    assert_eq!(flow_head::meta::EULER_SCHEDULE, "power:2");
    for (i, (&t, &dt)) in flow_head::EULER_TIMES
        .iter()
        .zip(&flow_head::EULER_DT)
        .enumerate()
    {
        let u = |i: usize| 1.0 - (1.0 - i as f64 / 10.0).powi(2);
        assert!(
            (f64::from(t) - u(i)).abs() < 1e-7 && (f64::from(dt) - (u(i + 1) - u(i))).abs() < 1e-7
        );
    }
    assert_eq!(flow_head::meta::TRAJ_SCALE, [40.0, 5.0]);
    assert!((ar_head::meta::SPEED_BIN_CENTERS[0] - 0.3125).abs() < 1e-6);
    // Bin 0 decodes to standstill, every other bin to its centre.
    assert_eq!(ar_head::meta::SPEED_BIN_VALUES[0], 0.0);
    assert_eq!(
        ar_head::meta::SPEED_BIN_VALUES[1..],
        ar_head::meta::SPEED_BIN_CENTERS[1..]
    );
    assert_eq!(blind::predictor::speed_of_bin(0), 0.0);
    assert_eq!(blind::predictor::speed_of_bin(-5), 0.0);
    assert_eq!(blind::predictor::speed_of_bin(63), 39.6875);
}

/// `sample` (the token-only part hoisted out of the Euler loop, the time-only part run once per
/// step for all candidates) gives bit for bit what ten `run`s of the whole graph give at its
/// grid's times and steps (each running the time part per candidate), and matches the
/// reference interpreter's Euler loop over the ONNX graph.
#[test]
fn flow_sampler_equals_the_euler_loop_over_run() {
    use blind_compiler::interp::Interpreter;

    let set = &sets("flow_head")[1];
    let tokens: &[f32] = input(set, "tokens").view::<f32>().unwrap();
    let mut bases = [0.0f32; 200];
    for (i, b) in bases.iter_mut().enumerate().skip(20) {
        *b = ((i as f32) * 0.37).sin();
    }
    let mut arena = Box::new(flow_head::Arena::new());
    let mut tok = [0.0f32; 2368];
    tok.copy_from_slice(tokens);
    let mut got = [0.0f32; 200];
    flow_head::sample(&mut arena, &tok, &bases, &mut got);

    let mut inputs = Box::new(flow_head::Inputs::zeroed());
    inputs.tokens = tok;
    inputs.x_t = bases;
    let mut out = Box::new(flow_head::Outputs::zeroed());
    let grid = flow_head::EULER_TIMES.iter().zip(&flow_head::EULER_DT);
    for (&t, &dt) in grid.clone() {
        inputs.t = [t; 10];
        flow_head::run(&mut arena, &inputs, &mut out);
        for (x, v) in inputs.x_t.iter_mut().zip(out.velocity.iter()) {
            *x += dt * *v;
        }
    }
    assert_eq!(got.map(f32::to_bits), inputs.x_t.map(f32::to_bits));

    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let g = blind_compiler::import::load(
        &root.join("models/blind/flow_head.onnx"),
        &Default::default(),
    )
    .unwrap();
    let mut g = g;
    blind_compiler::passes::simplify(&mut g).unwrap();
    let interp = Interpreter::new(&g).unwrap();
    let mut x = bases.to_vec();
    for (&t, &dt) in grid {
        let outs = interp
            .run(&[
                f32s(&[1, 37, 64], tokens),
                f32s(&[10, 10, 2], &x),
                f32s(&[10], &[t; 10]),
            ])
            .unwrap();
        for (x, v) in x.iter_mut().zip(outs[0].view::<f32>().unwrap()) {
            *x += dt * *v;
        }
    }
    let worst = x
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-4,
        "sample vs interpreter: max abs difference {worst:e}"
    );
    // The hoisted part is not repeated, and the time-only part is compiled for one candidate
    // (`sample` runs it once per step for all of them).
    const { assert!(flow_head::SAMPLE_FLOPS < 10 * flow_head::FLOPS) };
    const { assert!(flow_head::time::T_SHAPE[0] == 1 && flow_head::time::FLOPS > 0) };
}
