//! `valuerl`: the command-line tool. It parses arguments, drives the library crates and does
//! the I/O; it knows nothing about model internals.

mod bench;
mod bench_online;
mod bench_policy;
mod bench_value;
mod common;
mod dataset;
mod env_stdio;
mod export;
mod metrics;
mod online;
mod policy;
mod quality;
mod serve;
mod stdout;
mod study;
mod value;

/// mimalloc instead of the system allocator: every tensor op allocates its output, and
/// glibc's malloc hands large blocks back to the kernel on free, so each op paid for fresh,
/// zeroed pages (10-20 % of a training step in `perf`, in `clear_page` / page faults).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};

/// Offline-to-online robot RL built around reliable value estimation (Robo-ValueRL).
#[derive(Parser, Debug)]
#[command(name = "valuerl", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate, inspect and render LeRobot datasets of the simulated tasks.
    #[command(subcommand)]
    Dataset(dataset::DatasetCmd),
    /// Value-reliability metrics of per-episode value curves.
    #[command(subcommand)]
    Metrics(metrics::MetricsCmd),
    /// Action-quality labels (Low / Medium / High) from value curves.
    #[command(subcommand)]
    Quality(quality::QualityCmd),
    /// Stage 1: train the value estimator, annotate datasets, plot value curves.
    #[command(subcommand)]
    Value(value::ValueCmd),
    /// Stage 3: train the quality-conditioned consistency policy (or a baseline).
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
    /// Stage 4: online rounds with human intervention, the residual adapter, DAgger.
    #[command(subcommand)]
    Online(online::OnlineCmd),
    /// Evaluate a policy (or a scripted / random baseline) in simulation.
    Eval(policy::EvalArgs),
    /// Serve a policy (with its adapter and value estimator) over openpi's websocket protocol.
    Serve(serve::ServeArgs),
    /// Drive a simulated task over stdin / stdout (JSON lines), for Python clients.
    ///
    /// One request per line, one reply line each: `{"cmd": "spec"}` -> `{"spec": ..}`;
    /// `{"cmd": "reset", "episode": I}` -> `{"obs", "info"}` (the layout of episode I of
    /// `valuerl eval --seed S`); `{"cmd": "step", "action": [..]}` -> `{"obs", "reward",
    /// "terminated", "truncated", "info"}`; `{"cmd": "close"}`. Observations are keyed by
    /// LeRobot feature name, cameras as `{"shape": [H, W, 3], "rgb_base64": ..}`; a request
    /// that cannot be carried out gets `{"error": ..}`. `scripts/openpi/valuerl_env.py` wraps
    /// it for Python.
    Env(env_stdio::EnvArgs),
    /// The whole study: data, value ablation, metrics, labels, policies, evaluation, report.
    Run(study::RunArgs),
    /// Regenerate the report of a finished run directory.
    Report(ReportArgs),
    /// Measure simulation, rendering and dataset-generation throughput.
    Bench(bench::BenchArgs),
}

/// `valuerl report RUN_DIR`.
#[derive(clap::Args, Debug)]
struct ReportArgs {
    /// A run directory written by `valuerl run`.
    run_dir: std::path::PathBuf,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // Run the command on a worker of the rayon pool: candle hands each CPU tensor op to the
    // current rayon pool, and a caller outside any pool pays a thread hand-off (wake a
    // worker, block until it finishes) per op, which at our tensor sizes costs more than the
    // op (measured: one-step policy latency 3.8 ms -> 1.2 ms on one thread).
    let result = match rayon::ThreadPoolBuilder::new().build() {
        Ok(pool) => pool.install(|| dispatch(cli)),
        Err(_) => dispatch(cli),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader of stdout has gone (`| head`): nothing is left to tell it.
        Err(e) if stdout::is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Dataset(c) => dataset::run(c),
        Command::Metrics(c) => metrics::run(c),
        Command::Quality(c) => quality::run(c),
        Command::Value(c) => value::run(c),
        Command::Policy(c) => policy::run(c),
        Command::Online(c) => online::run(c),
        Command::Eval(a) => policy::eval(a),
        Command::Serve(a) => serve::run(a),
        Command::Env(a) => env_stdio::run(a),
        Command::Run(a) => study::run(a),
        Command::Report(a) => study::report(&a.run_dir),
        Command::Bench(a) => bench::run(a),
    }
}
