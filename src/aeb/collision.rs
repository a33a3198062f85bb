//! Footprint sweep: does an ego trajectory overlap the future environment?
//!
//! The ego footprint is an oriented box of the vehicle type's size ([`Footprint`]) placed on the
//! trajectory's rear-axle point, heading along the waypoint tangent. Obstacles are oriented
//! boxes given at the [`OBS_TIMES`] instants 0, 0.2, …, 2.0 s. Between two instants the check
//! runs at sub-steps of at most [`MAX_SUBSTEP_M`] of ego *and* obstacle travel, with both
//! poses interpolated linearly, so a thin obstacle (a pole, a wall) cannot slip between two
//! waypoints. Box–box overlap is parry2d's separating-axis test; touching counts as overlap.

use parry2d::na::{Isometry2, Vector2};
use parry2d::query::details::intersection_test_cuboid_cuboid;
use parry2d::shape::Cuboid;

use crate::types::{STEPS, Trajectory, VehicleType};

/// Obstacle time slices: "now" and every future waypoint time.
pub const OBS_TIMES: usize = STEPS + 1;

/// Longest ego or obstacle travel (m) between two checked poses.
pub const MAX_SUBSTEP_M: f32 = 0.25;

/// Most sub-steps per 0.2 s segment (reached above 80 m/s relative travel only).
const MAX_SUBSTEPS: usize = 64;

/// Segments shorter than this keep the previous heading (a standing vehicle has no tangent).
const MIN_TANGENT_M: f32 = 0.01;

/// Vehicle outline relative to its rear axle, the point the trajectory describes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    pub length: f32,
    pub width: f32,
    /// Distance from the rear bumper to the rear axle.
    pub rear_overhang: f32,
}

impl Footprint {
    /// Nominal outline per vehicle type: car 4.5 × 1.8 m, van 5.2 × 2.0 m, truck 8.0 × 2.5 m,
    /// bus 12.0 × 2.55 m; rear overhangs 1.0, 1.1, 1.6 and 2.7 m.
    pub fn of(vehicle: VehicleType) -> Self {
        let (length, width, rear_overhang) = match vehicle {
            VehicleType::Car => (4.5, 1.8, 1.0),
            VehicleType::Van => (5.2, 2.0, 1.1),
            VehicleType::Truck => (8.0, 2.5, 1.6),
            VehicleType::Bus => (12.0, 2.55, 2.7),
        };
        Self {
            length,
            width,
            rear_overhang,
        }
    }

    /// The box of this footprint for a rear axle at (`x`, `y`) heading `heading`.
    pub fn at(&self, x: f32, y: f32, heading: f32) -> OrientedBox {
        let ahead = 0.5 * self.length - self.rear_overhang;
        let (s, c) = heading.sin_cos();
        OrientedBox {
            x: x + ahead * c,
            y: y + ahead * s,
            heading,
            length: self.length,
            width: self.width,
        }
    }
}

/// A box by its centre, heading (rad, counter-clockwise from +x), length (along the heading)
/// and width. The `.npz` schema stores it as `[x, y, heading, length, width]`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OrientedBox {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub length: f32,
    pub width: f32,
}

impl OrientedBox {
    pub fn from_array(a: [f32; 5]) -> Self {
        Self {
            x: a[0],
            y: a[1],
            heading: a[2],
            length: a[3],
            width: a[4],
        }
    }

    pub fn to_array(self) -> [f32; 5] {
        [self.x, self.y, self.heading, self.length, self.width]
    }

    fn bounding_radius(&self) -> f32 {
        0.5 * self.length.hypot(self.width)
    }

    /// This box grown by `margin` on every side.
    pub fn inflated(self, margin: f32) -> Self {
        Self {
            length: self.length + 2.0 * margin,
            width: self.width + 2.0 * margin,
            ..self
        }
    }

    /// The box at fraction `f` of the way from `self` to `next` (shortest-way heading).
    fn lerp(&self, next: &Self, f: f32) -> Self {
        let dh = wrap_angle(next.heading - self.heading);
        Self {
            x: self.x + f * (next.x - self.x),
            y: self.y + f * (next.y - self.y),
            heading: self.heading + f * dh,
            length: self.length + f * (next.length - self.length),
            width: self.width + f * (next.width - self.width),
        }
    }
}

