//! NGSIM-format vehicle tracks (CSV) → windows of 1.2 s history and 2.0 s ego-frame future.
//!
//! # Input
//! A CSV file with a header and (at least) the columns `track_id`, `location`, `source_file`,
//! `step`, `x_m`, `y_m`, `heading_rad` and `speed_mps`, one row per state at 10 Hz, sorted by
//! track and step, steps of a track consecutive from 0 (as `shared/data/ngsim/tracks.csv`,
//! whose README describes the columns). Other columns are ignored. Every problem is reported
//! with the file, the line and the field.
//!
//! # Windows
//! A window starting at state `s` of a track takes states `s .. s+12` as history (the last,
//! `s+11`, is "now") and the states `now+2, now+4, …, now+20` as the future at 0.2 … 2.0 s,
//! so a track of `n` states gives `n − 31` windows at stride 1. History speed is the track's
//! `speed_mps`; history curvature is estimated from the positions (below); the indicator is
//! off and the vehicle type is car (NGSIM has neither signal). The future is expressed in the
//! ego frame of "now": origin at the "now" position, x along the estimated heading, y to the
//! left.
//!
//! # Heading at "now" (causal)
//! The CSV's `heading_rad` at step k is the direction from k to k+1, so it looks 0.1 s ahead;
//! it is not used while the vehicle moves. The heading at state k is the direction of the
//! shortest backward chord p(k−m) → p(k), m = 1 … 5 (up to 0.5 s), that is at least
//! [`HEADING_MIN_CHORD_M`] (0.2 m) long: above 2 m/s the last step, slower the chord grows
//! until it is long enough for the position jitter not to dominate. When no chord qualifies
//! (a standing vehicle) the last such heading is held, and before the first one the CSV
//! heading of step k−1 (the direction k−1 → k, which the data holds constant while the
//! vehicle stands) is used. On the NGSIM tracks, longer fits (least squares over 0.2–0.5 s,
//! with or without a curvature correction) made the future's first steps *less* consistent
//! with the rest (larger jumps between the first two curvature targets and a larger linear
//! term of a cubic fit to the ego-frame future), so the shortest reliable chord is used.
//!
//! # Curvature (causal)
//! At state k, with a span of m = min(k, 5) steps (0.5 s) and chords of h = max(1, m/2)
//! steps at both ends of it, the curvature is the wrapped angle between the end chord
//! (k−h → k) and the start chord (k−m → k−m+h), divided by the path length between the chord
//! midpoints (half of each chord plus the segments between them). A chord of a circular arc
//! is parallel to the tangent at its middle, so the estimate is exact on circles, and the
//! chords average the position noise over 0.2 s each. It is 0 below [`CURVATURE_MIN_SPEED`]
//! (2 m/s, where position jitter dominates), when a chord is shorter than 0.1 m or the path
//! shorter than 0.3 m, and clipped to ±[`CURVATURE_CLIP`] (0.25 1/m, the model's range).
//!
//! # Split
//! Windows of one scenario file are correlated (consecutive files share vehicles), so the
//! split holds out whole files. Per location, the `source_file` names are sorted in natural
//! order (digit runs compared as numbers, so `US101-9` < `US101-10`, which follows the
//! recording time), and the last ⌈20 %⌉ of them (a block of consecutive files, at least one,
//! and never all of them when there are two or more) are validation. A window's `group` is
//! its file's index in the list of all files sorted by location, then natural name.

use std::cmp::Ordering;
use std::collections::{BTreeMap, HashSet};
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use super::{Behaviour, DataError, Dataset};
use crate::types::{HISTORY_LEN, History, Indicator, STEPS, Trajectory, VehicleType};

