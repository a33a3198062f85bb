//! The downstream AEB evaluation: does a set of predicted ego futures give useful collision
//! evidence?
//!
//! Every method sees the same samples: an ego history and the future environment (obstacle
//! boxes over the 2 s horizon, fixed per sample). The method's top-k candidates are swept with
//! the ego footprint ([`collision`]), a [`policy`] turns the per-candidate collisions into a
//! trigger, and [`eval`] scores the triggers:
//!
//! * **TP score**: each true-positive scenario (an unavoidable-without-braking collision: Euro
//!   NCAP CCRs/CCRm/CCRb rear-end and crossing targets, the ego driver not reacting) is
//!   evaluated as a time series every 0.1 s from 4.0 s to 0.1 s before the collision; it
//!   triggers at the first timestamp where the policy fires. An attentive expert brakes at
//!   time-to-collision [`scenario::EXPERT_TTC_S`] = 2.0 s. With `T` the time-to-collision at
//!   the trigger, the scenario scores 1 for `1.5 s ≤ T ≤ 2.0 s`, falls linearly to 0 for a
//!   trigger 1 s earlier than the expert (`T = 3.0 s`), falls linearly to 0 for later triggers
//!   (`T → 0`), and scores 0 without a trigger before the collision ([`eval::tp_score`]). The
//!   TP score is the mean over scenarios.
//! * **FP rate**: the share of false-positive samples (no collision: the driver turns, changes
//!   lane, stops or follows a curve, while a constant-speed/curvature extrapolation collides)
//!   on which the policy fires.
//!
//! Policies: `all` (the paper's: every candidate collides), `any`, and `w<θ>` (the colliding
//! candidates hold at least θ of the normalised weight), which trace the TP/FP operating curve.
//!
//! # Files
//!
//! `blind aeb generate` writes `tp.npz` and `fp.npz` into a directory (see [`scenario`] for
//! how they are drawn). Both have the same arrays; `N` rows (one per evaluated timestamp),
//! `S` TP scenarios (`S = 0` in `fp.npz`):
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `speed` | f32 | `[N,12]` | history speed (m/s), oldest first, 10 Hz; last = "now" |
//! | `curvature` | f32 | `[N,12]` | history rear-axle curvature (1/m, left positive) |
//! | `indicator` | u8 | `[N,12]` | 0 off, 1 left, 2 right |
//! | `vehicle_type` | u8 | `[N]` | ego type: 0 car, 1 van, 2 truck, 3 bus ([`collision::Footprint`]) |
//! | `n_obstacles` | u8 | `[N]` | valid obstacles, ≤ `MAX_OBS` = 4 |
//! | `obstacles` | f32 | `[N,4,11,5]` | per obstacle and time 0, 0.2, …, 2.0 s: box centre x, y (m), heading (rad), length, width (m), in the ego frame of "now"; rows past `n_obstacles` are zero |
//! | `future` | f32 | `[N,10,2]` | the driver's actual rear-axle waypoints at 0.2…2.0 s |
//! | `kind` | u8 | `[N]` | [`scenario::Kind`] code: 1 CCRs, 2 CCRm, 3 CCRb, 4 crossing; 10 junction turn, 11 lane change, 12 queue stop, 13 curve roadside, 14 indicator turn |
//! | `scenario` | i32 | `[N]` | TP: index into the per-scenario arrays; FP: the row index |
//! | `time` | f32 | `[N]` | scenario time of "now" (s) |
//! | `collision_time` | f32 | `[S]` | first footprint contact of the true motion (s) |
//! | `expert_time` | f32 | `[S]` | the expert's brake time, `collision_time − 2.0` (s) |
//! | `scenario_kind` | u8 | `[S]` | kind code per scenario |
//!
//! The ego frame has x forward, y left, origin at the rear axle "now". The files are
//! deflated npz with fixed entry timestamps: one seed gives byte-identical files.

pub mod collision;
pub mod eval;
pub mod io;
pub mod plot;
pub mod policy;
pub mod scenario;

pub use eval::{Flips, Outcome, evaluate, evaluate_on, pick_operating_point, tp_score};
pub use policy::Policy;
pub use scenario::{AebSet, Kind, Sample, generate_fp, generate_tp};
