//! The one control loop: `mcr run`, `mcr teleop`, `mcr eval --robot` and `mcr bench` run it on
//! the ROS link and the wall clock ([`run`]), in-process episodes on the MuJoCo cell and its
//! simulated clock (`sim::episode`, through [`run_on`] and a [`Link`] of its own). It owns
//! pacing (the link's), signals, the latched emergency stop, holds and their logs, the
//! statistics, the link's health and the final zero. What differs between the commands comes in
//! through [`Hooks`]: what the actor gets this tick (the policy, the keyboard, a script, recorded
//! actions) and what happens after a step (recording, drawing, judging an episode).
//!
//! However the loop ends (a signal, the operator, a hook's error, a panic in the step or a hook,
//! the link's failure), the zero command is sent and set as the link's final command, which the
//! ROS thread publishes after everything else, and a panic or a broken link is an error for the
//! caller to exit non-zero with. Where mcr itself dies, the robot side's own deadman (the
//! trajectory's horizon, Servo's timeout) is what stops the arm: see docs/real-cell.md.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

use super::{
    stop_outbound, to_outbound, Actor, ControlStep, Hold, Now, OutputSettings, StepOutput,
};
use crate::config::Trigger;
use crate::msg;
use crate::ros::{Latest, RosLink};
use crate::stats::{LogLimiter, Percentiles};
use crate::wire::{Outbound, Received, StampedFrame};

/// The loop's two edges and its clock: where the newest image and joint state come from, where
/// commands go, and how the time between ticks passes.
pub trait Link {
    /// The clocks at this moment.
    fn now(&self) -> Now;
    fn image(&self) -> Option<Arc<Received<StampedFrame>>>;
    fn joints(&self) -> Option<Arc<Received<msg::JointState>>>;
    /// The gripper's own joint state, where the cell publishes it apart from the arm's.
    fn gripper(&self) -> Option<Arc<Received<msg::JointState>>> {
        None
    }
    /// Hand a command on; never blocks.
    fn send(&mut self, m: Outbound);
    /// What goes out last, after everything sent, however the loop ends.
    fn set_final(&mut self, messages: Vec<Outbound>);
    /// Why nothing more reaches the arm, once that is so.
    fn broken(&self) -> Option<String>;
    /// Until the next tick (on the robot, sleeping to it; in the in-process stand-in, running
    /// the physics up to it); true when this one overran.
    fn next_tick(&mut self) -> bool;
    /// The link's counters, for the periodic summary.
    fn summary(&self) -> String;
    /// The task object's position in the base frame, where the link knows it (the in-process
    /// stand-in; a robot does not), for views.
    fn object_position(&self) -> Option<[f64; 3]> {
        None
    }
}

/// The robot's link: the ROS thread, the wall clock, sleeping to each tick.
pub struct RealTime<'a> {
    link: &'a RosLink,
    pacer: Pacer,
}

impl Link for RealTime<'_> {
    fn now(&self) -> Now {
        Now::read()
    }

    fn image(&self) -> Option<Arc<Received<StampedFrame>>> {
        self.link.images.get()
    }

    fn joints(&self) -> Option<Arc<Received<msg::JointState>>> {
        self.link.joints.get()
    }

    fn gripper(&self) -> Option<Arc<Received<msg::JointState>>> {
        self.link.gripper_states.get()
    }

    fn send(&mut self, m: Outbound) {
        self.link.send(m);
    }

    fn set_final(&mut self, messages: Vec<Outbound>) {
        self.link.set_final(messages);
    }

    fn broken(&self) -> Option<String> {
        (!self.link.alive())
            .then(|| "the ROS thread stopped: nothing more reaches the robot (the robot side's deadman stops it); see the log above for why".to_owned())
    }

    fn next_tick(&mut self) -> bool {
        self.pacer.wait(&self.link.images)
    }

    fn summary(&self) -> String {
        self.link.counters.summary()
    }
}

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
    /// The image the step used (when it arrived: `.at`).
    pub image: Option<&'a Arc<Received<StampedFrame>>>,
    pub joints: Option<&'a Received<msg::JointState>>,
    /// The gripper's own joint state, where it has a topic of its own.
    pub gripper: Option<&'a Received<msg::JointState>>,
}

/// What a command adds to the loop.
pub trait Hooks<A: Actor, L: Link> {
    /// Anything that says what went wrong (the binary's hooks use `anyhow::Error`).
    type Error: std::fmt::Debug + std::fmt::Display + Send + Sync + 'static;

