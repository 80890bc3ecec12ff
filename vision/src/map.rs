//! From detections to a map: back-projection of a detection into the world (the inverse
//! of the labelling in [`crate::labels`]) and a gate map that associates observations
//! with gates and filters them over time.

use nalgebra::{Matrix3, Matrix3x6, Matrix6, Point2, Vector3, Vector6};

use crate::camera::{Extrinsics, KannalaBrandt};
use crate::grid::Detection;
use crate::labels::{Pose, camera_pose, world_to_camera, wrap_half_turn};

/// A detection in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub position: Vector3<f64>,
    /// World yaw of the gate's normal, modulo a half turn (a gate looks the same from
    /// both sides).
    pub yaw: f64,
    pub confidence: f32,
    /// Distance from the camera, metres (the map trusts near gates more).
    pub range: f64,
    /// Where the camera was: with `position` it gives the ray, along which the network's
    /// distance is far less certain than its bearing across it.
    pub camera: Vector3<f64>,
    /// Its distance is the gate outline's fitted to the image (`crate::gate_fit`), not the
    /// network's: free of the network's bias to this gate.
    pub fitted: bool,
}

impl Observation {
    /// The measurement's covariance: `sigma_range_m` along the ray, the bearing error
    /// times the range across it.
    pub fn covariance(&self, config: &MapConfig) -> Matrix3<f64> {
        let ray = self.position - self.camera;
        let along = if ray.norm() > 1e-9 {
            ray.normalize()
        } else {
            Vector3::z()
        };
        let outer = along * along.transpose();
        let range = self.range.max(0.5);
        let s_along = config.sigma_range_m + config.sigma_range_per_m * range;
        let s_across = config.sigma_bearing_rad * range;
        outer * s_along.powi(2) + (Matrix3::identity() - outer) * s_across.powi(2)
    }
}

/// Back-projects a detection: the ray through its pixel (in `camera`, the model-input
/// calibration), `distance` along it, then through the extrinsics and the drone pose.
/// `None` when the pixel has no ray (outside the lens model).
pub fn back_project(
    detection: &Detection,
    camera: &KannalaBrandt,
    extrinsics: &Extrinsics,
    drone: &Pose,
) -> Option<Observation> {
    let ray = camera
        .unproject(&Point2::new(detection.u as f64, detection.v as f64))
        .ok()?;
    let distance = detection.distance as f64;
    let cam = camera_pose(drone, extrinsics);
    let position = cam.orientation * (ray * distance) + cam.position;
    Some(Observation {
        position,
        yaw: wrap_half_turn(detection.orientation as f64 + drone.heading()),
        confidence: detection.confidence,
        range: distance,
        camera: cam.position,
        fitted: false,
    })
}

/// One viewpoint's evidence about a gate: the observations of consecutive frames whose
/// camera stayed within `view_spacing_m` of where the view began, averaged. Detections
/// of one gate from nearly one place share most of their error (the network sees nearly
/// the same picture), so a view, not a frame, is the unit of independent evidence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Where the view began (a new view starts once the camera is `view_spacing_m` away).
    pub anchor: Vector3<f64>,
    /// Mean camera position and mean observed gate position.
    pub camera: Vector3<f64>,
    pub position: Vector3<f64>,
    /// Sum of (cos 2 yaw, sin 2 yaw): yaw modulo a half turn, averaged on the circle.
    pub yaw_sum: [f64; 2],
    pub count: u32,
    /// Robust weight of the view in the gate's last estimate (1: consistent with it).
    pub weight: f64,
    /// Of detections beyond `max_range_m`: a bearing only (their distance is too poor to
    /// use), so no distance bias either.
    pub far: bool,
    /// Of fitted distances (`Observation::fitted`): no network bias.
    pub fitted: bool,
}

impl View {
    fn new(o: &Observation, far: bool, fitted: bool) -> Self {
        let (s, c) = (2.0 * o.yaw).sin_cos();
        Self {
            anchor: o.camera,
            camera: o.camera,
            position: o.position,
            yaw_sum: if far { [0.0, 0.0] } else { [c, s] },
            count: 1,
            weight: 1.0,
            far,
            fitted,
        }
    }

    fn add(&mut self, o: &Observation) {
        let n = self.count as f64;
        self.camera = (self.camera * n + o.camera) / (n + 1.0);
        self.position = (self.position * n + o.position) / (n + 1.0);
        if !self.far {
            let (s, c) = (2.0 * o.yaw).sin_cos();
            self.yaw_sum[0] += c;
            self.yaw_sum[1] += s;
        }
        self.count += 1;
    }

    /// The unit ray from the view's camera to its observed position.
    fn ray(&self) -> Vector3<f64> {
        let ray = self.position - self.camera;
        if ray.norm() > 1e-9 {
            ray.normalize()
        } else {
            Vector3::z()
        }
    }

    /// The view's information about the gate (inverse covariance, per m²) if the gate is
    /// at `at`: the bearing's error grows with the range, which is taken from `at` (the
    /// estimate) rather than from the network's distance; along the ray the distance
    /// noise. `count` frames count as `count / (1 + (count - 1) rho)` independent ones
    /// (`view_correlation` = rho), so a long view weighs at most `1 / rho` frames.
    fn information(&self, at: &Vector3<f64>, config: &MapConfig) -> Matrix3<f64> {
        let along = self.ray();
        let outer = along * along.transpose();
        let range = along.dot(&(at - self.camera)).max(0.5);
        let s_along = if self.far {
            FAR_SIGMA_RANGE_M
        } else {
            config.sigma_range_m + config.sigma_range_per_m * (self.position - self.camera).norm()
        };
        let s_across = config.sigma_bearing_rad * range;
        let n = self.count as f64;
        let frames = n / (1.0 + (n - 1.0) * config.view_correlation);
        (outer / s_along.powi(2) + (Matrix3::identity() - outer) / s_across.powi(2)) * frames
    }
}

/// A gate of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct MappedGate {
    pub id: u32,
    pub position: Vector3<f64>,
    pub yaw: f64,
    /// Covariance of the position, m²: the inverse of its views' information, with the
    /// distance bias the views share considered (what the map publishes).
    pub covariance: Matrix3<f64>,
    /// ... and without it: how well the views agree, what association gates with.
    pub fit_covariance: Matrix3<f64>,
    /// Variance of the yaw, rad².
    pub yaw_variance: f64,
    /// The network's distance to this gate less the true one, metres, as the fitted
    /// views measure it (0 where none are, or `bias_from_fits` is off).
    pub range_bias: f64,
    /// The network's shared offset across the rays, metres along each ray's horizontal
    /// and vertical axis, as the fitted views measure it (0 where none are, or
    /// `lateral_from_fits` is off).
    pub lateral_bias: [f64; 2],
    pub observations: u32,
    /// The map update (frame) that last observed it.
    pub last_seen: u64,
    /// Bit i: observed i frames ago (the last 64 frames).
    pub recent: u64,
    /// Once observed in `confirm_observations` of `confirm_window_frames` frames: seen as
    /// a gate in view is, waiting (up to `candidate_frames`) for the views from elsewhere
    /// that confirm it.
    pub dense: bool,
    /// Confirmed once, confirmed until it loses its support.
    pub confirmed: bool,
    /// Frames in a row in which the camera looked at it from within the range window
    /// and nothing was observed of it.
    pub unseen_in_view: u32,
    /// Its views, oldest first (at most `max_views`).
    pub views: Vec<View>,
}

impl MappedGate {
    /// Seen often enough, and from far enough apart, to be believed.
    pub fn is_confirmed(&self) -> bool {
        self.confirmed
    }

    /// Observations in the last `frames` frames (at most 64).
    fn observed_within(&self, frames: u32) -> u32 {
        let window = if frames >= 64 {
            u64::MAX
        } else {
            (1u64 << frames) - 1
        };
        (self.recent & window).count_ones()
    }

    /// The largest distance between the cameras of two views consistent with the
    /// estimate: how far apart the gate was seen from.
    pub fn baseline_m(&self) -> f64 {
        let inliers: Vec<&View> = self
            .views
            .iter()
            .filter(|v| !v.far && v.weight >= 1.0)
            .collect();
        let mut best: f64 = 0.0;
        for (i, a) in inliers.iter().enumerate() {
            for b in &inliers[i + 1..] {
                best = best.max((a.camera - b.camera).norm());
            }
        }
        best
    }

    /// Variances of x, y, z (m²) and yaw (rad²), as the map message carries them.
    pub fn variances(&self) -> [f64; 4] {
        let c = &self.covariance;
        [c[(0, 0)], c[(1, 1)], c[(2, 2)], self.yaw_variance]
    }

