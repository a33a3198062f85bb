//! The shipped models, generated into this `#![no_std]` crate.

fn main() {
    let result = blind_compiler::Build::new()
        .model("../models/blind/encoder.onnx")
        .model("../models/blind/ar_head.onnx")
        .model("../models/blind/flow_head.onnx")
        .out_dir_from_env()
        .run();
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
