//! Datasets: NGSIM CSV reading and windowing, the synthetic generator, the `.npz` format.

use std::f64::consts::PI;
use std::path::PathBuf;

use blind::data::ngsim::{self, NgsimOptions, Split, Track};
use blind::data::synth::{self, Limits, SynthOptions};
use blind::data::{Behaviour, DataError, Dataset};
use blind::kinematics;
use blind::types::{HISTORY_LEN, History, Indicator, STEPS, VehicleType};
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

const HEADER: &str = "track_id,location,source_file,step,t_s,x_m,y_m,heading_rad,speed_mps,accel_mps2,length_m,width_m";

/// CSV rows of a track: `pos(k)` gives (x, y, speed) of state k.
fn track_csv(id: &str, file: &str, n: usize, pos: impl Fn(usize) -> (f64, f64, f64)) -> String {
    let mut s = String::new();
    for k in 0..n {
        let (x, y, v) = pos(k);
        let (x1, y1, _) = pos(k + 1);
        let h = (y1 - y).atan2(x1 - x);
        s += &format!(
            "{id},US101,{file},{k},{:.1},{x:.4},{y:.4},{h:.4},{v:.4},,4.5,1.8\n",
            k as f64 * 0.1
        );
    }
    s
}

fn tiny_csv() -> String {
    let straight = |k: usize| (k as f64, 0.0, 10.0);
    format!(
        "{HEADER}\n{}{}{}",
        track_csv("a", "Release_2018a/USA_US101-2_1_T-1.xml", 33, straight),
        track_csv("b", "Release_2018a/USA_US101-2_1_T-1.xml", 40, straight),
        track_csv("c", "Release_2018a/USA_US101-10_1_T-1.xml", 31, straight),
    )
}

fn message(e: DataError) -> String {
    e.to_string()
}

#[test]
fn csv_bad_number_names_file_line_and_field() {
    let mut text = tiny_csv();
    // Line 4 is the third data row.
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[3] = lines[3].replace(",10.0000,", ",fast,");
    text = lines.join("\n");
    let e = message(ngsim::read_tracks_from_str(&text, "tiny.csv").unwrap_err());
    assert!(e.contains("tiny.csv"), "{e}");
    assert!(e.contains("line 4"), "{e}");
    assert!(e.contains("speed_mps"), "{e}");
    assert!(e.contains("fast"), "{e}");
}

#[test]
fn csv_missing_column_and_bad_rows() {
    let text = tiny_csv().replacen("speed_mps", "speed", 1);
    let e = message(ngsim::read_tracks_from_str(&text, "t.csv").unwrap_err());
    assert!(
        e.contains("t.csv") && e.contains("line 1") && e.contains("speed_mps"),
        "{e}"
    );

    let text = tiny_csv().replacen(
        "a,US101,Release_2018a/USA_US101-2_1_T-1.xml,5,",
        "a,US101,Release_2018a/USA_US101-2_1_T-1.xml,7,",
        1,
    );
    let e = message(ngsim::read_tracks_from_str(&text, "t.csv").unwrap_err());
    assert!(
        e.contains("line 7") && e.contains("`step`") && e.contains("consecutive"),
        "{e}"
    );

    let text = format!(
        "{}\n{}",
        tiny_csv(),
        track_csv("a", "f.xml", 2, |k| (k as f64, 0.0, 1.0))
    );
    let e = message(ngsim::read_tracks_from_str(&text, "t.csv").unwrap_err());
    assert!(e.contains("track_id") && e.contains("appears again"), "{e}");

    let text = tiny_csv().replacen(",0.0,0.0000,0.0000,", ",0.0,NaN,0.0000,", 1);
    let e = message(ngsim::read_tracks_from_str(&text, "t.csv").unwrap_err());
    assert!(
        e.contains("line 2") && e.contains("x_m") && e.contains("not finite"),
        "{e}"
    );

    let text = tiny_csv().replacen(",10.0000,", ",-1.0000,", 1);
    let e = message(ngsim::read_tracks_from_str(&text, "t.csv").unwrap_err());
    assert!(e.contains("line 2") && e.contains("negative"), "{e}");

    let e = message(ngsim::read_tracks("/nonexistent/tracks.csv").unwrap_err());
    assert!(e.contains("/nonexistent/tracks.csv"), "{e}");
}

