//! Runs one generated model in a loop, for profilers (`perf record`, `valgrind --tool=callgrind`):
//! `cargo run --release --example profile_models -- flow_head 2000`. Models: `encoder`,
//! `ar_head`, `flow_head`, and the int8 builds `encoder_int8`, `ar_head_int8`, `flow_head_int8`;
//! `flow_sample` and `flow_sample_int8` run the flow head's sampler (10 Euler steps) instead of
//! one `run`. Inputs are golden test set 0 of each graph, as in `benches/models.rs` (the
//! sampler starts from that set's `x_t`).

use std::path::PathBuf;

use blind::models::{ar_head, ar_head_int8, encoder, encoder_int8, flow_head, flow_head_int8};
use blind_compiler::ir::Elem;
use blind_compiler::testset::{self, TestSet};

fn golden(graph: &str) -> TestSet {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("models/blind/{graph}/test_data_set_0"));
    testset::load(&dir).unwrap_or_else(|e| {
        eprintln!("error: {}: {e}", dir.display());
        std::process::exit(1);
    })
}

/// Copies input `name` of `set` into `dst` (same element type and count).
fn fill<T: Elem>(set: &TestSet, name: &str, dst: &mut [T]) {
    let src = set
        .inputs
        .iter()
        .find(|(n, _)| n == name)
        .and_then(|(_, t)| t.view::<T>().ok());
    match src {
        Some(s) if s.len() == dst.len() => dst.copy_from_slice(s),
        _ => {
            eprintln!(
                "error: golden set 0 has no input '{name}' of {} elements",
                dst.len()
            );
            std::process::exit(1);
        }
    }
}

/// Runs module `$m` `$n` times on golden set 0 of `$graph` (`$set` copies the inputs) and
/// prints one output value (so that the work is not optimised away).
macro_rules! run_loop {
    ($m:ident, $graph:literal, $n:expr, |$s:ident, $i:ident| $set:block, $out:ident) => {{
        let $s = golden($graph);
        let mut a = Box::new($m::Arena::new());
        let mut $i = Box::new($m::Inputs::zeroed());
        $set
        let mut o = Box::new($m::Outputs::zeroed());
        for _ in 0..$n {
            $m::run(&mut a, &$i, &mut o);
        }
        println!("{}", o.$out[0]);
    }};
}

/// Runs the sampler of flow module `$m` `$n` times from golden set 0's tokens and `x_t`.
macro_rules! sample_loop {
    ($m:ident, $n:expr) => {{
        let s = golden("flow_head");
        let mut a = Box::new($m::Arena::new());
        let mut i = Box::new($m::Inputs::zeroed());
        flow_inputs!(s, i);
        let mut out = i.x_t;
        for _ in 0..$n {
            $m::sample(&mut a, &i.tokens, &i.x_t, &mut out);
        }
        println!("{}", out[0]);
    }};
}

macro_rules! encoder_inputs {
    ($s:ident, $i:ident) => {
        fill(&$s, "speed", &mut $i.speed);
        fill(&$s, "curvature", &mut $i.curvature);
        fill(&$s, "indicator", &mut $i.indicator);
        fill(&$s, "vehicle_type", &mut $i.vehicle_type);
    };
}

macro_rules! flow_inputs {
    ($s:ident, $i:ident) => {
        fill(&$s, "tokens", &mut $i.tokens);
        fill(&$s, "x_t", &mut $i.x_t);
        fill(&$s, "t", &mut $i.t);
    };
}

fn main() {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "flow_head".into());
    let n: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1000);
    match which.as_str() {
        "encoder" => run_loop!(
            encoder,
            "encoder",
            n,
            |s, i| {
                encoder_inputs!(s, i);
            },
            tokens
        ),
        "encoder_int8" => run_loop!(
            encoder_int8,
            "encoder",
            n,
            |s, i| {
                encoder_inputs!(s, i);
            },
            tokens
        ),
        "ar_head" => run_loop!(
            ar_head,
            "ar_head",
            n,
            |s, i| {
                fill(&s, "tokens", &mut i.tokens);
            },
            mode_prob
        ),
        "ar_head_int8" => run_loop!(
            ar_head_int8,
            "ar_head",
            n,
            |s, i| {
                fill(&s, "tokens", &mut i.tokens);
            },
            mode_prob
        ),
        "flow_head" => run_loop!(
            flow_head,
            "flow_head",
            n,
            |s, i| {
                flow_inputs!(s, i);
            },
            velocity
        ),
        "flow_head_int8" => run_loop!(
            flow_head_int8,
            "flow_head",
            n,
            |s, i| {
                flow_inputs!(s, i);
            },
            velocity
        ),
        "flow_sample" => sample_loop!(flow_head, n),
        "flow_sample_int8" => sample_loop!(flow_head_int8, n),
        other => {
            eprintln!(
                "error: unknown model '{other}' (encoder, ar_head, flow_head, flow_sample, or one \
                 of them with _int8)"
            );
            std::process::exit(2);
        }
    }
}
