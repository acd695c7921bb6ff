//! `mcr view`: recorded episodes into rerun.

use anyhow::Context;

use crate::cli::ViewArgs;
use mcr::record::{episode_files, Episode};

pub fn run(args: &ViewArgs) -> anyhow::Result<()> {
    let setup = mcr::config::RobotSetup::load(&args.config)?;
    let episodes = episode_files(&args.path)?
        .iter()
        .map(|p| Episode::open(p).with_context(|| format!("opening {}", p.display())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    anyhow::ensure!(!episodes.is_empty(), "no .mcap episodes in {}", args.path.display());
    let scene = mcr::view::CellLayout::new(&setup.workspace, &setup.camera);
    let drawn = mcr::view::recorded(&episodes, &args.rerun, &scene)?;
    for (e, steps) in episodes.iter().zip(drawn) {
        println!("{}: {steps} steps", e.path.display());
    }
    Ok(())
}