#[test]
fn window_counts_on_a_tiny_csv() {
    let tracks = ngsim::read_tracks_from_str(&tiny_csv(), "tiny.csv").unwrap();
    assert_eq!(
        tracks.iter().map(Track::len).collect::<Vec<_>>(),
        [33, 40, 31]
    );
    let at = |stride| {
        let opts = NgsimOptions {
            stride,
            ..NgsimOptions::default()
        };
        ngsim::windows(&tracks, &opts, || {}).unwrap().len()
    };
    assert_eq!(at(1), 2 + 9);
    assert_eq!(at(3), 1 + 3);
    assert_eq!(at(100), 2);
    assert!(
        ngsim::windows(
            &tracks,
            &NgsimOptions {
                stride: 0,
                ..NgsimOptions::default()
            },
            || {}
        )
        .is_err()
    );

    let ds = ngsim::windows(&tracks, &NgsimOptions::default(), || {}).unwrap();
    assert_eq!(ds.name, "ngsim");
    // Window 0 of track a: history states 0..12, future states 13, 15, …, 31.
    assert_eq!(ds.speed[0], [10.0; HISTORY_LEN]);
    assert_eq!(ds.indicator[0], [Indicator::Off; HISTORY_LEN]);
    assert_eq!(ds.vehicle_type[0], VehicleType::Car);
    assert_eq!(ds.behaviour[0], -1);
    for j in 0..STEPS {
        assert!((ds.future[0][j][0] - 2.0 * (j + 1) as f32).abs() < 1e-4);
        assert!(ds.future[0][j][1].abs() < 1e-4);
    }
    // Both tracks come from one file: one group.
    assert!(ds.group.iter().all(|&g| g == ds.group[0]));
    let us = NgsimOptions {
        location: Some("us101".into()),
        ..NgsimOptions::default()
    };
    assert_eq!(
        ngsim::windows(&tracks, &us, || {}).unwrap().name,
        "ngsim-us101"
    );
    let lank = NgsimOptions {
        location: Some("lankershim".into()),
        ..NgsimOptions::default()
    };
    assert!(ngsim::windows(&tracks, &lank, || {}).unwrap().is_empty());
}

#[test]
fn future_is_in_the_ego_frame() {
    // North at 10 m/s, then a left turn (radius 40 m) starting at the "now" state 11.
    let north = |k: usize| (5.0, 3.0 + k as f64, 10.0);
    let text = format!("{HEADER}\n{}", track_csv("n", "f.xml", 32, north));
    let tracks = ngsim::read_tracks_from_str(&text, "n.csv").unwrap();
    let ds = ngsim::windows(&tracks, &NgsimOptions::default(), || {}).unwrap();
    for j in 0..STEPS {
        let [x, y] = ds.future(0)[j];
        assert!((x - 2.0 * (j + 1) as f32).abs() < 1e-4, "x forward: {x}");
        assert!(y.abs() < 1e-4, "{y}");
        assert!((ds.future_speed[0][j] - 10.0).abs() < 1e-3);
        assert!(ds.future_curvature[0][j].abs() < 1e-4);
    }

    let r = 40.0;
    let turn = |k: usize| {
        if k <= 11 {
            (0.0, k as f64, 10.0)
        } else {
            // Circle centred at (−r, 11) starting north: left turn.
            let a = (k - 11) as f64 / r;
            (-r + r * a.cos(), 11.0 + r * a.sin(), 10.0)
        }
    };
    let text = format!("{HEADER}\n{}", track_csv("t", "f.xml", 32, turn));
    let tracks = ngsim::read_tracks_from_str(&text, "t.csv").unwrap();
    let ds = ngsim::windows(&tracks, &NgsimOptions::default(), || {}).unwrap();
    let f = ds.future(0);
    assert!(
        f[STEPS - 1][1] > 4.0,
        "a left turn goes to +y: {:?}",
        f[STEPS - 1]
    );
    for j in 0..STEPS {
        assert!(
            (ds.future_curvature[0][j] - 1.0 / 40.0).abs() < 2e-3,
            "{:?}",
            ds.future_curvature[0]
        );
    }
    // Integrating the targets gives the future back.
    let mut back = [[0.0; 2]; STEPS];
    kinematics::integrate(&ds.future_speed[0], &ds.future_curvature[0], &mut back);
    for j in 0..STEPS {
        assert!((back[j][0] - f[j][0]).abs() < 1e-3 && (back[j][1] - f[j][1]).abs() < 1e-3);
    }
}

