//! Compiles the shipped BLInD graphs (`models/blind/*.onnx`) into Rust modules in `OUT_DIR`:
//! the f32 modules, and int8 ones (`<graph>_int8`) calibrated on `data/calib/<graph>.npz` with the
//! default quantisation configuration (the one `blindc compile --precision int8` uses).

use blind_compiler::Build;
use blind_compiler::builder::Precision;

const GRAPHS: [&str; 3] = ["encoder", "ar_head", "flow_head"];

fn main() {
    let mut build = Build::new();
    for graph in GRAPHS {
        build = build
            .model(format!("models/blind/{graph}.onnx"))
            .module(graph);
    }
    for graph in GRAPHS {
        build = build
            .model(format!("models/blind/{graph}.onnx"))
            .module(&format!("{graph}_int8"))
            .precision(Precision::int8(format!("data/calib/{graph}.npz")));
    }
    if let Err(e) = build.out_dir_from_env().run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
