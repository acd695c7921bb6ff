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
mod view;

use crate::cli::{BenchCommand, Command, ComputeArgs, ViewArg};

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
        Command::View(args) => view::run(&args),
        Command::Bench(BenchCommand::Policy(args)) => bench::policy(&args),
        Command::Bench(BenchCommand::Loop(args)) => bench::control_loop(&args),
        Command::Bench(BenchCommand::Sim(args)) => bench::sim(&args),
        Command::Bench(BenchCommand::Train(args)) => bench::train(&args),
        Command::Bench(BenchCommand::Record(args)) => bench::record(&args),
    }
}

/// A progress bar of `len` steps drawn by `template` (indicatif's syntax).
fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    // The templates are literals; a typo in one costs the bar its layout, not the command.
    let style = indicatif::ProgressStyle::with_template(template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    indicatif::ProgressBar::new(len).with_style(style)
}

/// Resolve `--device` and `--precision`, and apply `--threads`.
fn compute(args: &ComputeArgs) -> anyhow::Result<mcr::policy::Compute> {
    if args.threads > 0 {
        mcr::policy::set_threads(args.threads);
    }
    Ok(mcr::policy::Compute { device: mcr::policy::parse_device(&args.device)?, precision: args.precision })
}

/// The live view `--rerun` asks for, drawing `setup`'s workspace and camera; None without it.
fn open_view(arg: &ViewArg, name: &str, setup: &mcr::config::RobotSetup) -> anyhow::Result<Option<mcr::view::View>> {
    let Some(target) = &arg.rerun else { return Ok(None) };
    let scene = mcr::view::Scene { workspace: setup.workspace.clone(), camera: setup.camera.clone() };
    let view = mcr::view::View::open(target, name, &scene)?;
    tracing::info!("rerun view: {target:?}");
    Ok(Some(view))
}

/// Flush the view and say what it dropped; its failure is reported, not the command's.
fn close_view(view: Option<mcr::view::View>) {
    let Some(view) = view else { return };
    let dropped = view.dropped();
    if let Err(e) = view.close() {
        tracing::warn!("{e}");
    }
    if dropped > 0 {
        tracing::warn!("the rerun view dropped {dropped} steps or events: it fell behind, and the loop did not wait for it");
    }
}
