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
use mcr::control::{Actor, ActorError, Homeward};
use mcr::msg;
use mcr::record::{self, EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder, Sample};
use mcr::robot::homing::{HomeMotion, Progress};
use mcr::robot::kinematics;
use mcr::ros::cell::StandInFeed;
use mcr::spaces::{Action, Observation};
use mcr::teleop::{key_for, Key, Mode, OperatorSession, Press, Teleop, KEYS};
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
        terminal::enable_raw_mode()
            .context("this command needs an interactive terminal (a TTY, `ssh -t`, or tmux)")?;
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

struct OpenEpisode {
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
    operator: OperatorSession,
    interactive: bool,
    /// The stand-in's own topics: its scene (absent on a real cell), its reset, and its expert,
    /// which is the scripted operator's input.
    stand_in: StandInFeed,
    scripted: bool,
    last_expert_seq: Option<u64>,
    /// When the robot's streams were first fresh: a stand-in's scene is heard within a second
    /// or two of that, so after [`LISTEN_FOR_STAND_IN`] the cell is taken to be a real one.
    fresh_since: Option<Instant>,
    /// The scene the last episode was recorded in (an episode is never recorded twice in one).
    recorded_scene: Option<u64>,
    /// A reset asked of the stand-in: the scene number that answers it, and when it was asked.
    pending_reset: Option<(u64, Instant)>,
    saved: u32,
    episode: Option<OpenEpisode>,
    tap: mcr::ros::RecordTap,
    status: String,
    ticks: Vec<Instant>,
    view: Option<mcr::view::View>,
}

/// How long after the streams are fresh a stand-in's scene must have been heard.
const LISTEN_FOR_STAND_IN: Duration = Duration::from_secs(3);
/// How long the stand-in has to answer a reset.
const RESET_TIMEOUT: Duration = Duration::from_secs(10);

