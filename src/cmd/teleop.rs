//! `mcr teleop`: the keyboard node. One thread runs the terminal and the control loop at the
//! config's rate: keys → `teleop::Teleop` → the control step (watchdog, safety filter) → the
//! ROS link; while an episode records, the ROS thread copies every frame and joint state to the
//! recorder and this loop adds the commanded action, the flange pose and the gripper.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use crossterm::{cursor, terminal, QueueableCommand};

use mcr::config::{RobotSetup, TeleopSection};
use mcr::control::runtime::{Directive, Hooks, Link, RuntimeError, Tick};
use mcr::control::{Actor, ActorError};
use mcr::msg;
use mcr::record::{self, EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder, Sample};
use mcr::robot::kinematics;
use mcr::ros::cell::ExpertFeed;
use mcr::spaces::{Action, Observation};
use mcr::teleop::{key_for, EpisodeEvent, Key, Mode, Teleop, KEYS};
use mcr::wire::wall_ns;

use crate::cli::{TeleopArgs, TeleopOperator};

/// The keys' action for this tick, handed to the control step as its actor.
#[derive(Default)]
struct Keys(Option<Action>);

impl Actor for Keys {
    fn act(&mut self, _obs: &Observation) -> Result<Action, ActorError> {
        self.0.take().ok_or(ActorError::NoInput("no key state for this tick"))
    }
}

/// Raw mode for the session; restored on drop, whatever happens.
pub struct RawTerminal;

impl RawTerminal {
    pub fn enter() -> anyhow::Result<RawTerminal> {
        terminal::enable_raw_mode().context("this command needs an interactive terminal (a TTY, `ssh -t`, or tmux)")?;
        Ok(RawTerminal)
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        let _ = terminal::disable_raw_mode();
        println!();
    }
}

/// A runtime error as the binary reports it: a hook's own error keeps its context chain.
pub fn runtime_error(e: RuntimeError<anyhow::Error>) -> anyhow::Error {
    match e {
        RuntimeError::Hook(e) => e,
        other => anyhow::anyhow!("{other}"),
    }
}

struct Episode {
    recorder: Recorder,
    meta: EpisodeMeta,
    path: PathBuf,
    started: Instant,
}

/// The operator's side of the loop: keys (or the stand-in's expert) in, recording and screen out.
struct Session<'a> {
    args: &'a TeleopArgs,
    setup: &'a RobotSetup,
    t: TeleopSection,
    image_format: ImageFormat,
    calibration_sha256: String,
    period: Duration,
    teleop: Teleop,
    interactive: bool,
    /// The scripted operator's input (the stand-in's expert), or None for the keyboard.
    expert: Option<ExpertFeed>,
    last_expert_seq: Option<u64>,
    saved: u32,
    episode: Option<Episode>,
    tap: mcr::ros::RecordTap,
    status: String,
    ticks: Vec<Instant>,
    view: Option<mcr::view::View>,
}