    /// Adds an observation to the newest view of its kind (near or far, fitted or the
    /// network's distance), or starts a view once the camera has moved `view_spacing_m`
    /// from where that began. A far one either only counts (towards confirmation, and
    /// keeping a tentative gate) or only adds its bearing (to a confirmed gate).
    fn add_observation(&mut self, o: &Observation, frame: u64, far: Far, config: &MapConfig) {
        let kind = far != Far::Near;
        let trusted = config
            .fit_trust
            .trusts(o.range, (self.position - o.camera).norm());
        let fitted = config.bias_from_fits && o.fitted && !kind && trusted;
        let bearing = matches!(far, Far::Near | Far::Bearing);
        if bearing {
            let newest = self
                .views
                .iter_mut()
                .rev()
                .find(|v| v.far == kind && v.fitted == fitted);
            match newest {
                Some(v) if (o.camera - v.anchor).norm() < config.view_spacing_m => v.add(o),
                _ => {
                    if self.views.len() >= config.max_views {
                        self.views.remove(0);
                    }
                    self.views.push(View::new(o, kind, fitted));
                }
            }
        }
        match far {
            Far::Near | Far::Counted => {
                self.observations += 1;
                self.last_seen = frame;
                self.recent |= 1;
            }
            Far::Kept => self.last_seen = frame,
            Far::Bearing => {}
        }
        if far == Far::Near {
            self.unseen_in_view = 0;
        }
        if bearing {
            self.estimate(config);
            self.relearn_if_moved(config);
        }
        if self.observed_within(config.confirm_window_frames) >= config.confirm_observations {
            self.dense = true;
        }
        // A confirmed gate stays confirmed: no baseline to compute for it.
        if !self.confirmed
            && self.dense
            && self.baseline_m() >= config.confirm_baseline_m
            && config.gate_height_m.contains(self.position.z)
        {
            self.confirmed = true;
        }
    }

    /// A gate moved: its newest `moved_views` near views all disagree with the estimate
    /// (each an outlier) and agree with one another (none an outlier of their own
    /// estimate). The other views are dropped, so the gate is re-learnt where it now
    /// stands.
    fn relearn_if_moved(&mut self, config: &MapConfig) {
        let moved = config.moved_views;
        let near: Vec<usize> = (0..self.views.len())
            .filter(|&i| !self.views[i].far)
            .collect();
        if moved == 0 || near.len() <= moved {
            return;
        }
        let newest = &near[near.len() - moved..];
        if newest.iter().any(|&i| self.views[i].weight >= 1.0) {
            return;
        }
        let mut relearnt = self.clone();
        relearnt.views = newest.iter().map(|&i| self.views[i]).collect();
        relearnt.estimate(config);
        if relearnt.views.iter().all(|v| v.weight >= 1.0) {
            self.views = relearnt.views;
            self.position = relearnt.position;
            self.covariance = relearnt.covariance;
            self.fit_covariance = relearnt.fit_covariance;
            self.yaw = relearnt.yaw;
            self.yaw_variance = relearnt.yaw_variance;
            self.range_bias = relearnt.range_bias;
            self.lateral_bias = relearnt.lateral_bias;
        }
    }

    /// The position that best fits every view (iteratively reweighted least squares with
    /// Huber weights, so that a view far from the others, such as a false detection
    /// that fell near the gate, pulls little), its covariance, and the yaw. Where some
    /// views have fitted outlines (`View::fitted`, free of the network's bias to this
    /// gate), the network's errors that every frame of the gate shares are unknowns
    /// beside the position, each with its prior: the bias of its distance
    /// (`bias_from_fits`, `sigma_range_bias_m`) and its offset across the rays, along
    /// each ray's horizontal and vertical axis (`lateral_from_fits`,
    /// `sigma_lateral_bias_m`). The fitted views measure them where the network's own
    /// views cannot tell them from the position.
    fn estimate(&mut self, config: &MapConfig) {
        let fits = self.views.iter().any(|v| v.fitted && !v.far);
        let anchored = config.bias_from_fits && config.sigma_range_bias_m > 0.0 && fits;
        let lateral_estimated =
            config.lateral_from_fits && config.sigma_lateral_bias_m > 0.0 && fits;
        // The views each unknown beyond the position enters: the range bias the
        // network's near views, the offsets every view of the network's (near or far).
        let jacobian = |v: &View, d: &Vector3<f64>| {
            let mut j = Matrix3x6::zeros();
            j.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&Matrix3::identity());
            if anchored && !v.far && !v.fitted {
                j.set_column(3, d);
            }
            if lateral_estimated && !v.fitted {
                let [h, w] = across_axes(d);
                j.set_column(4, &h);
                j.set_column(5, &w);
            }
            j
        };
        // Least squares first (every weight 1), the ranges from the views' own positions,
        // then Huber's weights from each estimate in turn.
        let mut theta = Vector6::zeros();
        let mean = self.views.iter().map(|v| v.position).sum::<Vector3<f64>>()
            / self.views.len().max(1) as f64;
        theta.fixed_rows_mut::<3>(0).copy_from(&mean);
        let mut fit = None;
        for iteration in 0..ROBUST_ITERATIONS {
            let before = theta;
            let x: Vector3<f64> = theta.fixed_rows::<3>(0).into_owned();
            let (mut n, mut rhs) = (Matrix6::zeros(), Vector6::zeros());
            let mut towards_bias = Vector3::zeros();
            // How the normal equations' right side moves with a shared offset along each
            // of the two axes across the rays, of the views whose offset is not an
            // unknown: every view, or where it is estimated, the fitted ones.
            let mut towards_lateral = [Vector6::zeros(); 2];
            for v in &mut self.views {
                let a = v.information(&x, config);
                let d = v.ray();
                let j = jacobian(v, &d);
                let e = j * theta - v.position;
                let r = (e.transpose() * a * e)[(0, 0)].max(0.0).sqrt();
                v.weight = if iteration == 0 || r <= HUBER_K {
                    1.0
                } else {
                    HUBER_K / r
                };
                let aw = a * v.weight;
                let jta = j.transpose() * aw;
                n += jta * j;
                rhs += jta * v.position;
                if !v.far {
                    towards_bias += aw * d;
                }
                if !lateral_estimated || v.fitted {
                    for (t, u) in towards_lateral.iter_mut().zip(across_axes(&d)) {
                        *t += jta * u;
                    }
                }
            }
            // The priors; an unknown not estimated stays 0.
            n[(3, 3)] += if anchored {
                config.sigma_range_bias_m.powi(-2)
            } else {
                1.0
            };
            for k in 4..6 {
                n[(k, k)] += if lateral_estimated {
                    config.sigma_lateral_bias_m.powi(-2)
                } else {
                    1.0
                };
            }
            let Some(p) = n.try_inverse() else {
                break;
            };
            theta = p * rhs;
            let marginal: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
            let lateral = towards_lateral.map(|t| (p * t).fixed_rows::<3>(0).into_owned());
            fit = Some((marginal, towards_bias, lateral));
            if iteration > 0 && (theta - before).fixed_rows::<3>(0).norm() < 1e-4 {
                break;
            }
        }
        let Some((p, towards_bias, lateral)) = fit.filter(|_| theta.iter().all(|v| v.is_finite()))
        else {
            return;
        };
        self.position = theta.fixed_rows::<3>(0).into_owned();
        self.range_bias = theta[3];
        self.lateral_bias = [theta[4], theta[5]];
        self.fit_covariance = (p + p.transpose()) * 0.5;
        // The shared offset across the rays that no unknown takes, considered (Schmidt)
        // as the range bias is below: S_u = P sum(J^T A u) is the position's sensitivity
        // to an offset along the across-ray axis u of every such view. From one direction
        // S_u is u itself and the offset passes whole into the position; from opposite
        // sides it cancels.
        let shared = lateral
            .iter()
            .map(|s| s * s.transpose())
            .sum::<Matrix3<f64>>()
            * config.sigma_lateral_bias_m.powi(2);
        if anchored {
            // The bias estimated: its uncertainty is in the marginal already.
            self.covariance = self.fit_covariance + shared;
        } else {
            // The network's distance to one gate is off by much the same in every frame
            // (it sees the same gate), which no number of views from one direction
            // averages out: without fitted views the bias is not estimated (from one
            // direction of approach an estimate is the bearings' noise magnified) but
            // considered (Schmidt): P + S sigma_b^2 S^T, with S = P sum(A d) the
            // position's sensitivity to a bias along every near ray.
            let sensitivity = p * towards_bias;
            let c = p
                + sensitivity * sensitivity.transpose() * config.sigma_range_bias_m.powi(2)
                + shared;
            self.covariance = (c + c.transpose()) * 0.5;
        }
        let (mut c, mut s, mut w) = (0.0, 0.0, 0.0);
        for v in &self.views {
            let n = v.yaw_sum[0].hypot(v.yaw_sum[1]);
            if n > 1e-12 {
                c += v.weight * v.yaw_sum[0] / n;
                s += v.weight * v.yaw_sum[1] / n;
                w += v.weight;
            }
        }
        if w > 0.0 {
            self.yaw = wrap_half_turn(s.atan2(c) / 2.0);
            self.yaw_variance = config.sigma_yaw_rad.powi(2) / w;
        }
    }
}

/// The two unit axes across a ray: horizontal, and the one perpendicular to both (for a
/// vertical ray, x and y).
fn across_axes(ray: &Vector3<f64>) -> [Vector3<f64>; 2] {
    let horizontal = ray.cross(&Vector3::z());
    let h = if horizontal.norm() > 1e-9 {
        horizontal.normalize()
    } else {
        Vector3::x()
    };
    [h, ray.cross(&h)]
}

/// Views farther than this (in standard deviations of their own noise) from the estimate
/// weigh less the farther they are (Huber).
const HUBER_K: f64 = 2.0;
const ROBUST_ITERATIONS: usize = 10;
/// Along the ray of a far detection, metres: its bearing is as good as a near one's, its
/// distance is not (docs/MAP.md).
const FAR_SIGMA_RANGE_M: f64 = 3.0;

/// Fitted distances count as free of the network's bias up to this range, metres: within
/// 3 m the fit's error is 0.14 to 0.36 m, beyond it no better than the network's
/// (docs/MAP.md, "The gate's size as a range cue").
const FIT_TRUSTED_RANGE_M: f64 = 3.0;

