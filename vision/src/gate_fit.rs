//! The gate's known size as a second range cue: a detection's distance, centre and yaw
//! refined by fitting the gate's outline to the pencil image (docs/MAP.md, "The gate's
//! size as a range cue").
//!
//! The network's distance to a gate is biased, each gate its own way, and a flight that
//! approaches a gate from one direction cannot average the bias out. The gate's size
//! is known (1.5 m inside), and the pencil image draws its edges, so the distance at
//! which the gate's projected outline lies on those edges measures the range from the
//! picture itself. The fit is a local search around the network's estimate: it never
//! invents a gate, and where the image does not clearly prefer another distance the
//! network's stands.

use nalgebra::{Point2, Vector3};

use crate::camera::{Extrinsics, KannalaBrandt};
use crate::grid::Detection;
use crate::labels::{Pose, camera_pose};
use crate::map::{Observation, back_project};

/// The paper's gates: the opening's side and the frame's outer side, metres.
pub const PAPER_INNER_SIZE_M: f64 = 1.5;
pub const PAPER_OUTER_SIZE_M: f64 = 2.1;

/// The gate as the fit draws it: a square opening in a square frame, standing upright.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateShape {
    /// Half the opening's side, metres (the paper's gates: 1.5 m inside).
    pub inner_half_m: f64,
    /// Half the frame's outer side, metres.
    pub outer_half_m: f64,
}

/// A gate shape that cannot be fitted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "a gate {inner_size_m} m inside and {outer_size_m} m outside: the sizes must be finite, positive and the outer larger"
)]
pub struct GateShapeError {
    pub inner_size_m: f64,
    pub outer_size_m: f64,
}

impl GateShape {
    /// From the opening's and the frame's outer side, metres (a recording's `[gate]`).
    pub fn from_sizes(inner_size_m: f64, outer_size_m: f64) -> Result<Self, GateShapeError> {
        if inner_size_m.is_finite()
            && outer_size_m.is_finite()
            && inner_size_m > 0.0
            && outer_size_m > inner_size_m
        {
            Ok(Self {
                inner_half_m: inner_size_m / 2.0,
                outer_half_m: outer_size_m / 2.0,
            })
        } else {
            Err(GateShapeError {
                inner_size_m,
                outer_size_m,
            })
        }
    }
}

impl Default for GateShape {
    fn default() -> Self {
        Self {
            inner_half_m: PAPER_INNER_SIZE_M / 2.0,
            outer_half_m: PAPER_OUTER_SIZE_M / 2.0,
        }
    }
}

/// How far the fit may move a detection, and how sure it must be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitConfig {
    pub shape: GateShape,
    /// The distance is searched within the network's times `exp(±max_log_scale)`.
    pub max_log_scale: f64,
    /// Distances tried across that span.
    pub distance_steps: usize,
    /// The yaw is searched within ± this of the network's, radians.
    pub max_yaw_rad: f64,
    /// The centre is searched within ± this of the network's, model-input pixels.
    pub max_shift_px: f64,
    /// The fitted outline's score (the frame's darkness less its surroundings', -1..1)
    /// must beat the network's own outline by this much, or the network's estimate
    /// stands.
    pub min_gain: f64,
    /// ... and reach at least this.
    pub min_score: f64,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            shape: GateShape::default(),
            max_log_scale: 0.35,
            distance_steps: 29,
            max_yaw_rad: 0.35,
            max_shift_px: 3.0,
            min_gain: 0.02,
            min_score: 0.15,
        }
    }
}

/// Edge strength of a pencil image (edges are dark in it), smoothed over 3x3 pixels so
/// that an outline a pixel off still finds its edge; 0 (flat) to 1 (black line).
#[derive(Debug, Clone, Default)]
pub struct EdgeImage {
    width: usize,
    height: usize,
    strength: Vec<f32>,
    /// Scratch: each pixel's darkness.
    dark: Vec<f32>,
}

impl EdgeImage {
    /// From a pencil image, `width x height` gray bytes, row-major.
    pub fn from_pencil(pencil: &[u8], width: usize, height: usize) -> Self {
        let mut e = Self::default();
        e.update(pencil, width, height);
        e
    }

