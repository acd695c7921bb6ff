//! `mcr bench …`: figures printed as a table (and JSON for scripts), never asserted.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

use mcr::policy::bundle::{EncoderRef, Normalization};
use mcr::policy::{self, Compute, Encoder, Head, Manifest, Policy, Precision, StageTimes};
use mcr::spaces::{ImageFrame, Observation, Proprio, Sight};
use mcr::stats::Percentiles;

use crate::cli::{
    BenchBundleArgs, BenchLerobotArgs, BenchLoopArgs, BenchPolicyArgs, BenchRecordArgs,
    BenchSimArgs, BenchTrainArgs, TriggerArg,
};

#[derive(Serialize)]
struct PolicyBench {
    device: String,
    backbone: String,
    encoder: String,
    frame: &'static str,
    runs: u32,
    warmup: u32,
    results: Vec<RunResult>,
}

#[derive(Serialize)]
struct RunResult {
    precision: Precision,
    threads: usize,
    preprocess: Percentiles,
    encoder: Percentiles,
    head: Percentiles,
    total: Percentiles,
}

/// A 640x480 frame with structure (gradients and blocks), as a D435i delivers it.
fn test_frame() -> ImageFrame {
    let (w, h) = (640u32, 480u32);
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let block = ((x / 40 + y / 40) % 2) as u8 * 60;
            data.extend([
                (x * 255 / w) as u8 ^ block,
                (y * 255 / h) as u8,
                block.wrapping_add((x + y) as u8),
            ]);
        }
    }
    ImageFrame::rgb8(w, h, data)
}

fn test_observation() -> Observation {
    Observation {
        sight: Sight::Frame(Arc::new(test_frame())),
        proprio: Proprio {
            joint_positions_rad: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
            ee_position_m: Vector3::new(0.49, 0.13, 0.49),
            base_from_ee: Rotation3::identity(),
            gripper: 0.0,
        },
    }
}

fn build_policy(
    encoder_file: Option<&std::path::Path>,
    backbone: mcr::weights::Backbone,
    compute: Compute,
    rate_hz: f64,
    python: &std::path::Path,
) -> anyhow::Result<Policy> {
    let encoder = match encoder_file {
        _ if compute.precision == Precision::Int8 => {
            let (encoder, parity) =
                mcr::quantize::for_benchmark(encoder_file, backbone, &test_frame(), python)?;
            println!("int8 encoder calibrated on synthetic frames (timing only); against fp32 on those {parity}");
            encoder
        }
        Some(path) => Encoder::load(path, compute)?,
        None => Encoder::generated(backbone, 0, compute),
    };
    let encoder_ref = EncoderRef::new("<bench>".into(), String::new(), &encoder);
    let manifest = Manifest::new(encoder_ref, Normalization::identity(), rate_hz);
    let head = Head::new(manifest.head_dims(), compute.device);
    Ok(Policy::new(manifest, encoder, head)?)
}

/// Per-step action spread of keyboard demos at 10 Hz (3 mm, 0.01 rad, the gripper's full range):
/// a random head's outputs of a few units become a few cm/s, inside every limit of the filter.
const DEMO_ACTION_STD: [f32; 7] = [0.003, 0.003, 0.003, 0.01, 0.01, 0.01, 0.5];

pub fn bundle(args: &BenchBundleArgs) -> anyhow::Result<()> {
    if args.out.exists() {
        anyhow::bail!("{} already exists; name a new folder", args.out.display());
    }
    let written = write_bundle(args);
    if written.is_err() {
        // The folder did not exist before: leave nothing half-written behind.
        let _ = std::fs::remove_dir_all(&args.out);
    }
    written
}