/// The dataset's default location relative to the repository root.
pub const DEFAULT_CSV: &str = "../shared/data/ngsim/tracks.csv";
/// Future states after "now" (2.0 s at 10 Hz); every second one is a waypoint.
pub const FUTURE_STATES: usize = 2 * STEPS;
/// States a window spans: 12 history + 20 future.
pub const WINDOW_STATES: usize = HISTORY_LEN + FUTURE_STATES;
/// Below this speed (m/s) the curvature is 0.
pub const CURVATURE_MIN_SPEED: f64 = 2.0;
/// Curvature estimates are clipped to ± this (1/m).
pub const CURVATURE_CLIP: f64 = 0.25;
/// Shortest chord (m) that gives a heading.
pub const HEADING_MIN_CHORD_M: f64 = 0.2;
/// Longest chord (steps) that gives a heading.
pub const HEADING_SPAN: usize = 5;
/// Default share of each location's scenario files held out for validation.
pub const DEFAULT_VAL_FRACTION: f64 = 0.2;

const COLUMNS: [&str; 8] = [
    "track_id",
    "location",
    "source_file",
    "step",
    "x_m",
    "y_m",
    "heading_rad",
    "speed_mps",
];

/// One vehicle track: states at 10 Hz.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    pub id: String,
    pub location: String,
    pub source_file: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// The CSV heading (direction to the next state).
    pub heading: Vec<f64>,
    pub speed: Vec<f64>,
}

impl Track {
    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Windows this track gives at `stride`.
    pub fn window_count(&self, stride: usize) -> usize {
        match self.len().checked_sub(WINDOW_STATES) {
            Some(last) if stride > 0 => last / stride + 1,
            _ => 0,
        }
    }
}

/// Reads every track of an NGSIM-format CSV file.
pub fn read_tracks(path: impl AsRef<Path>) -> Result<Vec<Track>, DataError> {
    let path = path.as_ref();
    let rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_path(path)
        .map_err(|e| csv_error(path, e))?;
    read_tracks_from(rdr, path)
}

/// Reads tracks from CSV text (`path` only names it in errors).
pub fn read_tracks_from_str(text: &str, path: impl AsRef<Path>) -> Result<Vec<Track>, DataError> {
    let rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_reader(text.as_bytes());
    read_tracks_from(rdr, path.as_ref())
}

fn read_tracks_from<R: std::io::Read>(
    mut rdr: csv::Reader<R>,
    path: &Path,
) -> Result<Vec<Track>, DataError> {
    let headers = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
    let mut col = [0usize; COLUMNS.len()];
    for (c, name) in col.iter_mut().zip(COLUMNS) {
        *c = headers
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| DataError::Csv {
                path: path.to_path_buf(),
                line: 1,
                field: name.to_string(),
                message: "missing column in the header".into(),
            })?;
    }
    let [c_id, c_loc, c_src, c_step, c_x, c_y, c_h, c_v] = col;

    let mut tracks: Vec<Track> = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut record = csv::StringRecord::new();
    loop {
        match rdr.read_record(&mut record) {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => return Err(csv_error(path, e)),
        }
        let line = record.position().map_or(0, |p| p.line());
        let bad = |field: &str, message: String| DataError::Csv {
            path: path.to_path_buf(),
            line,
            field: field.to_string(),
            message,
        };
        let get = |c: usize| record.get(c).unwrap_or("").trim();
        let num = |c: usize| -> Result<f64, DataError> {
            let s = get(c);
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                Ok(v) => Err(bad(
                    COLUMNS[col.iter().position(|&k| k == c).unwrap_or(0)],
                    format!("{v} is not finite"),
                )),
                Err(_) => Err(bad(
                    COLUMNS[col.iter().position(|&k| k == c).unwrap_or(0)],
                    format!("`{s}` is not a number"),
                )),
            }
        };
        let id = get(c_id);
        if id.is_empty() {
            return Err(bad("track_id", "empty".into()));
        }
        let step: usize = get(c_step).parse().map_err(|_| {
            bad(
                "step",
                format!("`{}` is not a non-negative integer", get(c_step)),
            )
        })?;
        let (x, y, heading, speed) = (num(c_x)?, num(c_y)?, num(c_h)?, num(c_v)?);
        if speed < 0.0 {
            return Err(bad("speed_mps", format!("{speed} is negative")));
        }

        let same_track = tracks.last().is_some_and(|t| t.id == id);
        if !same_track {
            if !seen.insert(id.to_string()) {
                return Err(bad(
                    "track_id",
                    format!(
                        "track `{id}` appears again after other tracks (rows must be sorted by track)"
                    ),
                ));
            }
            if step != 0 {
                return Err(bad(
                    "step",
                    format!("track `{id}` starts at step {step}, not 0"),
                ));
            }
            tracks.push(Track {
                id: id.to_string(),
                location: get(c_loc).to_string(),
                source_file: get(c_src).to_string(),
                ..Track::default()
            });
        }
        let Some(t) = tracks.last_mut() else {
            unreachable!("a track was pushed above")
        };
        if step != t.len() {
            return Err(bad(
                "step",
                format!(
                    "step {step} follows step {} of track `{id}` (steps must be consecutive)",
                    t.len() - 1
                ),
            ));
        }
        if get(c_loc) != t.location {
            return Err(bad(
                "location",
                format!(
                    "`{}` differs from `{}` earlier in track `{id}`",
                    get(c_loc),
                    t.location
                ),
            ));
        }
        if get(c_src) != t.source_file {
            return Err(bad(
                "source_file",
                format!(
                    "`{}` differs from `{}` earlier in track `{id}`",
                    get(c_src),
                    t.source_file
                ),
            ));
        }
        t.x.push(x);
        t.y.push(y);
        t.heading.push(heading);
        t.speed.push(speed);
    }
    Ok(tracks)
}

