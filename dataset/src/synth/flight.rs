//! Track layouts (four gates at different heights) and the drone's flights through them.
//!
//! A layout is a closed path through the arena with the gates standing on it, their
//! openings facing along it. A clip is a few seconds of flight: racing along the path
//! (head-on and oblique views, near and far gates, gates leaving the frame) or drifting
//! and turning in place (frames with no gate, steep angles, distant gates).

use std::f64::consts::{PI, TAU};

use gatelight_vision::labels::{GatePose, Pose};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::arena::{CAGE_X, CAGE_Y};

/// The track shapes of the paper's flights plus random ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackShape {
    Circle,
    FigureEight,
    SShape,
    Random,
}

const SHAPES: [TrackShape; 4] = [
    TrackShape::Circle,
    TrackShape::FigureEight,
    TrackShape::SShape,
    TrackShape::Random,
];

/// A closed path as a dense polyline with its arc length.
#[derive(Debug, Clone)]
pub struct ClosedPath {
    points: Vec<Vector3<f64>>,
    cumulative: Vec<f64>,
}

impl ClosedPath {
    fn new(points: Vec<Vector3<f64>>) -> Self {
        let mut cumulative = Vec::with_capacity(points.len() + 1);
        let mut total = 0.0;
        cumulative.push(0.0);
        for i in 0..points.len() {
            total += (points[(i + 1) % points.len()] - points[i]).norm();
            cumulative.push(total);
        }
        Self { points, cumulative }
    }

    pub fn length(&self) -> f64 {
        *self.cumulative.last().unwrap_or(&0.0)
    }

    /// Position at arc length `s` (wrapped).
    pub fn at(&self, s: f64) -> Vector3<f64> {
        let s = s.rem_euclid(self.length());
        let i = self
            .cumulative
            .partition_point(|&c| c <= s)
            .saturating_sub(1);
        let i = i.min(self.points.len() - 1);
        let seg = self.cumulative[i + 1] - self.cumulative[i];
        let f = if seg > 0.0 {
            (s - self.cumulative[i]) / seg
        } else {
            0.0
        };
        self.points[i] * (1.0 - f) + self.points[(i + 1) % self.points.len()] * f
    }

    /// Unit tangent at arc length `s`.
    pub fn tangent(&self, s: f64) -> Vector3<f64> {
        let d = (self.at(s + 0.05) - self.at(s - 0.05)).normalize();
        if d.iter().all(|v| v.is_finite()) {
            d
        } else {
            Vector3::x()
        }
    }

    /// Signed horizontal curvature at `s` (positive turning left).
    pub fn curvature(&self, s: f64) -> f64 {
        let (a, b) = (self.tangent(s - 0.25), self.tangent(s + 0.25));
        let cross = a.x * b.y - a.y * b.x;
        cross.clamp(-1.0, 1.0).asin() / 0.5
    }
}

/// Four gates on a closed path.
#[derive(Debug, Clone)]
pub struct Layout {
    pub shape: TrackShape,
    pub gates: Vec<GatePose>,
    pub path: ClosedPath,
}

const SAMPLES: usize = 720;
const MARGIN: f64 = 1.6;

/// The least distance between two gates' centres, metres: a gate's outer size (2.1 m)
/// and room between the frames. A drawn layout with two gates nearer is drawn again
/// (about one layout in fifteen): in a hall gates stand apart, and the map relies on it.
pub const MIN_GATE_SPACING_M: f64 = 2.5;

impl Layout {
    /// A random layout whose gates stand at least [`MIN_GATE_SPACING_M`] apart.
    pub fn random(rng: &mut impl Rng) -> Self {
        loop {
            let layout = Self::draw(rng);
            if layout.min_gate_spacing() >= MIN_GATE_SPACING_M {
                return layout;
            }
        }
    }

