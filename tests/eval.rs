//! The open-loop evaluation: metrics on tiny sets with known answers, the JSON rows, and
//! `blind eval` end to end on a small `.npz` written here.
//!
//! The learned heads' numbers are not asserted here (they move with every retraining), only
//! their presence, shape and determinism.

#[path = "support/cli.rs"]
mod cli;

use std::path::{Path, PathBuf};
use std::process::Command;

use blind::data::{Behaviour, Dataset};
use blind::eval::{self, EvalOptions, EvalSet, Method, Row};
use blind::kinematics::integrate;
use blind::types::{History, Indicator, STEPS, Trajectory, VehicleType};

fn straight(speed: f32, lateral: f32) -> Trajectory {
    let mut t = [[0.0; 2]; STEPS];
    integrate(&[speed; STEPS], &[0.0; STEPS], &mut t);
    for p in t.iter_mut() {
        p[1] += lateral;
    }
    t
}

fn cruising(speed: f32) -> History {
    History {
        speed: [speed; 12],
        curvature: [0.0; 12],
        indicator: [Indicator::Off; 12],
        vehicle_type: VehicleType::Car,
    }
}

/// Window 0: truth is the CTRV path. Window 1: truth 3 m to the left of it. Window 2:
/// standing (only in `all`), truth 1 m ahead.
fn tiny_set() -> EvalSet {
    let mut stand = straight(0.0, 0.0);
    stand[9] = [1.0, 0.0];
    EvalSet {
        name: "tiny".into(),
        histories: vec![cruising(10.0), cruising(10.0), cruising(0.0)],
        futures: vec![straight(10.0, 0.0), straight(10.0, 3.0), stand],
    }
}

fn row<'a>(rows: &'a [Row], subset: &str, method: &str, k: usize) -> &'a Row {
    rows.iter()
        .find(|r| r.subset == subset && r.method == method && r.k == k)
        .unwrap_or_else(|| panic!("no row {subset} {method} {k}"))
}

fn close(a: Option<f64>, b: f64) -> bool {
    a.is_some_and(|a| (a - b).abs() < 1e-5)
}

#[test]
fn ctrv_on_known_windows() {
    let opts = EvalOptions {
        methods: vec![Method::Ctrv, Method::KCtrv],
        ..EvalOptions::default()
    };
    let rows = eval::evaluate(&tiny_set(), &opts, || {}).unwrap();
    assert_eq!(rows.len(), 2 * 2 * 3);
    // all: ADE (0 + 3 + 0.1) / 3, FDE (0 + 3 + 1) / 3, one miss in three.
    let r = row(&rows, "all", "ctrv", 1);
    assert_eq!(r.windows, 3);
    assert!(close(r.ade_m, 3.1 / 3.0), "{r:?}");
    assert!(close(r.fde_m, 4.0 / 3.0), "{r:?}");
    assert!(close(r.miss_rate, 1.0 / 3.0), "{r:?}");
    // moving: the standing window is out.
    let r = row(&rows, "moving", "ctrv", 10);
    assert_eq!(r.windows, 2);
    assert!(close(r.ade_m, 1.5) && close(r.fde_m, 1.5) && close(r.miss_rate, 0.5));
    // k-CTRV at k = 1 is CTRV; with more candidates the left offsets get closer to window 1.
    assert_eq!(
        row(&rows, "all", "k-ctrv", 1).ade_m,
        row(&rows, "all", "ctrv", 1).ade_m
    );
    let k5 = row(&rows, "moving", "k-ctrv", 5);
    assert!(k5.ade_m.unwrap() < 1.5 && k5.windows == 2);
}

#[test]
fn stride_limit_and_indicator_off() {
    let set = tiny_set();
    let opts = EvalOptions {
        methods: vec![Method::Ctrv],
        ks: vec![1],
        stride: 2,
        limit: Some(1),
        ..EvalOptions::default()
    };
    let mut calls = 0;
    let rows = eval::evaluate(&set, &opts, || calls += 1).unwrap();
    assert_eq!(calls, 1);
    assert_eq!(row(&rows, "all", "ctrv", 1).windows, 1);
    assert!(close(row(&rows, "all", "ctrv", 1).ade_m, 0.0));

    let mut h = cruising(5.0);
    h.indicator = [Indicator::Left; 12];
    let off = EvalOptions {
        indicator_off: true,
        ..EvalOptions::default()
    };
    assert_eq!(off.prepare(&h).indicator, [Indicator::Off; 12]);
    assert_eq!(EvalOptions::default().prepare(&h), h);
}

