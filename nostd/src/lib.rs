//! A `#![no_std]` crate holding the generated modules: it only builds if neither they nor
//! `blind-runtime` need std. `tests/run.rs` links it and runs the models once.

#![no_std]

pub mod encoder {
    include!(concat!(env!("OUT_DIR"), "/encoder.rs"));
}

pub mod ar_head {
    include!(concat!(env!("OUT_DIR"), "/ar_head.rs"));
}

pub mod flow_head {
    include!(concat!(env!("OUT_DIR"), "/flow_head.rs"));
}
