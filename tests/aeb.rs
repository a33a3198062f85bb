//! AEB evaluation: geometry, policies, scoring, generator and the `blind aeb` command, on the
//! committed sets in `data/aeb/` and on freshly generated ones.

#[path = "support/cli.rs"]
mod cli;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use blind::aeb::collision::{Footprint, OBS_TIMES, OrientedBox, trajectory_collides};
use blind::aeb::scenario::ctrv_of;
use blind::aeb::{
    AebSet, Flips, Kind, Policy, evaluate, evaluate_on, generate_fp, generate_tp, io, tp_score,
};
use blind::baselines::{Ctrv, KCtrv};
use blind::predictor::FlowPredictor;
use blind::types::{Distribution, History, IntentModel, STEPS, Trajectory, VehicleType};

fn committed() -> (AebSet, AebSet) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/aeb");
    (
        io::read_set(&dir.join("tp.npz")).expect("committed tp.npz"),
        io::read_set(&dir.join("fp.npz")).expect("committed fp.npz"),
    )
}

fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn key(h: &History) -> Vec<u32> {
    h.speed
        .iter()
        .chain(&h.curvature)
        .map(|v| v.to_bits())
        .chain(h.indicator.iter().map(|i| i.code() as u32))
        .chain([h.vehicle_type.code() as u32])
        .collect()
}

/// Returns the driver's actual future for any history of the sets it was built from.
struct Oracle(HashMap<Vec<u32>, Trajectory>);

impl Oracle {
    fn new(sets: &[&AebSet]) -> Self {
        let mut m = HashMap::new();
        for s in sets.iter().flat_map(|s| &s.samples) {
            m.insert(key(&s.history), s.future);
        }
        Oracle(m)
    }
}

impl IntentModel for Oracle {
    fn name(&self) -> &'static str {
        "oracle"
    }
    fn predict(&mut self, history: &History, _k: usize, out: &mut Distribution) {
        out.trajectories[0] = self.0[&key(history)];
        out.weights[0] = 1.0;
        out.len = 1;
    }
}

/// Always the same straight line at a fixed speed, whatever the history.
struct Fixed(f32);

impl IntentModel for Fixed {
    fn name(&self) -> &'static str {
        "fixed"
    }
    fn predict(&mut self, _h: &History, k: usize, out: &mut Distribution) {
        let n = k.min(3);
        for i in 0..n {
            for j in 0..STEPS {
                out.trajectories[i][j] = [self.0 * 0.2 * (j + 1) as f32, i as f32 * 5.0];
            }
            out.weights[i] = 1.0 / n as f32;
        }
        out.len = n;
    }
}

#[test]
fn committed_sets_load_and_are_consistent() {
    let (tp, fp) = committed();
    assert!(tp.scenarios.len() >= 8 && fp.samples.len() >= 200);
    for s in &tp.samples {
        assert!(s.kind.is_tp());
        let sc = tp.scenarios[s.scenario as usize];
        assert!(s.time < sc.collision_time);
        assert!((sc.collision_time - sc.expert_time - 2.0).abs() < 1e-4);
    }
    assert!(fp.scenarios.is_empty());
    for s in &fp.samples {
        assert!(!s.kind.is_tp());
        let f = Footprint::of(s.history.vehicle_type);
        assert!(
            !trajectory_collides(&s.future, &f, &s.obstacles),
            "FP truth collides"
        );
    }
    let types: std::collections::HashSet<_> = tp
        .samples
        .iter()
        .chain(&fp.samples)
        .map(|s| s.history.vehicle_type)
        .collect();
    assert!(types.len() >= 3, "ego vehicle types vary: {types:?}");
    for k in Kind::FP {
        assert!(fp.samples.iter().any(|s| s.kind == k), "{k:?} present");
    }
}

#[test]
fn generator_is_deterministic_to_the_byte() {
    let (a, b) = (scratch("det-a"), scratch("det-b"));
    for d in [&a, &b] {
        io::write_set(&d.join("tp.npz"), &generate_tp(6, 42, None)).unwrap();
        io::write_set(&d.join("fp.npz"), &generate_fp(40, 42, None)).unwrap();
    }
    for f in ["tp.npz", "fp.npz"] {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert_eq!(x, y, "{f} differs between runs");
    }
    let other = generate_fp(40, 43, None);
    assert_ne!(other, generate_fp(40, 42, None), "the seed matters");
    // Round trip through the file.
    assert_eq!(
        io::read_set(&a.join("fp.npz")).unwrap(),
        generate_fp(40, 42, None)
    );
}