    /// The least distance between two of its gates, metres.
    pub fn min_gate_spacing(&self) -> f64 {
        let mut least = f64::INFINITY;
        for (i, a) in self.gates.iter().enumerate() {
            for b in &self.gates[i + 1..] {
                least = least.min((a.position - b.position).norm());
            }
        }
        least
    }

    fn draw(rng: &mut impl Rng) -> Self {
        let shape = SHAPES[rng.random_range(0..SHAPES.len())];
        let heights: Vec<f64> = (0..4).map(|_| rng.random_range(1.25..2.8)).collect();
        let flat: Vec<Vector2<f64>> = match shape {
            TrackShape::Circle => {
                let (rx, ry) = (rng.random_range(3.5..7.0), rng.random_range(3.0..4.8));
                param(|t| Vector2::new(rx * t.cos(), ry * t.sin()))
            }
            TrackShape::FigureEight => {
                let (a, b) = (rng.random_range(5.5..8.0), rng.random_range(3.5..4.8));
                param(|t| Vector2::new(a * t.sin(), b * (2.0 * t).sin()))
            }
            TrackShape::SShape => {
                let (a, b, c) = (
                    rng.random_range(5.5..8.0),
                    rng.random_range(2.5..3.5),
                    rng.random_range(0.8..1.4),
                );
                param(|t| Vector2::new(a * t.cos(), b * t.sin() + c * (3.0 * t).sin()))
            }
            TrackShape::Random => random_loop(rng),
        };
        // Rotate and shift as a whole, then squeeze into the cage.
        let rot = rng.random_range(0.0..TAU);
        let (c, s) = (rot.cos(), rot.sin());
        let mut flat: Vec<Vector2<f64>> = flat
            .iter()
            .map(|p| Vector2::new(c * p.x - s * p.y, s * p.x + c * p.y))
            .collect();
        fit_into_cage(&mut flat);
        // Gates at four spread-out parameters; height varies smoothly between them.
        let start = rng.random_range(0..SAMPLES);
        let at: Vec<usize> = (0..4)
            .map(|k| (start + k * SAMPLES / 4 + rng.random_range(0..SAMPLES / 16)) % SAMPLES)
            .collect();
        let points: Vec<Vector3<f64>> = (0..SAMPLES)
            .map(|i| Vector3::new(flat[i].x, flat[i].y, periodic_height(i, &at, &heights)))
            .collect();
        let path = ClosedPath::new(points);
        let gates = at
            .iter()
            .enumerate()
            .map(|(id, &i)| {
                let s = path.cumulative[i];
                let t = path.tangent(s);
                GatePose {
                    id: id as u32,
                    position: path.at(s),
                    yaw: t.y.atan2(t.x),
                }
            })
            .collect();
        Self { shape, gates, path }
    }
}

fn param(f: impl Fn(f64) -> Vector2<f64>) -> Vec<Vector2<f64>> {
    (0..SAMPLES)
        .map(|i| f(TAU * i as f64 / SAMPLES as f64))
        .collect()
}

/// Four random points around the centre, joined by a closed Catmull–Rom spline.
fn random_loop(rng: &mut impl Rng) -> Vec<Vector2<f64>> {
    let base = rng.random_range(0.0..TAU);
    let ctrl: Vec<Vector2<f64>> = (0..4)
        .map(|k| {
            let a = base + k as f64 * PI / 2.0 + rng.random_range(-0.5..0.5);
            let r = rng.random_range(3.5..7.0);
            Vector2::new(r * a.cos(), r * a.sin() * 0.7)
        })
        .collect();
    let per = SAMPLES / 4;
    (0..SAMPLES)
        .map(|i| {
            let k = i / per;
            let f = (i % per) as f64 / per as f64;
            let p = |j: isize| ctrl[(k as isize + j).rem_euclid(4) as usize];
            let (p0, p1, p2, p3) = (p(-1), p(0), p(1), p(2));
            let (f2, f3) = (f * f, f * f * f);
            (p1 * 2.0
                + (p2 - p0) * f
                + (p0 * 2.0 - p1 * 5.0 + p2 * 4.0 - p3) * f2
                + (p1 * 3.0 - p0 - p2 * 3.0 + p3) * f3)
                * 0.5
        })
        .collect()
}