/// Which distance decides that a fitted detection is near enough to be trusted
/// (within `FIT_TRUSTED_RANGE_M`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FitTrust {
    /// The fit's own distance: keeps, near the window's edge, the fits that came out
    /// short and drops those that came out long, so the trusted fits lean short.
    Own,
    /// The gate's distance in the map, which does not depend on the fit's error.
    Map,
    /// Both: near the edge a fit far off either way is dropped, so the trusted fits
    /// lean neither way and scatter less.
    Both,
}

impl FitTrust {
    /// Whether a fit that says `own_m`, of a gate the map has `map_m` away, is trusted.
    pub fn trusts(self, own_m: f64, map_m: f64) -> bool {
        let range = match self {
            FitTrust::Own => own_m,
            FitTrust::Map => map_m,
            FitTrust::Both => own_m.max(map_m),
        };
        range <= FIT_TRUSTED_RANGE_M
    }
}

impl std::fmt::Display for FitTrust {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            FitTrust::Own => "own",
            FitTrust::Map => "map",
            FitTrust::Both => "both",
        })
    }
}

/// A `FitTrust` named by anything but `own`, `map` or `both`.
#[derive(Debug, thiserror::Error)]
#[error("`{0}` is not a fit trust: say own, map or both")]
pub struct FitTrustError(String);

impl std::str::FromStr for FitTrust {
    type Err = FitTrustError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "own" => Ok(FitTrust::Own),
            "map" => Ok(FitTrust::Map),
            "both" => Ok(FitTrust::Both),
            _ => Err(FitTrustError(s.to_string())),
        }
    }
}

/// How an observation serves a gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Far {
    /// Within the range window: a view, and a count.
    Near,
    /// Beyond it, of a tentative gate: a count only (its position too poor to use) ...
    Counted,
    /// ... or without `far_counts`, only a sign that the gate is still there: it keeps
    /// the gate from being forgotten, and counts towards nothing.
    Kept,
    /// Beyond it, of a confirmed gate, with `far_bearings`: its bearing only.
    Bearing,
}

/// The range of heights, metres, that a gate's centre may have.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeightRange {
    pub min: f64,
    pub max: f64,
}

impl HeightRange {
    pub fn contains(&self, z: f64) -> bool {
        (self.min..=self.max).contains(&z)
    }
}

/// How the map weighs, associates and keeps observations.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// An observation is associated only with a gate within this distance, metres, and
    /// one that no gate takes starts a new gate only if it is farther than this from
    /// every gate not seen in the same frame ...
    pub gating_m: f64,
    /// ... and farther than this from every gate seen in it (nearer, it is a second
    /// detection of that gate: neighbouring cells fire on one gate; two gates stand at
    /// least their outer size apart).
    pub same_gate_m: f64,
    /// ... and one whose Mahalanobis distance to the gate (its covariance plus the
    /// observation's) is above this is not associated with it (chi-square, 3 degrees of
    /// freedom: 11.3 is the 99 % quantile).
    pub gating_chi2: f64,
    /// Standard deviation of the distance along the ray: a constant and a part per metre.
    pub sigma_range_m: f64,
    pub sigma_range_per_m: f64,
    /// Standard deviation of the bias of the network's distance to one gate, metres: the
    /// part of a detection's distance error that every frame of that gate shares.
    pub sigma_range_bias_m: f64,
    /// Estimate that bias where the gate has views with fitted distances (which do not
    /// share it), rather than only considering it in the covariance.
    pub bias_from_fits: bool,
    /// Which distance must be within 3 m for a fit to count as free of the bias: its
    /// own, the gate's in the map, or both (docs/MAP.md, "Estimation").
    pub fit_trust: FitTrust,
    /// Standard deviation of the offset across the ray, metres at the gate, that every
    /// detection of one gate shares (the network marks one gate's centre off the same way
    /// in every frame): considered in the published covariance, so a gate seen from one
    /// direction keeps it however many views it has ...
    pub sigma_lateral_bias_m: f64,
    /// ... and, where the gate has views with fitted outlines (which do not share it),
    /// estimated from them as the distance bias is.
    pub lateral_from_fits: bool,
    /// Standard deviation of the bearing, radians.
    pub sigma_bearing_rad: f64,
    pub sigma_yaw_rad: f64,
    /// Observations below this confidence are ignored.
    pub min_confidence: f32,
    /// Observations nearer or farther than these are ignored, metres ...
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// ... except that up to this far they keep a tentative gate whose estimate their
    /// ray passes from being forgotten (0: none; a gate in view whose distance the
    /// network puts beyond the window for a stretch of frames) ...
    pub far_range_m: f64,
    /// ... and add their bearing to a confirmed gate's estimate ...
    pub far_bearings: bool,
    /// Whether those far detections also count towards the tentative gate's confirmation.
    pub far_counts: bool,
    /// A new view of a gate starts once the camera is this far from where the gate's
    /// newest view began, metres.
    pub view_spacing_m: f64,
    /// Correlation of the errors of one view's frames: a view of n frames weighs
    /// n / (1 + (n - 1) rho) frames.
    pub view_correlation: f64,
    /// The newest views a gate keeps: older evidence makes way, which bounds the work of
    /// an estimate (a moved gate is re-learnt by `moved_views`, not by this).
    pub max_views: usize,
    /// A gate is confirmed, and published, once it has this many observations ...
    pub confirm_observations: u32,
    /// ... within this many frames (at most 64): a gate in view is detected in most
    /// frames, scattered false detections fall near one spot in few of them ...
    pub confirm_window_frames: u32,
    /// ... from views whose cameras lie at least this far apart, metres (a false
    /// detection consistent over the frames of one viewpoint is rarely consistent across
    /// viewpoints) ...
    pub confirm_baseline_m: f64,
    /// ... and with its centre at a height within this range (gates stand on the floor).
    pub gate_height_m: HeightRange,
    /// A gate not yet confirmed is forgotten after this many frames without an
    /// observation (a false detection rarely repeats in the same place) ...
    pub tentative_frames: u64,
    /// ... or, once seen in most frames of a window (`MappedGate::dense`), after this many:
    /// a gate seen densely from one stretch of the flight (a slow start, a turn) waits
    /// for the next pass to see it from elsewhere.
    pub candidate_frames: u64,
    /// A gate, confirmed or not, loses its support and is dropped after this many frames
    /// in a row in which the camera looked at it from within `visible_range_m` and
    /// within `visible_half_angle_rad` of its axis and nothing was observed of it (the
    /// gate was moved, or was never there); 0 never drops one.
    pub lost_after_frames: u32,
    pub visible_range_m: f64,
    pub visible_half_angle_rad: f64,
    /// A gate whose newest this many views all disagree with its estimate, and agree with
    /// one another, has moved and is re-learnt from them (0: never).
    pub moved_views: usize,
    /// Two confirmed gates nearer than this are one gate seen twice, metres (real gates
    /// stand at least their outer size apart).
    pub merge_m: f64,
    /// The track's number of gates where the team knows it (0: unknown): the map never
    /// publishes more.
    pub gate_count: usize,
    pub max_gates: usize,
}

/// The noise figures and the range window are the Offline detector's, measured against
/// the truth on six 30 s flights (docs/RESULTS.md, "The stack's gate map"): along the
/// ray 0.5 to 0.7 m at every range (here split into 0.5 m that changes from frame to
/// frame and 0.5 m that one gate's frames share, as the shipped weights show on the
/// lights-down flight), across it about 0.12 rad; beyond 4 m fewer than two detections
/// in three lie within 1.5 m of a gate, below 1 m the distance is biased. docs/MAP.md
/// gives the reasons for the others.
impl Default for MapConfig {
    fn default() -> Self {
        Self {
            gating_m: 2.5,
            same_gate_m: 1.5,
            gating_chi2: 11.3,
            sigma_range_m: 0.5,
            sigma_range_per_m: 0.0,
            sigma_range_bias_m: 0.5,
            bias_from_fits: true,
            // Better on 11 of 13 racing flights, and past the target on the default run
            // (0.27 -> 0.31 m): off (docs/MAP.md).
            fit_trust: FitTrust::Both,
            // The RMS over 44 mapped gates of their detections' mean offset across the
            // ray, 0.093 to 0.096 m (docs/MAP.md, "What every view of a gate shares").
            sigma_lateral_bias_m: 0.1,
            lateral_from_fits: true,
            sigma_bearing_rad: 0.12,
            sigma_yaw_rad: 0.3,
            min_confidence: 0.5,
            min_range_m: 1.0,
            max_range_m: 4.0,
            // Detections out to 5 m only keep a tentative gate: counted, they find gates
            // sooner with the shipped weights and confirm false gates with the
            // full-light-only ones; keeping only, they bridge a stretch the network puts a
            // gate in view beyond 4 m (seed 64's first gate 11.5 -> 1.2 s) and confirm no
            // false gate more with those weights. As bearings they help some flights and
            // pull gates where other gates' rays cross on others (docs/MAP.md).
            far_range_m: 5.0,
            far_bearings: false,
            far_counts: false,
            view_spacing_m: 0.5,
            view_correlation: 0.5,
            max_views: 64,
            // A third of a second at 30 Hz: a false detection seldom lasts that long.
            confirm_observations: 10,
            confirm_window_frames: 15,
            confirm_baseline_m: 1.0,
            gate_height_m: HeightRange { min: 0.5, max: 4.0 },
            tentative_frames: 10,
            // Three seconds at 30 Hz: about the gap to the next pass at a racing gate
            // (docs/MAP.md, "Confirmation").
            candidate_frames: 90,
            lost_after_frames: 60,
            visible_range_m: 3.0,
            visible_half_angle_rad: 0.6,
            moved_views: 6,
            // About a gate's outer size (2.1 m): two real gates stand farther apart.
            merge_m: 2.0,
            gate_count: 0,
            max_gates: 16,
        }
    }
}