    /// Before the step: read the operator's input (or the scene, for a script) and hand the
    /// actor what it acts on.
    fn before_step(
        &mut self,
        _now: Instant,
        _actor: &mut A,
        _link: &mut L,
    ) -> Result<Directive, Self::Error> {
        Ok(Directive::Continue)
    }

    /// After the step's command went out: record it, draw it.
    fn after_step(&mut self, _tick: &Tick<'_>) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// Nothing added: `mcr run`.
pub struct NoHooks;

impl<A: Actor, L: Link> Hooks<A, L> for NoHooks {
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
    /// The link's own account of why nothing more reaches the arm.
    LinkDown(String),
    Hook(E),
    Signals(std::io::Error),
}

impl<E: std::fmt::Display> std::fmt::Display for RuntimeError<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RuntimeError::Panicked(why) => {
                write!(f, "the control loop panicked ({why}); the zero command was sent")
            }
            RuntimeError::LinkDown(why) => f.write_str(why),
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

/// Run `control` at its period on the robot's `link` until a signal, the hooks' `Quit`,
/// `max_steps`, or a failure; always ends with the zero command.
///
/// From this loop on, a signal no longer ends the process: a second Ctrl-C while the caller
/// closes its episode file after the loop is noted, not fatal, and a later loop ends at once.
pub fn run<'l, A: Actor, H: Hooks<A, RealTime<'l>>>(
    control: &mut ControlStep<A>,
    link: &'l RosLink,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
) -> Result<Finished, RuntimeError<H::Error>> {
    let signals = Signals::get().map_err(RuntimeError::Signals)?;
    signals.stay_inside();
    let config = control.config();
    let paced = if config.remote_features { Paced::Features } else { Paced::Camera };
    let pacer = Pacer::new(config.period, config.trigger, paced);
    run_with(control, &mut RealTime { link, pacer }, out, hooks, max_steps, &signals.raised)
}

/// [`run`] on any [`Link`]. A signal ends the loop only while it runs: outside it (between
/// in-process episodes, while training) a signal does what it always does.
pub fn run_on<A: Actor, L: Link, H: Hooks<A, L>>(
    control: &mut ControlStep<A>,
    link: &mut L,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
) -> Result<Finished, RuntimeError<H::Error>> {
    let signals = Signals::get().map_err(RuntimeError::Signals)?;
    let _inside = signals.enter();
    run_with(control, link, out, hooks, max_steps, &signals.raised)
}

/// The loop itself; `raised` holds the number of a signal that ends it (0: none).
fn run_with<A: Actor, L: Link, H: Hooks<A, L>>(
    control: &mut ControlStep<A>,
    link: &mut L,
    out: &OutputSettings,
    hooks: &mut H,
    max_steps: Option<u64>,
    raised: &AtomicUsize,
) -> Result<Finished, RuntimeError<H::Error>> {
    let mut state = LoopState::new(link.now().mono);
    let result = (|| loop {
        let signal = raised.load(Ordering::SeqCst);
        if signal != 0 {
            tracing::info!("signal {signal}: stopping");
            return Ok(Ending::Signal(signal as i32));
        }
        if max_steps.is_some_and(|m| state.total.steps >= m) {
            return Ok(Ending::StepLimit);
        }
        if let Some(why) = link.broken() {
            tracing::error!("{why}; holding");
            return Err(RuntimeError::LinkDown(why));
        }
        let tick = catch_unwind(AssertUnwindSafe(|| state.tick(control, link, out, hooks)))
            .map_err(|p| RuntimeError::Panicked(panic_message(&p)))?;
        if tick.map_err(RuntimeError::Hook)? == Directive::Quit {
            return Ok(Ending::Quit);
        }
        if link.next_tick() {
            state.stats.overruns += 1;
            state.total.overruns += 1;
        }
    })();
    // An episode's verdict or its step limit is routine; anything else is worth a line.
    match &result {
        Ok(Ending::Quit | Ending::StepLimit) => tracing::debug!("stopping: sending a zero command"),
        _ => tracing::info!("stopping: sending a zero command"),
    }
    // Where the arm is now, by a fresh reading, not where it was when the last step ran.
    let now = link.now();
    let here = control.live_joints(now, link.joints().as_deref());
    let stop = stop_outbound(here.as_ref(), out, now.wall_ns);
    for m in stop.iter().cloned() {
        link.send(m);
    }
    link.set_final(stop);
    result.map(|ending| Finished { ending, stats: state.total })
}

/// The signals that end a loop: Ctrl-C, a service stop, an ssh session that drops.
const SIGNALS: [i32; 3] =
    [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP];

/// The process's handlers for [`SIGNALS`], installed with the first loop and never removed
/// (signal-hook cannot give a signal its default action back). Inside a loop a signal sets
/// `raised` to its number; outside every loop the handler runs the default action instead.
struct Signals {
    raised: Arc<AtomicUsize>,
    outside: Arc<AtomicBool>,
    loops: Mutex<usize>,
}

impl Signals {
    fn get() -> std::io::Result<&'static Signals> {
        static PROCESS: OnceLock<Signals> = OnceLock::new();
        static INSTALLING: Mutex<()> = Mutex::new(());
        let _one = INSTALLING.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(s) = PROCESS.get() {
            return Ok(s);
        }
        let s = Signals {
            raised: Arc::new(AtomicUsize::new(0)),
            outside: Arc::new(AtomicBool::new(true)),
            loops: Mutex::new(0),
        };
        for signal in SIGNALS {
            signal_hook::flag::register_conditional_default(signal, Arc::clone(&s.outside))?;
            signal_hook::flag::register_usize(signal, Arc::clone(&s.raised), signal as usize)?;
        }
        Ok(PROCESS.get_or_init(|| s))
    }

    /// Signals end loops, not the process, until the guard is dropped (with every other loop's).
    fn enter(&self) -> InsideLoop<'_> {
        self.stay_inside();
        InsideLoop(self)
    }

