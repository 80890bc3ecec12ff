//! The command line: parse, set up logging, dispatch to a command's `run`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::commands;

#[derive(Debug, Parser)]
#[command(
    name = "gatelight",
    version,
    about = "Onboard gate perception for autonomous drone racing under changing light",
    long_about = "gatelight detects drone-racing gates in pencil-filtered fisheye frames with \
PencilNet and keeps learning as the light changes (DER++ and the other methods of \
\"Continual Learning for Robust Gate Detection under Dynamic Lighting in Autonomous Drone \
Racing\").\n\nLogs go to stderr; set RUST_LOG (e.g. RUST_LOG=debug) for more."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The onboard stack under its supervisor (camera, pencil, infer, pose, mapper, and a
    /// learner if the pipeline names one), then a table per stage and the map against
    /// the truth; or, with --scenario, a scenario such as lights-down.
    ///
    /// Under systemd (Type=notify) it reports READY=1 once every stage is ready and pets
    /// the watchdog (WatchdogSec); deploy/jetson/gatelight.service, docs/DEPLOY.md.
    Run(commands::run::RunArgs),
    /// The stack with the learner on a looped recording for a long time (an hour by
    /// default), each process's resident memory, open descriptors and threads and the
    /// domain's shared-memory files sampled every second; fails if any of them grew
    /// after the warm-up. Writes OUT/resources.csv, resources.png and soak.json. Example:
    ///   gatelight soak --duration 1h --out soak-2026-12-22
    #[command(verbatim_doc_comment)]
    Soak(commands::soak::SoakArgs),
    /// Render a synthetic dataset: one recorded sequence per light level.
    Synth(commands::synth::SynthArgs),
    /// (Re)write a recording's labels.jsonl from its poses and gates.
    Label(commands::label::LabelArgs),
    /// Validate a recording or dataset: every file, line and frame.
    Check(commands::check::CheckArgs),
    /// Train PencilNet offline on recorded sequences.
    Train(commands::train::TrainArgs),
    /// The paper's metrics (E_c, E_d, E_theta, AP) of weights on recorded sequences.
    Eval(commands::eval::EvalArgs),
    /// The stack's perception chain (pencil, PencilNet, back-projection, gate map) on one
    /// recording, in process and frame by frame, and the map against its gates.
    Map(commands::map::MapArgs),
    /// The paper's continual-learning study: Offline, Naive, PredKD, FeatKD, ER, DER and
    /// DER++ over Bright-to-Dark and Dark-to-Bright, with its tables and plots.
    ///
    /// Without a subcommand it runs every (order, method, seed) of the profile that is
    /// not finished in the study folder, then writes the report. A stopped study goes on
    /// where it stood: each unfinished run from the task after its last finished one.
    /// Examples:
    ///   gatelight experiment --profile lite --out studies/lite
    ///   gatelight experiment --profile ci --out /tmp/ci --methods naive,derpp --orders b2d
    ///   gatelight experiment run --profile paper --out studies/paper --order d2b --method derpp --seed 3
    ///   gatelight experiment report studies/lite
    #[command(verbatim_doc_comment)]
    Experiment(commands::experiment::ExperimentArgs),
    /// Pencil-filter image files (PNG or JPEG).
    Filter(commands::filter::FilterArgs),
    /// Run the pencil filter and the detector on pictures, folders of them or recordings:
    /// each frame drawn with its detections beside its pencil image (and the truth, on a
    /// recording with labels), and a line (or `--json`, an object) per frame. Examples:
    ///   gatelight detect photos/ --out seen/
    ///   gatelight detect recordings/hall-1 --out seen/ --json > detections.jsonl
    #[command(verbatim_doc_comment)]
    Detect(commands::detect::DetectArgs),
    /// Import data from other layouts.
    #[command(subcommand)]
    Import(ImportCommand),
    /// Show or convert a camera calibration (gatelight TOML, Kalibr camchain, OpenCV K/D).
    Calib(commands::calib::CalibArgs),
    /// A live view of a running stack: per stage fps, latency, drops, restarts, model.
    Monitor(commands::monitor::MonitorArgs),
    /// Weights for a running stack (the weights service).
    #[command(subcommand)]
    Weights(commands::weights::WeightsCommand),
    /// One stage of the onboard stack (the supervisor starts them; by hand for
    /// debugging).
    #[command(subcommand)]
    Stage(crate::stages::StageCommand),
    /// Record a running stack's frames, with the drone pose at each frame's capture, as
    /// a recorded sequence that check, label, train, eval and run --recording take.
    ///
    /// Runs until SIGINT or SIGTERM (or the bound of --max-mb); the same as a `record`
    /// stage in the pipeline. Example:
    ///   gatelight record --domain gatelight --out flights/2026-12-18a --size 320x240 \
    ///       --calibration config/cameras/lab-1440x1080.toml --gates hall-gates.csv
    #[command(verbatim_doc_comment)]
    Record(crate::stages::record::RecordArgs),
    /// Benchmarks against their peers.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
pub enum ImportCommand {
    /// The PencilNet dataset layout: images/ and annotations.json.
    Pencilnet(commands::import::PencilnetArgs),
    /// A rosbag2 flight (MCAP): a camera topic and a pose topic become a recorded
    /// sequence that check, label, train, eval, map and run --recording take; `--list`
    /// shows the bag's topics (docs/ROS2.md). Examples:
    ///   gatelight import mcap flight.mcap --list
    ///   gatelight import mcap flight.mcap --image-topic /camera/image_raw \
    ///       --pose-topic /vicon/drone/drone --out flights/a --camera lab.toml --gates hall.csv
    #[command(verbatim_doc_comment)]
    Mcap(commands::import::McapArgs),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Pencil filter frames per second, against OpenCV in the same run.
    Filter(commands::bench::FilterBenchArgs),
    /// PencilNet inference, training and DER++ steps, against Keras/TensorFlow and ONNX
    /// Runtime in the same run.
    Model(commands::bench_model::ModelBenchArgs),
    /// One measurement of `bench model`, in its own process.
    #[command(hide = true)]
    ModelPart(commands::bench_model::ModelPartArgs),
    /// One-way latency of a frame between two processes, iceoryx2 against a Unix
    /// socket in the same run.
    Ipc(commands::bench_ipc::IpcBenchArgs),
    /// The receiving side of `bench ipc`.
    #[command(hide = true)]
    IpcPart(commands::bench_ipc::IpcPartArgs),
    /// A live camera's hot path (appsink buffer to published frame) for a 1280x800 GRAY8
    /// and a 1440x1080 RGB frame, against one memcpy of the buffer in the same run
    /// (the `gstreamer` feature).
    Camera(commands::bench_camera::CameraBenchArgs),
    /// End to end (capture to map) on live sensors against the file camera in the same
    /// run: GStreamer frames at 60 Hz and the pose over MAVLink from a stand-in flight
    /// controller on UDP loopback (the `gstreamer` feature).
    Live(commands::bench_live::LiveBenchArgs),
    /// Each stage's latency in the stack (the default flight through the shipped pipeline
    /// at 30 Hz) against the same work done warm in one process, in the same run.
    Stack(commands::bench_stack::StackBenchArgs),
    /// Set up the peers' Python venv ($GATELIGHT_PEERS_VENV or .venv-peers) and print
    /// its python.
    Peers(commands::bench::PeersArgs),
}

/// A `WxH` size such as `160x120`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Size {
    pub width: u32,
    pub height: u32,
}

