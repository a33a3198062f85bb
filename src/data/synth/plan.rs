//! Behaviour plans: small state machines that turn the vehicle state into an acceleration,
//! a curvature, an indicator and a label at every simulation step.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use super::domain::Domain;
use super::vehicle::{Limits, State};
use crate::data::Behaviour;
use crate::types::Indicator;

/// What a plan asks of the vehicle for the next step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    pub accel: f64,
    pub kappa: f64,
    pub indicator: Indicator,
    pub label: Behaviour,
}

/// Gentle road bends: κ(s) = amp · sin(2π s / λ + φ).
#[derive(Clone, Copy, Debug)]
struct Road {
    amp: f64,
    wavelength: f64,
    phase: f64,
}

impl Road {
    fn new(rng: &mut Pcg64Mcg, scale: f64) -> Self {
        Self {
            amp: scale * rng.random_range(-1.0..1.0),
            wavelength: rng.random_range(150.0..600.0),
            phase: rng.random_range(0.0..TAU),
        }
    }

    fn kappa(&self, s: f64) -> f64 {
        self.amp * (TAU * s / self.wavelength + self.phase).sin()
    }
}

/// Shared per-episode driving parameters.
#[derive(Clone, Copy, Debug)]
pub struct Style {
    pub lim: Limits,
    /// Acceleration used to speed up, m/s².
    pub accel: f64,
    /// Deceleration used to slow down, m/s².
    pub brake: f64,
    /// Lateral acceleration used in turns, m/s².
    pub lat: f64,
}

/// Proportional speed tracking within the style's acceleration and braking.
fn track(v: f64, target: f64, style: &Style) -> f64 {
    (0.8 * (target - v)).clamp(-style.brake, style.accel)
}

/// The deceleration that brings speed `v` to `goal` within `d` metres (0 if not slower).
fn required_decel(v: f64, goal: f64, d: f64) -> f64 {
    if v <= goal {
        0.0
    } else {
        (v * v - goal * goal) / (2.0 * d.max(0.1))
    }
}

/// Heading still turned while the curvature winds down from `kappa` to 0 at the steering
/// rate: the plan leaves an arc this early so the turn ends on its target heading.
fn wind_down(kappa: f64, v: f64, lim: &Limits) -> f64 {
    kappa * kappa * v / (2.0 * lim.curvature_rate_max)
}

fn signal(on: bool, left: bool) -> Indicator {
    match (on, left) {
        (false, _) => Indicator::Off,
        (true, true) => Indicator::Left,
        (true, false) => Indicator::Right,
    }
}

/// A plan for one episode.
#[derive(Clone, Debug)]
pub enum Plan {
    Cruise(Cruise),
    Follow(Follow),
    LaneChange(LaneChange),
    Turn(Turn),
    Roundabout(Roundabout),
    Stop(Stop),
}

