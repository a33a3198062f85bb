//! The `blindc` command line: `check` on every shipped model and fixture, exit codes, and the
//! shape of `inspect`'s report.

use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn blindc(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_blindc"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

const MODELS: &[&str] = &[
    "models/blind/encoder.onnx",
    "models/blind/ar_head.onnx",
    "models/blind/flow_head.onnx",
    "models/fixtures/legacy17/encoder.onnx",
    "models/fixtures/legacy17/ar_head.onnx",
    "models/fixtures/legacy17/flow_head.onnx",
    "models/fixtures/legacy17/ar_head_nngru.onnx",
    "models/fixtures/dynamo23/encoder.onnx",
    "models/fixtures/dynamo23/flow_head.onnx",
];

#[test]
fn check_passes_on_every_golden_set() {
    for m in MODELS {
        let (code, text) = blindc(&["check", m]);
        assert_eq!(code, 0, "{m}: {text}");
        assert!(text.contains("all 4 test set(s) match"), "{m}: {text}");
    }
}

#[test]
fn check_fails_with_exit_1_outside_the_tolerance() {
    // A tolerance no f32 computation can meet on these inputs.
    let (code, text) = blindc(&[
        "check",
        "models/blind/flow_head.onnx",
        "--atol",
        "0",
        "--rtol",
        "0",
        "--f64",
    ]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("MISMATCH"), "{text}");
}

#[test]
fn usage_errors_exit_2_and_bad_models_exit_1() {
    let (code, text) = blindc(&["check"]);
    assert_eq!(code, 2, "{text}");
    let (code, text) = blindc(&[
        "inspect",
        "models/blind/encoder.onnx",
        "--input-shape",
        "speed",
    ]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("expected NAME=D1,D2"), "{text}");
    let (code, text) = blindc(&["inspect", "README.md"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("README.md: not a valid ONNX model"), "{text}");
}

#[test]
fn keep_policy_for_names_a_role_of_the_models_once() {
    let compare = |extra: &[&str]| {
        let mut args = vec![
            "compare",
            "models/blind/encoder.onnx",
            "--calib",
            "data/calib/encoder.npz",
            "--eval",
            "data/eval/synth-heavy.npz",
            "--every",
            "100",
        ];
        args.extend_from_slice(extra);
        blindc(&args)
    };
    let (code, text) = compare(&["--keep-policy-for", "decoder=heads"]);
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("`decoder`: the role is one of encoder, ar_head, flow_head"),
        "{text}"
    );
    let (code, text) = compare(&["--keep-policy-for", "encoder"]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("expected ROLE=POLICY"), "{text}");
    let (code, text) = compare(&["--keep-policy-for", "flow_head=heads"]);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("no flow_head among the models"), "{text}");
    let (code, text) = compare(&["--keep-policy-for", "encoder=heads", "encoder=heads+gru"]);
    assert_eq!(code, 1, "{text}");
    assert!(
        text.contains("--keep-policy-for encoder: given twice"),
        "{text}"
    );
}

#[test]
fn inspect_reports_folding_parameters_flops_and_metadata() {
    let (code, text) = blindc(&["inspect", "models/fixtures/legacy17/encoder.onnx"]);
    assert_eq!(code, 0, "{text}");
    for want in [
        "IR 8, opset 17",
        "inputs      speed f32[1,12], curvature f32[1,12], indicator i64[1,12], vehicle_type i64[1]",
        "outputs     tokens f32[1,37,64]",
        "364 as exported",
        "Constant                  108        0",
        "Shape                       8        0",
        "FLOPs       16.",
        "blind.graph = encoder",
    ] {
        assert!(text.contains(want), "missing '{want}' in:\n{text}");
    }
}

#[test]
fn a_closed_stdout_ends_quietly() {
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_blindc"))
        .args(["inspect", "models/blind/ar_head.onnx"])
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the report is written (as `| head -0` would).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        matches!(out.status.code(), Some(0 | 141)),
        "{:?}",
        out.status
    );
}

/// `compile` of a flow head names its sampler's time grid (the model's `blind.euler_schedule`)
/// and every file it wrote: the module includes the step's and the time part's weights too.
#[test]
fn compile_reports_the_flow_sampler_grid() {
    let out = std::env::temp_dir().join(format!("blindc-cli-sampler-{}", std::process::id()));
    let dir = out.to_string_lossy().into_owned();
    let (code, text) = blindc(&["compile", "models/blind/flow_head.onnx", "-o", &dir]);
    let mut written: Vec<String> = std::fs::read_dir(&out)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    written.sort();
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains("  sampler     10 Euler steps at t = 0, 0.19, 0.36, …, 0.99"),
        "{text}"
    );
    assert!(
        text.contains("  sample      262.86 MFLOP: prelude 1.22 once, time 0.017 (one candidate) + step 26.15 per Euler step"),
        "{text}"
    );
    assert_eq!(
        written,
        [
            "flow_head.rs",
            "flow_head.weights.bin",
            "flow_head_step.weights.bin",
            "flow_head_time.weights.bin"
        ]
    );
    for f in &written {
        assert!(text.contains(f.as_str()), "{f} missing from: {text}");
    }
    let (code, text) = blindc(&["compile", "models/blind/encoder.onnx", "-o", &dir]);
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!(code, 0, "{text}");
    assert!(!text.contains("  sampler  "), "{text}");
}
