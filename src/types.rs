//! The predictor's interface types: a vehicle-state [`History`] in, a [`Distribution`] of
//! ego-frame trajectories out, and the [`IntentModel`] trait that the learned heads and the
//! kinematic baselines share.

/// History samples at 10 Hz, oldest first; the last one is "now".
pub const HISTORY_LEN: usize = 12;
/// Seconds between history samples.
pub const HISTORY_DT_S: f32 = 0.1;
/// Future waypoints per trajectory, at 0.2, 0.4, …, 2.0 s.
pub const STEPS: usize = 10;
/// Seconds between future waypoints.
pub const STEP_S: f32 = 0.2;
/// Most candidates a [`Distribution`] holds (the heads' K).
pub const MAX_K: usize = 10;

/// Turn indicator state, as the encoder's `indicator` input codes it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Indicator {
    #[default]
    Off = 0,
    Left = 1,
    Right = 2,
}

impl Indicator {
    /// The indicator for an input code, `None` for a code outside 0..=2.
    pub fn from_code(code: i64) -> Option<Self> {
        match code {
            0 => Some(Self::Off),
            1 => Some(Self::Left),
            2 => Some(Self::Right),
            _ => None,
        }
    }

    pub fn code(self) -> i64 {
        self as i64
    }
}

/// Vehicle class, as the encoder's `vehicle_type` input codes it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum VehicleType {
    #[default]
    Car = 0,
    Van = 1,
    Truck = 2,
    Bus = 3,
}

impl VehicleType {
    pub const ALL: [Self; 4] = [Self::Car, Self::Van, Self::Truck, Self::Bus];

    /// The vehicle type for an input code, `None` for a code outside 0..=3.
    pub fn from_code(code: i64) -> Option<Self> {
        Self::ALL.get(usize::try_from(code).ok()?).copied()
    }

    pub fn code(self) -> i64 {
        self as i64
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Car => "car",
            Self::Van => "van",
            Self::Truck => "truck",
            Self::Bus => "bus",
        }
    }
}

/// 1.2 s of vehicle state: speed (m/s, ≥ 0), rear-axle curvature (1/m, left positive) and
/// indicator per sample, oldest first, plus the vehicle type.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct History {
    pub speed: [f32; HISTORY_LEN],
    pub curvature: [f32; HISTORY_LEN],
    pub indicator: [Indicator; HISTORY_LEN],
    pub vehicle_type: VehicleType,
}

/// Ego-frame waypoints (x forward, y left, metres) at `STEP_S`, `2·STEP_S`, … seconds, in the
/// frame of the history's last state ("now").
pub type Trajectory = [[f32; 2]; STEPS];

/// Candidate trajectories with weights, best ranked first. Only the first `len` entries are
/// meaningful; weights of a learned head sum to at most 1 (the AR head's top-k probabilities
/// are a part of its mode distribution).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distribution {
    pub len: usize,
    pub trajectories: [Trajectory; MAX_K],
    pub weights: [f32; MAX_K],
}

impl Default for Distribution {
    fn default() -> Self {
        Self {
            len: 0,
            trajectories: [[[0.0; 2]; STEPS]; MAX_K],
            weights: [0.0; MAX_K],
        }
    }
}

impl Distribution {
    /// The candidates in rank order.
    pub fn candidates(&self) -> impl Iterator<Item = (&Trajectory, f32)> {
        self.trajectories[..self.len]
            .iter()
            .zip(self.weights[..self.len].iter().copied())
    }
}

/// Anything that turns a history into up to `k` ranked candidate trajectories: the compiled AR
/// and flow heads and the CTRV baselines. Implementations allocate nothing per call and give
/// identical output for identical input (and seed).
pub trait IntentModel {
    /// Short lowercase name used in tables and JSON (`"ctrv"`, `"k-ctrv"`, `"ar"`, `"flow"`).
    fn name(&self) -> &'static str;

    /// Fills `out` with `min(k, MAX_K)` candidates for `history`.
    fn predict(&mut self, history: &History, k: usize, out: &mut Distribution);
}
