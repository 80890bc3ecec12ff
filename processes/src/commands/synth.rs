use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};
use gatelight_dataset::synth::exposure::{self, AutoExposure, Exposure, WhiteBalance};
use gatelight_dataset::synth::lighting::LightingMode;
use gatelight_dataset::synth::sensor::SensorModel;
use gatelight_dataset::synth::variety::Variety;
use gatelight_dataset::synth::{self, Look, SynthConfig};

use crate::progress;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LookArg {
    Night,
    Daylight,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Lighting {
    Night,
    Daylight,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExposureMode {
    Auto,
    Fixed,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WhiteBalanceMode {
    Auto,
    Fixed,
}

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
    /// The hall and camera as a whole: `night` (the lamps the only light, shadows and
    /// bloom, a camera with auto-exposure, auto white balance, motion blur, row noise and
    /// hot pixels) or `daylight` (renderer version 2's hall and camera, which the shipped
    /// weights were trained on). The flags below change one thing of the look.
    #[arg(long, value_enum, default_value_t = LookArg::Night)]
    pub look: LookArg,
    /// The light: `night` (the lamps only, as the paper's levels were made; a level dims
    /// the three lamp banks and, below 50 %, switches one off) or `daylight` (sky through
    /// skylights and windows too, renderer version 2's lamps; a level scales every source).
    #[arg(long, value_enum)]
    pub lighting: Option<Lighting>,
    /// Shadows of gates, poles and clutter from the two strongest lamps at each point.
    #[arg(long, value_name = "BOOL")]
    pub shadows: Option<bool>,
    /// Glow around over-exposed pixels (lamps in view).
    #[arg(long, value_name = "BOOL")]
    pub bloom: Option<bool>,
    /// `auto`: the camera meters each frame and sets exposure time, then gain, with a
    /// controller's lag; `fixed`: --exposure-time and --gain for every frame.
    #[arg(long, value_enum)]
    pub exposure: Option<ExposureMode>,
    /// Fixed exposure's time, seconds [default: 0.0025; the daylight look's 0.00233].
    #[arg(long)]
    pub exposure_time: Option<f64>,
    /// Fixed exposure's analogue gain.
    #[arg(long, default_value_t = 1.0)]
    pub gain: f32,
    /// Auto-exposure's longest exposure time, seconds (and never beyond the frame period).
    #[arg(long, default_value_t = AutoExposure::default().max_exposure_s)]
    pub max_exposure: f64,
    /// Auto-exposure's highest analogue gain.
    #[arg(long, default_value_t = AutoExposure::default().max_gain)]
    pub max_gain: f32,
    /// Auto-exposure's time constant, seconds (0: settles at once).
    #[arg(long, default_value_t = AutoExposure::default().time_constant_s)]
    pub exposure_lag: f64,
    /// `auto`: grey-world white balance with a lag; `fixed`: unit gains (the lamps'
    /// colour cast stays).
    #[arg(long, value_enum)]
    pub white_balance: Option<WhiteBalanceMode>,
    /// The camera moves during the exposure: longer exposures blur more.
    #[arg(long, value_name = "BOOL")]
    pub motion_blur: Option<bool>,
    /// Rays per pixel, each at its own instant of the exposure.
    #[arg(long, default_value_t = SynthConfig::default().blur_samples)]
    pub blur_samples: usize,
    /// Rolling shutter readout time, seconds (0: global shutter).
    #[arg(long, default_value_t = 0.0)]
    pub rolling_shutter: f64,
    /// JPEG-compress each frame at this quality (1-100) before storing it.
    #[arg(long)]
    pub jpeg_quality: Option<u8>,
    /// The sensor's sensitivity: electrons per second of exposure for a scene radiance of
    /// 1 (a white wall under the lamps at full light); with the exposure limits it sets
    /// how dark a level is for the camera.
    #[arg(long, default_value_t = SensorModel::default().electrons_per_unit_s)]
    pub sensitivity: f32,
    /// Row noise, electrons (standard deviation, one draw per row and frame) [default:
    /// 1.5 at night, 0 in the daylight look].
    #[arg(long)]
    pub row_noise: Option<f32>,
    /// Share of hot pixels (high dark current; visible at long exposure and high gain)
    /// [default: 0.0003 at night, 0 in the daylight look].
    #[arg(long)]
    pub hot_pixels: Option<f32>,
    /// Frames per second of the recordings.
    #[arg(long, default_value_t = SynthConfig::default().frame_rate_hz)]
    pub frame_rate: f64,
    /// Frames per continuous flight (clip); a recording for the stack is one long clip.
    #[arg(long, default_value_t = SynthConfig::default().clip_frames)]
    pub clip_frames: usize,
    /// Share of clips that race along the track (the rest drift and turn in place);
    /// 1 makes a recording one racing flight, as the scenarios fly.
    #[arg(long, default_value_t = SynthConfig::default().race_share)]
    pub race_share: f64,
    /// Fly the same layouts and poses at every level (paired comparisons, figures).
    #[arg(long)]
    pub same_flights: bool,
    /// What is drawn anew for each layout (domain randomisation; docs/DATA.md states
    /// the ranges): `all`, `none`, or a list of hall, lamps, distractors, gates, camera
    /// (each recording's calibration), sensor [default: all at night, none in the
    /// daylight look].
    #[arg(long, value_parser = Variety::parse, value_name = "PARTS")]
    pub variety: Option<Variety>,
    /// The fastest racing clip, m/s (from 1.2) [default: 5.5 at night, 4 in the
    /// daylight look].
    #[arg(long, value_name = "M_PER_S")]
    pub max_race_speed: Option<f64>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

impl SynthArgs {
    pub fn config(&self) -> SynthConfig {
        let mut c = SynthConfig {
            samples: self.samples,
            levels: self.levels.clone(),
            seed: self.seed,
            width: self.width,
            height: self.height,
            same_flights: self.same_flights,
            frame_rate_hz: self.frame_rate,
            clip_frames: self.clip_frames,
            race_share: self.race_share,
            blur_samples: self.blur_samples,
            rolling_shutter_s: self.rolling_shutter,
            jpeg_quality: self.jpeg_quality,
            ..SynthConfig::default()
        }
        .with_look(match self.look {
            LookArg::Night => Look::Night,
            LookArg::Daylight => Look::Daylight,
        });
        if let Some(l) = self.lighting {
            c.lighting.mode = match l {
                Lighting::Night => LightingMode::Night,
                Lighting::Daylight => LightingMode::Daylight,
            };
        }
        if let Some(v) = self.shadows {
            c.lighting.shadows = v;
        }
        if let Some(v) = self.bloom {
            c.lighting.bloom = v;
        }
        let fixed_time = match c.exposure {
            Exposure::Fixed { exposure_s, .. } => exposure_s,
            Exposure::Auto(_) => exposure::FIXED_EXPOSURE_S,
        };
        let auto = match self.exposure {
            Some(mode) => mode == ExposureMode::Auto,
            None => matches!(c.exposure, Exposure::Auto(_)),
        };
        c.exposure = if auto {
            Exposure::Auto(AutoExposure {
                max_exposure_s: self.max_exposure,
                max_gain: self.max_gain,
                time_constant_s: self.exposure_lag,
                ..AutoExposure::default()
            })
        } else {
            Exposure::Fixed {
                exposure_s: self.exposure_time.unwrap_or(fixed_time),
                gain: self.gain,
            }
        };
        if let Some(w) = self.white_balance {
            c.white_balance = match w {
                WhiteBalanceMode::Auto => WhiteBalance::default(),
                WhiteBalanceMode::Fixed => WhiteBalance::Fixed,
            };
        }
        if let Some(v) = self.motion_blur {
            c.motion_blur = v;
        }
        c.sensor.electrons_per_unit_s = self.sensitivity;
        if let Some(v) = self.row_noise {
            c.sensor.row_noise = v;
        }
        if let Some(v) = self.hot_pixels {
            c.sensor.hot_pixel_share = v;
        }
        if let Some(v) = self.variety {
            c.variety = v;
        }
        if let Some(v) = self.max_race_speed {
            c.max_race_speed_m_s = v;
        }
        c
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
            "{:<10} {:>6} {:>7} {:>8} {:>10} {:>8} {:>15} {:>11}",
            "sequence", "light", "frames", "layouts", "gates", "no-gate", "exposure ms", "gain"
        );
        for s in &summaries {
            println!(
                "{:<10} {:>5}% {:>7} {:>8} {:>10} {:>8} {:>15} {:>11}",
                s.name,
                s.light_percent,
                s.frames,
                s.layouts,
                s.labelled_gates,
                s.frames_without_gates,
                format!("{:.2} (<= {:.2})", s.exposure_ms[0], s.exposure_ms[1]),
                format!("{:.1} (<= {:.1})", s.gain[0], s.gain[1]),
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