    /// Re-uses the buffers for the next frame. A `pencil` of the wrong size leaves an
    /// empty image (every score 0, so nothing moves).
    pub fn update(&mut self, pencil: &[u8], width: usize, height: usize) {
        self.width = width;
        self.height = height;
        if pencil.len() != width * height || width < 3 || height < 3 {
            self.width = 0;
            self.height = 0;
            self.strength.clear();
            return;
        }
        // Every pixel is written below: only a new size needs the buffer resized.
        self.strength.resize(width * height, 0.0);
        // Each pixel's darkness once, then its 3x3 mean (fewer pixels at the border).
        self.dark.clear();
        self.dark
            .extend(pencil.iter().map(|&p| 1.0 - p as f32 / 255.0));
        let dark = &self.dark;
        let mean_at = |x: usize, y: usize| {
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(height - 1));
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(width - 1));
            let mut sum = 0.0;
            for yy in y0..=y1 {
                for v in &dark[yy * width + x0..=yy * width + x1] {
                    sum += v;
                }
            }
            sum / ((y1 - y0 + 1) * (x1 - x0 + 1)) as f32
        };
        for y in 0..height {
            let out = &mut self.strength[y * width..(y + 1) * width];
            if y == 0 || y == height - 1 {
                for (x, o) in out.iter_mut().enumerate() {
                    *o = mean_at(x, y);
                }
                continue;
            }
            out[0] = mean_at(0, y);
            out[width - 1] = mean_at(width - 1, y);
            // Inside, the same sum in the same order as `mean_at`'s, lane by lane: the
            // compiler vectorises it across x.
            let rows = [
                &dark[(y - 1) * width..y * width],
                &dark[y * width..(y + 1) * width],
                &dark[(y + 1) * width..(y + 2) * width],
            ];
            let [a, b, c] = rows.map(|r| (&r[..width - 2], &r[1..width - 1], &r[2..]));
            for (i, o) in out[1..width - 1].iter_mut().enumerate() {
                let sum =
                    a.0[i] + a.1[i] + a.2[i] + b.0[i] + b.1[i] + b.2[i] + c.0[i] + c.1[i] + c.2[i];
                *o = sum / 9.0;
            }
        }
    }

    /// Bilinear edge strength at a pixel; `None` outside the image.
    fn at(&self, p: &Point2<f64>) -> Option<f32> {
        let (x, y) = (p.x - 0.5, p.y - 0.5);
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        // Truncation is floor for x, y >= 0, without a libm call on baseline x86-64.
        let (x0, y0) = (x as usize, y as usize);
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let s = |xx: usize, yy: usize| self.strength[yy * self.width + xx];
        let top = s(x0, y0) * (1.0 - fx) + s(x0 + 1, y0) * fx;
        let bottom = s(x0, y0 + 1) * (1.0 - fx) + s(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }
}

/// What the fit made of a detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// The detection as refined, or as it came where the image did not decide.
    pub detection: Detection,
    /// The score of the network's outline and of the fitted one.
    pub prior_score: f64,
    pub score: f64,
    /// Whether the fit moved the detection.
    pub refined: bool,
}

/// Where the fit looks, in the gate's own plane: probes along each side of the opening
/// (short of the corners, where the frame's pattern and the poles draw edges of their
/// own), each across its side: three points on the frame (dark in the pencil image), a
/// quarter of its width in from either edge and in its middle, so that the fit centres
/// on both edges at once and favours neither a smaller nor a larger outline, then two
/// on what lies either side of it (light), a quarter of the width beyond each edge.
/// Points in (lateral, up), metres from the gate's centre, probe by probe.
struct OutlinePoints {
    lateral: [f64; POINTS],
    up: [f64; POINTS],
}

const PROBES_PER_SIDE: usize = 12;
const PROBES: usize = 4 * PROBES_PER_SIDE;
/// Three on the frame, then two beside it.
const POINTS_PER_PROBE: usize = 5;
const POINTS: usize = PROBES * POINTS_PER_PROBE;

