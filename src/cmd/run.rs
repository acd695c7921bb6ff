//! `mcr run`: the policy node on the robot. Loads the launch config and the policy, starts the
//! ROS thread, and runs the control runtime at the configured rate until SIGINT, SIGTERM or
//! SIGHUP, then sends a zero command and exits.

use std::time::Duration;

use anyhow::{bail, Context};

use mcr::config::{OutputInterface, QosChoice, RobotSetup};
use mcr::control::runtime::Plain;
use mcr::control::{ControlStep, OutputSettings, StepConfig};
use mcr::fault::Fault;
use mcr::policy::{self, Policy};
use mcr::robot::joints::JointMap;
use mcr::robot::safety::SafetyFilter;
use mcr::ros::{ImageLimits, PolicyNodeSpec, RosLink};

use crate::cli::RunArgs;

/// The ROS link, control step and output settings a launch config describes, around `actor`.
/// `camera_info_topic` is subscribed for recording only (teleop). `features_dim`: the actor is a
/// policy taking features of this length from an encoder host (`[encoder] remote`, see
/// [`remote_features`]). `MCR_FAULT` arms an injected fault (tests only).
pub fn build<A: mcr::control::Actor>(
    setup: &RobotSetup,
    actor: A,
    domain_id: u16,
    camera_info_topic: Option<String>,
    features_dim: Option<usize>,
) -> anyhow::Result<(RosLink, ControlStep<A>, OutputSettings)> {
    let c = &setup.config;
    let (image_topic, image_qos) = match (&c.encoder, features_dim) {
        (Some(e), Some(_)) => (e.remote.topic.clone(), QosChoice::BestEffort),
        (Some(_), None) => bail!(
            "{}: [encoder] remote is for running a policy on features from mcr serve; this command needs the camera's own frames: remove the section",
            setup.path.display()
        ),
        (None, _) => (c.camera.image_topic.clone(), c.camera.qos),
    };
    let fault = Fault::from_env().map_err(anyhow::Error::msg)?;
    if let Some(f) = fault {
        tracing::warn!(
            "FAULT INJECTION ARMED ({}): {f:?}; this node is under test, never on a robot",
            mcr::fault::ENV
        );
    }
    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let out = OutputSettings::for_config(c);
    let h = out.deadman_horizon().as_millis();
    match out.interface {
        OutputInterface::JointTrajectory => tracing::info!("deadman: every command ends at rest {h} ms after it is sent, on the robot's side"),
        OutputInterface::JointVelocity => {
            tracing::warn!("raw joint velocities never time out on the robot's side; relying on the external {h} ms timeout the config names")
        }
        OutputInterface::Twist => tracing::info!("deadman: MoveIt Servo's incoming_command_timeout ({h} ms by the config) stops the arm if commands stop"),
        OutputInterface::Pose => tracing::info!("pose targets: a silent mcr leaves the arm at its last target, one period of motion away"),
    }
    tracing::info!(
        "safety filter: every command is checked over the {h} ms the robot carries it on its own"
    );
    let link = RosLink::start(PolicyNodeSpec {
        domain_id,
        node_name: c.ros.node_name.clone(),
        image_topic: image_topic.clone(),
        image_qos,
        joints_topic: c.joints.topic.clone(),
        joints_qos: c.joints.qos,
        gripper_state_topic: c.joints.gripper_topic.clone(),
        image_limits: ImageLimits::for_camera(&c.camera),
        features_dim,
        output: c.output.interface,
        output_topic: c.output.topic.clone(),
        gripper_topic: c.gripper.command_topic.clone(),
        camera_info_topic,
        fault,
    })?;
    let joint_map = JointMap {
        gripper_joint: c.gripper.joint_name.clone(),
        gripper_closed_rad: c.gripper.closed_position_rad,
        ignored: c.joints.ignored_names.clone(),
    };
    let step_config = StepConfig {
        period,
        trigger: c.control.trigger,
        max_image_age: Duration::from_millis(c.camera.max_age_ms),
        max_joint_age: Duration::from_millis(c.joints.max_age_ms),
        max_gripper_age: Duration::from_millis(c.joints.gripper_max_age_ms),
        clock_tolerance: Duration::from_millis(c.camera.clock_tolerance_ms),
        image_topic,
        joints_topic: c.joints.topic.clone(),
        remote_features: features_dim.is_some(),
    };
    let control = ControlStep::new(
        actor,
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), out.safety_horizon()),
        joint_map,
        step_config,
    )
    .with_fault(fault);
    Ok((link, control, out))
}

/// For a launch config with `[encoder] remote`: the length of the features `policy` takes from
/// the encoder host, once the config's expected encoder (if it names one) is the bundle's.
/// None without the section.
pub fn remote_features(setup: &RobotSetup, policy: &Policy) -> anyhow::Result<Option<usize>> {
    let Some(e) = &setup.config.encoder else { return Ok(None) };
    let bundle = &policy.manifest().encoder;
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
        "split deployment: features from an encoder host on {} (encoder sha256 {}, preprocessing {}), aged by their source image's stamp",
        e.remote.topic,
        &bundle.sha256[..12.min(bundle.sha256.len())],
        policy::preprocess::VERSION
    );
    Ok(Some(bundle.feature_dim))
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    if c.control.threads > 0 {
        policy::set_threads(c.control.threads);
    }
    let compute = super::config_compute(&c.control)?;
    let policy = Policy::load(&args.policy, compute)
        .with_context(|| format!("loading policy {}", args.policy.display()))?;
    policy.check_rate(c.control.rate_hz).with_context(|| args.config.display().to_string())?;
    tracing::info!(
        "policy {} with encoder {} on {:?} ({:?})",
        args.policy.display(),
        policy.encoder().source(),
        compute.device,
        policy.encoder().precision()
    );

    let features = remote_features(&setup, &policy)?;
    let (link, mut control, out) = build(&setup, policy, setup.domain_id()?, None, features)?;
    tracing::info!(
        "control loop at {} Hz; {:?} commands on {}",
        c.control.rate_hz,
        c.output.interface,
        c.output.topic
    );
    let view = super::open_view(
        &args.view,
        "mcr run",
        &mcr::view::Scene::new(&setup.workspace, &setup.camera),
        None,
    )?;
    let finished =
        mcr::view::run_viewed(&mut control, &link, &out, &mut Plain, None, view.as_ref());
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
