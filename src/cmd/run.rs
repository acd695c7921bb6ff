//! `mcr run`: the policy node on the robot. Loads the launch config and the policy, starts the
//! ROS thread, and runs the control step at the configured rate until SIGINT or SIGTERM, then
//! sends a zero command and exits.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context};

use mcr::config::RobotSetup;
use mcr::control::{to_outbound, ControlStep, LoopStats, StepConfig};
use mcr::policy::{self, Compute, Policy};
use mcr::robot::joints::JointMap;
use mcr::robot::safety::{SafeCommand, SafetyFilter};
use mcr::ros::{PolicyNodeSpec, RosLink};
use mcr::stats::LogLimiter;

use crate::cli::RunArgs;

fn wall_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    if c.control.threads > 0 {
        policy::set_threads(c.control.threads);
    }
    let compute = Compute { device: policy::parse_device(&c.control.device)?, precision: c.control.precision };
    let policy = Policy::load(&args.policy, compute).with_context(|| format!("loading policy {}", args.policy.display()))?;
    let trained_hz = policy.manifest().control_rate_hz;
    if (trained_hz - c.control.rate_hz).abs() > 1e-9 {
        bail!(
            "{} runs at {} Hz but the policy's actions are per-step deltas at {trained_hz} Hz; set control.rate_hz = {trained_hz}",
            args.config.display(),
            c.control.rate_hz
        );
    }
    tracing::info!("policy {} with encoder {} on {:?} ({:?})", args.policy.display(), policy.encoder().source(), compute.device, compute.precision);

    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop)).context("installing signal handlers")?;
    }
    let link = RosLink::start(PolicyNodeSpec {
        domain_id: setup.domain_id()?,
        node_name: c.ros.node_name.clone(),
        image_topic: c.camera.image_topic.clone(),
        image_qos: c.camera.qos,
        joints_topic: c.joints.topic.clone(),
        joints_qos: c.joints.qos,
        output: c.output.interface,
        output_topic: c.output.topic.clone(),
        gripper_topic: c.gripper.command_topic.clone(),
    })?;

    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let joint_map = JointMap { gripper_joint: c.gripper.joint_name.clone(), gripper_closed_rad: c.gripper.closed_position_rad, ignored: c.joints.ignored_names.clone() };
    let step_config = StepConfig {
        period,
        max_image_age: Duration::from_millis(c.camera.max_age_ms),
        max_joint_age: Duration::from_millis(c.joints.max_age_ms),
        image_topic: c.camera.image_topic.clone(),
        joints_topic: c.joints.topic.clone(),
    };
    let mut control = ControlStep::new(policy, SafetyFilter::new(setup.limits.clone(), setup.workspace.clone()), joint_map, step_config);
    let mut stats = LoopStats::default();
    let mut log = LogLimiter::new(Duration::from_secs(2));
    let summary_every = Duration::from_secs_f64(c.control.summary_period_s);
    let mut last_summary = Instant::now();
    let mut holding: Option<&'static str> = None;
    let mut last_tick: Option<Instant> = None;
    let mut next = Instant::now();
    tracing::info!("control loop at {} Hz; {:?} commands on {}", c.control.rate_hz, c.output.interface, c.output.topic);

    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        let out = control.step(now, link.images.get().as_deref(), link.joints.get().as_deref());
        for m in to_outbound(&out.command, c.output.interface, &c.output.frame_id, wall_ns(), c.gripper.closed_position_rad) {
            link.send(m);
        }
        match (&out.hold, holding) {
            (Some(h), None) => {
                tracing::warn!("holding still: {h}; check {} and {}", c.camera.image_topic, c.joints.topic);
                holding = Some(h.key());
            }
            (Some(h), Some(_)) => log.warn(h.key(), now, &format!("still holding: {h}")),
            (None, Some(_)) => {
                tracing::info!("streams fresh again; resuming motion");
                holding = None;
            }
            (None, None) => {}
        }
        stats.record(&out, last_tick.map(|t| now - t), period);
        last_tick = Some(now);
        if now.duration_since(last_summary) >= summary_every {
            tracing::info!("{}", stats.summary_and_reset());
            last_summary = now;
        }
        next += period;
        let after = Instant::now();
        if next > after {
            std::thread::sleep(next - after);
        } else {
            stats.overruns += 1;
            next = after;
        }
    }

    tracing::info!("stopping: sending a zero command");
    let zero = SafeCommand::zero(nalgebra::Isometry3::identity());
    for m in to_outbound(&zero, c.output.interface, &c.output.frame_id, wall_ns(), c.gripper.closed_position_rad) {
        link.send(m);
    }
    link.shutdown();
    tracing::info!("{}", stats.summary_and_reset());
    Ok(())
}