impl OutlinePoints {
    fn new(shape: &GateShape) -> Self {
        const NORMALS: [(f64, f64); 4] = [(0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0)];
        let (inner, outer) = (shape.inner_half_m, shape.outer_half_m);
        let quarter = 0.25 * (outer - inner).max(0.0);
        let across = [
            inner + quarter,
            0.5 * (inner + outer),
            outer - quarter,
            inner - quarter,
            outer + quarter,
        ];
        let mut points = Self {
            lateral: [0.0; POINTS],
            up: [0.0; POINTS],
        };
        for k in 0..PROBES {
            let (i, normal) = (k / 4, NORMALS[k % 4]);
            let t = (-0.8 + 1.6 * i as f64 / (PROBES_PER_SIDE - 1) as f64) * inner;
            // Along the side: across the normal.
            let base = if normal.0 == 0.0 { (t, 0.0) } else { (0.0, t) };
            for (j, r) in across.iter().enumerate() {
                points.lateral[k * POINTS_PER_PROBE + j] = base.0 + normal.0 * r;
                points.up[k * POINTS_PER_PROBE + j] = base.1 + normal.1 * r;
            }
        }
        points
    }
}

/// The outline's points in the camera's frame and their pixels, for one score.
struct Projected {
    x: [f64; POINTS],
    y: [f64; POINTS],
    z: [f64; POINTS],
    u: [f64; POINTS],
    v: [f64; POINTS],
}

impl Default for Projected {
    fn default() -> Self {
        Self {
            x: [0.0; POINTS],
            y: [0.0; POINTS],
            z: [0.0; POINTS],
            u: [0.0; POINTS],
            v: [0.0; POINTS],
        }
    }
}

impl Projected {
    /// Each point `centre + lateral * a + up * b` of the outline, in the camera's frame,
    /// projected (NaN where behind the camera).
    fn project(
        &mut self,
        camera: &KannalaBrandt,
        outline: &OutlinePoints,
        centre: &Vector3<f64>,
        lateral: &Vector3<f64>,
        up: &Vector3<f64>,
    ) {
        for (axis, out) in [&mut self.x, &mut self.y, &mut self.z]
            .into_iter()
            .enumerate()
        {
            let (c, l, u) = (centre[axis], lateral[axis], up[axis]);
            for ((o, a), b) in out.iter_mut().zip(&outline.lateral).zip(&outline.up) {
                *o = c + l * a + u * b;
            }
        }
        camera.project_many(&self.x, &self.y, &self.z, &mut self.u, &mut self.v);
    }
}

/// The rays and scores of the centres one climb has tried, by their pixel steps from the
/// network's centre. A fixed array: a climb tries at most the (2 x 3 + 1)^2 centres within
/// the default shift; beyond its capacity a centre is simply computed again.
struct ClimbMemo {
    len: usize,
    entries: [Tried; 64],
}

/// A centre's pixel steps from the network's, its ray and its outline's score.
type Tried = ((i32, i32), Option<Vector3<f64>>, f64);

impl Default for ClimbMemo {
    fn default() -> Self {
        Self {
            len: 0,
            entries: [((0, 0), None, 0.0); 64],
        }
    }
}

impl ClimbMemo {
    fn get(&self, key: (i32, i32)) -> Option<(Option<Vector3<f64>>, f64)> {
        self.entries[..self.len]
            .iter()
            .find(|e| e.0 == key)
            .map(|e| (e.1, e.2))
    }

    fn put(&mut self, key: (i32, i32), ray: Option<Vector3<f64>>, score: f64) {
        if let Some(e) = self.entries.get_mut(self.len) {
            *e = (key, ray, score);
            self.len += 1;
        }
    }
}

/// Scores the gate's outline at a centre, distance and yaw against one frame's edges: the
/// frame's mean darkness less its surroundings', over the probes that lie inside the
/// image (-1..1; 0 where fewer than two thirds do).
struct OutlineScorer<'a> {
    edges: &'a EdgeImage,
    camera: &'a KannalaBrandt,
    camera_pose: &'a Pose,
    heading: f64,
    outline: OutlinePoints,
    /// The world's up in the camera's frame.
    up: Vector3<f64>,
    scratch: Projected,
}

