//! `blindc`: the BLInD model compiler's command line.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};

/// `println!` that ends the process quietly (status 141, as a SIGPIPE would) when stdout is
/// closed, e.g. by `blindc inspect ... | head`, instead of panicking.
macro_rules! say {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stdout(), $($t)*).is_err() {
            std::process::exit(141);
        }
    }};
}
use clap::{Args, Parser, Subcommand};

use blind_compiler::builder;
use blind_compiler::import::{self, ImportOptions};
use blind_compiler::interp::Interpreter;
use blind_compiler::ir::Graph;
use blind_compiler::passes;
use blind_compiler::quant::QuantConfig;
use blind_compiler::testset::{self, Comparison, Tolerance};
use blind_compiler::verify::{self, Bench, Subject};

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
    /// Show a model: opset, inputs and outputs, op histogram as exported, after folding and
    /// after fusion, the sites of each fusion rewrite, parameters, FLOPs and metadata.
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
        #[command(flatten)]
        tol: TolArgs,
        /// Accumulate sums in f64 instead of f32.
        #[arg(long)]
        f64: bool,
        /// Run the optimized (fused) graph, the one code generation compiles, instead of the
        /// simplified one.
        #[arg(long)]
        fused: bool,
        #[command(flatten)]
        shapes: ShapeArgs,
    },
    /// Generate the Rust module for a model: `<module>.rs` and `<module>.weights.bin` (a flow
    /// head also `<module>_step.weights.bin` and `<module>_time.weights.bin`).
    Compile {
        /// ONNX model files.
        #[arg(required = true)]
        models: Vec<PathBuf>,
        /// Output folder.
        #[arg(short, long)]
        out: PathBuf,
        /// Module name (default: the model's file stem; only with a single model).
        #[arg(long)]
        module: Option<String>,
        #[command(flatten)]
        quant: QuantArgs,
        #[command(flatten)]
        shapes: ShapeArgs,
    },
    /// What int8 costs: run the f32 and int8 builds (optimised and quantised graphs through the
    /// reference interpreter) on an evaluation set; print a report (outputs, task-level
    /// agreement with f32 and minFDE/minADE against the ground truth, the layers where
    /// divergence starts) and write it as markdown / JSON.
    ///
    /// MODEL is a pipeline: the encoder and/or the AR and flow heads (recognised by their
    /// `blind.graph` metadata, else by their inputs). With the encoder, --eval holds encoder
    /// inputs (histories, and the ground truth `future` when the .npz has it) and each build's
    /// heads read its own tokens; without, the head's inputs.
    ///
    /// Several --calib-method or --act values give one table of the task metrics per
    /// combination instead; --sensitivity gives one row per layer; --keep-f32 auto searches the
    /// layers to keep in f32 until the targets hold.
    Compare(CompareArgs),
    /// Make calibration sets: the encoder's (histories, subsampled) and the heads' (the
    /// encoder's tokens on those histories; for the flow head also the states and times of its
    /// sampler's trajectory from a zero base and seeded Gaussian bases).
    CalibSet {
        /// The encoder model.
        #[arg(long)]
        encoder: PathBuf,
        /// The AR head model (writes ar_head.npz).
        #[arg(long)]
        ar_head: Option<PathBuf>,
        /// The flow head model (writes flow_head.npz).
        #[arg(long)]
        flow_head: Option<PathBuf>,
        /// Encoder-input .npz files (arrays named after the encoder's inputs, leading axis =
        /// samples) or test-set folders.
        #[arg(long, required = true, num_args = 1..)]
        histories: Vec<PathBuf>,
        /// Take every N-th history of each file.
        #[arg(long, default_value_t = 25)]
        every: usize,
        /// At most this many histories per file.
        #[arg(long, default_value_t = 8)]
        per_file: usize,
        /// Histories (from the start of the selection) that the flow set follows through the
        /// sampler; each gives EULER_STEPS samples.
        #[arg(long, default_value_t = 4)]
        flow_histories: usize,
        /// Seed of the Gaussian bases.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Output folder (encoder.npz, ar_head.npz, flow_head.npz).
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Check the generated code itself: build the modules into a testbench crate with cargo,
    /// run it on ONNX test sets and compare, with the same rules and exit codes as `check`.
    ///
    /// Several models share one testbench build. Each model's test sets are the
    /// test_data_set_* folders beside it unless --data is given (then only one model).
    Verify {
        /// ONNX model files.
        #[arg(required = true)]
        models: Vec<PathBuf>,
        /// Test-set folders (only with a single model).
        #[arg(long, num_args = 1..)]
        data: Vec<PathBuf>,
        #[command(flatten)]
        tol: TolArgs,
        /// Testbench folder, kept between runs so that cargo reuses its builds.
        #[arg(long, default_value_os_t = std::env::temp_dir().join("blindc-verify"))]
        workdir: PathBuf,
        /// The blind-runtime crate folder to build against.
        #[arg(long, default_value_os_t = blind_compiler::verify::Bench::default_runtime())]
        runtime: PathBuf,
        /// Build the testbench in debug mode (faster to build, slower to run).
        #[arg(long)]
        debug: bool,
        #[command(flatten)]
        shapes: ShapeArgs,
    },
}

