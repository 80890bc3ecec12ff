//! The synthetic renderer behind `gatelight synth`: one recorded sequence per light level,
//! in the same format as real recordings (frames, poses, gates, labels).
//!
//! Everything random is drawn from ChaCha8 streams derived from the seed, the light level
//! and the frame index, so the output is the same whatever the number of threads.

pub mod arena;
pub mod flight;
pub mod sensor;

use std::path::{Path, PathBuf};

use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use gatelight_vision::labels::{LabelConfig, Pose, camera_pose};
use nalgebra::{Point2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::sequence::{
    FORMAT, FRAMES_DIR, GateGeometry, GateTrack, LightStep, Provenance, Sequence, SequenceMeta,
    TimedPose, frame_path, light_at, write_gates, write_labels, write_meta, write_poses,
};
use arena::{Arena, GateShape, V3};
use flight::{Clip, Layout};
use sensor::SensorModel;

/// The paper's five light levels, brightest first.
/// Bumped whenever the same settings render different frames, so that caches of renders
/// (`gatelight run`'s) know theirs are stale. 2: gates at least
/// [`flight::MIN_GATE_SPACING_M`] apart.
pub const RENDERER_VERSION: u32 = 2;

pub const PAPER_LEVELS: [f64; 5] = [100.0, 50.0, 40.0, 20.0, 10.0];
/// The paper's dataset size.
pub const PAPER_SAMPLES: usize = 6760;
/// Stored resolution: twice the model input in each direction, so the onboard resize
/// (bilinear) averages the renderer's single sample per pixel. 1440x1080 also works.
pub const DEFAULT_WIDTH: u32 = 320;
pub const DEFAULT_HEIGHT: u32 = 240;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthConfig {
    /// Total frames, split evenly over the levels.
    pub samples: usize,
    pub levels: Vec<f64>,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub frame_rate_hz: f64,
    /// Frames per clip of continuous flight.
    pub clip_frames: usize,
    /// Clips flown on one layout before the gates are moved.
    pub clips_per_layout: usize,
    /// Share of clips that race along the track (the rest drift and turn).
    pub race_share: f64,
    pub sensor: SensorModel,
    /// Sub-frames averaged over the exposure time; 1 = no motion blur.
    pub blur_samples: usize,
    pub exposure_s: f64,
    pub label: LabelConfig,
    /// Every level flies the same layouts and poses (paired comparisons, figures); by
    /// default each level has flights of its own, like recordings made at other times.
    pub same_flights: bool,
    /// The light changes during the recording (one level only: the light before the
    /// first step); see [`LightStep`].
    #[serde(default)]
    pub light_steps: Vec<LightStep>,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            samples: PAPER_SAMPLES,
            levels: PAPER_LEVELS.to_vec(),
            seed: 0,
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
            frame_rate_hz: 10.0,
            clip_frames: 26,
            clips_per_layout: 2,
            race_share: 0.75,
            sensor: SensorModel::default(),
            blur_samples: 1,
            exposure_s: 0.01,
            label: LabelConfig::default(),
            same_flights: false,
            light_steps: Vec::new(),
        }
    }
}

