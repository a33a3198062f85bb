//! `blind aeb`: generate the AEB scenario sets, evaluate CTRV, AR and flow on them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use blind::aeb::{self, AebSet, Flips, Kind, Outcome, Policy, io};
use blind::baselines::KCtrv;
use blind::predictor::Precision;
use blind::types::IntentModel;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write `tp.npz` and `fp.npz` (synthetic, deterministic from the seed) into a directory.
    Generate(GenerateArgs),
    /// TP score / FP rate per method and k (Table II), and the operating curve over policies.
    Eval(EvalArgs),
    /// Choose the flow base scale on a calibration set by a fixed rule: the lowest FP rate
    /// among the scales that keep the TP score at or above `--min-tp`.
    Calibrate(CalibrateArgs),
}

#[derive(Parser, Debug)]
struct GenerateArgs {
    /// TP collision scenarios (40 timestamps each).
    #[arg(long, default_value_t = 228)]
    tp: usize,
    /// FP non-collision samples.
    #[arg(long, default_value_t = 5000)]
    fp: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory (created if missing).
    #[arg(short, long)]
    out: PathBuf,
}

#[derive(Parser, Debug)]
struct EvalArgs {
    /// Directory with `tp.npz` and `fp.npz`.
    #[arg(long, default_value = "data/aeb")]
    sets: PathBuf,
    /// Candidate counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,5,10")]
    k: Vec<usize>,
    /// Methods, comma separated: ctrv (top-k CTRV), ar, flow.
    #[arg(long, value_delimiter = ',', default_value = "ctrv,ar,flow")]
    methods: Vec<String>,
    /// Policy of the table: all, any or w<θ> (e.g. w0.5).
    #[arg(long, default_value = "all")]
    policy: String,
    /// Seed of the flow sampler's Gaussian bases (each sample draws its own from this seed and
    /// its history).
    #[arg(long, default_value_t = 0)]
    flow_seed: u64,
    /// Standard deviation of the flow sampler's Gaussian bases, in (0, 4]: 1 is what the head
    /// was trained on; above 1 the candidates spread wider, which moves the flow rows along
    /// their TP/FP operating curve.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    flow_base_scale: f32,
    /// Builds of the models for AR and flow, comma separated: f32, int8. With both, the
    /// decisions that flip between them are counted.
    #[arg(long, value_delimiter = ',', default_value = "f32", value_parser = ["f32", "int8"])]
    precision: Vec<String>,
    /// Write every result (all policies, per-kind breakdown) as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw the TP/FP operating curve over the policies as a PNG here.
    #[arg(long)]
    curve: Option<PathBuf>,
    /// Threads, each with its own copy of the model and a block of the samples (default:
    /// every core). The results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    threads: Option<u64>,
}

#[derive(Parser, Debug)]
struct CalibrateArgs {
    /// Directory with `tp.npz` and `fp.npz` of a calibration set: drawn with another seed than
    /// the sets the chosen scale is then evaluated on (e.g. `blind aeb generate --tp 60 --fp
    /// 2400 --seed 2 -o target/aeb-cal`).
    #[arg(long)]
    sets: PathBuf,
    /// Scales to try, comma separated, in (0, 4]; list the trained scale 1 first: of two
    /// scales with the same FP rate the earlier one is chosen.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1,1.05,1.1,1.15,1.2,1.25,1.3,1.35,1.4,1.45,1.5",
        allow_negative_numbers = true
    )]
    scales: Vec<f32>,
    /// The lowest TP score (%) a chosen scale may have on the calibration set.
    #[arg(long, default_value_t = 97.5, allow_negative_numbers = true)]
    min_tp: f64,
    /// Candidate count of the flow head.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Trigger policy: all, any or w<θ>.
    #[arg(long, default_value = "all")]
    policy: String,
    /// Seed of the flow sampler's Gaussian bases (keep the one the evaluation uses).
    #[arg(long, default_value_t = 0)]
    flow_seed: u64,
    /// Build of the flow model: f32 or int8.
    #[arg(long, default_value = "f32", value_parser = ["f32", "int8"])]
    precision: String,
    /// Write the grid and the choice as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Threads (default: every core). The results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    threads: Option<u64>,
}

