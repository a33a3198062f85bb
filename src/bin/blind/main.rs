//! `blind`: datasets, open-loop evaluation and the AEB evaluation of the BLInD predictor.

use clap::{Parser, Subcommand};

mod aeb;
mod data;
mod eval;
mod kernels;

#[derive(Parser, Debug)]
#[command(
    name = "blind",
    version,
    about = "BLInD driver-intent predictor: data, evaluation, AEB"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Make datasets: windows from NGSIM-format CSV tracks, synthetic driving, `.npz` files.
    Data(data::Args),
    /// Open-loop evaluation (minADE, minFDE, miss rate at k = 1, 5, 10) per dataset.
    Eval(eval::Args),
    /// Downstream AEB evaluation: TP score and FP rate per method and trigger policy.
    Aeb(aeb::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Data(a) => data::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Aeb(a) => aeb::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
