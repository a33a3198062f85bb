//! `blind`: the BLInD driver-intent predictor on top of the compiled models.
//!
//! The workspace's golden and conformance tests live in this package's `tests/` folder; the
//! predictor (AR top-k decode, flow sampler), trajectory integration, baselines, metrics and
//! the AEB evaluation are built here on the modules that `blind-compiler` generates.
