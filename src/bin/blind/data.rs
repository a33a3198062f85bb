//! `blind data`: make and inspect `.npz` datasets.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use blind::data::ngsim::{self, NgsimOptions, Split};
use blind::data::synth::{self, SynthOptions};
use blind::data::{Behaviour, Dataset};
use blind::types::VehicleType;
use clap::{Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Windows from NGSIM-format CSV tracks: 1.2 s history, 2.0 s ego-frame future.
    ///
    /// Scenario files are split per location: the last 20 % of each location's files (in
    /// natural name order) are validation. Prints window counts per location.
    Ngsim(NgsimArgs),
    /// Synthetic driving with indicator and vehicle types, deterministic from the seed.
    Synth(SynthArgs),
    /// The synthetic domains and what they simulate.
    ListDomains,
    /// Shapes and simple statistics of an `.npz` dataset.
    Info {
        /// The `.npz` file.
        file: PathBuf,
    },
}

#[derive(clap::Args, Debug)]
struct NgsimArgs {
    /// The tracks CSV.
    #[arg(long, default_value = ngsim::DEFAULT_CSV)]
    csv: PathBuf,
    /// Which scenario files to take.
    #[arg(long, value_enum, default_value_t = SplitArg::All)]
    split: SplitArg,
    /// A window starts every N states.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    stride: u32,
    /// Which recording site.
    #[arg(long, value_enum, default_value_t = LocationArg::All)]
    location: LocationArg,
    /// Output `.npz` file.
    #[arg(short, long)]
    output: PathBuf,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SplitArg {
    Train,
    Val,
    All,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum LocationArg {
    Us101,
    Lankershim,
    All,
}

#[derive(clap::Args, Debug)]
struct SynthArgs {
    /// Domain name (see `blind data list-domains`) or `all` for one file per domain.
    #[arg(long, default_value = "all")]
    domain: String,
    /// Windows per domain.
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    /// Random seed; the same seed gives byte-identical files.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scale of the history measurement noise (0 turns it off).
    #[arg(long, default_value_t = 1.0)]
    noise: f64,
    /// Output `.npz` file, or a directory for `--domain all` (files `<domain>.npz`).
    #[arg(short, long)]
    output: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    match args.command {
        Command::Ngsim(a) => run_ngsim(a),
        Command::Synth(a) => run_synth(a),
        Command::ListDomains => {
            for d in synth::domains() {
                println!("{:<18} {}", d.name, d.description);
            }
            Ok(())
        }
        Command::Info { file } => {
            let ds = Dataset::read_npz(&file)?;
            print_info(&file, &ds);
            Ok(())
        }
    }
}

fn run_ngsim(a: NgsimArgs) -> Result<()> {
    let start = Instant::now();
    let spinner = ProgressBar::new_spinner().with_message(format!("reading {}", a.csv.display()));
    spinner.enable_steady_tick(std::time::Duration::from_millis(120));
    let tracks = ngsim::read_tracks(&a.csv)?;
    spinner.finish_and_clear();
    let opts = NgsimOptions {
        stride: a.stride as usize,
        split: match a.split {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
            SplitArg::All => Split::All,
        },
        location: match a.location {
            LocationArg::Us101 => Some("US101".into()),
            LocationArg::Lankershim => Some("Lankershim".into()),
            LocationArg::All => None,
        },
        ..NgsimOptions::default()
    };
    let bar = progress(tracks.len() as u64, "tracks");
    let ds = ngsim::windows(&tracks, &opts, || bar.inc(1))?;
    bar.finish_and_clear();
    if ds.is_empty() {
        bail!(
            "no windows: no track of {} matches these options",
            a.csv.display()
        );
    }

    let files = ngsim::scenario_files(&tracks, opts.val_fraction);
    println!(
        "{} tracks, {} scenario files in {}",
        tracks.len(),
        files.len(),
        a.csv.display()
    );
    println!(
        "{:<12} {:>6} {:>9} {:>9}",
        "location", "files", "windows", "moving"
    );
    let mut locations: Vec<&str> = files.iter().map(|f| f.location.as_str()).collect();
    locations.dedup();
    for loc in locations {
        let groups: Vec<i64> = files
            .iter()
            .filter(|f| f.location == loc)
            .map(|f| f.group)
            .collect();
        let part = ds.filter(|i| groups.contains(&ds.group[i]));
        if part.is_empty() {
            continue;
        }
        let used = groups.iter().filter(|g| part.group.contains(g)).count();
        println!(
            "{:<12} {:>6} {:>9} {:>9}",
            loc,
            used,
            part.len(),
            part.moving_count()
        );
    }
    println!(
        "{:<12} {:>6} {:>9} {:>9}   (moving: speed at \"now\" >= 2 m/s)",
        "all",
        ds.stats().groups,
        ds.len(),
        ds.moving_count()
    );
    ds.write_npz(&a.output)?;
    println!(
        "wrote {} ({}, {:?} split, stride {}) in {:.1} s",
        a.output.display(),
        ds.name,
        opts.split,
        opts.stride,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_synth(a: SynthArgs) -> Result<()> {
    let domains: Vec<synth::Domain> = if a.domain == "all" {
        synth::domains()
    } else {
        vec![synth::domain(&a.domain).with_context(|| {
            let names: Vec<String> = synth::domains().into_iter().map(|d| d.name).collect();
            format!(
                "unknown domain `{}`; known: {}, all",
                a.domain,
                names.join(", ")
            )
        })?]
    };
    let all = a.domain == "all";
    if all {
        std::fs::create_dir_all(&a.output)
            .with_context(|| format!("cannot create directory {}", a.output.display()))?;
    }
    for d in domains {
        let start = Instant::now();
        let opts = SynthOptions {
            samples: a.samples,
            seed: a.seed,
            noise_scale: a.noise,
        };
        let bar = progress(a.samples as u64, &d.name);
        let ds = synth::generate_with_progress(&d, &opts, |n| bar.set_position(n as u64))?;
        bar.finish_and_clear();
        let path = if all {
            a.output.join(format!("{}.npz", d.name))
        } else {
            a.output.clone()
        };
        ds.write_npz(&path)?;
        let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        println!(
            "{}: {} windows, {} episodes, {} moving -> {} ({:.0} KiB) in {:.2} s",
            d.name,
            ds.len(),
            ds.stats().groups,
            ds.moving_count(),
            path.display(),
            bytes as f64 / 1024.0,
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{msg:>16} [{bar:40}] {pos}/{len} ({eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

fn print_info(file: &std::path::Path, ds: &Dataset) {
    let n = ds.len();
    let s = ds.stats();
    println!("{}: dataset `{}`, {} windows", file.display(), ds.name, n);
    println!("  speed            f32 [{n}, 12]");
    println!("  curvature        f32 [{n}, 12]");
    println!("  indicator        i64 [{n}, 12]");
    println!("  vehicle_type     i64 [{n}]");
    println!("  future           f32 [{n}, 10, 2]");
    println!("  future_speed     f32 [{n}, 10]");
    println!("  future_curvature f32 [{n}, 10]");
    println!("  group            i64 [{n}]   ({} distinct)", s.groups);
    println!("  behaviour        i64 [{n}]");
    println!("  name             u8  [{}]", ds.name.len());
    println!(
        "moving (speed at now >= 2 m/s): {} ({:.1} %)",
        s.moving,
        100.0 * s.moving as f64 / n.max(1) as f64
    );
    println!(
        "speed at now: mean {:.2} m/s, max {:.2} m/s; max |curvature| {:.4} 1/m",
        s.mean_speed_now, s.max_speed_now, s.max_abs_curvature
    );
    println!(
        "2.0 s waypoint: mean distance {:.2} m, max |y| {:.2} m; indicator on at now: {}",
        s.mean_future_distance, s.max_abs_future_lateral, s.indicator_on_now
    );
    let types: Vec<String> = VehicleType::ALL
        .iter()
        .zip(s.vehicle_types)
        .filter(|(_, c)| *c > 0)
        .map(|(t, c)| format!("{} {c}", t.name()))
        .collect();
    println!("vehicle types: {}", types.join(", "));
    let behaviours: Vec<String> = Behaviour::ALL
        .iter()
        .zip(s.behaviours)
        .filter(|(_, c)| *c > 0)
        .map(|(b, c)| format!("{} {c}", b.name()))
        .collect();
    println!("behaviours: {}", behaviours.join(", "));
}
