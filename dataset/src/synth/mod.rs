//! The synthetic renderer behind `gatelight synth`: one recorded sequence per light level,
//! in the same format as real recordings (frames, poses, gates, labels).
//!
//! Everything random is drawn from ChaCha8 streams derived from the seed, the light level
//! and the frame index, so the output is the same whatever the number of threads.

pub mod arena;
pub mod exposure;
pub mod flight;
pub mod lighting;
pub mod sensor;
pub mod variety;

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
use arena::{Arena, GateShape, Lit, V3};
use exposure::{Exposure, ExposureControl, Metering, Shot, WhiteBalance};
use flight::{Clip, Layout};
use lighting::{LightState, LightingConfig};
use sensor::{Readout, SensorModel};
use variety::{Dressing, Variety};

/// Bumped whenever the same settings render different frames, so that caches of renders
/// (`gatelight run`'s) know theirs are stale. 2: gates at least
/// [`flight::MIN_GATE_SPACING_M`] apart. 3: the night hall (lamps the only light, banks
/// dimmed and switched, shadows, bloom) and a camera with auto-exposure, auto white
/// balance, motion blur over the exposure, row noise and hot pixels. 4: variety (each
/// layout's hall dressing and sensor, each recording's calibration) and faster races.
pub const RENDERER_VERSION: u32 = 4;

/// Per-frame camera settings written beside a synthetic recording's frames.
pub const EXPOSURE_FILE: &str = "exposure.csv";

/// The paper's five light levels, brightest first.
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
    pub lighting: LightingConfig,
    pub exposure: Exposure,
    pub white_balance: WhiteBalance,
    /// Rays per pixel, each at its own instant of the exposure (stratified).
    pub blur_samples: usize,
    /// The camera moves during the exposure (off: every ray at the frame's instant).
    pub motion_blur: bool,
    /// Rolling shutter: the time from the first row's exposure to the last's (0: a
    /// global shutter). The frame's stamp is the middle row's mid-exposure.
    pub rolling_shutter_s: f64,
    /// JPEG compression at this quality (1 to 100) before the frame is stored.
    pub jpeg_quality: Option<u8>,
    pub label: LabelConfig,
    /// Every level flies the same layouts and poses (paired comparisons, figures); by
    /// default each level has flights of its own, like recordings made at other times.
    pub same_flights: bool,
    /// The light changes during the recording (one level only: the light before the
    /// first step); see [`LightStep`].
    #[serde(default)]
    pub light_steps: Vec<LightStep>,
    /// What is drawn anew per layout (per recording for the camera's calibration).
    #[serde(default)]
    pub variety: Variety,
    /// The fastest racing clip, m/s.
    #[serde(default = "default_max_race_speed")]
    pub max_race_speed_m_s: f64,
}

/// The night look's fastest race: a racing drone's pace in a hall this size.
pub const MAX_RACE_SPEED_M_S: f64 = 5.5;
/// Renderer version 2's fastest race.
pub const VERSION2_MAX_RACE_SPEED_M_S: f64 = 4.0;

fn default_max_race_speed() -> f64 {
    MAX_RACE_SPEED_M_S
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
            lighting: LightingConfig::default(),
            exposure: Exposure::default(),
            white_balance: WhiteBalance::default(),
            blur_samples: 1,
            motion_blur: true,
            rolling_shutter_s: 0.0,
            jpeg_quality: None,
            label: LabelConfig::default(),
            same_flights: false,
            light_steps: Vec::new(),
            variety: Variety::ALL,
            max_race_speed_m_s: MAX_RACE_SPEED_M_S,
        }
    }
}

#[derive(Debug, Error)]
pub enum SynthError {
    #[error("invalid synth settings: {0}")]
    Config(String),
    #[error("JPEG-compressing frame {frame}: {message}")]
    Jpeg { frame: usize, message: String },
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
    clip: usize,
    /// Seconds into the clip.
    t_clip: f64,
    /// The pose at the frame's stamp.
    pose: Pose,
}

/// Flights of one light level.
struct Plan {
    layouts: Vec<Layout>,
    clips: Vec<Clip>,
    frames: Vec<PlannedFrame>,
}

