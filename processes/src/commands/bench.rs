//! `gatelight bench filter`: the pencil filter on a 160x120 frame and resize + filter of a
//! 320x240 frame (the size the stack's synthetic recordings have) and of a full-size
//! 1440x1080 frame, against OpenCV doing the same work in the same run.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::synth::{self, SynthConfig};
use gatelight_vision::pencil::{FrameView, PencilPipeline, PixelFormat};
use serde::Serialize;

use crate::peers;

const BENCH_SCRIPT: &str = include_str!("../../../tools/peers/bench_filter.py");

#[derive(Debug, Args)]
pub struct FilterBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed iterations per case.
    #[arg(long, default_value_t = 3000)]
    pub iterations: usize,
    /// Skip the OpenCV peer.
    #[arg(long)]
    pub no_peer: bool,
}

#[derive(Debug, Args)]
pub struct PeersArgs {
    /// Also install what the test suite's cross-checks need (matplotlib's sample photos).
    #[arg(long)]
    pub crosscheck: bool,
}

#[derive(Debug, Serialize)]
struct Case {
    name: &'static str,
    input: String,
    gatelight_p50_us: f64,
    gatelight_fps: f64,
    opencv_1t_p50_us: Option<f64>,
    opencv_2t_p50_us: Option<f64>,
    /// OpenCV's best p50 divided by ours: above 1 means gatelight is faster.
    speedup_vs_opencv: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    cases: Vec<Case>,
    gatelight_threads: usize,
    opencv_version: Option<String>,
    peer_error: Option<String>,
}

fn p50_us(iterations: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..iterations.min(100) {
        f();
    }
    let mut t: Vec<f64> = (0..iterations)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// A rendered arena frame of the given size (realistic content, not noise).
fn render_frame(
    dir: &std::path::Path,
    width: u32,
    height: u32,
) -> anyhow::Result<(std::path::PathBuf, image::RgbImage)> {
    let config = SynthConfig {
        samples: 1,
        levels: vec![100.0],
        width,
        height,
        seed: 7,
        ..SynthConfig::default()
    };
    let out = dir.join(format!("{width}x{height}"));
    synth::render_dataset(&config, &out, &|| {})?;
    let path = gatelight_dataset::sequence::frame_path(&out.join(synth::sequence_name(100.0)), 0);
    let img = image::open(&path)
        .with_context(|| format!("reading {}", path.display()))?
        .into_rgb8();
    Ok((path, img))
}

pub fn run_filter(args: &FilterBenchArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(args.iterations > 0, "--iterations must be positive");
    let tmp = tempfile::tempdir().context("creating a temporary folder")?;
    let (small_path, small) = render_frame(tmp.path(), 160, 120)?;
    let (medium_path, medium) = render_frame(tmp.path(), 320, 240)?;
    let (large_path, large) = render_frame(tmp.path(), 1440, 1080)?;

    let mut pipeline = PencilPipeline::new(160, 120);
    let mut out = vec![0u8; pipeline.output_len()];
    let small_view = FrameView::new(small.as_raw(), 160, 120, PixelFormat::Rgb8)?;
    let medium_view = FrameView::new(medium.as_raw(), 320, 240, PixelFormat::Rgb8)?;
    let large_view = FrameView::new(large.as_raw(), 1440, 1080, PixelFormat::Rgb8)?;
    let ours_small = p50_us(args.iterations, || {
        let _ = pipeline.process(&small_view, &mut out);
    });
    let ours_medium = p50_us(args.iterations, || {
        let _ = pipeline.process(&medium_view, &mut out);
    });
    let ours_large = p50_us(args.iterations, || {
        let _ = pipeline.process(&large_view, &mut out);
    });

    let mut peer_error = None;
    let mut version = None;
    let mut opencv = [[None; 2]; 3];
    if args.no_peer {
        peer_error = Some("skipped (--no-peer)".to_string());
    } else {
        match peers::opencv_python() {
            Err(e) => peer_error = Some(format!("OpenCV peer could not be set up: {e}")),
            Ok(python) => {
                for (ti, threads) in [1, 2].into_iter().enumerate() {
                    let argv = vec![
                        small_path.display().to_string(),
                        medium_path.display().to_string(),
                        large_path.display().to_string(),
                        args.iterations.to_string(),
                        threads.to_string(),
                    ];
                    match peers::run_script(&python, BENCH_SCRIPT, &argv)
                        .map_err(|e| e.to_string())
                        .and_then(|s| {
                            serde_json::from_str::<serde_json::Value>(&s).map_err(|e| e.to_string())
                        }) {
                        Ok(v) => {
                            version = v["opencv_version"].as_str().map(String::from);
                            opencv[0][ti] = v["small_p50_us"].as_f64();
                            opencv[1][ti] = v["medium_p50_us"].as_f64();
                            opencv[2][ti] = v["large_p50_us"].as_f64();
                        }
                        Err(e) => peer_error = Some(format!("OpenCV peer failed: {e}")),
                    }
                }
            }
        }
    }
    let case = |i: usize, name, input: &str, ours: f64| {
        let best = opencv[i]
            .iter()
            .flatten()
            .copied()
            .fold(f64::INFINITY, f64::min);
        Case {
            name,
            input: input.into(),
            gatelight_p50_us: ours,
            gatelight_fps: 1e6 / ours,
            opencv_1t_p50_us: opencv[i][0],
            opencv_2t_p50_us: opencv[i][1],
            speedup_vs_opencv: best.is_finite().then(|| best / ours),
        }
    };
    let report = Report {
        cases: vec![
            case(0, "filter 160x120", "RGB8 160x120", ours_small),
            case(
                1,
                "resize+filter 320x240",
                "RGB8 320x240 -> 160x120",
                ours_medium,
            ),
            case(
                2,
                "resize+filter 1440x1080",
                "RGB8 1440x1080 -> 160x120",
                ours_large,
            ),
        ],
        gatelight_threads: 1,
        opencv_version: version,
        peer_error,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let show = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
        println!(
            "{:<26} {:>14} {:>14} {:>16} {:>16} {:>10}",
            "case", "gatelight µs", "gatelight fps", "OpenCV 1t µs", "OpenCV 2t µs", "speedup"
        );
        for c in &report.cases {
            println!(
                "{:<26} {:>14.1} {:>14.0} {:>16} {:>16} {:>10}",
                c.name,
                c.gatelight_p50_us,
                c.gatelight_fps,
                show(c.opencv_1t_p50_us),
                show(c.opencv_2t_p50_us),
                c.speedup_vs_opencv
                    .map_or("-".into(), |s| format!("{s:.2}x")),
            );
        }
        println!(
            "p50 over {} iterations; gatelight on 1 thread; OpenCV {} through Python",
            args.iterations,
            report.opencv_version.as_deref().unwrap_or("-")
        );
        if let Some(e) = &report.peer_error {
            println!("peer: {e}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `gatelight bench peers`: set up the peers' venv and print its python.
pub fn run_setup(args: &PeersArgs) -> anyhow::Result<ExitCode> {
    let python = if args.crosscheck {
        peers::crosscheck_python()?
    } else {
        peers::opencv_python()?
    };
    println!("{}", python.display());
    Ok(ExitCode::SUCCESS)
}
