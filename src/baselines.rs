//! CTRV and k-CTRV baselines.