impl Session<'_> {
    fn tell_view(&self, text: &str) {
        if let Some(v) = &self.view {
            v.event(wall_ns(), mcr::view::Level::Info, text);
        }
    }

    fn set_tap(&self, to: Option<mcr::record::RecorderHandle>) {
        *self.tap.lock().unwrap_or_else(|p| p.into_inner()) = to;
    }

    fn start_episode(&mut self, now: Instant) -> anyhow::Result<()> {
        let (args, c) = (self.args, &self.setup.config);
        let index = next_index(&args.out, args.task.name());
        let path = args.out.join(format!("{}_{index:03}.mcap", args.task));
        let meta = EpisodeMeta {
            task: args.task.name().into(),
            operator: if self.expert.is_some() { Operator::Scripted } else { Operator::Keyboard },
            success: None,
            seed: args.sim_seed,
            start_spread: args.sim_spread,
            control_rate_hz: c.control.rate_hz,
            image_topic: c.camera.image_topic.clone(),
            camera_info_topic: self.t.camera_info_topic.clone(),
            joints_topic: c.joints.topic.clone(),
            gripper_joint: c.gripper.joint_name.clone(),
            gripper_closed_rad: c.gripper.closed_position_rad,
            mcr_version: env!("CARGO_PKG_VERSION").into(),
            calibration_sha256: self.calibration_sha256.clone(),
            started_unix_ns: wall_ns(),
            final_object_position_m: None,
            recording_errors: Vec::new(),
        };
        let recorder = Recorder::start(&path, &meta, RecordOptions { image_format: self.image_format, ..RecordOptions::default() })?;
        self.set_tap(Some(recorder.handle()));
        self.status = format!("recording {}", path.display());
        self.tell_view(&format!("episode start: {} ({:?} operator), {}", meta.task, meta.operator, path.display()));
        self.episode = Some(Episode { recorder, meta, path, started: now });
        Ok(())
    }

    /// Close the open episode, if any, with `success` (None: no verdict) and say so.
    fn finish_episode(&mut self, success: Option<bool>) -> anyhow::Result<()> {
        let Some(mut e) = self.episode.take() else { return Ok(()) };
        self.set_tap(None);
        e.meta.success = success;
        let summary = e.recorder.finish(&e.meta)?;
        let verdict = success.map_or("without a verdict", |s| if s { "success" } else { "failure" });
        self.status = format!("saved {} ({} messages, {} dropped), marked {verdict}", e.path.display(), summary.messages, summary.dropped);
        self.tell_view(&format!("episode end: {verdict}, {}", e.path.display()));
        if !summary.errors.is_empty() {
            self.status += &format!("; NOT WHOLE, training will refuse it: {}", summary.errors.join("; "));
            tracing::error!("{}", self.status);
        }
        Ok(())
    }

    /// A recording that can no longer be written ends the session: the operator would otherwise
    /// go on demonstrating into nothing.
    fn check_recorder(&mut self) -> anyhow::Result<()> {
        let Some(why) = self.episode.as_ref().and_then(|e| e.recorder.failure()) else { return Ok(()) };
        let Some(e) = self.episode.take() else { return Ok(()) };
        self.set_tap(None);
        let part = mcr::record::part_path(&e.path);
        let _ = e.recorder.finish(&e.meta);
        bail!(
            "RECORDING FAILED: {} could not be written mid-episode; what was written is in {} (`mcr inspect --recover` rebuilds it): {why}",
            e.path.display(),
            part.display()
        )
    }

    /// The keys of this tick, and what they ask of the loop.
    fn keys(&mut self, now: Instant) -> anyhow::Result<Directive> {
        let mut keys = if self.interactive { pressed_keys() } else { Vec::new() };
        if let Some(feed) = &mut self.expert {
            // The expert starts once it speaks, and the stand-in's own check ends the episode.
            feed.poll();
            match &self.episode {
                None if feed.latest().is_some() && self.teleop.mode == Mode::Idle && self.saved == 0 => keys.push(Key::Start),
                Some(_) if feed.succeeded() => keys.push(Key::StopSuccess),
                Some(e) if now.duration_since(e.started).as_secs_f64() > self.args.task.time_limit_s() => keys.push(Key::StopFailure),
                _ => {}
            }
        }
        let mut directive = Directive::Continue;
        for key in keys {
            let was_stopped = self.teleop.mode == Mode::Stopped;
            let Some(event) = self.teleop.press(key, now) else { continue };
            match event {
                EpisodeEvent::EmergencyStop => {
                    self.status = "EMERGENCY STOP: every command is zero; space resumes".into();
                    directive = Directive::EmergencyStop;
                }
                EpisodeEvent::Started => {
                    if was_stopped {
                        self.status = "resumed after the emergency stop".into();
                        directive = Directive::Resume;
                    }
                    if self.episode.is_none() {
                        self.start_episode(now)?;
                    }
                }
                EpisodeEvent::Finished { success } => {
                    if self.episode.is_some() {
                        self.finish_episode(Some(success))?;
                        self.saved += 1;
                        if self.saved >= self.args.episodes {
                            return Ok(Directive::Quit);
                        }
                    }
                }
                EpisodeEvent::Discarded => {
                    if let Some(e) = self.episode.take() {
                        self.set_tap(None);
                        let _ = e.recorder.finish(&e.meta);
                        std::fs::remove_file(&e.path).with_context(|| format!("removing {}", e.path.display()))?;
                        self.status = format!("discarded {}; space records it again", e.path.display());
                    }
                }
                EpisodeEvent::Quit => return Ok(Directive::Quit),
            }
            if directive == Directive::EmergencyStop {
                // Nothing after the stop in the same tick counts.
                break;
            }
        }
        Ok(directive)
    }
}