/// Positions along a path of curvature `kappa` at speed `v`, with Gaussian position noise.
fn noisy_arc(
    n: usize,
    v: f64,
    kappa: f64,
    sigma: f64,
    seed: u64,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut pose = kinematics::Pose {
        x: 10.0,
        y: -5.0,
        heading: 0.7,
    };
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for _ in 0..n {
        x.push(pose.x + sigma * rng.sample::<f64, _>(StandardNormal));
        y.push(pose.y + sigma * rng.sample::<f64, _>(StandardNormal));
        pose = pose.advance(v * 0.1, kappa);
    }
    (x, y, vec![v; n])
}

fn median_abs_error(est: &[f64], truth: f64) -> f64 {
    let mut e: Vec<f64> = est[5..].iter().map(|k| (k - truth).abs()).collect();
    e.sort_by(f64::total_cmp);
    e[e.len() / 2]
}

#[test]
fn curvature_estimator_on_noisy_circles_and_straights() {
    for (seed, &(v, kappa)) in [
        (10.0, 0.02),
        (10.0, -0.02),
        (5.0, 0.1),
        (20.0, 0.0),
        (15.0, 0.005),
        (3.0, -0.15),
    ]
    .iter()
    .enumerate()
    {
        // Noise-free: exact on the circle but for chord lengths standing in for arc lengths.
        let (x, y, s) = noisy_arc(60, v, kappa, 0.0, seed as u64);
        let est = ngsim::curvature_estimates(&x, &y, &s);
        assert!(
            median_abs_error(&est, kappa) < 1e-3 * kappa.abs() + 1e-9,
            "v {v} κ {kappa}: {:?}",
            &est[..8]
        );
        // 2 cm of position noise: within a few thousandths.
        let (x, y, s) = noisy_arc(300, v, kappa, 0.02, seed as u64);
        let est = ngsim::curvature_estimates(&x, &y, &s);
        let err = median_abs_error(&est, kappa);
        // Chord directions (0.2 s) 0.3 s apart: std ≈ 2σ / (chord · path); allow 1.5× its
        // median.
        let bound = 2.0 * 0.02 / (0.2 * v * 0.3 * v);
        assert!(err < bound, "v {v} κ {kappa}: median error {err} ≥ {bound}");
        assert!(est.iter().all(|k| k.abs() <= ngsim::CURVATURE_CLIP));
        // The estimate beats the single-step heading change, which is the naive estimator.
        let naive: Vec<f64> = (0..x.len())
            .map(|k| {
                if k < 2 {
                    return 0.0;
                }
                let a = (y[k] - y[k - 1]).atan2(x[k] - x[k - 1]);
                let b = (y[k - 1] - y[k - 2]).atan2(x[k - 1] - x[k - 2]);
                let d = (a - b + PI).rem_euclid(2.0 * PI) - PI;
                d / (v * 0.1)
            })
            .collect();
        assert!(err < median_abs_error(&naive, kappa), "v {v} κ {kappa}");
    }
    // Tight circles are clipped, slow driving gives 0.
    let (x, y, s) = noisy_arc(30, 4.0, 0.4, 0.0, 1);
    assert!(
        ngsim::curvature_estimates(&x, &y, &s)[5..]
            .iter()
            .all(|&k| k == 0.25)
    );
    let (x, y, s) = noisy_arc(30, 1.5, 0.1, 0.01, 1);
    assert!(
        ngsim::curvature_estimates(&x, &y, &s)
            .iter()
            .all(|&k| k == 0.0)
    );
}

