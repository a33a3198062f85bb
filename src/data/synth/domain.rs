//! Synthetic domains: driving styles with their vehicle and behaviour mixes.

use crate::data::Behaviour;

/// History measurement noise: speed and curvature as a vehicle's own sensors would report
/// them (wheel speed, yaw rate divided by speed). Standard deviations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    /// m/s.
    pub speed_abs: f64,
    /// Share of the speed.
    pub speed_rel: f64,
    /// 1/m.
    pub curvature_abs: f64,
    /// Yaw-rate noise (rad/s), divided by max(v, 2 m/s) into curvature noise.
    pub yaw_rate: f64,
    /// Yaw-rate bias per window (rad/s), the same over the window's history.
    pub yaw_rate_bias: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Self {
            speed_abs: 0.05,
            speed_rel: 0.01,
            curvature_abs: 0.0005,
            yaw_rate: 0.004,
            yaw_rate_bias: 0.002,
        }
    }
}

/// A driving style: who drives, what they do and how hard.
#[derive(Clone, Debug, PartialEq)]
pub struct Domain {
    /// Dataset name, `synth-…`.
    pub name: String,
    pub description: String,
    /// Relative weights of car, van, truck, bus.
    pub vehicle_mix: [f64; 4],
    /// Relative weights of the episode behaviours.
    pub behaviour_mix: Vec<(Behaviour, f64)>,
    /// Range of set speeds, m/s (capped by the vehicle's top speed).
    pub cruise_speed: (f64, f64),
    /// Share of the vehicle's acceleration limit used when speeding up.
    pub accel_use: f64,
    /// Range of the deceleration used to slow down and stop, m/s² (capped by the vehicle).
    pub brake: (f64, f64),
    /// Share of the vehicle's lateral-acceleration limit used in turns.
    pub lat_use: f64,
    /// Probability that a lane change is signalled.
    pub lane_change_signal: f64,
    /// Probability that a turn or roundabout exit is signalled.
    pub turn_signal: f64,
    /// Range of the time the indicator is on before a lane change starts, s.
    pub indicator_lead: (f64, f64),
    /// Range of lane-change durations, s.
    pub lane_change_time: (f64, f64),
    /// Range of time gaps kept to a lead vehicle, s.
    pub headway: (f64, f64),
    /// Largest hard braking of a lead vehicle, m/s².
    pub lead_brake_max: f64,
    /// Amplitude scale of road bends, 1/m.
    pub road_curvature: f64,
    /// Probability that a turn starts after a full stop at the junction.
    pub stop_before_turn: f64,
    pub noise: Noise,
}

/// The built-in domains.
pub fn domains() -> Vec<Domain> {
    use Behaviour::*;
    vec![
        Domain {
            name: "synth-urban".into(),
            description: "city streets, 8-15 m/s: following, stops, junction turns, roundabouts, \
                          lane changes; mostly cars, some vans and buses"
                .into(),
            vehicle_mix: [0.7, 0.15, 0.05, 0.1],
            behaviour_mix: vec![
                (Cruise, 1.0),
                (Follow, 1.5),
                (StopAndGo, 0.7),
                (LaneChangeLeft, 0.8),
                (LaneChangeRight, 0.8),
                (TurnLeft, 1.2),
                (TurnRight, 1.2),
                (Roundabout, 0.8),
                (Stop, 1.2),
            ],
            cruise_speed: (8.0, 15.0),
            accel_use: 0.6,
            brake: (1.5, 3.0),
            lat_use: 0.5,
            lane_change_signal: 0.9,
            turn_signal: 0.95,
            indicator_lead: (1.0, 3.0),
            lane_change_time: (3.0, 5.5),
            headway: (1.2, 2.0),
            lead_brake_max: 4.0,
            road_curvature: 0.006,
            stop_before_turn: 0.3,
            noise: Noise::default(),
        },
        Domain {
            name: "synth-highway".into(),
            description: "motorway, 22-33 m/s: cruising, following with braking, jams, \
                          signalled lane changes; cars, vans and many trucks"
                .into(),
            vehicle_mix: [0.6, 0.15, 0.2, 0.05],
            behaviour_mix: vec![
                (Cruise, 1.5),
                (Follow, 1.5),
                (StopAndGo, 0.6),
                (LaneChangeLeft, 1.3),
                (LaneChangeRight, 1.3),
            ],
            cruise_speed: (22.0, 33.0),
            accel_use: 0.5,
            brake: (1.0, 2.5),
            lat_use: 0.4,
            lane_change_signal: 0.9,
            turn_signal: 0.95,
            indicator_lead: (1.5, 3.0),
            lane_change_time: (4.0, 7.0),
            headway: (1.4, 2.2),
            lead_brake_max: 5.0,
            road_curvature: 0.0015,
            stop_before_turn: 0.0,
            noise: Noise::default(),
        },
        Domain {
            name: "synth-aggressive".into(),
            description: "hurried urban and arterial driving, 10-25 m/s: hard braking and \
                          acceleration, quick and often unsignalled lane changes, fast turns"
                .into(),
            vehicle_mix: [0.85, 0.15, 0.0, 0.0],
            behaviour_mix: vec![
                (Cruise, 0.8),
                (Follow, 1.5),
                (StopAndGo, 0.5),
                (LaneChangeLeft, 1.4),
                (LaneChangeRight, 1.4),
                (TurnLeft, 1.0),
                (TurnRight, 1.0),
                (Roundabout, 0.6),
                (Stop, 0.8),
            ],
            cruise_speed: (10.0, 25.0),
            accel_use: 0.95,
            brake: (3.0, 6.0),
            lat_use: 0.9,
            lane_change_signal: 0.5,
            turn_signal: 0.7,
            indicator_lead: (0.3, 1.5),
            lane_change_time: (2.0, 3.5),
            headway: (0.6, 1.2),
            lead_brake_max: 7.0,
            road_curvature: 0.006,
            stop_before_turn: 0.15,
            noise: Noise::default(),
        },
        Domain {
            name: "synth-heavy".into(),
            description: "trucks, buses and vans in town and on ring roads, 8-22 m/s: gentle \
                          dynamics, wide turns, bus stops, long signalled lane changes"
                .into(),
            vehicle_mix: [0.0, 0.2, 0.4, 0.4],
            behaviour_mix: vec![
                (Cruise, 1.0),
                (Follow, 1.2),
                (StopAndGo, 0.6),
                (LaneChangeLeft, 0.8),
                (LaneChangeRight, 0.8),
                (TurnLeft, 1.0),
                (TurnRight, 1.0),
                (Roundabout, 0.7),
                (Stop, 1.5),
            ],
            cruise_speed: (8.0, 22.0),
            accel_use: 0.7,
            brake: (1.0, 2.0),
            lat_use: 0.6,
            lane_change_signal: 0.97,
            turn_signal: 1.0,
            indicator_lead: (2.0, 3.0),
            lane_change_time: (5.0, 8.0),
            headway: (1.8, 2.8),
            lead_brake_max: 3.5,
            road_curvature: 0.004,
            stop_before_turn: 0.4,
            noise: Noise::default(),
        },
    ]
}

/// The built-in domain called `name`.
pub fn domain(name: &str) -> Option<Domain> {
    domains().into_iter().find(|d| d.name == name)
}