fn csv_error(path: &Path, e: csv::Error) -> DataError {
    let line = e.position().map_or(0, |p| p.line());
    match e.kind() {
        csv::ErrorKind::Io(_) => DataError::Io {
            path: path.to_path_buf(),
            error: match e.into_kind() {
                csv::ErrorKind::Io(io) => io,
                _ => std::io::Error::other("csv"),
            },
        },
        _ => DataError::Csv {
            path: path.to_path_buf(),
            line,
            field: "(record)".into(),
            message: e.to_string(),
        },
    }
}

/// Which windows to take.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Split {
    /// Scenario files outside the validation block.
    Train,
    /// The validation block of each location (see the module docs).
    Val,
    #[default]
    All,
}

/// Options of [`windows`].
#[derive(Clone, Debug, PartialEq)]
pub struct NgsimOptions {
    /// Windows start every `stride` states (≥ 1).
    pub stride: usize,
    pub split: Split,
    /// Keep only this location (compared case-insensitively, e.g. `us101`); `None` keeps all.
    pub location: Option<String>,
    /// Share of each location's files held out for validation.
    pub val_fraction: f64,
}

impl Default for NgsimOptions {
    fn default() -> Self {
        Self {
            stride: 1,
            split: Split::All,
            location: None,
            val_fraction: DEFAULT_VAL_FRACTION,
        }
    }
}

impl NgsimOptions {
    /// The dataset name: `ngsim`, or `ngsim-<location>` in lower case.
    pub fn dataset_name(&self) -> String {
        match &self.location {
            None => "ngsim".into(),
            Some(l) => format!("ngsim-{}", l.to_lowercase()),
        }
    }
}

/// A scenario file, its group id and its side of the split.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScenarioFile {
    pub location: String,
    pub source_file: String,
    /// Index in the list of all files sorted by location, then natural name.
    pub group: i64,
    pub validation: bool,
}