#[test]
fn standing_vehicle_keeps_its_heading_and_zero_curvature() {
    // Stands for 15 states with a little jitter, then drives off along its heading 2.0 rad.
    let h0: f64 = 2.0;
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let mut x = Vec::new();
    let mut y = Vec::new();
    let mut v = Vec::new();
    let mut hc = Vec::new();
    for k in 0..40usize {
        let d = if k < 15 {
            0.0
        } else {
            0.05 * ((k - 15) as f64).powi(2)
        };
        x.push(d * h0.cos() + 0.005 * rng.random_range(-1.0..1.0));
        y.push(d * h0.sin() + 0.005 * rng.random_range(-1.0..1.0));
        v.push(if k < 15 { 0.0 } else { (k - 15) as f64 });
        hc.push(h0);
    }
    let kappa = ngsim::curvature_estimates(&x, &y, &v);
    assert!(kappa[..17].iter().all(|&k| k == 0.0), "{kappa:?}");
    let heading = ngsim::heading_estimates(&x, &y, &hc);
    for (k, h) in heading.iter().enumerate() {
        assert!((h - h0).abs() < 0.05, "state {k}: heading {h}");
    }
    // Moving, then stopping: the last moving heading is held, not the CSV's.
    let x: Vec<f64> = (0..20).map(|k| (k.min(10)) as f64).collect();
    let y = vec![0.0; 20];
    let heading = ngsim::heading_estimates(&x, &y, &[1.0; 20]);
    assert!(heading[12..].iter().all(|&h| h == 0.0), "{heading:?}");
    assert_eq!(heading[0], 1.0, "before any motion the CSV heading is used");
}

#[test]
fn natural_order_and_split_blocks() {
    use std::cmp::Ordering::*;
    assert_eq!(ngsim::natural_cmp("USA_US101-9_1", "USA_US101-10_1"), Less);
    assert_eq!(ngsim::natural_cmp("Lanker-2_15", "Lanker-2_5"), Greater);
    assert_eq!(ngsim::natural_cmp("a", "a"), Equal);
    assert_eq!(ngsim::natural_cmp("a01", "a1"), Greater);

    let mut tracks = Vec::new();
    for (loc, n) in [("A", 10), ("B", 3), ("C", 1)] {
        for i in 0..n {
            tracks.push(Track {
                id: format!("{loc}{i}"),
                location: loc.into(),
                source_file: format!("file-{i}.xml"),
                ..Track::default()
            });
        }
    }
    let files = ngsim::scenario_files(&tracks, 0.2);
    let val = |loc: &str| -> Vec<String> {
        files
            .iter()
            .filter(|f| f.location == loc && f.validation)
            .map(|f| f.source_file.clone())
            .collect()
    };
    assert_eq!(val("A"), ["file-8.xml", "file-9.xml"]);
    assert_eq!(val("B"), ["file-2.xml"]);
    assert_eq!(val("C"), ["file-0.xml"]);
    let groups: Vec<i64> = files.iter().map(|f| f.group).collect();
    assert_eq!(groups, (0..14).collect::<Vec<i64>>());
}

fn real_csv() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(ngsim::DEFAULT_CSV)
}