impl Session<'_> {
    /// Whether it is known what the cell is: a stand-in (its scene heard) or a real cell.
    fn cell_known(&self, now: Instant) -> bool {
        self.stand_in.scene().is_some()
            || self.fresh_since.is_some_and(|t| now.duration_since(t) >= LISTEN_FOR_STAND_IN)
    }

    /// What the operator is told about the cell.
    fn cell_line(&self, now: Instant) -> String {
        match (self.stand_in.scene(), self.pending_reset) {
            (_, Some(_)) => "cell: the stand-in, resetting (next scene, the arm to home)…".into(),
            (Some(s), None) => format!("cell: the stand-in, scene {} (seed {}, spread {}); it resets between episodes", s.number, s.seed, s.spread),
            (None, None) if self.cell_known(now) => {
                "cell: no stand-in heard (a real cell): the arm returns home between episodes; reset the scene by hand".into()
            }
            (None, None) => "cell: listening for a stand-in…".into(),
        }
    }

    /// After an episode, the stand-in's next scene: the next seed after a finished episode, the
    /// same one again after a discarded one (its scene was disturbed). A real cell: nothing.
    fn reset_stand_in(&mut self, now: Instant, next_seed: bool) -> anyhow::Result<()> {
        let Some(scene) = self.stand_in.scene().cloned() else { return Ok(()) };
        let seed = if next_seed { scene.seed.wrapping_add(1) } else { scene.seed };
        self.stand_in.request_reset(seed).context("asking the stand-in to reset")?;
        self.pending_reset = Some((scene.number + 1, now));
        Ok(())
    }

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
        let index = next_index(&args.out, args.task.name())?;
        let path = args.out.join(format!("{}_{index:03}.mcap", args.task));
        let meta = EpisodeMeta {
            task: args.task.name().into(),
            operator: if self.scripted { Operator::Scripted } else { Operator::Keyboard },
            success: None,
            seed: self.stand_in.scene().map(|s| s.seed),
            start_spread: self.stand_in.scene().map_or(1.0, |s| s.spread),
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
        let recorder = Recorder::start(
            &path,
            &meta,
            RecordOptions { image_format: self.image_format, ..RecordOptions::default() },
        )?;
        self.recorded_scene = self.stand_in.scene().map(|s| s.number);
        self.set_tap(Some(recorder.handle()));
        self.status = format!("recording {}", path.display());
        self.tell_view(&format!(
            "episode start: {} ({:?} operator), {}",
            meta.task,
            meta.operator,
            path.display()
        ));
        self.episode = Some(OpenEpisode { recorder, meta, path, started: now });
        Ok(())
    }

    /// Close the open episode, if any, with `success` (None: no verdict) and say so.
    fn finish_episode(&mut self, success: Option<bool>) -> anyhow::Result<()> {
        let Some(mut e) = self.episode.take() else { return Ok(()) };
        self.set_tap(None);
        e.meta.success = success;
        let summary = e.recorder.finish(&e.meta)?;
        let verdict =
            success.map_or("without a verdict", |s| if s { "success" } else { "failure" });
        self.status = format!(
            "saved {} ({} messages, {} dropped), marked {verdict}",
            e.path.display(),
            summary.messages,
            summary.dropped
        );
        self.tell_view(&format!("episode end: {verdict}, {}", e.path.display()));
        if !summary.errors.is_empty() {
            self.status +=
                &format!("; NOT WHOLE, training will refuse it: {}", summary.errors.join("; "));
            tracing::error!("{}", self.status);
        }
        Ok(())
    }

    /// A recording that can no longer be written ends the session: the operator would otherwise
    /// go on demonstrating into nothing.
    fn check_recorder(&mut self) -> anyhow::Result<()> {
        let Some(why) = self.episode.as_ref().and_then(|e| e.recorder.failure()) else {
            return Ok(());
        };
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

    /// The keys of this tick, and what they ask of the loop; `home` is where the actor drives a
    /// return home.
    fn keys(&mut self, now: Instant, home: &HomeMotion) -> anyhow::Result<Directive> {
        let mut keys = if self.interactive { pressed_keys() } else { Vec::new() };
        self.stand_in.poll();
        if let Some((answer, asked)) = self.pending_reset {
            match self.stand_in.scene() {
                Some(s) if s.number >= answer => {
                    self.pending_reset = None;
                    self.status = format!(
                        "the stand-in is reset (scene {}, seed {}); space starts the next episode",
                        s.number, s.seed
                    );
                    self.tell_view(&format!("stand-in reset: scene {}, seed {}", s.number, s.seed));
                }
                _ if now.duration_since(asked) > RESET_TIMEOUT => {
                    bail!(
                        "the stand-in did not answer the reset on {} within {} s: is `mcr sim` still running?",
                        mcr::ros::cell::RESET_TOPIC,
                        RESET_TIMEOUT.as_secs()
                    )
                }
                _ => {}
            }
        }
        // On a real cell the arm goes home before each episode (the stand-in's reset does that
        // there); the operator can hold it with the emergency stop like any motion.
        let real_cell = self.stand_in.scene().is_none() && self.cell_known(now);
        let homing = if real_cell && self.episode.is_none() {
            self.operator.home_before_next(home, now)
        } else {
            None
        };
        if let Some(said) = homing {
            self.status = said;
            self.tell_view("returning to home");
        }
        let in_a_fresh_scene = self.pending_reset.is_none()
            && self.stand_in.scene().is_some_and(|s| Some(s.number) != self.recorded_scene);
        if self.scripted && self.stand_in.scene().is_none() && self.cell_known(now) {
            bail!("--operator scripted needs the stand-in (`mcr sim`), and none announced its scene on {}", mcr::ros::cell::SCENE_TOPIC);
        }
        if self.scripted {
            // The expert starts once it speaks in a scene not yet recorded, and the stand-in's own
            // check ends the episode.
            match &self.episode {
                None if in_a_fresh_scene
                    && self.stand_in.latest().is_some()
                    && self.operator.keys.mode == Mode::Idle =>
                {
                    keys.push(Key::Start)
                }
                Some(_) if self.stand_in.succeeded() => keys.push(Key::StopSuccess),
                Some(e)
                    if now.duration_since(e.started).as_secs_f64()
                        > self.args.task.time_limit_s() =>
                {
                    keys.push(Key::StopFailure)
                }
                _ => {}
            }
        }
        // A new episode waits for the cell: a stand-in's scene heard (and reset, after the first).
        let can_start = self.cell_known(now) && self.pending_reset.is_none();
        if !can_start && self.operator.keys.mode == Mode::Idle && keys.contains(&Key::Start) {
            keys.retain(|k| *k != Key::Start);
            self.status = format!("not yet: {}", self.cell_line(now).trim_start_matches("cell: "));
        }
        let mut directive = Directive::Continue;
        for key in keys {
            let Some(press) = self.operator.press(key, now) else { continue };
            match press {
                Press::EmergencyStop => {
                    self.status = "EMERGENCY STOP: every command is zero; space resumes".into();
                    directive = Directive::EmergencyStop;
                }
                Press::NotYet(why) => self.status = format!("not yet: {why}"),
                Press::ResumedHoming => {
                    self.status = "resumed: returning to home".into();
                    directive = Directive::Resume;
                }
                Press::Started { resumed } => {
                    if resumed {
                        self.status = "resumed after the emergency stop".into();
                        directive = Directive::Resume;
                    }
                    if self.episode.is_none() {
                        self.start_episode(now)?;
                    }
                }
                Press::Finished { success } => {
                    if self.episode.is_some() {
                        self.finish_episode(Some(success))?;
                        self.saved += 1;
                        if self.saved >= self.args.episodes {
                            return Ok(Directive::Quit);
                        }
                        self.reset_stand_in(now, true)?;
                    }
                }
                Press::Discarded => {
                    if let Some(e) = self.episode.take() {
                        self.set_tap(None);
                        let _ = e.recorder.finish(&e.meta);
                        std::fs::remove_file(&e.path)
                            .with_context(|| format!("removing {}", e.path.display()))?;
                        self.status =
                            format!("discarded {}; space records it again", e.path.display());
                        self.reset_stand_in(now, false)?;
                    }
                }
                Press::Quit => return Ok(Directive::Quit),
            }
            if directive == Directive::EmergencyStop {
                // Nothing after the stop in the same tick counts.
                break;
            }
        }
        Ok(directive)
    }
}