#[test]
fn evaluation_on_threads_equals_one_thread() {
    let (mut tp, mut fp) = committed();
    // 16 samples spread over each set keep the flow head's cost small; the thread counts below
    // split them into blocks differently.
    let every = |v: &mut Vec<blind::aeb::Sample>| {
        let step = v.len().div_ceil(16).max(1);
        *v = v.iter().step_by(step).cloned().collect();
    };
    every(&mut tp.samples);
    every(&mut fp.samples);
    let n = (tp.samples.len() + fp.samples.len()) as u64;
    let policies = Policy::sweep();
    let make = || -> Box<dyn IntentModel> { Box::new(FlowPredictor::new(3)) };
    let want = evaluate(make().as_mut(), 2, &tp, &fp, &policies, None);
    assert!(
        want.iter().any(|o| o.fp_triggers > 0) && want.iter().any(|o| o.tp_triggered > 0),
        "the samples hold decisions of both kinds"
    );
    for threads in [2, 5] {
        let pb = indicatif::ProgressBar::hidden();
        let got = evaluate_on(&make, 2, &tp, &fp, &policies, threads, Some(&pb));
        assert_eq!(got, want, "{threads} threads");
        assert_eq!(pb.position(), n, "one tick per sample on {threads} threads");
    }
}

#[test]
fn ctrv_triggers_on_tp_and_on_most_fp() {
    let (tp, fp) = committed();
    let out = evaluate(&mut Ctrv, 1, &tp, &fp, &[Policy::All], None);
    let o = &out[0];
    assert_eq!(
        o.tp_triggered, o.tp_scenarios,
        "CTRV sees every TP collision"
    );
    assert!(o.tp_score_pct() > 95.0, "{}", o.tp_score_pct());
    assert!(
        o.fp_rate_pct() > 80.0,
        "the FP set is built to fool CTRV: {}",
        o.fp_rate_pct()
    );
    // k-CTRV: more spread, fewer FP under `all`, and TP triggers come later.
    let out10 = evaluate(&mut KCtrv, 10, &tp, &fp, &[Policy::All, Policy::Any], None);
    assert!(out10[0].fp_rate_pct() < o.fp_rate_pct());
    assert!(out10[0].tp_score_pct() < o.tp_score_pct());
    assert!(
        out10[1].fp_rate_pct() >= out10[0].fp_rate_pct(),
        "any ⊇ all"
    );

    // The per-sample decisions behind the counts, and the flips between two evaluations.
    let (a, b) = (&out[0], &out10[0]);
    assert_eq!(a.fired.len(), tp.samples.len() + fp.samples.len());
    assert_eq!(
        a.fired[tp.samples.len()..].iter().filter(|&&f| f).count(),
        a.fp_triggers
    );
    assert_eq!(a.first_trigger.len(), tp.scenarios.len());
    assert_eq!(Flips::between(a, a), Some(Flips::default()));
    let f = Flips::between(a, b).unwrap();
    // CTRV fires on every sample k-CTRV fires on, so every difference is a CTRV-only trigger.
    assert_eq!(f.fp_samples, a.fp_triggers - b.fp_triggers);
    assert!(f.tp_timestamps > 0 && f.tp_scenarios > 0, "{f:?}");
    let fewer = evaluate(
        &mut KCtrv,
        10,
        &tp,
        &generate_fp(3, 9, None),
        &[Policy::All],
        None,
    );
    assert_eq!(Flips::between(a, &fewer[0]), None, "different sets");
}

#[test]
fn oracle_never_triggers_on_fp_and_always_on_tp() {
    let (tp, fp) = committed();
    let mut oracle = Oracle::new(&[&tp, &fp]);
    let out = evaluate(&mut oracle, 1, &tp, &fp, &Policy::sweep(), None);
    for o in &out {
        assert_eq!(o.fp_triggers, 0, "{}", o.policy);
        assert_eq!(o.tp_triggered, o.tp_scenarios, "{}", o.policy);
        assert!(
            o.tp_score_pct() > 95.0,
            "{}: {}",
            o.policy,
            o.tp_score_pct()
        );
    }
}