/// The README's counts: windows of 12 + 20 states at stride 1, and those whose last history
/// state ("now", state 11 of the window) has `speed_mps` ≥ 2.
#[test]
fn real_ngsim_window_counts_and_split() {
    let path = real_csv();
    let tracks = ngsim::read_tracks(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(tracks.len(), 1378);
    assert_eq!(tracks.iter().map(Track::len).sum::<usize>(), 99_814);
    let all = ngsim::windows(&tracks, &NgsimOptions::default(), || {}).unwrap();
    assert_eq!(all.len(), 57_096);
    assert_eq!(all.moving_count(), 31_355);
    for (loc, windows, moving) in [("us101", 21_251, 20_090), ("lankershim", 35_845, 11_265)] {
        let opts = NgsimOptions {
            location: Some(loc.into()),
            ..NgsimOptions::default()
        };
        let ds = ngsim::windows(&tracks, &opts, || {}).unwrap();
        assert_eq!((ds.len(), ds.moving_count()), (windows, moving), "{loc}");
        assert_eq!(ds.name, format!("ngsim-{loc}"));
    }

    // The split: no scenario file (group) on both sides, together they are everything.
    let part = |split| {
        ngsim::windows(
            &tracks,
            &NgsimOptions {
                split,
                ..NgsimOptions::default()
            },
            || {},
        )
        .unwrap()
    };
    let (train, val) = (part(Split::Train), part(Split::Val));
    assert_eq!(train.len() + val.len(), all.len());
    assert!(
        val.len() > all.len() / 10 && val.len() < all.len() / 2,
        "{}",
        val.len()
    );
    assert!(train.group.iter().all(|g| !val.group.contains(g)));
    let files = ngsim::scenario_files(&tracks, ngsim::DEFAULT_VAL_FRACTION);
    assert_eq!(files.len(), 40);
    let val_us: Vec<&str> = files
        .iter()
        .filter(|f| f.validation && f.location == "US101")
        .map(|f| f.source_file.as_str())
        .collect();
    assert_eq!(val_us.len(), 5);
    assert_eq!(val_us[0], "Release_2018a/USA_US101-22_1_T-1.xml");
    assert_eq!(
        files
            .iter()
            .filter(|f| f.validation && f.location == "Lankershim")
            .count(),
        4
    );
    // Every track's source file is in exactly one set.
    for t in &tracks {
        let n = files
            .iter()
            .filter(|f| f.source_file == t.source_file && f.location == t.location)
            .count();
        assert_eq!(n, 1);
    }

    // Moving windows: the ego-frame future points forward, and on the freeway it stays
    // within a lane change of the x axis.
    let fast: Vec<usize> = (0..all.len())
        .filter(|&i| all.speed_now(i) >= 5.0)
        .collect();
    let end = |i: usize| all.future(i)[STEPS - 1];
    let forward = fast.iter().filter(|&&i| end(i)[0] > 0.0).count();
    assert!(
        forward as f64 > 0.999 * fast.len() as f64,
        "{forward} of {}",
        fast.len()
    );
    let us = ngsim::windows(
        &tracks,
        &NgsimOptions {
            location: Some("US101".into()),
            ..NgsimOptions::default()
        },
        || {},
    )
    .unwrap();
    let mut lateral: Vec<f32> = (0..us.len())
        .filter(|&i| us.speed_now(i) >= 5.0)
        .map(|i| us.future(i)[STEPS - 1][1].abs())
        .collect();
    lateral.sort_by(f32::total_cmp);
    let p50 = lateral[lateral.len() / 2];
    let p95 = lateral[lateral.len() * 95 / 100];
    assert!(
        p50 < 0.5 && p95 < 2.5,
        "US101 |y| at 2 s: p50 {p50}, p95 {p95}"
    );
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("blind-data-test-{}-{name}", std::process::id()))
}

fn sample_dataset() -> Dataset {
    synth::generate(
        &synth::domain("synth-urban").unwrap(),
        &SynthOptions {
            samples: 50,
            seed: 7,
            noise_scale: 1.0,
        },
    )
    .unwrap()
}

