//! `gatelight run`. Until the multi-process stack lands, this runs its perception path in
//! one process, stage after stage, on a freshly rendered recording: camera (replay the
//! frames), pencil (resize + filter to the model input), labels (truth from the poses),
//! and the grid codec the detector's output goes through.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::collection::Dataset;
use gatelight_dataset::sequence::load_frame;
use gatelight_dataset::synth::{self, SynthConfig};
use gatelight_perception::grid::GridSpec;
use gatelight_perception::pencil::{FrameView, PencilPipeline, PixelFormat};

use crate::progress;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// Where the recording and the pencil frames go.
    #[arg(long, default_value = "out/run")]
    pub out: PathBuf,
    /// Frames to render, split over the levels.
    #[arg(long, default_value_t = 50)]
    pub frames: usize,
    #[arg(long, value_delimiter = ',', default_values_t = synth::PAPER_LEVELS)]
    pub levels: Vec<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Default)]
struct LevelStats {
    frames: usize,
    gates: usize,
    decoded: usize,
    mean_gray: f64,
    mean_pencil: f64,
    filter_us: Vec<f64>,
    worst_codec_px: f64,
}

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = SynthConfig {
        samples: args.frames,
        levels: args.levels.clone(),
        seed: args.seed,
        ..SynthConfig::default()
    };
    config.validate()?;
    let recording = args.out.join("recording");
    let bar = progress::bar(config.samples as u64, "camera");
    synth::render_dataset(&config, &recording, &|| bar.inc(1))
        .with_context(|| format!("rendering into {}", recording.display()))?;
    bar.finish_and_clear();

    let dataset = Dataset::open(&recording)?;
    let spec = GridSpec::default();
    let mut pipeline = PencilPipeline::new(spec.width, spec.height);
    let mut pencil = vec![0u8; pipeline.output_len()];
    let mut grid = vec![0f32; spec.len()];
    let mut rows = Vec::new();
    let mut skipped = 0;
    for seq in &dataset.sequences {
        let pencil_dir = args.out.join("pencil").join(&seq.meta.name);
        std::fs::create_dir_all(&pencil_dir)
            .with_context(|| format!("creating {}", pencil_dir.display()))?;
        let truth = seq.derive_labels()?;
        let mut st = LevelStats::default();
        for (frame, truth) in truth.iter().enumerate() {
            let path = seq.frame_path(frame);
            let img = match load_frame(&path, &seq.meta.camera) {
                Ok(i) => i,
                Err(e) => {
                    tracing::warn!("{}: skipped: {e}", path.display());
                    skipped += 1;
                    continue;
                }
            };
            let view = FrameView::new(
                img.as_raw(),
                img.width() as usize,
                img.height() as usize,
                PixelFormat::Rgb8,
            )?;
            let t = Instant::now();
            pipeline.process(&view, &mut pencil)?;
            st.filter_us.push(t.elapsed().as_secs_f64() * 1e6);
            st.mean_gray +=
                pipeline.gray().iter().map(|&g| g as f64).sum::<f64>() / pencil.len() as f64;
            st.mean_pencil += pencil.iter().map(|&g| g as f64).sum::<f64>() / pencil.len() as f64;
            image::GrayImage::from_raw(spec.width as u32, spec.height as u32, pencil.clone())
                .context("pencil buffer")?
                .save(pencil_dir.join(format!("{frame:06}.png")))?;

            let labels = seq.frame_labels(frame).unwrap_or(&[]);
            let (w, h) = (
                seq.meta.camera.width as usize,
                seq.meta.camera.height as usize,
            );
            spec.encode(labels, w, h, &mut grid)?;
            let decoded = spec.decode(&grid, 0.7)?;
            for d in &decoded {
                // The nearest label in the decoded cell is the one the cell holds.
                let sx = spec.width as f64 / w as f64;
                let best = labels
                    .iter()
                    .map(|l| ((l.u * sx - d.u as f64).abs()).max((l.v * sx - d.v as f64).abs()))
                    .fold(f64::INFINITY, f64::min);
                st.worst_codec_px = st.worst_codec_px.max(best);
            }
            anyhow::ensure!(
                truth.gates == labels,
                "{}: frame {frame}: labels.jsonl differs from the labels derived from the poses",
                seq.dir.display()
            );
            st.frames += 1;
            st.gates += labels.len();
            st.decoded += decoded.len();
        }
        rows.push((seq.meta.name.clone(), seq.meta.light_percent, st));
    }

    println!(
        "{:<10} {:>6} {:>7} {:>6} {:>8} {:>9} {:>11} {:>12} {:>14}",
        "sequence",
        "light",
        "frames",
        "gates",
        "in grid",
        "mean gray",
        "mean pencil",
        "filter p50",
        "codec max err"
    );
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    for (name, light, st) in &mut rows {
        st.filter_us.sort_by(f64::total_cmp);
        let p50 = st
            .filter_us
            .get(st.filter_us.len() / 2)
            .copied()
            .unwrap_or(0.0);
        let n = st.frames.max(1) as f64;
        println!(
            "{:<10} {:>5}% {:>7} {:>6} {:>8} {:>9.1} {:>11.1} {:>9.1} µs {:>11.4} px",
            name,
            light,
            st.frames,
            st.gates,
            st.decoded,
            st.mean_gray / n,
            st.mean_pencil / n,
            p50,
            st.worst_codec_px
        );
    }
    println!(
        "recording: {}  pencil frames (160x120): {}  skipped frames: {skipped}",
        recording.display(),
        args.out.join("pencil").display()
    );
    Ok(ExitCode::SUCCESS)
}
