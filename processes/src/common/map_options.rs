//! The gate map's settings as flags: what `gatelight stage mapper` (the stack) and
//! `gatelight map` (the same chain in one process) both take.

use clap::Args;
use gatelight_ipc::messages::MAX_GATES;
use gatelight_vision::map::{FitTrust, HeightRange, MapConfig};

#[derive(Debug, Args, Clone)]
pub struct MapOptions {
    /// An observation is associated only with a gate this near, and starts a new gate only
    /// this far from every gate, metres.
    #[arg(long, default_value_t = MapConfig::default().gating_m)]
    pub gating_m: f64,
    /// A detection this near a gate seen in the same frame is a second detection of it,
    /// metres.
    #[arg(long, default_value_t = MapConfig::default().same_gate_m)]
    pub same_gate_m: f64,
    /// Observations below this confidence are ignored.
    #[arg(long, default_value_t = MapConfig::default().min_confidence)]
    pub min_confidence: f32,
    /// Observations nearer than this are ignored, metres.
    #[arg(long, default_value_t = MapConfig::default().min_range_m)]
    pub min_range_m: f64,
    /// Observations farther than this are ignored, metres ...
    #[arg(long, default_value_t = MapConfig::default().max_range_m)]
    pub max_range_m: f64,
    /// ... except that up to this far they keep a tentative gate their ray passes from
    /// being forgotten, metres (0: none) ...
    #[arg(long, default_value_t = MapConfig::default().far_range_m)]
    pub far_range_m: f64,
    /// ... and add their bearing to a confirmed gate's estimate.
    #[arg(long)]
    pub far_bearings: bool,
    /// Whether those far detections also count towards confirming the tentative gate.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = MapConfig::default().far_counts)]
    pub far_counts: bool,
    /// Observations before a gate is confirmed (published, and counted in the map's
    /// error).
    #[arg(long, default_value_t = MapConfig::default().confirm_observations)]
    pub confirm_observations: u32,
    /// ... within this many frames (at most 64).
    #[arg(long, default_value_t = MapConfig::default().confirm_window_frames)]
    pub confirm_window_frames: u32,
    /// Frames a gate not yet confirmed waits for its next observation.
    #[arg(long, default_value_t = MapConfig::default().tentative_frames)]
    pub tentative_frames: u64,
    /// ... or, once it was observed in most frames of the confirmation window, this many
    /// (waiting for a view from elsewhere to confirm it).
    #[arg(long, default_value_t = MapConfig::default().candidate_frames)]
    pub candidate_frames: u64,
    /// The largest Mahalanobis distance (squared) of an observation to its gate.
    #[arg(long, default_value_t = MapConfig::default().gating_chi2)]
    pub gating_chi2: f64,
    /// Standard deviation of a detection's distance along its ray, metres ...
    #[arg(long, default_value_t = MapConfig::default().sigma_range_m)]
    pub sigma_range_m: f64,
    /// ... plus this much per metre of range.
    #[arg(long, default_value_t = MapConfig::default().sigma_range_per_m)]
    pub sigma_range_per_m: f64,
    /// Standard deviation of the bias of the network's distance to one gate (the part
    /// of the error its frames share), metres.
    #[arg(long, default_value_t = MapConfig::default().sigma_range_bias_m)]
    pub sigma_range_bias_m: f64,
    /// Estimate that bias where a gate has detections whose distance the range fit set
    /// (they do not share it), rather than only widening the gate's covariance by it.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = MapConfig::default().bias_from_fits)]
    pub bias_from_fits: bool,
    /// Which distance must be within 3 m for a fitted detection to count as free of the
    /// network's bias: `own` (the fit's, which keeps the fits that came out short near
    /// the edge), `map` (the gate's in the map) or `both`.
    #[arg(long, default_value_t = MapConfig::default().fit_trust)]
    pub fit_trust: FitTrust,
    /// Standard deviation of the offset across the ray that every detection of one gate
    /// shares, metres: considered in each gate's published uncertainty.
    #[arg(long, default_value_t = MapConfig::default().sigma_lateral_bias_m)]
    pub sigma_lateral_bias_m: f64,
    /// Estimate that offset where a gate has detections whose outline the range fit set
    /// (they do not share it), as the distance bias is.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = MapConfig::default().lateral_from_fits)]
    pub lateral_from_fits: bool,
    /// Standard deviation of a detection's bearing, radians.
    #[arg(long, default_value_t = MapConfig::default().sigma_bearing_rad)]
    pub sigma_bearing_rad: f64,
    /// The track's number of gates, where known: the map never publishes more (0: unknown).
    #[arg(long, default_value_t = 0)]
    pub gate_count: usize,
    /// Confirmed gates nearer than this are merged, metres.
    #[arg(long, default_value_t = MapConfig::default().merge_m)]
    pub merge_m: f64,
    /// A new view of a gate starts once the camera has moved this far, metres.
    #[arg(long, default_value_t = MapConfig::default().view_spacing_m)]
    pub view_spacing_m: f64,
    /// A gate is estimated from at most its newest this many views.
    #[arg(long, default_value_t = MapConfig::default().max_views)]
    pub max_views: usize,
    /// Correlation of the errors of one view's frames (0: independent, 1: one frame's
    /// worth however long the view).
    #[arg(long, default_value_t = MapConfig::default().view_correlation)]
    pub view_correlation: f64,
    /// A gate is confirmed only once seen from cameras at least this far apart, metres.
    #[arg(long, default_value_t = MapConfig::default().confirm_baseline_m)]
    pub confirm_baseline_m: f64,
    /// ... and only with its centre at least this high, metres ...
    #[arg(long, default_value_t = MapConfig::default().gate_height_m.min)]
    pub gate_height_min_m: f64,
    /// ... and at most this high, metres.
    #[arg(long, default_value_t = MapConfig::default().gate_height_m.max)]
    pub gate_height_max_m: f64,
    /// A gate whose newest this many views all disagree with its estimate (and agree with
    /// one another) has moved and is re-learnt from them (0: never).
    #[arg(long, default_value_t = MapConfig::default().moved_views)]
    pub moved_views: usize,
    /// A gate is dropped after this many frames in a row in which the camera looked at it
    /// and did not see it (0: never).
    #[arg(long, default_value_t = MapConfig::default().lost_after_frames)]
    pub lost_after_frames: u32,
    /// ... looked at it: from at most this far, metres ...
    #[arg(long, default_value_t = MapConfig::default().visible_range_m)]
    pub visible_range_m: f64,
    /// ... and within this angle of the optical axis, radians.
    #[arg(long, default_value_t = MapConfig::default().visible_half_angle_rad)]
    pub visible_half_angle_rad: f64,
}

