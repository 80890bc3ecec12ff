use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::synth::{self, SynthConfig};

use crate::progress;

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder; one sequence per level is written to OUT/light-NNN/.
    #[arg(long)]
    pub out: PathBuf,
    /// Total frames, split evenly over the levels (the paper's dataset: 6760).
    #[arg(long, default_value_t = synth::PAPER_SAMPLES)]
    pub samples: usize,
    /// Light levels in percent of full light.
    #[arg(long, value_delimiter = ',', default_values_t = synth::PAPER_LEVELS)]
    pub levels: Vec<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stored width; the default lab lens is scaled to it (1440 gives full size).
    #[arg(long, default_value_t = synth::DEFAULT_WIDTH)]
    pub width: u32,
    #[arg(long, default_value_t = synth::DEFAULT_HEIGHT)]
    pub height: u32,
    /// Motion blur: sub-frames averaged over the exposure (1 = off).
    #[arg(long, default_value_t = 1)]
    pub blur_samples: usize,
    /// Exposure time for motion blur, seconds.
    #[arg(long, default_value_t = 0.01)]
    pub exposure: f64,
    /// Frames per second of the recordings.
    #[arg(long, default_value_t = SynthConfig::default().frame_rate_hz)]
    pub frame_rate: f64,
    /// Frames per continuous flight (clip); a recording for the stack is one long clip.
    #[arg(long, default_value_t = SynthConfig::default().clip_frames)]
    pub clip_frames: usize,
    /// Fly the same layouts and poses at every level (paired comparisons, figures).
    #[arg(long)]
    pub same_flights: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

impl SynthArgs {
    pub fn config(&self) -> SynthConfig {
        SynthConfig {
            samples: self.samples,
            levels: self.levels.clone(),
            seed: self.seed,
            width: self.width,
            height: self.height,
            blur_samples: self.blur_samples,
            exposure_s: self.exposure,
            same_flights: self.same_flights,
            frame_rate_hz: self.frame_rate,
            clip_frames: self.clip_frames,
            ..SynthConfig::default()
        }
    }
}

pub fn run(args: &SynthArgs) -> anyhow::Result<ExitCode> {
    let config = args.config();
    config.validate()?;
    let started = std::time::Instant::now();
    let bar = progress::bar(config.samples as u64, "rendering");
    let summaries = synth::render_dataset(&config, &args.out, &|| bar.inc(1))
        .with_context(|| format!("rendering into {}", args.out.display()))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summaries)?);
    } else {
        println!(
            "{:<10} {:>6} {:>7} {:>8} {:>10} {:>12}",
            "sequence", "light", "frames", "layouts", "gates", "no-gate"
        );
        for s in &summaries {
            println!(
                "{:<10} {:>5}% {:>7} {:>8} {:>10} {:>12}",
                s.name,
                s.light_percent,
                s.frames,
                s.layouts,
                s.labelled_gates,
                s.frames_without_gates
            );
        }
        println!(
            "{} frames of {}x{} in {:.1} s ({:.1} frames/s) -> {}",
            config.samples,
            config.width,
            config.height,
            secs,
            config.samples as f64 / secs,
            args.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