/// Whether two boxes overlap (touching included). Boxes with a non-finite or non-positive
/// size never overlap anything.
pub fn boxes_overlap(a: &OrientedBox, b: &OrientedBox) -> bool {
    let valid = |o: &OrientedBox| {
        o.length > 0.0
            && o.width > 0.0
            && [o.x, o.y, o.heading, o.length, o.width]
                .iter()
                .all(|v| v.is_finite())
    };
    if !valid(a) || !valid(b) {
        return false;
    }
    // Cheap reject on the bounding circles before the separating-axis test.
    let r = a.bounding_radius() + b.bounding_radius();
    if (a.x - b.x).powi(2) + (a.y - b.y).powi(2) > r * r {
        return false;
    }
    let pa = Isometry2::new(Vector2::new(a.x, a.y), a.heading);
    let pb = Isometry2::new(Vector2::new(b.x, b.y), b.heading);
    let ca = Cuboid::new(Vector2::new(0.5 * a.length, 0.5 * a.width));
    let cb = Cuboid::new(Vector2::new(0.5 * b.length, 0.5 * b.width));
    intersection_test_cuboid_cuboid(&pa.inv_mul(&pb), &ca, &cb)
}

/// One obstacle: its box at each of the [`OBS_TIMES`] instants.
pub type ObstacleTrack = [OrientedBox; OBS_TIMES];

fn wrap_angle(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    (a + std::f32::consts::PI).rem_euclid(tau) - std::f32::consts::PI
}

/// Rear-axle poses (x, y, heading) at "now" (the origin, heading 0) and each waypoint. The
/// heading at a waypoint is the mean direction of the chords before and after it (the last
/// waypoint extrapolates the turn of its last two chords).
pub fn waypoint_poses(traj: &Trajectory) -> [[f32; 3]; OBS_TIMES] {
    let mut pts = [[0.0f32; 2]; OBS_TIMES];
    pts[1..].copy_from_slice(traj);
    // Chord direction of segment j (from point j to j+1); short chords inherit the previous.
    let mut chord = [0.0f32; STEPS];
    let mut prev = 0.0f32;
    for j in 0..STEPS {
        let (dx, dy) = (pts[j + 1][0] - pts[j][0], pts[j + 1][1] - pts[j][1]);
        chord[j] = if dx.hypot(dy) < MIN_TANGENT_M || !(dx.is_finite() && dy.is_finite()) {
            prev
        } else {
            // Unwrap so that averaging neighbours never crosses the ±π seam.
            prev + wrap_angle(dy.atan2(dx) - prev)
        };
        prev = chord[j];
    }
    let mut poses = [[0.0f32; 3]; OBS_TIMES];
    for j in 1..OBS_TIMES {
        let heading = if j < STEPS {
            0.5 * (chord[j - 1] + chord[j])
        } else if STEPS >= 2 {
            chord[STEPS - 1] + 0.5 * (chord[STEPS - 1] - chord[STEPS - 2])
        } else {
            chord[0]
        };
        poses[j] = [pts[j][0], pts[j][1], heading];
    }
    poses
}

/// Whether the ego footprint swept along `traj` overlaps any obstacle at the matching time.
pub fn trajectory_collides(
    traj: &Trajectory,
    footprint: &Footprint,
    obstacles: &[ObstacleTrack],
) -> bool {
    first_collision_time(traj, footprint, obstacles).is_some()
}