#[derive(Args)]
struct CompareArgs {
    /// ONNX models (encoder, ar_head, flow_head; any subset).
    #[arg(required = true)]
    models: Vec<PathBuf>,
    /// Calibration data, one per model in order.
    #[arg(long, required = true, num_args = 1..)]
    calib: Vec<PathBuf>,
    /// Evaluation data (.npz or test-set folders; concatenated).
    #[arg(long, required = true, num_args = 1..)]
    eval: Vec<PathBuf>,
    /// Use every N-th evaluation sample.
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// onnxruntime-quantised (QDQ) models, one per model in order: compared against f32
    /// the same way (outputs and task level; no per-layer matching).
    #[arg(long, num_args = 1..)]
    ort_quantized: Vec<PathBuf>,
    /// Seed of the flow sampler's Gaussian bases.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the report as markdown.
    #[arg(long)]
    md: Option<PathBuf>,
    /// Write the report as JSON (every layer, or every row, included).
    #[arg(long)]
    json: Option<PathBuf>,
    /// How the activation clipping range is chosen: minmax, percentile (99.99), percentile:P
    /// or mse; several give a table. Default: the `compile --precision int8` default.
    #[arg(long, num_args = 1.., value_parser = blind_compiler::quant::Method::parse)]
    calib_method: Vec<blind_compiler::quant::Method>,
    /// Activation scheme: symmetric, asymmetric (zero point) or auto (asymmetric where the
    /// input is one-sided); several give a table. Default: the `compile` default.
    #[arg(long, num_args = 1.., value_parser = blind_compiler::quant::ActScheme::parse)]
    act: Vec<blind_compiler::quant::ActScheme>,
    /// Activation scale granularity: row (each row's own 8-bit range at run time), row16 (the
    /// same with 16-bit symmetric rows, int8 weights), tensor, channel or channel:ALPHA
    /// (per-input-channel scales by SmoothQuant smoothing, ALPHA default 0.5); several give a
    /// table. Default: the `compile` default.
    #[arg(long, num_args = 1.., value_parser = blind_compiler::quant::Granularity::parse)]
    granularity: Vec<blind_compiler::quant::Granularity>,
    /// Weight rounding: nearest, or gptq (error-compensating against the calibration
    /// inputs); several give a table. Default: the `compile` default.
    #[arg(long, num_args = 1.., value_parser = blind_compiler::quant::WeightRounding::parse)]
    weight_rounding: Vec<blind_compiler::quant::WeightRounding>,
    /// Layers kept f32 by their role: none, heads (every Linear feeding an ArgMax/TopK or a
    /// graph output) or heads+gru (and every Linear feeding a GRU cell), each optionally
    /// +first:N (and the first N layers that would otherwise be int8, in execution order);
    /// several give a table. Default: the `compile` default.
    #[arg(long, num_args = 1.., value_parser = blind_compiler::quant::KeepPolicy::parse)]
    keep_policy: Vec<blind_compiler::quant::KeepPolicy>,
    /// One graph's keep policy in place of --keep-policy, in every configuration: ROLE=POLICY
    /// with ROLE encoder, ar_head or flow_head (e.g. encoder=heads+gru+first:12); repeatable.
    #[arg(long = "keep-policy-for", value_name = "ROLE=POLICY", num_args = 1.., value_parser = parse_role_policy)]
    keep_policy_for: Vec<(String, blind_compiler::quant::KeepPolicy)>,
    /// Keep the Linear layers whose node name contains NODE in f32 (repeatable), or `auto`:
    /// rank the layers by their one-int8 sensitivity and keep them in f32, most damaging
    /// first, until the targets hold (then drop the ones not needed).
    #[arg(long = "keep-f32", value_name = "NODE|auto", num_args = 1..)]
    keep_f32: Vec<String>,
    /// Per-layer sensitivity: one-int8 (each group of layers sharing a weight int8 alone, the
    /// rest f32) or one-f32 (everything int8 but that group).
    #[arg(long, num_args = 0..=1, default_missing_value = "one-int8", value_name = "MODE",
          value_parser = blind_compiler::quant::sensitivity::Mode::parse)]
    sensitivity: Option<blind_compiler::quant::sensitivity::Mode>,
    /// Target: AR samples with identical bins, at least (fraction).
    #[arg(long, default_value_t = 0.95)]
    target_ar_bins: f64,
    /// Target: flow mean final-waypoint shift, at most (metres).
    #[arg(long, default_value_t = 0.05)]
    target_flow_shift: f64,
    /// Target: minFDE increase over f32, at most (fraction).
    #[arg(long, default_value_t = 0.03)]
    target_min_fde: f64,
}

#[derive(Args)]
struct TolArgs {
    /// Absolute tolerance for float outputs.
    #[arg(long, default_value_t = 1e-5)]
    atol: f64,
    /// Relative tolerance for float outputs.
    #[arg(long, default_value_t = 1e-4)]
    rtol: f64,
}

#[derive(Args)]
struct QuantArgs {
    /// Arithmetic of the generated code: f32, or int8 (post-training quantisation of every
    /// Linear, calibrated on --calib).
    #[arg(long, default_value = "f32", value_parser = ["f32", "int8"])]
    precision: String,
    /// Calibration data for int8: an .npz (one array per graph input, leading axis = samples)
    /// or an ONNX test-set folder; one per model, in order (or one for a single model).
    #[arg(long, num_args = 1..)]
    calib: Vec<PathBuf>,
    /// How the activation clipping range is chosen: minmax, percentile (99.99), percentile:P
    /// or mse.
    #[arg(long, default_value_t = QuantConfig::default().method, value_parser = blind_compiler::quant::Method::parse)]
    calib_method: blind_compiler::quant::Method,
    /// Activation scheme: symmetric, asymmetric (uint8-style, with a zero point) or auto
    /// (asymmetric where calibration saw a one-sided input, e.g. after GELU).
    #[arg(long, default_value_t = QuantConfig::default().act, value_parser = blind_compiler::quant::ActScheme::parse)]
    act: blind_compiler::quant::ActScheme,
    /// Activation scale granularity: row (each row's own 8-bit range found at run time), row16
    /// (the same with 16-bit symmetric rows: int8 weights, 65,535 activation levels), tensor
    /// (one calibrated range), channel or channel:ALPHA (per-input-channel scales by SmoothQuant
    /// smoothing; ALPHA, default 0.5, is the share moved to the weights).
    #[arg(long, default_value_t = QuantConfig::default().granularity, value_parser = blind_compiler::quant::Granularity::parse)]
    granularity: blind_compiler::quant::Granularity,
    /// Weight rounding: nearest, or gptq (error-compensating against the calibration inputs'
    /// second moments).
    #[arg(long, default_value_t = QuantConfig::default().weights, value_parser = blind_compiler::quant::WeightRounding::parse)]
    weight_rounding: blind_compiler::quant::WeightRounding,
    /// Layers kept f32 by their role: none, heads (every Linear feeding an ArgMax/TopK or a
    /// graph output) or heads+gru (and every Linear feeding a GRU cell: its initial state and
    /// input gates), each optionally +first:N: and the first N layers that would otherwise be
    /// int8, in execution order (the products nearest the inputs).
    #[arg(long, default_value_t = QuantConfig::default().policy, value_parser = blind_compiler::quant::KeepPolicy::parse)]
    keep_policy: blind_compiler::quant::KeepPolicy,
    /// Keep the Linear layers whose node name contains NODE in f32 (repeatable).
    #[arg(long = "keep-f32", value_name = "NODE", num_args = 1..)]
    keep_f32: Vec<String>,
}