fn write_bundle(args: &BenchBundleArgs) -> anyhow::Result<()> {
    let encoder_path = match &args.encoder {
        Some(path) => {
            std::fs::canonicalize(path).with_context(|| format!("encoder {}", path.display()))?
        }
        None => {
            std::fs::create_dir_all(&args.out)
                .with_context(|| format!("creating {}", args.out.display()))?;
            let path = args.out.join("encoder.safetensors");
            mcr::policy::encoder::write_generated(args.backbone, args.seed, &path)?;
            path
        }
    };
    let encoder = Encoder::load(&encoder_path, Compute::cpu())?;
    let backbone = encoder.backbone();
    let file =
        if args.encoder.is_some() { encoder_path.clone() } else { "encoder.safetensors".into() };
    let encoder_ref = EncoderRef::new(file, mcr::weights::file_sha256(&encoder_path)?, &encoder);
    let mut normalization = Normalization::identity();
    normalization.action_std = DEMO_ACTION_STD.to_vec();
    normalization.action_mean[6] = 0.5;
    let manifest = Manifest::new(encoder_ref, normalization, args.rate_hz);
    tch::manual_seed(args.seed);
    let head = Head::new(manifest.head_dims(), tch::Device::Cpu);
    Policy::new(manifest, encoder, head)?.save(&args.out)?;
    println!(
        "{}: a {backbone} benchmark policy at {} Hz (random head; never on a robot)",
        args.out.display(),
        args.rate_hz
    );
    if args.int8 {
        let report = mcr::quantize::quantize_benchmark_bundle(
            &args.out,
            &test_frame(),
            &args.python.python,
        )?;
        println!(
            "with an int8 encoder ({} block(s) kept fp32) calibrated and judged on synthetic frames: {}",
            report.int8.fp32_blocks, report.parity
        );
    }
    Ok(())
}

