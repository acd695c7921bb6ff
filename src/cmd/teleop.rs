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

use mcr::config::RobotSetup;
use mcr::control::{to_outbound, wall_ns, Actor};
use mcr::msg;
use mcr::record::{self, EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder, Sample};
use mcr::spaces::{Action, Observation};
use mcr::teleop::{key_for, EpisodeEvent, Key, Mode, Teleop, KEYS};

use crate::cli::{TeleopArgs, TeleopOperator};

/// The keys' action for this tick, handed to the control step as its actor.
#[derive(Default)]
struct Keys(Option<Action>);

impl Actor for Keys {
    fn act(&mut self, _obs: &Observation) -> Result<Action, String> {
        self.0.take().ok_or_else(|| "no key state".to_owned())
    }
}

/// Raw mode for the session; restored on drop, whatever happens.
pub struct RawTerminal;

impl RawTerminal {
    pub fn enter() -> anyhow::Result<RawTerminal> {
        terminal::enable_raw_mode().context("mcr teleop needs an interactive terminal (a TTY, `ssh -t`, or tmux)")?;
        Ok(RawTerminal)
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        let _ = terminal::disable_raw_mode();
        println!();
    }
}

struct Episode {
    recorder: Recorder,
    meta: EpisodeMeta,
    path: PathBuf,
    started: Instant,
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
    let (link, mut control, out) = super::run::build(&setup, Keys::default(), setup.domain_id()?, Some(t.camera_info_topic.clone()), scripted)?;
    let period = Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let mut teleop = Teleop::new(t.linear_m_s, t.angular_rad_s, Duration::from_millis(t.key_hold_ms));
    // The scripted operator needs no keyboard; it still shows the screen on a terminal.
    use std::io::IsTerminal;
    let interactive = std::io::stdin().is_terminal();
    if !interactive && !scripted {
        bail!("mcr teleop needs an interactive terminal (a TTY, `ssh -t`, or tmux)");
    }
    let _raw = if interactive { Some(RawTerminal::enter()?) } else { None };
    let mut last_expert_seq = None;
    let mut screen = std::io::stdout();
    let (mut saved, mut episode): (u32, Option<Episode>) = (0, None);
    let mut pacer = mcr::control::Pacer::new(period);
    let mut status = String::from("press space to start an episode");
    let mut ticks: Vec<Instant> = Vec::new();
    // Any error inside still ends with the zero command below: on a robot, doubt means stop.
    let outcome = (|| -> anyhow::Result<()> {
        'control: loop {
            let now = Instant::now();
            let mut keys = if interactive { pressed_keys() } else { Vec::new() };
            if scripted {
                // The expert starts once it speaks, and the stand-in's own check ends the episode.
                let expert_ready = link.expert.get().is_some();
                match &episode {
                    None if expert_ready && teleop.mode == Mode::Idle && saved == 0 => keys.push(Key::Start),
                    Some(e) if link.sim_success.get().is_some_and(|s| s.msg.data) => keys.push(Key::StopSuccess),
                    Some(e) if now.duration_since(e.started).as_secs_f64() > args.task.time_limit_s() => keys.push(Key::StopFailure),
                    _ => {}
                }
            }
            for key in keys {
                let Some(event) = teleop.press(key, now) else { continue };
                match event {
                    EpisodeEvent::EmergencyStop => {
                        mcr::control::send_zero(&link, control.last_pose(), &out);
                        status = "EMERGENCY STOP: zero command sent; space resumes".into();
                    }
                    EpisodeEvent::Started => {
                        if episode.is_none() {
                            let index = next_index(&args.out, args.task.name());
                            let path = args.out.join(format!("{}_{index:03}.mcap", args.task));
                            let meta = EpisodeMeta {
                                task: args.task.name().into(),
                                operator: if scripted { Operator::Scripted } else { Operator::Keyboard },
                                success: None,
                                seed: args.sim_seed,
                                start_spread: args.sim_spread,
                                control_rate_hz: c.control.rate_hz,
                                image_topic: c.camera.image_topic.clone(),
                                camera_info_topic: t.camera_info_topic.clone(),
                                joints_topic: c.joints.topic.clone(),
                                gripper_joint: c.gripper.joint_name.clone(),
                                gripper_closed_rad: c.gripper.closed_position_rad,
                                mcr_version: env!("CARGO_PKG_VERSION").into(),
                                calibration_sha256: calibration_sha256.clone(),
                                started_unix_ns: wall_ns(),
                                final_object_position_m: None,
                            };
                            let recorder = Recorder::start(&path, &meta, RecordOptions { image_format, ..RecordOptions::default() })?;
                            *link.record_tap.lock().unwrap_or_else(|p| p.into_inner()) = Some(recorder.handle());
                            status = format!("recording {}", path.display());
                            episode = Some(Episode { recorder, meta, path, started: now });
                        } else {
                            status = "resumed after the emergency stop; still recording".into();
                        }
                    }
                    EpisodeEvent::Finished { success } => {
                        if let Some(mut e) = episode.take() {
                            *link.record_tap.lock().unwrap_or_else(|p| p.into_inner()) = None;
                            e.meta.success = Some(success);
                            let summary = e.recorder.finish(&e.meta)?;
                            saved += 1;
                            status = format!("saved {} ({} messages, {} dropped), marked {}", e.path.display(), summary.messages, summary.dropped, if success { "success" } else { "failure" });
                            if saved >= args.episodes {
                                break 'control;
                            }
                        }
                    }
                    EpisodeEvent::Discarded => {
                        if let Some(e) = episode.take() {
                            *link.record_tap.lock().unwrap_or_else(|p| p.into_inner()) = None;
                            let _ = e.recorder.finish(&e.meta);
                            std::fs::remove_file(&e.path).with_context(|| format!("removing {}", e.path.display()))?;
                            status = format!("discarded {}; space records it again", e.path.display());
                        }
                    }
                    EpisodeEvent::Quit => break 'control,
                }
            }

            let mut action = teleop.action(now, period.as_secs_f64());
            if scripted && teleop.mode == Mode::Recording {
                // Each expert action is used once; without a new one, hold still.
                let fresh = link.expert.get().filter(|e| Some(e.seq) != last_expert_seq);
                action = match fresh.as_deref().and_then(|e| Action::from_vector(&e.msg.data.iter().map(|&v| v as f32).collect::<Vec<_>>()).map(|a| (e.seq, a))) {
                    Some((seq, a)) => {
                        last_expert_seq = Some(seq);
                        teleop.gripper = a.gripper;
                        a
                    }
                    None => Action::hold(teleop.gripper),
                };
            }
            control.actor_mut().0 = Some(action);
            let image = link.images.get();
            let joints = link.joints.get();
            let result = control.step(now, image.as_deref(), joints.as_deref());
            let stamp_ns = wall_ns();
            for m in to_outbound(&result.command, out.interface, &out.frame_id, stamp_ns, out.gripper_closed_rad) {
                link.send(m);
            }
            if let Some(e) = &episode {
                let cmd = &result.command;
                let p = period.as_secs_f64();
                let g = cmd.gripper.unwrap_or(teleop.gripper);
                let h = &e.recorder;
                h.record(stamp_ns, Sample::Action([cmd.linear_m_s.x * p, cmd.linear_m_s.y * p, cmd.linear_m_s.z * p, cmd.angular_rad_s.x * p, cmd.angular_rad_s.y * p, cmd.angular_rad_s.z * p, g]));
                let header = msg::Header { stamp: msg::Time::from_nanos(stamp_ns), frame_id: out.frame_id.clone() };
                h.record(stamp_ns, Sample::EePose(msg::PoseStamped { header, pose: msg::Pose::from(&control.last_pose()) }));
                if let Some(j) = &joints {
                    if let Some(i) = j.msg.name.iter().position(|n| *n == c.gripper.joint_name) {
                        let knuckle = j.msg.position.get(i).copied().unwrap_or(f64::NAN);
                        h.record(stamp_ns, Sample::Gripper(msg::JointState { header: j.msg.header.clone(), name: vec![c.gripper.joint_name.clone()], position: vec![knuckle], velocity: vec![], effort: vec![] }));
                    }
                }
            }
            ticks.push(now);
            ticks.retain(|t| now.duration_since(*t) < Duration::from_secs(2));
            let rate = ticks.len() as f64 / 2.0;
            let hold = result.hold.as_ref().map(ToString::to_string);
            if interactive {
                draw(&mut screen, args, &teleop, saved, episode.as_ref().map(|e| now.duration_since(e.started)), rate, hold.as_deref(), &status)?;
            }

            pacer.wait();
        }
        Ok(())
    })();
    mcr::control::send_zero(&link, control.last_pose(), &out);
    if let Some(e) = episode.take() {
        *link.record_tap.lock().unwrap_or_else(|p| p.into_inner()) = None;
        // Quit (or failed) mid-episode: kept, without a verdict.
        e.recorder.finish(&e.meta)?;
    }
    outcome?;
    link.shutdown();
    drop(_raw);
    println!("{saved} episodes saved in {}", args.out.display());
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
fn draw(screen: &mut std::io::Stdout, args: &TeleopArgs, t: &Teleop, saved: u32, elapsed: Option<Duration>, rate: f64, hold: Option<&str>, status: &str) -> anyhow::Result<()> {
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
