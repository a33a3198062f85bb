//! Synthetic AEB scenario sets, deterministic from a seed.
//!
//! Every scenario is a small world simulated at [`TICK_S`]: the ego drives a speed/curvature
//! profile through the shared integrator ([`Pose::advance`]), obstacles are boxes that stand
//! still or drive their own profile. A [`Sample`] is the state at one timestamp "now": the
//! 1.2 s history (measured speed and curvature with small Gaussian noise, σ = 0.02 m/s and
//! 1e-4 1/m, the same noise sequence for every timestamp of a scenario), the true future and
//! the obstacle boxes at 0, 0.2, …, 2.0 s, all in the ego frame of "now".
//!
//! **True positives** ([`Kind::is_tp`]): Euro NCAP car-to-car rear scenarios (stationary,
//! moving 20 km/h, braking lead at 50 km/h with 12 or 40 m gap and 2 or 6 m/s²) and crossing
//! targets, with an ego driver who does not react (constant speed and curvature). The collision
//! time is the first 0.01 s tick at which the true footprints overlap; an attentive expert
//! brakes [`EXPERT_TTC_S`] before it. Each scenario is evaluated at [`TP_TIMESTAMPS`]
//! timestamps every 0.1 s from 4.0 s to 0.1 s before the collision.
//!
//! **False positives**: non-collision samples in which a constant-speed, constant-curvature
//! extrapolation of the last history sample collides but the driver's actual behaviour (a
//! turn at a junction, a lane change, stopping behind a queue, following a curve, turning at
//! a T-junction with the indicator on) avoids the obstacle. They are drawn by rejection: the
//! behaviour, the timestamp and the obstacle placement are random, and a draw is kept when
//! that extrapolation collides and the true path keeps [`FP_MARGIN_M`] from every obstacle
//! for 4 s. Up to two parked cars beside the true path are added as clutter. FP drivers stay
//! within their vehicle type's limits ([`Limits`]: turning circle, steering rate, and at most
//! 50–90 % of its lateral-acceleration limit, the range the synthetic training domains use): a
//! driver slows for a turn before taking it.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use indicatif::ProgressBar;

use super::collision::{
    Footprint, OBS_TIMES, ObstacleTrack, OrientedBox, boxes_overlap, trajectory_collides,
};
use crate::data::synth::Limits;
use crate::kinematics::{Pose, integrate};
use crate::types::{HISTORY_LEN, History, Indicator, STEPS, Trajectory, VehicleType};

/// Simulation tick (s).
pub const TICK_S: f64 = 0.01;
const TICKS_PER_HISTORY: usize = 10;
const TICKS_PER_STEP: usize = 20;
/// Most obstacles per sample.
pub const MAX_OBS: usize = 4;
/// The expert driver's brake time, as time-to-collision (s).
pub const EXPERT_TTC_S: f32 = 2.0;
/// Timestamps per TP scenario (every 0.1 s from 4.0 s before the collision).
pub const TP_TIMESTAMPS: usize = 40;
/// Clearance (m) the true path of an FP sample keeps from every obstacle.
pub const FP_MARGIN_M: f32 = 0.3;
/// Seconds of true path after "now" that must stay clear in an FP sample.
const FP_CLEAR_TICKS: usize = 400;
const SPEED_NOISE: f64 = 0.02;
const CURVATURE_NOISE: f64 = 1e-4;

/// Scenario family, stored as its code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kind {
    /// Car-to-car rear, stationary target.
    CcrStationary = 1,
    /// Car-to-car rear, target moving at 20 km/h.
    CcrMoving = 2,
    /// Car-to-car rear, lead braking.
    CcrBraking = 3,
    /// Target crossing the ego path.
    Crossing = 4,
    /// Turn at a junction past a car parked on the straight path (slowing, indicator).
    JunctionTurn = 10,
    /// Lane change around a stopped vehicle (indicator).
    LaneChange = 11,
    /// Slowing to a stop behind a queue.
    QueueStop = 12,
    /// Curve entry or exit with a roadside obstacle on the tangent.
    CurveRoadside = 13,
    /// Indicator on before a turn at a T-junction (wall straight ahead).
    IndicatorTurn = 14,
}

impl Kind {
    pub const TP: [Kind; 4] = [
        Kind::CcrStationary,
        Kind::CcrMoving,
        Kind::CcrBraking,
        Kind::Crossing,
    ];
    pub const FP: [Kind; 5] = [
        Kind::JunctionTurn,
        Kind::LaneChange,
        Kind::QueueStop,
        Kind::CurveRoadside,
        Kind::IndicatorTurn,
    ];

    pub fn code(self) -> u8 {
        self as u8
    }

    pub fn from_code(code: u8) -> Option<Kind> {
        Self::TP
            .iter()
            .chain(Self::FP.iter())
            .copied()
            .find(|k| k.code() == code)
    }

    pub fn is_tp(self) -> bool {
        Self::TP.contains(&self)
    }