impl<'a> OutlineScorer<'a> {
    fn new(
        edges: &'a EdgeImage,
        camera: &'a KannalaBrandt,
        camera_pose: &'a Pose,
        heading: f64,
        shape: &GateShape,
    ) -> Self {
        Self {
            edges,
            camera,
            camera_pose,
            heading,
            outline: OutlinePoints::new(shape),
            up: camera_pose
                .orientation
                .inverse_transform_vector(&Vector3::z()),
            scratch: Projected::default(),
        }
    }

    /// The centre `distance` along `ray` (the camera's frame), the gate turned to `yaw`
    /// from the drone's heading; every sample point projected at once, without
    /// allocating, as a fit scores up to some hundred outlines a detection.
    fn score(&mut self, ray: Option<Vector3<f64>>, distance: f64, yaw: f64) -> f64 {
        let Some(ray) = ray else {
            return 0.0;
        };
        let centre = ray * distance;
        let world_yaw = yaw + self.heading;
        let lateral = self
            .camera_pose
            .orientation
            .inverse_transform_vector(&Vector3::new(-world_yaw.sin(), world_yaw.cos(), 0.0));
        let p = &mut self.scratch;
        p.project(self.camera, &self.outline, &centre, &lateral, &self.up);
        let (mut sum, mut inside) = (0.0f64, 0usize);
        'probes: for k in 0..PROBES {
            let mut e = [0.0; POINTS_PER_PROBE];
            for (j, e) in e.iter_mut().enumerate() {
                let i = k * POINTS_PER_PROBE + j;
                let Some(at) = self.edges.at(&Point2::new(p.u[i], p.v[i])) else {
                    continue 'probes;
                };
                *e = f64::from(at);
            }
            let dark = e[0] + e[1] + e[2];
            let bright = e[3] + e[4];
            sum += dark / 3.0 - bright / 2.0;
            inside += 1;
        }
        // An outline mostly outside the image says little.
        if inside * 3 < PROBES * 2 {
            0.0
        } else {
            sum / inside as f64
        }
    }
}

