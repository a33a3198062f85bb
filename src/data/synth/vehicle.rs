//! Per-type dynamic limits and the point-mass vehicle that the behaviours drive.

use crate::kinematics::Pose;
use crate::types::VehicleType;

/// Dynamic limits of one vehicle type. The simulated vehicle never exceeds them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Top speed, m/s.
    pub speed_max: f64,
    /// Largest acceleration, m/s².
    pub accel_max: f64,
    /// Largest deceleration (positive), m/s².
    pub decel_max: f64,
    /// Largest |v²·κ|, m/s².
    pub lat_accel_max: f64,
    /// Largest |κ| (the turning circle), 1/m.
    pub curvature_max: f64,
    /// Largest |dκ/dt| (the steering rate), 1/(m·s).
    pub curvature_rate_max: f64,
    /// Largest |da/dt|, m/s³.
    pub jerk_max: f64,
}

impl Limits {
    /// Limits of a vehicle type: a car turns on a 5 m radius, a bus on 11 m; trucks and buses
    /// accelerate, brake and steer slower.
    pub fn of(t: VehicleType) -> Self {
        match t {
            VehicleType::Car => Self {
                speed_max: 40.0,
                accel_max: 3.5,
                decel_max: 8.0,
                lat_accel_max: 5.0,
                curvature_max: 0.2,
                curvature_rate_max: 0.15,
                jerk_max: 12.0,
            },
            VehicleType::Van => Self {
                speed_max: 36.0,
                accel_max: 2.5,
                decel_max: 7.0,
                lat_accel_max: 4.0,
                curvature_max: 0.16,
                curvature_rate_max: 0.12,
                jerk_max: 10.0,
            },
            VehicleType::Truck => Self {
                speed_max: 27.0,
                accel_max: 1.2,
                decel_max: 5.5,
                lat_accel_max: 2.5,
                curvature_max: 0.1,
                curvature_rate_max: 0.06,
                jerk_max: 6.0,
            },
            VehicleType::Bus => Self {
                speed_max: 28.0,
                accel_max: 1.5,
                decel_max: 5.0,
                lat_accel_max: 2.0,
                curvature_max: 0.09,
                curvature_rate_max: 0.06,
                jerk_max: 4.0,
            },
        }
    }

    /// Largest |κ| at speed `v`: the turning circle or the lateral-acceleration limit.
    pub fn curvature_limit(&self, v: f64) -> f64 {
        self.curvature_max
            .min(self.lat_accel_max / (v * v).max(1e-6))
    }
}

/// Vehicle state: pose in the world, speed, acceleration and curvature.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct State {
    pub pose: Pose,
    /// Distance driven, m.
    pub s: f64,
    pub v: f64,
    pub a: f64,
    pub kappa: f64,
}

/// Advances `st` by `dt` toward the commanded acceleration and curvature, within `lim`:
/// acceleration is jerk- and range-limited, speed stays in [0, `speed_max`], curvature is
/// rate-limited and then clipped to [`Limits::curvature_limit`] of the new speed, and the
/// pose follows the arc with [`Pose::advance`].
pub fn step(st: &mut State, lim: &Limits, accel_cmd: f64, kappa_cmd: f64, dt: f64) {
    let target = accel_cmd.clamp(-lim.decel_max, lim.accel_max);
    let da = lim.jerk_max * dt;
    let mut a = target.clamp(st.a - da, st.a + da);
    let v_old = st.v;
    let mut v = v_old + a * dt;
    if v <= 0.0 {
        v = 0.0;
        a = a.max(0.0);
    } else if v >= lim.speed_max {
        v = lim.speed_max;
        a = a.min(0.0);
    }
    let dk = lim.curvature_rate_max * dt;
    let limit = lim.curvature_limit(v);
    let kappa = kappa_cmd
        .clamp(st.kappa - dk, st.kappa + dk)
        .clamp(-limit, limit);
    let ds = 0.5 * (v_old + v) * dt;
    st.pose = st.pose.advance(ds, kappa);
    st.s += ds;
    st.v = v;
    st.a = a;
    st.kappa = kappa;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_respects_the_limits() {
        let lim = Limits::of(VehicleType::Truck);
        let mut st = State {
            v: 20.0,
            ..State::default()
        };
        // Full braking and full steering from straight driving at 20 m/s.
        for _ in 0..10 {
            let (a0, k0) = (st.a, st.kappa);
            step(&mut st, &lim, -100.0, 1.0, 0.02);
            assert!((st.a - a0).abs() <= lim.jerk_max * 0.02 + 1e-12);
            assert!((st.kappa - k0).abs() <= lim.curvature_rate_max * 0.02 + 1e-12);
            assert!(st.v * st.v * st.kappa.abs() <= lim.lat_accel_max + 1e-9);
        }
        for _ in 0..2000 {
            step(&mut st, &lim, -100.0, 1.0, 0.02);
            assert!(st.a >= -lim.decel_max && st.v >= 0.0);
        }
        assert_eq!((st.v, st.a), (0.0, 0.0), "stops and stays");
        assert_eq!(st.kappa, lim.curvature_max, "steers to the turning circle");
    }
}