fn fit_into_cage(points: &mut [Vector2<f64>]) {
    let (mut lo, mut hi) = (
        Vector2::repeat(f64::INFINITY),
        Vector2::repeat(f64::NEG_INFINITY),
    );
    for p in points.iter() {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let centre = (lo + hi) / 2.0;
    let half = (hi - lo) / 2.0;
    let limit = Vector2::new(CAGE_X as f64 - MARGIN, CAGE_Y as f64 - MARGIN);
    let scale = (limit.x / half.x).min(limit.y / half.y).min(1.0);
    for p in points.iter_mut() {
        *p = (*p - centre) * scale;
    }
}

/// Height along the path: cosine blends between the gates' heights.
fn periodic_height(i: usize, at: &[usize], heights: &[f64]) -> f64 {
    let mut order: Vec<(usize, f64)> = at.iter().copied().zip(heights.iter().copied()).collect();
    order.sort_by_key(|(a, _)| *a);
    let n = order.len();
    for k in 0..n {
        let (a, ha) = order[k];
        let (b, hb) = order[(k + 1) % n];
        let span = (b + SAMPLES - a) % SAMPLES;
        let off = (i + SAMPLES - a) % SAMPLES;
        if off < span.max(1) {
            let f = off as f64 / span as f64;
            let w = 0.5 - 0.5 * (PI * f).cos();
            return ha * (1.0 - w) + hb * w;
        }
    }
    heights[0]
}

/// A few seconds of flight.
#[derive(Debug, Clone)]
pub enum Clip {
    /// Racing along the layout's path.
    Race {
        start: f64,
        speed: f64,
        lateral: Wobble,
        vertical: Wobble,
        heading: Wobble,
        heading_offset: f64,
    },
    /// Drifting and turning inside the cage.
    Drift {
        start: Vector3<f64>,
        velocity: Vector3<f64>,
        heading: f64,
        turn_rate: f64,
        tilt: Wobble,
    },
}

/// The slowest racing clip, m/s.
pub const MIN_RACE_SPEED_M_S: f64 = 1.2;

/// A smooth random offset `amplitude * sin(rate * t + phase)`.
#[derive(Debug, Clone, Copy)]
pub struct Wobble {
    amplitude: f64,
    rate: f64,
    phase: f64,
}

impl Wobble {
    fn random(rng: &mut impl Rng, max_amplitude: f64) -> Self {
        Self {
            amplitude: rng.random_range(0.0..max_amplitude),
            rate: rng.random_range(0.3..2.0),
            phase: rng.random_range(0.0..TAU),
        }
    }

    fn at(&self, t: f64) -> f64 {
        self.amplitude * (self.rate * t + self.phase).sin()
    }
}

impl Clip {
    /// Racing with probability `race_share` (at 1.2 m/s to `max_speed`), else drifting.
    pub fn random(rng: &mut impl Rng, layout: &Layout, race_share: f64, max_speed: f64) -> Self {
        if rng.random_bool(race_share) {
            Clip::Race {
                start: rng.random_range(0.0..layout.path.length()),
                speed: rng.random_range(MIN_RACE_SPEED_M_S..max_speed),
                lateral: Wobble::random(rng, 0.7),
                vertical: Wobble::random(rng, 0.35),
                heading: Wobble::random(rng, 0.45),
                heading_offset: rng.random_range(-0.25..0.25),
            }
        } else {
            Clip::Drift {
                start: Vector3::new(
                    rng.random_range(-(CAGE_X as f64) + 1.0..CAGE_X as f64 - 1.0),
                    rng.random_range(-(CAGE_Y as f64) + 1.0..CAGE_Y as f64 - 1.0),
                    rng.random_range(0.8..2.8),
                ),
                velocity: Vector3::new(
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-0.1..0.1),
                ),
                heading: rng.random_range(-PI..PI),
                turn_rate: rng.random_range(-0.9..0.9),
                tilt: Wobble::random(rng, 0.15),
            }
        }
    }

    /// The drone's pose `t` seconds into the clip.
    pub fn pose_at(&self, layout: &Layout, t: f64) -> Pose {
        match *self {
            Clip::Race {
                start,
                speed,
                lateral,
                vertical,
                heading,
                heading_offset,
            } => {
                let s = start + speed * t;
                let tan = layout.path.tangent(s);
                let side = Vector3::new(-tan.y, tan.x, 0.0).normalize();
                let mut position = layout.path.at(s) + side * lateral.at(t);
                position.z += vertical.at(t);
                let yaw = tan.y.atan2(tan.x) + heading_offset + heading.at(t);
                // Nose down to fly forward; bank into the turn.
                let pitch_down = 0.04 + 0.035 * speed;
                let roll = (speed * speed * layout.path.curvature(s) / 9.81)
                    .atan()
                    .clamp(-0.6, 0.6);
                Pose {
                    position: clamp_to_cage(position),
                    orientation: attitude(yaw, pitch_down, roll),
                }
            }
            Clip::Drift {
                start,
                velocity,
                heading,
                turn_rate,
                tilt,
            } => Pose {
                position: clamp_to_cage(start + velocity * t),
                orientation: attitude(
                    heading + turn_rate * t,
                    0.03 + tilt.at(t),
                    tilt.at(1.7 * t + 1.0),
                ),
            },
        }
    }
}

