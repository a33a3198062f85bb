//! Regenerates `compiler/src/onnx/onnx_proto.rs` from the vendored `compiler/proto/onnx.proto`
//! (onnx 1.23.2). Run through `scripts/regen-onnx-proto.sh`; `tests/proto_fresh.rs` fails when
//! the committed file is stale.

use std::path::{Path, PathBuf};

/// The crate root (`compiler/`).
pub fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Generates the prost types for `onnx.proto` and returns the Rust source.
pub fn generate() -> Result<String, Box<dyn std::error::Error>> {
    let proto_dir = crate_dir().join("proto");
    let fds = protox::compile(["onnx.proto"], [&proto_dir])?;
    let out = tempdir()?;
    prost_build::Config::new().out_dir(&out).compile_fds(fds)?;
    let text = std::fs::read_to_string(out.join("onnx.rs"))?;
    std::fs::remove_dir_all(&out)?;
    Ok(format!(
        "// @generated from compiler/proto/onnx.proto (onnx 1.23.2) by compiler/examples/gen_onnx_proto.rs.\n// Do not edit: run scripts/regen-onnx-proto.sh.\n{text}"
    ))
}

/// Where the committed generated file lives.
pub fn committed_path() -> PathBuf {
    crate_dir().join("src").join("onnx").join("onnx_proto.rs")
}

fn tempdir() -> std::io::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("blind-onnx-proto-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

#[allow(dead_code)]
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let text = generate()?;
    let path = committed_path();
    std::fs::write(&path, text)?;
    println!("wrote {}", Path::new(&path).display());
    Ok(())
}