    pub fn name(self) -> &'static str {
        match self {
            Kind::CcrStationary => "ccrs",
            Kind::CcrMoving => "ccrm",
            Kind::CcrBraking => "ccrb",
            Kind::Crossing => "crossing",
            Kind::JunctionTurn => "junction-turn",
            Kind::LaneChange => "lane-change",
            Kind::QueueStop => "queue-stop",
            Kind::CurveRoadside => "curve-roadside",
            Kind::IndicatorTurn => "indicator-turn",
        }
    }
}

/// One evaluated timestamp.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub history: History,
    /// Boxes per obstacle at 0, 0.2, …, 2.0 s in the ego frame of "now"; at most [`MAX_OBS`].
    pub obstacles: Vec<ObstacleTrack>,
    /// The driver's actual future (rear axle), ego frame.
    pub future: Trajectory,
    pub kind: Kind,
    /// Index into [`AebSet::scenarios`] for TP samples, the sample's own index for FP.
    pub scenario: u32,
    /// Scenario time of "now" (s).
    pub time: f32,
}

/// Timing of one TP scenario, in scenario time (s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TpScenario {
    pub kind: Kind,
    pub collision_time: f32,
    pub expert_time: f32,
}

/// A TP set (samples grouped by scenario, in time order) or an FP set (`scenarios` empty).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AebSet {
    pub samples: Vec<Sample>,
    pub scenarios: Vec<TpScenario>,
}

/// SplitMix64: small, seedable, and identical on every platform.
struct Rng(u64);

impl Rng {
    fn new(seed: u64, stream: u64, index: u64) -> Self {
        let mut r = Rng(seed ^ stream.wrapping_mul(0xA076_1D64_78BD_642F));
        r.0 ^= index.wrapping_mul(0xE703_7ED1_A0B4_28DB);
        r.next();
        r
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    fn normal(&mut self) -> f64 {
        let u = self.unit().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (TAU * self.unit()).cos()
    }

    fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    fn sign(&mut self) -> f64 {
        if self.chance(0.5) { 1.0 } else { -1.0 }
    }

    fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[(self.next() % items.len() as u64) as usize]
    }

    fn ego_type(&mut self) -> VehicleType {
        let u = self.unit();
        if u < 0.55 {
            VehicleType::Car
        } else if u < 0.75 {
            VehicleType::Van
        } else if u < 0.9 {
            VehicleType::Truck
        } else {
            VehicleType::Bus
        }
    }
}

