//! The in-memory dataset: one row per window, columns as in the `.npz` schema.

use crate::kinematics;
use crate::types::{HISTORY_LEN, History, Indicator, STEPS, Trajectory, VehicleType};

/// Segments of the future shorter than this (m per 0.2 s, i.e. below 0.25 m/s) count as
/// standing: their curvature target is 0 (see [`kinematics::speed_curvature_of`]).
pub const FUTURE_MIN_STEP_M: f64 = 0.05;

/// What a window shows, as stored in the `behaviour` array. Real data has no label
/// ([`Behaviour::Unlabelled`], code −1). A synthetic window carries the manoeuvre under way
/// in its future 2 s (the first one that is not [`Behaviour::Cruise`]), or else the one at
/// "now".
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Behaviour {
    /// Real data: no behaviour label.
    Unlabelled = -1,
    /// Free driving at a roughly constant set speed.
    Cruise = 0,
    /// Car following: speed tracks a lead vehicle that slows down and speeds up, with braking.
    Follow = 1,
    /// Stop-and-go traffic: repeated stops and starts.
    StopAndGo = 2,
    /// Lane change to the left, indicator left before and during it.
    LaneChangeLeft = 3,
    /// Lane change to the right, indicator right before and during it.
    LaneChangeRight = 4,
    /// Left turn at a junction: indicator left while slowing, then the turn.
    TurnLeft = 5,
    /// Right turn at a junction: indicator right while slowing, then the turn.
    TurnRight = 6,
    /// Through a roundabout: slow down, enter to the right, circle left, exit to the right.
    Roundabout = 7,
    /// Braking to a standstill (a red light, a stop sign) and waiting.
    Stop = 8,
}

impl Behaviour {
    pub const ALL: [Self; 10] = [
        Self::Unlabelled,
        Self::Cruise,
        Self::Follow,
        Self::StopAndGo,
        Self::LaneChangeLeft,
        Self::LaneChangeRight,
        Self::TurnLeft,
        Self::TurnRight,
        Self::Roundabout,
        Self::Stop,
    ];

    pub fn code(self) -> i64 {
        self as i64
    }

    /// The behaviour for a code, `None` outside −1..=8.
    pub fn from_code(code: i64) -> Option<Self> {
        Self::ALL.iter().copied().find(|b| b.code() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Unlabelled => "unlabelled",
            Self::Cruise => "cruise",
            Self::Follow => "follow",
            Self::StopAndGo => "stop-and-go",
            Self::LaneChangeLeft => "lane-change-left",
            Self::LaneChangeRight => "lane-change-right",
            Self::TurnLeft => "turn-left",
            Self::TurnRight => "turn-right",
            Self::Roundabout => "roundabout",
            Self::Stop => "stop",
        }
    }
}

/// Windows of one data source, column by column (all columns have [`Dataset::len`] rows).
///
/// Build one with [`Dataset::new`] and [`Dataset::push`] (which derives the future speed and
/// curvature targets), read one with [`Dataset::read_npz`], or get one from
/// [`Dataset::from_ngsim_csv`] or [`crate::data::synth::generate`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    /// Dataset name used in reports, e.g. `ngsim`, `ngsim-us101`, `synth-urban`.
    pub name: String,
    /// History speed (m/s), oldest first; the last sample is "now".
    pub speed: Vec<[f32; HISTORY_LEN]>,
    /// History curvature (1/m, left positive).
    pub curvature: Vec<[f32; HISTORY_LEN]>,
    pub indicator: Vec<[Indicator; HISTORY_LEN]>,
    pub vehicle_type: Vec<VehicleType>,
    /// Ego-frame future waypoints at 0.2 … 2.0 s (x forward, y left, m).
    pub future: Vec<Trajectory>,
    /// Per-step arc speed of the future (m/s): `speed_curvature_of(future, FUTURE_MIN_STEP_M)`.
    pub future_speed: Vec<[f32; STEPS]>,
    /// Per-step arc curvature of the future (1/m).
    pub future_curvature: Vec<[f32; STEPS]>,
    /// Track or scenario-file id: windows of one group must stay on one side of a split.
    pub group: Vec<i64>,
    /// [`Behaviour`] code per window.
    pub behaviour: Vec<i64>,
}