pub fn policy(args: &BenchPolicyArgs) -> anyhow::Result<()> {
    let device = policy::parse_device(&args.device)?;
    let obs = test_observation();
    let mut results = Vec::new();
    let mut source = String::new();
    let mut backbone = String::new();
    for &asked in &args.precision {
        let mut policy = build_policy(
            args.encoder.as_deref(),
            args.backbone,
            Compute::new(device, asked),
            10.0,
            &args.python.python,
        )?;
        // What `auto` resolved to is what ran.
        let precision = policy.encoder()?.precision();
        if results.is_empty() {
            source = policy.encoder()?.source().to_string();
            backbone = policy.encoder()?.backbone().to_string();
            println!("mcr bench policy: {backbone}, {source}");
            println!(
                "device {device:?}, 640x480 rgb8 frame, batch 1, {} timed runs after {} warm-up",
                args.runs, args.warmup
            );
            println!(
                "{:>9} {:>7}  {:<10} {:>9} {:>9} {:>9} {:>9}",
                "precision", "threads", "stage", "median", "p90", "p99", "max"
            );
        }
        for &threads in &args.threads {
            policy::set_threads(threads);
            for _ in 0..args.warmup {
                policy.act_timed(&obs)?;
            }
            let mut times: Vec<StageTimes> = Vec::with_capacity(args.runs as usize);
            for _ in 0..args.runs {
                times.push(policy.act_timed(&obs)?.1);
            }
            let pick = |f: fn(&StageTimes) -> Duration| {
                Percentiles::of(&times.iter().map(f).collect::<Vec<_>>())
                    .context("--runs must be at least 1")
            };
            let r = RunResult {
                precision,
                threads,
                preprocess: pick(|t| t.preprocess)?,
                encoder: pick(|t| t.encoder)?,
                head: pick(|t| t.head)?,
                total: pick(StageTimes::total)?,
            };
            for (stage, p) in [
                ("preprocess", &r.preprocess),
                ("encoder", &r.encoder),
                ("head", &r.head),
                ("total", &r.total),
            ] {
                let name = if asked == precision {
                    format!("{precision:?}")
                } else {
                    format!("{asked:?}:{precision:?}")
                }
                .to_lowercase();
                println!(
                    "{name:>9} {threads:>7}  {stage:<10} {:>7.2}ms {:>7.2}ms {:>7.2}ms {:>7.2}ms",
                    p.median_ms, p.p90_ms, p.p99_ms, p.max_ms
                );
            }
            results.push(r);
        }
    }
    if let Some(path) = &args.json {
        let report = PolicyBench {
            device: format!("{device:?}"),
            backbone,
            encoder: source,
            frame: "640x480 rgb8",
            runs: args.runs,
            warmup: args.warmup,
            results,
        };
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The camera and the UR driver, played by a second node in this process, and a listener that
/// times each command's arrival.
/// The peer's log: commands by stamp with their arrival, frames by stamp with their publish.
type PeerRecord = (Vec<(i64, std::time::Instant)>, Vec<(i64, std::time::Instant)>);

fn loop_peer(
    domain_id: u16,
    setup: &mcr::config::RobotSetup,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<PeerRecord>> {
    use mcr::msg;
    use mcr::ros;
    let c = &setup.config;
    let (ctx, mut node) = ros::new_node(domain_id, "mcr_bench_peer")?;
    let images =
        ros::advertise::<msg::Image>(&mut node, &c.camera.image_topic, ros::publisher_qos())?;
    let joints =
        ros::advertise::<msg::JointState>(&mut node, &c.joints.topic, ros::publisher_qos())?;
    let commands = ros::subscribe::<msg::TwistStamped>(
        &mut node,
        &c.output.topic,
        ros::subscription_qos(mcr::config::QosChoice::Reliable),
    )?;
    let frame = test_frame();
    let image = msg::Image {
        header: msg::Header::default(),
        height: 480,
        width: 640,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 640 * 3,
        data: frame.data,
    };
    let mut names: Vec<String> = mcr::spaces::JOINT_NAMES.iter().map(|s| s.to_string()).collect();
    names.push(c.gripper.joint_name.clone());
    let mut q = setup.home.joint_positions_rad.to_vec();
    q.push(0.0);
    Ok(std::thread::Builder::new().name("bench-peer".into()).spawn(move || {
        let _keep = (ctx, node);
        let start = std::time::Instant::now();
        let (mut next_image, mut next_joints) = (start, start);
        let (mut arrivals, mut published) = (Vec::new(), Vec::new());
        while !stop.load(Ordering::SeqCst) {
            let now = std::time::Instant::now();
            let stamp = msg::Time::from_nanos(mcr::wire::wall_ns());
            if now >= next_image {
                let mut m = image.clone();
                m.header.stamp = stamp;
                if images.publish(m).is_ok() {
                    published.push((stamp.as_nanos(), now));
                }
                next_image += Duration::from_secs_f64(1.0 / 30.0);
            }
            if now >= next_joints {
                let m = msg::JointState {
                    header: msg::Header { stamp, frame_id: String::new() },
                    name: names.clone(),
                    position: q.clone(),
                    ..Default::default()
                };
                let _ = joints.publish(m);
                next_joints += Duration::from_millis(2);
            }
            while let Ok(Some((cmd, _))) = commands.take() {
                arrivals.push((cmd.header.stamp.as_nanos(), std::time::Instant::now()));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        (arrivals, published)
    })?)
}

/// What each step of the benchmarked loop did.
#[derive(Clone)]
struct StepRecord {
    started: std::time::Instant,
    stamp_ns: i64,
    image_at: Option<std::time::Instant>,
    /// The header stamp of the frame the step used (the peer's publish time).
    image_stamp_ns: Option<i64>,
    inference: Option<Duration>,
    held: bool,
}

#[derive(Default)]
struct StepLog(Vec<StepRecord>);

impl<A: mcr::control::Actor, L: mcr::control::runtime::Link> mcr::control::runtime::Hooks<A, L>
    for StepLog
{
    type Error = std::convert::Infallible;

    fn after_step(&mut self, t: &mcr::control::runtime::Tick<'_>) -> Result<(), Self::Error> {
        let o = t.output;
        self.0.push(StepRecord {
            started: t.now,
            stamp_ns: t.stamp_ns,
            image_at: t.image.map(|i| i.at),
            image_stamp_ns: t.image.map(|i| i.msg.stamp_ns),
            inference: o.inference,
            held: o.hold.is_some(),
        });
        Ok(())
    }
}

pub fn control_loop(args: &BenchLoopArgs) -> anyhow::Result<()> {
    let mut setup = mcr::config::RobotSetup::load(&args.config)?;
    setup.config.output.interface = mcr::config::OutputInterface::Twist;
    // A random policy: never on the robot's topics, even on a domain a real cell shares.
    let c = &mut setup.config;
    c.camera.image_topic = "/mcr_bench_loop/image_raw".into();
    c.joints.topic = "/mcr_bench_loop/joint_states".into();
    c.output.topic = "/mcr_bench_loop/twist".into();
    c.gripper.command_topic = "/mcr_bench_loop/gripper".into();
    match args.trigger {
        Some(TriggerArg::Frame) => setup.config.control.trigger = mcr::config::Trigger::Frame,
        Some(TriggerArg::Tick) => setup.config.control.trigger = mcr::config::Trigger::Tick,
        None => {}
    }
    let c = setup.config.clone();
    if c.control.threads > 0 {
        policy::set_threads(c.control.threads);
    }
    let compute = super::config_compute(&c.control)?;
    let policy = build_policy(
        args.encoder.as_deref(),
        mcr::weights::Backbone::Resnet50,
        compute,
        c.control.rate_hz,
        &args.python.python,
    )?;
    let source = policy.encoder()?.source().to_string();
    let precision = policy.encoder()?.precision();
    let peer_stop = Arc::new(AtomicBool::new(false));
    let peer = loop_peer(args.domain_id, &setup, Arc::clone(&peer_stop))?;
    let (link, mut control, out) = super::run::build(&setup, policy, args.domain_id, None, None)?;
    println!(
        "mcr bench loop: resnet50, {source}, {:?} {:?}, {} Hz, steps on {:?}, {} frames after {} warm-up",
        compute.device, precision, c.control.rate_hz, c.control.trigger, args.frames, args.warmup
    );
    let n = Some(args.warmup + args.frames);
    let mut off = StepLog::default();
    let finished = mcr::control::runtime::run(&mut control, &link, &out, &mut off, n);
    let mut stats = finished.map_err(|e| anyhow::anyhow!("{e}"))?.stats;
    let view = super::open_view(
        &args.view,
        "mcr bench loop",
        &mcr::view::CellLayout::new(&setup.workspace, &setup.camera),
        None,
    )?;
    let mut on = None;
    if let Some(view) = &view {
        let mut steps = StepLog::default();
        let mut timed =
            Timed { inner: mcr::view::Viewed::new(&mut steps, view), spent: Vec::new() };
        let finished = mcr::control::runtime::run(&mut control, &link, &out, &mut timed, n);
        let mut viewed_stats = finished.map_err(|e| anyhow::anyhow!("{e}"))?.stats;
        let spent = timed.spent;
        on = Some((steps, spent, viewed_stats.summary_and_reset()));
    }
    std::thread::sleep(Duration::from_millis(300));
    peer_stop.store(true, Ordering::SeqCst);
    let (arrivals, published) = peer.join().map_err(|_| anyhow::anyhow!("bench peer panicked"))?;
    let peer = PeerLog { arrivals: arrivals.into_iter().collect(), published };
    link.shutdown();
    let dropped = view.as_ref().map_or(0, mcr::view::View::dropped);
    super::close_view(view);

    let label = if on.is_some() { "rerun view off: " } else { "" };
    let off_overhead = report(label, &off, args.warmup, &peer);
    println!("{label}{}", stats.summary_and_reset());
    if let Some((steps, spent, summary)) = on {
        let on_overhead = report("rerun view on:  ", &steps, args.warmup, &peer);
        show(
            "rerun view on:  its hooks on the control thread",
            &spent[(args.warmup as usize).min(spent.len())..],
        );
        if let (Some(a), Some(b)) = (Percentiles::of(&off_overhead), Percentiles::of(&on_overhead))
        {
            println!(
                "rerun view adds {:+.2} ms at p50, {:+.2} ms at p99 of the loop overhead; {dropped} steps dropped by its queue",
                b.median_ms - a.median_ms,
                b.p99_ms - a.p99_ms
            );
        }
        println!("rerun view on:  {summary}");
    }
    Ok(())
}

fn show(name: &str, v: &[Duration]) {
    match Percentiles::of(v) {
        Some(p) => println!(
            "{name:<60} p50 {:>7.2} ms   p99 {:>7.2} ms   max {:>7.2} ms   (n = {})",
            p.median_ms, p.p99_ms, p.max_ms, p.count
        ),
        None => println!("{name:<60} no samples"),
    }
}

/// What the benchmark's peer saw: when each command arrived (by its stamp), and when it
/// published each frame (stamp, instant).
struct PeerLog {
    arrivals: std::collections::HashMap<i64, std::time::Instant>,
    published: Vec<(i64, std::time::Instant)>,
}

/// For every frame the peer published while the timed steps ran: from its publish to the arrival
/// of the first command computed from it or a newer frame. That is the reaction to a scene that
/// changed in that frame (the policy's output follows its input), measured over every frame
/// instead of one change a second.
fn reactions(steps: &[StepRecord], peer: &PeerLog) -> Vec<Duration> {
    let (Some(first), Some(last)) = (steps.first(), steps.last()) else { return Vec::new() };
    let mut out = Vec::new();
    for &(stamp, at) in
        peer.published.iter().filter(|(_, at)| *at >= first.started && *at < last.started)
    {
        let answer = steps
            .iter()
            .filter(|r| !r.held && r.image_stamp_ns.is_some_and(|s| s >= stamp))
            .find_map(|r| peer.arrivals.get(&r.stamp_ns));
        if let Some(got) = answer {
            out.push(got.saturating_duration_since(at));
        }
    }
    out
}

/// Print one run's latency and overhead after `warmup` steps; returns the overheads.
fn report(label: &str, steps: &StepLog, warmup: u64, peer: &PeerLog) -> Vec<Duration> {
    let (mut latency, mut overhead, mut missing, mut held) =
        (Vec::new(), Vec::new(), 0usize, 0usize);
    let timed = &steps.0[(warmup as usize).min(steps.0.len())..];
    for r in timed {
        if r.held {
            held += 1;
            continue;
        }
        match (peer.arrivals.get(&r.stamp_ns), r.image_at, r.inference) {
            (Some(&got), Some(image_at), Some(inference)) => {
                latency.push(got.saturating_duration_since(image_at));
                overhead.push(got.saturating_duration_since(r.started).saturating_sub(inference));
            }
            _ => missing += 1,
        }
    }
    show(&format!("{label}image arrival → command at the peer"), &latency);
    show(
        &format!("{label}reaction: frame publish → first command from it"),
        &reactions(timed, peer),
    );
    if let (Some(a), Some(b)) = (timed.first(), timed.last()) {
        println!(
            "{label}rate held: {:.2} Hz",
            (timed.len() - 1) as f64 / (b.started - a.started).as_secs_f64().max(1e-9)
        );
    }
    show(&format!("{label}loop overhead (step + DDS, encoder excluded)"), &overhead);
    println!("{label}held steps: {held}; commands the peer never saw: {missing}");
    overhead
}

/// Another command's hooks, with the control thread's time in them measured per step.
struct Timed<H> {
    inner: H,
    spent: Vec<Duration>,
}

impl<
        A: mcr::control::Actor,
        L: mcr::control::runtime::Link,
        H: mcr::control::runtime::Hooks<A, L>,
    > mcr::control::runtime::Hooks<A, L> for Timed<H>
{
    type Error = H::Error;

    fn before_step(
        &mut self,
        now: std::time::Instant,
        actor: &mut A,
        link: &mut L,
    ) -> Result<mcr::control::runtime::Directive, H::Error> {
        let t = std::time::Instant::now();
        let d = self.inner.before_step(now, actor, link);
        self.spent.push(t.elapsed());
        d
    }

    fn after_step(&mut self, tick: &mcr::control::runtime::Tick<'_>) -> Result<(), H::Error> {
        let t = std::time::Instant::now();
        let r = self.inner.after_step(tick);
        if let Some(last) = self.spent.last_mut() {
            *last += t.elapsed();
        }
        r
    }
}

pub fn sim(args: &BenchSimArgs) -> anyhow::Result<()> {
    use mcr::config::{read_toml, CameraCalibration, Home};
    use mcr::sim::{Cell, TaskKind};
    let camera: CameraCalibration = read_toml(&args.camera)?;
    let home: Home = read_toml(&args.home)?;
    let period = 0.1;
    let periods = (args.seconds / period).round().max(1.0) as usize;
    let mut cell = Cell::new(TaskKind::Lift, &camera, &home)?;
    println!("mcr bench sim: lift scene, {} simulated s per figure", args.seconds);

    let t = std::time::Instant::now();
    for _ in 0..periods {
        cell.step(&mcr::spaces::Action::hold(0.0), period);
    }
    let physics_steps = periods as f64 * (period / cell.timestep()).round();
    println!(
        "physics: {:.0} steps/s ({:.1}x real time, {} µs per 2 ms step, IK included)",
        physics_steps / t.elapsed().as_secs_f64(),
        args.seconds / t.elapsed().as_secs_f64(),
        (t.elapsed().as_secs_f64() / physics_steps * 1e6).round()
    );

    for (w, h) in [(224u32, 224u32), (camera.width, camera.height)] {
        let scale = f64::from(h) / f64::from(camera.height);
        let cam = CameraCalibration {
            width: w,
            height: h,
            fx: camera.fx * scale,
            fy: camera.fy * scale,
            cx: f64::from(w) / 2.0,
            cy: f64::from(h) / 2.0,
            ..camera.clone()
        };
        let mut c = Cell::new(TaskKind::Lift, &cam, &home)?;
        c.render()?;
        let n = 60;
        let t = std::time::Instant::now();
        for _ in 0..n {
            c.render()?;
        }
        println!("render {w}x{h}: {:.1} fps", f64::from(n) / t.elapsed().as_secs_f64());
    }

    for kind in TaskKind::ALL {
        let mut cell = Cell::new(kind, &camera, &home)?;
        cell.reset(mcr::sim::Start::seed(0));
        let t = std::time::Instant::now();
        for _ in 0..periods {
            for _ in 0..3 {
                cell.render()?;
            }
            let a = cell.expert_action(period);
            cell.step(&a, period);
        }
        println!("closed loop, {kind:<9} (10 Hz control, 30 Hz 640x480 camera, expert): {:.2}x real time", args.seconds / t.elapsed().as_secs_f64());
    }
    Ok(())
}

pub fn train(args: &BenchTrainArgs) -> anyhow::Result<()> {
    policy::set_threads(args.threads);
    let encoder = Encoder::generated(args.backbone, 0, Compute::cpu());
    let frame = test_frame();
    let mut pre = encoder.preprocessor();
    let batch = 16;
    let encode = |pre: &mut mcr::policy::Preprocessor, n: usize| -> anyhow::Result<()> {
        let mut pixels = Vec::new();
        for _ in 0..n {
            pixels.extend(pre.run(&frame)?);
        }
        let _ = encoder.encode_pixels(&pixels)?.to_device(tch::Device::Cpu);
        Ok(())
    };
    encode(&mut pre, batch)?;
    let t = std::time::Instant::now();
    let mut done = 0;
    while done < args.frames {
        let n = batch.min(args.frames - done);
        encode(&mut pre, n)?;
        done += n;
    }
    let fps = args.frames as f64 / t.elapsed().as_secs_f64();
    let steps_per_s =
        mcr::train::time_training_steps(args.backbone.feature_dim(), args.batch, args.steps)?;
    println!("mcr bench train: {}, {} threads, CPU", args.backbone, args.threads);
    println!(
        "feature caching: {fps:.1} frames/s (640x480 → {}², batch {batch}, {} frames)",
        pre.side(),
        args.frames
    );
    println!(
        "head training: {steps_per_s:.1} steps/s (Adam, batch {}, {} steps)",
        args.batch, args.steps
    );
    if let Some(path) = &args.json {
        let v = serde_json::json!({"backbone": args.backbone.to_string(), "threads": args.threads, "frames_per_s": fps, "steps_per_s": steps_per_s, "batch": args.batch});
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

pub fn record(args: &BenchRecordArgs) -> anyhow::Result<()> {
    use mcr::msg;
    use mcr::record::{EpisodeMeta, ImageFormat, Operator, RecordOptions, Recorder, Sample};
    let dir = args.dir.clone().unwrap_or_else(std::env::temp_dir);
    let frame = test_frame();
    let names: Vec<String> = mcr::spaces::JOINT_NAMES
        .iter()
        .map(|s| s.to_string())
        .chain(["robotiq_85_left_knuckle_joint".to_owned()])
        .collect();
    println!("mcr bench record: {} s of 640x480 rgb8 at 30 Hz + joint states at 500 Hz, fed in real time", args.seconds);
    for format in [ImageFormat::Raw, ImageFormat::Jpeg { quality: 90 }] {
        let path = dir.join(format!("mcr-bench-record-{}.mcap", std::process::id()));
        let meta = EpisodeMeta {
            task: "bench".into(),
            operator: Operator::Keyboard,
            success: None,
            seed: None,
            start_spread: 1.0,
            control_rate_hz: 10.0,
            image_topic: "/camera/camera/color/image_raw".into(),
            camera_info_topic: "/camera/camera/color/camera_info".into(),
            joints_topic: "/joint_states".into(),
            gripper_joint: "robotiq_85_left_knuckle_joint".into(),
            gripper_closed_rad: 0.7929,
            mcr_version: env!("CARGO_PKG_VERSION").into(),
            calibration_sha256: String::new(),
            started_unix_ns: mcr::wire::wall_ns(),
            final_object_position_m: None,
            recording_errors: Vec::new(),
        };
        let recorder = Recorder::start(
            &path,
            &meta,
            RecordOptions { image_format: format, ..RecordOptions::default() },
        )?;
        let start = std::time::Instant::now();
        let mut joint_ticks = 0u64;
        let mut frames = 0u64;
        while start.elapsed().as_secs_f64() < args.seconds {
            let t = start.elapsed().as_secs_f64();
            let now = mcr::wire::wall_ns();
            let header = msg::Header { stamp: msg::Time::from_nanos(now), frame_id: String::new() };
            while (joint_ticks as f64) / 500.0 <= t {
                let q = joint_ticks as f64 * 1e-4;
                recorder.record(
                    now,
                    Sample::Joints(msg::JointState {
                        header: header.clone(),
                        name: names.clone(),
                        position: vec![q; 7],
                        velocity: vec![0.0; 7],
                        effort: vec![],
                    }),
                );
                joint_ticks += 1;
            }
            while (frames as f64) / 30.0 <= t {
                let image = msg::Image {
                    header: header.clone(),
                    height: 480,
                    width: 640,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 1920,
                    data: frame.data.clone(),
                };
                recorder.record(now, Sample::Image(image));
                frames += 1;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let wall = start.elapsed();
        let summary = recorder.finish(&meta)?;
        let _ = std::fs::remove_file(&path);
        let name = match format {
            ImageFormat::Raw => "raw",
            ImageFormat::Jpeg { .. } => "jpeg q90",
        };
        println!(
            "{name:<9} {frames} frames, {joint_ticks} joint states: recorder thread {:.1} % of one core, {} dropped, {:.1} MB per minute",
            summary.busy.as_secs_f64() / wall.as_secs_f64() * 100.0,
            summary.dropped,
            summary.bytes as f64 / 1e6 / (wall.as_secs_f64() / 60.0)
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct LerobotBench {
    dataset: String,
    version: String,
    episodes: usize,
    camera: String,
    open_ms: f64,
    whole_episode_frames: usize,
    whole_episode_frames_per_s: f64,
    samples: usize,
    sample_ms: f64,
    sample_frames_per_s: f64,
}

/// `mcr bench lerobot`.
pub fn lerobot(args: &BenchLerobotArgs) -> anyhow::Result<()> {
    use mcr::lerobot::Dataset;
    use mcr::pretrain::sampler;
    use std::time::Instant;
    let started = Instant::now();
    let ds = Dataset::open(&args.data)?;
    let open_ms = started.elapsed().as_secs_f64() * 1e3;
    let camera = match &args.camera {
        Some(c) => c.clone(),
        None => ds
            .features()
            .iter()
            .find(|(_, f)| f.is_camera())
            .map(|(k, _)| k.clone())
            .context("the dataset has no camera feature")?,
    };
    let whole = args.episodes.min(ds.episodes().len());
    let started = Instant::now();
    let mut frames = 0;
    for p in 0..whole {
        let rows = ds.rows(p, &[])?;
        let all: Vec<usize> = (0..ds.episodes()[p].length).collect();
        frames += ds.frames(p, &camera, &rows, &all)?.len();
    }
    let whole_s = started.elapsed().as_secs_f64();
    let mut rng = mcr::rng::Rng::new(0);
    let started = Instant::now();
    let usable: Vec<usize> = (0..ds.episodes().len())
        .filter(|&p| ds.episodes()[p].length >= sampler::MIN_EPISODE_STEPS)
        .collect();
    anyhow::ensure!(!usable.is_empty(), "no episode of 5 frames or more");
    for _ in 0..args.samples {
        let p = usable[rng.below(0, usable.len())];
        let picks = sampler::draw_frames(ds.episodes()[p].length, &mut rng);
        let rows = ds.rows(p, &[])?;
        ds.frames(p, &camera, &rows, &picks)?;
    }
    let sample_s = started.elapsed().as_secs_f64();
    let bench = LerobotBench {
        dataset: args.data.display().to_string(),
        version: ds.version().to_owned(),
        episodes: ds.episodes().len(),
        camera,
        open_ms,
        whole_episode_frames: frames,
        whole_episode_frames_per_s: frames as f64 / whole_s.max(1e-9),
        samples: args.samples,
        sample_ms: sample_s * 1e3 / args.samples.max(1) as f64,
        sample_frames_per_s: (args.samples * sampler::FRAMES) as f64 / sample_s.max(1e-9),
    };
    println!(
        "{} ({} episodes, {}): opened in {:.1} ms; {} whole-episode frames of {} at {:.0} frames/s; {} pre-training samples at {:.1} ms each ({:.0} frames/s)",
        bench.dataset,
        bench.episodes,
        bench.version,
        bench.open_ms,
        bench.whole_episode_frames,
        bench.camera,
        bench.whole_episode_frames_per_s,
        bench.samples,
        bench.sample_ms,
        bench.sample_frames_per_s
    );
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&bench)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
