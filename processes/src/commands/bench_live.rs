//! `gatelight bench live` (the `gstreamer` feature): the end-to-end latency (capture to
//! map) of the live pipeline against the file camera's, in the same run. One synthetic
//! flight, rendered once at `--rate-hz`, is run through the shipped pipeline twice over:
//! by the file camera with the recording's poses, as `gatelight run` does; and as the
//! stack flies, less its sensors: the frames through GStreamer (the `files` preset,
//! GRAY8, paced at the flight's rate) and the drone's pose from a stand-in flight
//! controller streaming ODOMETRY at 100 Hz on its own clock over UDP loopback to the
//! odometry stage. The two alternate, `--runs` times each, so that both see the machine
//! in the same state.

use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct LiveBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Frames of the flight.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(30..=100_000))]
    pub frames: u64,
    /// The camera's rate, frames a second.
    #[arg(long, default_value_t = 60)]
    pub rate_hz: u32,
    /// Runs of each pipeline, alternating.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=100))]
    pub runs: u64,
    /// Where the flight is rendered once [default: $XDG_CACHE_HOME/gatelight].
    #[arg(long)]
    pub cache: Option<PathBuf>,
}

#[cfg(not(feature = "gstreamer"))]
pub fn run(_args: &LiveBenchArgs) -> anyhow::Result<std::process::ExitCode> {
    anyhow::bail!(
        "bench live needs a gatelight built with the `gstreamer` feature \
         (cargo build --release --features gstreamer; docs/SENSORS.md)"
    )
}

#[cfg(feature = "gstreamer")]
pub use live::run;

#[cfg(feature = "gstreamer")]
mod live {
    use std::path::Path;
    use std::process::ExitCode;

    use anyhow::Context;
    use gatelight_dataset::sequence::Sequence;
    use gatelight_dataset::synth::SynthConfig;
    use gatelight_ipc::messages::now_ns;
    use gatelight_sensors::autopilot::{Autopilot, Flight};
    use gatelight_vision::map::map_error;
    use nalgebra::{Isometry3, Translation3, Vector3};
    use serde::Serialize;

    use super::LiveBenchArgs;
    use crate::common::render_cache::{cache_dir_or, cached_render, shipped_weights_in};
    use crate::supervisor::{self, Percentiles, Pipeline, RunSpec, RunSummary};

    const SHIPPED: &str = include_str!("../../../config/pipeline.toml");
    const FILE_CAMERA: &str = r#"args = ["--recording", "{recording}", "--rate", "realtime"]"#;
    /// Time for every stage to come up before the live flight's first frame.
    const LEAD_NS: u64 = 6_000_000_000;

    #[derive(Debug, Serialize)]
    struct Run {
        pipeline: &'static str,
        run: u64,
        frames_captured: u64,
        /// Frames the pose stage back-projected (the rest had no pose).
        frames_mapped: u64,
        no_pose: u64,
        end_to_end_us: Percentiles,
        gates: usize,
        map_error_mean_m: Option<f64>,
    }

    #[derive(Debug, Serialize)]
    struct Report {
        frames: u64,
        rate_hz: u32,
        runs: Vec<Run>,
        /// Median over the runs of each run's end-to-end p50 and p99, µs.
        file_p50_us: f64,
        live_p50_us: f64,
        file_p99_us: f64,
        live_p99_us: f64,
        /// live p50 over file p50 (medians over the runs).
        p50_ratio: f64,
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    pub fn run(args: &LiveBenchArgs) -> anyhow::Result<ExitCode> {
        let cache = cache_dir_or(args.cache.as_deref());
        let frames = args.frames as usize;
        let config = SynthConfig {
            samples: frames,
            levels: vec![100.0],
            seed: 7,
            frame_rate_hz: f64::from(args.rate_hz),
            clip_frames: frames,
            ..SynthConfig::default()
        };
        let recording = cached_render(&cache, "recording", &config)?;
        let seq = Sequence::open(&recording)
            .with_context(|| format!("opening the recording {}", recording.display()))?;
        let poses: Vec<(u64, Isometry3<f64>)> = seq
            .poses
            .as_deref()
            .context("the rendered flight has no poses")?
            .iter()
            .map(|p| {
                (
                    p.t_ns,
                    Isometry3::from_parts(Translation3::from(p.pose.position), p.pose.orientation),
                )
            })
            .collect();
        let truth: Vec<Vector3<f64>> = seq.gates.at(0).iter().map(|g| g.position).collect();
        let weights = shipped_weights_in(&cache)?;
        let state = tempfile::tempdir().context("creating a state folder")?;

        let mut runs = Vec::new();
        for run in 0..args.runs {
            for live in [false, true] {
                let domain = format!("bench-live-{}-{run}-{live}", std::process::id());
                let spec = RunSpec {
                    domain,
                    recording: recording.clone(),
                    weights: weights.clone(),
                    state: state.path().to_path_buf(),
                    duration: None,
                    resources: None,
                };
                let summary = if live {
                    fly_live(&spec, &recording, &poses, args.rate_hz)?
                } else {
                    let pipeline = Pipeline::parse(SHIPPED, Path::new("config/pipeline.toml"))?;
                    supervisor::run(&pipeline, &spec)?
                };
                runs.push(result(&summary, live, run, &truth));
            }
        }
        let of = |live: bool, f: fn(&Run) -> f64| {
            median(
                runs.iter()
                    .filter(|r| (r.pipeline == "live") == live)
                    .map(f)
                    .collect(),
            )
        };
        let (file_p50, live_p50) = (
            of(false, |r| r.end_to_end_us.p50),
            of(true, |r| r.end_to_end_us.p50),
        );
        let report = Report {
            frames: args.frames,
            rate_hz: args.rate_hz,
            file_p50_us: file_p50,
            live_p50_us: live_p50,
            file_p99_us: of(false, |r| r.end_to_end_us.p99),
            live_p99_us: of(true, |r| r.end_to_end_us.p99),
            p50_ratio: live_p50 / file_p50.max(1e-3),
            runs,
        };
        if args.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            print_report(&report);
        }
        Ok(ExitCode::SUCCESS)
    }

