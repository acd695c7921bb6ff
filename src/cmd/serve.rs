//! `mcr serve`: the encoder host of a split deployment. Loads the launch config and the bundle,
//! starts the ROS thread (camera in, features out) and serves until SIGINT or SIGTERM.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use mcr::config::{ImageTransport, RobotSetup};
use mcr::fault::Fault;
use mcr::policy::{self, Policy};
use mcr::ros::features::{EncoderNode, EncoderNodeSpec};
use mcr::ros::ImageLimits;

use crate::cli::ServeArgs;

pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    let encoder = c.encoder.as_ref().with_context(|| {
        format!("{}: mcr serve publishes features where [encoder] remote.topic says, and the config has no [encoder] section", args.config.display())
    })?;
    let remote = &encoder.remote;
    let fault = Fault::from_env()?;
    if let Some(f) = fault {
        tracing::warn!(
            "FAULT INJECTION ARMED ({}): {f:?}; this node is under test",
            mcr::fault::ENV
        );
    }
    if c.control.threads > 0 {
        policy::set_threads(c.control.threads);
    }
    let compute = super::config_compute(&c.control)?;
    let mut policy = Policy::load(&args.policy, compute)
        .with_context(|| format!("loading policy {}", args.policy.display()))?;
    if let Some(expected) = &remote.sha256 {
        anyhow::ensure!(
            *expected == policy.manifest().encoder.sha256,
            "{}: encoder.remote.sha256 is {expected}, but {} carries encoder {}: serve the bundle the robot PC runs",
            args.config.display(),
            args.policy.display(),
            policy.manifest().encoder.sha256
        );
    }
    let node = EncoderNode::start(EncoderNodeSpec {
        domain_id: setup.domain_id()?,
        node_name: format!("{}_encoder", c.ros.node_name),
        image_topic: c.camera.image_topic.clone(),
        transport: encoder.image_transport,
        image_qos: c.camera.qos,
        image_limits: ImageLimits::for_camera(&c.camera),
        features_topic: remote.topic.clone(),
    })?;
    let camera = match encoder.image_transport {
        ImageTransport::Raw => c.camera.image_topic.clone(),
        ImageTransport::Compressed => format!("{}/compressed (JPEG)", c.camera.image_topic),
    };
    tracing::info!(
        "serving features of {} (encoder {} on {:?}, {:?}) from {camera} to {}",
        args.policy.display(),
        policy.encoder()?.source(),
        compute.device,
        policy.encoder()?.precision(),
        remote.topic
    );
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let mut stats = mcr::serve::serve(
        &mut policy,
        &node,
        &stop,
        period,
        Duration::from_secs_f64(c.control.summary_period_s),
        fault,
    )?;
    tracing::info!("stopped: {}", stats.summary_and_reset());
    Ok(())
}
