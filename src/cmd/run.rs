//! `mcr run`: the policy node on the robot. Loads the launch config and the policy, starts the
//! ROS thread, and runs the control runtime at the configured rate until SIGINT, SIGTERM or
//! SIGHUP, then sends a zero command and exits.

use std::path::Path;

use anyhow::{bail, Context};

use mcr::config::RobotSetup;
use mcr::control::runtime::NoHooks;
use mcr::control::{ControlStep, OutputSettings, StepConfig};
use mcr::fault::Fault;
use mcr::policy::{self, Compute, Policy};
use mcr::robot::safety::SafetyFilter;
use mcr::ros::{PolicyNodeSpec, RosLink};

use crate::cli::RunArgs;

/// The ROS link, control step and output settings a launch config describes, around `actor`.
/// `camera_info_topic` is subscribed for recording only (teleop). `features_dim`: the actor is a
/// policy taking features of this length from an encoder host (`[encoder] remote`, see
/// [`load_policy`]). `MCR_FAULT` arms an injected fault (tests only).
pub fn build<A: mcr::control::Actor>(
    setup: &RobotSetup,
    actor: A,
    domain_id: u16,
    camera_info_topic: Option<String>,
    features_dim: Option<usize>,
) -> anyhow::Result<(RosLink, ControlStep<A>, OutputSettings)> {
    let c = &setup.config;
    let image = setup.image_stream(features_dim.is_some())?;
    let fault = Fault::from_env()?;
    if let Some(f) = fault {
        tracing::warn!(
            "FAULT INJECTION ARMED ({}): {f:?}; this node is under test, never on a robot",
            mcr::fault::ENV
        );
    }
    let out = OutputSettings::for_config(c);
    out.log_deadman();
    let step_config = StepConfig::for_config(c, image.0.clone(), features_dim.is_some());
    let spec =
        PolicyNodeSpec::for_config(c, domain_id, image, features_dim, camera_info_topic, fault);
    let link = RosLink::start(spec)?;
    let filter =
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), out.safety_horizon());
    let control = ControlStep::new(actor, filter, c.joint_map(), step_config).with_fault(fault);
    Ok((link, control, out))
}

/// The policy in `dir` as a launch config runs it, checked against the config's rate, and the
/// length of the features it takes from an encoder host where the config has `[encoder]
/// remote` (None without the section). With features from an encoder host the encoder stays
/// there: this PC loads the head only, once the config's expected encoder (if it names one) is
/// the bundle's.
pub fn load_policy(
    setup: &RobotSetup,
    dir: &Path,
    compute: Compute,
) -> anyhow::Result<(Policy, Option<usize>)> {
    let c = &setup.config;
    let policy = match c.encoder {
        Some(_) => Policy::load_for_features(dir, compute),
        None => Policy::load(dir, compute),
    }
    .with_context(|| format!("loading policy {}", dir.display()))?;
    policy.check_rate(c.control.rate_hz).with_context(|| setup.path.display().to_string())?;
    let bundle = &policy.manifest().encoder;
    let Some(e) = &c.encoder else {
        let encoder = policy.encoder()?;
        tracing::info!(
            "policy {} with encoder {} on {:?} ({:?})",
            dir.display(),
            encoder.source(),
            compute.device,
            encoder.precision()
        );
        return Ok((policy, None));
    };
    if let Some(expected) = &e.remote.sha256 {
        if *expected != bundle.sha256 {
            bail!(
                "{}: encoder.remote.sha256 is {expected}, but the policy's head was trained on encoder {}: point the config at this bundle's encoder, or run the bundle it names",
                setup.path.display(),
                bundle.sha256
            );
        }
    }
    tracing::info!(
        "split deployment: policy {} (its head; the encoder runs on the encoder host) on features from {} (encoder sha256 {}, preprocessing {}), aged by their source image's stamp",
        dir.display(),
        e.remote.topic,
        &bundle.sha256[..12.min(bundle.sha256.len())],
        bundle.preprocess
    );
    let features = bundle.feature_dim;
    Ok((policy, Some(features)))
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    if c.control.threads > 0 {
        policy::set_threads(c.control.threads);
    }
    let compute = super::config_compute(&c.control)?;
    let (policy, features) = load_policy(&setup, &args.policy, compute)?;
    let scene = super::layout(&setup.workspace, &setup.camera, &policy);
    let (link, mut control, out) = build(&setup, policy, setup.domain_id()?, None, features)?;
    tracing::info!(
        "control loop at {} Hz; {:?} commands on {}",
        c.control.rate_hz,
        c.output.interface,
        c.output.topic
    );
    let view = super::open_view(&args.view, "mcr run", &scene, None)?;
    let finished =
        mcr::view::run_viewed(&mut control, &link, &out, &mut NoHooks, None, view.as_ref());
    let counters = link.counters.summary();
    link.shutdown();
    super::close_view(view);
    let mut finished = finished?;
    tracing::info!(
        "whole run ({:?}): {}; {counters}",
        finished.ending,
        finished.stats.summary_and_reset()
    );
    Ok(())
}