/// Fits the gate's outline to the edges around one detection. `camera` is the
/// model-input calibration, `camera_pose` the camera's pose in the world (its optical
/// frame: x right, y down, z forward) and `heading` the drone's, which turns the
/// detection's relative yaw into the gate's world yaw; gates stand upright.
pub fn fit_detection(
    edges: &EdgeImage,
    camera: &KannalaBrandt,
    camera_pose: &Pose,
    heading: f64,
    detection: &Detection,
    config: &FitConfig,
) -> Fit {
    let unchanged = |prior_score| Fit {
        detection: *detection,
        prior_score,
        score: prior_score,
        refined: false,
    };
    let mut scorer = OutlineScorer::new(edges, camera, camera_pose, heading, &config.shape);
    let mut score = |ray, distance, yaw| scorer.score(ray, distance, yaw);
    let ray_at = |u: f64, v: f64| camera.unproject(&Point2::new(u, v)).ok();
    let (u0, v0) = (detection.u as f64, detection.v as f64);
    let (d0, yaw0) = (detection.distance as f64, detection.orientation as f64);
    if !(d0 > 0.0 && d0.is_finite() && u0.is_finite() && v0.is_finite() && yaw0.is_finite()) {
        return unchanged(0.0);
    }
    let mut ray = ray_at(u0, v0);
    let prior = score(ray, d0, yaw0);
    // The centre in whole pixel steps from the network's (the sums are exact: pixel
    // coordinates are far below 2^52).
    let (mut ku, mut kv) = (0i32, 0i32);
    let centre = |ku: i32, kv: i32| (u0 + f64::from(ku), v0 + f64::from(kv));
    let (mut d, mut yaw, mut best) = (d0, yaw0, prior);
    let steps = config.distance_steps.max(2);
    let distance_at =
        |i: usize| d0 * (config.max_log_scale * (2.0 * i as f64 / (steps - 1) as f64 - 1.0)).exp();
    const YAW_STEPS: usize = 9;
    let yaw_at =
        |i: usize| yaw0 + config.max_yaw_rad * (2.0 * i as f64 / (YAW_STEPS - 1) as f64 - 1.0);
    let shift = config.max_shift_px.max(0.0);
    // Coordinate ascent within spans anchored at the network's values (so no round can
    // drift away): every distance of the span, then every yaw, then the centre climbing
    // pixel by pixel; later rounds look only near the distance and yaw they start from,
    // and a round that moves nothing ends the fit (at most three).
    let (mut di, mut yi) = (None::<usize>, YAW_STEPS / 2);
    for round in 0..3 {
        let before = (ku, kv, d, yaw);
        let (lo, hi) = match (round, di) {
            (0, _) | (_, None) => (0, steps - 1),
            (_, Some(i)) => (i.saturating_sub(2), (i + 2).min(steps - 1)),
        };
        for i in lo..=hi {
            let sc = score(ray, distance_at(i), yaw);
            if sc > best {
                (best, d, di) = (sc, distance_at(i), Some(i));
            }
        }
        // No outline near the network's centre and yaw at any distance: most detections
        // the image cannot judge end here, at a third of the search's cost.
        if round == 0 && best < 0.25 * config.min_score {
            break;
        }
        let (lo, hi) = if round == 0 {
            (0, YAW_STEPS - 1)
        } else {
            (yi.saturating_sub(1), (yi + 1).min(YAW_STEPS - 1))
        };
        for i in lo..=hi {
            let sc = score(ray, d, yaw_at(i));
            if sc > best {
                (best, yaw, yi) = (sc, yaw_at(i), i);
            }
        }
        // The climb at a fixed distance and yaw: a move keeps five of the eight
        // neighbours it had (the centre it left among them), so their rays and scores
        // are kept (in pixel steps from the network's centre) rather than computed again.
        // `best` is the score of where the climb starts.
        let mut seen = ClimbMemo::default();
        seen.put((ku, kv), ray, best);
        loop {
            let mut step = None;
            for (dx, dy) in [
                (-1, 0),
                (1, 0),
                (0, -1),
                (0, 1),
                (-1, -1),
                (1, -1),
                (-1, 1),
                (1, 1),
            ] {
                let key = (ku + dx, kv + dy);
                if f64::from(key.0.abs()) > shift || f64::from(key.1.abs()) > shift {
                    continue;
                }
                let (r, sc) = match seen.get(key) {
                    Some(known) => known,
                    None => {
                        let (cu, cv) = centre(key.0, key.1);
                        let r = ray_at(cu, cv);
                        let sc = score(r, d, yaw);
                        seen.put(key, r, sc);
                        (r, sc)
                    }
                };
                if sc > best {
                    (best, step) = (sc, Some((key, r)));
                }
            }
            let Some(((su, sv), r)) = step else {
                break;
            };
            (ku, kv, ray) = (su, sv, r);
        }
        if (ku, kv, d, yaw) == before {
            break;
        }
    }
    if best < config.min_score || best - prior < config.min_gain {
        return Fit {
            score: best,
            ..unchanged(prior)
        };
    }
    let (u, v) = centre(ku, kv);
    let mut refined = *detection;
    refined.u = u as f32;
    refined.v = v as f32;
    refined.distance = d as f32;
    refined.orientation = crate::labels::wrap_half_turn(yaw) as f32;
    Fit {
        detection: refined,
        prior_score: prior,
        score: best,
        refined: true,
    }
}

/// The pose stage's work on one frame, shared by the stage, `gatelight map` and
/// `gatelight bench stack`: each detection refined by fitting the gate's outline to the
/// frame's pencil image (with a fit configuration, and a pencil image to fit to), then
/// back-projected into the world from the drone's pose at the frame's capture.
#[derive(Debug, Clone)]
pub struct FrameObserver {
    /// The model input's camera model (the pencil image's size).
    pub camera: KannalaBrandt,
    pub extrinsics: Extrinsics,
    pub fit: Option<FitConfig>,
    edges: EdgeImage,
}

impl FrameObserver {
    pub fn new(camera: KannalaBrandt, extrinsics: Extrinsics, fit: Option<FitConfig>) -> Self {
        Self {
            camera,
            extrinsics,
            fit,
            edges: EdgeImage::default(),
        }
    }