/// A map setting that cannot work, named by its key.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("map setting {key}: {why}")]
pub struct MapConfigError {
    pub key: &'static str,
    pub why: &'static str,
}

impl MapConfig {
    /// Every setting the filter divides by or compares with, checked before a map is
    /// made.
    pub fn validate(&self) -> Result<(), MapConfigError> {
        let bad = |key, why| Err(MapConfigError { key, why });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        // False for NaN, as every comparison here must be.
        let non_negative = |v: f64| v >= 0.0;
        if !positive(self.gating_m) {
            return bad("gating_m", "must be a positive distance");
        }
        if !positive(self.same_gate_m) {
            return bad("same_gate_m", "must be a positive distance");
        }
        if !positive(self.gating_chi2) {
            return bad("gating_chi2", "must be positive");
        }
        if !non_negative(self.sigma_range_m)
            || !non_negative(self.sigma_range_per_m)
            || !positive(self.sigma_range_m + self.sigma_range_per_m)
        {
            return bad(
                "sigma_range_m",
                "with sigma_range_per_m, must give a positive distance noise",
            );
        }
        if !positive(self.sigma_bearing_rad) {
            return bad("sigma_bearing_rad", "must be positive");
        }
        if !(non_negative(self.sigma_lateral_bias_m) && self.sigma_lateral_bias_m.is_finite()) {
            return bad("sigma_lateral_bias_m", "must be a distance of 0 or more");
        }
        if !positive(self.sigma_yaw_rad) {
            return bad("sigma_yaw_rad", "must be positive");
        }
        if !non_negative(self.min_range_m) || !non_negative(self.max_range_m - self.min_range_m) {
            return bad("min_range_m", "must be at least 0 and at most max_range_m");
        }
        if !non_negative(self.sigma_range_bias_m) || !self.sigma_range_bias_m.is_finite() {
            return bad("sigma_range_bias_m", "must be 0 or a distance");
        }
        if !non_negative(self.far_range_m) {
            return bad("far_range_m", "must be 0 (none) or a distance");
        }
        if !positive(self.view_spacing_m) {
            return bad("view_spacing_m", "must be a positive distance");
        }
        if !(0.0..=1.0).contains(&self.view_correlation) {
            return bad("view_correlation", "must be within 0 and 1");
        }
        if self.max_views < 2 {
            return bad("max_views", "must be at least 2");
        }
        if self.moved_views >= self.max_views {
            return bad("moved_views", "must be below max_views");
        }
        if self.confirm_observations == 0 {
            return bad("confirm_observations", "must be at least 1");
        }
        if !(self.confirm_observations..=64).contains(&self.confirm_window_frames) {
            return bad(
                "confirm_window_frames",
                "must be at least confirm_observations and at most 64",
            );
        }
        if !non_negative(self.confirm_baseline_m) || !self.confirm_baseline_m.is_finite() {
            return bad("confirm_baseline_m", "must be 0 or a distance");
        }
        let heights = self.gate_height_m;
        if heights.min.partial_cmp(&heights.max) == Some(std::cmp::Ordering::Greater)
            || heights.min.is_nan()
            || heights.max.is_nan()
        {
            return bad(
                "gate_height_m",
                "the lowest height must be at most the highest",
            );
        }
        if self.tentative_frames == 0 {
            return bad("tentative_frames", "must be at least 1");
        }
        if self.candidate_frames < self.tentative_frames {
            return bad("candidate_frames", "must be at least tentative_frames");
        }
        if !positive(self.visible_range_m) {
            return bad("visible_range_m", "must be a positive distance");
        }
        if !(self.visible_half_angle_rad > 0.0
            && self.visible_half_angle_rad < std::f64::consts::FRAC_PI_2)
        {
            return bad("visible_half_angle_rad", "must be within 0 and pi/2");
        }
        if !non_negative(self.merge_m) {
            return bad("merge_m", "must be 0 (no merging) or a distance");
        }
        Ok(())
    }
}

/// Gates as static points, each estimated from its views by robust least squares: every
/// view is a ray from a camera with the network's distance along it, the bearing far
/// more certain than the distance, so views from cameras apart triangulate the gate (the
/// distance a weak prior) and their information gives its covariance. Yaw lives modulo
/// a half turn, averaged on the circle. Gates start tentative and are confirmed by
/// observations in most frames of a short window, from views far enough apart; a gate
/// the camera keeps looking at without seeing it loses its support.
#[derive(Debug, Clone, Default)]
pub struct GateMap {
    pub config: MapConfig,
    gates: Vec<MappedGate>,
    next_id: u32,
    frame: u64,
}

impl GateMap {
    pub fn new(config: MapConfig) -> Self {
        Self {
            config,
            gates: Vec::new(),
            next_id: 0,
            frame: 0,
        }
    }

    /// Every gate, tentative ones included.
    pub fn gates(&self) -> &[MappedGate] {
        &self.gates
    }

    pub fn is_confirmed(&self, gate: &MappedGate) -> bool {
        gate.is_confirmed()
    }

    /// The gates seen often enough to be believed; where the track's number of gates is
    /// known (`gate_count`), at most that many, those with the most observations.
    pub fn confirmed(&self) -> impl Iterator<Item = &MappedGate> {
        let mut gates: Vec<&MappedGate> = self.gates.iter().filter(|g| g.is_confirmed()).collect();
        let n = self.config.gate_count;
        if n > 0 && gates.len() > n {
            gates.sort_by_key(|g| std::cmp::Reverse(g.observations));
            gates.truncate(n);
            gates.sort_by_key(|g| g.id);
        }
        gates.into_iter()
    }

    /// Adds one frame's observations (call it for every frame, with none as well: that
    /// is how tentative gates age), with the pose of the camera that took the frame
    /// (world from camera, optical axis +z) where it is known: it is how a gate that is
    /// no longer there loses its support. Each observation goes to the nearest gate that
    /// passes both gates (one per gate per frame, nearest to the camera first), is
    /// dropped as a second detection of a gate, or starts a tentative gate. Returns how
    /// many it used.
    pub fn update(&mut self, camera: Option<&Pose>, observations: &[Observation]) -> usize {
        self.frame += 1;
        let config = self.config;
        let mut taken = vec![false; self.gates.len()];
        let mut obs: Vec<&Observation> = observations
            .iter()
            .filter(|o| {
                o.confidence >= config.min_confidence
                    && (config.min_range_m..=config.max_range_m).contains(&o.range)
                    && o.position
                        .iter()
                        .chain(o.camera.iter())
                        .all(|v| v.is_finite())
            })
            .collect();
        obs.sort_by(|a, b| a.range.total_cmp(&b.range));
        for g in &mut self.gates {
            g.recent <<= 1;
        }
        // Every pairing that passes both gates, the closest (Mahalanobis) first: each gate
        // takes its best observation, whatever the order of the detections.
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (k, o) in obs.iter().enumerate() {
            let r = o.covariance(&config);
            for (i, g) in self.gates.iter().enumerate() {
                let e = o.position - g.position;
                if e.norm() > config.gating_m {
                    continue;
                }
                let Some(s_inv) = (g.fit_covariance + r).try_inverse() else {
                    continue;
                };
                let d2 = (e.transpose() * s_inv * e)[(0, 0)];
                if d2 <= config.gating_chi2 {
                    pairs.push((d2, k, i));
                }
            }
        }
        let mut assigned = vec![false; obs.len()];
        let mut used = 0;
        for (k, i) in closest_first(pairs, &mut assigned, &mut taken) {
            self.gates[i].add_observation(obs[k], self.frame, Far::Near, &config);
            used += 1;
        }
        // The rest, nearest the camera first: a second detection of a gate seen in this
        // frame (within `same_gate_m` of it) or a poor one of a gate near it (within
        // `gating_m` of a gate not seen in this frame) is dropped; one clear of both
        // starts a tentative gate.
        for (k, o) in obs.iter().enumerate() {
            if assigned[k] || self.gates.len() >= config.max_gates {
                continue;
            }
            let crowded = self.gates.iter().zip(&taken).any(|(g, &seen)| {
                let d = (o.position - g.position).norm();
                d <= if seen {
                    config.same_gate_m
                } else {
                    config.gating_m
                }
            });
            if crowded {
                continue;
            }
            let covariance = o.covariance(&config);
            let mut gate = MappedGate {
                id: self.next_id,
                position: o.position,
                yaw: o.yaw,
                covariance,
                fit_covariance: covariance,
                yaw_variance: config.sigma_yaw_rad.powi(2),
                range_bias: 0.0,
                lateral_bias: [0.0; 2],
                observations: 0,
                last_seen: 0,
                recent: 0,
                dense: false,
                confirmed: false,
                unseen_in_view: 0,
                views: Vec::new(),
            };
            gate.add_observation(o, self.frame, Far::Near, &config);
            self.gates.push(gate);
            taken.push(true);
            self.next_id += 1;
            used += 1;
        }
        used += self.add_bearings(observations, &mut taken);
        if let Some(camera) = camera {
            for (g, seen) in self.gates.iter_mut().zip(&taken) {
                if !seen && in_view(camera, &g.position, &config) {
                    g.unseen_in_view += 1;
                }
            }
        }
        let frame = self.frame;
        self.gates.retain(|g| {
            let lost = config.lost_after_frames > 0 && g.unseen_in_view >= config.lost_after_frames;
            let wait = if g.dense {
                config.candidate_frames
            } else {
                config.tentative_frames
            };
            !lost && (g.is_confirmed() || frame - g.last_seen < wait)
        });
        self.merge_confirmed();
        used
    }

