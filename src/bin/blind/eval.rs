//! `blind eval`: Table I (minADE / minFDE / miss rate at k = 1, 5, 10) per dataset for CTRV,
//! k-CTRV and the compiled AR and flow heads; JSON rows and example-prediction PNGs.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use blind::data::Dataset;
use blind::data::ngsim::{self, NgsimOptions, Split};
use blind::eval::{self, EvalOptions, EvalSet, Method, Row, Subset};
use blind::plot::{self, Panel};
use blind::predictor::Precision;
use blind::types::{Distribution, MAX_K};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitArg {
    Train,
    Val,
    All,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A dataset: an `.npz` file (the `blind data` format) or an NGSIM-format `.csv` track
    /// file (cut into windows, split by --ngsim-split). Repeat for several datasets.
    #[arg(long = "data", value_name = "PATH", required = true)]
    data: Vec<PathBuf>,
    /// Which windows of an NGSIM CSV to evaluate: the held-out validation scenario files by
    /// default.
    #[arg(long, value_enum, default_value_t = SplitArg::Val)]
    ngsim_split: SplitArg,
    /// Evaluate each NGSIM location (US101, Lankershim) as its own dataset.
    #[arg(long)]
    ngsim_by_location: bool,
    /// Methods to evaluate, comma-separated: ctrv, k-ctrv, ar, flow.
    #[arg(long, value_delimiter = ',', default_value = "ctrv,k-ctrv,ar,flow")]
    methods: Vec<String>,
    /// Values of k, comma-separated, each in 1..=10.
    #[arg(long = "k", value_delimiter = ',', default_value = "1,5,10")]
    ks: Vec<usize>,
    /// Evaluate every N-th window of each dataset.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    stride: u64,
    /// At most N windows per dataset (after --stride).
    #[arg(long, value_name = "N")]
    limit: Option<usize>,
    /// Seed of the flow sampler's Gaussian bases (each window draws its own from this seed and
    /// its history).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Standard deviation of the flow sampler's Gaussian bases, in (0, 4]: 1 is what the head
    /// was trained on; above 1 the candidates spread wider.
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    flow_base_scale: f32,
    /// Which build of the models the AR and flow heads run: f32, or the int8 quantisation.
    #[arg(long, default_value = "f32", value_parser = ["f32", "int8"])]
    precision: String,
    /// Force the turn indicator to Off in every history (to measure its effect).
    #[arg(long)]
    indicator_off: bool,
    /// Threads, each with its own models and a block of the windows (default: every core).
    /// The results do not depend on it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    threads: Option<u64>,
    /// Write the rows as JSON: a list of {dataset, subset, method, k, windows, ade_m, fde_m,
    /// miss_rate}, miss_rate as a fraction in [0, 1].
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write example-prediction PNGs into DIR (created if missing).
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
    /// Example figures per dataset with --plot: half the moving windows with the largest
    /// lateral displacement at 2 s, half spread evenly.
    #[arg(long, default_value_t = 6)]
    plot_count: usize,
}

/// Datasets named by one `--data` path.
fn load(path: &Path, args: &Args) -> Result<Vec<Dataset>> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("npz") => Ok(vec![Dataset::read_npz(path)?]),
        Some("csv") => {
            let split = match args.ngsim_split {
                SplitArg::Train => Split::Train,
                SplitArg::Val => Split::Val,
                SplitArg::All => Split::All,
            };
            let suffix = match split {
                Split::Train => "-train",
                Split::Val => "-val",
                Split::All => "",
            };
            let tracks = ngsim::read_tracks(path)?;
            let locations: Vec<Option<String>> = if args.ngsim_by_location {
                let set: BTreeSet<String> = tracks.iter().map(|t| t.location.clone()).collect();
                set.into_iter().map(Some).collect()
            } else {
                vec![None]
            };
            let mut out = Vec::new();
            for location in locations {
                let opts = NgsimOptions {
                    split,
                    location,
                    ..NgsimOptions::default()
                };
                let mut d = ngsim::windows(&tracks, &opts, || {})?;
                d.name = format!("{}{suffix}", opts.dataset_name());
                out.push(d);
            }
            Ok(out)
        }
        _ => bail!(
            "{}: expected an .npz dataset or an NGSIM-format .csv file",
            path.display()
        ),
    }
}