    /// Signals end loops, not the process, from now on.
    fn stay_inside(&self) {
        let mut loops = self.loops.lock().unwrap_or_else(PoisonError::into_inner);
        *loops += 1;
        self.outside.store(false, Ordering::SeqCst);
    }
}

struct InsideLoop<'a>(&'a Signals);

impl Drop for InsideLoop<'_> {
    fn drop(&mut self) {
        let mut loops = self.0.loops.lock().unwrap_or_else(PoisonError::into_inner);
        *loops -= 1;
        self.0.outside.store(*loops == 0, Ordering::SeqCst);
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

struct LoopState {
    stats: LoopStats,
    total: LoopStats,
    log: LogLimiter,
    last_summary: Instant,
    holding: bool,
    estopped: bool,
    last_tick: Option<Instant>,
}

impl LoopState {
    fn new(start: Instant) -> LoopState {
        LoopState {
            stats: LoopStats::default(),
            total: LoopStats::default(),
            log: LogLimiter::new(Duration::from_secs(2)),
            last_summary: start,
            holding: false,
            estopped: false,
            last_tick: None,
        }
    }

    fn tick<A: Actor, L: Link, H: Hooks<A, L>>(
        &mut self,
        control: &mut ControlStep<A>,
        link: &mut L,
        out: &OutputSettings,
        hooks: &mut H,
    ) -> Result<Directive, H::Error> {
        let directive = hooks.before_step(link.now().mono, control.actor_mut(), link)?;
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
        // The clock is read after the hook, which may block (teleop closing an episode file):
        // every age below is judged at the moment the step really runs.
        let now = link.now();
        let image = link.image();
        let joints = link.joints();
        let gripper = link.gripper();
        // Latched: the step does not run at all, so nothing it would filter (a hold that is a
        // move back into the box, a gripper command) goes out; where the hold holds comes from
        // the newest fresh joint reading.
        let output = if self.estopped {
            control.hold(now, joints.as_deref(), Hold::EmergencyStop)
        } else {
            let (clock, newest) = (|| link.now(), || link.joints());
            control.step(
                now,
                &super::Reread { clock: &clock, joints: &newest },
                super::Streams {
                    image: image.as_deref(),
                    joints: joints.as_deref(),
                    gripper: gripper.as_deref(),
                },
            )
        };
        let stamp_ns = link.now().wall_ns;
        for m in to_outbound(&output, out, stamp_ns) {
            link.send(m);
        }
        link.set_final(stop_outbound(output.joints.as_ref(), out, stamp_ns));
        hooks.after_step(&Tick {
            now: now.mono,
            stamp_ns,
            output: &output,
            image: image.as_ref(),
            joints: joints.as_deref(),
            gripper: gripper.as_deref(),
        })?;
        self.note(&output, now.mono, control, link, out);
        Ok(directive)
    }

    fn note<A: Actor, L: Link>(
        &mut self,
        output: &StepOutput,
        now: Instant,
        control: &ControlStep<A>,
        link: &L,
        out: &OutputSettings,
    ) {
        let c = control.config();
        match (&output.hold, self.holding) {
            (Some(h), false) => {
                let check = if h.blames_streams() {
                    format!("; check {} and {}", c.image_topic, c.joints_topic)
                } else {
                    String::new()
                };
                tracing::warn!("holding still: {h}{check}");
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
            tracing::info!("{}; {}", self.stats.summary_and_reset(), link.summary());
            self.last_summary = now;
        }
    }
}

/// When the next step on the wall clock starts (see [`Trigger`]). On a tick, a tick already
/// past is an overrun, and the schedule restarts from now rather than racing to catch up.
struct Pacer {
    period: Duration,
    trigger: Trigger,
    /// `Frame`: what it steps on.
    paced: Paced,
    /// `Tick`: the schedule's next tick. `Frame`: when the last step started.
    next: Instant,
    /// `Frame` on features: the source stamp of those the last step used.
    last_stamp: Option<i64>,
}

/// What a frame-triggered loop does next, after its step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FrameWait {
    /// Too early for the next step: sleep until the window opens, then look again.
    Sleep(Instant),
    /// Within the window and no frame since it opened: wait for one until the window closes.
    Frame { opened: Instant, closes: Instant },
    /// A frame arrived since the window opened, or the window closed: step now.
    Step,
}

/// What a frame-triggered loop steps on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Paced {
    /// Camera frames, at the camera's rate: a step takes the first frame in a window 10 % either
    /// side of one period after the last step, which holds the loop's rate.
    Camera,
    /// An encoder host's features, about one per period (`mcr serve` paces them) but landing
    /// with its inference time's jitter: see [`features_wait`].
    Features,
}