fn clamp_to_cage(p: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(
        p.x.clamp(-(CAGE_X as f64) + 0.3, CAGE_X as f64 - 0.3),
        p.y.clamp(-(CAGE_Y as f64) + 0.3, CAGE_Y as f64 - 0.3),
        p.z.clamp(0.3, 4.5),
    )
}

/// Yaw about world z, then nose-down pitch, then roll about the body x axis.
fn attitude(yaw: f64, pitch_down: f64, roll: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch_down)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -roll)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn layouts_fit_the_cage_and_face_along_the_path() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        // About one draw in fifteen has two gates nearer than the spacing.
        for _ in 0..200 {
            let l = Layout::random(&mut rng);
            assert_eq!(l.gates.len(), 4);
            for g in &l.gates {
                assert!(g.position.x.abs() < CAGE_X as f64 && g.position.y.abs() < CAGE_Y as f64);
                assert!((1.2..2.85).contains(&g.position.z), "{}", g.position.z);
            }
            assert!(
                l.min_gate_spacing() >= MIN_GATE_SPACING_M,
                "gates {} m apart in {:?}",
                l.min_gate_spacing(),
                l.shape
            );
        }
    }

    #[test]
    fn racing_passes_through_gates() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let l = Layout::random(&mut rng);
        let clip = Clip::Race {
            start: 0.0,
            speed: 2.0,
            lateral: Wobble {
                amplitude: 0.0,
                rate: 1.0,
                phase: 0.0,
            },
            vertical: Wobble {
                amplitude: 0.0,
                rate: 1.0,
                phase: 0.0,
            },
            heading: Wobble {
                amplitude: 0.0,
                rate: 1.0,
                phase: 0.0,
            },
            heading_offset: 0.0,
        };
        let n = (l.path.length() / 2.0 / 0.02) as usize;
        for g in &l.gates {
            let closest = (0..n)
                .map(|i| (clip.pose_at(&l, i as f64 * 0.02).position - g.position).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(closest < 0.1, "path misses gate {} by {closest} m", g.id);
        }
    }

    #[test]
    fn attitude_keeps_heading() {
        let q = attitude(0.7, 0.2, 0.1);
        let p = Pose {
            position: Vector3::zeros(),
            orientation: q,
        };
        assert!((p.heading() - 0.7).abs() < 1e-9);
        // Nose down: the body x axis points below the horizon.
        assert!((q * Vector3::x()).z < 0.0);
    }
}
