//! The one trajectory integrator that the AR head, the CTRV baselines and the data pipeline
//! share, and its exact inverse.
//!
//! A trajectory is piecewise constant in speed and curvature: over step j (from
//! `(j-1)·STEP_S` to `j·STEP_S`) the vehicle drives the arc of length `v_j·STEP_S` with
//! curvature `κ_j`, starting at the origin of the ego frame heading along +x. Arithmetic is in
//! f64, so integrating and inverting round-trips to f32 precision.

use crate::types::{STEP_S, STEPS, Trajectory};

/// Pose in the ego frame: position (m) and heading (rad, counter-clockwise from +x).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

impl Pose {
    /// Drives an arc of length `s` with curvature `kappa` (left positive).
    pub fn advance(self, s: f64, kappa: f64) -> Self {
        let dtheta = kappa * s;
        // Chord of the arc: length s·sinc(dθ/2), direction heading + dθ/2. The series keeps
        // straight driving (κ → 0) exact and free of 0/0.
        let half = 0.5 * dtheta;
        let sinc = if half.abs() < 1e-4 {
            1.0 - half * half / 6.0
        } else {
            half.sin() / half
        };
        let chord = s * sinc;
        let dir = self.heading + half;
        Self {
            x: self.x + chord * dir.cos(),
            y: self.y + chord * dir.sin(),
            heading: self.heading + dtheta,
        }
    }
}

/// Integrates per-step speeds (m/s) and curvatures (1/m) into waypoints at `STEP_S` spacing.
pub fn integrate(speed: &[f32; STEPS], curvature: &[f32; STEPS], out: &mut Trajectory) {
    let mut pose = Pose::default();
    for j in 0..STEPS {
        pose = pose.advance(
            f64::from(speed[j]) * f64::from(STEP_S),
            f64::from(curvature[j]),
        );
        out[j] = [pose.x as f32, pose.y as f32];
    }
}

/// The per-step speeds and curvatures whose [`integrate`] passes through `traj`: for each
/// segment the constant-curvature arc from the previous pose to the next waypoint. A segment
/// shorter than `min_step_m` (a standing vehicle, or tracking jitter) gets its speed but a
/// curvature of 0 and keeps the heading.
pub fn speed_curvature_of(
    traj: &Trajectory,
    min_step_m: f64,
    speed: &mut [f32; STEPS],
    curvature: &mut [f32; STEPS],
) {
    let mut pose = Pose::default();
    for j in 0..STEPS {
        let (tx, ty) = (f64::from(traj[j][0]), f64::from(traj[j][1]));
        let (dx, dy) = (tx - pose.x, ty - pose.y);
        let chord = dx.hypot(dy);
        let (s, kappa) = if chord < min_step_m {
            (chord, 0.0)
        } else {
            // The chord leaves at heading + dθ/2; wrap that half angle into (-π/2, π/2].
            let mut half = dy.atan2(dx) - pose.heading;
            half = (half + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI;
            half = half.clamp(-std::f64::consts::FRAC_PI_2, std::f64::consts::FRAC_PI_2);
            let sinc = if half.abs() < 1e-4 {
                1.0 - half * half / 6.0
            } else {
                half.sin() / half
            };
            let s = chord / sinc;
            (s, 2.0 * half / s)
        };
        speed[j] = (s / f64::from(STEP_S)) as f32;
        curvature[j] = kappa as f32;
        pose = if chord < min_step_m {
            Pose {
                x: tx,
                y: ty,
                heading: pose.heading,
            }
        } else {
            pose.advance(s, kappa)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_line_at_constant_speed() {
        let mut t = [[0.0; 2]; STEPS];
        integrate(&[10.0; STEPS], &[0.0; STEPS], &mut t);
        for (j, p) in t.iter().enumerate() {
            assert!((p[0] - 2.0 * (j + 1) as f32).abs() < 1e-5, "{p:?}");
            assert_eq!(p[1], 0.0);
        }
    }

    #[test]
    fn constant_curvature_stays_on_the_circle() {
        // Left turn of radius 20 m: every waypoint lies on the circle centred at (0, 20).
        let mut t = [[0.0; 2]; STEPS];
        integrate(&[8.0; STEPS], &[0.05; STEPS], &mut t);
        for p in &t {
            let r = (p[0].powi(2) + (p[1] - 20.0).powi(2)).sqrt();
            assert!((r - 20.0).abs() < 1e-4, "{p:?} r={r}");
            assert!(p[1] > 0.0, "left turns go to +y");
        }
    }

    #[test]
    fn inverse_round_trips() {
        let speed = [3.0, 4.0, 5.5, 7.0, 9.0, 9.0, 8.0, 6.0, 2.0, 0.5];
        let curv = [0.0, 0.01, -0.02, 0.1, 0.2, -0.2, 0.0, 1e-6, -0.05, 0.0];
        let mut t = [[0.0; 2]; STEPS];
        integrate(&speed, &curv, &mut t);
        let (mut s2, mut c2) = ([0.0; STEPS], [0.0; STEPS]);
        speed_curvature_of(&t, 1e-3, &mut s2, &mut c2);
        for j in 0..STEPS {
            assert!(
                (s2[j] - speed[j]).abs() < 1e-3,
                "step {j}: {} vs {}",
                s2[j],
                speed[j]
            );
            assert!(
                (c2[j] - curv[j]).abs() < 1e-3,
                "step {j}: {} vs {}",
                c2[j],
                curv[j]
            );
        }
    }

    #[test]
    fn standing_still_has_zero_curvature() {
        let t = [[0.0; 2]; STEPS];
        let (mut s, mut c) = ([1.0; STEPS], [1.0; STEPS]);
        speed_curvature_of(&t, 0.05, &mut s, &mut c);
        assert_eq!(s, [0.0; STEPS]);
        assert_eq!(c, [0.0; STEPS]);
    }
}