#[test]
fn npz_round_trip_and_shapes() {
    let ds = sample_dataset();
    assert_eq!(ds.len(), 50);
    let path = temp_path("round.npz");
    ds.write_npz(&path).unwrap();
    let back = Dataset::read_npz(&path).unwrap();
    assert_eq!(back, ds);
    assert_eq!(
        back.history(3),
        History {
            speed: ds.speed[3],
            curvature: ds.curvature[3],
            indicator: ds.indicator[3],
            vehicle_type: ds.vehicle_type[3],
        }
    );

    // Shapes and dtypes as numpy sees them.
    let mut npz = blind::npz::NpzArchive::open(&path).unwrap();
    let mut names: Vec<String> = npz.array_names().collect();
    names.sort();
    let mut expected: Vec<&str> = blind::data::npz::ARRAYS.to_vec();
    expected.sort();
    assert_eq!(names, expected);
    for (name, shape, dtype) in [
        ("speed", vec![50, 12], "<f4"),
        ("curvature", vec![50, 12], "<f4"),
        ("indicator", vec![50, 12], "<i8"),
        ("vehicle_type", vec![50], "<i8"),
        ("future", vec![50, 10, 2], "<f4"),
        ("future_speed", vec![50, 10], "<f4"),
        ("future_curvature", vec![50, 10], "<f4"),
        ("group", vec![50], "<i8"),
        ("behaviour", vec![50], "<i8"),
        ("name", vec![11], "|u1"),
    ] {
        let a = npz.by_name(name).unwrap().unwrap();
        assert_eq!(a.shape(), &shape[..], "{name}");
        assert_eq!(a.dtype().descr(), format!("'{dtype}'"), "{name}");
    }
    let name: Vec<u8> = npz.by_name("name").unwrap().unwrap().into_vec().unwrap();
    assert_eq!(name, b"synth-urban");
    std::fs::remove_file(&path).ok();

    // An empty dataset round-trips too.
    let empty = Dataset::new("empty");
    let path = temp_path("empty.npz");
    empty.write_npz(&path).unwrap();
    assert_eq!(Dataset::read_npz(&path).unwrap(), empty);
    std::fs::remove_file(&path).ok();
}

/// Writes an `.npz` of `ds` with array `replace` swapped for `data` of `shape` (or dropped).
fn write_broken(ds: &Dataset, path: &PathBuf, replace: &str, data: Option<(&[u64], Vec<i64>)>) {
    let bytes = {
        let mut c = std::io::Cursor::new(Vec::new());
        ds.write_npz_to(&mut c).unwrap();
        c.into_inner()
    };
    let mut src = blind::npz::NpzArchive::new(std::io::Cursor::new(bytes)).unwrap();
    let mut out = blind::npz::NpzWriter::create(path).unwrap();
    let names: Vec<String> = src.array_names().collect();
    for name in names {
        if name == replace {
            if let Some((shape, values)) = &data {
                out.put(&name, shape, values.iter().copied()).unwrap();
            }
            continue;
        }
        let raw = src.raw(&name).unwrap().unwrap();
        out.put_raw(&name, &raw).unwrap();
    }
    out.finish().unwrap();
}

#[test]
fn npz_errors_name_file_and_array() {
    let ds = sample_dataset();
    let path = temp_path("broken.npz");
    let check = |replace: &str, data: Option<(&[u64], Vec<i64>)>, want: &str| {
        write_broken(&ds, &path, replace, data);
        let e = Dataset::read_npz(&path).unwrap_err().to_string();
        assert!(e.contains(&*path.to_string_lossy()), "{e}");
        assert!(e.contains(&format!("array `{replace}`")), "{e}");
        assert!(e.contains(want), "{e}");
    };
    check("group", None, "missing");
    check("behaviour", Some((&[49], vec![0; 49])), "rows");
    check("indicator", Some((&[50, 11], vec![0; 550])), "shape");
    check(
        "indicator",
        Some((&[50, 12], vec![3; 600])),
        "not 0, 1 or 2",
    );
    check("vehicle_type", Some((&[50], vec![4; 50])), "not 0..=3");
    check(
        "behaviour",
        Some((&[50], vec![9; 50])),
        "not a behaviour code",
    );
    check("speed", Some((&[50, 12], vec![0; 600])), "dtype");
    std::fs::remove_file(&path).ok();

    std::fs::write(&path, b"not a zip").unwrap();
    let e = Dataset::read_npz(&path).unwrap_err().to_string();
    assert!(
        e.contains(&*path.to_string_lossy()) && e.contains("zip"),
        "{e}"
    );
    std::fs::remove_file(&path).ok();
}

fn npz_bytes(ds: &Dataset) -> Vec<u8> {
    let mut c = std::io::Cursor::new(Vec::new());
    ds.write_npz_to(&mut c).unwrap();
    c.into_inner()
}

