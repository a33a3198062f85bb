//! The predictor on the generated modules: AR top-k decode and the flow sampler.