impl<L: Link> Hooks<Keys, L> for Session<'_> {
    type Error = anyhow::Error;

    fn before_step(&mut self, now: Instant, actor: &mut Keys, _link: &mut L) -> anyhow::Result<Directive> {
        let directive = self.keys(now)?;
        let mut action = self.teleop.action(now, self.period.as_secs_f64());
        if let (Some(feed), Mode::Recording) = (&self.expert, self.teleop.mode) {
            // Each expert action is used once; without a new one, hold still.
            let fresh = feed.latest().filter(|(seq, _)| Some(*seq) != self.last_expert_seq);
            action = match fresh.and_then(|(seq, m)| Action::from_vector(&m.data.iter().map(|&v| v as f32).collect::<Vec<_>>()).map(|a| (*seq, a))) {
                Some((seq, a)) => {
                    self.last_expert_seq = Some(seq);
                    self.teleop.gripper = a.gripper;
                    a
                }
                None => Action::hold(self.teleop.gripper),
            };
        }
        actor.0 = Some(action);
        Ok(directive)
    }

    fn after_step(&mut self, tick: &Tick<'_>) -> anyhow::Result<()> {
        self.check_recorder()?;
        let c = &self.setup.config;
        if let Some(e) = &self.episode {
            let cmd = &tick.output.command;
            let p = self.period.as_secs_f64();
            let g = cmd.gripper.unwrap_or(self.teleop.gripper);
            let h = &e.recorder;
            let stamp_ns = tick.stamp_ns;
            h.record(
                stamp_ns,
                Sample::Action([
                    cmd.linear_m_s.x * p,
                    cmd.linear_m_s.y * p,
                    cmd.linear_m_s.z * p,
                    cmd.angular_rad_s.x * p,
                    cmd.angular_rad_s.y * p,
                    cmd.angular_rad_s.z * p,
                    g,
                ]),
            );
            if let Some(q) = &tick.output.joints {
                let header = msg::Header { stamp: msg::Time::from_nanos(stamp_ns), frame_id: c.output.frame_id.clone() };
                h.record(stamp_ns, Sample::EePose(msg::PoseStamped { header, pose: msg::Pose::from(&kinematics::forward(q)) }));
            }
            if let Some(j) = tick.joints {
                if let Some(i) = j.msg.name.iter().position(|n| *n == c.gripper.joint_name) {
                    let knuckle = j.msg.position.get(i).copied().unwrap_or(f64::NAN);
                    h.record(
                        stamp_ns,
                        Sample::Gripper(msg::JointState {
                            header: j.msg.header.clone(),
                            name: vec![c.gripper.joint_name.clone()],
                            position: vec![knuckle],
                            velocity: vec![],
                            effort: vec![],
                        }),
                    );
                }
            }
        }
        let now = tick.now;
        self.ticks.push(now);
        self.ticks.retain(|t| now.duration_since(*t) < Duration::from_secs(2));
        if self.interactive {
            let rate = self.ticks.len() as f64 / 2.0;
            let hold = tick.output.hold.as_ref().map(ToString::to_string);
            let elapsed = self.episode.as_ref().map(|e| now.duration_since(e.started));
            draw(&mut std::io::stdout(), self.args, &self.teleop, self.saved, elapsed, rate, hold.as_deref(), &self.status)?;
        }
        Ok(())
    }
}

