//! `mcr train`, `mcr quantize` and `mcr eval`: demos → policy bundle (→ its int8 encoder) →
//! success rate in the stand-in.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::ProgressBar;

use mcr::config::SimSetup;
use mcr::control::Homeward;
use mcr::policy::{Encoder, Policy};
use mcr::record::{EpisodeMeta, Operator};
use mcr::robot::safety::{Horizon, SafetyFilter};
use mcr::sim::episode::{run_episode, Driver, EpisodeSpec};
use mcr::sim::Cell;
use mcr::spaces::{Action, Observation};
use mcr::train::{self, Observe, TrainConfig, Trainee};

use crate::cli::{EvalArgs, ImageStorage, QuantizeArgs, TrainArgs};

fn bar(template: &str) -> ProgressBar {
    super::progress_bar(0, template)
}

pub fn quantize(args: &QuantizeArgs) -> anyhow::Result<()> {
    let config = mcr::quantize::QuantizeConfig {
        calibration_frames: args.calibration_frames as usize,
        heldout_frames: args.heldout_frames as usize,
        python: args.python.python.clone(),
    };
    let demos: Vec<String> = args.demos.iter().map(|d| d.display().to_string()).collect();
    println!(
        "quantising the encoder of {} on frames of {} (PyTorch through {})",
        args.policy.display(),
        demos.join(", "),
        args.python.python.display()
    );
    let report = mcr::quantize::quantize_bundle(&args.policy, &args.demos, &config)?;
    let q = &report.int8;
    println!(
        "calibrated on {} frames of {} episodes (sha256 {}) with PyTorch {} ({} engine) in {:.1} s",
        q.calibration_frames,
        q.calibration_episodes.len(),
        &q.calibration_sha256[..16],
        q.torch,
        q.engine,
        report.run.seconds
    );
    println!("passed the guard against fp32 on the held-out episodes: {}", report.parity);
    println!(
        "{} written into {}; run it with --precision int8 (or auto with allow_int8)",
        q.file.display(),
        args.policy.display()
    );
    Ok(())
}

pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let compute = super::compute(&args.compute)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let encoder_file = match (&args.encoder, args.random_encoder) {
        _ if args.from_scratch => None,
        (Some(path), _) => Some(path.clone()),
        (None, Some(backbone)) => {
            let path = args.out.join(format!("encoder_random_{backbone}_seed0.safetensors"));
            if !path.exists() {
                mcr::policy::encoder::write_generated(backbone, 0, &path)?;
            }
            tracing::warn!("RANDOM ENCODER: a randomly initialised, frozen {backbone}, a baseline only; for pre-trained features use policies/encoders/standin-mcr-resnet18.safetensors or the converted MCR weights");
            Some(path)
        }
        (None, None) => {
            anyhow::bail!("give --encoder <file>, --random-encoder <backbone> or --from-scratch")
        }
    };
    let frozen = encoder_file.map(|f| Encoder::load(&f, compute).map(|e| (f, e))).transpose()?;
    let loading = bar("demos {bar:30} {pos}/{len} episodes {elapsed}");
    let demos = match &frozen {
        Some((file, encoder)) => {
            println!("encoder: {} ({})", file.display(), encoder.backbone());
            let sha = mcr::weights::file_sha256(file)?;
            train::load_demos(&args.demos, Observe::Features { encoder, sha256: &sha }, &loading)?
        }
        None => {
            println!(
                "encoder: {} trained from scratch with the head",
                mcr::weights::Backbone::Conv4
            );
            train::load_demos(&args.demos, Observe::Squares(Trainee::scratch_squares()), &loading)?
        }
    };
    loading.finish_and_clear();
    let samples: i64 = demos.episodes.iter().map(|e| e.actions.size()[0]).sum();
    let fps = if demos.encode_seconds > 0.0 {
        demos.encoded_frames as f64 / demos.encode_seconds
    } else {
        0.0
    };
    println!(
        "demos: {} episodes, {samples} steps at {} Hz; {}{}",
        demos.episodes.len(),
        demos.control_rate_hz,
        if frozen.is_some() {
            format!(
                "features: {} episodes from cache, {} frames encoded ({fps:.1} frames/s)",
                demos.cached, demos.encoded_frames
            )
        } else {
            format!("frames: {samples} squares of 84² held as bytes")
        },
        if demos.skipped_failures > 0 {
            format!("; {} failed episodes left out", demos.skipped_failures)
        } else {
            String::new()
        }
    );
    let trainee = match &frozen {
        Some((file, encoder)) => Trainee::FrozenEncoder { encoder, file },
        None => Trainee::FromScratch,
    };
    let config = TrainConfig {
        epochs: args.epochs,
        batch_size: args.batch,
        learning_rate: args.lr,
        val_fraction: args.val_fraction,
        seed: args.seed,
    };
    let progress = bar("training {bar:30} epoch {pos}/{len} {msg} {elapsed}");
    let report = train::train(&demos, &trainee, &config, &args.out, args.resume, &progress)?;
    progress.finish_and_clear();
    let best = report.best_epoch;
    println!(
        "trained {} steps in {:.1} s ({:.1} steps/s); best epoch {} of {}: train NLL {:.3}, val NLL {:.3} ({} train / {} val episodes)",
        report.steps,
        report.seconds,
        report.steps as f64 / report.seconds.max(1e-9),
        best + 1,
        report.train_nll.len(),
        report.train_nll[best],
        report.val_nll[best],
        report.train_episodes.len(),
        report.val_episodes.len()
    );
    if let Some(r2) = &report.val_action_r2 {
        let shown: Vec<String> = r2.iter().map(|v| format!("{v:.2}")).collect();
        println!(
            "held-out actions explained (R², dx dy dz drx dry drz gripper): {}",
            shown.join(" ")
        );
    }
    println!("policy bundle, train_report.json and loss.png in {}", args.out.display());
    Ok(())
}

