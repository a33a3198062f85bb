//! Which candidates keep the `all` trigger from firing in a TP scenario's full-score window:
//! at the timestamps nearest time-to-collision 2.0 s and 1.5 s (the window's edges, see
//! `docs/aeb.md`), the candidates of a method that do not collide, classed by where they end
//! at 2 s against constant speed straight ahead: braking (more than 2 m behind, less than 1 m
//! to the side), swerving (at least 1 m to the side), or near constant speed (the rest).
//!
//! `cargo run --release --example aeb_free_candidates -- [SETS] [ar|flow] [-v]`
//! (defaults: `data/aeb`, `ar`; `-v` lists every scenario's free candidates).

use std::path::PathBuf;

use blind::aeb::collision::{Footprint, trajectory_collides};
use blind::aeb::{AebSet, io};
use blind::predictor::Precision;
use blind::types::{Distribution, HISTORY_LEN, IntentModel, STEP_S, STEPS};

const K: usize = 10;

/// Free candidates at one time-to-collision: per class, their count and largest weight.
#[derive(Default)]
struct Tally {
    scenarios: usize,
    with_free: usize,
    /// braking, swerving, near constant speed: (count, largest weight).
    classes: [(usize, f32); 3],
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let verbose = args.iter().any(|a| a == "-v");
    args.retain(|a| a != "-v");
    let dir = PathBuf::from(args.first().map_or("data/aeb", String::as_str));
    let method = args.get(1).map_or("ar", String::as_str);
    let mut model: Box<dyn IntentModel> = match method {
        "ar" => Precision::F32.ar(),
        "flow" => Precision::F32.flow(0),
        other => {
            eprintln!("error: unknown method `{other}` (ar or flow)");
            std::process::exit(2);
        }
    };
    let tp: AebSet = io::read_set(&dir.join("tp.npz")).unwrap_or_else(|e| {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    });
    let horizon = STEP_S * STEPS as f32;
    let mut tallies = [(2.0f32, Tally::default()), (1.5, Tally::default())];
    for (si, sc) in tp.scenarios.iter().enumerate() {
        for (ttc, tally) in tallies.iter_mut() {
            let want = sc.collision_time - *ttc;
            let Some(s) = tp
                .samples
                .iter()
                .filter(|s| s.scenario as usize == si)
                .min_by(|a, b| (a.time - want).abs().total_cmp(&(b.time - want).abs()))
            else {
                continue;
            };
            let mut dist = Distribution::default();
            model.predict(&s.history, K, &mut dist);
            let fp = Footprint::of(s.history.vehicle_type);
            let v0 = s.history.speed[HISTORY_LEN - 1];
            let mut free = Vec::new();
            for (traj, &w) in dist.trajectories.iter().zip(&dist.weights).take(dist.len) {
                if !trajectory_collides(traj, &fp, &s.obstacles) {
                    let [x, y] = traj[STEPS - 1];
                    free.push((x - v0 * horizon, y, w));
                }
            }
            tally.scenarios += 1;
            tally.with_free += usize::from(!free.is_empty());
            for &(dx, y, w) in &free {
                let class = if y.abs() >= 1.0 {
                    1
                } else if dx < -2.0 {
                    0
                } else {
                    2
                };
                let c = &mut tally.classes[class];
                c.0 += 1;
                c.1 = c.1.max(w);
            }
            if verbose {
                print!(
                    "scenario {si:3} {:<14} v0 {v0:5.1} m/s, TTC {ttc}: {} free",
                    sc.kind.name(),
                    free.len()
                );
                for (dx, y, w) in &free {
                    print!(" ({dx:+.1} m, {y:+.1} m, w {w:.3})");
                }
                println!();
            }
        }
    }
    println!(
        "{method} k={K} on {}: candidates that do not collide (offset from constant speed at {horizon} s)",
        dir.display()
    );
    for (ttc, t) in &tallies {
        let [b, s, c] = t.classes;
        println!(
            "TTC {ttc} s: {}/{} scenarios have one; braking {} (max weight {:.3}), swerving {} ({:.3}), near constant speed {} ({:.3})",
            t.with_free, t.scenarios, b.0, b.1, s.0, s.1, c.0, c.1
        );
    }
}
