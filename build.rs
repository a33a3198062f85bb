//! Compiles the shipped BLInD graphs (`models/blind/*.onnx`) into Rust modules in `OUT_DIR`.

fn main() {
    let result = blind_compiler::Build::new()
        .model("models/blind/encoder.onnx")
        .module("encoder")
        .model("models/blind/ar_head.onnx")
        .module("ar_head")
        .model("models/blind/flow_head.onnx")
        .module("flow_head")
        .out_dir_from_env()
        .run();
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
