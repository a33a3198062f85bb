//! Datasets: NGSIM tracks, the synthetic generator and `.npz` files.