#[test]
fn rows_do_not_depend_on_the_thread_count() {
    let speeds = [0.0, 3.0, 7.5, 10.0, 13.0, 21.0, 30.0];
    let set = EvalSet {
        name: "speeds".into(),
        histories: speeds.iter().map(|&v| cruising(v)).collect(),
        futures: speeds
            .iter()
            .enumerate()
            .map(|(i, &v)| straight(v, i as f32 * 0.7 - 2.0))
            .collect(),
    };
    let opts = EvalOptions {
        methods: vec![Method::Ctrv, Method::KCtrv, Method::Ar, Method::Flow],
        seed: 9,
        ..EvalOptions::default()
    };
    let want = eval::evaluate(&set, &opts, || {}).unwrap();
    for threads in [2, 3, 7] {
        let ticks = std::sync::atomic::AtomicUsize::new(0);
        let got = eval::evaluate_on(&set, &opts, threads, || {
            ticks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .unwrap();
        assert_eq!(got, want, "{threads} threads");
        assert_eq!(ticks.into_inner(), speeds.len(), "one call per window");
    }
}

#[test]
fn learned_heads_give_finite_deterministic_rows() {
    let set = tiny_set();
    let opts = EvalOptions {
        methods: vec![Method::Ar, Method::Flow],
        seed: 5,
        ..EvalOptions::default()
    };
    let a = eval::evaluate(&set, &opts, || {}).unwrap();
    let b = eval::evaluate(&set, &opts, || {}).unwrap();
    assert_eq!(a, b);
    for r in &a {
        assert!(
            r.ade_m.unwrap().is_finite() && r.fde_m.unwrap().is_finite(),
            "{r:?}"
        );
        assert!((0.0..=1.0).contains(&r.miss_rate.unwrap()));
    }
    // More candidates never make the best one worse.
    for m in ["ar", "flow"] {
        let ade = |k| row(&a, "all", m, k).ade_m.unwrap();
        assert!(ade(10) <= ade(5) && ade(5) <= ade(1), "{m}");
    }
}

#[test]
fn json_rows_have_the_documented_schema() {
    let opts = EvalOptions {
        methods: vec![Method::Ctrv],
        ..EvalOptions::default()
    };
    let mut rows = eval::evaluate(&tiny_set(), &opts, || {}).unwrap();
    let empty = EvalSet {
        name: "empty".into(),
        ..EvalSet::default()
    };
    rows.extend(eval::evaluate(&empty, &opts, || {}).unwrap());
    let mut buf = Vec::new();
    eval::write_json(&rows, &mut buf).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
    let list = v.as_array().unwrap();
    assert_eq!(list.len(), rows.len());
    for item in list {
        let o = item.as_object().unwrap();
        let mut keys: Vec<&str> = o.keys().map(String::as_str).collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "ade_m",
                "dataset",
                "fde_m",
                "k",
                "method",
                "miss_rate",
                "subset",
                "windows"
            ]
        );
        assert!(["all", "moving"].contains(&o["subset"].as_str().unwrap()));
        assert!(o["k"].is_u64() && o["windows"].is_u64());
        if o["windows"].as_u64() == Some(0) {
            assert!(o["ade_m"].is_null() && o["miss_rate"].is_null());
        } else {
            assert!(o["ade_m"].is_f64() && o["miss_rate"].as_f64().unwrap() <= 1.0);
        }
    }
    let back: Vec<Row> = serde_json::from_slice(&buf).unwrap();
    assert_eq!(back, rows);
    let table = eval::format_table(&rows);
    assert!(
        table.contains("subset: all") && table.contains("k=10"),
        "{table}"
    );
    assert!(table.contains("0.00/0.00/0.0") || table.contains("1.03/1.33/33.3"));
}

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("eval-tests");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn write_tiny_npz(path: &Path) {
    let mut d = Dataset::new("tiny-npz");
    let set = tiny_set();
    for (h, f) in set.histories.iter().zip(&set.futures) {
        d.push(h, f, 0, Behaviour::Unlabelled);
    }
    let mut turning = cruising(8.0);
    turning.curvature = [0.03; 12];
    turning.indicator = [Indicator::Left; 12];
    let mut f = [[0.0; 2]; STEPS];
    integrate(&[8.0; STEPS], &[0.04; STEPS], &mut f);
    d.push(&turning, &f, 1, Behaviour::Unlabelled);
    d.write_npz(path).unwrap();
}