/// The frame-triggered rule, with the clock passed in: the window for the next step opens before
/// one period after the last step `started` by 10 % and closes 10 % after it; a step starts on
/// a frame landing within it, or when it closes.
fn frame_wait(
    started: Instant,
    period: Duration,
    newest_frame_at: Option<Instant>,
    now: Instant,
) -> FrameWait {
    let slack = period / 10;
    let (opens, closes) = (started + period - slack, started + period + slack);
    if now < opens {
        FrameWait::Sleep(opens)
    } else if now >= closes || newest_frame_at.is_some_and(|at| at >= opens) {
        FrameWait::Step
    } else {
        FrameWait::Frame { opened: opens, closes }
    }
}

/// The rule on an encoder host's features, with the clock passed in: a step starts as soon as
/// features whose source image is at least 0.9 periods younger than the last step's land (but
/// not before half a period after that step), so the features wait for no window: the loop's
/// rate is the source stamps' (the camera's frames `mcr serve` took, one per period), not the
/// arrival times', which jitter with the encoder host's inference. Without news by 1.25 periods
/// after the last step, it steps anyway, so the watchdog holds when features stop (a quarter
/// period rather than the camera's tenth of slack: features landing that late cost a step on
/// the previous ones, and an encoder host on a CPU jitters by ±10-20 ms).
/// `newest`: the newest features' arrival and source stamp; `last_stamp`: the source stamp of
/// those the last step used.
fn features_wait(
    started: Instant,
    last_stamp: Option<i64>,
    period: Duration,
    newest: Option<(Instant, i64)>,
    now: Instant,
) -> FrameWait {
    let (earliest, closes) = (started + period / 2, started + period + period / 4);
    let spacing = (period.as_nanos() * 9 / 10) as i64;
    let news = newest.is_some_and(|(_, stamp)| last_stamp.is_none_or(|l| stamp - l >= spacing));
    if now >= closes {
        FrameWait::Step
    } else if news && now < earliest {
        FrameWait::Sleep(earliest)
    } else if news {
        FrameWait::Step
    } else {
        let opened = newest.map_or(started, |(at, _)| at + Duration::from_nanos(1));
        FrameWait::Frame { opened, closes }
    }
}

impl Pacer {
    fn new(period: Duration, trigger: Trigger, paced: Paced) -> Pacer {
        Pacer { period, trigger, paced, next: Instant::now(), last_stamp: None }
    }

