//! Synthetic driving: the signals NGSIM lacks (turn indicator, four vehicle types) and
//! behaviours whose future is ambiguous given the history.
//!
//! # How a dataset is made
//! A domain ([`domains`]) is a driving style. Each *episode* (12–20 s) draws a vehicle type
//! from the domain's mix, a behaviour ([`Behaviour`]) and its random parameters, and
//! simulates the vehicle at 50 Hz: a behaviour plan (cruise, IDM car following behind a lead
//! that brakes, stop-and-go, a minimum-jerk lane change, a junction turn, a roundabout, a
//! stop) commands acceleration and curvature; [`vehicle::step`] applies them within the
//! type's [`Limits`] (speed, acceleration, braking, jerk, lateral acceleration, turning
//! circle, steering rate) and integrates the pose with [`Pose::advance`]. The episode is
//! sampled at 10 Hz and three windows are cut from it at random "now" instants: history =
//! speed, curvature and indicator of the 12 samples up to "now" (with sensor noise, see
//! [`Noise`]), future = the true positions at 0.2 … 2.0 s in the ego frame of "now".
//!
//! Because "now" falls anywhere in the episode, many windows end just before a manoeuvre: a
//! lane change that starts after "now" (signalled or not), an indicator that is already on
//! while the turn or its stop is still ahead, a lead vehicle that is about to brake. The
//! same history thus has several futures.
//!
//! # Determinism
//! Episode `i` of domain `d` with seed `s` draws from its own PCG stream seeded from
//! `(s, d, i)`, so a dataset depends only on (domain, seed, samples) and its first windows do
//! not change when more samples are asked for.
//!
//! [`Pose::advance`]: crate::kinematics::Pose::advance

mod domain;
pub mod plan;
pub mod vehicle;

pub use domain::{Domain, Noise, domain, domains};
pub use vehicle::Limits;

use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64Mcg;

use super::ngsim::to_ego;
use super::{Behaviour, DataError, Dataset};
use crate::kinematics::Pose;
use crate::types::{HISTORY_LEN, History, Indicator, STEPS, Trajectory, VehicleType};
use plan::{Plan, Style};
use vehicle::State;

/// Simulation sub-steps per 10 Hz sample (50 Hz).
pub const SUBSTEPS: usize = 5;
/// Simulation step, s.
pub const SIM_DT: f64 = 0.1 / SUBSTEPS as f64;
/// Windows cut from one episode.
pub const WINDOWS_PER_EPISODE: usize = 3;

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    /// Windows to produce.
    pub samples: usize,
    pub seed: u64,
    /// Multiplies every history noise level (0: exact history).
    pub noise_scale: f64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        Self {
            samples: 1000,
            seed: 0,
            noise_scale: 1.0,
        }
    }
}

/// One 10 Hz sample of a simulated episode (true values, no noise).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    pub pose: Pose,
    pub v: f64,
    pub a: f64,
    pub kappa: f64,
    pub indicator: Indicator,
    pub label: Behaviour,
}

/// A simulated episode at 10 Hz.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub vehicle_type: VehicleType,
    pub behaviour: Behaviour,
    pub samples: Vec<Sample>,
}

/// The random stream of episode `index` of `domain` under `seed`.
pub fn episode_rng(seed: u64, domain: &str, index: u64) -> Pcg64Mcg {
    // FNV-1a of the name, then a SplitMix64 finaliser over the three parts.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in domain.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
    }
    let mut z = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(h)
        .rotate_left(17)
        .wrapping_add(index.wrapping_mul(0xd1b5_4a32_d192_ed03));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    Pcg64Mcg::seed_from_u64(z ^ (z >> 31))
}

fn pick<T: Copy>(rng: &mut Pcg64Mcg, items: &[(T, f64)]) -> Option<T> {
    let total: f64 = items.iter().map(|(_, w)| w.max(0.0)).sum();
    if total <= 0.0 {
        return None;
    }
    let mut x = rng.random_range(0.0..total);
    for &(item, w) in items {
        if x < w.max(0.0) {
            return Some(item);
        }
        x -= w.max(0.0);
    }
    items.last().map(|&(i, _)| i)
}

