//! `blindc`: the BLInD model compiler's command line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};

use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Graph;
use blind_compiler::passes;
use blind_compiler::testset::{self, Tolerance};

#[derive(Parser)]
#[command(
    name = "blindc",
    version,
    about = "Compile BLInD ONNX graphs into static, allocation-free Rust",
    long_about = "Compile BLInD ONNX graphs into static, allocation-free Rust.\n\n\
        Exit codes: 0 success, 1 a mismatch or bad input, 2 a usage error."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Show a model: opset, inputs and outputs, op histogram before and after folding,
    /// parameters, FLOPs and metadata.
    Inspect {
        /// ONNX model files.
        #[arg(required = true)]
        models: Vec<PathBuf>,
        #[command(flatten)]
        shapes: ShapeArgs,
    },
    /// Run the reference interpreter on ONNX test sets and compare with their outputs.
    ///
    /// Floats pass when |actual - expected| <= atol + rtol * |expected|; integer and boolean
    /// outputs must match exactly. Test-set tensors are matched to the graph's inputs and
    /// outputs by name, else by position.
    Check {
        /// The ONNX model file.
        model: PathBuf,
        /// Test-set folders (holding input_K.pb and output_K.pb). Default: the
        /// test_data_set_* folders in MODEL's folder named after it (X.onnx → X/) or beside it.
        #[arg(long, num_args = 1..)]
        data: Vec<PathBuf>,
        /// Absolute tolerance for float outputs.
        #[arg(long, default_value_t = 1e-5)]
        atol: f64,
        /// Relative tolerance for float outputs.
        #[arg(long, default_value_t = 1e-4)]
        rtol: f64,
        /// Accumulate sums in f64 instead of f32.
        #[arg(long)]
        f64: bool,
        #[command(flatten)]
        shapes: ShapeArgs,
    },
}

#[derive(Args)]
struct ShapeArgs {
    /// Pin a graph input's shape, e.g. `--input-shape speed=1,12` (repeatable). Required for
    /// inputs with dynamic dimensions.
    #[arg(long = "input-shape", value_name = "NAME=D1,D2,...", value_parser = ImportOptions::parse_input_shape)]
    input_shapes: Vec<(String, Vec<usize>)>,
}

impl ShapeArgs {
    fn options(&self) -> ImportOptions {
        ImportOptions {
            input_shapes: self.input_shapes.clone(),
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Inspect { models, shapes } => inspect(&models, &shapes.options()),
        Cmd::Check {
            model,
            data,
            atol,
            rtol,
            f64,
            shapes,
        } => check(&model, &data, Tolerance { atol, rtol }, f64, &shapes.options()),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// Imports and simplifies a model; returns the op histogram before simplification as well.
fn load(path: &Path, opts: &ImportOptions) -> Result<(Graph, Graph)> {
    let raw = import::load(path, opts)?;
    let mut g = raw.clone();
    passes::simplify(&mut g)?;
    Ok((raw, g))
}

fn inspect(models: &[PathBuf], opts: &ImportOptions) -> Result<bool> {
    for (i, path) in models.iter().enumerate() {
        if i > 0 {
            println!();
        }
        let (raw, g) = load(path, opts)?;
        println!("{}", path.display());
        println!(
            "  format      IR {}, opset {}, producer {}",
            g.ir_version,
            g.opset,
            if g.producer.is_empty() { "?" } else { &g.producer }
        );
        let io = |ids: &[usize]| -> String {
            ids.iter()
                .map(|&v| {
                    let ty = g.ty(v).map_or("?".to_string(), |t| t.to_string());
                    format!("{} {ty}", g.values[v].name)
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!("  inputs      {}", io(&g.inputs));
        println!("  outputs     {}", io(&g.outputs));
        println!(
            "  nodes       {} as exported, {} after folding",
            raw.nodes.len(),
            g.nodes.len()
        );
        let params = g.parameter_count();
        let param_bytes: usize = g
            .values
            .iter()
            .filter_map(|v| v.konst.as_ref())
            .map(|t| t.numel() * t.dtype().size())
            .sum();
        println!(
            "  parameters  {params} ({:.1} KiB of constants)",
            param_bytes as f64 / 1024.0
        );
        println!("  FLOPs       {}", human(passes::flops(&g)));
        let before: BTreeMap<_, _> = raw.op_histogram().into_iter().collect();
        let after: BTreeMap<_, _> = g.op_histogram().into_iter().collect();
        let mut ops: Vec<&str> = before.keys().chain(after.keys()).copied().collect();
        ops.sort();
        ops.dedup();
        println!("  ops         {:<20} {:>8} {:>8}", "op", "exported", "folded");
        for op in ops {
            println!(
                "              {:<20} {:>8} {:>8}",
                op,
                before.get(op).copied().unwrap_or(0),
                after.get(op).copied().unwrap_or(0)
            );
        }
        if !g.metadata.is_empty() {
            println!("  metadata");
            for (k, v) in &g.metadata {
                println!("              {k} = {}", shorten(v, 72));
            }
        }
    }
    Ok(true)
}

fn human(flops: u64) -> String {
    if flops >= 1_000_000 {
        format!("{:.2} M", flops as f64 / 1e6)
    } else if flops >= 1_000 {
        format!("{:.1} k", flops as f64 / 1e3)
    } else {
        flops.to_string()
    }
}

fn shorten(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let head: String = s.chars().take(max).collect();
        format!("{head}… ({} chars)", s.chars().count())
    }
}

fn check(
    model: &Path,
    data: &[PathBuf],
    tol: Tolerance,
    f64_acc: bool,
    opts: &ImportOptions,
) -> Result<bool> {
    let (_, g) = load(model, opts)?;
    let dirs = if data.is_empty() {
        let d = testset::default_dirs(model);
        if d.is_empty() {
            bail!(
                "{}: no test sets found; give them with --data DIR...",
                model.display()
            );
        }
        d
    } else {
        data.to_vec()
    };
    let interp = Interpreter::new(&g)?.accumulate_f64(f64_acc);
    let mut all_ok = true;
    println!(
        "{} (atol {:e}, rtol {:e})",
        model.display(),
        tol.atol,
        tol.rtol
    );
    for dir in &dirs {
        let set = testset::load(dir)?;
        let inputs = testset::inputs_for(&g, &set)?;
        let want = testset::outputs_for(&g, &set)?;
        let got = interp
            .run(&inputs)
            .with_context(|| format!("running on {}", dir.display()))?;
        println!("  {}", dir.display());
        for (k, (w, a)) in want.iter().zip(&got).enumerate() {
            let name = &g.values[g.outputs[k]].name;
            let c = testset::compare(w, a, tol);
            let verdict = if c.ok() { "ok" } else { "MISMATCH" };
            all_ok &= c.ok();
            if let Some(e) = &c.type_error {
                println!("    {name:<16} {verdict}: {e}");
            } else if c.exact {
                println!(
                    "    {name:<16} {verdict:<8} exact, {} of {} differ",
                    c.mismatches, c.numel
                );
            } else {
                println!(
                    "    {name:<16} {verdict:<8} max abs {:.2e}, max rel {:.2e}, {} of {} outside",
                    c.max_abs, c.max_rel, c.mismatches, c.numel
                );
            }
        }
    }
    println!(
        "{}",
        if all_ok {
            format!("all {} test set(s) match", dirs.len())
        } else {
            "MISMATCH: some outputs are outside the tolerance".to_string()
        }
    );
    Ok(all_ok)
}