fn options(args: &Args) -> Result<EvalOptions> {
    let methods = args
        .methods
        .iter()
        .map(|m| {
            Method::from_name(m.trim()).with_context(|| {
                format!("--methods: unknown method `{m}` (expected ctrv, k-ctrv, ar, flow)")
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let opts = EvalOptions {
        methods,
        ks: args.ks.clone(),
        stride: usize::try_from(args.stride).unwrap_or(usize::MAX),
        limit: args.limit,
        seed: args.seed,
        flow_base_scale: args.flow_base_scale,
        precision: Precision::from_name(&args.precision).context("--precision: f32 or int8")?,
        indicator_off: args.indicator_off,
    };
    opts.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(opts)
}

fn progress(total: u64, name: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    if let Ok(style) = ProgressStyle::with_template(
        "{prefix:>16} [{bar:32}] {pos}/{len} windows ({per_sec}, eta {eta})",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix(name.to_string());
    bar
}

/// The windows drawn with --plot: among the evaluated moving windows, half with the largest
/// |y| at 2 s, the rest spread evenly; sorted by index.
fn plot_windows(set: &EvalSet, opts: &EvalOptions, count: usize) -> Vec<usize> {
    let moving: Vec<usize> = opts
        .windows(set.len())
        .filter(|&i| Subset::Moving.contains(&set.histories[i]))
        .collect();
    if moving.is_empty() || count == 0 {
        return Vec::new();
    }
    let mut by_lateral = moving.clone();
    by_lateral.sort_by(|&a, &b| {
        let y = |i: usize| set.futures[i][9][1].abs();
        y(b).total_cmp(&y(a))
    });
    let mut pick: Vec<usize> = by_lateral.iter().copied().take(count / 2).collect();
    let even = count - pick.len();
    for j in 0..even {
        let i = moving[(j * moving.len() + moving.len() / 2) / even.max(1) % moving.len()];
        if !pick.contains(&i) {
            pick.push(i);
        }
    }
    pick.sort_unstable();
    pick
}

fn plot_examples(set: &EvalSet, opts: &EvalOptions, dir: &Path, count: usize) -> Result<usize> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let mut ar = Method::Ar.model(opts.precision, opts.seed);
    let mut flow = Method::Flow.model_for(opts).with_context(|| {
        format!(
            "--flow-base-scale {}: outside (0, {}]",
            opts.flow_base_scale,
            blind::predictor::MAX_BASE_SCALE
        )
    })?;
    let mut ctrv = Method::Ctrv.model(opts.precision, opts.seed);
    let (mut da, mut df, mut dc) = (
        Box::new(Distribution::default()),
        Box::new(Distribution::default()),
        Box::new(Distribution::default()),
    );
    let windows = plot_windows(set, opts, count);
    let safe: String = set
        .name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    for &i in &windows {
        let h = opts.prepare(&set.histories[i]);
        ar.predict(&h, MAX_K, &mut da);
        flow.predict(&h, MAX_K, &mut df);
        ctrv.predict(&h, 1, &mut dc);
        let ind = if opts.indicator_off {
            " (indicator forced off)"
        } else {
            ""
        };
        let title = format!("{} #{i}: {}{ind}", set.name, plot::describe(&h));
        let panels = [
            Panel {
                title: "AR top-10 (opacity: mode probability)".into(),
                dist: &da,
            },
            Panel {
                title: if opts.flow_base_scale == 1.0 {
                    format!("flow, 10 samples (seed {})", opts.seed)
                } else {
                    format!(
                        "flow, 10 samples (seed {}, bases x{})",
                        opts.seed, opts.flow_base_scale
                    )
                },
                dist: &df,
            },
        ];
        let path = dir.join(format!("{safe}-{i:06}.png"));
        plot::prediction_png(
            &path,
            &title,
            &h,
            &set.futures[i],
            &dc.trajectories[0],
            &panels,
        )?;
    }
    Ok(windows.len())
}

pub fn run(args: Args) -> Result<()> {
    let opts = options(&args)?;
    let mut sets = Vec::new();
    for path in &args.data {
        for d in load(path, &args)? {
            sets.push(EvalSet::from(&d));
        }
    }
    if args.methods.iter().any(|m| m == "ar" || m == "flow") {
        crate::kernels::note_slow_build();
    }
    if !plot::text_available() && args.plot.is_some() {
        eprintln!("note: no font found (set BLIND_PLOT_FONT to a .ttf file); figures have no text");
    }
    let threads = blind::par::threads(args.threads);
    let mut rows: Vec<Row> = Vec::new();
    for set in &sets {
        let total = opts.windows(set.len()).count() as u64;
        let bar = progress(total, &set.name);
        rows.extend(
            eval::evaluate_on(set, &opts, threads, || bar.inc(1)).map_err(anyhow::Error::msg)?,
        );
        bar.finish_and_clear();
        if let Some(dir) = &args.plot {
            let n = plot_examples(set, &opts, dir, args.plot_count)?;
            eprintln!("{}: {n} figures in {}", set.name, dir.display());
        }
    }
    if opts.precision != Precision::F32 {
        println!(
            "AR and flow run the {} build of the models\n",
            opts.precision.name()
        );
    }
    if opts.indicator_off {
        println!("indicator forced off in every history\n");
    }
    print!("{}", eval::format_table(&rows));
    if let Some(path) = &args.json {
        let file = File::create(path).with_context(|| format!("{}", path.display()))?;
        eval::write_json(&rows, BufWriter::new(file))
            .with_context(|| format!("{}", path.display()))?;
    }
    Ok(())
}