/// Simulates one episode of `domain` (the vehicle type, behaviour and duration are drawn
/// from `rng`).
pub fn simulate_episode(domain: &Domain, rng: &mut Pcg64Mcg) -> Result<Episode, DataError> {
    let types: Vec<(VehicleType, f64)> = VehicleType::ALL
        .iter()
        .copied()
        .zip(domain.vehicle_mix)
        .collect();
    let vehicle_type = pick(rng, &types).ok_or_else(|| {
        DataError::Invalid(format!(
            "domain {}: vehicle mix has no positive weight",
            domain.name
        ))
    })?;
    let behaviour = pick(rng, &domain.behaviour_mix).ok_or_else(|| {
        DataError::Invalid(format!(
            "domain {}: behaviour mix has no positive weight",
            domain.name
        ))
    })?;
    let lim = Limits::of(vehicle_type);
    let (b_lo, b_hi) = domain.brake;
    let style = Style {
        lim,
        accel: domain.accel_use * lim.accel_max,
        brake: rng
            .random_range(b_lo..b_hi.max(b_lo + 1e-3))
            .min(0.8 * lim.decel_max),
        lat: domain.lat_use * lim.lat_accel_max,
    };
    let (mut plan, v0) = Plan::new(behaviour, domain, &style, rng);
    let duration = rng.random_range(12.0..20.0_f64);
    let n = (duration * 10.0).round() as usize + 1;
    let mut st = State {
        v: v0.clamp(0.0, lim.speed_max),
        ..State::default()
    };
    // Start on the road's curvature so the first samples do not show a steering transient.
    let first = plan.command(0.0, &st, SIM_DT, &style, rng);
    st.kappa = first
        .kappa
        .clamp(-lim.curvature_limit(st.v), lim.curvature_limit(st.v));
    let mut samples = Vec::with_capacity(n);
    let mut cmd = first;
    samples.push(Sample {
        pose: st.pose,
        v: st.v,
        a: st.a,
        kappa: st.kappa,
        indicator: cmd.indicator,
        label: cmd.label,
    });
    for k in 1..n {
        for j in 0..SUBSTEPS {
            let t = ((k - 1) * SUBSTEPS + j) as f64 * SIM_DT;
            cmd = plan.command(t, &st, SIM_DT, &style, rng);
            vehicle::step(&mut st, &lim, cmd.accel, cmd.kappa, SIM_DT);
        }
        samples.push(Sample {
            pose: st.pose,
            v: st.v,
            a: st.a,
            kappa: st.kappa,
            indicator: cmd.indicator,
            label: cmd.label,
        });
    }
    Ok(Episode {
        vehicle_type,
        behaviour,
        samples,
    })
}

/// The window of `ep` whose "now" is sample `now` (needs `now ≥ 11` and `now + 20 <
/// len`): noisy history, true ego-frame future, and its behaviour label.
pub fn window(
    ep: &Episode,
    now: usize,
    noise: &Noise,
    scale: f64,
    rng: &mut Pcg64Mcg,
) -> (History, Trajectory, Behaviour) {
    let s0 = now + 1 - HISTORY_LEN;
    let mut gauss = || -> f64 { rng.sample::<f64, _>(StandardNormal) };
    let bias = scale * noise.yaw_rate_bias * gauss();
    let mut history = History {
        vehicle_type: ep.vehicle_type,
        ..History::default()
    };
    for i in 0..HISTORY_LEN {
        let s = &ep.samples[s0 + i];
        let v_noise = scale * (noise.speed_abs + noise.speed_rel * s.v) * gauss();
        // A wheel-speed sensor reads exactly 0 at a standstill.
        history.speed[i] = if s.v < 0.01 {
            0.0
        } else {
            (s.v + v_noise).max(0.0) as f32
        };
        let v_eff = s.v.max(2.0);
        let k_noise = scale * (noise.curvature_abs * gauss() + noise.yaw_rate * gauss() / v_eff)
            + bias / v_eff;
        history.curvature[i] = (s.kappa + k_noise) as f32;
        history.indicator[i] = s.indicator;
    }
    let o = ep.samples[now].pose;
    let future: Trajectory = std::array::from_fn(|j| {
        let p = ep.samples[now + 2 * (j + 1)].pose;
        to_ego(o.x, o.y, o.heading, p.x, p.y)
    });
    let label = ep.samples[now + 1..=now + 2 * STEPS]
        .iter()
        .map(|s| s.label)
        .find(|&l| l != Behaviour::Cruise)
        .unwrap_or(ep.samples[now].label);
    (history, future, label)
}

/// `opts.samples` windows of `domain`.
pub fn generate(domain: &Domain, opts: &SynthOptions) -> Result<Dataset, DataError> {
    generate_with_progress(domain, opts, |_| {})
}

/// Like [`generate`], calling `progress` with the number of windows made so far.
pub fn generate_with_progress(
    domain: &Domain,
    opts: &SynthOptions,
    mut progress: impl FnMut(usize),
) -> Result<Dataset, DataError> {
    if !(opts.noise_scale.is_finite() && opts.noise_scale >= 0.0) {
        return Err(DataError::Invalid(format!(
            "noise scale must be a non-negative number, not {}",
            opts.noise_scale
        )));
    }
    let mut ds = Dataset::new(domain.name.clone());
    let mut index = 0u64;
    while ds.len() < opts.samples {
        let mut rng = episode_rng(opts.seed, &domain.name, index);
        let ep = simulate_episode(domain, &mut rng)?;
        let first = HISTORY_LEN - 1;
        let last = ep.samples.len() - 1 - 2 * STEPS;
        let mut nows: Vec<usize> = Vec::with_capacity(WINDOWS_PER_EPISODE);
        let want = WINDOWS_PER_EPISODE
            .min(opts.samples - ds.len())
            .min(last + 1 - first);
        while nows.len() < want {
            let k = rng.random_range(first..=last);
            if !nows.contains(&k) {
                nows.push(k);
            }
        }
        nows.sort_unstable();
        for now in nows {
            let (h, f, label) = window(&ep, now, &domain.noise, opts.noise_scale, &mut rng);
            ds.push(&h, &f, index as i64, label);
        }
        progress(ds.len());
        index += 1;
    }
    Ok(ds)
}