impl std::str::FromStr for Size {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (w, h) = s
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("`{s}` is not WIDTHxHEIGHT, e.g. 160x120"))?;
        let parse = |v: &str| {
            v.trim()
                .parse::<u32>()
                .ok()
                .filter(|&n| n > 0)
                .ok_or_else(|| format!("`{v}` in `{s}` is not a positive integer"))
        };
        Ok(Size {
            width: parse(w)?,
            height: parse(h)?,
        })
    }
}

/// A duration in seconds (`90`, `2.5`) or with a unit (`90s`, `10m`, `1h`).
pub fn parse_duration(s: &str) -> Result<std::time::Duration, String> {
    let t = s.trim();
    let (number, unit_s) = match t.char_indices().last() {
        Some((i, 's')) => (&t[..i], 1.0),
        Some((i, 'm')) => (&t[..i], 60.0),
        Some((i, 'h')) => (&t[..i], 3600.0),
        _ => (t, 1.0),
    };
    let v: f64 = number
        .parse()
        .map_err(|_| format!("`{s}` is not a duration: seconds, or a number with s, m or h"))?;
    let secs = v * unit_s;
    if !(secs.is_finite() && secs > 0.0 && secs < 1e9) {
        return Err(format!("`{s}`: the duration must be above 0 s"));
    }
    Ok(std::time::Duration::from_secs_f64(secs))
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    if prints_a_report(&cli.command) {
        // Rust ignores SIGPIPE, so a report piped into `head` would end in a panic
        // ("failed printing to stdout"); a command-line tool ends quietly instead. Not
        // for the stack's commands: a closed pipe must never stop a supervisor before it
        // has cleaned up.
        // SAFETY: setting a signal's disposition to its default, before any thread.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let result = match cli.command {
        Command::Run(a) => commands::run::run(&a),
        Command::Soak(a) => commands::soak::run(&a),
        Command::Synth(a) => commands::synth::run(&a),
        Command::Label(a) => commands::label::run(&a),
        Command::Check(a) => commands::check::run(&a),
        Command::Filter(a) => commands::filter::run(&a),
        Command::Detect(a) => commands::detect::run(&a),
        Command::Train(a) => commands::train::run(&a),
        Command::Eval(a) => commands::eval::run(&a),
        Command::Map(a) => commands::map::run(&a),
        Command::Experiment(a) => commands::experiment::run(&a),
        Command::Stage(s) => crate::stages::run(&s),
        Command::Record(a) => crate::stages::run(&crate::stages::StageCommand::Record(a)),
        Command::Weights(w) => commands::weights::run(&w),
        Command::Monitor(a) => commands::monitor::run(&a),
        Command::Import(ImportCommand::Pencilnet(a)) => commands::import::run(&a),
        Command::Import(ImportCommand::Mcap(a)) => commands::import::run_mcap(&a),
        Command::Calib(a) => commands::calib::run(&a),
        Command::Bench(BenchCommand::Filter(a)) => commands::bench::run_filter(&a),
        Command::Bench(BenchCommand::Peers(a)) => commands::bench::run_setup(&a),
        Command::Bench(BenchCommand::Ipc(a)) => commands::bench_ipc::run(&a),
        Command::Bench(BenchCommand::Camera(a)) => commands::bench_camera::run(&a),
        Command::Bench(BenchCommand::Live(a)) => commands::bench_live::run(&a),
        Command::Bench(BenchCommand::Stack(a)) => commands::bench_stack::run(&a),
        Command::Bench(BenchCommand::IpcPart(a)) => commands::bench_ipc::run_part(&a),
        Command::Bench(BenchCommand::Model(a)) => commands::bench_model::run(&a),
        Command::Bench(BenchCommand::ModelPart(a)) => commands::bench_model::run_part(&a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

fn prints_a_report(command: &Command) -> bool {
    matches!(
        command,
        Command::Eval(_)
            | Command::Detect(_)
            | Command::Map(_)
            | Command::Check(_)
            | Command::Calib(_)
            | Command::Bench(
                BenchCommand::Filter(_) | BenchCommand::Model(_) | BenchCommand::Stack(_)
            )
    )
}

/// The error and its causes, leaving out a cause whose text its parent already shows
/// (library errors name their source in their own message).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out
}

fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_take_seconds_or_a_unit() {
        let secs = |s| parse_duration(s).map(|d| d.as_secs_f64());
        assert_eq!(secs("90"), Ok(90.0));
        assert_eq!(secs("2.5"), Ok(2.5));
        assert_eq!(secs("90s"), Ok(90.0));
        assert_eq!(secs("10m"), Ok(600.0));
        assert_eq!(secs("1.5h"), Ok(5400.0));
        for bad in ["", "0", "-3", "h", "1d", "nan", "inf", "1e30h"] {
            assert!(parse_duration(bad).is_err(), "{bad}");
        }
    }
}