/// The scenario files of `tracks` with their groups and split (see the module docs).
pub fn scenario_files(tracks: &[Track], val_fraction: f64) -> Vec<ScenarioFile> {
    let mut by_location: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for t in tracks {
        by_location
            .entry(t.location.as_str())
            .or_default()
            .push(t.source_file.as_str());
    }
    let mut files = Vec::new();
    for (location, mut names) in by_location {
        names.sort_by(|a, b| natural_cmp(a, b));
        names.dedup();
        let n = names.len();
        let mut n_val = (val_fraction.clamp(0.0, 1.0) * n as f64).ceil() as usize;
        if n >= 2 {
            n_val = n_val.clamp(1, n - 1);
        }
        for (i, name) in names.into_iter().enumerate() {
            files.push(ScenarioFile {
                location: location.to_string(),
                source_file: name.to_string(),
                group: files.len() as i64,
                validation: i >= n - n_val,
            });
        }
    }
    files
}

/// Compares strings with digit runs as numbers: `a9` < `a10`.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut a, mut b) = (a.as_bytes(), b.as_bytes());
    loop {
        match (a.first(), b.first()) {
            (None, None) => return Ordering::Equal,
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(x), Some(y)) if x.is_ascii_digit() && y.is_ascii_digit() => {
                let da = a.iter().take_while(|c| c.is_ascii_digit()).count();
                let db = b.iter().take_while(|c| c.is_ascii_digit()).count();
                let (na, nb) = (trim_zeros(&a[..da]), trim_zeros(&b[..db]));
                let ord = na
                    .len()
                    .cmp(&nb.len())
                    .then_with(|| na.cmp(nb))
                    .then(da.cmp(&db));
                if ord != Ordering::Equal {
                    return ord;
                }
                (a, b) = (&a[da..], &b[db..]);
            }
            (Some(x), Some(y)) => {
                if x != y {
                    return x.cmp(y);
                }
                (a, b) = (&a[1..], &b[1..]);
            }
        }
    }
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().take_while(|&&c| c == b'0').count();
    &d[k..]
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Causal curvature estimate at every state of a track (see the module docs).
pub fn curvature_estimates(x: &[f64], y: &[f64], speed: &[f64]) -> Vec<f64> {
    let n = x.len().min(y.len()).min(speed.len());
    let seg = |j: usize| (x[j] - x[j - 1]).hypot(y[j] - y[j - 1]);
    (0..n)
        .map(|k| {
            let m = k.min(5);
            if m < 2 || speed[k] < CURVATURE_MIN_SPEED {
                return 0.0;
            }
            let h = (m / 2).max(1);
            let (ex, ey) = (x[k] - x[k - h], y[k] - y[k - h]);
            let (sx, sy) = (x[k - m + h] - x[k - m], y[k - m + h] - y[k - m]);
            let (le, ls) = (ex.hypot(ey), sx.hypot(sy));
            let mid: f64 = (k - m + h + 1..=k - h).map(seg).sum();
            let path = 0.5 * (le + ls) + mid;
            if le < 0.1 || ls < 0.1 || path < 0.3 {
                return 0.0;
            }
            let dtheta = wrap(ey.atan2(ex) - sy.atan2(sx));
            (dtheta / path).clamp(-CURVATURE_CLIP, CURVATURE_CLIP)
        })
        .collect()
}

/// Causal heading estimate at every state of a track (see the module docs). `csv_heading` is
/// the fallback before the first reliable chord.
pub fn heading_estimates(x: &[f64], y: &[f64], csv_heading: &[f64]) -> Vec<f64> {
    heading_estimates_with(x, y, csv_heading, HEADING_MIN_CHORD_M, HEADING_SPAN)
}