#[derive(serde::Serialize)]
struct TrialLog {
    trial: u32,
    seed: u64,
    start_spread: f64,
    success: bool,
    steps: usize,
    seconds: f64,
    refused_steps: usize,
    policy_errors: usize,
    final_object_position_m: [f64; 3],
    /// Where a failed stand-in trial went wrong, for tasks that sort their failures (rearrange).
    #[serde(skip_serializing_if = "Option::is_none")]
    failure: Option<&'static str>,
    /// How far the arm was turned in the seconds after the gripper was first closed (None: it
    /// never was); see [`mcr::sim::episode::EpisodeOutcome::turn_after_close_rad`].
    turn_after_close_rad: Option<f64>,
    recording: Option<PathBuf>,
}

/// The policy while a trial runs; between trials the arm holds.
struct Gated {
    policy: Policy,
    running: bool,
}

impl mcr::control::Actor for Gated {
    fn act(&mut self, obs: &Observation) -> Result<Action, mcr::control::ActorError> {
        if self.running {
            Ok(self.policy.act(obs)?)
        } else {
            Ok(Action::hold(obs.proprio.gripper))
        }
    }
}

fn print_table(task: mcr::sim::TaskKind, successes: usize, trials: u32, log: &std::path::Path) {
    println!();
    println!("| task | successes / trials |");
    println!("| --- | --- |");
    println!("| {task} | {successes} / {trials} |");
    println!();
    println!("per-trial results: {}", log.display());
}

/// The operator's keys around the policy on the robot: space starts a trial, y/n end it with a
/// verdict, e/Esc is the (latched) emergency stop, q quits.
struct Trials<'a> {
    args: &'a EvalArgs,
    operator: mcr::teleop::OperatorSession,
    log: std::fs::File,
    log_path: PathBuf,
    done: u32,
    successes: usize,
    started: Option<std::time::Instant>,
    status: String,
}