#[derive(Debug, Error)]
pub enum SynthError {
    #[error("invalid synth settings: {0}")]
    Config(String),
    #[error("reading back what was written: {0}")]
    Reopen(String),
    #[error("writing {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The name of a level's sequence folder, e.g. `light-040`.
pub fn sequence_name(level: f64) -> String {
    format!("light-{:03}", level.round() as u32)
}

/// One frame to render.
#[derive(Debug, Clone)]
struct PlannedFrame {
    t_ns: u64,
    layout: usize,
    /// The pose at the capture instant, then the sub-frame poses for motion blur.
    poses: Vec<Pose>,
}

/// Flights of one light level.
struct Plan {
    layouts: Vec<Layout>,
    frames: Vec<PlannedFrame>,
}

fn level_seed(seed: u64, level: f64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ ((level * 1000.0).round() as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
}

fn plan(config: &SynthConfig, level: f64, frames: usize) -> Plan {
    let flights_of = if config.same_flights { 100.0 } else { level };
    let mut rng = ChaCha8Rng::seed_from_u64(level_seed(config.seed, flights_of));
    let dt = 1.0 / config.frame_rate_hz;
    let mut layouts = Vec::new();
    let mut out = Vec::with_capacity(frames);
    let mut t0 = 0.0f64;
    let mut clip_index = 0;
    while out.len() < frames {
        if clip_index % config.clips_per_layout == 0 {
            layouts.push(Layout::random(&mut rng));
        }
        let layout_index = layouts.len() - 1;
        let layout = &layouts[layout_index];
        let clip = Clip::random(&mut rng, layout, config.race_share);
        for k in 0..config.clip_frames.min(frames - out.len()) {
            let t = k as f64 * dt;
            let poses = (0..config.blur_samples)
                .map(|j| {
                    let back = if config.blur_samples > 1 {
                        config.exposure_s * j as f64 / (config.blur_samples - 1) as f64
                    } else {
                        0.0
                    };
                    clip.pose_at(layout, t - back)
                })
                .collect();
            out.push(PlannedFrame {
                t_ns: ((t0 + t) * 1e9).round() as u64,
                layout: layout_index,
                poses,
            });
        }
        // A second's gap between clips, as between recorded flights.
        t0 += config.clip_frames as f64 * dt + 1.0;
        clip_index += 1;
    }
    Plan {
        layouts,
        frames: out,
    }
}

/// Per-pixel unit rays of the camera (optical frame) and the lens's vignetting.
struct RayTable {
    rays: Vec<V3>,
    vignette: Vec<f32>,
}

impl RayTable {
    fn new(camera: &KannalaBrandt) -> Self {
        let n = (camera.width * camera.height) as usize;
        let mut rays = Vec::with_capacity(n);
        let mut vignette = Vec::with_capacity(n);
        for v in 0..camera.height {
            for u in 0..camera.width {
                // Pixel centres sit at integer coordinates (OpenCV's convention).
                let ray = camera
                    .unproject(&Point2::new(u as f64, v as f64))
                    .unwrap_or_else(|_| Vector3::z());
                rays.push(V3::new(ray.x as f32, ray.y as f32, ray.z as f32));
                vignette.push(0.55 + 0.45 * (ray.z as f32).max(0.0).powf(1.5));
            }
        }
        Self { rays, vignette }
    }
}

/// Renders one frame (RGB8, row-major).
#[allow(clippy::too_many_arguments)]
fn render(
    arena: &Arena,
    rays: &RayTable,
    extrinsics: &Extrinsics,
    poses: &[Pose],
    level: f32,
    sensor: &SensorModel,
    rng: &mut impl Rng,
    out: &mut [u8],
) {
    let cams: Vec<(V3, nalgebra::Matrix3<f32>)> = poses
        .iter()
        .map(|p| {
            let c = camera_pose(p, extrinsics);
            let r = c.orientation.to_rotation_matrix();
            (c.position.cast::<f32>(), r.matrix().cast::<f32>())
        })
        .collect();
    let inv = 1.0 / cams.len() as f32;
    for ((px, ray), vig) in out.chunks_exact_mut(3).zip(&rays.rays).zip(&rays.vignette) {
        let mut acc = [0.0f32; 3];
        for (o, r) in &cams {
            let d = r * ray;
            let rgb = arena.radiance(o, &d);
            for c in 0..3 {
                acc[c] += rgb[c];
            }
        }
        for c in 0..3 {
            px[c] = sensor.expose(acc[c] * inv * vig, level, rng);
        }
    }
}

/// What was written for one level.
#[derive(Debug, Clone, Serialize)]
pub struct SequenceSummary {
    pub name: String,
    pub light_percent: f64,
    pub frames: usize,
    pub layouts: usize,
    pub labelled_gates: usize,
    pub frames_without_gates: usize,
    pub min_distance_m: f64,
    pub max_distance_m: f64,
}

impl SynthConfig {
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: &str| Err(SynthError::Config(m.into()));
        if self.levels.is_empty() {
            return bad("at least one light level is needed");
        }
        if self.levels.iter().any(|l| !(*l > 0.0 && *l <= 100.0)) {
            return bad("light levels are percentages in (0, 100]");
        }
        if self.samples < self.levels.len() {
            return bad("--samples must give every level at least one frame");
        }
        if self.width < 160 || self.height < 120 {
            return bad("the stored resolution must be at least the model input, 160x120");
        }
        if self.clip_frames == 0 || self.clips_per_layout == 0 || self.blur_samples == 0 {
            return bad("clip_frames, clips_per_layout and blur_samples must be positive");
        }
        if self.frame_rate_hz.is_nan()
            || self.frame_rate_hz <= 0.0
            || !(0.0..=1.0).contains(&self.race_share)
        {
            return bad("frame_rate_hz must be positive and race_share in [0, 1]");
        }
        if !self.light_steps.is_empty() && self.levels.len() != 1 {
            return bad("light steps need exactly one level (the light before the first step)");
        }
        if self
            .light_steps
            .iter()
            .any(|l| !(l.percent > 0.0 && l.percent <= 100.0 && l.from_s >= 0.0))
            || self
                .light_steps
                .windows(2)
                .any(|w| w[0].from_s >= w[1].from_s)
        {
            return bad("light steps: percent in (0, 100], from_s >= 0 and increasing");
        }
        Ok(())
    }

    pub fn camera(&self) -> KannalaBrandt {
        KannalaBrandt::LAB_1440X1080.scaled(self.width, self.height)
    }

    /// Frames of level `i`: an even split, the remainder to the first levels.
    pub fn frames_of_level(&self, i: usize) -> usize {
        let n = self.levels.len();
        self.samples / n + usize::from(i < self.samples % n)
    }
}

/// Renders every level into `out/<light-NNN>/`. `progress` is called once per frame
/// written, from any thread.
pub fn render_dataset(
    config: &SynthConfig,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<SequenceSummary>, SynthError> {
    config.validate()?;
    let camera = config.camera();
    let extrinsics = Extrinsics::lab_default();
    let rays = RayTable::new(&camera);
    let gate = GateGeometry::default();
    let mut summaries = Vec::new();
    for (li, &level) in config.levels.iter().enumerate() {
        let name = sequence_name(level);
        let dir = out.join(&name);
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| SynthError::Io { path, source }
        };
        std::fs::create_dir_all(dir.join(FRAMES_DIR)).map_err(io(&dir))?;
        let plan = plan(config, level, config.frames_of_level(li));
        // The hall's clutter is the same in every level: the same room, other lights.
        let mut base = Arena::new(&mut ChaCha8Rng::seed_from_u64(config.seed));
        let arenas: Vec<Arena> = plan
            .layouts
            .iter()
            .map(|l| {
                base.set_gates(&gate_shapes(l, &gate));
                base.clone()
            })
            .collect();
        let seed = level_seed(config.seed, level);
        plan.frames
            .par_iter()
            .enumerate()
            .try_for_each(|(i, f)| -> Result<(), SynthError> {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    seed ^ (i as u64).wrapping_mul(0xA24B_AED4_963E_E407),
                );
                let mut rgb = vec![0u8; (camera.width * camera.height * 3) as usize];
                render(
                    &arenas[f.layout],
                    &rays,
                    &extrinsics,
                    &f.poses,
                    (light_at(level, &config.light_steps, f.t_ns as f64 * 1e-9) / 100.0) as f32,
                    &config.sensor,
                    &mut rng,
                    &mut rgb,
                );
                let path = frame_path(&dir, i);
                save_png(&path, &rgb, camera.width, camera.height).map_err(io(&path))?;
                progress();
                Ok(())
            })?;

        let poses: Vec<TimedPose> = plan
            .frames
            .iter()
            .map(|f| TimedPose {
                t_ns: f.t_ns,
                pose: f.poses[0],
            })
            .collect();
        // A gate set from the first frame of each layout on.
        let mut track = GateTrack::default();
        for (f, p) in plan.frames.iter().zip(&poses) {
            if track.sets.len() == f.layout {
                track
                    .sets
                    .push((p.t_ns, plan.layouts[f.layout].gates.clone()));
            }
        }
        if let Some(first) = track.sets.first_mut() {
            first.0 = 0;
        }
        let meta = SequenceMeta {
            format: FORMAT.into(),
            name: name.clone(),
            light_percent: level,
            light_steps: config.light_steps.clone(),
            frame_rate_hz: config.frame_rate_hz,
            camera,
            extrinsics: extrinsics.to_file(),
            gate,
            label: config.label,
            provenance: Provenance {
                source: "synthetic".into(),
                tool: format!(
                    "gatelight synth {} (renderer {RENDERER_VERSION})",
                    env!("CARGO_PKG_VERSION")
                ),
                seed: Some(config.seed),
                notes: Some(format!(
                    "{} layouts, {} frames per clip, {:.0}% racing clips, {} blur samples",
                    plan.layouts.len(),
                    config.clip_frames,
                    config.race_share * 100.0,
                    config.blur_samples
                )),
            },
        };
        write_poses(&dir, &poses).map_err(io(&dir))?;
        write_gates(&dir, &track).map_err(io(&dir))?;
        write_meta(&dir, &meta).map_err(io(&dir))?;
        // Labels come from the recorded files, exactly as `gatelight label` derives them,
        // so relabelling a synthetic sequence reproduces it bit for bit.
        let labels = Sequence::open(&dir)
            .map_err(|e| SynthError::Reopen(e.to_string()))?
            .derive_labels()
            .map_err(|e| SynthError::Reopen(e.to_string()))?;
        write_labels(&dir, &labels).map_err(io(&dir))?;

        let distances: Vec<f64> = labels
            .iter()
            .flat_map(|l| l.gates.iter().map(|g| g.distance))
            .collect();
        summaries.push(SequenceSummary {
            name,
            light_percent: level,
            frames: labels.len(),
            layouts: plan.layouts.len(),
            labelled_gates: distances.len(),
            frames_without_gates: labels.iter().filter(|l| l.gates.is_empty()).count(),
            min_distance_m: distances.iter().copied().fold(f64::INFINITY, f64::min),
            max_distance_m: distances.iter().copied().fold(0.0, f64::max),
        });
    }
    Ok(summaries)
}