/// [`heading_estimates`] with the chord's shortest length `min_chord` (m) and longest span
/// `max_span` (steps) as parameters.
pub fn heading_estimates_with(
    x: &[f64],
    y: &[f64],
    csv_heading: &[f64],
    min_chord: f64,
    max_span: usize,
) -> Vec<f64> {
    let n = x.len().min(y.len()).min(csv_heading.len());
    let mut held: Option<f64> = None;
    (0..n)
        .map(|k| {
            // The shortest chord back from k that reaches `min_chord`.
            let chord = (1..=max_span.min(k)).find_map(|m| {
                let (dx, dy) = (x[k] - x[k - m], y[k] - y[k - m]);
                (dx.hypot(dy) >= min_chord).then(|| dy.atan2(dx))
            });
            if let Some(h) = chord {
                held = Some(h);
                h
            } else if let Some(h) = held {
                h
            } else {
                csv_heading[k.saturating_sub(1)]
            }
        })
        .collect()
}

/// `(x, y)` of `(px, py)` in the frame at `(ox, oy)` with heading `h` (x forward, y left).
pub fn to_ego(ox: f64, oy: f64, h: f64, px: f64, py: f64) -> [f32; 2] {
    let (dx, dy) = (px - ox, py - oy);
    let (s, c) = h.sin_cos();
    [(c * dx + s * dy) as f32, (-s * dx + c * dy) as f32]
}

/// Appends the windows of one track at `stride` to `out`.
pub fn push_track_windows(track: &Track, stride: usize, group: i64, out: &mut Dataset) {
    if track.window_count(stride) == 0 {
        return;
    }
    let kappa = curvature_estimates(&track.x, &track.y, &track.speed);
    let heading = heading_estimates(&track.x, &track.y, &track.heading);
    for s in (0..=track.len() - WINDOW_STATES).step_by(stride) {
        let now = s + HISTORY_LEN - 1;
        let history = History {
            speed: std::array::from_fn(|i| track.speed[s + i] as f32),
            curvature: std::array::from_fn(|i| kappa[s + i] as f32),
            indicator: [Indicator::Off; HISTORY_LEN],
            vehicle_type: VehicleType::Car,
        };
        let (ox, oy, h) = (track.x[now], track.y[now], heading[now]);
        let future: Trajectory = std::array::from_fn(|j| {
            let k = now + 2 * (j + 1);
            to_ego(ox, oy, h, track.x[k], track.y[k])
        });
        out.push(&history, &future, group, Behaviour::Unlabelled);
    }
}

/// Windows of `tracks` under `opts`; `on_track` is called once per track (for progress).
pub fn windows(
    tracks: &[Track],
    opts: &NgsimOptions,
    mut on_track: impl FnMut(),
) -> Result<Dataset, DataError> {
    if opts.stride == 0 {
        return Err(DataError::Invalid("stride must be at least 1".into()));
    }
    let files = scenario_files(tracks, opts.val_fraction);
    let lookup: BTreeMap<(&str, &str), &ScenarioFile> = files
        .iter()
        .map(|f| ((f.location.as_str(), f.source_file.as_str()), f))
        .collect();
    let want = opts.location.as_ref().map(|l| l.to_lowercase());
    let mut out = Dataset::new(opts.dataset_name());
    for t in tracks {
        on_track();
        if want
            .as_ref()
            .is_some_and(|w| *w != t.location.to_lowercase())
        {
            continue;
        }
        let Some(file) = lookup.get(&(t.location.as_str(), t.source_file.as_str())) else {
            continue;
        };
        let keep = match opts.split {
            Split::All => true,
            Split::Train => !file.validation,
            Split::Val => file.validation,
        };
        if keep {
            push_track_windows(t, opts.stride, file.group, &mut out);
        }
    }
    Ok(out)
}

impl Dataset {
    /// Reads an NGSIM-format CSV file and cuts its tracks into windows (see [`ngsim`](self)).
    pub fn from_ngsim_csv(path: impl AsRef<Path>, opts: &NgsimOptions) -> Result<Self, DataError> {
        let tracks = read_tracks(path.as_ref())?;
        windows(&tracks, opts, || {})
    }
}

/// The default CSV path, relative to the current directory.
pub fn default_csv_path() -> PathBuf {
    PathBuf::from(DEFAULT_CSV)
}