pub fn run(args: Args) -> Result<()> {
    match args.command {
        Command::Generate(a) => generate(a),
        Command::Eval(a) => eval(a),
        Command::Calibrate(a) => calibrate(a),
    }
}

/// A progress bar of `len` steps, its message naming the current work.
fn bar(len: u64) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {eta}")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb
}

fn generate(a: GenerateArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let pb = bar((a.tp + a.fp) as u64);
    pb.set_message("TP scenarios");
    let tp = aeb::generate_tp(a.tp, a.seed, Some(&pb));
    io::write_set(&a.out.join("tp.npz"), &tp)?;
    pb.set_message("FP samples");
    let fp = aeb::generate_fp(a.fp, a.seed, Some(&pb));
    io::write_set(&a.out.join("fp.npz"), &fp)?;
    pb.finish_and_clear();
    println!(
        "{}: {} TP scenarios ({} timestamps), {} FP samples, seed {}",
        a.out.display(),
        tp.scenarios.len(),
        tp.samples.len(),
        fp.samples.len(),
        a.seed
    );
    Ok(())
}

/// Builds a method's model in a given build from the flow seed and base scale (a scale
/// outside (0, 4], which `eval` rejects first, is taken as 1).
type Maker = fn(Precision, u64, f32) -> Box<dyn IntentModel>;

/// The model builder of method `name`.
fn maker(name: &str) -> Result<Maker> {
    Ok(match name {
        "ctrv" => |_, _, _| Box::new(KCtrv),
        "ar" => |p: Precision, _, _| p.ar(),
        "flow" => {
            |p: Precision, seed, scale| p.flow_scaled(seed, scale).unwrap_or_else(|| p.flow(seed))
        }
        other => bail!("unknown method `{other}` (expected ctrv, ar or flow)"),
    })
}

/// The table's row label of a method in a build (CTRV has none).
fn label(method: &str, precision: Option<Precision>) -> String {
    let name = match method {
        "ctrv" => "CTRV top-k",
        "ar" => "AR",
        "flow" => "Flow",
        other => other,
    };
    match precision {
        Some(Precision::Int8) => format!("{name} int8"),
        _ => name.to_string(),
    }
}

/// A `--policy` value.
fn parse_policy(s: &str) -> Result<Policy> {
    Policy::parse(s).with_context(|| format!("--policy `{s}`: expected all, any or w<θ in (0,1]>"))
}

fn load(dir: &Path) -> Result<(AebSet, AebSet)> {
    let tp = io::read_set(&dir.join("tp.npz"))?;
    let fp = io::read_set(&dir.join("fp.npz"))?;
    if tp.scenarios.is_empty() {
        bail!("{}: no TP scenarios", dir.join("tp.npz").display());
    }
    Ok((tp, fp))
}

/// One method at one k: outcomes for every policy of [`Policy::sweep`].
/// A table with a row per run (its label and `k`) and a column per name, `width` wide;
/// `cell(run, column)` fills it.
fn print_runs(
    runs: &[Run],
    names: &[impl AsRef<str>],
    width: usize,
    cell: impl Fn(&Run, usize) -> String,
) {
    print!("{:<16}", "");
    for n in names {
        print!(" {:>width$}", n.as_ref());
    }
    println!();
    for run in runs {
        print!("{:<16}", format!("{} k={}", run.label(), run.k));
        for i in 0..names.len() {
            print!(" {:>width$}", cell(run, i));
        }
        println!();
    }
}

struct Run {
    method: String,
    /// The models' build; `None` for CTRV, which has no model.
    precision: Option<Precision>,
    k: usize,
    outcomes: Vec<Outcome>,
}

impl Run {
    fn label(&self) -> String {
        label(&self.method, self.precision)
    }
}