impl MapOptions {
    /// The settings, checked (a bad one names its flag).
    pub fn config(&self) -> anyhow::Result<MapConfig> {
        let config = MapConfig {
            gating_m: self.gating_m,
            same_gate_m: self.same_gate_m,
            min_confidence: self.min_confidence,
            min_range_m: self.min_range_m,
            max_range_m: self.max_range_m,
            far_range_m: self.far_range_m,
            far_bearings: self.far_bearings,
            far_counts: self.far_counts,
            confirm_observations: self.confirm_observations,
            confirm_window_frames: self.confirm_window_frames,
            tentative_frames: self.tentative_frames,
            candidate_frames: self.candidate_frames,
            gating_chi2: self.gating_chi2,
            sigma_range_m: self.sigma_range_m,
            sigma_range_per_m: self.sigma_range_per_m,
            sigma_range_bias_m: self.sigma_range_bias_m,
            bias_from_fits: self.bias_from_fits,
            fit_trust: self.fit_trust,
            sigma_lateral_bias_m: self.sigma_lateral_bias_m,
            lateral_from_fits: self.lateral_from_fits,
            sigma_bearing_rad: self.sigma_bearing_rad,
            merge_m: self.merge_m,
            gate_count: self.gate_count,
            view_spacing_m: self.view_spacing_m,
            view_correlation: self.view_correlation,
            max_views: self.max_views,
            confirm_baseline_m: self.confirm_baseline_m,
            gate_height_m: HeightRange {
                min: self.gate_height_min_m,
                max: self.gate_height_max_m,
            },
            lost_after_frames: self.lost_after_frames,
            moved_views: self.moved_views,
            visible_range_m: self.visible_range_m,
            visible_half_angle_rad: self.visible_half_angle_rad,
            max_gates: MAX_GATES,
            ..MapConfig::default()
        };
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("--{}: {}", flag_of(e.key), e.why))?;
        Ok(config)
    }
}

/// The flag of a map setting (the height range is two flags).
fn flag_of(key: &str) -> String {
    match key {
        "gate_height_m" => "gate-height-min-m".into(),
        k => k.replace('_', "-"),
    }
}