#[test]
fn generator_ctrv_matches_the_baseline() {
    let (_, fp) = committed();
    for s in fp.samples.iter().take(50) {
        let mut d = Distribution::default();
        Ctrv.predict(&s.history, 1, &mut d);
        let mine = ctrv_of(&s.history);
        for (a, b) in d.trajectories[0].iter().zip(&mine) {
            assert!((a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3);
        }
    }
}

#[test]
fn policies_order_the_operating_curve() {
    let (tp, fp) = committed();
    let out = evaluate(&mut KCtrv, 5, &tp, &fp, &Policy::sweep(), None);
    let get = |p: Policy| out.iter().find(|o| o.policy == p).unwrap().fp_triggers;
    // Raising θ can only remove triggers; `any` and `all` bound the weighted policies.
    let mut prev = get(Policy::Any);
    for i in 1..10 {
        let n = get(Policy::Weighted(i as f32 / 10.0));
        assert!(n <= prev, "θ = {}", i as f32 / 10.0);
        prev = n;
    }
    assert!(get(Policy::All) <= prev);
}

#[test]
fn scoring_is_time_series_first_trigger() {
    // A straight 20 m/s predictor: on a TP set it fires once the obstacle comes into its reach,
    // which depends on the scenario; a model that never predicts anything scores 0.
    let (tp, fp) = committed();
    struct Empty;
    impl IntentModel for Empty {
        fn name(&self) -> &'static str {
            "empty"
        }
        fn predict(&mut self, _h: &History, _k: usize, out: &mut Distribution) {
            out.len = 0;
        }
    }
    let out = evaluate(&mut Empty, 5, &tp, &fp, &Policy::sweep(), None);
    for o in &out {
        assert_eq!((o.tp_score_sum, o.fp_triggers), (0.0, 0), "{}", o.policy);
    }
    // A model claiming more candidates than a distribution holds is clamped, not a panic.
    struct Greedy;
    impl IntentModel for Greedy {
        fn name(&self) -> &'static str {
            "greedy"
        }
        fn predict(&mut self, _h: &History, _k: usize, out: &mut Distribution) {
            out.len = usize::MAX;
        }
    }
    let out = evaluate(&mut Greedy, 10, &tp, &fp, &[Policy::All], None);
    assert_eq!(out[0].tp_scenarios, tp.scenarios.len());
    let out = evaluate(&mut Fixed(60.0), 3, &tp, &fp, &[Policy::Any], None);
    // At 60 m/s the path reaches everything ahead early: triggers more than a second before
    // the expert are worth nothing.
    assert!(out[0].tp_score_pct() < 50.0, "{}", out[0].tp_score_pct());
    assert_eq!(tp_score(Some(5.0), 8.0, 10.0), 0.0);
}

#[test]
fn thin_wall_across_a_fast_path() {
    // 0.2 m wall 11 m ahead; at 35 m/s the waypoints (7 m apart) straddle it.
    let mut traj = [[0.0; 2]; STEPS];
    for (j, p) in traj.iter_mut().enumerate() {
        p[0] = 7.0 * (j + 1) as f32;
    }
    let wall = OrientedBox {
        x: 11.0,
        y: 0.0,
        heading: std::f32::consts::FRAC_PI_2,
        length: 10.0,
        width: 0.2,
    };
    let f = Footprint::of(VehicleType::Truck);
    assert!(trajectory_collides(&traj, &f, &[[wall; OBS_TIMES]]));
    let beside = OrientedBox {
        x: 11.0,
        y: 7.0,
        ..wall
    };
    assert!(!trajectory_collides(&traj, &f, &[[beside; OBS_TIMES]]));
}

#[test]
fn bad_files_are_errors_naming_the_file() {
    let d = scratch("bad");
    let p = d.join("tp.npz");
    std::fs::write(&p, b"not a zip").unwrap();
    let e = io::read_set(&p).unwrap_err().to_string();
    assert!(e.contains("tp.npz"), "{e}");
    // A valid archive missing an array.
    let q = d.join("partial.npz");
    {
        let mut w = blind::npz::NpzWriter::create(&q).unwrap();
        w.put("speed", &[1, 12], [0.0f32; 12]).unwrap();
        w.finish().unwrap();
    }
    let e = format!("{:#}", io::read_set(&q).unwrap_err());
    assert!(e.contains("partial.npz") && e.contains("curvature"), "{e}");
}

