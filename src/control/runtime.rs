//! The one control loop of every ROS-side command (`mcr run`, `mcr teleop`, `mcr eval --robot`,
//! `mcr bench`): it owns pacing, signals, the latched emergency stop, holds and their logs, the
//! statistics, the ROS thread's health and the final zero. What differs between the commands
//! comes in through [`Hooks`]: what the actor gets this tick (the policy, the keyboard, a script)
//! and what happens after a step (recording, drawing).
//!
//! However the loop ends (a signal, the operator, a hook's error, a panic in the step or a hook,
//! the ROS thread's death), the zero command is queued and set as the link's final command,
//! which the ROS thread publishes after everything else, and a panic or a dead ROS thread is an
//! error for the caller to exit non-zero with. Where mcr itself dies, the robot side's own
//! deadman (the trajectory's horizon, Servo's timeout) is what stops the arm: see the README.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{stop_outbound, to_outbound, Actor, ControlStep, Hold, Now, OutputSettings, StepOutput};
use crate::msg;
use crate::ros::RosLink;
use crate::stats::{LogLimiter, Percentiles};
use crate::wire::Received;

/// What the operator (or script) wants of this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Directive {
    Continue,
    /// Latch the emergency stop: zero commands, nothing to the gripper, until `Resume`.
    EmergencyStop,
    Resume,
    /// End the loop (with the final zero).
    Quit,
}

/// One finished tick, for the after-step hook.
pub struct Tick<'a> {
    pub now: Instant,
    /// The stamp put on the tick's command.
    pub stamp_ns: i64,
    pub output: &'a StepOutput,
    /// When the image the step used arrived.
    pub image_at: Option<Instant>,
    pub joints: Option<&'a Received<msg::JointState>>,
}

/// What a command adds to the loop.
pub trait Hooks<A: Actor> {
    /// Anything that says what went wrong (the binary's hooks use `anyhow::Error`).
    type Error: std::fmt::Debug + std::fmt::Display + Send + Sync + 'static;

    /// Before the step: read the operator's input and hand the actor what it acts on.
    fn before_step(&mut self, _now: Instant, _actor: &mut A, _link: &RosLink) -> Result<Directive, Self::Error> {
        Ok(Directive::Continue)
    }

    /// After the step's command went out: record it, draw it.
    fn after_step(&mut self, _tick: &Tick<'_>) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// Nothing added: `mcr run`.
pub struct Plain;

impl<A: Actor> Hooks<A> for Plain {
    type Error = std::convert::Infallible;
}

/// How the loop ended, when it ended by design.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    Signal(i32),
    Quit,
    StepLimit,
}

#[derive(Debug)]
pub enum RuntimeError<E> {
    Panicked(String),
    RosThreadDied,
    Hook(E),
    Signals(std::io::Error),
}

impl<E: std::fmt::Display> std::fmt::Display for RuntimeError<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RuntimeError::Panicked(why) => write!(f, "the control loop panicked ({why}); the zero command was sent"),
            RuntimeError::RosThreadDied => {
                write!(f, "the ROS thread stopped; nothing more reaches the robot (the robot side's deadman stops it); see the log above for why")
            }
            RuntimeError::Hook(e) => e.fmt(f),
            RuntimeError::Signals(e) => write!(f, "installing the signal handlers: {e}"),
        }
    }
}

impl<E: std::fmt::Debug + std::fmt::Display> std::error::Error for RuntimeError<E> {}

/// The loop's outcome: how it ended and its statistics.
#[derive(Debug)]
pub struct Finished {
    pub ending: Ending,
    pub stats: LoopStats,
}

/// The signals that end a loop: Ctrl-C, a service stop, an ssh session that drops.
const SIGNALS: [i32; 3] = [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP];