impl Dataset {
    pub fn new(name: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            ..Self::default()
        }
    }

    pub fn len(&self) -> usize {
        self.speed.len()
    }

    pub fn is_empty(&self) -> bool {
        self.speed.is_empty()
    }

    /// Appends a window; the future speed/curvature targets are derived from `future`.
    pub fn push(
        &mut self,
        history: &History,
        future: &Trajectory,
        group: i64,
        behaviour: Behaviour,
    ) {
        let (mut fs, mut fc) = ([0.0; STEPS], [0.0; STEPS]);
        kinematics::speed_curvature_of(future, FUTURE_MIN_STEP_M, &mut fs, &mut fc);
        self.speed.push(history.speed);
        self.curvature.push(history.curvature);
        self.indicator.push(history.indicator);
        self.vehicle_type.push(history.vehicle_type);
        self.future.push(*future);
        self.future_speed.push(fs);
        self.future_curvature.push(fc);
        self.group.push(group);
        self.behaviour.push(behaviour.code());
    }

    /// The history of window `i` (panics if `i >= len()`, like indexing).
    pub fn history(&self, i: usize) -> History {
        History {
            speed: self.speed[i],
            curvature: self.curvature[i],
            indicator: self.indicator[i],
            vehicle_type: self.vehicle_type[i],
        }
    }

    /// The ego-frame future of window `i` (panics if `i >= len()`).
    pub fn future(&self, i: usize) -> Trajectory {
        self.future[i]
    }

    /// The [`Behaviour`] of window `i` (codes are checked on read, so this is total).
    pub fn behaviour(&self, i: usize) -> Behaviour {
        Behaviour::from_code(self.behaviour[i]).unwrap_or(Behaviour::Unlabelled)
    }

    /// Speed at "now" (the last history sample) of window `i`.
    pub fn speed_now(&self, i: usize) -> f32 {
        self.speed[i][HISTORY_LEN - 1]
    }

    /// The windows whose index satisfies `keep`, in order, under the same name.
    pub fn filter(&self, mut keep: impl FnMut(usize) -> bool) -> Self {
        let mut out = Self::new(self.name.clone());
        for i in (0..self.len()).filter(|&i| keep(i)) {
            out.speed.push(self.speed[i]);
            out.curvature.push(self.curvature[i]);
            out.indicator.push(self.indicator[i]);
            out.vehicle_type.push(self.vehicle_type[i]);
            out.future.push(self.future[i]);
            out.future_speed.push(self.future_speed[i]);
            out.future_curvature.push(self.future_curvature[i]);
            out.group.push(self.group[i]);
            out.behaviour.push(self.behaviour[i]);
        }
        out
    }

    /// Appends all windows of `other` (its name is dropped).
    pub fn extend(&mut self, other: &Self) {
        self.speed.extend_from_slice(&other.speed);
        self.curvature.extend_from_slice(&other.curvature);
        self.indicator.extend_from_slice(&other.indicator);
        self.vehicle_type.extend_from_slice(&other.vehicle_type);
        self.future.extend_from_slice(&other.future);
        self.future_speed.extend_from_slice(&other.future_speed);
        self.future_curvature
            .extend_from_slice(&other.future_curvature);
        self.group.extend_from_slice(&other.group);
        self.behaviour.extend_from_slice(&other.behaviour);
    }

    /// Windows whose speed at "now" is at least 2 m/s (the "moving" subset of the reports).
    pub fn moving_count(&self) -> usize {
        (0..self.len())
            .filter(|&i| self.speed_now(i) >= 2.0)
            .count()
    }

    /// Simple statistics for `blind data info`.
    pub fn stats(&self) -> Stats {
        let mut s = Stats {
            windows: self.len(),
            moving: self.moving_count(),
            ..Stats::default()
        };
        let n = self.len().max(1) as f64;
        let mut groups: Vec<i64> = self.group.clone();
        groups.sort_unstable();
        groups.dedup();
        s.groups = groups.len();
        for i in 0..self.len() {
            let now = HISTORY_LEN - 1;
            s.mean_speed_now += f64::from(self.speed[i][now]) / n;
            s.max_speed_now = s.max_speed_now.max(self.speed[i][now]);
            s.max_abs_curvature = self.curvature[i]
                .iter()
                .chain(&self.future_curvature[i])
                .fold(s.max_abs_curvature, |m, c| m.max(c.abs()));
            let end = self.future[i][STEPS - 1];
            s.mean_future_distance += f64::from(end[0].hypot(end[1])) / n;
            s.max_abs_future_lateral = s.max_abs_future_lateral.max(end[1].abs());
            if self.indicator[i][now] != Indicator::Off {
                s.indicator_on_now += 1;
            }
            s.vehicle_types[self.vehicle_type[i] as usize] += 1;
            match Behaviour::from_code(self.behaviour[i]) {
                Some(b) => s.behaviours[(b.code() + 1) as usize] += 1,
                None => s.behaviours[0] += 1,
            }
        }
        s
    }
}

/// Summary of a [`Dataset`] (see [`Dataset::stats`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stats {
    pub windows: usize,
    /// Windows with speed at "now" ≥ 2 m/s.
    pub moving: usize,
    /// Distinct group ids.
    pub groups: usize,
    pub mean_speed_now: f64,
    pub max_speed_now: f32,
    /// Largest |curvature| in the history and the future targets.
    pub max_abs_curvature: f32,
    /// Mean distance of the 2.0 s waypoint from the origin.
    pub mean_future_distance: f64,
    /// Largest |y| of the 2.0 s waypoint.
    pub max_abs_future_lateral: f32,
    /// Windows whose indicator is on at "now".
    pub indicator_on_now: usize,
    /// Windows per vehicle type code.
    pub vehicle_types: [usize; 4],
    /// Windows per behaviour code + 1 (index 0 is code −1).
    pub behaviours: [usize; 10],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn behaviour_codes_round_trip() {
        for b in Behaviour::ALL {
            assert_eq!(Behaviour::from_code(b.code()), Some(b));
        }
        assert_eq!(Behaviour::from_code(9), None);
        assert_eq!(Behaviour::from_code(-2), None);
        assert_eq!(Behaviour::Unlabelled.code(), -1);
    }

    #[test]
    fn push_derives_the_targets_and_filter_keeps_rows() {
        let mut ds = Dataset::new("t");
        let mut future = [[0.0; 2]; STEPS];
        kinematics::integrate(&[5.0; STEPS], &[0.02; STEPS], &mut future);
        for g in 0..4 {
            ds.push(&History::default(), &future, g, Behaviour::Cruise);
        }
        assert_eq!(ds.len(), 4);
        for j in 0..STEPS {
            assert!((ds.future_speed[0][j] - 5.0).abs() < 1e-4);
            assert!((ds.future_curvature[0][j] - 0.02).abs() < 1e-4);
        }
        let odd = ds.filter(|i| i % 2 == 1);
        assert_eq!(odd.group, [1, 3]);
        assert_eq!(odd.name, "t");
        let mut both = odd.clone();
        both.extend(&odd);
        assert_eq!(both.len(), 4);
    }
}