    /// The shipped pipeline with the GStreamer camera and the odometry stage, the
    /// stand-in autopilot flying the recording's poses in step with its frames.
    fn fly_live(
        spec: &RunSpec,
        recording: &Path,
        poses: &[(u64, Isometry3<f64>)],
        rate_hz: u32,
    ) -> anyhow::Result<RunSummary> {
        let autopilot = Autopilot::bind(now_ns().saturating_sub(2_000_000_000))
            .context("binding a UDP port")?;
        let port = autopilot.port()?;
        let start_ns = now_ns() + LEAD_NS;
        let location = recording.join("frames/%06d.png");
        let camera = format!(
            r#"args = ["--source", "files", "--location", "{}", "--width", "{w}", "--height", "{h}", "--fps", "{rate_hz}", "--format", "gray8", "--start-at-ns", "{start_ns}"]"#,
            location.display(),
            w = 320,
            h = 240,
        );
        anyhow::ensure!(
            SHIPPED.contains(FILE_CAMERA),
            "the shipped pipeline's camera stage is not the file camera"
        );
        let text = SHIPPED.replace(FILE_CAMERA, &camera).replace(
            "[[stage]]\nname = \"camera\"",
            &format!(
                "[[stage]]\nname = \"odometry\"\nargs = [\"--mavlink\", \"udpout:127.0.0.1:{port}\"]\nrestart = \"on-failure\"\n\n[[stage]]\nname = \"camera\""
            ),
        );
        let pipeline = Pipeline::parse(&text, Path::new("bench-live.toml"))?;
        let flight = autopilot.fly(Flight::px4(poses.to_vec(), start_ns), now_ns)?;
        let summary = supervisor::run(&pipeline, spec);
        autopilot.stop();
        if flight.join().is_err() {
            tracing::warn!("the stand-in autopilot's thread panicked");
        }
        summary
    }

    fn result(s: &RunSummary, live: bool, run: u64, truth: &[Vector3<f64>]) -> Run {
        let pose = s.stages.get("pose").cloned().unwrap_or_default();
        let mapped: Vec<Vector3<f64>> = s.map.iter().map(|g| Vector3::new(g.x, g.y, g.z)).collect();
        Run {
            pipeline: if live { "live" } else { "file camera" },
            run,
            frames_captured: s.stages.get("camera").map_or(0, |c| c.frames_out),
            frames_mapped: pose.frames_out,
            no_pose: pose.no_pose,
            end_to_end_us: s.end_to_end_us,
            gates: s.map.len(),
            map_error_mean_m: map_error(&mapped, truth).map(|(mean, _)| mean),
        }
    }

    fn print_report(r: &Report) {
        println!(
            "{} frames at {} Hz, capture to map; file camera: the recording's poses; live: \
             GStreamer files camera, MAVLink ODOMETRY 100 Hz over UDP",
            r.frames, r.rate_hz
        );
        println!(
            "{:<12} {:>4} {:>8} {:>7} {:>8} {:>9} {:>9} {:>9} {:>6} {:>8}",
            "pipeline",
            "run",
            "frames",
            "mapped",
            "no pose",
            "p50 µs",
            "p99 µs",
            "max µs",
            "gates",
            "error m"
        );
        for run in &r.runs {
            println!(
                "{:<12} {:>4} {:>8} {:>7} {:>8} {:>9.0} {:>9.0} {:>9.0} {:>6} {:>8}",
                run.pipeline,
                run.run,
                run.frames_captured,
                run.frames_mapped,
                run.no_pose,
                run.end_to_end_us.p50,
                run.end_to_end_us.p99,
                run.end_to_end_us.max,
                run.gates,
                run.map_error_mean_m
                    .map_or_else(|| "-".into(), |e| format!("{e:.3}")),
            );
        }
        println!(
            "median p50: live {:.0} µs, file camera {:.0} µs (live/file {:.2}x); median p99: live {:.0} µs, file camera {:.0} µs",
            r.live_p50_us, r.file_p50_us, r.p50_ratio, r.live_p99_us, r.file_p99_us
        );
    }
}
