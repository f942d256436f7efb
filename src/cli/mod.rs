//! The command line: one file per subcommand; `main.rs` only dispatches.

pub mod average;
pub mod bench;
pub mod bench_pairs;
pub mod client;
pub mod common;
pub mod describe;
pub mod eval;
pub mod project;
pub mod serve;
pub mod simulate;
pub mod train;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

/// overlapd: LiDAR place recognition with OverlapTransformer.
#[derive(Parser, Debug)]
#[command(name = "overlapd", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

impl Cli {
    /// The command line with every option that takes a value also taking a negative number:
    /// `--step -1` then reaches the option's own check, which names it and the problem
    /// ("--step: must be a positive distance"), where clap alone would take `-1` for an
    /// unknown flag and suggest `--step=-1`.
    pub fn command_line() -> clap::Command {
        Self::command().mut_subcommands(|s| {
            s.mut_args(|a| if a.get_action().takes_values() { a.allow_negative_numbers(true) } else { a })
        })
    }

    /// Parses the process's arguments ([`Cli::command_line`]); exits with clap's usage
    /// message on a malformed command line, as `Parser::parse` does.
    pub fn parse_args() -> Self {
        let m = Self::command_line().get_matches();
        Self::from_arg_matches(&m).unwrap_or_else(|e| e.exit())
    }
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Project scans to range images (`DIR/<stem>.npy`, float32 H x W).
    Project(project::Args),
    /// Describe scans with the network: an N x 256 float32 `.npy`, rows in argument order.
    Describe(describe::Args),
    /// Time projection and inference (and search, training) on this machine.
    Bench(bench::Args),
    /// Evaluate recognition with the paper's protocol (loop closure, or place recognition across drives).
    Eval(eval::Args),
    /// Run the map service: gRPC and REST over a durable store.
    Serve(serve::Args),
    /// Stream a KITTI-layout sequence to a server's map (skips what is already stored).
    Ingest(client::IngestArgs),
    /// Localize a scan against a server's map (with --pose: its verified 6-DoF pose).
    Localize(client::LocalizeArgs),
    /// Verified loop closures of a server's map (JSON, or g2o edges) for a pose-graph optimizer.
    Closures(client::ClosuresArgs),
    /// Simulate a drive through a procedural city (or the small town), in the KITTI layout.
    Simulate(simulate::Args),
    /// Train (fine-tune) the network on drives with the paper's overlap-supervised triplet loss.
    Train(Box<train::Args>),
    /// Average checkpoints of one training run into one set of weights (stochastic weight averaging).
    Average(average::Args),
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Project(a) => project::run(a),
        Command::Describe(a) => describe::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Ingest(a) => client::ingest(a),
        Command::Localize(a) => client::localize(a),
        Command::Closures(a) => client::closures(a),
        Command::Train(a) => train::run(*a),
        Command::Average(a) => average::run(a),
    }
}
