//! Datasets of (history, future) windows: real tracks from NGSIM-format CSV files
//! ([`ngsim`]), synthetic driving ([`synth`]), and the `.npz` file format that training and
//! evaluation exchange ([`npz`]).
//!
//! Every source produces the same [`Dataset`]: per window a 1.2 s [`History`] of speed,
//! curvature and indicator at 10 Hz plus the vehicle type, and the ego-frame future at
//! 0.2 … 2.0 s with the per-step speeds and curvatures that [`kinematics::integrate`] turns
//! back into it.
//!
//! [`History`]: crate::types::History
//! [`kinematics::integrate`]: crate::kinematics::integrate

mod dataset;
pub mod ngsim;
pub mod npz;
pub mod synth;

pub use dataset::{Behaviour, Dataset, FUTURE_MIN_STEP_M, Stats};

use std::path::PathBuf;

/// Why reading or making a dataset failed. Every variant names the file it concerns.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    // The I/O error is part of the message (not a `source`), so it is printed once.
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    /// A bad value in a CSV file: `line` is 1-based and counts the header.
    #[error("{}, line {line}, field `{field}`: {message}", path.display())]
    Csv {
        path: PathBuf,
        line: u64,
        field: String,
        message: String,
    },
    /// A problem with a whole file (a missing column, an empty file).
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// A missing or malformed array in an `.npz` file.
    #[error("{}, array `{array}`: {message}", path.display())]
    Npz {
        path: PathBuf,
        array: String,
        message: String,
    },
    /// Options that cannot produce a dataset (unknown domain, zero stride, …).
    #[error("{0}")]
    Invalid(String),
}