impl Plan {
    /// A plan for `behaviour` with random parameters, and the initial speed.
    pub fn new(behaviour: Behaviour, d: &Domain, style: &Style, rng: &mut Pcg64Mcg) -> (Self, f64) {
        let lim = &style.lim;
        let (lo, hi) = d.cruise_speed;
        let v_set = rng.random_range(lo..hi).min(lim.speed_max * 0.95);
        let road = Road::new(rng, d.road_curvature);
        match behaviour {
            Behaviour::Follow | Behaviour::StopAndGo => {
                let stop_and_go = behaviour == Behaviour::StopAndGo;
                let v_des = if stop_and_go { v_set.min(14.0) } else { v_set };
                let headway = rng.random_range(d.headway.0..d.headway.1);
                let lead_v = if stop_and_go {
                    rng.random_range(0.0..v_des)
                } else {
                    v_des * rng.random_range(0.7..1.0)
                };
                let gap = 2.0 + lead_v * headway * rng.random_range(0.8..1.4);
                let f = Follow {
                    stop_and_go,
                    v_des,
                    headway,
                    min_gap: rng.random_range(1.5..3.0),
                    lead_s: gap + 5.0,
                    lead_v,
                    lead_target: lead_v,
                    lead_rate: 1.0,
                    next_event: rng.random_range(0.5..4.0),
                    lead_brake_max: d.lead_brake_max,
                    road,
                };
                (Plan::Follow(f), lead_v)
            }
            Behaviour::LaneChangeLeft | Behaviour::LaneChangeRight => {
                let signalled = rng.random_bool(d.lane_change_signal);
                let lc = LaneChange {
                    left: behaviour == Behaviour::LaneChangeLeft,
                    v_set,
                    v_gain: if d.accel_use > 0.8 {
                        rng.random_range(0.0..3.0)
                    } else {
                        0.0
                    },
                    t_start: rng.random_range(1.0..10.0),
                    duration: rng.random_range(d.lane_change_time.0..d.lane_change_time.1)
                        * if lim.curvature_max < 0.12 { 1.2 } else { 1.0 },
                    width: rng.random_range(3.2..3.8),
                    lead: if signalled {
                        rng.random_range(d.indicator_lead.0..d.indicator_lead.1)
                    } else {
                        0.0
                    },
                    signalled,
                    road,
                };
                (Plan::LaneChange(lc), v_set)
            }
            Behaviour::TurnLeft | Behaviour::TurnRight => {
                let left = behaviour == Behaviour::TurnLeft;
                let v0 = v_set.min(15.0);
                let r_min = 1.15 / lim.curvature_max;
                let radius = if left {
                    rng.random_range(10.0..22.0_f64)
                } else {
                    rng.random_range(6.0..13.0_f64)
                }
                .max(r_min);
                let v_turn = (style.lat * radius)
                    .sqrt()
                    .min(v0)
                    .min(rng.random_range(3.5..8.0));
                let t = Turn {
                    left,
                    v0,
                    s_turn: v0 * rng.random_range(3.0..9.0),
                    radius,
                    v_turn,
                    angle: FRAC_PI_2 * rng.random_range(0.8..1.1),
                    signal_dist: v0 * rng.random_range(3.0..6.0),
                    signalled: rng.random_bool(d.turn_signal),
                    stop_first: rng.random_bool(d.stop_before_turn),
                    wait: rng.random_range(0.5..4.0),
                    v_exit: rng.random_range(lo..hi).min(14.0).min(lim.speed_max * 0.9),
                    phase: TurnPhase::Approach { braking: false },
                };
                (Plan::Turn(t), v0)
            }
            Behaviour::Roundabout => {
                let v0 = v_set.min(16.0);
                let r_min = 1.15 / lim.curvature_max;
                let r_circ = rng.random_range(12.0..25.0_f64).max(r_min);
                let r_side = rng.random_range(12.0..20.0_f64).max(r_min);
                let v_rb = (style.lat * r_circ.min(r_side))
                    .sqrt()
                    .min(v0)
                    .min(rng.random_range(5.0..8.0));
                // Net heading change: first exit (−90°), straight on, left (+90°), U-turn.
                let exit = match rng.random_range(0.0..1.0) {
                    x if x < 0.25 => -FRAC_PI_2,
                    x if x < 0.65 => 0.0,
                    x if x < 0.9 => FRAC_PI_2,
                    _ => PI,
                };
                let side = rng.random_range(0.7..1.0);
                let r = Roundabout {
                    v0,
                    s_entry: v0 * rng.random_range(2.5..7.0),
                    v_rb,
                    r_side,
                    r_circ,
                    side_angle: side,
                    circ_angle: exit + 2.0 * side,
                    long_way: exit > 0.5,
                    signalled: rng.random_bool(d.turn_signal),
                    v_exit: rng.random_range(lo..hi).min(14.0).min(lim.speed_max * 0.9),
                    phase: RoundaboutPhase::Approach { braking: false },
                };
                (Plan::Roundabout(r), v0)
            }
            Behaviour::Stop => {
                let v0 = v_set.min(17.0);
                let s = Stop {
                    v0,
                    s_stop: v0 * rng.random_range(3.0..9.0),
                    wait: rng.random_range(1.0..6.0),
                    go: rng.random_bool(0.7),
                    v_go: rng.random_range(lo..hi).min(lim.speed_max * 0.9),
                    phase: StopPhase::Approach { braking: false },
                    road,
                };
                (Plan::Stop(s), v0)
            }
            Behaviour::Cruise | Behaviour::Unlabelled => {
                let c = Cruise {
                    v_set,
                    wobble: rng.random_range(0.0..1.5),
                    period: rng.random_range(6.0..20.0),
                    phase: rng.random_range(0.0..TAU),
                    road,
                };
                (Plan::Cruise(c), v_set)
            }
        }
    }