#[test]
fn generator_is_deterministic() {
    for d in synth::domains() {
        let opts = SynthOptions {
            samples: 60,
            seed: 11,
            noise_scale: 1.0,
        };
        let a = synth::generate(&d, &opts).unwrap();
        let b = synth::generate(&d, &opts).unwrap();
        assert_eq!(npz_bytes(&a), npz_bytes(&b), "{}", d.name);
        let c = synth::generate(
            &d,
            &SynthOptions {
                seed: 12,
                ..opts.clone()
            },
        )
        .unwrap();
        assert_ne!(a.speed, c.speed, "{}", d.name);
        // Asking for more keeps the first windows.
        let more = synth::generate(
            &d,
            &SynthOptions {
                samples: 90,
                ..opts.clone()
            },
        )
        .unwrap();
        assert_eq!(more.filter(|i| i < 60), a, "{}", d.name);
    }
    // The files' bytes too.
    let (p1, p2) = (temp_path("det1.npz"), temp_path("det2.npz"));
    sample_dataset().write_npz(&p1).unwrap();
    sample_dataset().write_npz(&p2).unwrap();
    assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
    std::fs::remove_file(&p1).ok();
    std::fs::remove_file(&p2).ok();
}

#[test]
fn per_type_limits_hold_in_every_domain() {
    let mut seen = [false; 4];
    for d in synth::domains() {
        for i in 0..150u64 {
            let mut rng = synth::episode_rng(5, &d.name, i);
            let ep = synth::simulate_episode(&d, &mut rng).unwrap();
            seen[ep.vehicle_type as usize] = true;
            let lim = Limits::of(ep.vehicle_type);
            let mut prev: Option<&synth::Sample> = None;
            for s in &ep.samples {
                let what = format!(
                    "{} episode {i} {:?} {:?}",
                    d.name, ep.vehicle_type, ep.behaviour
                );
                assert!(
                    s.v >= 0.0 && s.v <= lim.speed_max + 1e-9,
                    "{what}: v {}",
                    s.v
                );
                assert!(
                    s.a >= -lim.decel_max - 1e-9 && s.a <= lim.accel_max + 1e-9,
                    "{what}: a {}",
                    s.a
                );
                assert!(
                    s.kappa.abs() <= lim.curvature_max + 1e-9,
                    "{what}: κ {}",
                    s.kappa
                );
                assert!(
                    s.v * s.v * s.kappa.abs() <= lim.lat_accel_max + 1e-6,
                    "{what}: a_lat"
                );
                if let Some(p) = prev {
                    // 10 Hz samples: |Δa| ≤ jerk·0.1, |Δκ| ≤ rate·0.1 (+ clipping by a_lat).
                    // (Reaching a standstill or the top speed ends the acceleration at once.)
                    let free = s.v > 0.0 && s.v < lim.speed_max;
                    assert!(
                        !free || (s.a - p.a).abs() <= lim.jerk_max * 0.1 + 1e-9,
                        "{what}: jerk"
                    );
                    let dk = (s.kappa - p.kappa).abs();
                    let clipped = s.kappa.abs() >= lim.curvature_limit(s.v) - 1e-9;
                    assert!(
                        dk <= lim.curvature_rate_max * 0.1 + 1e-9 || clipped,
                        "{what}: κ rate {dk}"
                    );
                    let step = (s.pose.x - p.pose.x).hypot(s.pose.y - p.pose.y);
                    assert!(step <= lim.speed_max * 0.1 + 1e-9);
                }
                prev = Some(s);
            }
        }
    }
    assert_eq!(seen, [true; 4], "every vehicle type appears");
    // Trucks and buses are slower and turn wider than cars.
    let (car, truck) = (Limits::of(VehicleType::Car), Limits::of(VehicleType::Truck));
    assert!(truck.curvature_max < car.curvature_max && truck.accel_max < car.accel_max);
}

