//! The binary `scripts/ab-runtime.sh` builds: the generated encoder, AR head and flow head of
//! two revisions (`gen_a`, `gen_b`, each on its own copy of `blind-runtime`) in one process,
//! timed round by round with the side that goes first alternating. Prints, per model, each
//! side's fastest round and the quartiles of the per-round ratios b / a.
#![allow(clippy::all, dead_code)]
mod enc_a {
    include!("../gen_a/encoder.rs");
}
mod enc_b {
    include!("../gen_b/encoder.rs");
}
mod ar_a {
    include!("../gen_a/ar_head.rs");
}
mod ar_b {
    include!("../gen_b/ar_head.rs");
}
mod flow_a {
    include!("../gen_a/flow_head.rs");
}
mod flow_b {
    include!("../gen_b/flow_head.rs");
}
use std::hint::black_box;
use std::time::Instant;

/// Deterministic encoder tokens in [-1, 1).
fn tokens() -> [f32; 2368] {
    core::array::from_fn(|i| ((i * 7919 % 1000) as f32) / 500.0 - 1.0)
}

/// Seconds per call of `$m::run` over `$n` calls, on the inputs `$setup` writes into `$i`.
macro_rules! run_time {
    ($m:ident, $n:expr, |$i:ident| $setup:block) => {{
        let mut a = Box::new($m::Arena::new());
        let mut $i = Box::new($m::Inputs::zeroed());
        let mut o = Box::new($m::Outputs::zeroed());
        $setup
        let t0 = Instant::now();
        for _ in 0..$n {
            $m::run(&mut a, black_box(&$i), &mut o);
            black_box(&o);
        }
        t0.elapsed().as_secs_f64() / $n as f64
    }};
}

macro_rules! encoder {
    ($m:ident, $n:expr) => {
        run_time!($m, $n, |i| {
            for k in 0..12 {
                i.speed[k] = 12.0 + k as f32 * 0.1;
                i.curvature[k] = 0.001 * k as f32;
            }
        })
    };
}

macro_rules! ar_head {
    ($m:ident, $n:expr) => {
        run_time!($m, $n, |i| {
            i.tokens = tokens();
        })
    };
}

macro_rules! flow_sample {
    ($m:ident, $n:expr) => {{
        let mut a = Box::new($m::Arena::new());
        let tk = tokens();
        let bases: [f32; 200] = core::array::from_fn(|i| ((i * 31 % 17) as f32) / 8.0 - 1.0);
        let mut out = [0.0f32; 200];
        let t0 = Instant::now();
        for _ in 0..$n {
            $m::sample(&mut a, black_box(&tk), &bases, &mut out);
            black_box(&out);
        }
        t0.elapsed().as_secs_f64() / $n as f64
    }};
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(60);
    // Per model: (a, b) seconds per call of every round.
    let mut t: [Vec<(f64, f64)>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for round in 0..rounds {
        let (e, r, f) = if round % 2 == 0 {
            let e = (encoder!(enc_a, 100), encoder!(enc_b, 100));
            let r = (ar_head!(ar_a, 200), ar_head!(ar_b, 200));
            let f = (flow_sample!(flow_a, 5), flow_sample!(flow_b, 5));
            (e, r, f)
        } else {
            let eb = encoder!(enc_b, 100);
            let rb = ar_head!(ar_b, 200);
            let fb = flow_sample!(flow_b, 5);
            (
                (encoder!(enc_a, 100), eb),
                (ar_head!(ar_a, 200), rb),
                (flow_sample!(flow_a, 5), fb),
            )
        };
        t[0].push(e);
        t[1].push(r);
        t[2].push(f);
    }
    for (name, v) in ["encoder", "ar_head", "flow_sample"].iter().zip(&t) {
        let min = |f: fn(&(f64, f64)) -> f64| v.iter().map(f).fold(f64::MAX, f64::min);
        let mut q: Vec<f64> = v.iter().map(|(a, b)| b / a).collect();
        q.sort_by(|x, y| x.total_cmp(y));
        let at = |p: usize| q[(q.len() - 1) * p / 4];
        println!(
            "{name} a_us {:.1} b_us {:.1} ratio_p25 {:.4} ratio_median {:.4} ratio_p75 {:.4}",
            min(|p| p.0) * 1e6,
            min(|p| p.1) * 1e6,
            at(1),
            at(2),
            at(3)
        );
    }
}