    /// The observations of one frame's `detections` into `out` (cleared first), in their
    /// order; a detection whose centre has no ray is left out. `pencil` is the frame's
    /// pencil image, the camera model's size; without it (or without a fit
    /// configuration) the detections go as the network gave them. Each observation says
    /// whether its distance is the fit's (`fitted`). Returns the camera's pose in the
    /// world, which the map needs beside the observations.
    pub fn observe(
        &mut self,
        detections: &[Detection],
        pencil: Option<&[u8]>,
        drone: &Pose,
        out: &mut Vec<Observation>,
    ) -> Pose {
        out.clear();
        let camera_at = camera_pose(drone, &self.extrinsics);
        // The edges only for a frame with something to fit.
        let fit = match (&self.fit, pencil) {
            (Some(config), Some(pixels)) if !detections.is_empty() => {
                self.edges.update(
                    pixels,
                    self.camera.width as usize,
                    self.camera.height as usize,
                );
                Some(config)
            }
            _ => None,
        };
        for d in detections {
            let (d, fitted) = match fit {
                Some(config) => {
                    let f = fit_detection(
                        &self.edges,
                        &self.camera,
                        &camera_at,
                        drone.heading(),
                        d,
                        config,
                    );
                    (f.detection, f.refined)
                }
                None => (*d, false),
            };
            if let Some(o) = back_project(&d, &self.camera, &self.extrinsics, drone) {
                out.push(Observation { fitted, ..o });
            }
        }
        camera_at
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

    /// A camera at the origin looking along world x (optical x right = world -y, y down
    /// = world -z).
    fn camera_pose() -> Pose {
        let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        Pose {
            position: Vector3::zeros(),
            orientation: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)),
        }
    }

    /// A pencil image of an upright gate facing the camera `distance` ahead, its frame
    /// a dark band on white, as the filter draws the rendered gates.
    fn pencil_of_gate(camera: &KannalaBrandt, distance: f64, shape: &GateShape) -> Vec<u8> {
        let pose = camera_pose();
        let (w, h) = (160, 120);
        let mut image = vec![255u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let Ok(ray) = camera.unproject(&Point2::new(x as f64 + 0.5, y as f64 + 0.5)) else {
                    continue;
                };
                let d = pose.orientation * ray;
                if d.x <= 0.0 {
                    continue;
                }
                let p = d * (distance / d.x);
                let r = p.y.abs().max(p.z.abs());
                if (shape.inner_half_m..=shape.outer_half_m).contains(&r) {
                    image[y * w + x] = 40;
                }
            }
        }
        image
    }

    fn detection_at(camera: &KannalaBrandt, distance: f64, reported: f32) -> Detection {
        let px = camera
            .project(&Vector3::new(0.0, 0.0, distance))
            .expect("ahead of the camera");
        Detection {
            row: 1,
            col: 1,
            confidence: 0.9,
            u: px.x as f32,
            v: px.y as f32,
            distance: reported,
            orientation: 0.0,
        }
    }

    /// The outline's score as its definition reads, point by point through
    /// `KannalaBrandt::project`: three points on the frame and two beside it per probe.
    fn reference_score(
        edges: &EdgeImage,
        camera: &KannalaBrandt,
        pose: &Pose,
        shape: &GateShape,
        ray: Vector3<f64>,
        distance: f64,
        yaw: f64,
    ) -> f64 {
        let (inner, outer) = (shape.inner_half_m, shape.outer_half_m);
        let quarter = 0.25 * (outer - inner);
        let frame = [inner + quarter, 0.5 * (inner + outer), outer - quarter];
        let beside = [inner - quarter, outer + quarter];
        let up = pose.orientation.inverse_transform_vector(&Vector3::z());
        let lateral =
            pose.orientation
                .inverse_transform_vector(&Vector3::new(-yaw.sin(), yaw.cos(), 0.0));
        let centre = ray * distance;
        let normals = [(0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0)];
        let (mut sum, mut inside) = (0.0, 0);
        for i in 0..PROBES_PER_SIDE {
            let t = (-0.8 + 1.6 * i as f64 / (PROBES_PER_SIDE - 1) as f64) * inner;
            for n in normals {
                let base = if n.0 == 0.0 { (t, 0.0) } else { (0.0, t) };
                let at = |r: f64| {
                    let p = centre + lateral * (base.0 + n.0 * r) + up * (base.1 + n.1 * r);
                    camera
                        .project(&p)
                        .and_then(|px| edges.at(&px))
                        .map(f64::from)
                };
                let dark: Option<Vec<f64>> = frame.iter().map(|&r| at(r)).collect();
                let light: Option<Vec<f64>> = beside.iter().map(|&r| at(r)).collect();
                if let (Some(dark), Some(light)) = (dark, light) {
                    sum += dark.iter().sum::<f64>() / 3.0 - light.iter().sum::<f64>() / 2.0;
                    inside += 1;
                }
            }
        }
        if inside * 3 < 4 * PROBES_PER_SIDE * 2 {
            0.0
        } else {
            sum / inside as f64
        }
    }

    #[test]
    fn the_outline_score_is_its_definition() {
        let camera = KannalaBrandt::lab_160x120();
        let shape = GateShape::default();
        let pose = camera_pose();
        let edges = EdgeImage::from_pencil(&pencil_of_gate(&camera, 2.5, &shape), 160, 120);
        let mut scorer = OutlineScorer::new(&edges, &camera, &pose, 0.0, &shape);
        let mut scored = 0;
        // Outlines on the gate, beside it, partly outside the image and behind the camera.
        for (du, dv) in [(0.0, 0.0), (3.0, -2.0), (-40.0, 10.0), (70.0, 50.0)] {
            let px = Point2::new(80.0 + du, 60.0 + dv);
            let ray = camera.unproject(&px).expect("inside the lens");
            for distance in [0.3, 1.0, 2.2, 2.5, 3.1, 8.0] {
                for yaw in [-0.6, -0.1, 0.0, 0.35, 2.0] {
                    let want = reference_score(&edges, &camera, &pose, &shape, ray, distance, yaw);
                    let got = scorer.score(Some(ray), distance, yaw);
                    assert!(
                        (got - want).abs() < 1e-12,
                        "ray to {px}, {distance} m, yaw {yaw}: {got} against {want}"
                    );
                    scored += usize::from(want != 0.0);
                }
            }
        }
        // Most outlines lie in the image: the comparison is not of zeros.
        assert!(scored > 30, "{scored}");
        assert_eq!(scorer.score(None, 2.5, 0.0), 0.0);
    }

    #[test]
    fn a_biased_distance_is_pulled_to_where_the_outline_fits() {
        let camera = KannalaBrandt::lab_160x120();
        let config = FitConfig::default();
        for (truth, reported) in [(2.0, 2.5f32), (3.0, 2.4), (3.0, 3.75)] {
            let edges =
                EdgeImage::from_pencil(&pencil_of_gate(&camera, truth, &config.shape), 160, 120);
            let det = detection_at(&camera, truth, reported);
            let fit = fit_detection(&edges, &camera, &camera_pose(), 0.0, &det, &config);
            assert!(fit.refined, "{truth} m reported as {reported}: {fit:?}");
            let got = fit.detection.distance as f64;
            assert!(
                (got - truth).abs() < 0.05 * truth,
                "{truth} m reported as {reported}: fitted {got}"
            );
            assert!(fit.score > fit.prior_score + config.min_gain);
        }
    }

    #[test]
    fn a_frame_observer_fits_where_it_has_an_image_and_back_projects_every_detection() {
        let camera = KannalaBrandt::lab_160x120();
        let config = FitConfig::default();
        // A level drone at the origin whose camera looks ahead: the camera of `camera_pose`.
        let extrinsics = Extrinsics {
            rotation: camera_pose().orientation,
            translation: Vector3::zeros(),
        };
        let drone = Pose {
            position: Vector3::zeros(),
            orientation: UnitQuaternion::identity(),
        };
        let pencil = pencil_of_gate(&camera, 3.0, &config.shape);
        let dets = [detection_at(&camera, 3.0, 3.75)];
        let network = back_project(&dets[0], &camera, &extrinsics, &drone).unwrap();
        let mut obs = vec![];
        let mut fitting = FrameObserver::new(camera, extrinsics, Some(config));
        fitting.observe(&dets, Some(&pencil), &drone, &mut obs);
        assert_eq!(obs.len(), 1);
        assert!(
            obs[0].fitted && (obs[0].range - 3.0).abs() < 0.15,
            "{obs:?}"
        );
        // No image to fit to, or no fit: the network's distance as it came.
        fitting.observe(&dets, None, &drone, &mut obs);
        assert_eq!(obs, [network]);
        let mut plain = FrameObserver::new(camera, extrinsics, None);
        plain.observe(&dets, Some(&pencil), &drone, &mut obs);
        assert_eq!(obs, [network]);
        assert!((network.range - 3.75).abs() < 1e-6 && !network.fitted);
        plain.observe(&[], Some(&pencil), &drone, &mut obs);
        assert!(obs.is_empty());
    }

    #[test]
    fn a_distance_that_fits_stays_where_it_is() {
        let camera = KannalaBrandt::lab_160x120();
        let config = FitConfig::default();
        let edges = EdgeImage::from_pencil(&pencil_of_gate(&camera, 2.5, &config.shape), 160, 120);
        let det = detection_at(&camera, 2.5, 2.5);
        let fit = fit_detection(&edges, &camera, &camera_pose(), 0.0, &det, &config);
        assert!((fit.detection.distance - 2.5).abs() < 0.05, "{fit:?}");
        assert!((fit.detection.u - det.u).abs() <= 1.0 && (fit.detection.v - det.v).abs() <= 1.0);
    }

    #[test]
    fn a_gate_shape_needs_a_frame_around_its_opening() {
        assert_eq!(
            GateShape::from_sizes(1.5, 2.1).unwrap(),
            GateShape::default()
        );
        for (inner, outer) in [
            (2.1, 1.5),
            (0.0, 1.0),
            (1.5, f64::NAN),
            (-1.0, 2.0),
            (1.5, 1.5),
        ] {
            let e = GateShape::from_sizes(inner, outer).unwrap_err();
            assert!(e.to_string().contains("outer larger"), "{e}");
        }
    }

    #[test]
    fn the_edge_image_is_each_pixels_mean_darkness_over_its_neighbours() {
        // A seeded pencil image with odd sizes, so that the inside and the border differ.
        let (w, h) = (13, 7);
        let mut state = 0x9e37_79b9u32;
        let pencil: Vec<u8> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (state >> 24) as u8
            })
            .collect();
        let mut edges = EdgeImage::from_pencil(&pencil, w, h);
        for y in 0..h {
            for x in 0..w {
                let (mut sum, mut n) = (0.0f32, 0.0f32);
                for yy in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                    for xx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                        sum += 1.0 - pencil[yy * w + xx] as f32 / 255.0;
                        n += 1.0;
                    }
                }
                assert_eq!(edges.strength[y * w + x], sum / n, "pixel ({x}, {y})");
            }
        }
        // Buffers re-used for a frame of another size; a wrong size leaves no image.
        edges.update(&pencil[..w * 3], w, 3);
        assert_eq!(edges.strength.len(), w * 3);
        edges.update(&pencil, w, 3);
        assert!(edges.strength.is_empty());
        assert_eq!(edges.at(&Point2::new(2.0, 2.0)), None);
    }

    #[test]
    fn without_a_gate_in_the_image_the_network_stands() {
        let camera = KannalaBrandt::lab_160x120();
        let config = FitConfig::default();
        let det = detection_at(&camera, 3.0, 3.6);
        let blank = EdgeImage::from_pencil(&[255u8; 160 * 120], 160, 120);
        let fit = fit_detection(&blank, &camera, &camera_pose(), 0.0, &det, &config);
        assert!(!fit.refined);
        assert_eq!(fit.detection, det);
        // A pencil image of the wrong size gives no edges at all.
        let wrong = EdgeImage::from_pencil(&[0u8; 100], 160, 120);
        let fit = fit_detection(&wrong, &camera, &camera_pose(), 0.0, &det, &config);
        assert!(!fit.refined && fit.score == 0.0);
        // Nor does a detection with no finite distance move.
        let edges = EdgeImage::from_pencil(&pencil_of_gate(&camera, 3.0, &config.shape), 160, 120);
        for bad in [f32::NAN, f32::INFINITY, 0.0, -1.0] {
            let d = Detection {
                distance: bad,
                ..det
            };
            let fit = fit_detection(&edges, &camera, &camera_pose(), 0.0, &d, &config);
            assert!(!fit.refined, "{bad}");
        }
    }
}