#[test]
fn synthetic_windows_are_consistent_and_multimodal() {
    let d = synth::domain("synth-urban").unwrap();
    let exact = synth::generate(
        &d,
        &SynthOptions {
            samples: 3000,
            seed: 2,
            noise_scale: 0.0,
        },
    )
    .unwrap();
    let mut lc_unseen = 0;
    let mut turn_pending = 0;
    let mut signalled_lc = 0;
    for i in 0..exact.len() {
        // Targets integrate back to the future (the schema's promise).
        let mut back = [[0.0; 2]; STEPS];
        kinematics::integrate(
            &exact.future_speed[i],
            &exact.future_curvature[i],
            &mut back,
        );
        for (b, f) in back.iter().zip(&exact.future[i]) {
            assert!(
                (b[0] - f[0]).abs() < 0.02 && (b[1] - f[1]).abs() < 0.02,
                "window {i}"
            );
        }
        // Noise-free history speed is the future's starting speed.
        let v_now = exact.speed_now(i);
        assert!((exact.future_speed[i][0] - v_now).abs() < 1.5, "window {i}");
        let h = exact.history(i);
        let b = exact.behaviour(i);
        let off = h.indicator.iter().all(|&x| x == Indicator::Off);
        let lateral = exact.future[i][STEPS - 1][1].abs();
        if matches!(b, Behaviour::LaneChangeLeft | Behaviour::LaneChangeRight) {
            if off && lateral > 0.3 {
                lc_unseen += 1;
            }
            if !off {
                signalled_lc += 1;
            }
        }
        if matches!(b, Behaviour::TurnLeft | Behaviour::TurnRight)
            && h.indicator[HISTORY_LEN - 1] != Indicator::Off
            && lateral < 0.5
        {
            turn_pending += 1;
        }
    }
    // A lane change that starts after "now" with no sign of it in the history.
    assert!(lc_unseen > 5, "{lc_unseen}");
    assert!(signalled_lc > 20, "{signalled_lc}");
    // An indicator that is on while the turn is still ahead.
    assert!(turn_pending > 20, "{turn_pending}");
    let kinds: std::collections::BTreeSet<i64> = exact.behaviour.iter().copied().collect();
    assert!(kinds.len() >= 8, "{kinds:?}");

    // Noise is added to the history only.
    let noisy = synth::generate(
        &d,
        &SynthOptions {
            samples: 300,
            seed: 2,
            noise_scale: 1.0,
        },
    )
    .unwrap();
    let exact = exact.filter(|i| i < 300);
    assert_eq!(noisy.future, exact.future);
    assert_ne!(noisy.speed, exact.speed);
    assert_eq!(noisy.indicator, exact.indicator);
    let moving: Vec<usize> = (0..300).filter(|&i| exact.speed_now(i) > 3.0).collect();
    let mean_dv: f32 = moving
        .iter()
        .map(|&i| (noisy.speed_now(i) - exact.speed_now(i)).abs())
        .sum::<f32>()
        / moving.len() as f32;
    assert!(mean_dv > 0.01 && mean_dv < 0.5, "{mean_dv}");
}

#[test]
fn domains_are_listed_and_named() {
    let names: Vec<String> = synth::domains().into_iter().map(|d| d.name).collect();
    assert!(names.len() >= 3);
    assert!(names.iter().all(|n| n.starts_with("synth-")));
    assert!(synth::domain("synth-nowhere").is_none());
    let ds = synth::generate(
        &synth::domain("synth-highway").unwrap(),
        &SynthOptions::default(),
    )
    .unwrap();
    assert_eq!(ds.name, "synth-highway");
    assert_eq!(ds.len(), 1000);
    assert!(ds.moving_count() > 900);
    assert!(
        synth::generate(
            &synth::domain("synth-highway").unwrap(),
            &SynthOptions {
                noise_scale: -1.0,
                ..SynthOptions::default()
            }
        )
        .is_err()
    );
}

/// `data/README.md`'s command reproduces the committed evaluation sets byte for byte.
#[test]
fn committed_eval_sets_are_reproducible() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/eval");
    for d in synth::domains() {
        let opts = SynthOptions {
            samples: 500,
            seed: 1000,
            noise_scale: 1.0,
        };
        let ds = synth::generate(&d, &opts).unwrap();
        let path = dir.join(format!("{}.npz", d.name));
        let committed = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            npz_bytes(&ds) == committed,
            "{} differs from a fresh run",
            path.display()
        );
        assert_eq!(Dataset::read_npz(&path).unwrap(), ds);
    }
}