fn eval(a: EvalArgs) -> Result<()> {
    let table_policy = parse_policy(&a.policy)?;
    if a.k.is_empty() || a.k.iter().any(|&k| k == 0 || k > blind::types::MAX_K) {
        bail!("--k: each value must be in 1..={}", blind::types::MAX_K);
    }
    let scale = a.flow_base_scale;
    if !blind::predictor::base_scale_ok(scale) {
        bail!(
            "--flow-base-scale {scale}: must be in (0, {}]",
            blind::predictor::MAX_BASE_SCALE
        );
    }
    let (tp, fp) = load(&a.sets)?;
    if a.methods.iter().any(|m| m != "ctrv") {
        crate::kernels::note_slow_build();
    }
    let mut policies = Policy::sweep();
    if !policies.contains(&table_policy) {
        policies.push(table_policy);
    }
    let precisions: Vec<Precision> = a
        .precision
        .iter()
        .map(|p| Precision::from_name(p).context("--precision: f32 or int8"))
        .collect::<Result<_>>()?;
    // (method, build, builder): CTRV once, each learned head once per build.
    let mut models = Vec::new();
    for m in &a.methods {
        let make = maker(m)?;
        if m == "ctrv" {
            models.push((m.clone(), None, make));
            continue;
        }
        for &p in &precisions {
            models.push((m.clone(), Some(p), make));
        }
    }
    let threads = blind::par::threads(a.threads);
    let per_run = (tp.samples.len() + fp.samples.len()) as u64;
    let pb = bar(per_run * (models.len() * a.k.len()) as u64);
    let mut runs = Vec::new();
    for &(ref name, precision, make) in &models {
        let model = || make(precision.unwrap_or(Precision::F32), a.flow_seed, scale);
        for &k in &a.k {
            pb.set_message(format!("{} k={k}", label(name, precision)));
            let outcomes = aeb::evaluate_on(&model, k, &tp, &fp, &policies, threads, Some(&pb));
            runs.push(Run {
                method: name.clone(),
                precision,
                k,
                outcomes,
            });
        }
    }
    pb.finish_and_clear();

    println!(
        "AEB evaluation, policy `{table_policy}`: TP score (%) / FP rate (%); {} TP scenarios, {} FP samples",
        tp.scenarios.len(),
        fp.samples.len()
    );
    if scale != 1.0 && a.methods.iter().any(|m| m == "flow") {
        println!("Flow bases: N(0, {scale}²), not the N(0, 1) the head was trained on");
    }
    print!("{:<12}", "Method");
    for k in &a.k {
        print!(" {:>15}", format!("k={k}"));
    }
    println!();
    for (name, precision, _) in &models {
        print!("{:<12}", label(name, *precision));
        for run in runs
            .iter()
            .filter(|r| &r.method == name && r.precision == *precision)
        {
            let o = pick(&run.outcomes, table_policy);
            print!(
                " {:>15}",
                format!("{:.1}/{:.2}", o.tp_score_pct(), o.fp_rate_pct())
            );
        }
        println!();
    }
    println!(
        "\nPer kind, policy `{table_policy}`: TP score (%) per TP kind, FP rate (%) per FP kind:"
    );
    let kinds: Vec<Kind> = Kind::TP.iter().chain(&Kind::FP).copied().collect();
    let names: Vec<&str> = kinds.iter().map(|k| k.name()).collect();
    print_runs(&runs, &names, 14, |run, i| {
        let o = pick(&run.outcomes, table_policy);
        match o.by_kind_pct().find(|e| e.0 == kinds[i]) {
            Some((_, pct, _)) => format!("{pct:.1}"),
            None => "-".into(),
        }
    });

    println!("\nOperating curve (TP score % / FP rate %) per policy:");
    let names: Vec<String> = policies.iter().map(|p| p.to_string()).collect();
    print_runs(&runs, &names, 11, |run, i| {
        let o = pick(&run.outcomes, policies[i]);
        format!("{:.1}/{:.1}", o.tp_score_pct(), o.fp_rate_pct())
    });

    let flips = flip_counts(&runs, table_policy);
    if !flips.is_empty() {
        println!(
            "\nDecisions that flip between f32 and int8, policy `{table_policy}` ({} TP timestamps, {} TP scenarios, {} FP samples):",
            tp.samples.len(),
            tp.scenarios.len(),
            fp.samples.len()
        );
        println!(
            "{:<12} {:>4} {:>14} {:>18} {:>10}",
            "Method", "k", "TP timestamps", "TP first trigger", "FP samples"
        );
        for (method, k, f) in &flips {
            println!(
                "{:<12} {:>4} {:>14} {:>18} {:>10}",
                label(method, None),
                k,
                f.tp_timestamps,
                f.tp_scenarios,
                f.fp_samples
            );
        }
    }

    if let Some(path) = &a.json {
        let doc = json!({
            "sets": a.sets.display().to_string(),
            "tp_scenarios": tp.scenarios.len(),
            "tp_timestamps": tp.samples.len(),
            "fp_samples": fp.samples.len(),
            "table_policy": table_policy.to_string(),
            "flow_seed": a.flow_seed,
            "flow_base_scale": json_f32(scale),
            "flips": flips.iter().map(|(method, k, f)| json!({
                "method": method,
                "k": k,
                "policy": table_policy.to_string(),
                "tp_timestamps": f.tp_timestamps,
                "tp_scenarios": f.tp_scenarios,
                "fp_samples": f.fp_samples,
            })).collect::<Vec<_>>(),
            "runs": runs.iter().map(|r| json!({
                "method": r.method,
                "precision": r.precision.map(Precision::name),
                "k": r.k,
                "policies": r.outcomes.iter().map(|o| json!({
                    "policy": o.policy.to_string(),
                    "tp_score_pct": o.tp_score_pct(),
                    "tp_triggered": o.tp_triggered,
                    "tp_scenarios": o.tp_scenarios,
                    "fp_rate_pct": o.fp_rate_pct(),
                    "fp_triggers": o.fp_triggers,
                    "fp_samples": o.fp_samples,
                    "by_kind": o.by_kind_pct().map(|(kind, pct, n)| json!({
                        "kind": kind.name(),
                        "n": n,
                        (if kind.is_tp() { "tp_score_pct" } else { "fp_rate_pct" }): pct,
                    })).collect::<Vec<_>>(),
                })).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        });
        let text = serde_json::to_string_pretty(&doc)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.curve {
        // One colour per method and k; the int8 build of it dashed.
        let mut groups: Vec<(&str, usize)> = Vec::new();
        let mut curves = Vec::new();
        for r in &runs {
            let key = (r.method.as_str(), r.k);
            let group = groups.iter().position(|&g| g == key).unwrap_or_else(|| {
                groups.push(key);
                groups.len() - 1
            });
            curves.push(aeb::plot::Curve {
                label: format!("{} k={}", r.label(), r.k),
                points: Policy::sweep()
                    .iter()
                    .map(|&p| {
                        let o = pick(&r.outcomes, p);
                        (o.fp_rate_pct(), o.tp_score_pct())
                    })
                    .collect(),
                group,
                dashed: r.precision == Some(Precision::Int8),
            });
        }
        aeb::plot::operating_curve(path, &curves)?;
    }
    Ok(())
}

fn calibrate(a: CalibrateArgs) -> Result<()> {
    let policy = parse_policy(&a.policy)?;
    if a.k == 0 || a.k > blind::types::MAX_K {
        bail!("--k {}: must be in 1..={}", a.k, blind::types::MAX_K);
    }
    if a.scales.is_empty() {
        bail!("--scales: give at least one scale");
    }
    if let Some(s) = a
        .scales
        .iter()
        .find(|&&s| !blind::predictor::base_scale_ok(s))
    {
        bail!(
            "--scales: {s} is outside (0, {}]",
            blind::predictor::MAX_BASE_SCALE
        );
    }
    if !(0.0..=100.0).contains(&a.min_tp) {
        bail!("--min-tp {}: must be a TP score in [0, 100] %", a.min_tp);
    }
    let precision = Precision::from_name(&a.precision).context("--precision: f32 or int8")?;
    let (tp, fp) = load(&a.sets)?;
    crate::kernels::note_slow_build();
    let make = maker("flow")?;
    let threads = blind::par::threads(a.threads);
    let pb = bar((tp.samples.len() + fp.samples.len()) as u64 * a.scales.len() as u64);
    let mut grid = Vec::with_capacity(a.scales.len());
    for &scale in &a.scales {
        pb.set_message(format!("scale {scale}"));
        let model = || make(precision, a.flow_seed, scale);
        let outcomes = aeb::evaluate_on(&model, a.k, &tp, &fp, &[policy], threads, Some(&pb));
        let o = pick(&outcomes, policy);
        grid.push((o.tp_score_pct(), o.fp_rate_pct(), o.tp_triggered));
    }
    pb.finish_and_clear();
    let points: Vec<(f64, f64)> = grid.iter().map(|g| (g.0, g.1)).collect();
    let chosen = aeb::pick_operating_point(&points, a.min_tp);

    println!(
        "Flow base scale on {} ({} TP scenarios, {} FP samples), {} flow k={}, policy `{policy}`, flow seed {}:",
        a.sets.display(),
        tp.scenarios.len(),
        fp.samples.len(),
        precision.name(),
        a.k,
        a.flow_seed
    );
    println!(
        "{:>6} {:>13} {:>12} {:>13}",
        "scale", "TP score (%)", "FP rate (%)", "TP triggered"
    );
    for (i, (&scale, g)) in a.scales.iter().zip(&grid).enumerate() {
        println!(
            "{scale:>6} {:>13.1} {:>12.2} {:>13}{}",
            g.0,
            g.1,
            format!("{}/{}", g.2, tp.scenarios.len()),
            if chosen == Some(i) { "  <- chosen" } else { "" }
        );
    }
    if let Some(path) = &a.json {
        let doc = json!({
            "sets": a.sets.display().to_string(),
            "tp_scenarios": tp.scenarios.len(),
            "fp_samples": fp.samples.len(),
            "precision": precision.name(),
            "k": a.k,
            "policy": policy.to_string(),
            "flow_seed": a.flow_seed,
            "min_tp_pct": a.min_tp,
            "grid": a.scales.iter().zip(&grid).map(|(&scale, g)| json!({
                "flow_base_scale": json_f32(scale),
                "tp_score_pct": g.0,
                "fp_rate_pct": g.1,
                "tp_triggered": g.2,
            })).collect::<Vec<_>>(),
            "chosen_flow_base_scale": chosen.map(|i| json_f32(a.scales[i])),
        });
        let text = serde_json::to_string_pretty(&doc)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    match chosen {
        Some(i) => {
            println!(
                "Chosen: --flow-base-scale {} (the lowest FP rate with a TP score of at least {} %); evaluate it on other sets with `blind aeb eval --flow-base-scale {}`.",
                a.scales[i], a.min_tp, a.scales[i]
            );
            Ok(())
        }
        None => bail!(
            "no scale of --scales keeps the TP score at or above --min-tp {} % on {} (best {:.1} %)",
            a.min_tp,
            a.sets.display(),
            points.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max)
        ),
    }
}

/// An f32 option value as the JSON number it was written as (`1.2`, not the f32's
/// `1.2000000476837158`).
fn json_f32(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// Per learned method and k evaluated in both builds, where their `policy` decisions differ.
fn flip_counts(runs: &[Run], policy: Policy) -> Vec<(String, usize, Flips)> {
    let mut out = Vec::new();
    for a in runs.iter().filter(|r| r.precision == Some(Precision::F32)) {
        let int8 = runs
            .iter()
            .find(|b| b.precision == Some(Precision::Int8) && b.method == a.method && b.k == a.k);
        if let Some(b) = int8 {
            let flips = Flips::between(pick(&a.outcomes, policy), pick(&b.outcomes, policy))
                .expect("both builds ran on the same sets");
            out.push((a.method.clone(), a.k, flips));
        }
    }
    out
}

fn pick(outcomes: &[Outcome], p: Policy) -> &Outcome {
    outcomes
        .iter()
        .find(|o| o.policy == p)
        .expect("every run evaluates every policy")
}