    /// Detections beyond `max_range_m` (up to `far_range_m`): each goes to the gate its
    /// ray passes nearest (chi-square with two degrees of
    /// freedom across the ray, 9.21 the 99 % quantile; its distance within `gating_m` of
    /// the gate's), one per gate not yet observed in this frame, and counts towards a
    /// tentative gate's confirmation (without `far_counts`, only keeps it), or
    /// (`far_bearings`) adds its bearing to a confirmed
    /// gate. They never start a gate, nor move a tentative one.
    fn add_bearings(&mut self, observations: &[Observation], taken: &mut [bool]) -> usize {
        let config = self.config;
        if config.far_range_m <= config.max_range_m {
            return 0;
        }
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (k, o) in observations.iter().enumerate() {
            let far = o.range > config.max_range_m && o.range <= config.far_range_m;
            let finite = o
                .position
                .iter()
                .chain(o.camera.iter())
                .all(|v| v.is_finite());
            if !far || !finite || o.confidence < config.min_confidence {
                continue;
            }
            let ray = o.position - o.camera;
            if ray.norm() < 1e-9 {
                continue;
            }
            let d = ray.normalize();
            for (i, g) in self.gates.iter().enumerate() {
                let v = g.position - o.camera;
                let range = v.dot(&d);
                if taken[i]
                    || (g.is_confirmed() && !config.far_bearings)
                    || range < config.min_range_m
                    || (o.range - v.norm()).abs() > config.gating_m
                {
                    continue;
                }
                let across = v - d * range;
                let spread = (config.sigma_bearing_rad * range).powi(2)
                    + g.fit_covariance.symmetric_eigenvalues().max().max(0.0);
                let chi2 = across.norm_squared() / spread;
                if chi2 <= 9.21 {
                    pairs.push((chi2, k, i));
                }
            }
        }
        let mut assigned = vec![false; observations.len()];
        let mut used = 0;
        for (k, i) in closest_first(pairs, &mut assigned, taken) {
            let far = if self.gates[i].is_confirmed() {
                Far::Bearing
            } else if config.far_counts {
                Far::Counted
            } else {
                Far::Kept
            };
            self.gates[i].add_observation(&observations[k], self.frame, far, &config);
            used += 1;
        }
        used
    }

    /// Fuses confirmed gates nearer than `merge_m` (one gate mapped twice, from two
    /// sides or before its estimate settled): the views of both, the older id.
    fn merge_confirmed(&mut self) {
        let c = self.config;
        let mut i = 0;
        while i < self.gates.len() {
            let mut j = i + 1;
            while j < self.gates.len() {
                let (a, b) = (&self.gates[i], &self.gates[j]);
                let both = a.is_confirmed() && b.is_confirmed();
                if both && (a.position - b.position).norm() < c.merge_m {
                    let b = self.gates.remove(j);
                    let a = &mut self.gates[i];
                    a.views.extend(b.views);
                    let excess = a.views.len().saturating_sub(c.max_views);
                    a.views.drain(..excess);
                    a.observations += b.observations;
                    a.last_seen = a.last_seen.max(b.last_seen);
                    a.recent |= b.recent;
                    a.unseen_in_view = a.unseen_in_view.min(b.unseen_in_view);
                    a.id = a.id.min(b.id);
                    a.estimate(&c);
                } else {
                    j += 1;
                }
            }
            i += 1;
        }
    }
}

/// Pairings (distance, observation, gate) taken closest first, each observation and each
/// gate at most once: the (observation, gate) pairs chosen, `assigned` and `taken` marked.
fn closest_first(
    mut pairs: Vec<(f64, usize, usize)>,
    assigned: &mut [bool],
    taken: &mut [bool],
) -> Vec<(usize, usize)> {
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut chosen = Vec::new();
    for (_, k, i) in pairs {
        if !assigned[k] && !taken[i] {
            assigned[k] = true;
            taken[i] = true;
            chosen.push((k, i));
        }
    }
    chosen
}

/// Whether the camera looked at `point` from within the range and the cone where the
/// detector finds gates.
fn in_view(camera: &Pose, point: &Vector3<f64>, config: &MapConfig) -> bool {
    let p = world_to_camera(camera, point);
    let range = p.norm();
    (config.min_range_m..=config.visible_range_m).contains(&range)
        && p.z >= range * config.visible_half_angle_rad.cos()
}