    /// The command for the step from time `t` (s since the episode start), with `st` the
    /// current state and `dt` the step.
    pub fn command(
        &mut self,
        t: f64,
        st: &State,
        dt: f64,
        style: &Style,
        rng: &mut Pcg64Mcg,
    ) -> Command {
        match self {
            Plan::Cruise(p) => p.command(t, st, style),
            Plan::Follow(p) => p.command(t, st, dt, style, rng),
            Plan::LaneChange(p) => p.command(t, st, style),
            Plan::Turn(p) => p.command(t, st, style),
            Plan::Roundabout(p) => p.command(st, style),
            Plan::Stop(p) => p.command(t, st, style),
        }
    }
}

/// Free driving near a set speed that drifts slowly.
#[derive(Clone, Debug)]
pub struct Cruise {
    v_set: f64,
    wobble: f64,
    period: f64,
    phase: f64,
    road: Road,
}

impl Cruise {
    fn command(&self, t: f64, st: &State, style: &Style) -> Command {
        let target = self.v_set + self.wobble * (TAU * t / self.period + self.phase).sin();
        Command {
            accel: track(st.v, target, style),
            kappa: self.road.kappa(st.s),
            indicator: Indicator::Off,
            label: Behaviour::Cruise,
        }
    }
}

/// Car following (IDM) behind a lead vehicle that changes speed, sometimes braking hard; in
/// stop-and-go mode the lead stops and starts again.
#[derive(Clone, Debug)]
pub struct Follow {
    stop_and_go: bool,
    v_des: f64,
    headway: f64,
    min_gap: f64,
    /// Lead vehicle's rear, as path distance.
    lead_s: f64,
    lead_v: f64,
    lead_target: f64,
    /// Lead's acceleration magnitude toward its target, m/s².
    lead_rate: f64,
    next_event: f64,
    lead_brake_max: f64,
    road: Road,
}

impl Follow {
    fn command(
        &mut self,
        t: f64,
        st: &State,
        dt: f64,
        style: &Style,
        rng: &mut Pcg64Mcg,
    ) -> Command {
        if t >= self.next_event {
            if self.stop_and_go {
                if self.lead_target > 0.0 {
                    self.lead_target = 0.0;
                    self.lead_rate = rng.random_range(1.0..3.0);
                    self.next_event = t + rng.random_range(3.0..7.0);
                } else {
                    self.lead_target = rng.random_range(3.0..self.v_des.max(3.5));
                    self.lead_rate = rng.random_range(0.8..2.0);
                    self.next_event = t + rng.random_range(3.0..7.0);
                }
            } else {
                let hard = rng.random_bool(0.3);
                self.lead_target =
                    self.v_des * rng.random_range(if hard { 0.2 } else { 0.6 }..1.05);
                self.lead_rate = if hard && self.lead_target < self.lead_v {
                    rng.random_range(2.5..self.lead_brake_max.max(2.6))
                } else {
                    rng.random_range(0.5..2.0)
                };
                self.next_event = t + rng.random_range(2.0..6.0);
            }
        }
        let dv = (self.lead_target - self.lead_v).clamp(-self.lead_rate * dt, self.lead_rate * dt);
        self.lead_v = (self.lead_v + dv).max(0.0);
        self.lead_s += self.lead_v * dt;

        // Intelligent driver model.
        let gap = (self.lead_s - st.s - 5.0).max(0.3);
        let a = style.accel.max(0.3);
        let b = style.brake.max(0.5);
        let s_star = self.min_gap
            + (st.v * self.headway + st.v * (st.v - self.lead_v) / (2.0 * (a * b).sqrt())).max(0.0);
        let accel = a * (1.0 - (st.v / self.v_des.max(1.0)).powi(4) - (s_star / gap).powi(2));
        Command {
            accel,
            kappa: self.road.kappa(st.s),
            indicator: Indicator::Off,
            label: if self.stop_and_go {
                Behaviour::StopAndGo
            } else {
                Behaviour::Follow
            },
        }
    }
}

/// A lane change with a minimum-jerk lateral profile, signalled `lead` seconds before it
/// starts (or not at all).
#[derive(Clone, Debug)]
pub struct LaneChange {
    left: bool,
    v_set: f64,
    /// Speed gained during the change (overtaking).
    v_gain: f64,
    t_start: f64,
    duration: f64,
    width: f64,
    lead: f64,
    signalled: bool,
    road: Road,
}