impl<L: Link> Hooks<Homeward<Keys>, L> for Session<'_> {
    type Error = anyhow::Error;

    fn before_step(
        &mut self,
        now: Instant,
        actor: &mut Homeward<Keys>,
        _link: &mut L,
    ) -> anyhow::Result<Directive> {
        let directive = self.keys(now, actor.motion())?;
        let mut action = self.operator.keys.action(now, self.period.as_secs_f64());
        if let (true, Mode::Recording) = (self.scripted, self.operator.keys.mode) {
            // Each expert action is used once; without a new one, hold still.
            let fresh =
                self.stand_in.latest().filter(|(seq, _)| Some(*seq) != self.last_expert_seq);
            action = match fresh.and_then(|(seq, step)| {
                Action::from_vector(&step.action.map(|v| v as f32)).map(|a| (seq, a))
            }) {
                Some((seq, a)) => {
                    self.last_expert_seq = Some(seq);
                    self.operator.keys.gripper = a.gripper;
                    a
                }
                None => Action::hold(self.operator.keys.gripper),
            };
        }
        actor.inner.0 = Some(action);
        actor.homing = self.operator.homing();
        Ok(directive)
    }

    fn after_step(&mut self, tick: &Tick<'_>) -> anyhow::Result<()> {
        self.check_recorder()?;
        let (joints, moved) = (tick.output.joints.as_ref(), tick.output.hold.is_none());
        if let Some(progress) = self.operator.watch_homing(tick.now, joints, moved)? {
            self.status = progress.to_string();
            if let Progress::Arrived { .. } = progress {
                self.status += "; space starts the next episode";
                tracing::info!("{}", self.status);
                self.tell_view(&self.status);
            }
        }
        let c = &self.setup.config;
        if let Some(e) = &self.episode {
            let cmd = &tick.output.command;
            let p = self.period.as_secs_f64();
            let g = cmd.gripper.unwrap_or(self.operator.keys.gripper);
            let h = &e.recorder;
            let stamp_ns = tick.stamp_ns;
            // Logged on the monotonic recording clock the ROS thread logs frames on; the
            // messages keep the wall-clock stamp.
            let log_ns = mcr::wire::log_ns();
            h.record(
                log_ns,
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
                let header = msg::Header {
                    stamp: msg::Time::from_nanos(stamp_ns),
                    frame_id: c.output.frame_id.clone(),
                };
                h.record(
                    log_ns,
                    Sample::EePose(msg::PoseStamped {
                        header,
                        pose: msg::Pose::from(&kinematics::forward(q)),
                    }),
                );
            }
            // The knuckle from the arm's joint state, or from the gripper's own.
            let with_knuckle = [tick.joints, tick.gripper].into_iter().flatten().find_map(|j| {
                let i = j.msg.name.iter().position(|n| *n == c.gripper.joint_name)?;
                Some((j, j.msg.position.get(i).copied().unwrap_or(f64::NAN)))
            });
            if let Some((j, knuckle)) = with_knuckle {
                h.record(
                    log_ns,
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
        let now = tick.now;
        if tick.output.hold.is_none() && self.fresh_since.is_none() {
            self.fresh_since = Some(now);
        }
        self.ticks.push(now);
        self.ticks.retain(|t| now.duration_since(*t) < Duration::from_secs(2));
        if self.interactive {
            let rate = self.ticks.len() as f64 / 2.0;
            let hold = tick.output.hold.as_ref().map(ToString::to_string);
            let elapsed = self.episode.as_ref().map(|e| now.duration_since(e.started));
            let lines = [self.cell_line(now), self.status.clone()];
            draw(
                &mut std::io::stdout(),
                self.args,
                &self.operator.keys,
                self.saved,
                elapsed,
                rate,
                hold.as_deref(),
                &lines,
            )?;
        }
        Ok(())
    }
}

pub fn run(args: &TeleopArgs) -> anyhow::Result<()> {
    let setup = RobotSetup::load(&args.config)?;
    let c = &setup.config;
    let Some(t) = c.teleop.clone() else {
        bail!("{} has no [teleop] section (see launch_configs/teleop.toml)", args.config.display())
    };
    // The config's validation allows only these two.
    let image_format = if t.image_format == "raw" {
        ImageFormat::Raw
    } else {
        ImageFormat::Jpeg { quality: t.jpeg_quality }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let calibration_sha256 = record::calibration_sha256(&setup.calibration_files())
        .context("hashing the calibration files")?;
    let scripted = args.operator == TeleopOperator::Scripted;
    // The scripted operator needs no keyboard; it still shows the screen on a terminal.
    use std::io::IsTerminal;
    let interactive = std::io::stdin().is_terminal();
    if !interactive && !scripted {
        bail!("mcr teleop needs an interactive terminal (a TTY, `ssh -t`, or tmux)");
    }
    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let actor = Homeward::new(Keys::default(), setup.home.motion(), period);
    let (link, mut control, out) = super::run::build(
        &setup,
        actor,
        setup.domain_id()?,
        Some(t.camera_info_topic.clone()),
        None,
    )?;
    let stand_in =
        StandInFeed::open(setup.domain_id()?, &format!("{}_stand_in_feed", c.ros.node_name))?;
    let view = super::open_view(
        &args.view,
        &format!("mcr teleop {}", args.task),
        &mcr::view::CellLayout::new(&setup.workspace, &setup.camera),
        None,
    )?;
    let raw = if interactive { Some(RawTerminal::enter()?) } else { None };
    let mut session = Session {
        args,
        setup: &setup,
        operator: OperatorSession::new(Teleop::new(
            t.linear_m_s,
            t.angular_rad_s,
            Duration::from_millis(t.key_hold_ms),
        )),
        t,
        image_format,
        calibration_sha256,
        period,
        interactive,
        stand_in,
        scripted,
        last_expert_seq: None,
        fresh_since: None,
        recorded_scene: None,
        pending_reset: None,
        saved: 0,
        episode: None,
        tap: std::sync::Arc::clone(&link.record_tap),
        status: String::from("press space to start an episode"),
        ticks: Vec::new(),
        view: view.clone(),
    };
    // The runtime sends the zero command however it ends; then the open episode is closed.
    let finished =
        mcr::view::run_viewed(&mut control, &link, &out, &mut session, None, view.as_ref());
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

/// The first episode number in `dir` for `task` that no file uses: not a finished
/// `task_NNN.mcap`, nor the `.part` of a session that died (kill -9, power loss, a failed write),
/// nor its recovery or anything else named `task_NNN.…`, so nothing already on disk is reused.
fn next_index(dir: &std::path::Path, task: &str) -> anyhow::Result<u32> {
    let taken: Vec<String> = match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e).with_context(|| format!("listing {}", dir.display())),
    };
    (0..=u32::MAX)
        .find(|i| {
            let stem = format!("{task}_{i:03}.");
            !taken.iter().any(|name| name.starts_with(&stem))
        })
        .with_context(|| format!("no free episode number for {task} in {}", dir.display()))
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
    status: &[String],
) -> anyhow::Result<()> {
    screen.queue(cursor::MoveTo(0, 0))?.queue(terminal::Clear(terminal::ClearType::All))?;
    let mode = match (t.mode, elapsed) {
        (Mode::Stopped, _) => "EMERGENCY STOP".to_owned(),
        (_, Some(e)) => format!("RECORDING {:.1} s", e.as_secs_f64()),
        _ => "idle (not recording)".to_owned(),
    };
    let mut lines = vec![
        format!("mcr teleop — {}: episode {} of {} — {mode}", args.task, saved + 1, args.episodes),
        format!(
            "command rate {rate:.1} Hz, speed x{:.2}, gripper {}",
            t.speed,
            if t.gripper > 0.5 { "closed" } else { "open" }
        ),
        format!("streams: {}", hold.map_or("fresh".to_owned(), |h| format!("HOLDING — {h}"))),
    ];
    lines.extend(status.iter().cloned());
    lines.push(String::new());
    for chunk in KEYS.chunks(4) {
        lines.push(
            chunk
                .iter()
                .map(|(k, what, _)| {
                    format!(
                        "[{}] {what:<22}",
                        if *k == ' ' { "space".to_owned() } else { k.to_string() }
                    )
                })
                .collect::<String>(),
        );
    }
    lines.push("[Enter] stop: success   [Esc] emergency stop   [Ctrl-C] quit".into());
    for l in lines {
        write!(screen, "{l}\r\n")?;
    }
    screen.flush()?;
    Ok(())
}
