//! Runs one generated model in a loop, for profilers (`perf record`, `valgrind --tool=callgrind`):
//! `cargo run --release --example profile_models -- flow_head 2000`.

use blind::models::{ar_head, encoder, flow_head};

fn main() {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "flow_head".into());
    let n: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1000);
    match which.as_str() {
        "encoder" => {
            let mut a = Box::new(encoder::Arena::new());
            let mut i = Box::new(encoder::Inputs::zeroed());
            i.speed = [15.0; 12];
            let mut o = Box::new(encoder::Outputs::zeroed());
            for _ in 0..n {
                encoder::run(&mut a, &i, &mut o);
            }
            println!("{}", o.tokens[0]);
        }
        "ar_head" => {
            let mut a = Box::new(ar_head::Arena::new());
            let i = Box::new(ar_head::Inputs::zeroed());
            let mut o = Box::new(ar_head::Outputs::zeroed());
            for _ in 0..n {
                ar_head::run(&mut a, &i, &mut o);
            }
            println!("{}", o.mode_prob[0]);
        }
        _ => {
            let mut a = Box::new(flow_head::Arena::new());
            let mut i = Box::new(flow_head::Inputs::zeroed());
            i.t = [0.5; 10];
            let mut o = Box::new(flow_head::Outputs::zeroed());
            for _ in 0..n {
                flow_head::run(&mut a, &i, &mut o);
            }
            println!("{}", o.velocity[0]);
        }
    }
}