/// The time (s from "now") of the first overlapping pose of the sweep, `None` when the
/// footprint stays clear over the whole horizon.
pub fn first_collision_time(
    traj: &Trajectory,
    footprint: &Footprint,
    obstacles: &[ObstacleTrack],
) -> Option<f32> {
    if obstacles.is_empty() {
        return None;
    }
    let poses = waypoint_poses(traj);
    let ego0 = footprint.at(0.0, 0.0, 0.0);
    if obstacles.iter().any(|o| boxes_overlap(&ego0, &o[0])) {
        return Some(0.0);
    }
    for j in 1..OBS_TIMES {
        let (a, b) = (poses[j - 1], poses[j]);
        let mut travel = (b[0] - a[0]).hypot(b[1] - a[1]);
        for o in obstacles {
            travel = travel.max((o[j].x - o[j - 1].x).hypot(o[j].y - o[j - 1].y));
        }
        if !travel.is_finite() {
            return None;
        }
        let n = ((travel / MAX_SUBSTEP_M).ceil() as usize).clamp(1, MAX_SUBSTEPS);
        let dh = wrap_angle(b[2] - a[2]);
        for s in 1..=n {
            let f = s as f32 / n as f32;
            let ego = footprint.at(
                a[0] + f * (b[0] - a[0]),
                a[1] + f * (b[1] - a[1]),
                a[2] + f * dh,
            );
            for o in obstacles {
                if boxes_overlap(&ego, &o[j - 1].lerp(&o[j], f)) {
                    return Some(crate::types::STEP_S * ((j - 1) as f32 + f));
                }
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x: f32, y: f32, heading: f32, length: f32, width: f32) -> OrientedBox {
        OrientedBox {
            x,
            y,
            heading,
            length,
            width,
        }
    }

    #[test]
    fn footprint_box_sits_ahead_of_the_rear_axle() {
        let b = Footprint::of(VehicleType::Car).at(0.0, 0.0, 0.0);
        assert!((b.x - 1.25).abs() < 1e-6);
        let b = Footprint::of(VehicleType::Bus).at(0.0, 0.0, std::f32::consts::FRAC_PI_2);
        assert!(b.x.abs() < 1e-5 && (b.y - 3.3).abs() < 1e-5, "{b:?}");
    }

    #[test]
    fn overlap_cases() {
        let a = bx(0.0, 0.0, 0.0, 4.0, 2.0);
        assert!(boxes_overlap(&a, &bx(3.9, 0.0, 0.0, 4.0, 2.0)));
        assert!(!boxes_overlap(&a, &bx(4.1, 0.0, 0.0, 4.0, 2.0)));
        // A 45° box whose corner reaches into `a` only when rotated.
        let r = bx(3.3, 0.0, std::f32::consts::FRAC_PI_4, 2.0, 2.0);
        assert!(boxes_overlap(&a, &r), "corner at x = 3.3 - 1.414 < 2");
        let r = bx(3.5, 0.0, std::f32::consts::FRAC_PI_4, 2.0, 2.0);
        assert!(!boxes_overlap(&a, &r), "corner at x = 3.5 - 1.414 > 2");
        // Axis-aligned bounds overlap, rotated boxes do not.
        let d1 = bx(0.0, 0.0, std::f32::consts::FRAC_PI_4, 6.0, 0.5);
        let d2 = bx(1.5, -1.5, std::f32::consts::FRAC_PI_4, 6.0, 0.5);
        assert!(!boxes_overlap(&d1, &d2));
        assert!(!boxes_overlap(&a, &bx(0.0, 0.0, 0.0, f32::NAN, 1.0)));
        assert!(!boxes_overlap(&a, &bx(0.0, 0.0, 0.0, 0.0, 1.0)));
    }

    fn straight(v: f32) -> Trajectory {
        let mut t = [[0.0; 2]; STEPS];
        for (j, p) in t.iter_mut().enumerate() {
            p[0] = v * 0.2 * (j + 1) as f32;
        }
        t
    }

    #[test]
    fn thin_pole_between_waypoints_is_hit() {
        // 40 m/s: waypoints 8 m apart, longer than the car; a 0.1 m pole in between.
        let traj = straight(40.0);
        let fp = Footprint::of(VehicleType::Car);
        let pole = [bx(30.0, 0.0, 0.0, 0.1, 0.1); OBS_TIMES];
        for w in &traj {
            let b = fp.at(w[0], 0.0, 0.0);
            assert!(!boxes_overlap(&b, &pole[0]), "no waypoint box touches it");
        }
        let t = first_collision_time(&traj, &fp, &[pole]).expect("swept box hits the pole");
        // Front bumper (3.5 m ahead of the axle) reaches x = 29.95 at t = 26.45 / 40.
        assert!((t - 26.45 / 40.0).abs() < 0.01, "{t}");
        let off = [bx(30.0, 1.0, 0.0, 0.1, 0.1); OBS_TIMES];
        assert!(!trajectory_collides(&traj, &fp, &[off]), "beside the path");
    }

    #[test]
    fn moving_obstacle_matched_in_time() {
        // A car crossing the ego path: it is on the path at 1.0 s, the ego gets there at 2.0 s.
        let traj = straight(10.0);
        let fp = Footprint::of(VehicleType::Car);
        let mut track = [OrientedBox::default(); OBS_TIMES];
        for (j, b) in track.iter_mut().enumerate() {
            let t = 0.2 * j as f32;
            *b = bx(
                20.0,
                -10.0 * (t - 1.0),
                -std::f32::consts::FRAC_PI_2,
                4.5,
                1.8,
            );
        }
        assert!(
            !trajectory_collides(&traj, &fp, &[track]),
            "gone before we arrive"
        );
        let static_on_path = [bx(20.0, 0.0, 0.0, 4.5, 1.8); OBS_TIMES];
        assert!(trajectory_collides(&traj, &fp, &[track, static_on_path]));
    }

    #[test]
    fn headings_follow_the_tangent() {
        let mut t = [[0.0; 2]; STEPS];
        crate::kinematics::integrate(&[10.0; STEPS], &[0.05; STEPS], &mut t);
        let p = waypoint_poses(&t);
        for (j, pose) in p.iter().enumerate() {
            let exact = 0.05 * 2.0 * j as f32;
            assert!(
                (pose[2] - exact).abs() < 1e-3,
                "{j}: {} vs {exact}",
                pose[2]
            );
        }
    }
}