impl Plan {
    fn pose(&self, frame: &PlannedFrame, offset_s: f64) -> Pose {
        self.clips[frame.clip].pose_at(&self.layouts[frame.layout], frame.t_clip + offset_s)
    }
}

fn level_seed(seed: u64, level: f64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ ((level * 1000.0).round() as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
}

/// The level whose flights (and hall dressing, and camera) a level flies: its own, or
/// the first's when every level flies the same.
fn flights_of(config: &SynthConfig, level: f64) -> f64 {
    if config.same_flights { 100.0 } else { level }
}

/// The seed of one of a level's variety streams (`stream` 0: the camera, 1 + i: layout
/// i's dressing and sensor), apart from the flights' stream.
fn variety_seed(config: &SynthConfig, level: f64, stream: u64) -> u64 {
    level_seed(config.seed, flights_of(config, level))
        ^ 0x5851_F42D_4C95_7F2D
        ^ stream.wrapping_mul(0x2545_F491_4F6C_DD1D)
}

fn plan(config: &SynthConfig, level: f64, frames: usize) -> Plan {
    let mut rng = ChaCha8Rng::seed_from_u64(level_seed(config.seed, flights_of(config, level)));
    let dt = 1.0 / config.frame_rate_hz;
    let mut layouts = Vec::new();
    let mut clips = Vec::new();
    let mut out = Vec::with_capacity(frames);
    let mut t0 = 0.0f64;
    while out.len() < frames {
        if clips.len() % config.clips_per_layout == 0 {
            layouts.push(Layout::random(&mut rng));
        }
        let layout_index = layouts.len() - 1;
        let layout = &layouts[layout_index];
        let clip = Clip::random(
            &mut rng,
            layout,
            config.race_share,
            config.max_race_speed_m_s,
        );
        for k in 0..config.clip_frames.min(frames - out.len()) {
            let t = k as f64 * dt;
            out.push(PlannedFrame {
                t_ns: ((t0 + t) * 1e9).round() as u64,
                layout: layout_index,
                clip: clips.len(),
                t_clip: t,
                pose: clip.pose_at(layout, t),
            });
        }
        clips.push(clip);
        // A second's gap between clips, as between recorded flights.
        t0 += config.clip_frames as f64 * dt + 1.0;
    }
    Plan {
        layouts,
        clips,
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

/// Camera poses (optical frame) at evenly spaced instants around a frame's stamp, for
/// the rays of a moving camera: motion blur over the exposure and a rolling shutter's
/// row delay.
struct PoseTable {
    start_s: f64,
    step_s: f64,
    cams: Vec<(V3, nalgebra::Matrix3<f32>)>,
}

/// Instants of the pose table: a ray's instant lands within half a step of one.
const POSE_STEPS: usize = 48;

impl PoseTable {
    fn new(plan: &Plan, frame: &PlannedFrame, extrinsics: &Extrinsics, span_s: f64) -> Self {
        let steps = if span_s > 0.0 { POSE_STEPS } else { 1 };
        let start_s = -span_s / 2.0;
        let step_s = if steps > 1 {
            span_s / (steps - 1) as f64
        } else {
            0.0
        };
        let cams = (0..steps)
            .map(|k| {
                let c = camera_pose(&plan.pose(frame, start_s + k as f64 * step_s), extrinsics);
                let r = c.orientation.to_rotation_matrix();
                (c.position.cast::<f32>(), r.matrix().cast::<f32>())
            })
            .collect();
        Self {
            start_s,
            step_s,
            cams,
        }
    }

    fn at(&self, offset_s: f64) -> &(V3, nalgebra::Matrix3<f32>) {
        if self.cams.len() == 1 {
            return &self.cams[0];
        }
        let k = ((offset_s - self.start_s) / self.step_s).round();
        &self.cams[(k.max(0.0) as usize).min(self.cams.len() - 1)]
    }
}

/// What one frame is rendered with.
struct FrameSetup<'a> {
    arena: &'a Arena,
    rays: &'a RayTable,
    lit: &'a Lit,
    sensor: &'a SensorModel,
    shot: Shot,
    width: usize,
    height: usize,
}

/// The pixel spacing of the exposure meter's grid.
const METER_STRIDE: usize = 8;

/// What the camera meters for a frame: the radiance reaching the sensor on a coarse grid
/// at the stamp's pose, the brightest 2 % (lamps) left out.
fn meter(
    arena: &Arena,
    rays: &RayTable,
    lit: &Lit,
    cam: &(V3, nalgebra::Matrix3<f32>),
    (width, height): (usize, usize),
) -> Metering {
    let (o, r) = cam;
    let mut samples: Vec<[f32; 3]> = (0..height)
        .step_by(METER_STRIDE)
        .flat_map(|v| (0..width).step_by(METER_STRIDE).map(move |u| v * width + u))
        .map(|i| {
            let vig = rays.vignette[i];
            arena
                .radiance(o, &(r * rays.rays[i]), lit, 0.0)
                .map(|c| c * vig)
        })
        .collect();
    Metering::from_samples(&mut samples, 0.02)
}

/// How long the camera moves while a frame is exposed (0 without motion blur).
fn blur_time(config: &SynthConfig, shot: &Shot) -> f64 {
    if config.motion_blur {
        shot.exposure_s
    } else {
        0.0
    }
}

/// Renders one frame (RGB8, row-major).
fn render(
    setup: &FrameSetup,
    poses: &PoseTable,
    config: &SynthConfig,
    rng: &mut impl Rng,
    out: &mut [u8],
) {
    let FrameSetup {
        arena,
        rays,
        lit,
        sensor,
        shot,
        width,
        height,
    } = *setup;
    // The seed is the camera's identity (its hot pixels).
    let readout = Readout::new(sensor, shot, config.seed);
    let n = config.blur_samples;
    let exposure = blur_time(config, &shot);
    let mut signal = vec![0.0f32; width * height * 3];
    for v in 0..height {
        let row_time = if height > 1 {
            config.rolling_shutter_s * (v as f64 / (height - 1) as f64 - 0.5)
        } else {
            0.0
        };
        let row_offset = readout.row_offset(rng);
        for u in 0..width {
            let i = v * width + u;
            let ray = &rays.rays[i];
            let mut acc = [0.0f32; 3];
            for j in 0..n {
                let jitter: f64 = rng.random();
                let t = row_time + exposure * ((j as f64 + jitter) / n as f64 - 0.5);
                let (o, r) = poses.at(t);
                // The shadow test's point along the lamp alternates between the rays of
                // a pixel and between neighbours: soft edges at one test per ray.
                let shadow_point = if (j + u + v) % 2 == 0 { -0.5 } else { 0.5 };
                let rgb = arena.radiance(o, &(r * ray), lit, shadow_point);
                for c in 0..3 {
                    acc[c] += rgb[c];
                }
            }
            let vig = rays.vignette[i] / n as f32;
            for c in 0..3 {
                signal[i * 3 + c] = readout.signal(acc[c] * vig, c, i, row_offset, rng);
            }
        }
    }
    if config.lighting.bloom {
        sensor::bloom(&mut signal, width, height, (width / 80).max(1), 0.35);
    }
    for (o, s) in out.iter_mut().zip(&signal) {
        *o = readout.encode(*s);
    }
}

/// The settings of every frame: the meter's readings run through the camera's
/// controller, which starts settled at each clip (a separate recording). `sensors` are
/// each layout's.
fn shots(
    config: &SynthConfig,
    plan: &Plan,
    metering: &[Metering],
    sensors: &[SensorModel],
) -> Vec<Shot> {
    let dt = 1.0 / config.frame_rate_hz;
    let mut control = None;
    plan.frames
        .iter()
        .zip(metering)
        .enumerate()
        .map(|(i, (f, m))| {
            if i > 0 && plan.frames[i - 1].clip != f.clip {
                control = None;
            }
            control
                .get_or_insert_with(|| {
                    let sensor = &sensors[f.layout];
                    ExposureControl::new(
                        config.exposure,
                        config.white_balance,
                        sensor.electrons_per_unit_s,
                        sensor.full_well,
                        dt,
                    )
                })
                .next(m, dt)
        })
        .collect()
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
    /// The camera's exposure time (median and longest, ms) and gain (median, highest).
    pub exposure_ms: [f64; 2],
    pub gain: [f64; 2],
}

/// The hall and camera as a whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Look {
    /// The night lab: lamps the only light, dimmed and switched by the level, shadows
    /// and bloom, and a camera with auto-exposure, auto white balance, motion blur over
    /// the exposure, row noise and hot pixels (the defaults).
    Night,
    /// Renderer version 2's hall and camera: daylight, its lamps, a fixed exposure that
    /// gives its brightness, and none of the camera effects. The shipped weights were
    /// trained on it.
    Daylight,
}

/// Renderer version 2's fixed exposure: 1,400 electrons for radiance 1 at the default
/// sensitivity.
pub const VERSION2_EXPOSURE_S: f64 = 1400.0 / 0.6e6;

impl SynthConfig {
    /// These settings with `look`'s hall and camera.
    pub fn with_look(self, look: Look) -> Self {
        match look {
            Look::Night => Self {
                lighting: LightingConfig::default(),
                exposure: Exposure::default(),
                white_balance: WhiteBalance::default(),
                motion_blur: true,
                sensor: SensorModel::default(),
                variety: Variety::ALL,
                max_race_speed_m_s: MAX_RACE_SPEED_M_S,
                ..self
            },
            Look::Daylight => Self {
                lighting: LightingConfig {
                    mode: lighting::LightingMode::Daylight,
                    shadows: false,
                    bloom: false,
                },
                exposure: Exposure::Fixed {
                    exposure_s: VERSION2_EXPOSURE_S,
                    gain: 1.0,
                },
                white_balance: WhiteBalance::Fixed,
                motion_blur: false,
                sensor: SensorModel {
                    row_noise: 0.0,
                    hot_pixel_share: 0.0,
                    ..SensorModel::default()
                },
                variety: Variety::NONE,
                max_race_speed_m_s: VERSION2_MAX_RACE_SPEED_M_S,
                ..self
            },
        }
    }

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
        match self.exposure {
            Exposure::Fixed { exposure_s, gain } => {
                if !(exposure_s > 0.0 && exposure_s < 1.0 && gain >= 1.0 && gain.is_finite()) {
                    return bad("fixed exposure: a time in (0, 1) s and a gain of at least 1");
                }
            }
            Exposure::Auto(ae) => {
                if !(ae.min_exposure_s > 0.0
                    && ae.min_exposure_s <= ae.max_exposure_s
                    && ae.max_exposure_s < 1.0
                    && ae.max_gain >= 1.0
                    && ae.max_gain.is_finite()
                    && ae.target > 0.0
                    && ae.target < 1.0
                    && ae.time_constant_s >= 0.0)
                {
                    return bad(
                        "auto-exposure: 0 < min <= max exposure < 1 s, max gain >= 1, target in (0, 1), time constant >= 0",
                    );
                }
            }
        }
        if let WhiteBalance::Auto {
            time_constant_s,
            max_gain,
        } = self.white_balance
            && !(time_constant_s >= 0.0 && max_gain >= 1.0 && max_gain.is_finite())
        {
            return bad("auto white balance: time constant >= 0 and max gain >= 1");
        }
        if !(self.rolling_shutter_s >= 0.0 && self.rolling_shutter_s < 1.0) {
            return bad("rolling shutter readout: in [0, 1) s");
        }
        if self.jpeg_quality.is_some_and(|q| !(1..=100).contains(&q)) {
            return bad("JPEG quality: 1 to 100");
        }
        let s = &self.sensor;
        if !(s.electrons_per_unit_s > 0.0
            && s.full_well > 0.0
            && s.read_noise >= 0.0
            && s.row_noise >= 0.0
            && (0.0..=1.0).contains(&s.hot_pixel_share)
            && s.hot_pixel_current >= 0.0
            && s.gamma > 0.0)
        {
            return bad(
                "sensor: positive rates, full well and gamma; noise >= 0; hot pixel share in [0, 1]",
            );
        }
        if self.frame_rate_hz.is_nan()
            || self.frame_rate_hz <= 0.0
            || !(0.0..=1.0).contains(&self.race_share)
        {
            return bad("frame_rate_hz must be positive and race_share in [0, 1]");
        }
        if !(self.max_race_speed_m_s > flight::MIN_RACE_SPEED_M_S
            && self.max_race_speed_m_s <= 15.0)
        {
            return bad("max_race_speed_m_s: above 1.2 (the slowest race) and at most 15 m/s");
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

    /// The lab camera's calibration at the stored resolution.
    pub fn camera(&self) -> KannalaBrandt {
        KannalaBrandt::LAB_1440X1080.scaled(self.width, self.height)
    }

    /// The calibration a level's recording is made with: the lab's, or with camera
    /// variety one drawn around it (the same for levels that fly the same flights).
    pub fn calibration(&self, level: f64) -> (KannalaBrandt, Extrinsics) {
        let (camera, extrinsics) = (self.camera(), Extrinsics::lab_default());
        if !self.variety.camera {
            return (camera, extrinsics);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(variety_seed(self, level, 0));
        variety::draw_calibration(&mut rng, &camera, &extrinsics)
    }

    /// Layout `layout`'s hall at `level` (without its gates) and its camera's sensor.
    /// Without variety the clutter is the same in every layout and level: the same room,
    /// other lights; with distractors each layout places its own.
    fn hall(&self, level: f64, layout: usize) -> (Arena, SensorModel) {
        let stream = variety_seed(self, level, 1 + layout as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(stream);
        let dressing = Dressing::draw(&mut rng, &self.variety);
        let sensor = variety::draw_sensor(&mut rng, &self.sensor);
        let clutter_seed = if self.variety.distractors {
            stream
        } else {
            self.seed
        };
        let arena = Arena::dressed(&mut ChaCha8Rng::seed_from_u64(clutter_seed), &dressing);
        (
            arena,
            if self.variety.sensor {
                sensor
            } else {
                self.sensor
            },
        )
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
        let (camera, extrinsics) = config.calibration(level);
        let rays = RayTable::new(&camera);
        let (arenas, sensors): (Vec<Arena>, Vec<SensorModel>) = plan
            .layouts
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let (mut arena, sensor) = config.hall(level, i);
                arena.set_gates(&gate_shapes(l, &gate));
                (arena, sensor)
            })
            .unzip();
        let seed = level_seed(config.seed, level);
        let (width, height) = (camera.width as usize, camera.height as usize);
        // One light per layout and distinct level of the recording (the level and its
        // steps): each layout's lamps are its own.
        let mut lits: Vec<(usize, f64, Lit)> = Vec::new();
        let frame_lit: Vec<usize> = plan
            .frames
            .iter()
            .map(|f| {
                let percent = light_at(level, &config.light_steps, f.t_ns as f64 * 1e-9);
                lits.iter()
                    .position(|(l, p, _)| *l == f.layout && *p == percent)
                    .unwrap_or_else(|| {
                        let state = LightState::at(percent, config.lighting.mode);
                        let lit = arenas[f.layout].lit(state, config.lighting.shadows);
                        lits.push((f.layout, percent, lit));
                        lits.len() - 1
                    })
            })
            .collect();
        let lit_at = |i: usize| &lits[frame_lit[i]].2;
        let metering: Vec<Metering> = plan
            .frames
            .par_iter()
            .enumerate()
            .map(|(i, f)| {
                let stamp = PoseTable::new(&plan, f, &extrinsics, 0.0);
                meter(
                    &arenas[f.layout],
                    &rays,
                    lit_at(i),
                    stamp.at(0.0),
                    (width, height),
                )
            })
            .collect();
        let shots = shots(config, &plan, &metering, &sensors);
        plan.frames
            .par_iter()
            .zip(&shots)
            .enumerate()
            .try_for_each(|(i, (f, shot))| -> Result<(), SynthError> {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    seed ^ (i as u64).wrapping_mul(0xA24B_AED4_963E_E407),
                );
                let span = blur_time(config, shot) + config.rolling_shutter_s;
                let poses = PoseTable::new(&plan, f, &extrinsics, span);
                let setup = FrameSetup {
                    arena: &arenas[f.layout],
                    rays: &rays,
                    lit: lit_at(i),
                    sensor: &sensors[f.layout],
                    shot: *shot,
                    width,
                    height,
                };
                let mut rgb = vec![0u8; width * height * 3];
                render(&setup, &poses, config, &mut rng, &mut rgb);
                if let Some(quality) = config.jpeg_quality {
                    rgb = jpeg_round_trip(&rgb, camera.width, camera.height, quality).map_err(
                        |e| SynthError::Jpeg {
                            frame: i,
                            message: e.to_string(),
                        },
                    )?;
                }
                let path = frame_path(&dir, i);
                save_png(&path, &rgb, camera.width, camera.height).map_err(io(&path))?;
                progress();
                Ok(())
            })?;
        let exposure_path = dir.join(EXPOSURE_FILE);
        write_exposure(&exposure_path, &plan, &shots, level, &config.light_steps)
            .map_err(io(&exposure_path))?;

        let poses: Vec<TimedPose> = plan
            .frames
            .iter()
            .map(|f| TimedPose {
                t_ns: f.t_ns,
                pose: f.pose,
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
                    "{} layouts, {} frames per clip, {:.0}% racing clips up to {} m/s, {:?} lighting, {} exposure, {} rays per pixel, variety {}",
                    plan.layouts.len(),
                    config.clip_frames,
                    config.race_share * 100.0,
                    config.max_race_speed_m_s,
                    config.lighting.mode,
                    match config.exposure {
                        Exposure::Auto(_) => "auto",
                        Exposure::Fixed { .. } => "fixed",
                    },
                    config.blur_samples,
                    config.variety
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
            exposure_ms: median_max(shots.iter().map(|s| s.exposure_s * 1e3)),
            gain: median_max(shots.iter().map(|s| s.gain as f64)),
        });
    }
    Ok(summaries)
}

fn median_max(values: impl Iterator<Item = f64>) -> [f64; 2] {
    let mut v: Vec<f64> = values.collect();
    v.sort_by(f64::total_cmp);
    match v.last() {
        Some(&max) => [v[v.len() / 2], max],
        None => [0.0; 2],
    }
}

fn gate_shapes(layout: &Layout, gate: &GateGeometry) -> Vec<GateShape> {
    layout
        .gates
        .iter()
        .map(|g| GateShape::new(gate, g.position.cast::<f32>(), g.yaw as f32))
        .collect()
}

/// The frame after JPEG compression at `quality`: what a camera streaming MJPEG gives.
fn jpeg_round_trip(
    rgb: &[u8],
    width: u32,
    height: u32,
    quality: u8,
) -> image::ImageResult<Vec<u8>> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality).encode(
        rgb,
        width,
        height,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)?
            .to_rgb8()
            .into_raw(),
    )
}

