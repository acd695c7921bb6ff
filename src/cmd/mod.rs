//! One function per subcommand: the glue between parsed flags and the library. The only place
//! (with `main.rs`) that uses `anyhow` and knows about the command line.

mod bench;
mod centricity;
mod convert;
pub mod demos;
mod encode;
mod learn;
mod pretrain;
pub mod run;
mod sim;
pub mod teleop;

use crate::cli::{BenchCommand, Command, ComputeArgs};

pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Convert(args) => convert::run(&args),
        Command::Encode(args) => encode::run(&args),
        Command::Run(args) => run::run(&args),
        Command::Sim(args) => sim::run(&args),
        Command::Teleop(args) => teleop::run(&args),
        Command::Collect(args) => demos::collect(&args),
        Command::Inspect(args) => demos::inspect(&args),
        Command::Replay(args) => demos::replay(&args),
        Command::Train(args) => learn::train(&args),
        Command::Dataset(args) => demos::dataset(&args),
        Command::Pretrain(args) => pretrain::run(&args),
        Command::Eval(args) => learn::eval(&args),
        Command::Centricity(args) => centricity::run(&args),
        Command::Bench(BenchCommand::Policy(args)) => bench::policy(&args),
        Command::Bench(BenchCommand::Loop(args)) => bench::control_loop(&args),
        Command::Bench(BenchCommand::Sim(args)) => bench::sim(&args),
        Command::Bench(BenchCommand::Train(args)) => bench::train(&args),
        Command::Bench(BenchCommand::Record(args)) => bench::record(&args),
    }
}

/// Resolve `--device` and `--precision`, and apply `--threads`.
/// A progress bar of `len` steps drawn by `template` (indicatif's syntax).
fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    // The templates are literals; a typo in one costs the bar its layout, not the command.
    let style = indicatif::ProgressStyle::with_template(template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    indicatif::ProgressBar::new(len).with_style(style)
}

fn compute(args: &ComputeArgs) -> anyhow::Result<mcr::policy::Compute> {
    if args.threads > 0 {
        mcr::policy::set_threads(args.threads);
    }
    Ok(mcr::policy::Compute { device: mcr::policy::parse_device(&args.device)?, precision: args.precision })
}