/// 0 before `a`, 1 after `b`, smooth in between.
fn smoothstep(t: f64, a: f64, b: f64) -> f64 {
    let x = ((t - a) / (b - a)).clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// The ego over a scenario: true poses and the measured signals per tick.
struct Ego {
    vehicle: VehicleType,
    poses: Vec<Pose>,
    speed: Vec<f32>,
    curvature: Vec<f32>,
    indicator: Vec<Indicator>,
}

/// A world obstacle: its box centre per tick (one pose: standing still).
struct Obstacle {
    length: f32,
    width: f32,
    poses: Vec<Pose>,
}

impl Obstacle {
    fn fixed(pose: Pose, length: f32, width: f32) -> Self {
        Self {
            length,
            width,
            poses: vec![pose],
        }
    }

    fn pose(&self, tick: usize) -> Pose {
        self.poses[tick.min(self.poses.len() - 1)]
    }

    fn world_box(&self, tick: usize) -> OrientedBox {
        let p = self.pose(tick);
        OrientedBox {
            x: p.x as f32,
            y: p.y as f32,
            heading: p.heading as f32,
            length: self.length,
            width: self.width,
        }
    }
}

/// Integrates a (speed, curvature) profile of time from the origin for `ticks` ticks.
fn drive(start: Pose, ticks: usize, profile: &dyn Fn(f64) -> (f64, f64)) -> Vec<Pose> {
    let mut poses = Vec::with_capacity(ticks);
    let mut p = start;
    for n in 0..ticks {
        poses.push(p);
        let (v, k) = profile(n as f64 * TICK_S);
        p = p.advance(v * TICK_S, k);
    }
    poses
}

fn simulate_ego(
    vehicle: VehicleType,
    ticks: usize,
    profile: &dyn Fn(f64) -> (f64, f64, Indicator),
    rng: &mut Rng,
) -> Ego {
    let poses = drive(Pose::default(), ticks, &|t| {
        let (v, k, _) = profile(t);
        (v, k)
    });
    let (mut speed, mut curvature, mut indicator) = (vec![], vec![], vec![]);
    for n in 0..ticks {
        let (v, k, ind) = profile(n as f64 * TICK_S);
        speed.push((v + SPEED_NOISE * rng.normal()).max(0.0) as f32);
        curvature.push((k + CURVATURE_NOISE * rng.normal()) as f32);
        indicator.push(ind);
    }
    Ego {
        vehicle,
        poses,
        speed,
        curvature,
        indicator,
    }
}

fn vehicle_size(v: VehicleType) -> (f32, f32) {
    let f = Footprint::of(v);
    (f.length, f.width)
}

fn ego_box(ego: &Ego, tick: usize) -> OrientedBox {
    let p = ego.poses[tick];
    Footprint::of(ego.vehicle).at(p.x as f32, p.y as f32, p.heading as f32)
}

/// World → ego frame of `origin`.
fn to_frame(origin: Pose, b: OrientedBox) -> OrientedBox {
    let (s, c) = origin.heading.sin_cos();
    let (dx, dy) = (f64::from(b.x) - origin.x, f64::from(b.y) - origin.y);
    let h = (f64::from(b.heading) - origin.heading + PI).rem_euclid(TAU) - PI;
    OrientedBox {
        x: (c * dx + s * dy) as f32,
        y: (-s * dx + c * dy) as f32,
        heading: h as f32,
        ..b
    }
}

/// The sample at tick `n0`; `None` when its history or horizon leaves the simulation.
fn sample_at(ego: &Ego, obstacles: &[Obstacle], n0: usize, kind: Kind) -> Option<Sample> {
    let first = n0.checked_sub((HISTORY_LEN - 1) * TICKS_PER_HISTORY)?;
    if n0 + STEPS * TICKS_PER_STEP >= ego.poses.len() {
        return None;
    }
    let mut history = History {
        vehicle_type: ego.vehicle,
        ..History::default()
    };
    for i in 0..HISTORY_LEN {
        let n = first + i * TICKS_PER_HISTORY;
        history.speed[i] = ego.speed[n];
        history.curvature[i] = ego.curvature[n];
        history.indicator[i] = ego.indicator[n];
    }
    let origin = ego.poses[n0];
    let mut future = [[0.0; 2]; STEPS];
    for (j, w) in future.iter_mut().enumerate() {
        let p = ego.poses[n0 + (j + 1) * TICKS_PER_STEP];
        let b = to_frame(
            origin,
            OrientedBox {
                x: p.x as f32,
                y: p.y as f32,
                ..OrientedBox::default()
            },
        );
        *w = [b.x, b.y];
    }
    let tracks = obstacles
        .iter()
        .take(MAX_OBS)
        .map(|o| {
            let mut t = [OrientedBox::default(); OBS_TIMES];
            for (j, b) in t.iter_mut().enumerate() {
                *b = to_frame(origin, o.world_box(n0 + j * TICKS_PER_STEP));
            }
            t
        })
        .collect();
    Some(Sample {
        history,
        obstacles: tracks,
        future,
        kind,
        scenario: 0,
        time: (n0 as f64 * TICK_S) as f32,
    })
}

/// Constant speed and curvature from the last history sample.
pub fn ctrv_of(history: &History) -> Trajectory {
    let mut t = [[0.0; 2]; STEPS];
    integrate(
        &[history.speed[HISTORY_LEN - 1]; STEPS],
        &[history.curvature[HISTORY_LEN - 1]; STEPS],
        &mut t,
    );
    t
}

/// First tick at which the true ego footprint overlaps an obstacle.
fn first_contact(ego: &Ego, obstacles: &[Obstacle]) -> Option<usize> {
    (0..ego.poses.len()).find(|&n| {
        let e = ego_box(ego, n);
        obstacles.iter().any(|o| boxes_overlap(&e, &o.world_box(n)))
    })
}

fn tp_world(kind: Kind, rng: &mut Rng) -> (Ego, Vec<Obstacle>) {
    const TICKS: usize = 2000;
    const T_HIT: f64 = 9.0;
    let vehicle = rng.ego_type();
    let fp = Footprint::of(vehicle);
    let front = f64::from(fp.length - fp.rear_overhang);
    let target_type = rng.pick(&[VehicleType::Car, VehicleType::Car, VehicleType::Van]);
    let (tl, tw) = vehicle_size(target_type);
    let (tl64, offset) = (f64::from(tl), rng.uniform(-0.5, 0.5) * f64::from(fp.width));
    match kind {
        Kind::CcrStationary | Kind::CcrMoving => {
            let (ve, vt) = if kind == Kind::CcrStationary {
                (rng.uniform(10.0, 50.0) / 3.6, 0.0)
            } else {
                (rng.uniform(30.0, 80.0) / 3.6, 20.0 / 3.6)
            };
            let ego = simulate_ego(vehicle, TICKS, &|_| (ve, 0.0, Indicator::Off), rng);
            let x0 = (ve - vt) * T_HIT + front + 0.5 * tl64;
            let start = Pose {
                x: x0,
                y: offset,
                heading: 0.0,
            };
            let target = Obstacle {
                length: tl,
                width: tw,
                poses: drive(start, TICKS, &|_| (vt, 0.0)),
            };
            (ego, vec![target])
        }
        Kind::CcrBraking => {
            let v = 50.0 / 3.6;
            let gap = rng.pick(&[12.0, 40.0]) + rng.uniform(-1.0, 1.0);
            let decel = rng.pick(&[2.0, 6.0]) + rng.uniform(-0.3, 0.3);
            let t_brake = 6.0;
            let ego = simulate_ego(vehicle, TICKS, &|_| (v, 0.0, Indicator::Off), rng);
            let start = Pose {
                x: gap + front + 0.5 * tl64,
                y: offset,
                heading: 0.0,
            };
            let poses = drive(start, TICKS, &|t| {
                ((v - decel * (t - t_brake).max(0.0)).max(0.0), 0.0)
            });
            let target = Obstacle {
                length: tl,
                width: tw,
                poses,
            };
            (ego, vec![target])
        }
        _ => {
            let ve = rng.uniform(20.0, 60.0) / 3.6;
            let ke = if rng.chance(0.6) {
                0.0
            } else {
                rng.uniform(-0.02, 0.02)
            };
            let vt = rng.uniform(10.0, 50.0) / 3.6;
            let ego = simulate_ego(vehicle, TICKS, &|_| (ve, ke, Indicator::Off), rng);
            let hit = ego_box(&ego, (T_HIT / TICK_S) as usize);
            let h = f64::from(hit.heading);
            let d = rng.uniform(-0.2, 0.5) * f64::from(fp.length);
            let (cx, cy) = (
                f64::from(hit.x) + d * h.cos(),
                f64::from(hit.y) + d * h.sin(),
            );
            // From the left the target drives towards the ego's right, and vice versa.
            let ht = h - rng.sign() * FRAC_PI_2;
            let start = Pose {
                x: cx - vt * T_HIT * ht.cos(),
                y: cy - vt * T_HIT * ht.sin(),
                heading: ht,
            };
            let target = Obstacle {
                length: tl,
                width: tw,
                poses: drive(start, TICKS, &|_| (vt, 0.0)),
            };
            (ego, vec![target])
        }
    }
}

/// The TP set: `scenarios` collision scenarios, kinds in turn, [`TP_TIMESTAMPS`] samples each.
/// `progress` advances by one per scenario. Scenarios are drawn on all available cores; each
/// has its own random stream, so the set does not depend on their number.
pub fn generate_tp(scenarios: usize, seed: u64, progress: Option<&ProgressBar>) -> AebSet {
    generate_tp_on(scenarios, seed, crate::par::cores(), progress)
}

fn generate_tp_on(
    scenarios: usize,
    seed: u64,
    threads: usize,
    progress: Option<&ProgressBar>,
) -> AebSet {
    let earliest = (HISTORY_LEN - 1) * TICKS_PER_HISTORY + TP_TIMESTAMPS * TICKS_PER_HISTORY;
    let drawn = par_map(scenarios, threads, progress, |i| {
        let kind = Kind::TP[i % Kind::TP.len()];
        let mut rng = Rng::new(seed, 1, i as u64);
        let (ego, obstacles, n_c) = loop {
            let (ego, obstacles) = tp_world(kind, &mut rng);
            match first_contact(&ego, &obstacles) {
                Some(n) if n > earliest + 10 => break (ego, obstacles, n),
                _ => continue,
            }
        };
        let collision_time = (n_c as f64 * TICK_S) as f32;
        let scenario = TpScenario {
            kind,
            collision_time,
            expert_time: collision_time - EXPERT_TTC_S,
        };
        let samples: Vec<Sample> = (0..TP_TIMESTAMPS)
            .map(|r| {
                let n0 = n_c - (TP_TIMESTAMPS - r) * TICKS_PER_HISTORY;
                let mut s =
                    sample_at(&ego, &obstacles, n0, kind).expect("TP horizon inside the run");
                s.scenario = i as u32;
                s
            })
            .collect();
        (scenario, samples)
    });
    let mut set = AebSet::default();
    for (scenario, samples) in drawn {
        set.scenarios.push(scenario);
        set.samples.extend(samples);
    }
    set
}

/// `draw(i)` for `i` in `0..n`, in index order, on up to `threads` scoped threads (each a
/// contiguous block of indices); `progress` advances by one per index.
fn par_map<T: Send>(
    n: usize,
    threads: usize,
    progress: Option<&ProgressBar>,
    draw: impl Fn(usize) -> T + Sync,
) -> Vec<T> {
    crate::par::par_blocks(n, threads, |range| {
        range
            .map(|i| {
                let v = draw(i);
                if let Some(pb) = progress {
                    pb.inc(1);
                }
                v
            })
            .collect()
    })
}

/// Ego behaviour and the timestamp window of one FP draw.
struct Behaviour {
    ego: Ego,
    /// Range of "now" (s).
    t0: (f64, f64),
}

/// Ticks simulated per FP draw.
const FP_TICKS: usize = 1600;
/// Share of the vehicle type's lateral-acceleration limit that an FP driver uses: the range
/// of the synthetic domains' driving styles (`lat_use`, 0.4 to 0.9).
const FP_LAT_USE: (f64, f64) = (0.5, 0.9);
/// Firmest braking an FP driver uses to slow for a turn (m/s²).
const FP_TURN_DECEL_MAX: f64 = 3.0;

/// Whether a noise-free (speed, curvature) profile stays within the vehicle type's limits:
/// |κ| within the turning circle, v²·|κ| within `lat_max` (m/s²) and |dκ/dt| within the
/// steering rate at every tick. FP drivers drive what the synthetic training domains drive; a
/// turn no such driver takes is no test of what an intent model predicts.
fn drivable(
    vehicle: VehicleType,
    lat_max: f64,
    profile: &dyn Fn(f64) -> (f64, f64, Indicator),
) -> bool {
    let lim = Limits::of(vehicle);
    let mut prev = profile(0.0).1;
    (0..FP_TICKS).all(|n| {
        let (v, k, _) = profile(n as f64 * TICK_S);
        let rate = (k - prev).abs() / TICK_S;
        prev = k;
        k.abs() <= lim.curvature_max + 1e-9
            && v * v * k.abs() <= lat_max + 1e-9
            && rate <= lim.curvature_rate_max + 1e-6
    })
}

/// One FP driver's behaviour of `kind`, or `None` when the draw is not drivable (the caller
/// draws again).
fn behaviour(kind: Kind, rng: &mut Rng) -> Option<Behaviour> {
    let vehicle = rng.ego_type();
    let big = matches!(vehicle, VehicleType::Truck | VehicleType::Bus);
    let lat_max = rng.uniform(FP_LAT_USE.0, FP_LAT_USE.1) * Limits::of(vehicle).lat_accel_max;
    let side = rng.sign();
    let turn_ind = if side > 0.0 {
        Indicator::Left
    } else {
        Indicator::Right
    };
    match kind {
        Kind::JunctionTurn | Kind::IndicatorTurn => {
            let junction = kind == Kind::JunctionTurn;
            let v0 = rng.uniform(7.0, 14.0);
            let vt = if junction {
                rng.uniform(3.5, 7.0)
            } else {
                rng.uniform(4.0, 8.0).min(v0 - 0.5)
            };
            let mut a = if junction {
                rng.uniform(1.5, 3.0)
            } else {
                rng.uniform(0.5, 2.0)
            };
            let r = if big {
                rng.uniform(12.0, 20.0)
            } else {
                rng.uniform(8.0, 15.0)
            };
            // The driver slows to a speed at which the turn is within the vehicle's limits.
            let vt = vt.min(0.95 * (lat_max * r).sqrt());
            let t_d = 5.0;
            let t_reach = t_d + (v0 - vt) / a;
            let mut t_s = if junction {
                t_reach + rng.uniform(-0.5, 0.3)
            } else {
                t_d + rng.uniform(1.5, 3.0)
            };
            if !junction && v0 - a * (t_s - t_d) > vt {
                // Still too fast where the turn starts: brake firmer, or turn later.
                a = (v0 - vt) / (t_s - t_d);
                if a > FP_TURN_DECEL_MAX {
                    a = FP_TURN_DECEL_MAX;
                    t_s = t_d + (v0 - vt) / a;
                }
            }
            let t_ind = if junction {
                t_d - rng.uniform(0.5, 2.0)
            } else {
                t_d - rng.uniform(0.0, 1.0)
            };
            // The curvature ramps in along a smoothstep, whose steepest slope is 1.5 / ramp:
            // no faster than the vehicle steers.
            let ramp = rng
                .uniform(0.8, 1.5)
                .max(1.02 * 1.5 / (r * Limits::of(vehicle).curvature_rate_max));
            let t_e = t_s + FRAC_PI_2 * r / vt;
            let profile = move |t: f64| {
                let mut v = (v0 - a * (t - t_d).max(0.0)).max(vt);
                if t > t_e {
                    v = (vt + 1.0 * (t - t_e)).min(v0);
                }
                let k = side / r
                    * smoothstep(t, t_s, t_s + ramp)
                    * (1.0 - smoothstep(t, t_e, t_e + ramp));
                let ind = if t >= t_ind && t < t_e + ramp {
                    turn_ind
                } else {
                    Indicator::Off
                };
                (v, k, ind)
            };
            if !drivable(vehicle, lat_max, &profile) {
                return None;
            }
            let ego = simulate_ego(vehicle, FP_TICKS, &profile, rng);
            let t0 = if junction {
                (t_s - 1.2, t_s + 0.6)
            } else {
                ((t_s - 1.5).max(t_ind + 0.3), t_s + 0.2)
            };
            Some(Behaviour { ego, t0 })
        }
        Kind::LaneChange => {
            let v0 = rng.uniform(8.0, 20.0);
            let a = if rng.chance(0.6) {
                0.0
            } else {
                rng.uniform(0.3, 1.5)
            };
            let d = 3.5 + rng.uniform(-0.3, 0.3);
            // The peak lateral acceleration of this lane change is 2π·d / dur², its peak
            // steering rate 4π²·d / (dur³·v²) at the lowest speed, 0.6·v0.
            let rate_max = Limits::of(vehicle).curvature_rate_max;
            let dur = rng
                .uniform(3.0, 5.0)
                .max((TAU * d / lat_max).sqrt())
                .max(1.02 * (TAU * TAU * d / (rate_max * (0.6 * v0).powi(2))).cbrt());
            let t_i = 5.0;
            let t_lc = t_i + rng.uniform(0.5, 2.0);
            let profile = move |t: f64| {
                let v = (v0 - a * (t - t_i).max(0.0)).max(0.6 * v0);
                let tau = (t - t_lc) / dur;
                let k = if (0.0..=1.0).contains(&tau) {
                    side * TAU * d / (dur * dur * v * v) * (TAU * tau).sin()
                } else {
                    0.0
                };
                let ind = if t >= t_i && t < t_lc + dur {
                    turn_ind
                } else {
                    Indicator::Off
                };
                (v, k, ind)
            };
            if !drivable(vehicle, lat_max, &profile) {
                return None;
            }
            let ego = simulate_ego(vehicle, FP_TICKS, &profile, rng);
            Some(Behaviour {
                ego,
                t0: (t_lc - 0.3, t_lc + 0.6 * dur),
            })
        }
        Kind::QueueStop => {
            let v0 = rng.uniform(6.0, 16.0);
            let a = rng.uniform(1.5, 4.0);
            let t_d = 5.0;
            let t_stop = t_d + v0 / a;
            let profile =
                move |t: f64| ((v0 - a * (t - t_d).max(0.0)).max(0.0), 0.0, Indicator::Off);
            let ego = simulate_ego(vehicle, FP_TICKS, &profile, rng);
            Some(Behaviour {
                ego,
                t0: (t_d + 0.2, t_stop - 0.3),
            })
        }
        _ => {
            let v0 = rng.uniform(8.0, 20.0);
            let r_min = (v0 * v0 / lat_max).max(25.0);
            let r = rng.uniform(r_min, 150.0_f64.max(1.5 * r_min));
            let a = rng.uniform(0.0, 1.0);
            let entry = rng.chance(0.5);
            let t_c = 5.0;
            let ramp = rng.uniform(1.5, 3.0);
            let profile = move |t: f64| {
                let s = smoothstep(t, t_c, t_c + ramp);
                let k = side / r * if entry { s } else { 1.0 - s };
                let v = if entry {
                    (v0 - a * (t - t_c + 1.0).clamp(0.0, 2.0)).max(5.0)
                } else {
                    v0
                };
                (v, k, Indicator::Off)
            };
            if !drivable(vehicle, lat_max, &profile) {
                return None;
            }
            let ego = simulate_ego(vehicle, FP_TICKS, &profile, rng);
            Some(Behaviour {
                ego,
                t0: (t_c - 0.3, t_c + 0.6 * ramp),
            })
        }
    }
}

/// A world obstacle standing where a sample's CTRV path is at `tau` s (ego frame of "now"
/// `origin`), its rear at the ego's front bumper.
fn on_path(
    origin: Pose,
    ctrv: &Trajectory,
    fp: &Footprint,
    tau: f64,
    size: (f32, f32),
    across: bool,
    lateral: f64,
) -> Obstacle {
    let poses = super::collision::waypoint_poses(ctrv);
    let j = ((tau / 0.2).round() as usize).clamp(1, STEPS);
    let [x, y, h] = poses[j].map(f64::from);
    let depth = if across { size.1 } else { size.0 };
    let ahead = f64::from(fp.length - fp.rear_overhang) + 0.5 * f64::from(depth);
    let (lx, ly) = (
        x + ahead * h.cos() - lateral * h.sin(),
        y + ahead * h.sin() + lateral * h.cos(),
    );
    let (s, c) = origin.heading.sin_cos();
    let heading = origin.heading + h + if across { FRAC_PI_2 } else { 0.0 };
    Obstacle::fixed(
        Pose {
            x: origin.x + c * lx - s * ly,
            y: origin.y + s * lx + c * ly,
            heading,
        },
        size.0,
        size.1,
    )
}

/// Whether the true footprint keeps `FP_MARGIN_M` from every obstacle from `n0` on.
fn truth_clear(ego: &Ego, obstacles: &[Obstacle], n0: usize) -> bool {
    let end = (n0 + FP_CLEAR_TICKS).min(ego.poses.len());
    (n0..end).all(|n| {
        let e = ego_box(ego, n);
        obstacles
            .iter()
            .all(|o| !boxes_overlap(&e, &o.world_box(n).inflated(FP_MARGIN_M)))
    })
}

fn fp_draw(kind: Kind, rng: &mut Rng) -> Option<Sample> {
    let b = behaviour(kind, rng)?;
    let ego = b.ego;
    let fp = Footprint::of(ego.vehicle);
    let n0 = (rng.uniform(b.t0.0, b.t0.1) / TICK_S).round() as usize;
    let bare = sample_at(&ego, &[], n0, kind)?;
    if bare.history.speed[HISTORY_LEN - 1] < 1.0 {
        return None;
    }
    let ctrv = ctrv_of(&bare.history);
    let origin = ego.poses[n0];
    let car = |rng: &mut Rng| {
        vehicle_size(rng.pick(&[VehicleType::Car, VehicleType::Car, VehicleType::Van]))
    };
    let mut obstacles = match kind {
        Kind::JunctionTurn => {
            let size = car(rng);
            let tau = rng.uniform(0.8, 2.0);
            vec![on_path(
                origin,
                &ctrv,
                &fp,
                tau,
                size,
                false,
                rng.uniform(-0.5, 0.5),
            )]
        }
        Kind::IndicatorTurn => {
            let size = (rng.uniform(14.0, 24.0) as f32, rng.uniform(0.3, 0.6) as f32);
            let tau = rng.uniform(1.0, 2.0);
            vec![on_path(origin, &ctrv, &fp, tau, size, true, 0.0)]
        }
        Kind::CurveRoadside => {
            let size = match rng.next() % 3 {
                0 => {
                    let d = rng.uniform(0.3, 0.6) as f32;
                    (d, d)
                }
                1 => car(rng),
                _ => (rng.uniform(6.0, 15.0) as f32, 0.3),
            };
            let tau = rng.uniform(1.0, 2.0);
            vec![on_path(
                origin,
                &ctrv,
                &fp,
                tau,
                size,
                false,
                rng.uniform(-0.6, 0.6),
            )]
        }
        Kind::LaneChange => {
            // Stopped in the original lane (the line y = 0 the ego drove along before).
            let (l, w) =
                vehicle_size(rng.pick(&[VehicleType::Car, VehicleType::Van, VehicleType::Truck]));
            let ahead = rng.uniform(0.5, 2.0) * f64::from(bare.history.speed[HISTORY_LEN - 1]);
            let x = origin.x + f64::from(fp.length - fp.rear_overhang) + ahead + 0.5 * f64::from(l);
            let pose = Pose {
                x,
                y: rng.uniform(-0.3, 0.3),
                heading: rng.uniform(-0.03, 0.03),
            };
            vec![Obstacle::fixed(pose, l, w)]
        }
        _ => {
            // A queue standing `gap` m ahead of where the ego will stop.
            let stop =
                ego.poses.last().map_or(0.0, |p| p.x) + f64::from(fp.length - fp.rear_overhang);
            let mut x = stop + rng.uniform(1.5, 4.0);
            let mut q = vec![];
            for _ in 0..1 + rng.next() % 3 {
                let (l, w) = vehicle_size(rng.pick(&[
                    VehicleType::Car,
                    VehicleType::Car,
                    VehicleType::Van,
                    VehicleType::Truck,
                ]));
                let c = x + 0.5 * f64::from(l);
                q.push(Obstacle::fixed(
                    Pose {
                        x: c,
                        y: rng.uniform(-0.3, 0.3),
                        heading: rng.uniform(-0.03, 0.03),
                    },
                    l,
                    w,
                ));
                x = c + 0.5 * f64::from(l) + rng.uniform(1.5, 3.0);
            }
            q
        }
    };
    if !truth_clear(&ego, &obstacles, n0) {
        return None;
    }
    let s = sample_at(&ego, &obstacles, n0, kind)?;
    if !trajectory_collides(&ctrv, &fp, &s.obstacles) {
        return None;
    }
    // Clutter: parked cars beside the true path, kept only where they leave it clear.
    for _ in 0..rng.next() % 3 {
        if obstacles.len() >= MAX_OBS {
            break;
        }
        let n = n0 + (rng.uniform(0.5, 4.0) / TICK_S) as usize;
        let Some(p) = ego.poses.get(n) else { break };
        let lat = rng.sign() * rng.uniform(2.8, 4.5);
        let (l, w) = car(rng);
        let o = Obstacle::fixed(
            Pose {
                x: p.x - lat * p.heading.sin(),
                y: p.y + lat * p.heading.cos(),
                heading: p.heading,
            },
            l,
            w,
        );
        if truth_clear(&ego, std::slice::from_ref(&o), n0) {
            obstacles.push(o);
        }
    }
    sample_at(&ego, &obstacles, n0, kind)
}

/// The FP set: `samples` non-collision samples, kinds in turn. `progress` advances by one per
/// sample. Samples are drawn on all available cores; each has its own random stream, so the
/// set does not depend on their number.
pub fn generate_fp(samples: usize, seed: u64, progress: Option<&ProgressBar>) -> AebSet {
    generate_fp_on(samples, seed, crate::par::cores(), progress)
}

fn generate_fp_on(
    samples: usize,
    seed: u64,
    threads: usize,
    progress: Option<&ProgressBar>,
) -> AebSet {
    let samples = par_map(samples, threads, progress, |i| {
        let kind = Kind::FP[i % Kind::FP.len()];
        let mut rng = Rng::new(seed, 2, i as u64);
        let mut s = loop {
            if let Some(s) = fp_draw(kind, &mut rng) {
                break s;
            }
        };
        s.scenario = i as u32;
        s
    });
    AebSet {
        samples,
        scenarios: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn par_map_keeps_index_order_on_any_thread_count() {
        for n in [0, 1, 5, 17] {
            let want: Vec<usize> = (0..n).map(|i| i * i).collect();
            for threads in [1, 2, 3, 4, 7, 40] {
                let pb = ProgressBar::hidden();
                assert_eq!(
                    par_map(n, threads, Some(&pb), |i| i * i),
                    want,
                    "{n} on {threads}"
                );
                assert_eq!(pb.position(), n as u64, "one tick per index");
            }
        }
    }

    #[test]
    fn sets_do_not_depend_on_the_thread_count() {
        let (tp, fp) = (
            generate_tp_on(5, 11, 1, None),
            generate_fp_on(12, 11, 1, None),
        );
        for threads in [2, 3, 5] {
            assert_eq!(generate_tp_on(5, 11, threads, None), tp, "TP on {threads}");
            assert_eq!(generate_fp_on(12, 11, threads, None), fp, "FP on {threads}");
        }
    }

    #[test]
    fn tp_truth_collides_and_expert_time_is_set() {
        let set = generate_tp(8, 3, None);
        assert_eq!(set.scenarios.len(), 8);
        assert_eq!(set.samples.len(), 8 * TP_TIMESTAMPS);
        for s in &set.samples {
            let sc = set.scenarios[s.scenario as usize];
            let ttc = sc.collision_time - s.time;
            assert!(ttc > 0.05 && ttc < 4.05, "{ttc}");
            let fp = Footprint::of(s.history.vehicle_type);
            let hit = super::super::collision::first_collision_time(&s.future, &fp, &s.obstacles);
            if ttc < 1.95 {
                let t = hit.expect("the true future collides within the horizon");
                assert!((t - ttc).abs() < 0.06, "{t} vs {ttc}");
            }
            if ttc > 2.1 {
                assert!(hit.is_none(), "not yet within the horizon at ttc {ttc}");
            }
        }
    }

    /// Every FP driver stays within its vehicle type's turning circle, lateral-acceleration
    /// limit and steering rate, measured on the true poses (curvature: heading change over
    /// distance per tick), not on the profile that made them.
    #[test]
    fn fp_drivers_stay_within_their_vehicle_limits() {
        for kind in Kind::FP {
            let mut rng = Rng::new(7, 2, kind.code() as u64);
            let mut drawn = 0;
            while drawn < 60 {
                let Some(b) = behaviour(kind, &mut rng) else {
                    continue;
                };
                drawn += 1;
                let lim = Limits::of(b.ego.vehicle);
                // (speed, curvature) per tick.
                let sk: Vec<(f64, f64)> = b
                    .ego
                    .poses
                    .windows(2)
                    .map(|w| {
                        let ds = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
                        let dh = w[1].heading - w[0].heading;
                        (ds / TICK_S, if ds > 1e-9 { dh / ds } else { 0.0 })
                    })
                    .collect();
                let lat = sk.iter().map(|(v, k)| v * v * k.abs()).fold(0.0, f64::max);
                let kmax = sk.iter().map(|(_, k)| k.abs()).fold(0.0, f64::max);
                let rate = sk
                    .windows(2)
                    .map(|w| (w[1].1 - w[0].1).abs() / TICK_S)
                    .fold(0.0, f64::max);
                let what = format!("{} {:?}", kind.name(), b.ego.vehicle);
                assert!(lat <= lim.lat_accel_max * 1.01, "{what}: {lat:.2} m/s²");
                assert!(kmax <= lim.curvature_max * 1.01, "{what}: κ {kmax:.3}");
                assert!(
                    rate <= lim.curvature_rate_max * 1.01,
                    "{what}: dκ/dt {rate:.3} (limit {})",
                    lim.curvature_rate_max
                );
            }
        }
    }

    #[test]
    fn fp_truth_is_clear_and_ctrv_collides() {
        let set = generate_fp(20, 5, None);
        for s in &set.samples {
            let fp = Footprint::of(s.history.vehicle_type);
            assert!(
                !trajectory_collides(&s.future, &fp, &s.obstacles),
                "{:?}",
                s.kind
            );
            assert!(trajectory_collides(&ctrv_of(&s.history), &fp, &s.obstacles));
            assert!(!s.obstacles.is_empty() && s.obstacles.len() <= MAX_OBS);
        }
    }
}