#[test]
fn cli_generate_and_eval() {
    let d = scratch("cli");
    let bin = env!("CARGO_BIN_EXE_blind");
    let st = Command::new(bin)
        .args([
            "aeb", "generate", "--tp", "4", "--fp", "30", "--seed", "7", "-o",
        ])
        .arg(&d)
        .status()
        .unwrap();
    assert!(st.success());
    let json = d.join("r.json");
    let png = d.join("c.png");
    let out = Command::new(bin)
        .args(["aeb", "eval", "--methods", "ctrv", "--k", "1,5", "--sets"])
        .arg(&d)
        .arg("--json")
        .arg(&json)
        .arg("--curve")
        .arg(&png)
        .output()
        .unwrap();
    let stdout = cli::stdout_ok(&out);
    assert!(
        stdout.contains("CTRV top-k") && stdout.contains("k=5"),
        "{stdout}"
    );
    // The per-kind table: a column per kind, CTRV k=1 fires on every FP sample of every kind.
    let per_kind = stdout
        .split("Per kind")
        .nth(1)
        .expect("a per-kind table")
        .lines()
        .take(3)
        .collect::<Vec<_>>();
    assert!(
        per_kind[1].contains("ccrs") && per_kind[1].contains("indicator-turn"),
        "{stdout}"
    );
    let ctrv1: Vec<&str> = per_kind[2].split_whitespace().collect();
    assert_eq!(ctrv1[..4], ["CTRV", "top-k", "k=1", "100.0"], "{stdout}");
    assert!(ctrv1[7..].iter().all(|c| *c == "100.0"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["runs"].as_array().unwrap().len(), 2);
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    // Missing sets: an error naming the file, not a panic.
    let out = Command::new(bin)
        .args(["aeb", "eval", "--sets"])
        .arg(d.join("nowhere"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("tp.npz") && !err.contains("panicked"), "{err}");
    // A base scale outside (0, 4]: an error naming the flag.
    for bad in ["0", "-1", "5", "NaN"] {
        let out = Command::new(bin)
            .args([
                "aeb",
                "eval",
                "--methods",
                "flow",
                "--flow-base-scale",
                bad,
                "--sets",
            ])
            .arg(&d)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--flow-base-scale") && !err.contains("panicked"),
            "{bad}: {err}"
        );
    }
    // A valid one is named above the table and in the JSON.
    let out = Command::new(bin)
        .args(["aeb", "eval", "--methods", "flow", "--k", "10"])
        .args(["--flow-base-scale", "1.2", "--json"])
        .arg(&json)
        .arg("--sets")
        .arg(&d)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("Flow bases: N(0, 1.2²)"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["flow_base_scale"].as_f64(), Some(1.2));
    // Calibration: the grid in the JSON, the choice by its rule (lowest FP rate among the
    // scales with a TP score >= --min-tp, the earlier of a tie), marked in the table.
    let cal = d.join("cal.json");
    let out = Command::new(bin)
        .args(["aeb", "calibrate", "--scales", "1,1.5", "--min-tp", "0"])
        .arg("--json")
        .arg(&cal)
        .arg("--sets")
        .arg(&d)
        .output()
        .unwrap();
    let stdout = cli::stdout_ok(&out);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    let grid = v["grid"].as_array().unwrap();
    assert_eq!(grid.len(), 2);
    assert_eq!(grid[1]["flow_base_scale"].as_f64(), Some(1.5));
    let fp = |i: usize| grid[i]["fp_rate_pct"].as_f64().unwrap();
    let want = if fp(1) < fp(0) { 1.5 } else { 1.0 };
    assert_eq!(v["chosen_flow_base_scale"].as_f64(), Some(want), "{v}");
    assert_eq!(stdout.matches("<- chosen").count(), 1, "{stdout}");
    // A TP floor of 100 %: chosen only if scale 1 scores it, otherwise an error.
    let out = Command::new(bin)
        .args(["aeb", "calibrate", "--scales", "1", "--min-tp", "100"])
        .arg("--sets")
        .arg(&d)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let full = grid[0]["tp_score_pct"].as_f64().unwrap() >= 100.0;
    assert_eq!(out.status.success(), full, "{err}");
    assert!(full || err.contains("no scale"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for (flag, bad) in [("--scales", "0"), ("--scales", "5"), ("--min-tp", "101")] {
        let out = Command::new(bin)
            .args(["aeb", "calibrate", flag, bad, "--sets"])
            .arg(&d)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{flag} {bad}");
        assert!(err.contains(flag) && !err.contains("panicked"), "{err}");
    }
}