/// The camera's settings per frame, as a real camera's metadata gives them.
fn write_exposure(
    path: &Path,
    plan: &Plan,
    shots: &[Shot],
    level: f64,
    steps: &[LightStep],
) -> std::io::Result<()> {
    use std::fmt::Write;
    let mut text = String::from("t_ns,light_percent,exposure_s,gain,wb_r,wb_g,wb_b\n");
    for (f, s) in plan.frames.iter().zip(shots) {
        let _ = writeln!(
            text,
            "{},{},{:.7},{:.4},{:.4},{:.4},{:.4}",
            f.t_ns,
            light_at(level, steps, f.t_ns as f64 * 1e-9),
            s.exposure_s,
            s.gain,
            s.white_balance[0],
            s.white_balance[1],
            s.white_balance[2]
        );
    }
    crate::sequence::write_atomic(path, text.as_bytes())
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
    fn each_recording_has_its_calibration_and_paired_levels_share_it() {
        let c = SynthConfig::default();
        let (a, ea) = c.calibration(100.0);
        let (b, _) = c.calibration(10.0);
        assert_ne!(a, b, "each level's recording is made with its own camera");
        assert_eq!((a, ea), c.calibration(100.0));
        assert_ne!(a, c.camera());
        let paired = SynthConfig {
            same_flights: true,
            ..SynthConfig::default()
        };
        assert_eq!(paired.calibration(100.0), paired.calibration(10.0));
        let lab = SynthConfig {
            variety: Variety::NONE,
            ..SynthConfig::default()
        };
        let (camera, extrinsics) = lab.calibration(40.0);
        assert_eq!(camera, lab.camera());
        assert_eq!(extrinsics, Extrinsics::lab_default());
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
            assert_eq!(x.pose, y.pose);
        }
        assert_ne!(a.frames[0].pose, d.frames[0].pose);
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
