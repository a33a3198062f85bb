//! Where the open-loop misses fall: each method's k = 10 candidates on the held-out NGSIM
//! windows (the split `blind eval` reads from the CSV), moving windows only (speed now ≥ 2
//! m/s), per speed band at "now". A miss is a window whose nearest candidate endpoint at 2 s
//! is more than 2 m from the true one (the miss rate of `blind eval`). Columns:
//!
//! - windows and miss rate;
//! - longitudinal: the share of the misses whose nearest candidate is off more along the ego
//!   x axis than across it;
//! - ahead / behind: the share of the misses whose true endpoint lies more than 1 m ahead of
//!   (the driver went further than the fastest candidate) or behind every candidate's along x;
//! - dx0: the mean error along x of candidate 0 (the AR head's most probable mode, the flow
//!   head's zero-base candidate) over the band's windows, negative when short of the truth;
//! - bins: the mean error in path length at 2 s that the AR head's speed bins alone cause, the
//!   true path with each 0.2 s step's mean speed replaced by its bin's value (what decoding
//!   the true bins would give).
//!
//! `cargo run --release --example eval_misses -- [CSV] [flow|ar|ctrv ...]
//! [--flow-base-scale S]` (defaults: `../shared/data/ngsim/tracks.csv`, `flow ar`, 1: the
//! flow head's Gaussian bases scaled by `S`, as `blind eval --flow-base-scale`).

use std::path::PathBuf;

use blind::data::Dataset;
use blind::data::ngsim::{NgsimOptions, Split, default_csv_path};
use blind::eval::{MOVING_MIN_SPEED, Method};
use blind::predictor::{Precision, speed_of_bin};
use blind::types::{Distribution, HISTORY_LEN, STEP_S, STEPS};

const K: usize = 10;
const MISS_M: f32 = 2.0;
/// Lower edges of the speed bands (m/s).
const BANDS: [f32; 4] = [MOVING_MIN_SPEED, 10.0, 20.0, 30.0];

#[derive(Default, Clone, Copy)]
struct Band {
    windows: usize,
    misses: usize,
    longitudinal: usize,
    /// Misses whose true endpoint lies more than 1 m ahead of every candidate's, and behind.
    ahead: usize,
    behind: usize,
    /// Sum over the windows of candidate 0's endpoint error along x (m).
    dx0: f64,
    /// Sum over the windows of |path length at 2 s with every step's true speed replaced by
    /// its AR speed-bin value − the true path length| (m).
    quant: f64,
}

/// The path length at 2 s of `truth` against the same path with each 0.2 s step's mean speed
/// replaced by the value of its AR speed bin ([`speed_of_bin`] of the bin `⌊v / width⌋`).
fn speed_bin_error(truth: &[[f32; 2]; STEPS]) -> f64 {
    let width = f64::from(speed_of_bin(2) - speed_of_bin(1));
    let mut prev = [0.0f32; 2];
    let mut err = 0.0;
    for p in truth {
        let len = f64::from((p[0] - prev[0]).hypot(p[1] - prev[1]));
        let v = len / f64::from(STEP_S);
        let q = f64::from(speed_of_bin((v / width).floor() as i64));
        err += (q - v) * f64::from(STEP_S);
        prev = *p;
    }
    err.abs()
}

fn main() {
    let mut csv = default_csv_path();
    let mut methods = vec![];
    let mut scale = 1.0f32;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "flow" => methods.push(Method::Flow),
            "ar" => methods.push(Method::Ar),
            "ctrv" => methods.push(Method::Ctrv),
            "--flow-base-scale" => {
                scale = match args.next().and_then(|v| v.parse().ok()) {
                    Some(v) => v,
                    None => {
                        eprintln!("error: --flow-base-scale needs a number");
                        std::process::exit(2);
                    }
                }
            }
            _ => csv = PathBuf::from(a),
        }
    }
    if methods.is_empty() {
        methods = vec![Method::Flow, Method::Ar];
    }
    let opts = NgsimOptions {
        split: Split::Val,
        ..NgsimOptions::default()
    };
    let set = Dataset::from_ngsim_csv(&csv, &opts).unwrap_or_else(|e| {
        eprintln!("error: {}: {e}", csv.display());
        std::process::exit(1);
    });
    let mut dist = Box::new(Distribution::default());
    for method in methods {
        let model = match method {
            Method::Flow => Precision::F32.flow_scaled(0, scale),
            m => Some(m.model(Precision::F32, 0)),
        };
        let Some(mut model) = model else {
            eprintln!("error: --flow-base-scale {scale} is out of range");
            std::process::exit(2);
        };
        let mut bands = [Band::default(); BANDS.len()];
        let mut most = 0;
        for (i, truth) in set.future.iter().enumerate() {
            let h = set.history(i);
            let v = h.speed[HISTORY_LEN - 1];
            let Some(b) = BANDS.iter().rposition(|&lo| v >= lo) else {
                continue;
            };
            model.predict(&h, K, &mut dist);
            let end = truth[STEPS - 1];
            let cands = &dist.trajectories[..dist.len.min(K)];
            most = most.max(cands.len());
            let err = |c: &[[f32; 2]; STEPS]| {
                let e = c[STEPS - 1];
                [e[0] - end[0], e[1] - end[1]]
            };
            let Some(best) = cands
                .iter()
                .map(err)
                .min_by(|a, b| a[0].hypot(a[1]).total_cmp(&b[0].hypot(b[1])))
            else {
                continue;
            };
            let band = &mut bands[b];
            band.windows += 1;
            band.dx0 += f64::from(err(&cands[0])[0]);
            band.quant += speed_bin_error(truth);
            if best[0].hypot(best[1]) > MISS_M {
                band.misses += 1;
                band.longitudinal += usize::from(best[0].abs() > best[1].abs());
                let xs = cands.iter().map(|c| c[STEPS - 1][0]);
                let (lo, hi) = xs.fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), x| {
                    (l.min(x), h.max(x))
                });
                band.ahead += usize::from(end[0] > hi + 1.0);
                band.behind += usize::from(end[0] < lo - 1.0);
            }
        }
        let plural = if most == 1 { "" } else { "s" };
        println!(
            "{} k = {K} ({most} candidate{plural}), NGSIM validation, moving windows",
            method.name()
        );
        println!(
            "  speed now (m/s) | windows | miss rate | longitudinal |   ahead |  behind | dx0 (m) \
             | bins (m)"
        );
        let mut all = Band::default();
        for (i, b) in bands.iter().enumerate() {
            let hi = BANDS.get(i + 1).map_or("".into(), |h| format!("{h:.0}"));
            print_band(&format!("{:.0}–{hi}", BANDS[i]), b);
            all.windows += b.windows;
            all.misses += b.misses;
            all.longitudinal += b.longitudinal;
            all.ahead += b.ahead;
            all.behind += b.behind;
            all.dx0 += b.dx0;
            all.quant += b.quant;
        }
        print_band("all", &all);
    }
}

fn print_band(name: &str, b: &Band) {
    let pct = |n: usize, d: usize| {
        if d == 0 {
            "n/a".to_string()
        } else {
            format!("{:.1} %", 100.0 * n as f64 / d as f64)
        }
    };
    println!(
        "  {name:>15} | {:>7} | {:>9} | {:>12} | {:>7} | {:>7} | {:>7.3} | {:>8.3}",
        b.windows,
        pct(b.misses, b.windows),
        pct(b.longitudinal, b.misses),
        pct(b.ahead, b.misses),
        pct(b.behind, b.misses),
        b.dx0 / b.windows.max(1) as f64,
        b.quant / b.windows.max(1) as f64
    );
}