impl<L: mcr::control::runtime::Link> mcr::control::runtime::Hooks<Homeward<Gated>, L>
    for Trials<'_>
{
    type Error = anyhow::Error;

    fn before_step(
        &mut self,
        now: std::time::Instant,
        actor: &mut Homeward<Gated>,
        _link: &mut L,
    ) -> anyhow::Result<mcr::control::runtime::Directive> {
        use mcr::control::runtime::Directive;
        use mcr::teleop::{Key, Mode, Press};
        let mut directive = Directive::Continue;
        if let Some(said) = self.operator.home_before_next(actor.motion(), now) {
            self.status = said;
        }
        for key in super::teleop::pressed_keys() {
            // Motion, gripper and speed keys mean nothing here: the policy drives.
            if matches!(
                key,
                Key::Move { .. }
                    | Key::GripperClose
                    | Key::GripperOpen
                    | Key::Faster
                    | Key::Slower
                    | Key::Discard
            ) {
                continue;
            }
            match self.operator.press(key, now) {
                Some(Press::NotYet(why)) => self.status = format!("not yet: {why}"),
                Some(Press::ResumedHoming) => {
                    // Space released the stop; the way home goes on, no trial yet.
                    directive = Directive::Resume;
                    self.status = "resumed: returning to home".into();
                }
                Some(Press::Started { resumed }) => {
                    if resumed {
                        directive = Directive::Resume;
                    }
                    self.started.get_or_insert(now);
                    self.status = format!(
                        "trial {} running: y success, n failure, e emergency stop",
                        self.done + 1
                    );
                }
                Some(Press::Finished { success }) => {
                    let seconds =
                        self.started.take().map_or(0.0, |s| now.duration_since(s).as_secs_f64());
                    self.successes += usize::from(success);
                    writeln!(self.log, "{}", serde_json::json!({"trial": self.done, "success": success, "seconds": seconds}))
                        .with_context(|| format!("writing {}", self.log_path.display()))?;
                    self.done += 1;
                    self.status = format!(
                        "trial {} marked {}",
                        self.done,
                        if success { "success" } else { "failure" }
                    );
                    if self.done >= self.args.trials {
                        return Ok(Directive::Quit);
                    }
                }
                Some(Press::EmergencyStop) => {
                    self.status =
                        "EMERGENCY STOP: every command is zero; space resumes the trial".into();
                    directive = Directive::EmergencyStop;
                    break;
                }
                Some(Press::Quit) => return Ok(Directive::Quit),
                Some(Press::Discarded) | None => {}
            }
        }
        actor.inner.running = self.operator.keys.mode == Mode::Recording;
        actor.homing = self.operator.homing();
        Ok(directive)
    }

    fn after_step(&mut self, tick: &mcr::control::runtime::Tick<'_>) -> anyhow::Result<()> {
        let (joints, moved) = (tick.output.joints.as_ref(), tick.output.hold.is_none());
        if let Some(progress) = self.operator.watch_homing(tick.now, joints, moved)? {
            self.status = progress.to_string();
            if let mcr::robot::homing::Progress::Arrived { .. } = progress {
                self.status +=
                    &format!("; reset the scene, then space starts trial {}", self.done + 1);
            }
        }
        let hold =
            tick.output.hold.as_ref().map(ToString::to_string).unwrap_or_else(|| "fresh".into());
        let a = self.args;
        print!(
            "\x1b[2J\x1b[H{} on the robot: trial {} of {}, {} successes so far\r\nstreams: {hold}\r\n{}\r\n[space] start  [y] success  [n] failure  [e/Esc] EMERGENCY STOP  [q] quit\r\n",
            a.task,
            (self.done + 1).min(a.trials),
            a.trials,
            self.successes,
            self.status
        );
        std::io::stdout().flush()?;
        Ok(())
    }
}

/// Operator-run trials over ROS: the same node and runtime as `mcr run`, gated by the operator's keys.
fn robot_eval(args: &EvalArgs) -> anyhow::Result<()> {
    let setup = mcr::config::RobotSetup::load(&args.robot_config)?;
    let c = &setup.config;
    let compute = super::compute(&args.compute)?;
    let (policy, features) = super::run::load_policy(&setup, &args.policy, compute)?;
    let scene = super::layout(&setup.workspace, &setup.camera, &policy);
    let out_dir = args.out.clone().unwrap_or_else(|| args.policy.join("eval"));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let log_path = out_dir.join("trials.jsonl");
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let period = std::time::Duration::from_secs_f64(1.0 / c.control.rate_hz);
    let actor = Homeward::new(Gated { policy, running: false }, setup.home.motion(), period);
    let (link, mut control, out) =
        super::run::build(&setup, actor, setup.domain_id()?, None, features)?;
    let raw = super::teleop::RawTerminal::enter()?;
    let mut trials = Trials {
        args,
        operator: mcr::teleop::OperatorSession::new(mcr::teleop::Teleop::new(0.0, 0.0, period)),
        log,
        log_path: log_path.clone(),
        done: 0,
        successes: 0,
        started: None,
        status: "waiting for the robot's streams".to_owned(),
    };
    let attention = gradcam(args)?;
    let view = super::open_view(
        &args.view,
        &format!("mcr eval --robot {}", args.task),
        &scene,
        attention,
    )?;
    let finished =
        mcr::view::run_viewed(&mut control, &link, &out, &mut trials, None, view.as_ref());
    link.shutdown();
    super::close_view(view);
    drop(raw);
    if trials.started.is_some() {
        println!(
            "trial {} was running when the loop ended ({}); it is not counted",
            trials.done + 1,
            finished.as_ref().map_or_else(|e| e.to_string(), |f| format!("{:?}", f.ending))
        );
    }
    finished.map_err(super::teleop::runtime_error)?;
    print_table(args.task, trials.successes, trials.done, &log_path);
    Ok(())
}

