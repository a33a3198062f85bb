//! `blindc verify` builds the generated code into a testbench and runs it on ONNX test sets:
//! it passes on a correct golden set and fails (exit 1) on a deliberately wrong one.

use std::path::{Path, PathBuf};
use std::process::Command;

use blind_compiler::ir::Data;
use blind_compiler::onnx;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn blindc(args: &[&str], workdir: &Path) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_blindc"))
        .args(args)
        .arg("--workdir")
        .arg(workdir)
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

#[test]
fn verify_passes_on_goldens_and_fails_on_a_wrong_one() {
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("verify-bench");
    let model = "tests/onnx-node/test_gemm_default_matrix_bias/model.onnx";
    let (code, text) = blindc(&["verify", model], &work);
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains("generated code matches on all 1 test set(s)"),
        "{text}"
    );

    // The same set with one expected value off by 1.0.
    let wrong = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("wrong-golden");
    let _ = std::fs::remove_dir_all(&wrong);
    std::fs::create_dir_all(&wrong).unwrap();
    let set = root().join("tests/onnx-node/test_gemm_default_matrix_bias/test_data_set_0");
    for e in std::fs::read_dir(&set).unwrap().flatten() {
        std::fs::copy(e.path(), wrong.join(e.file_name())).unwrap();
    }
    let (name, t) = onnx::load_tensor_file(&wrong.join("output_0.pb")).unwrap();
    let Data::F32(mut v) = t.data().clone() else {
        panic!("expected f32")
    };
    v[0] += 1.0;
    let t = blind_compiler::ir::Tensor::from_vec(t.shape().to_vec(), v).unwrap();
    use prost::Message;
    std::fs::write(
        wrong.join("output_0.pb"),
        onnx::tensor_to_proto(&name, &t).encode_to_vec(),
    )
    .unwrap();
    let (code, text) = blindc(&["verify", model, "--data", wrong.to_str().unwrap()], &work);
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("MISMATCH"), "{text}");
    assert!(text.contains("1 of 12 outside"), "{text}");
}

/// The generated code of every exporter fixture against its onnxruntime goldens (the shipped
/// models are checked the same way by the root package's `tests/generated.rs`).
#[test]
fn generated_code_of_every_fixture_matches_onnxruntime() {
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("verify-fixtures");
    let models = [
        "models/fixtures/legacy17/encoder.onnx",
        "models/fixtures/legacy17/ar_head.onnx",
        "models/fixtures/legacy17/flow_head.onnx",
        "models/fixtures/legacy17/ar_head_nngru.onnx",
        "models/fixtures/dynamo23/encoder.onnx",
        "models/fixtures/dynamo23/flow_head.onnx",
    ];
    let mut args = vec!["verify"];
    args.extend(models);
    let (code, text) = blindc(&args, &work);
    assert_eq!(code, 0, "{text}");
    assert!(
        text.contains("generated code matches on all 24 test set(s)"),
        "{text}"
    );
}