fn gate_shapes(layout: &Layout, gate: &GateGeometry) -> Vec<GateShape> {
    layout
        .gates
        .iter()
        .map(|g| GateShape {
            centre: g.position.cast::<f32>(),
            yaw: g.yaw as f32,
            inner_half: (gate.inner_size_m / 2.0) as f32,
            outer_half: (gate.outer_size_m / 2.0) as f32,
        })
        .collect()
}

fn save_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> std::io::Result<()> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    PngEncoder::new_with_quality(file, CompressionType::Fast, FilterType::Sub)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_split_evenly_over_levels() {
        let c = SynthConfig {
            samples: 52,
            ..SynthConfig::default()
        };
        let per: Vec<usize> = (0..5).map(|i| c.frames_of_level(i)).collect();
        assert_eq!(per, vec![11, 11, 10, 10, 10]);
        assert_eq!(SynthConfig::default().frames_of_level(4), 1352);
    }

    #[test]
    fn plans_are_deterministic_and_levels_differ() {
        let c = SynthConfig::default();
        let a = plan(&c, 100.0, 60);
        let b = plan(&c, 100.0, 60);
        let d = plan(&c, 50.0, 60);
        assert_eq!(a.frames.len(), 60);
        for (x, y) in a.frames.iter().zip(&b.frames) {
            assert_eq!(x.t_ns, y.t_ns);
            assert_eq!(x.poses[0], y.poses[0]);
        }
        assert_ne!(a.frames[0].poses[0], d.frames[0].poses[0]);
        assert!(a.frames.windows(2).all(|w| w[0].t_ns < w[1].t_ns));
    }

    #[test]
    fn bad_settings_are_refused() {
        let mut c = SynthConfig {
            width: 100,
            ..SynthConfig::default()
        };
        assert!(c.validate().is_err());
        c.width = 320;
        c.levels = vec![120.0];
        assert!(c.validate().is_err());
    }
}