/// The Grad-CAM `--gradcam` asks for: of the policy's own encoder.
fn gradcam(args: &EvalArgs) -> anyhow::Result<Option<mcr::view::SharedAttention>> {
    if !args.gradcam {
        return Ok(None);
    }
    if args.robot {
        tracing::warn!("--gradcam on the robot: a backward pass per frame shares the CPU with the control loop");
    }
    Ok(Some(super::centricity::bundle_attention(&args.policy)?))
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    if args.robot {
        return robot_eval(args);
    }
    let setup = SimSetup::load(&args.config)?;
    let compute = super::compute(&args.compute)?;
    let policy = Policy::load(&args.policy, compute)
        .with_context(|| format!("loading policy {}", args.policy.display()))?;
    let rate = policy.manifest().control_rate_hz;
    println!(
        "policy {} (encoder {}), {} trials of {} from seed {}, start spread {}",
        args.policy.display(),
        policy.encoder()?.source(),
        args.trials,
        args.task,
        args.seed,
        args.start.spread
    );
    let out = args.out.clone().unwrap_or_else(|| args.policy.join("eval"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let log_path = out.join("trials.jsonl");
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let mut cell = Cell::new(args.task, &setup.camera, &setup.home)?;
    let filter =
        SafetyFilter::new(setup.limits.clone(), setup.workspace.clone(), Horizon::ONE_PERIOD);
    let mut policy = policy;
    let scene = super::layout(&setup.workspace, &setup.camera, &policy);
    let views = super::EpisodeViews::new(&args.view, scene, args.trials, gradcam(args)?);
    let progress = bar("rollouts {bar:30} {pos}/{len} {msg} {elapsed}");
    progress.set_length(u64::from(args.trials));
    let mut successes = 0;
    let mut failures = std::collections::BTreeMap::<&str, usize>::new();
    let time_limit_steps = (args.task.time_limit_s() * rate) as usize;
    if let Some(n) = args.max_steps.filter(|&n| (n as usize) < time_limit_steps) {
        tracing::warn!("trials end after {n} steps, before {}'s time limit of {time_limit_steps}: a cut-short trial counts as failed, so these are not success rates", args.task);
    }
    for trial in 0..args.trials {
        let seed = args.seed + u64::from(trial);
        let start = args.start.at(seed)?;
        let name = format!("{}_trial{trial:02}_seed{seed}", args.task);
        let spec = EpisodeSpec {
            start,
            period_s: 1.0 / rate,
            max_steps: time_limit_steps.min(args.max_steps.map_or(usize::MAX, |n| n as usize)),
            steps_after_success: 0,
            camera_rate_hz: setup.config.camera.rate_hz,
            gripper: setup.config.gripper.clone(),
            view: views.open(&name)?,
        };
        let started = std::time::Instant::now();
        let mut rollout = || -> anyhow::Result<_> {
            if !args.record {
                return Ok((
                    run_episode(&mut cell, &spec, Driver::Observing(&mut policy), &filter, None)?,
                    None,
                ));
            }
            let path = out.join(format!("{name}.mcap"));
            let mut meta: EpisodeMeta = super::demos::episode_meta(
                &setup,
                args.task,
                start,
                Operator::Policy,
                mcr::wire::wall_ns(),
            )?;
            meta.control_rate_hz = rate;
            let recording = super::demos::Recording {
                path: &path,
                options: &super::demos::record_options(ImageStorage::Jpeg),
                meta,
                segmentation: false,
            };
            let outcome = super::demos::record_episode(
                &setup,
                &mut cell,
                &spec,
                Driver::Observing(&mut policy),
                &filter,
                recording,
            )?;
            Ok((outcome, Some(path)))
        };
        let rolled = rollout();
        super::end_episode_view(spec.view, rolled.as_ref().map(|(o, _)| o.success));
        let (outcome, recording) = rolled?;
        successes += usize::from(outcome.success);
        let p = outcome.final_object_position;
        let entry = TrialLog {
            trial,
            seed,
            start_spread: args.start.spread,
            success: outcome.success,
            steps: outcome.steps,
            seconds: started.elapsed().as_secs_f64(),
            refused_steps: outcome.refused,
            policy_errors: outcome.actor_errors,
            final_object_position_m: [p.x, p.y, p.z],
            failure: cell.failure().map(mcr::sim::Failure::name),
            turn_after_close_rad: outcome.turn_after_close_rad,
            recording,
        };
        if let Some(kind) = entry.failure {
            *failures.entry(kind).or_insert(0) += 1;
        }
        writeln!(log, "{}", serde_json::to_string(&entry)?)
            .with_context(|| format!("writing {}", log_path.display()))?;
        progress.set_message(format!("{successes} successes"));
        progress.inc(1);
    }
    progress.finish_and_clear();
    print_table(args.task, successes, args.trials, &log_path);
    if !failures.is_empty() {
        let sorted: Vec<String> = failures.iter().map(|(k, n)| format!("{k} {n}")).collect();
        println!("where the failures went wrong: {}", sorted.join(", "));
    }
    Ok(())
}