pub fn run(args: &TeleopArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    let Some(t) = c.teleop.clone() else { bail!("{} has no [teleop] section (see launch_configs/teleop.toml)", args.config.display()) };
    // The config's validation allows only these two.
    let image_format = if t.image_format == "raw" { ImageFormat::Raw } else { ImageFormat::Jpeg { quality: t.jpeg_quality } };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let calibration_sha256 = record::calibration_sha256(&setup.calibration_files()).context("hashing the calibration files")?;
    let scripted = args.operator == TeleopOperator::Scripted;
    if scripted && args.episodes != 1 {
        bail!("--operator scripted records one episode per `mcr sim` run (the stand-in has no reset topic yet); pass --episodes 1");
    }
    // The scripted operator needs no keyboard; it still shows the screen on a terminal.
    use std::io::IsTerminal;
    let interactive = std::io::stdin().is_terminal();
    if !interactive && !scripted {
        bail!("mcr teleop needs an interactive terminal (a TTY, `ssh -t`, or tmux)");
    }
    let (link, mut control, out) = super::run::build(&setup, Keys::default(), setup.domain_id()?, Some(t.camera_info_topic.clone()))?;
    let expert = if scripted { Some(ExpertFeed::open(setup.domain_id()?, &format!("{}_expert_feed", c.ros.node_name))?) } else { None };
    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let view = super::open_view(&args.view, &format!("mcr teleop {}", args.task), &mcr::view::Scene::new(&setup.workspace, &setup.camera), None)?;
    let raw = if interactive { Some(RawTerminal::enter()?) } else { None };
    let mut session = Session {
        args,
        setup: &setup,
        teleop: Teleop::new(t.linear_m_s, t.angular_rad_s, Duration::from_millis(t.key_hold_ms)),
        t,
        image_format,
        calibration_sha256,
        period,
        interactive,
        expert,
        last_expert_seq: None,
        saved: 0,
        episode: None,
        tap: std::sync::Arc::clone(&link.record_tap),
        status: String::from("press space to start an episode"),
        ticks: Vec::new(),
        view: view.clone(),
    };
    // The runtime sends the zero command however it ends; then the open episode is closed.
    let finished = mcr::view::run_viewed(&mut control, &link, &out, &mut session, None, view.as_ref());
    let interrupted = session.episode.is_some();
    // Quit, a signal or a failure mid-episode: kept, without a verdict, and said so.
    let closed = session.finish_episode(None);
    link.shutdown();
    super::close_view(view);
    drop(raw);
    if interrupted {
        println!("{}", session.status);
    }
    let finished = finished.map_err(runtime_error)?;
    closed?;
    println!("{} episodes saved in {} ({:?})", session.saved, args.out.display(), finished.ending);
    Ok(())
}

/// The keys pressed since the last call (raw mode), mapped; Esc is the emergency stop, Enter
/// stops with success, Ctrl-C quits.
pub fn pressed_keys() -> Vec<Key> {
    let mut keys = Vec::new();
    while event::poll(Duration::ZERO).unwrap_or(false) {
        let Ok(Event::Key(k)) = event::read() else { continue };
        if k.kind == KeyEventKind::Release {
            continue;
        }
        keys.extend(match k.code {
            KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => Some(Key::Quit),
            KeyCode::Esc => Some(Key::EmergencyStop),
            KeyCode::Enter => Some(Key::StopSuccess),
            KeyCode::Char(ch) => key_for(ch),
            _ => None,
        });
    }
    keys
}

/// The first free episode number in `dir` for `task`.
fn next_index(dir: &std::path::Path, task: &str) -> u32 {
    (0..).find(|i| !dir.join(format!("{task}_{i:03}.mcap")).exists()).unwrap_or(0)
}

#[allow(clippy::too_many_arguments)]
fn draw(
    screen: &mut std::io::Stdout,
    args: &TeleopArgs,
    t: &Teleop,
    saved: u32,
    elapsed: Option<Duration>,
    rate: f64,
    hold: Option<&str>,
    status: &str,
) -> anyhow::Result<()> {
    screen.queue(cursor::MoveTo(0, 0))?.queue(terminal::Clear(terminal::ClearType::All))?;
    let mode = match (t.mode, elapsed) {
        (Mode::Stopped, _) => "EMERGENCY STOP".to_owned(),
        (_, Some(e)) => format!("RECORDING {:.1} s", e.as_secs_f64()),
        _ => "idle (not recording)".to_owned(),
    };
    let mut lines = vec![
        format!("mcr teleop — {}: episode {} of {} — {mode}", args.task, saved + 1, args.episodes),
        format!("command rate {rate:.1} Hz, speed x{:.2}, gripper {}", t.speed, if t.gripper > 0.5 { "closed" } else { "open" }),
        format!("streams: {}", hold.map_or("fresh".to_owned(), |h| format!("HOLDING — {h}"))),
        status.to_owned(),
        String::new(),
    ];
    for chunk in KEYS.chunks(4) {
        lines.push(chunk.iter().map(|(k, what, _)| format!("[{}] {what:<22}", if *k == ' ' { "space".to_owned() } else { k.to_string() })).collect::<String>());
    }
    lines.push("[Enter] stop: success   [Esc] emergency stop   [Ctrl-C] quit".into());
    for l in lines {
        write!(screen, "{l}\r\n")?;
    }
    screen.flush()?;
    Ok(())
}