impl QuantArgs {
    fn config(&self) -> QuantConfig {
        QuantConfig {
            method: self.calib_method,
            act: self.act,
            granularity: self.granularity,
            weights: self.weight_rounding,
            policy: self.keep_policy,
            keep_f32: self.keep_f32.clone(),
            ..Default::default()
        }
    }
}

#[derive(Args)]
struct ShapeArgs {
    /// Pin a graph input's shape, e.g. `--input-shape speed=1,12` (repeatable). Required for
    /// inputs with dynamic dimensions.
    #[arg(long = "input-shape", value_name = "NAME=D1,D2,...", value_parser = ImportOptions::parse_input_shape)]
    input_shapes: Vec<(String, Vec<usize>)>,
}

impl TolArgs {
    fn get(&self) -> Tolerance {
        Tolerance {
            atol: self.atol,
            rtol: self.rtol,
        }
    }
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
            tol,
            f64,
            fused,
            shapes,
        } => check(&model, &data, tol.get(), f64, fused, &shapes.options()),
        Cmd::Compile {
            models,
            out,
            module,
            quant,
            shapes,
        } => compile(&models, &out, module, &quant, &shapes.options()),
        Cmd::Compare(args) => compare(&args),
        Cmd::CalibSet {
            encoder,
            ar_head,
            flow_head,
            histories,
            every,
            per_file,
            flow_histories,
            seed,
            out,
        } => calib_set(
            &encoder,
            ar_head.as_deref(),
            flow_head.as_deref(),
            &histories,
            (every, per_file, flow_histories, seed),
            &out,
        ),
        Cmd::Verify {
            models,
            data,
            tol,
            workdir,
            runtime,
            debug,
            shapes,
        } => verify(
            &models,
            &data,
            tol.get(),
            Bench {
                dir: workdir,
                runtime,
                release: !debug,
            },
            &shapes.options(),
        ),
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