#[test]
fn cli_writes_table_json_and_figures() {
    let npz = tmp("tiny.npz");
    write_tiny_npz(&npz);
    let json = tmp("rows.json");
    let plots = tmp("plots");
    let _ = std::fs::remove_dir_all(&plots);
    let out = Command::new(env!("CARGO_BIN_EXE_blind"))
        .args(["eval", "--data"])
        .arg(&npz)
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&plots)
        .args(["--plot-count", "2", "--seed", "3"])
        .output()
        .unwrap();
    let stdout = cli::stdout_ok(&out);
    for m in ["ctrv", "k-ctrv", "ar", "flow"] {
        assert!(stdout.contains(&format!("{m:<8} tiny-npz")), "{stdout}");
    }
    let rows: Vec<Row> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(rows.len(), 2 * 4 * 3);
    assert!(rows.iter().all(|r| r.dataset == "tiny-npz"));
    assert_eq!(
        rows.iter()
            .find(|r| r.subset == "moving" && r.method == "ctrv" && r.k == 1)
            .unwrap()
            .windows,
        3
    );
    let pngs: Vec<_> = std::fs::read_dir(&plots).unwrap().collect();
    assert_eq!(pngs.len(), 2);
    for p in pngs {
        let bytes = std::fs::read(p.unwrap().path()).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }
}

#[test]
fn cli_draws_without_a_font_and_forces_the_indicator_off() {
    let npz = tmp("tiny-nofont.npz");
    write_tiny_npz(&npz);
    let plots = tmp("plots-nofont");
    let _ = std::fs::remove_dir_all(&plots);
    let out = Command::new(env!("CARGO_BIN_EXE_blind"))
        .env("BLIND_PLOT_FONT", "")
        .args([
            "eval",
            "--methods",
            "ctrv,ar",
            "--k",
            "1,5",
            "--indicator-off",
        ])
        .arg("--data")
        .arg(&npz)
        .arg("--plot")
        .arg(&plots)
        .args(["--plot-count", "1"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("indicator forced off") && !stdout.contains("flow"));
    assert!(stderr.contains("no font found"), "{stderr}");
    assert_eq!(std::fs::read_dir(&plots).unwrap().count(), 1);
}

#[test]
fn cli_errors_name_the_file_or_option() {
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_blind"))
            .arg("eval")
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(run(&["--data", "no/such/file.npz"]).contains("no/such/file.npz"));
    assert!(run(&["--data", "tracks.parquet"]).contains("tracks.parquet"));
    let npz = tmp("tiny-errors.npz");
    write_tiny_npz(&npz);
    let p = npz.to_str().unwrap();
    assert!(run(&["--data", p, "--methods", "lstm"]).contains("unknown method `lstm`"));
    assert!(run(&["--data", p, "--k", "0"]).contains("k = 0"));
    assert!(run(&["--data", p, "--stride", "0"]).contains("stride"));
    assert!(run(&["--data", p, "--flow-base-scale", "0"]).contains("flow base scale 0"));
}

#[test]
fn invalid_options_are_errors_not_defaults() {
    // A flow base scale outside (0, 4] is not quietly replaced by 1.
    let opts = EvalOptions {
        methods: vec![Method::Ctrv, Method::Flow],
        flow_base_scale: 0.0,
        ..EvalOptions::default()
    };
    let e = eval::evaluate(&tiny_set(), &opts, || {}).unwrap_err();
    assert!(e.contains("base scale"), "{e}");
    let e = eval::evaluate_on(&tiny_set(), &opts, 2, || {}).unwrap_err();
    assert!(e.contains("base scale"), "{e}");
    let opts = EvalOptions {
        ks: vec![0],
        ..EvalOptions::default()
    };
    assert!(eval::evaluate(&tiny_set(), &opts, || {}).is_err());
}
