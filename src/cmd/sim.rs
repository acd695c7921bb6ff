//! `mcr sim`: the stand-in cell as a ROS 2 node, until SIGINT/SIGTERM or --duration-s.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;

use mcr::config::SimSetup;

use crate::cli::SimArgs;

pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    let setup = SimSetup::load(&args.config)?;
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    let scene = mcr::view::CellLayout::new(&setup.workspace, &setup.camera);
    let view = super::open_view(&args.view, &format!("mcr sim {}", args.task), &scene, None)?;
    let options =
        mcr::sim::node::Options { duration_s: args.duration_s, as_real_cell: args.as_real_cell };
    let ran = mcr::sim::node::run(
        &setup,
        args.task,
        args.start.at(args.seed)?,
        setup.domain_id()?,
        &stop,
        &options,
        view.as_ref(),
    );
    super::close_view(view);
    tracing::info!("stopped: {}", ran?.summary());
    Ok(())
}