/// A model as imported, simplified and (when asked) optimized.
struct Loaded {
    raw: Graph,
    folded: Graph,
    /// The optimized graph and the sites of each rewrite.
    fused: Option<(Graph, Vec<(&'static str, usize)>)>,
}

/// Imports and simplifies a model; with `fuse`, also optimizes it (what code generation
/// compiles).
fn load(path: &Path, opts: &ImportOptions, fuse: bool) -> Result<Loaded> {
    let raw = import::load(path, opts)?;
    let mut folded = raw.clone();
    passes::simplify(&mut folded)?;
    let fused = if fuse {
        let mut g = raw.clone();
        let report = passes::optimize(&mut g)?;
        Some((g, report))
    } else {
        None
    };
    Ok(Loaded { raw, folded, fused })
}

/// The optimized graph of a model.
fn load_optimized(path: &Path, opts: &ImportOptions) -> Result<Graph> {
    let mut g = import::load(path, opts)?;
    passes::optimize(&mut g)?;
    Ok(g)
}

fn inspect(models: &[PathBuf], opts: &ImportOptions) -> Result<bool> {
    for (i, path) in models.iter().enumerate() {
        if i > 0 {
            say!();
        }
        let Loaded {
            raw,
            folded: g,
            fused,
        } = load(path, opts, true)?;
        let (fg, rewrites) = fused.unwrap_or_else(|| (g.clone(), Vec::new()));
        say!("{}", path.display());
        say!(
            "  format      IR {}, opset {}, producer {}",
            g.ir_version,
            g.opset,
            if g.producer.is_empty() {
                "?"
            } else {
                &g.producer
            }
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
        say!("  inputs      {}", io(&g.inputs));
        say!("  outputs     {}", io(&g.outputs));
        say!(
            "  nodes       {} as exported, {} after folding, {} after fusion",
            raw.nodes.len(),
            g.nodes.len(),
            fg.nodes.len()
        );
        let params = g.parameter_count();
        let param_bytes: usize = g
            .values
            .iter()
            .filter_map(|v| v.konst.as_ref())
            .map(|t| t.numel() * t.dtype().size())
            .sum();
        say!(
            "  parameters  {params} ({:.1} KiB of constants)",
            param_bytes as f64 / 1024.0
        );
        say!(
            "  FLOPs       {} (after fusion {})",
            human(passes::flops(&g)),
            human(passes::flops(&fg))
        );
        for (k, (name, sites)) in rewrites.iter().enumerate() {
            let head = if k == 0 {
                "  rewrites   "
            } else {
                "             "
            };
            say!("{head} {name:<20} {sites:>8} site(s)");
        }
        let before: BTreeMap<_, _> = raw.op_histogram().into_iter().collect();
        let after: BTreeMap<_, _> = g.op_histogram().into_iter().collect();
        let fused: BTreeMap<_, _> = fg.op_histogram().into_iter().collect();
        let mut ops: Vec<&str> = before
            .keys()
            .chain(after.keys())
            .chain(fused.keys())
            .copied()
            .collect();
        ops.sort();
        ops.dedup();
        say!(
            "  ops         {:<20} {:>8} {:>8} {:>8}",
            "op",
            "exported",
            "folded",
            "fused"
        );
        for op in ops {
            say!(
                "              {:<20} {:>8} {:>8} {:>8}",
                op,
                before.get(op).copied().unwrap_or(0),
                after.get(op).copied().unwrap_or(0),
                fused.get(op).copied().unwrap_or(0)
            );
        }
        if !g.metadata.is_empty() {
            say!("  metadata");
            for (k, v) in &g.metadata {
                say!("              {k} = {}", shorten(v, 72));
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
    fused: bool,
    opts: &ImportOptions,
) -> Result<bool> {
    let g = if fused {
        load_optimized(model, opts)?
    } else {
        load(model, opts, false)?.folded
    };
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
    say!(
        "{}{} (atol {:e}, rtol {:e})",
        model.display(),
        if fused { " [fused]" } else { "" },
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
        say!("  {}", dir.display());
        for (k, (w, a)) in want.iter().zip(&got).enumerate() {
            let c = testset::compare(w, a, tol);
            all_ok &= c.ok();
            print_comparison(&g.values[g.outputs[k]].name, &c);
        }
    }
    say!(
        "{}",
        if all_ok {
            format!("all {} test set(s) match", dirs.len())
        } else {
            "MISMATCH: some outputs are outside the tolerance".to_string()
        }
    );
    Ok(all_ok)
}

fn print_comparison(name: &str, c: &Comparison) {
    let verdict = if c.ok() { "ok" } else { "MISMATCH" };
    if let Some(e) = &c.type_error {
        say!("    {name:<16} {verdict}: {e}");
    } else if c.exact {
        say!(
            "    {name:<16} {verdict:<8} exact, {} of {} differ",
            c.mismatches,
            c.numel
        );
    } else {
        say!(
            "    {name:<16} {verdict:<8} max abs {:.2e}, max rel {:.2e}, {} of {} outside",
            c.max_abs,
            c.max_rel,
            c.mismatches,
            c.numel
        );
    }
}

fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn compile(
    models: &[PathBuf],
    out: &Path,
    module: Option<String>,
    quant: &QuantArgs,
    opts: &ImportOptions,
) -> Result<bool> {
    if module.is_some() && models.len() != 1 {
        bail!("--module is only allowed with a single model");
    }
    let int8 = quant.precision == "int8";
    if int8 && quant.calib.len() != models.len() {
        bail!(
            "--precision int8 needs one --calib per model ({} models, {} calibration sets)",
            models.len(),
            quant.calib.len()
        );
    }
    if !int8 && (!quant.calib.is_empty() || !quant.keep_f32.is_empty()) {
        bail!("--calib and --keep-f32 need --precision int8");
    }
    for (mi, model) in models.iter().enumerate() {
        let module = module
            .clone()
            .unwrap_or_else(|| builder::default_module_name(model));
        let start = std::time::Instant::now();
        let generated = if int8 {
            let calib = &quant.calib[mi];
            let mut pb: Option<indicatif::ProgressBar> = None;
            let (generated, report) =
                builder::compile_int8(model, &module, opts, calib, &quant.config(), |d, n| {
                    pb.get_or_insert_with(|| progress_bar(n, "calibrating"))
                        .set_position(d as u64)
                })
                // --calib pairs with the models by position; say which pair failed.
                .with_context(|| {
                    format!(
                        "{} calibrated on {} (--calib #{} pairs with model #{})",
                        model.display(),
                        calib.display(),
                        mi + 1,
                        mi + 1
                    )
                })?;
            if let Some(pb) = pb {
                pb.finish_and_clear();
            }
            let q = report.layers.iter().filter(|l| l.x_scale.is_some()).count();
            let (mi, mt) = report.macs();
            say!(
                "{}: int8, {} calibration samples, method {}, activations {}, granularity {}, weights {}, kept f32 {}: {q} of {} Linear layers quantised ({:.1} % of their multiply-adds)",
                model.display(),
                report.samples,
                report.method,
                blind_compiler::quant::act_label(report.act, report.granularity),
                report.granularity,
                report.weights,
                report.policy,
                report.layers.len(),
                100.0 * mi as f64 / mt.max(1) as f64
            );
            for l in &report.layers {
                let how = match l.rows {
                    blind_compiler::ops::qlinear::RowQuant::Dynamic { asymmetric: true } => {
                        "int8 (dynamic rows, asymmetric)".to_string()
                    }
                    blind_compiler::ops::qlinear::RowQuant::Dynamic { asymmetric: false } => {
                        "int8 (dynamic rows, symmetric)".to_string()
                    }
                    blind_compiler::ops::qlinear::RowQuant::Dynamic16 => {
                        "int8 weights (dynamic 16-bit rows, symmetric)".to_string()
                    }
                    _ if l.zero_point != 0 => format!("int8 (zero point {})", l.zero_point),
                    _ => l.reason.to_string(),
                };
                let clip = match l.rows {
                    blind_compiler::ops::qlinear::RowQuant::Dynamic { .. }
                    | blind_compiler::ops::qlinear::RowQuant::Dynamic16 => {
                        "clip per row".to_string()
                    }
                    _ => format!("clip [{:>8.4}, {:>8.4}]", l.clip_lo, l.clip),
                };
                say!(
                    "  {:<56} K {:>4} N {:>4}  x in [{:>8.4}, {:>8.4}]  {clip}  {how}",
                    shorten(&l.node, 56),
                    l.k,
                    l.n,
                    l.min,
                    l.max,
                );
            }
            generated
        } else {
            builder::compile(model, &module, opts)?
        };
        let built = builder::write(out, &module, &generated)?;
        let r = &built.report;
        let files: Vec<String> = std::iter::once(&built.weights_path)
            .chain(&built.extra_paths)
            .map(|p| p.display().to_string())
            .collect();
        say!(
            "{} -> {} + {} in {:.2} s",
            model.display(),
            built.source_path.display(),
            files.join(" + "),
            start.elapsed().as_secs_f64()
        );
        say!(
            "  arena       {} bytes (lower bound {}, naive sum of intermediates {})",
            r.arena_bytes,
            r.arena_lower_bound_bytes,
            r.arena_naive_bytes
        );
        say!(
            "  weights     {} bytes (parameters {} bytes)",
            r.weight_bytes,
            r.parameter_bytes
        );
        say!(
            "  code        {} lines, {} kernel calls, {:.2} MFLOP per run",
            r.lines,
            r.kernel_calls,
            r.flops as f64 / 1e6
        );
        if let Some(s) = &r.sampler {
            say!("  sampler     {s}");
        }
        if let Some(f) = &r.sample_flops {
            let m = |x: u64| x as f64 / 1e6;
            let time = if f.time > 0 {
                format!("time {:.3} (one candidate) + ", m(f.time))
            } else {
                String::new()
            };
            say!(
                "  sample      {:.2} MFLOP: prelude {:.2} once, {time}step {:.2} per Euler step",
                m(f.total()),
                m(f.prelude),
                m(f.step)
            );
        }
    }
    Ok(true)
}

/// `ROLE=POLICY` of `--keep-policy-for`.
fn parse_role_policy(
    s: &str,
) -> std::result::Result<(String, blind_compiler::quant::KeepPolicy), String> {
    let (role, policy) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected ROLE=POLICY, e.g. encoder=heads+gru+first:12"))?;
    if !blind_compiler::quant::sensitivity::ROLES.contains(&role) {
        return Err(format!(
            "`{role}`: the role is one of {}",
            blind_compiler::quant::sensitivity::ROLES.join(", ")
        ));
    }
    Ok((
        role.to_string(),
        blind_compiler::quant::KeepPolicy::parse(policy)?,
    ))
}

/// The pipeline role of a graph: `encoder`, `ar_head` or `flow_head`.
fn role(g: &Graph) -> &'static str {
    match g.meta("blind.graph") {
        Some("encoder") => "encoder",
        Some("ar_head") => "ar_head",
        Some("flow_head") => "flow_head",
        _ => {
            let has = |n: &str| g.inputs.iter().any(|&i| g.values[i].name == n);
            if has("x_t") {
                "flow_head"
            } else if has("tokens") {
                "ar_head"
            } else {
                "encoder"
            }
        }
    }
}

/// One graph of a `compare` pipeline, calibrated.
struct Calibrated {
    role: &'static str,
    graph: Graph,
    cal: blind_compiler::quant::Calibration,
    /// The --keep-f32 patterns that match this graph.
    patterns: Vec<String>,
}

fn compare(a: &CompareArgs) -> Result<bool> {
    use blind_compiler::quant::compare::{self as cmp, EvalSet, Targets};
    use blind_compiler::quant::sensitivity::{self as sens, Pipeline, ROLES, Stage};
    use blind_compiler::quant::{self, CalibSet};
    use std::collections::HashSet;
    let models = &a.models;
    if a.calib.len() != models.len() {
        bail!(
            "--calib needs one calibration set per model ({} models, {} sets)",
            models.len(),
            a.calib.len()
        );
    }
    if !a.ort_quantized.is_empty() && a.ort_quantized.len() != models.len() {
        bail!(
            "--ort-quantized needs one model per MODEL ({} models, {} given)",
            models.len(),
            a.ort_quantized.len()
        );
    }
    let auto = a.keep_f32.iter().any(|k| k == "auto");
    if auto && a.keep_f32.len() > 1 {
        bail!("--keep-f32 auto takes no node names beside it");
    }
    let patterns: Vec<String> = if auto { Vec::new() } else { a.keep_f32.clone() };
    let d = QuantConfig::default();
    let methods = or_default(&a.calib_method, d.method);
    let acts = or_default(&a.act, d.act);
    let grans = or_default(&a.granularity, d.granularity);
    let rounds = or_default(&a.weight_rounding, d.weights);
    let policies = or_default(&a.keep_policy, d.policy);
    let grid = methods.len() * acts.len() * grans.len() * rounds.len() * policies.len() > 1;
    if (grid || a.sensitivity.is_some() || auto) && !a.ort_quantized.is_empty() {
        bail!(
            "--ort-quantized compares one configuration: not with several --calib-method/--act/--granularity/--weight-rounding/--keep-policy values, --sensitivity or --keep-f32 auto"
        );
    }
    if (a.sensitivity.is_some() || auto) && grid {
        bail!(
            "--sensitivity and --keep-f32 auto measure one configuration: give one --calib-method, --act, --granularity, --weight-rounding and --keep-policy"
        );
    }
    let targets = Targets {
        ar_bins_sample: a.target_ar_bins,
        flow_final_mean_m: a.target_flow_shift,
        min_fde_rel: a.target_min_fde,
    };
    let opts = ImportOptions::default();
    let mut stages: Vec<Calibrated> = Vec::new();
    for (i, m) in models.iter().enumerate() {
        let g = load_optimized(m, &opts)?;
        let r = role(&g);
        if stages.iter().any(|s| s.role == r) {
            bail!("{}: a second {r}", m.display());
        }
        let set = CalibSet::load(&a.calib[i], &g)?;
        let pb = progress_bar(set.samples.len(), &format!("calibrating {r}"));
        let cal = quant::calibrate_graph(&g, &set, |d, _| pb.set_position(d as u64))?;
        pb.finish_and_clear();
        stages.push(Calibrated {
            role: r,
            patterns: quant::patterns_for(&g, &patterns),
            graph: g,
            cal,
        });
    }
    let graphs: Vec<&Graph> = stages.iter().map(|s| &s.graph).collect();
    quant::unmatched_patterns(&graphs, &patterns)?;
    for (i, (r, _)) in a.keep_policy_for.iter().enumerate() {
        if !stages.iter().any(|s| s.role == r.as_str()) {
            bail!("--keep-policy-for {r}: no {r} among the models");
        }
        if a.keep_policy_for[..i].iter().any(|(q, _)| q == r) {
            bail!("--keep-policy-for {r}: given twice");
        }
    }
    let policy_for = |r: &str| {
        a.keep_policy_for
            .iter()
            .find(|(q, _)| q == r)
            .map(|&(_, p)| p)
    };
    let for_label: String = a
        .keep_policy_for
        .iter()
        .map(|(r, p)| format!("; {r}: {p}"))
        .collect();
    let get = |r: &str| stages.iter().find(|s| s.role == r);
    let lead = get("encoder").unwrap_or(&stages[0]);
    let mut sets = Vec::new();
    for e in &a.eval {
        sets.push(EvalSet::load(e, &lead.graph)?.subsample(a.every));
    }
    let set = EvalSet::concat(sets);
    if set.is_empty() {
        bail!("the evaluation set has no samples");
    }
    let cfg_of = |method, act, granularity, weights, policy| -> QuantConfig {
        QuantConfig {
            method,
            act,
            granularity,
            weights,
            policy,
            ..QuantConfig::default()
        }
    };
    let mut text = String::new();
    let json: String;
    if grid || a.sensitivity.is_some() || auto {
        // Pipeline runs: the f32 reference once, then each configuration of the int8 build.
        let pipeline = |cfg: QuantConfig| Pipeline {
            stages: ROLES.map(|r| {
                get(r).map(|s| Stage {
                    f32: s.graph.clone(),
                    cal: s.cal.clone(),
                    policy: policy_for(r),
                })
            }),
            cfg,
        };
        let keep_patterns: [HashSet<String>; 3] = ROLES.map(|r| {
            get(r).map_or_else(HashSet::new, |s| {
                quant::linears(&s.graph)
                    .into_iter()
                    .map(|(ni, _)| s.graph.nodes[ni].name.clone())
                    .filter(|n| s.patterns.iter().any(|p| n.contains(p.as_str())))
                    .collect()
            })
        });
        let p0 = pipeline(cfg_of(
            methods[0],
            acts[0],
            grans[0],
            rounds[0],
            policies[0],
        ));
        let pb = progress_bar(set.len(), "f32 reference");
        let reference = p0.reference(&set, a.seed, |d, _| pb.set_position(d as u64))?;
        pb.finish_and_clear();
        let _ = writeln!(
            text,
            "# int8 against f32: task metrics\n\n{} evaluation samples, seed {}.\n",
            set.len(),
            a.seed
        );
        let mut rows_json = Vec::new();
        if grid {
            let _ = writeln!(
                text,
                "## Configurations\n\n{}",
                sens_header("calibration, activations, granularity, weights, kept f32")
            );
            let mut combos = Vec::new();
            for &m in &methods {
                for &ac in &acts {
                    for &gr in &grans {
                        for &wr in &rounds {
                            for &po in &policies {
                                combos.push(cfg_of(m, ac, gr, wr, po));
                            }
                        }
                    }
                }
            }
            let pb = progress_bar(combos.len(), "configurations");
            for c in combos {
                let label = format!(
                    "{}, {}, {}, {}, {}{for_label}",
                    c.method,
                    blind_compiler::quant::act_label(c.act, c.granularity),
                    c.granularity,
                    c.weights,
                    c.policy
                );
                rows_json.push(format!(
                    "{{\"method\":{},\"act\":{},\"granularity\":{},\"weights\":{},\"policy\":{},\"task\":{{}}}}",
                    cmp::json_str(&c.method.to_string()),
                    cmp::json_str(&c.act.to_string()),
                    cmp::json_str(&c.granularity.to_string()),
                    cmp::json_str(&c.weights.to_string()),
                    cmp::json_str(&c.policy.to_string()),
                ));
                let p = pipeline(c);
                let (t, _) = p.evaluate(&keep_patterns, &reference, &set, a.seed)?;
                let _ = writeln!(text, "{}", sens_row(&label, "", &t, &targets));
                if let Some(last) = rows_json.last_mut() {
                    *last = last.replacen("\"task\":{}", &format!("\"task\":{}", t.json()), 1);
                }
                pb.inc(1);
            }
            pb.finish_and_clear();
        }
        let p = p0;
        let groups = p.groups()?;
        let mut ranking = None;
        if let Some(mode) = a.sensitivity {
            let (all, _) = p.evaluate(&keep_patterns, &reference, &set, a.seed)?;
            let what = match mode {
                sens::Mode::OneInt8 => "one group int8, the rest f32",
                sens::Mode::OneF32 => "one group f32, the rest int8",
            };
            let _ = writeln!(
                text,
                "## Sensitivity ({what}; {}, {}, {}, {}, {}{for_label})\n\nGroups: the Linear layers sharing a weight. Budget: the largest share of a target's allowance used (> 100 %: missed).\n\n{}",
                p.cfg.method,
                blind_compiler::quant::act_label(p.cfg.act, p.cfg.granularity),
                p.cfg.granularity,
                p.cfg.weights,
                p.cfg.policy,
                sens_header("group")
            );
            let _ = writeln!(text, "{}", sens_row("all int8", "", &all, &targets));
            let pb = progress_bar(groups.len(), "sensitivity");
            let rows = p.sweep(mode, &groups, &reference, &set, a.seed, |d, _, l| {
                pb.set_position(d as u64);
                pb.set_message(shorten(l, 40));
            })?;
            pb.finish_and_clear();
            for r in &rows {
                let _ = writeln!(
                    text,
                    "{}",
                    sens_row(
                        &r.group.label(),
                        &format!("{}×{}", r.group.k, r.group.n),
                        &r.task,
                        &targets
                    )
                );
                rows_json.push(format!(
                    "{{\"group\":{},\"nodes\":[{}],\"k\":{},\"n\":{},\"task\":{}}}",
                    cmp::json_str(&r.group.label()),
                    r.group
                        .nodes
                        .iter()
                        .map(|n| cmp::json_str(n))
                        .collect::<Vec<_>>()
                        .join(","),
                    r.group.k,
                    r.group.n,
                    r.task.json()
                ));
            }
            if mode == sens::Mode::OneInt8 {
                ranking = Some(rows);
            }
        }
        if auto {
            let ranking = match ranking {
                Some(r) => r,
                None => {
                    let pb = progress_bar(groups.len(), "ranking layers");
                    let r = p.sweep(
                        sens::Mode::OneInt8,
                        &groups,
                        &reference,
                        &set,
                        a.seed,
                        |d, _, l| {
                            pb.set_position(d as u64);
                            pb.set_message(shorten(l, 40));
                        },
                    )?;
                    pb.finish_and_clear();
                    r
                }
            };
            let pb = indicatif::ProgressBar::new_spinner();
            let found = sens::auto(&p, &ranking, &reference, &set, a.seed, &targets, |i, l| {
                pb.set_message(format!("mixed precision, try {i}: {}", shorten(l, 50)));
                pb.tick();
            })?;
            pb.finish_and_clear();
            let _ = writeln!(
                text,
                "\n## Mixed precision (--keep-f32 auto; {}, {}, {}, {}, {}{for_label})\n\n{}",
                p.cfg.method,
                blind_compiler::quant::act_label(p.cfg.act, p.cfg.granularity),
                p.cfg.granularity,
                p.cfg.weights,
                p.cfg.policy,
                sens_header("configuration tried")
            );
            for (label, t, kept) in &found.trail {
                let l = if *kept {
                    label.clone()
                } else {
                    format!("{label} (reverted)")
                };
                let _ = writeln!(text, "{}", sens_row(&l, "", t, &targets));
            }
            let names: Vec<&str> = found
                .kept
                .iter()
                .flat_map(|g| g.nodes.iter().map(String::as_str))
                .collect();
            let _ = writeln!(
                text,
                "\n{} group(s) kept f32 ({} Linear nodes); the targets are {}.\n\n{}",
                found.kept.len(),
                names.len(),
                if found.task.meets(&targets) {
                    "met"
                } else {
                    "NOT met even so"
                },
                found.task.markdown(&targets)
            );
            if !names.is_empty() {
                let _ = writeln!(
                    text,
                    "To compile it: `--keep-f32 {}`",
                    names
                        .iter()
                        .map(|n| format!("'{n}'"))
                        .collect::<Vec<_>>()
                        .join(" ")
                );
            }
            rows_json.push(format!(
                "{{\"auto_keep_f32\":[{}],\"task\":{}}}",
                names
                    .iter()
                    .map(|n| cmp::json_str(n))
                    .collect::<Vec<_>>()
                    .join(","),
                found.task.json()
            ));
        }
        json = format!(
            "{{\"samples\":{},\"rows\":[{}]}}\n",
            set.len(),
            rows_json.join(",")
        );
    } else {
        let cfg = cfg_of(methods[0], acts[0], grans[0], rounds[0], policies[0]);
        let mut pairs: Vec<(&'static str, cmp::Pair)> = Vec::new();
        let mut ort_pairs: Vec<(&'static str, cmp::Pair)> = Vec::new();
        for (i, st) in stages.iter().enumerate() {
            let mut q = st.graph.clone();
            let c = QuantConfig {
                keep_f32: st.patterns.clone(),
                policy: policy_for(st.role).unwrap_or(cfg.policy),
                ..cfg.clone()
            };
            let rep = quant::apply(&mut q, &st.cal, &c, |_| false)?;
            say!(
                "{}: {} of {} Linear layers int8 ({} calibration samples, {}, {}, {}, {}, kept f32: {})",
                st.role,
                rep.layers.iter().filter(|l| l.x_scale.is_some()).count(),
                rep.layers.len(),
                rep.samples,
                rep.method,
                blind_compiler::quant::act_label(rep.act, rep.granularity),
                rep.granularity,
                rep.weights,
                rep.policy
            );
            if let Some(o) = a.ort_quantized.get(i) {
                ort_pairs.push((
                    st.role,
                    cmp::Pair {
                        name: st.role.into(),
                        f32: st.graph.clone(),
                        int8: load_optimized(o, &opts)?,
                        match_layers: false,
                    },
                ));
            }
            pairs.push((
                st.role,
                cmp::Pair {
                    name: st.role.into(),
                    f32: st.graph.clone(),
                    int8: q,
                    match_layers: true,
                },
            ));
        }
        let run = |v: &[(&'static str, cmp::Pair)], what: &str| -> Result<cmp::Report> {
            let pick = |r: &str| v.iter().find(|(x, _)| *x == r).map(|(_, p)| p);
            let pb = progress_bar(set.len(), what);
            let rep = cmp::compare(
                pick("encoder"),
                pick("ar_head"),
                pick("flow_head"),
                &set,
                a.seed,
                |d, _| pb.set_position(d as u64),
            )?;
            pb.finish_and_clear();
            Ok(rep)
        };
        let ours = run(&pairs, "comparing int8")?;
        text = ours.markdown("int8 against f32", &targets);
        if !ort_pairs.is_empty() {
            let theirs = run(&ort_pairs, "comparing onnxruntime QDQ")?;
            text.push('\n');
            text.push_str(
                &theirs
                    .markdown("onnxruntime QDQ against f32", &targets)
                    .replacen("# ", "## ", 1)
                    .replace("\n## ", "\n### "),
            );
        }
        json = ours.json();
    }
    say!("{text}");
    if let Some(p) = &a.md {
        std::fs::write(p, &text).with_context(|| p.display().to_string())?;
    }
    if let Some(p) = &a.json {
        std::fs::write(p, json).with_context(|| p.display().to_string())?;
    }
    Ok(true)
}

/// `v`, or `[d]` when `v` is empty.
fn or_default<T: Clone>(v: &[T], d: T) -> Vec<T> {
    if v.is_empty() { vec![d] } else { v.to_vec() }
}

/// The header of a task-metrics table whose first column is `what`.
fn sens_header(what: &str) -> String {
    format!(
        "| {what} | K×N | AR modes | AR bins | flow shift | AR minFDE | flow minFDE | budget |\n|---|---|---:|---:|---:|---:|---:|---:|"
    )
}

/// One row of a task-metrics table.
fn sens_row(
    label: &str,
    kn: &str,
    t: &blind_compiler::quant::compare::Task,
    targets: &blind_compiler::quant::compare::Targets,
) -> String {
    use blind_compiler::quant::compare::{Task, metres, pct};
    let rel = |p| Task::rel(p).map_or("–".to_string(), |r| format!("{:+.2} %", r * 100.0));
    format!(
        "| {} | {kn} | {} | {} | {} | {} | {} | {:.0} % |",
        label.replace('|', "\\|"),
        pct(t.ar_mode_set),
        pct(t.ar_bins_sample),
        metres(t.flow_final_mean_m),
        rel(t.ar_min_fde),
        rel(t.flow_min_fde),
        t.worst(targets) * 100.0
    )
}

fn calib_set(
    encoder: &Path,
    ar_head: Option<&Path>,
    flow_head: Option<&Path>,
    histories: &[PathBuf],
    (every, per_file, flow_histories, seed): (usize, usize, usize, u64),
    out: &Path,
) -> Result<bool> {
    use blind_compiler::quant::{CalibSet, calib_set as cs, npz};
    let opts = ImportOptions::default();
    let enc = load_optimized(encoder, &opts)?;
    let mut sets = Vec::new();
    for h in histories {
        let set = CalibSet::load(h, &enc)?;
        sets.push(cs::subsample(&set, every, per_file));
    }
    let hist = cs::concat(sets);
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    let write = |name: &str, arrays: &[(String, blind_compiler::ir::Tensor)]| -> Result<()> {
        let p = out.join(name);
        npz::write(&p, arrays)?;
        let n = arrays.first().map_or(0, |(_, t)| t.shape()[0]);
        say!("{}: {n} samples", p.display());
        Ok(())
    };
    write("encoder.npz", &cs::to_arrays(&enc, &hist)?)?;
    if ar_head.is_none() && flow_head.is_none() {
        return Ok(true);
    }
    let pb = progress_bar(hist.samples.len(), "encoder");
    let mut tokens = Vec::new();
    for s in &hist.samples {
        let one = CalibSet {
            source: hist.source.clone(),
            samples: vec![s.clone()],
        };
        tokens.extend(cs::encoder_outputs(&enc, &one)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    if ar_head.is_some() {
        write("ar_head.npz", &cs::tokens_arrays(&tokens)?)?;
    }
    if let Some(f) = flow_head {
        let g = load_optimized(f, &opts)?;
        let grid = blind_compiler::codegen::sampler::euler_grid(&g)?
            .with_context(|| format!("{}: no 'blind.euler_steps' metadata", f.display()))?;
        let n = flow_histories.min(tokens.len());
        write(
            "flow_head.npz",
            &cs::flow_arrays(&g, &tokens[..n], &grid, seed)?,
        )?;
    }
    Ok(true)
}

fn verify(
    models: &[PathBuf],
    data: &[PathBuf],
    tol: Tolerance,
    bench: Bench,
    opts: &ImportOptions,
) -> Result<bool> {
    if !data.is_empty() && models.len() != 1 {
        bail!("--data is only allowed with a single model");
    }
    let mut subjects = Vec::new();
    let mut names: Vec<String> = Vec::new();
    for m in models {
        let base = builder::default_module_name(m);
        let mut module = base.clone();
        let mut k = 2;
        while names.contains(&module) {
            module = format!("{base}_{k}");
            k += 1;
        }
        names.push(module.clone());
        let graph = load_optimized(m, opts)?;
        let generated = blind_compiler::codegen::generate(
            &graph,
            &blind_compiler::codegen::Options::new(&module),
        )?;
        let sets = if data.is_empty() {
            testset::default_dirs(m)
        } else {
            data.to_vec()
        };
        if sets.is_empty() {
            bail!(
                "{}: no test sets found; give them with --data DIR...",
                m.display()
            );
        }
        subjects.push(Subject {
            module,
            graph,
            generated,
            sets,
        });
    }
    let results = verify::verify(&subjects, &bench, tol, |step| {
        eprintln!("blindc verify: {step}")
    })?;
    let mut all_ok = true;
    let mut current = String::new();
    for r in &results {
        if r.module != current {
            let m = subjects
                .iter()
                .position(|s| s.module == r.module)
                .unwrap_or(0);
            say!(
                "{} (module {}, atol {:e}, rtol {:e})",
                models[m].display(),
                r.module,
                tol.atol,
                tol.rtol
            );
            current = r.module.clone();
        }
        say!("  {}", r.dir.display());
        for o in &r.outputs {
            all_ok &= o.comparison.ok();
            print_comparison(&o.name, &o.comparison);
        }
    }
    say!(
        "{}",
        if all_ok {
            format!(
                "generated code matches on all {} test set(s)",
                results.len()
            )
        } else {
            "MISMATCH: some outputs of the generated code are outside the tolerance".to_string()
        }
    );
    Ok(all_ok)
}