/// Mean and largest distance from each mapped gate to the nearest true gate; `None`
/// when either list is empty.
pub fn map_error(mapped: &[Vector3<f64>], truth: &[Vector3<f64>]) -> Option<(f64, f64)> {
    if mapped.is_empty() || truth.is_empty() {
        return None;
    }
    let d: Vec<f64> = mapped
        .iter()
        .map(|g| {
            truth
                .iter()
                .map(|t| (g - t).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    Some((mean, d.iter().copied().fold(0.0, f64::max)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::{GatePose, LabelConfig, label_frame};
    use nalgebra::UnitQuaternion;

    fn drone() -> Pose {
        Pose {
            position: Vector3::new(1.0, -0.5, 1.2),
            orientation: UnitQuaternion::from_euler_angles(0.02, -0.05, 0.4),
        }
    }

    #[test]
    fn back_projection_inverts_the_labelling() {
        let camera = KannalaBrandt::lab_160x120();
        let ext = Extrinsics::lab_default();
        let gates = [
            GatePose {
                id: 0,
                position: Vector3::new(5.0, 1.5, 1.8),
                yaw: 0.7,
            },
            GatePose {
                id: 1,
                position: Vector3::new(4.0, -1.0, 1.0),
                yaw: -1.2,
            },
        ];
        let labels = label_frame(&camera, &ext, &drone(), &gates, &LabelConfig::default());
        assert_eq!(labels.len(), 2, "both gates in view");
        for l in &labels {
            let d = Detection {
                row: 0,
                col: 0,
                confidence: 1.0,
                u: l.u as f32,
                v: l.v as f32,
                distance: l.distance as f32,
                orientation: l.orientation as f32,
            };
            let o = back_project(&d, &camera, &ext, &drone()).unwrap();
            let g = gates.iter().find(|g| g.id == l.id).unwrap();
            // f32 pixels and distance: millimetres.
            assert!(
                (o.position - g.position).norm() < 5e-3,
                "{:?} vs {:?}",
                o.position,
                g.position
            );
            assert!(
                wrap_half_turn(o.yaw - g.yaw).abs() < 1e-5,
                "{} vs {}",
                o.yaw,
                g.yaw
            );
        }
    }

    /// The map's settings without the viewpoint-spread rule, for tests of the other rules
    /// with a camera that stays put.
    fn hovering() -> MapConfig {
        MapConfig {
            confirm_baseline_m: 0.0,
            ..MapConfig::default()
        }
    }

    fn obs(x: f64, y: f64, yaw: f64) -> Observation {
        Observation {
            position: Vector3::new(x, y, 1.5),
            yaw,
            confidence: 0.9,
            range: 3.0,
            camera: Vector3::new(x - 3.0, y, 1.5),
            fitted: false,
        }
    }

    #[test]
    fn the_map_averages_noise_and_keeps_gates_apart() {
        let mut map = GateMap::new(hovering());
        let noise = [
            0.2, -0.15, 0.1, -0.2, 0.05, 0.15, -0.1, -0.05, 0.12, -0.12, 0.03, -0.03,
        ];
        for (i, n) in noise.iter().enumerate() {
            let yaw_a = wrap_half_turn(
                1.5 + n
                    + if i % 2 == 0 {
                        std::f64::consts::PI
                    } else {
                        0.0
                    },
            );
            map.update(
                None,
                &[obs(2.0 + n, 1.0 - n, yaw_a), obs(6.0 - n, 1.0 + n, 0.3 + n)],
            );
        }
        assert_eq!(map.gates().len(), 2);
        let a = map.gates().iter().find(|g| g.position.x < 4.0).unwrap();
        let b = map.gates().iter().find(|g| g.position.x > 4.0).unwrap();
        assert_eq!((a.observations, b.observations), (12, 12));
        assert!(
            (a.position - Vector3::new(2.0, 1.0, 1.5)).norm() < 0.05,
            "{:?}",
            a.position
        );
        assert!(
            (b.position - Vector3::new(6.0, 1.0, 1.5)).norm() < 0.05,
            "{:?}",
            b.position
        );
        // Yaw near pi/2 observed from both sides stays one estimate.
        assert!(wrap_half_turn(a.yaw - 1.5).abs() < 0.1, "{}", a.yaw);
        // Along the ray (x here): twelve frames of sigma 0.6 m from about one viewpoint
        // (two views) share most of their error, and weigh far less than twelve
        // independent ones, more than one.
        let independent = 0.6f64.powi(2) / 12.0;
        assert!(
            a.covariance[(0, 0)] > 2.0 * independent && a.covariance[(0, 0)] < 0.6f64.powi(2),
            "{}",
            a.covariance
        );
        let mapped = map.confirmed().map(|g| g.position).collect::<Vec<_>>();
        assert_eq!(mapped.len(), 2);
        let (mean, max) = map_error(
            &mapped,
            &[Vector3::new(2.0, 1.0, 1.5), Vector3::new(6.0, 1.0, 1.5)],
        )
        .unwrap();
        assert!(mean < 0.05 && max < 0.05, "{mean} {max}");
    }

    #[test]
    fn weak_and_non_finite_observations_are_ignored() {
        let mut map = GateMap::new(MapConfig::default());
        let mut weak = obs(1.0, 1.0, 0.0);
        weak.confidence = 0.1;
        let mut bad = obs(1.0, 1.0, 0.0);
        bad.position.x = f64::NAN;
        map.update(None, &[weak, bad]);
        assert!(map.gates().is_empty());
    }

    fn seen_from(camera: Vector3<f64>, gate: Vector3<f64>, range_error: f64) -> Observation {
        let ray = (gate - camera).normalize();
        let position = gate + ray * range_error;
        Observation {
            position,
            yaw: 0.0,
            confidence: 0.9,
            range: (position - camera).norm(),
            camera,
            fitted: false,
        }
    }

    #[test]
    fn views_from_two_sides_pin_down_what_one_view_cannot() {
        // The network's distance is the weak part: +0.5 m along every ray. Seen along one
        // direction the error stays; seen from two directions at right angles the
        // bearings, which are right, pin the gate down.
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let mut one_way = GateMap::new(hovering());
        let mut two_ways = GateMap::new(MapConfig::default());
        for k in 0..12 {
            let along_x = Vector3::new(0.5 + 0.02 * k as f64, 0.0, 1.5);
            let along_y = Vector3::new(3.0, -2.5 + 0.02 * k as f64, 1.5);
            one_way.update(None, &[seen_from(along_x, gate, 0.5)]);
            let camera = if k % 2 == 0 { along_x } else { along_y };
            two_ways.update(None, &[seen_from(camera, gate, 0.5)]);
        }
        let e1 = (one_way.confirmed().next().unwrap().position - gate).norm();
        let e2 = (two_ways.confirmed().next().unwrap().position - gate).norm();
        assert!((e1 - 0.5).abs() < 0.05, "one direction: {e1}");
        assert!(e2 < 0.25, "two directions: {e2}");
    }

    #[test]
    fn a_shared_offset_across_the_rays_stays_in_the_uncertainty_of_a_gate_seen_one_way() {
        // Exact detections along x, from one side or from both: the published covariance
        // gains the shared sideways offset (y) and the vertical one (z) when every view
        // looks one way; from opposite sides the sideways offset cancels and the vertical
        // one (the image's up is the world's up from either side) stays.
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let floor = MapConfig::default().sigma_lateral_bias_m.powi(2);
        assert!(floor > 0.0);
        let unshared = MapConfig {
            sigma_lateral_bias_m: 0.0,
            ..hovering()
        };
        let mut maps = [hovering(), unshared, hovering(), unshared].map(GateMap::new);
        for k in 0..24 {
            let near = Vector3::new(0.5 + 0.1 * k as f64, 0.0, 1.5);
            let far_side = Vector3::new(5.5 - 0.1 * k as f64, 0.0, 1.5);
            let other = if k % 2 == 0 { near } else { far_side };
            for (m, camera) in maps.iter_mut().zip([near, near, other, other]) {
                m.update(None, &[seen_from(camera, gate, 0.0)]);
            }
        }
        let c = |m: &GateMap| m.confirmed().next().unwrap().covariance;
        let [one, one_unshared, both, both_unshared] = maps.each_ref().map(c);
        let (one_gain, both_gain) = (one - one_unshared, both - both_unshared);
        assert!((one_gain[(1, 1)] / floor - 1.0).abs() < 0.01, "{one_gain}");
        assert!((one_gain[(2, 2)] / floor - 1.0).abs() < 0.01, "{one_gain}");
        assert!(one_gain[(0, 0)].abs() < 1e-9, "{one_gain}");
        assert!(both_gain[(1, 1)].abs() < 0.01 * floor, "{both_gain}");
        assert!(
            (both_gain[(2, 2)] / floor - 1.0).abs() < 0.01,
            "{both_gain}"
        );
        // Considered, not estimated: the position is the same either way.
        let p = |m: &GateMap| m.confirmed().next().unwrap().position;
        assert!((p(&maps[0]) - p(&maps[1])).norm() < 1e-12);
    }

    #[test]
    fn a_gate_keeps_its_newest_views_up_to_the_cap() {
        let config = MapConfig {
            max_views: 5,
            moved_views: 3,
            ..MapConfig::default()
        };
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let mut map = GateMap::new(config);
        // A view per frame: the camera moves a view's spacing between frames.
        let cameras: Vec<Vector3<f64>> = (0..9)
            .map(|k| Vector3::new(0.0, -2.0 + config.view_spacing_m * 1.01 * k as f64, 1.5))
            .collect();
        for c in &cameras {
            map.update(None, &[seen_from(*c, gate, 0.1)]);
        }
        let views = &map.gates()[0].views;
        assert_eq!(views.len(), 5);
        for (v, c) in views.iter().zip(&cameras[4..]) {
            assert!((v.camera - c).norm() < 1e-9, "{views:?}");
        }
    }

    #[test]
    fn a_second_detection_of_a_gate_in_one_frame_starts_no_gate() {
        let mut map = GateMap::new(MapConfig::default());
        for _ in 0..12 {
            // Two neighbouring cells fire on one gate, 0.8 m apart once back-projected.
            map.update(None, &[obs(3.0, 1.0, 0.2), obs(3.0, 1.8, 0.2)]);
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        assert_eq!(map.gates()[0].observations, 12);
    }

    #[test]
    fn a_passing_false_detection_is_never_confirmed_and_is_forgotten() {
        let config = hovering();
        let mut map = GateMap::new(config);
        for k in 0..40 {
            let mut frame = vec![obs(3.0, 1.0, 0.2)];
            // A few frames of a false detection elsewhere.
            if (5..9).contains(&k) {
                frame.push(obs(3.0, -4.0, 1.0));
            }
            map.update(None, &frame);
            if k == 9 {
                assert_eq!(map.gates().len(), 2, "the false one is tentative");
                assert!(map.confirmed().all(|g| g.position.y > 0.0));
            }
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        let g = map.confirmed().next().unwrap();
        assert!((g.position - Vector3::new(3.0, 1.0, 1.5)).norm() < 1e-6);
        assert_eq!(g.observations, 40);
    }

    /// Ten observations a frame apart confirm a gate; the same ten two frames apart
    /// (one frame in two, as scattered false detections fall near one spot) do not
    /// within the 15-frame window, however long they go on.
    #[test]
    fn a_gate_is_confirmed_by_observations_in_most_frames_not_by_a_count() {
        let config = hovering();
        assert_eq!(
            (config.confirm_observations, config.confirm_window_frames),
            (10, 15)
        );
        let mut steady = GateMap::new(config);
        for _ in 0..10 {
            steady.update(None, &[obs(3.0, 1.0, 0.2)]);
        }
        assert_eq!(steady.confirmed().count(), 1);
        let mut sparse = GateMap::new(config);
        for k in 0..60 {
            let frame = if k % 2 == 0 {
                vec![obs(3.0, 1.0, 0.2)]
            } else {
                vec![]
            };
            sparse.update(None, &frame);
        }
        assert_eq!(sparse.gates().len(), 1);
        assert_eq!(sparse.gates()[0].observations, 30);
        assert_eq!(sparse.confirmed().count(), 0, "{:?}", sparse.gates());
        // A window as long as the count's gap allows gives the count-only rule back.
        let mut counted = GateMap::new(MapConfig {
            confirm_window_frames: 64,
            ..config
        });
        for k in 0..20 {
            counted.update(
                None,
                &if k % 2 == 0 {
                    vec![obs(3.0, 1.0, 0.2)]
                } else {
                    vec![]
                },
            );
        }
        assert_eq!(counted.confirmed().count(), 1);
    }

    /// A gate seen in most frames from one stretch (too short a baseline to confirm it)
    /// waits `candidate_frames` for a view from elsewhere: three frames of the next pass
    /// confirm it. A tentative gate waiting only `tentative_frames` is forgotten in the
    /// gap, and the next pass starts it afresh, unconfirmed; a dense gate never seen
    /// again is forgotten after `candidate_frames`.
    #[test]
    fn a_gate_seen_densely_from_one_stretch_waits_for_the_next_pass_to_confirm_it() {
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let fly = |config: MapConfig, second_pass: bool| {
            let mut map = GateMap::new(config);
            for k in 0..20 {
                let camera = Vector3::new(0.02 * k as f64, 0.0, 1.5);
                map.update(None, &[seen_from(camera, gate, 0.0)]);
            }
            assert!(map.gates()[0].dense);
            assert_eq!(map.confirmed().count(), 0, "0.4 m of baseline");
            for _ in 0..45 {
                map.update(None, &[]);
            }
            if second_pass {
                for k in 0..3 {
                    let camera = Vector3::new(1.5 + 0.1 * k as f64, 1.8, 1.5);
                    map.update(None, &[seen_from(camera, gate, 0.0)]);
                }
            }
            map
        };
        let config = MapConfig::default();
        assert_eq!((config.tentative_frames, config.candidate_frames), (10, 90));
        let waited = fly(config, true);
        let confirmed: Vec<_> = waited.confirmed().collect();
        assert_eq!(confirmed.len(), 1, "{:?}", waited.gates());
        assert!((confirmed[0].position - gate).norm() < 1e-6);
        assert_eq!(confirmed[0].observations, 23);
        let forgot = fly(
            MapConfig {
                candidate_frames: config.tentative_frames,
                ..config
            },
            true,
        );
        assert_eq!(forgot.gates().len(), 1);
        assert_eq!(forgot.gates()[0].observations, 3, "started afresh");
        assert_eq!(forgot.confirmed().count(), 0);
        let mut unseen = fly(config, false);
        assert_eq!(unseen.gates().len(), 1, "still waiting after 45 frames");
        for _ in 0..45 {
            unseen.update(None, &[]);
        }
        assert!(unseen.gates().is_empty(), "forgotten after 90");
    }

    #[test]
    fn observations_outside_the_range_window_are_ignored() {
        let config = MapConfig::default();
        let mut map = GateMap::new(config);
        let mut near = obs(3.0, 1.0, 0.0);
        near.range = config.min_range_m * 0.9;
        let mut far = obs(3.0, 1.0, 0.0);
        far.range = config.max_range_m * 1.1;
        assert_eq!(map.update(None, &[near, far]), 0);
        assert!(map.gates().is_empty());
    }

    #[test]
    fn far_detections_keep_a_gate_in_view_without_counting_towards_it() {
        // A gate 3 m away seen in 6 frames, then for 15 frames the network puts it 4.6 m
        // away (beyond the window), then near again. Kept by the far detections along its
        // ray (the default) it is the same gate afterwards, its count only the near ones;
        // without them it is forgotten and started afresh; counted, they make it dense.
        let gate = Vector3::new(3.0, 0.0, 1.5);
        let camera = Vector3::new(0.0, 0.0, 1.5);
        let fly = |config: MapConfig| {
            let mut map = GateMap::new(config);
            for k in 0..22 {
                let error = if (6..21).contains(&k) { 1.6 } else { 0.0 };
                map.update(None, &[seen_from(camera, gate, error)]);
            }
            map
        };
        let keeping = MapConfig::default();
        assert!(keeping.far_range_m > 4.6 && !keeping.far_counts);
        let summary = |map: &GateMap| {
            map.gates()
                .iter()
                .map(|g| (g.id, g.observations, g.dense))
                .collect::<Vec<_>>()
        };
        assert_eq!(summary(&fly(keeping)), [(0, 7, false)]);
        let without = MapConfig {
            far_range_m: 0.0,
            ..keeping
        };
        assert_eq!(summary(&fly(without)), [(1, 1, false)]);
        let counting = MapConfig {
            far_counts: true,
            ..keeping
        };
        assert_eq!(summary(&fly(counting)), [(0, 22, true)]);
    }

    #[test]
    fn one_gate_mapped_twice_is_merged_once_both_are_confirmed() {
        // Two estimates of one gate that grew apart before either was confirmed (far
        // enough for the Mahalanobis gate, nearer than merge_m): fused into one, the
        // older id kept, the position between them.
        let config = MapConfig {
            gating_m: 1.0,
            same_gate_m: 1.0,
            ..hovering()
        };
        let mut map = GateMap::new(config);
        // Both seen in every frame (1.2 m apart: farther than gating_m and same_gate_m, so
        // the second is no second detection of the first).
        for _ in 0..config.confirm_observations {
            map.update(None, &[obs(3.0, 1.0, 0.0), obs(3.0, 2.2, 0.0)]);
        }
        assert_eq!(map.gates().len(), 1, "{:?}", map.gates());
        let g = &map.gates()[0];
        assert_eq!((g.id, g.observations), (0, 2 * config.confirm_observations));
        assert!((g.position.y - 1.6).abs() < 0.05, "{:?}", g.position);
    }

    /// A camera flying a circle of radius 3.5 m around `centre` at 1.6 m, looking at it,
    /// at frame `k` (0.1 m a frame).
    fn circling(centre: Vector3<f64>, k: usize) -> Pose {
        let a = k as f64 * 0.1 / 3.5;
        let position = centre + Vector3::new(3.5 * a.cos(), 3.5 * a.sin(), 0.1);
        look_at(position, centre)
    }

    /// A camera at `position` whose optical axis (+z) points at `target`.
    fn look_at(position: Vector3<f64>, target: Vector3<f64>) -> Pose {
        let z = (target - position).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r =
            nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
        Pose {
            position,
            orientation: UnitQuaternion::from_rotation_matrix(&r),
        }
    }

    /// An observation of `gate` from `camera` with the distance off by `range_error` and
    /// the bearing off by `bearing_error` radians (sideways).
    fn observe(
        camera: &Pose,
        gate: Vector3<f64>,
        range_error: f64,
        bearing_error: f64,
    ) -> Observation {
        let ray = (gate - camera.position).normalize();
        let side = ray.cross(&Vector3::z()).normalize();
        let range = (gate - camera.position).norm() + range_error;
        let dir = (ray + side * bearing_error).normalize();
        Observation {
            position: camera.position + dir * range,
            yaw: 0.3,
            confidence: 0.9,
            range,
            camera: camera.position,
            fitted: false,
        }
    }

    /// A repeatable error in -1..1 for frame `k` (no generator needed).
    fn wobble(k: usize, phase: f64) -> f64 {
        (k as f64 * 1.7 + phase).sin() * (k as f64 * 0.37 + 2.0 * phase).cos()
    }

    #[test]
    fn a_false_gate_seen_from_one_viewpoint_is_never_confirmed() {
        // A detection that lands on one spot in every frame while the drone hovers
        // (0.6 m of drift over 60 frames): consistent over time, but from one viewpoint.
        let spot = Vector3::new(3.5, 0.0, 1.5);
        let mut map = GateMap::new(MapConfig::default());
        for k in 0..60 {
            let camera = look_at(Vector3::new(0.01 * k as f64, 0.0, 1.5), spot);
            map.update(Some(&camera), &[observe(&camera, spot, 0.0, 0.0)]);
        }
        assert_eq!(map.gates().len(), 1);
        assert_eq!(map.confirmed().count(), 0, "{:?}", map.gates()[0]);
        // The same spot seen while the drone flies past it is a gate.
        let mut flown = GateMap::new(MapConfig::default());
        for k in 0..20 {
            let camera = look_at(Vector3::new(0.0, -1.0 + 0.1 * k as f64, 1.5), spot);
            flown.update(Some(&camera), &[observe(&camera, spot, 0.0, 0.0)]);
        }
        assert_eq!(flown.confirmed().count(), 1);
    }

    #[test]
    fn views_from_half_a_lap_cut_a_biased_distance() {
        // The network's distance 0.6 m short in every frame, the bearing right to within a
        // few hundredths of a radian: half a lap of views cuts the error by more than half.
        let gate = Vector3::new(1.0, 2.0, 1.5);
        let mut map = GateMap::new(MapConfig::default());
        for k in 0..120 {
            let camera = circling(gate, k);
            let o = observe(
                &camera,
                gate,
                -0.6 + 0.2 * wobble(k, 0.0),
                0.03 * wobble(k, 1.0),
            );
            map.update(Some(&camera), &[o]);
        }
        let g = map.confirmed().next().expect("confirmed");
        let e = (g.position - gate).norm();
        assert!(e < 0.3, "error {e}: {:?}", g.position);
        // Its uncertainty says it is surveyed, not guessed: well under a view's own.
        assert!(
            g.covariance.symmetric_eigenvalues().max().sqrt() < 0.3,
            "{}",
            g.covariance
        );
    }

    /// One approach to `gate` along -x, 3.0 m down to 1.2 m, the network's distance
    /// `bias` off in every frame (and a little noise); every third frame's distance is
    /// fitted (true, with noise of its own) where `fits`.
    fn one_approach(gate: Vector3<f64>, bias: f64, fits: bool, config: MapConfig) -> GateMap {
        let mut map = GateMap::new(config);
        for k in 0..60 {
            let start = gate - Vector3::new(3.0 - 0.03 * k as f64, 0.3 * wobble(k, 2.0), 0.0);
            let camera = look_at(start, gate);
            let fitted = fits && k % 3 == 0;
            let error = if fitted {
                0.1 * wobble(k, 4.0)
            } else {
                bias + 0.2 * wobble(k, 0.0)
            };
            let o = Observation {
                fitted,
                ..observe(&camera, gate, error, 0.02 * wobble(k, 1.0))
            };
            map.update(Some(&camera), &[o]);
        }
        map
    }

    #[test]
    fn fitted_distances_measure_the_networks_bias_along_one_approach() {
        // From one direction nothing in the rays separates a bias of the network's
        // distance from the gate's position: the map is off by about the bias, and says
        // so in its covariance. A third of the frames fitted to the outline pin it down.
        let gate = Vector3::new(4.0, 1.0, 1.8);
        let bias = 0.6;
        let alone = one_approach(gate, bias, false, MapConfig::default());
        let g = alone.confirmed().next().expect("confirmed without fits");
        let e_alone = (g.position - gate).norm();
        assert!(e_alone > 0.4, "error without fits {e_alone}");
        assert!(g.covariance.symmetric_eigenvalues().max().sqrt() > 0.4);
        assert_eq!(g.range_bias, 0.0);

        let fitted = one_approach(gate, bias, true, MapConfig::default());
        let g = fitted.confirmed().next().expect("confirmed with fits");
        let e = (g.position - gate).norm();
        assert!(e < 0.15, "error with fits {e}: {:?}", g.position);
        assert!((g.range_bias - bias).abs() < 0.15, "bias {}", g.range_bias);
        assert!(g.views.iter().any(|v| v.fitted));

        // Off, the fitted frames are frames like the others: the bias only halves.
        let off = MapConfig {
            bias_from_fits: false,
            ..MapConfig::default()
        };
        let g = one_approach(gate, bias, true, off);
        let g = g.confirmed().next().expect("confirmed, option off");
        assert!((g.position - gate).norm() > e + 0.1);
        assert!(g.views.iter().all(|v| !v.fitted));
    }

    #[test]
    fn a_fit_is_trusted_by_its_own_distance_the_maps_or_both() {
        // A gate the map has 3.2 m from `far` and 2.8 m from `near`; a fit is a view of
        // its own once trusted.
        let gate = Vector3::new(3.2, 0.0, 1.5);
        let far = Vector3::new(0.0, 0.0, 1.5);
        let near = Vector3::new(0.4, 0.0, 1.5);
        let trusted = |fit_trust: FitTrust, camera: Vector3<f64>, range_error: f64| {
            let mut map = GateMap::new(MapConfig {
                fit_trust,
                ..hovering()
            });
            for _ in 0..5 {
                map.update(None, &[seen_from(far, gate, 0.0)]);
            }
            let fit = Observation {
                fitted: true,
                ..seen_from(camera, gate, range_error)
            };
            map.update(None, &[fit]);
            assert_eq!(map.gates().len(), 1);
            map.gates()[0].views.iter().any(|v| v.fitted)
        };
        // From 3.2 m, a fit that says 2.8 m: near by its own distance only.
        assert!(trusted(FitTrust::Own, far, -0.4));
        assert!(!trusted(FitTrust::Map, far, -0.4));
        assert!(!trusted(FitTrust::Both, far, -0.4));
        // From 2.8 m, a fit that says 3.2 m: near by the map's distance only.
        assert!(!trusted(FitTrust::Own, near, 0.4));
        assert!(trusted(FitTrust::Map, near, 0.4));
        assert!(!trusted(FitTrust::Both, near, 0.4));
        // From 2.8 m, a fit that says 2.9 m: near by both.
        for fit_trust in [FitTrust::Own, FitTrust::Map, FitTrust::Both] {
            assert!(trusted(fit_trust, near, 0.1), "{fit_trust}");
        }
        assert_eq!("both".parse::<FitTrust>().ok(), Some(FitTrust::Both));
        assert!("mean".parse::<FitTrust>().is_err());
    }

    #[test]
    fn fitted_outlines_measure_the_networks_offset_across_the_rays() {
        // Every one of the network's detections along one approach marks the gate's
        // centre 0.25 m high; the fitted third do not. From one direction the offset is
        // the position's own, so only the fits tell it apart. Off, much of it stays in
        // the map; estimated, it is measured (held towards 0 by its prior,
        // `sigma_lateral_bias_m`, 0.1 m: a 2.5 sigma offset is taken in part) and the
        // height error is under 0.6 of that.
        let gate = Vector3::new(4.0, 1.0, 1.8);
        let offset = 0.25;
        let approach = |config: MapConfig| {
            let mut map = GateMap::new(config);
            for k in 0..60 {
                let start = gate - Vector3::new(3.0 - 0.03 * k as f64, 0.3 * wobble(k, 2.0), 0.0);
                let camera = look_at(start, gate);
                let fitted = k % 3 == 0;
                let mut o = Observation {
                    fitted,
                    ..observe(&camera, gate, 0.1 * wobble(k, 4.0), 0.02 * wobble(k, 1.0))
                };
                if !fitted {
                    o.position.z += offset;
                }
                map.update(Some(&camera), &[o]);
            }
            map.confirmed().next().expect("confirmed").clone()
        };
        let off = approach(MapConfig {
            lateral_from_fits: false,
            ..MapConfig::default()
        });
        assert_eq!(off.lateral_bias, [0.0; 2]);
        let dz_off = off.position.z - gate.z;
        assert!(
            dz_off > 0.1,
            "height off by {dz_off} with the offset not estimated"
        );
        let estimated = approach(MapConfig::default());
        let dz = estimated.position.z - gate.z;
        assert!(
            dz.abs() < 0.6 * dz_off,
            "height off by {dz} estimated, {dz_off} not"
        );
        // The vertical axis across a level ray points down (ray x (ray x up)).
        let [sideways, vertical] = estimated.lateral_bias;
        assert!(
            (-offset..-0.3 * offset).contains(&vertical) && sideways.abs() < 0.03,
            "{:?}",
            estimated.lateral_bias
        );
    }

    #[test]
    fn two_true_gates_close_together_are_kept_apart() {
        // 2.4 m apart (gates stand at least their outer size, 2.1 m, apart), both in view
        // in every frame, noisy distances; neither may swallow the other.
        let a = Vector3::new(5.0, -1.2, 1.6);
        let b = Vector3::new(5.0, 1.2, 1.6);
        let mut map = GateMap::new(MapConfig::default());
        for k in 0..60 {
            let camera = look_at(
                Vector3::new(0.5 + 0.05 * k as f64, 0.1 * wobble(k, 3.0), 1.5),
                (a + b) / 2.0,
            );
            let frame = [
                observe(&camera, a, 0.4 * wobble(k, 0.5), 0.02 * wobble(k, 0.7)),
                observe(&camera, b, 0.4 * wobble(k, 1.5), 0.02 * wobble(k, 1.7)),
            ];
            map.update(Some(&camera), &frame);
        }
        let gates: Vec<&MappedGate> = map.confirmed().collect();
        assert_eq!(gates.len(), 2, "{:?}", map.gates());
        for truth in [a, b] {
            let e = gates
                .iter()
                .map(|g| (g.position - truth).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(e < 0.3, "error {e}");
        }
    }

    #[test]
    fn a_gate_moved_between_laps_is_relearnt() {
        for shift in [Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, 3.5, 0.0)] {
            let before = Vector3::new(0.0, 0.0, 1.5);
            let after = before + shift;
            let mut map = GateMap::new(MapConfig::default());
            // A lap around the gate, then laps around where it now stands, the camera
            // passing where it stood as well.
            for k in 0..220 {
                let camera = circling(before, k);
                map.update(
                    Some(&camera),
                    &[observe(&camera, before, 0.1 * wobble(k, 0.0), 0.0)],
                );
            }
            let first = map.confirmed().next().expect("confirmed").id;
            for k in 0..440 {
                let camera = circling((before + after) / 2.0, k);
                let frame: Vec<Observation> = (world_to_camera(&camera, &after).z > 0.5)
                    .then(|| observe(&camera, after, 0.1 * wobble(k, 0.0), 0.0))
                    .into_iter()
                    .collect();
                map.update(Some(&camera), &frame);
            }
            let gates: Vec<&MappedGate> = map.confirmed().collect();
            assert_eq!(gates.len(), 1, "moved by {shift:?}: {:?}", map.gates());
            let e = (gates[0].position - after).norm();
            assert!(e < 0.2, "moved by {shift:?}: error {e}, first id {first}");
        }
    }

    #[test]
    fn a_known_gate_count_keeps_the_best_supported_gates() {
        let gates = [
            Vector3::new(3.5, -2.6, 1.5),
            Vector3::new(3.5, 0.0, 1.5),
            Vector3::new(3.5, 2.6, 1.5),
        ];
        let run = |gate_count| {
            let mut map = GateMap::new(MapConfig {
                gate_count,
                ..MapConfig::default()
            });
            for k in 0..40 {
                let camera = look_at(Vector3::new(0.5 + 0.05 * k as f64, 0.0, 1.5), gates[1]);
                // The third gate is seen in the first 30 frames only.
                let n = if k < 30 { 3 } else { 2 };
                let frame: Vec<Observation> = gates[..n]
                    .iter()
                    .map(|g| observe(&camera, *g, 0.0, 0.0))
                    .collect();
                map.update(Some(&camera), &frame);
            }
            map.confirmed().map(|g| g.position).collect::<Vec<_>>()
        };
        assert_eq!(run(0).len(), 3);
        let two = run(2);
        assert_eq!(two.len(), 2);
        assert!(two.iter().all(|p| (p - gates[2]).norm() > 1.0), "{two:?}");
    }

    #[test]
    fn settings_that_cannot_work_are_named() {
        assert_eq!(MapConfig::default().validate(), Ok(()));
        type Spoil = fn(&mut MapConfig);
        let cases: [(&str, Spoil); 12] = [
            ("min_range_m", |c| c.min_range_m = c.max_range_m + 1.0),
            ("gating_m", |c| c.gating_m = 0.0),
            ("sigma_range_m", |c| {
                c.sigma_range_m = 0.0;
                c.sigma_range_per_m = 0.0
            }),
            ("confirm_observations", |c| c.confirm_observations = 0),
            ("confirm_window_frames", |c| c.confirm_window_frames = 9),
            ("confirm_window_frames", |c| c.confirm_window_frames = 65),
            ("merge_m", |c| c.merge_m = f64::NAN),
            ("view_correlation", |c| c.view_correlation = 1.5),
            ("confirm_baseline_m", |c| c.confirm_baseline_m = -1.0),
            ("gate_height_m", |c| c.gate_height_m.min = 5.0),
            ("visible_half_angle_rad", |c| c.visible_half_angle_rad = 2.0),
            ("candidate_frames", |c| {
                c.candidate_frames = c.tentative_frames - 1
            }),
        ];
        for (key, spoil) in cases {
            let mut c = MapConfig::default();
            spoil(&mut c);
            assert_eq!(c.validate().map_err(|e| e.key), Err(key));
        }
    }
}