impl LaneChange {
    fn command(&self, t: f64, st: &State, style: &Style) -> Command {
        let tau = t - self.t_start;
        let mut kappa = self.road.kappa(st.s);
        let mut target = self.v_set;
        if (0.0..=self.duration).contains(&tau) {
            // y(u) = W (10u³ − 15u⁴ + 6u⁵): lateral acceleration y'' over v² is the curvature.
            let u = tau / self.duration;
            let ydd = self.width * (60.0 * u - 180.0 * u * u + 120.0 * u * u * u)
                / (self.duration * self.duration);
            let side = if self.left { 1.0 } else { -1.0 };
            kappa += side * ydd / st.v.max(3.0).powi(2);
            target += self.v_gain * u;
        } else if tau > self.duration {
            target += self.v_gain;
        }
        let on = self.signalled && t >= self.t_start - self.lead && tau <= 0.85 * self.duration;
        let active = t >= self.t_start - self.lead && tau <= self.duration;
        Command {
            accel: track(st.v, target, style),
            kappa,
            indicator: signal(on, self.left),
            label: match (active, self.left) {
                (false, _) => Behaviour::Cruise,
                (true, true) => Behaviour::LaneChangeLeft,
                (true, false) => Behaviour::LaneChangeRight,
            },
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum TurnPhase {
    Approach { braking: bool },
    Stopped { since: f64 },
    Turning { heading0: f64 },
    Exit,
}

/// A junction turn: signal and slow down on the approach (sometimes to a full stop), turn
/// through `angle` on a circle of `radius`, then speed up.
#[derive(Clone, Debug)]
pub struct Turn {
    left: bool,
    v0: f64,
    s_turn: f64,
    radius: f64,
    v_turn: f64,
    angle: f64,
    signal_dist: f64,
    signalled: bool,
    stop_first: bool,
    wait: f64,
    v_exit: f64,
    phase: TurnPhase,
}

impl Turn {
    fn command(&mut self, t: f64, st: &State, style: &Style) -> Command {
        let side = if self.left { 1.0 } else { -1.0 };
        let d = self.s_turn - st.s;
        let (accel, kappa) = match self.phase {
            TurnPhase::Approach { braking } => {
                let goal = if self.stop_first { 0.0 } else { self.v_turn };
                let need = required_decel(st.v, goal, d - if self.stop_first { 0.5 } else { 0.0 });
                let braking = braking || need >= style.brake;
                self.phase = TurnPhase::Approach { braking };
                if self.stop_first && st.v < 0.05 && d < 3.0 {
                    self.phase = TurnPhase::Stopped { since: t };
                } else if !self.stop_first && d <= 0.0 {
                    self.phase = TurnPhase::Turning {
                        heading0: st.pose.heading,
                    };
                }
                let accel = if braking {
                    -need
                } else {
                    track(st.v, self.v0, style)
                };
                (accel, 0.0)
            }
            TurnPhase::Stopped { since } => {
                if t - since >= self.wait {
                    self.phase = TurnPhase::Turning {
                        heading0: st.pose.heading,
                    };
                }
                (-1.0, 0.0)
            }
            TurnPhase::Turning { heading0 } => {
                let turned = side * (st.pose.heading - heading0);
                if self.angle - turned <= wind_down(st.kappa, st.v, &style.lim) {
                    self.phase = TurnPhase::Exit;
                    (track(st.v, self.v_exit, style), 0.0)
                } else {
                    (track(st.v, self.v_turn, style), side / self.radius)
                }
            }
            TurnPhase::Exit => (track(st.v, self.v_exit, style), 0.0),
        };
        let active = match self.phase {
            TurnPhase::Approach { braking } => braking || d <= self.signal_dist,
            TurnPhase::Stopped { .. } | TurnPhase::Turning { .. } => true,
            TurnPhase::Exit => false,
        };
        Command {
            accel,
            kappa,
            indicator: signal(active && self.signalled, self.left),
            label: match (active, self.left) {
                (false, _) => Behaviour::Cruise,
                (true, true) => Behaviour::TurnLeft,
                (true, false) => Behaviour::TurnRight,
            },
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum RoundaboutPhase {
    Approach { braking: bool },
    Entry { heading0: f64 },
    Circulate { heading0: f64 },
    Exit { heading0: f64 },
    Leave,
}

/// A roundabout in right-hand traffic: slow down, bear right into it, circle left, bear right
/// out of it. The right indicator goes on shortly before the exit; taking a left exit or
/// turning back also shows the left indicator while circling.
#[derive(Clone, Debug)]
pub struct Roundabout {
    v0: f64,
    s_entry: f64,
    v_rb: f64,
    r_side: f64,
    r_circ: f64,
    side_angle: f64,
    circ_angle: f64,
    long_way: bool,
    signalled: bool,
    v_exit: f64,
    phase: RoundaboutPhase,
}

impl Roundabout {
    fn command(&mut self, st: &State, style: &Style) -> Command {
        let lim = &style.lim;
        let h = st.pose.heading;
        let mut indicator = Indicator::Off;
        let (accel, kappa) = match self.phase {
            RoundaboutPhase::Approach { braking } => {
                let d = self.s_entry - st.s;
                let need = required_decel(st.v, self.v_rb, d);
                let braking = braking || need >= style.brake;
                self.phase = if d <= 0.0 {
                    RoundaboutPhase::Entry { heading0: h }
                } else {
                    RoundaboutPhase::Approach { braking }
                };
                let accel = if braking {
                    -need
                } else {
                    track(st.v, self.v0, style)
                };
                (accel, 0.0)
            }
            RoundaboutPhase::Entry { heading0 } => {
                let turned = heading0 - h;
                if self.side_angle - turned <= wind_down(st.kappa, st.v, lim) {
                    self.phase = RoundaboutPhase::Circulate { heading0: h };
                }
                (track(st.v, self.v_rb, style), -1.0 / self.r_side)
            }
            RoundaboutPhase::Circulate { heading0 } => {
                let left = self.circ_angle - (h - heading0);
                // Time to the exit at the current speed; the right indicator goes on 1.5 s
                // before it.
                let to_exit = left * self.r_circ / st.v.max(1.0);
                if self.signalled {
                    indicator = if to_exit < 1.5 {
                        Indicator::Right
                    } else if self.long_way {
                        Indicator::Left
                    } else {
                        Indicator::Off
                    };
                }
                if left <= wind_down(st.kappa, st.v, lim) {
                    self.phase = RoundaboutPhase::Exit { heading0: h };
                }
                (track(st.v, self.v_rb, style), 1.0 / self.r_circ)
            }
            RoundaboutPhase::Exit { heading0 } => {
                if self.signalled {
                    indicator = Indicator::Right;
                }
                let turned = heading0 - h;
                if self.side_angle - turned <= wind_down(st.kappa, st.v, lim) {
                    self.phase = RoundaboutPhase::Leave;
                }
                (track(st.v, self.v_rb, style), -1.0 / self.r_side)
            }
            RoundaboutPhase::Leave => (track(st.v, self.v_exit, style), 0.0),
        };
        let active = match self.phase {
            RoundaboutPhase::Approach { braking } => braking,
            RoundaboutPhase::Leave => false,
            _ => true,
        };
        Command {
            accel,
            kappa,
            indicator,
            label: if active {
                Behaviour::Roundabout
            } else {
                Behaviour::Cruise
            },
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum StopPhase {
    Approach { braking: bool },
    Stopped { since: f64 },
    Go,
}

/// Brake to a standstill at a stop line, wait, and (usually) drive on.
#[derive(Clone, Debug)]
pub struct Stop {
    v0: f64,
    s_stop: f64,
    wait: f64,
    go: bool,
    v_go: f64,
    phase: StopPhase,
    road: Road,
}

impl Stop {
    fn command(&mut self, t: f64, st: &State, style: &Style) -> Command {
        let accel = match self.phase {
            StopPhase::Approach { braking } => {
                let d = self.s_stop - st.s;
                let need = required_decel(st.v, 0.0, d);
                let braking = braking || need >= style.brake;
                self.phase = if st.v < 0.05 && braking {
                    StopPhase::Stopped { since: t }
                } else {
                    StopPhase::Approach { braking }
                };
                if braking {
                    -need.max(0.3)
                } else {
                    track(st.v, self.v0, style)
                }
            }
            StopPhase::Stopped { since } => {
                if self.go && t - since >= self.wait {
                    self.phase = StopPhase::Go;
                }
                -1.0
            }
            StopPhase::Go => track(st.v, self.v_go, style),
        };
        let active = !matches!(
            self.phase,
            StopPhase::Approach { braking: false } | StopPhase::Go
        );
        Command {
            accel,
            kappa: self.road.kappa(st.s),
            indicator: Indicator::Off,
            label: if active {
                Behaviour::Stop
            } else {
                Behaviour::Cruise
            },
        }
    }
}