/// Run `control` at its period on `link` until a signal, the hooks' `Quit`, `max_steps`, or a
/// failure; always ends with the zero command.
pub fn run<A: Actor, H: Hooks<A>>(
    control: &mut ControlStep<A>,
    link: &RosLink,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
) -> Result<Finished, RuntimeError<H::Error>> {
    let signal = Arc::new(AtomicUsize::new(0));
    for s in SIGNALS {
        signal_hook::flag::register_usize(s, Arc::clone(&signal), s as usize).map_err(RuntimeError::Signals)?;
    }
    let mut state = LoopState::new(control.config().period);
    let result = (|| loop {
        let raised = signal.load(Ordering::SeqCst);
        if raised != 0 {
            tracing::info!("signal {raised}: stopping");
            return Ok(Ending::Signal(raised as i32));
        }
        if max_steps.is_some_and(|m| state.total.steps >= m) {
            return Ok(Ending::StepLimit);
        }
        if !link.alive() {
            tracing::error!("the ROS thread has stopped: holding; nothing more reaches the robot");
            return Err(RuntimeError::RosThreadDied);
        }
        let tick = catch_unwind(AssertUnwindSafe(|| state.tick(control, link, out, hooks))).map_err(|p| RuntimeError::Panicked(panic_message(&p)))?;
        if tick.map_err(RuntimeError::Hook)? == Directive::Quit {
            return Ok(Ending::Quit);
        }
        if state.pacer.wait() {
            state.stats.overruns += 1;
            state.total.overruns += 1;
        }
    })();
    tracing::info!("stopping: sending a zero command");
    let stop = stop_outbound(state.joints.as_ref(), out, crate::wire::wall_ns());
    for m in stop.iter().cloned() {
        link.send(m);
    }
    link.set_final(stop);
    result.map(|ending| Finished { ending, stats: state.total })
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>().map(|s| (*s).to_owned()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic without a message".into())
}

struct LoopState {
    stats: LoopStats,
    total: LoopStats,
    log: LogLimiter,
    last_summary: Instant,
    holding: bool,
    estopped: bool,
    last_tick: Option<Instant>,
    pacer: Pacer,
    /// The newest joints a step read: where the final zero holds the arm.
    joints: Option<[f64; 6]>,
}

impl LoopState {
    fn new(period: Duration) -> LoopState {
        LoopState {
            stats: LoopStats::default(),
            total: LoopStats::default(),
            log: LogLimiter::new(Duration::from_secs(2)),
            last_summary: Instant::now(),
            holding: false,
            estopped: false,
            last_tick: None,
            pacer: Pacer::new(period),
            joints: None,
        }
    }

    fn tick<A: Actor, H: Hooks<A>>(
        &mut self,
        control: &mut ControlStep<A>,
        link: &RosLink,
        out: &OutputSettings,
        hooks: &mut H,
    ) -> Result<Directive, H::Error> {
        let now = Now::read();
        let directive = hooks.before_step(now.mono, control.actor_mut(), link)?;
        match directive {
            Directive::EmergencyStop if !self.estopped => {
                tracing::warn!("EMERGENCY STOP: zero commands until the operator resumes");
                self.estopped = true;
            }
            Directive::Resume if self.estopped => {
                tracing::info!("emergency stop released by the operator");
                self.estopped = false;
            }
            Directive::Quit => return Ok(Directive::Quit),
            _ => {}
        }
        let image = link.images.get();
        let joints = link.joints.get();
        // Latched: the step does not run at all, so nothing it would filter (a hold that is a
        // move back into the box, a gripper command) goes out.
        let output = if self.estopped { control.hold(Hold::EmergencyStop) } else { control.step(now, image.as_deref(), joints.as_deref()) };
        self.joints = output.joints;
        let stamp_ns = crate::wire::wall_ns();
        for m in to_outbound(&output, out, stamp_ns) {
            link.send(m);
        }
        link.set_final(stop_outbound(output.joints.as_ref(), out, stamp_ns));
        hooks.after_step(&Tick { now: now.mono, stamp_ns, output: &output, image_at: image.as_ref().map(|i| i.at), joints: joints.as_deref() })?;
        self.note(&output, now.mono, control, link, out);
        Ok(directive)
    }

    fn note<A: Actor>(&mut self, output: &StepOutput, now: Instant, control: &ControlStep<A>, link: &RosLink, out: &OutputSettings) {
        let c = control.config();
        match (&output.hold, self.holding) {
            (Some(h), false) => {
                tracing::warn!("holding still: {h}; check {} and {}", c.image_topic, c.joints_topic);
                self.holding = true;
            }
            (Some(h), true) => self.log.warn(h.key(), now, &format!("still holding: {h}")),
            (None, true) => {
                tracing::info!("streams fresh again; resuming motion");
                self.holding = false;
            }
            (None, false) => {}
        }
        let dt = self.last_tick.map(|t| now - t);
        self.stats.record(output, dt, c.period);
        self.total.record(output, dt, c.period);
        self.last_tick = Some(now);
        if now.duration_since(self.last_summary) >= out.summary_period {
            tracing::info!("{}; {}", self.stats.summary_and_reset(), link.counters.summary());
            self.last_summary = now;
        }
    }
}

/// Fixed-rate pacing: sleeps to the next tick; a tick already past is an overrun, and the
/// schedule restarts from now rather than racing to catch up.
pub struct Pacer {
    next: Instant,
    period: Duration,
}

impl Pacer {
    pub fn new(period: Duration) -> Pacer {
        Pacer { next: Instant::now(), period }
    }

    /// Wait for the next tick; true when this one overran.
    pub fn wait(&mut self) -> bool {
        self.next += self.period;
        let now = Instant::now();
        if self.next > now {
            std::thread::sleep(self.next - now);
            false
        } else {
            self.next = now;
            true
        }
    }
}

/// Per-step timing, summarised every few seconds and at exit.
#[derive(Debug, Default)]
pub struct LoopStats {
    pub image_age: Vec<Duration>,
    pub inference: Vec<Duration>,
    pub period: Vec<Duration>,
    pub jitter: Vec<Duration>,
    pub holds: std::collections::BTreeMap<&'static str, u64>,
    pub overruns: u64,
    pub steps: u64,
}

impl LoopStats {
    pub fn record(&mut self, out: &StepOutput, period: Option<Duration>, nominal: Duration) {
        self.steps += 1;
        if let Some(a) = out.image_age {
            self.image_age.push(a);
        }
        if let Some(i) = out.inference {
            self.inference.push(i);
        }
        if let Some(p) = period {
            self.period.push(p);
            self.jitter.push(p.abs_diff(nominal));
        }
        if let Some(h) = &out.hold {
            *self.holds.entry(h.key()).or_default() += 1;
        }
    }

    /// One line for the log, then start over.
    pub fn summary_and_reset(&mut self) -> String {
        let fmt = |name: &str, v: &[Duration]| match Percentiles::of(v) {
            Some(p) => format!("{name} p50 {:.1} / p99 {:.1} ms", p.median_ms, p.p99_ms),
            None => format!("{name} -"),
        };
        let holds = if self.holds.is_empty() { "none".to_owned() } else { format!("{:?}", self.holds) };
        let line = format!(
            "{} steps: {}, {}, {}, {}; holds {holds}; overruns {}",
            self.steps,
            fmt("image age", &self.image_age),
            fmt("inference", &self.inference),
            fmt("period", &self.period),
            fmt("jitter", &self.jitter),
            self.overruns
        );
        *self = LoopStats::default();
        line
    }
}
