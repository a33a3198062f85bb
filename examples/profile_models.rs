//! Runs one generated model in a loop, for profilers (`perf record`, `valgrind --tool=callgrind`):
//! `cargo run --release --example profile_models -- flow_head 2000`. Models: `encoder`,
//! `ar_head`, `flow_head`, and the int8 builds `encoder_int8`, `ar_head_int8`, `flow_head_int8`.

use blind::models::{ar_head, ar_head_int8, encoder, encoder_int8, flow_head, flow_head_int8};

/// Runs module `$m` `$n` times on fixed inputs (`$set` fills them) and prints one output value
/// (so that the work is not optimised away).
macro_rules! run_loop {
    ($m:ident, $n:expr, |$i:ident| $set:block, $out:ident) => {{
        let mut a = Box::new($m::Arena::new());
        #[allow(unused_mut)]
        let mut $i = Box::new($m::Inputs::zeroed());
        $set
        let mut o = Box::new($m::Outputs::zeroed());
        for _ in 0..$n {
            $m::run(&mut a, &$i, &mut o);
        }
        println!("{}", o.$out[0]);
    }};
}

fn main() {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "flow_head".into());
    let n: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1000);
    match which.as_str() {
        "encoder" => run_loop!(
            encoder,
            n,
            |i| {
                i.speed = [15.0; 12];
            },
            tokens
        ),
        "encoder_int8" => run_loop!(
            encoder_int8,
            n,
            |i| {
                i.speed = [15.0; 12];
            },
            tokens
        ),
        "ar_head" => run_loop!(ar_head, n, |i| {}, mode_prob),
        "ar_head_int8" => run_loop!(ar_head_int8, n, |i| {}, mode_prob),
        "flow_head" => run_loop!(
            flow_head,
            n,
            |i| {
                i.t = [0.5; 10];
            },
            velocity
        ),
        "flow_head_int8" => run_loop!(
            flow_head_int8,
            n,
            |i| {
                i.t = [0.5; 10];
            },
            velocity
        ),
        other => {
            eprintln!(
                "error: unknown model '{other}' (encoder, ar_head, flow_head, or one of them with _int8)"
            );
            std::process::exit(2);
        }
    }
}
