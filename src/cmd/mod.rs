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
mod serve;
mod sim;
pub mod teleop;
mod view;

use crate::cli::{BenchCommand, Command, ComputeArgs, LiveViewArg};

pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Convert(args) => convert::run(&args),
        Command::Encode(args) => encode::run(&args),
        Command::Run(args) => run::run(&args),
        Command::Serve(args) => serve::run(&args),
        Command::Sim(args) => sim::run(&args),
        Command::Teleop(args) => teleop::run(&args),
        Command::Collect(args) => demos::collect(&args),
        Command::Inspect(args) => demos::inspect(&args),
        Command::Export(args) => demos::export(&args),
        Command::Replay(args) => demos::replay(&args),
        Command::Train(args) => learn::train(&args),
        Command::Quantize(args) => learn::quantize(&args),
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
        Command::Bench(BenchCommand::Bundle(args)) => bench::bundle(&args),
        Command::Bench(BenchCommand::Lerobot(args)) => bench::lerobot(&args),
    }
}

/// A progress bar of `len` steps drawn by `template` (indicatif's syntax).
fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    // The templates are literals; a typo in one costs the bar its layout, not the command.
    let style = indicatif::ProgressStyle::with_template(template)
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    indicatif::ProgressBar::new(len).with_style(style)
}

/// Where a launch config's `[control]` runs the network (its threads are set by the caller).
fn config_compute(c: &mcr::config::ControlSection) -> anyhow::Result<mcr::policy::Compute> {
    Ok(mcr::policy::Compute {
        device: mcr::policy::parse_device(&c.device)?,
        precision: c.precision,
        allow_int8: c.allow_int8,
    })
}

/// Resolve `--device` and `--precision`, and apply `--threads`.
fn compute(args: &ComputeArgs) -> anyhow::Result<mcr::policy::Compute> {
    if args.threads > 0 {
        mcr::policy::set_threads(args.threads);
    }
    Ok(mcr::policy::Compute {
        device: mcr::policy::parse_device(&args.device)?,
        precision: args.precision,
        allow_int8: args.allow_int8,
    })
}

/// The view's layout of a cell, its crop the one `policy`'s encoder takes (MCR's for a head
/// that runs on features from elsewhere).
fn layout(
    workspace: &mcr::robot::safety::Workspace,
    camera: &mcr::config::CameraCalibration,
    policy: &mcr::policy::Policy,
) -> mcr::view::CellLayout {
    let scene = mcr::view::CellLayout::new(workspace, camera);
    match policy.encoder() {
        Ok(encoder) => scene.seen_through(&encoder.preprocessor()),
        Err(_) => scene,
    }
}

/// The live view `--rerun` asks for, drawing `scene` (and `attention` over the crop); None
/// without it.
fn open_view(
    arg: &LiveViewArg,
    name: &str,
    scene: &mcr::view::CellLayout,
    attention: Option<mcr::view::SharedAttention>,
) -> anyhow::Result<Option<mcr::view::View>> {
    let Some(target) = &arg.rerun else { return Ok(None) };
    let view = mcr::view::View::open(target, name, scene, attention)?;
    tracing::info!("rerun view: {target:?}");
    Ok(Some(view))
}

/// Views of a run of in-process episodes (`--rerun` on `mcr collect` and `mcr eval`): one
/// recording per episode, named and saved as `mcr view` names and saves them. The episodes run
/// on a simulated clock, so they wait for the view rather than have it drop steps.
struct EpisodeViews {
    target: Option<mcr::view::Target>,
    scene: mcr::view::CellLayout,
    several: bool,
    attention: Option<mcr::view::SharedAttention>,
}

impl EpisodeViews {
    fn new(
        arg: &LiveViewArg,
        scene: mcr::view::CellLayout,
        episodes: u32,
        attention: Option<mcr::view::SharedAttention>,
    ) -> EpisodeViews {
        if let Some(target) = &arg.rerun {
            tracing::info!("rerun view: {target:?}, one recording per episode");
        }
        EpisodeViews { target: arg.rerun.clone(), scene, several: episodes > 1, attention }
    }

    /// The view of episode `name`, None without `--rerun`.
    fn open(&self, name: &str) -> anyhow::Result<Option<mcr::view::View>> {
        let Some(target) = &self.target else { return Ok(None) };
        Ok(Some(
            mcr::view::View::open(
                &target.for_episode(name, self.several),
                name,
                &self.scene,
                self.attention.clone(),
            )?
            .waiting(),
        ))
    }
}

/// Close an episode's view with its verdict, or with why it has none (a failed or interrupted
/// episode is flushed too: the view shows how it went).
fn end_episode_view<E: std::fmt::Display>(view: Option<mcr::view::View>, verdict: Result<bool, E>) {
    let Some(v) = &view else { return };
    let (level, text) = match verdict {
        Ok(true) => (mcr::view::Level::Info, "episode end: succeeded".to_owned()),
        Ok(false) => (mcr::view::Level::Info, "episode end: failed".to_owned()),
        Err(e) => (mcr::view::Level::Error, format!("episode stopped: {e:#}")),
    };
    v.event(mcr::wire::wall_ns(), level, text);
    close_view(view);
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

/// glibc's malloc settings for a command that trains a network on the CPU: freed memory stays in
/// the process instead of going back to the kernel.
const TRAINING_MALLOC: &str = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647";

/// Restart this command with [`TRAINING_MALLOC`] unless `GLIBC_TUNABLES` is already set (the
/// user's, or ours after the restart). libtorch allocates through malloc, and glibc gives each
/// block over 32 MB a fresh mapping that the kernel zeroes page by page on first touch; a training
/// step's activations are many such blocks, so a ResNet-18 pre-training step on two cores spent a
/// quarter of its time in the kernel. The settings can only be read at start-up (`mallopt` needs
/// unsafe code), hence `exec`: the same process, arguments and terminal, so nothing is left
/// behind. The cost is a higher peak resident size (4.7 GB against 3.3 GB for that step), held
/// until exit.
fn keep_freed_memory() {
    if !cfg!(all(target_os = "linux", target_env = "gnu"))
        || std::env::var_os("GLIBC_TUNABLES").is_some()
    {
        return;
    }
    use std::os::unix::process::CommandExt;
    let Ok(exe) = std::env::current_exe() else { return };
    let err = std::process::Command::new(&exe)
        .args(std::env::args_os().skip(1))
        .env("GLIBC_TUNABLES", TRAINING_MALLOC)
        .exec();
    // Only speed is lost: carry on with the allocator as it is.
    tracing::warn!("could not restart {} with GLIBC_TUNABLES={TRAINING_MALLOC} ({err}); training with glibc's default allocator settings", exe.display());
}