    /// Wait for the next step; true when this one overran (ran past its window).
    fn wait(&mut self, frames: &Latest<StampedFrame>) -> bool {
        match self.trigger {
            Trigger::Tick => {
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
            Trigger::Frame => {
                let overran = Instant::now() > self.next + self.period + self.period / 10;
                loop {
                    let newest = frames.get().map(|f| (f.at, f.msg.stamp_ns));
                    let now = Instant::now();
                    let next = match self.paced {
                        Paced::Camera => {
                            frame_wait(self.next, self.period, newest.map(|(at, _)| at), now)
                        }
                        Paced::Features => {
                            features_wait(self.next, self.last_stamp, self.period, newest, now)
                        }
                    };
                    match next {
                        FrameWait::Sleep(until) => {
                            std::thread::sleep(until.saturating_duration_since(Instant::now()))
                        }
                        FrameWait::Frame { opened, closes } => frames.wait_arrival(opened, closes),
                        FrameWait::Step => break,
                    }
                }
                self.next = Instant::now();
                self.last_stamp = frames.get().map(|f| f.msg.stamp_ns);
                overran
            }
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
        let holds =
            if self.holds.is_empty() { "none".to_owned() } else { format!("{:?}", self.holds) };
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

#[cfg(test)]
mod tests {
    use super::*;

    const P: Duration = Duration::from_millis(100);

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    #[test]
    fn a_frame_in_the_window_starts_the_step_and_older_frames_do_not() {
        let t0 = Instant::now();
        assert_eq!(
            frame_wait(t0, P, Some(ms(t0, 50)), ms(t0, 60)),
            FrameWait::Sleep(ms(t0, 90)),
            "never before 0.9 periods"
        );
        assert_eq!(frame_wait(t0, P, Some(ms(t0, 95)), ms(t0, 96)), FrameWait::Step);
        // A frame from before the window is not news for this step: wait for the next one.
        assert_eq!(
            frame_wait(t0, P, Some(ms(t0, 70)), ms(t0, 92)),
            FrameWait::Frame { opened: ms(t0, 90), closes: ms(t0, 110) }
        );
        assert_eq!(
            frame_wait(t0, P, None, ms(t0, 92)),
            FrameWait::Frame { opened: ms(t0, 90), closes: ms(t0, 110) }
        );
        // No frame by 1.1 periods: step anyway, so the watchdog holds a camera that went quiet.
        assert_eq!(frame_wait(t0, P, Some(ms(t0, 70)), ms(t0, 110)), FrameWait::Step);
    }

    #[test]
    fn features_from_an_encoder_host_start_a_step_as_they_land_at_the_source_s_rate() {
        let t0 = Instant::now();
        let stamp = |ms: i64| ms * 1_000_000;
        // The last step used features of the image stamped 0; the next image is 100 ms younger.
        let last = Some(stamp(0));
        assert_eq!(
            features_wait(t0, last, P, Some((ms(t0, 72), stamp(100))), ms(t0, 72)),
            FrameWait::Step,
            "news: at once, in no window"
        );
        assert_eq!(
            features_wait(t0, last, P, Some((ms(t0, 30), stamp(100))), ms(t0, 30)),
            FrameWait::Sleep(ms(t0, 50)),
            "never before half a period"
        );
        let after = |at: u64| FrameWait::Frame {
            opened: ms(t0, at) + Duration::from_nanos(1),
            closes: ms(t0, 125),
        };
        assert_eq!(
            features_wait(t0, last, P, Some((ms(t0, 60), stamp(33))), ms(t0, 60)),
            after(60),
            "an image 33 ms younger is not the next period's (mcr serve sent more than it paces)"
        );
        assert_eq!(
            features_wait(t0, last, P, Some((ms(t0, 0), stamp(0))), ms(t0, 95)),
            after(0),
            "what the last step used is not news"
        );
        assert_eq!(
            features_wait(t0, last, P, Some((ms(t0, 0), stamp(0))), ms(t0, 125)),
            FrameWait::Step,
            "the watchdog still steps when they stop"
        );
        assert_eq!(
            features_wait(t0, None, P, None, ms(t0, 5)),
            FrameWait::Frame { opened: t0, closes: ms(t0, 125) }
        );
        assert_eq!(
            features_wait(t0, None, P, Some((ms(t0, 5), stamp(-900))), ms(t0, 60)),
            FrameWait::Step,
            "the first features are news"
        );
    }

    #[test]
    fn features_landing_with_the_encoder_host_s_jitter_are_taken_as_they_land_at_the_rate() {
        // Images every 100 ms (mcr serve's pace), their features landing 50 to 70 ms later.
        let t0 = Instant::now();
        let latency = |k: u64| Duration::from_millis(50 + (k * 37) % 21);
        let landed: Vec<(Instant, i64)> =
            (0..200u64).map(|k| (ms(t0, k * 100) + latency(k), (k * 100_000_000) as i64)).collect();
        let newest = |now: Instant| landed.iter().copied().take_while(|&(a, _)| a <= now).last();
        let (mut started, mut last, mut starts, mut ages) = (t0, None, Vec::new(), Vec::new());
        for _ in 0..100 {
            let mut now = started + Duration::from_millis(2);
            loop {
                match features_wait(started, last, P, newest(now), now) {
                    FrameWait::Sleep(until) => now = until,
                    FrameWait::Frame { opened, closes } => {
                        now = landed
                            .iter()
                            .map(|&(a, _)| a)
                            .find(|&a| a >= opened)
                            .filter(|&a| a < closes)
                            .unwrap_or(closes)
                    }
                    FrameWait::Step => break,
                }
            }
            started = now;
            let (at, stamp) = newest(now).expect("features");
            last = Some(stamp);
            starts.push(now);
            ages.push(now - at);
        }
        let mean = (starts[99] - starts[1]) / 98;
        assert!((mean.as_secs_f64() - 0.1).abs() < 0.001, "mean period {mean:?}");
        assert!(
            ages[1..].iter().all(|a| *a == Duration::ZERO),
            "each step starts as its features land: {ages:?}"
        );
    }

    /// Steps of `compute_ms` each against a camera at `frame_ms` with ±1 ms of jitter, on a
    /// simulated clock: the start times, and the age of the newest frame at each start.
    fn simulate(frame_ms: u64, compute_ms: u64, steps: usize) -> (Vec<Instant>, Vec<Duration>) {
        let t0 = Instant::now();
        let frames: Vec<Instant> =
            (0..2000u64).map(|k| ms(t0, k * frame_ms + (k * 7) % 3)).collect();
        let newest = |now: Instant| frames.iter().copied().take_while(|&a| a <= now).last();
        let (mut started, mut starts, mut ages) = (ms(t0, 1), Vec::new(), Vec::new());
        for _ in 0..steps {
            let mut now = started + Duration::from_millis(compute_ms);
            loop {
                match frame_wait(started, P, newest(now), now) {
                    FrameWait::Sleep(until) => now = until,
                    FrameWait::Frame { closes, .. } => {
                        now = frames
                            .iter()
                            .copied()
                            .find(|&a| a > now)
                            .filter(|&a| a < closes)
                            .unwrap_or(closes)
                    }
                    FrameWait::Step => break,
                }
            }
            started = now;
            starts.push(now);
            ages.push(now - newest(now).unwrap_or(now));
        }
        (starts, ages)
    }

    #[test]
    fn steps_lock_onto_a_camera_at_a_multiple_of_the_rate_and_keep_the_rate() {
        let (starts, ages) = simulate(33, 40, 100);
        let mean = (starts[99] - starts[0]) / 99;
        assert!(
            (mean.as_secs_f64() - 0.099).abs() < 0.002,
            "mean period {mean:?}, the camera's three frames"
        );
        assert!(
            ages[1..].iter().all(|a| *a == Duration::ZERO),
            "each step starts as its frame lands: {ages:?}"
        );
        // A compute past one period: a frame that landed meanwhile starts the next step at once,
        // and the window's end bounds the wait when none did.
        let (starts, _) = simulate(33, 105, 30);
        let gaps: Vec<Duration> = starts.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(gaps.iter().all(|g| (105..=110).contains(&g.as_millis())), "{gaps:?}");
        assert!(
            gaps.iter().filter(|g| g.as_millis() == 105).count() > gaps.len() / 2,
            "mostly no wait at all: {gaps:?}"
        );
    }

    #[test]
    fn a_camera_off_the_rates_multiples_keeps_the_loop_within_ten_percent_of_the_rate() {
        for frame_ms in [25, 40, 45, 70, 150] {
            let (starts, _) = simulate(frame_ms, 30, 50);
            for w in starts.windows(2) {
                let gap = w[1] - w[0];
                assert!(
                    gap >= Duration::from_millis(90) && gap <= Duration::from_millis(110),
                    "camera every {frame_ms} ms: a {gap:?} step"
                );
            }
        }
    }
}
