//! The mapper stage: gate observations associated with the map's gates and filtered over
//! time; the map's confirmed gates are published after every frame (history 1, so a late
//! reader gets it).

use anyhow::anyhow;
use clap::Args;
use gatelight_ipc::messages::{
    GateMap, GatePoses, LAYOUT_VERSION, MAX_DETECTIONS, MAX_GATES, MapGate, now_ns,
};
use gatelight_ipc::{Receiver, Sender, Stream};
use gatelight_vision::labels::Pose;
use gatelight_vision::mapping::{GateMap as Map, HeightRange, MapConfig, Observation};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::{Stage, StageCommon, event_loop, waitset};

#[derive(Debug, Args, Clone)]
pub struct MapperArgs {
    #[command(flatten)]
    pub common: StageCommon,
    #[command(flatten)]
    pub map: MapOptions,
}

/// The map's settings (the mapper stage's and `gatelight map`'s).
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
    /// ... except that up to this far they count towards confirming a gate their ray
    /// passes, metres (0: none) ...
    #[arg(long, default_value_t = MapConfig::default().far_range_m)]
    pub far_range_m: f64,
    /// ... and add their bearing to a confirmed gate's estimate.
    #[arg(long)]
    pub far_bearings: bool,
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
            confirm_observations: self.confirm_observations,
            confirm_window_frames: self.confirm_window_frames,
            tentative_frames: self.tentative_frames,
            gating_chi2: self.gating_chi2,
            sigma_range_m: self.sigma_range_m,
            sigma_range_per_m: self.sigma_range_per_m,
            sigma_range_bias_m: self.sigma_range_bias_m,
            sigma_bearing_rad: self.sigma_bearing_rad,
            merge_m: self.merge_m,
            gate_count: self.gate_count,
            view_spacing_m: self.view_spacing_m,
            view_correlation: self.view_correlation,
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

pub fn run(args: &MapperArgs) -> anyhow::Result<()> {
    let mut stage = Stage::open("mapper", &args.common)?;
    let rx = Receiver::<GatePoses>::open(&stage.node, Stream::GatePoses)?;
    let tx = Sender::<GateMap>::open(&stage.node, Stream::Map)?;
    let mut map = Map::new(args.map.config()?);
    let mut updates = 0u64;
    let mut obs = Vec::with_capacity(MAX_DETECTIONS);
    let ws = waitset()?;
    let input = ws
        .attach_notification(&rx)
        .map_err(|e| anyhow!("attaching the gate poses: {e:?}"))?;
    event_loop(&mut stage, &ws, |stage, id| {
        if !id.has_event_from(&input) {
            return Ok(());
        }
        let Some(g) = rx.newest()? else {
            return Ok(());
        };
        let started = now_ns();
        let g = *g.payload();
        stage.frame_in(g.seq);
        obs.clear();
        for p in g.filled() {
            obs.push(Observation {
                position: Vector3::from(p.position),
                yaw: p.yaw,
                confidence: p.confidence,
                range: p.range_m as f64,
                camera: Vector3::from(g.camera_position),
            });
        }
        let q = g.camera_orientation;
        let camera = Quaternion::new(q[0], q[1], q[2], q[3]);
        // A peer's quaternion of no length gives no view (nothing ages for it).
        let camera = (camera.norm() > 1e-6 && camera.norm().is_finite()).then(|| Pose {
            position: Vector3::from(g.camera_position),
            orientation: UnitQuaternion::from_quaternion(camera),
        });
        map.update(camera.as_ref(), &obs);
        updates += 1;
        let mut out = GateMap {
            version: LAYOUT_VERSION,
            seq: g.seq,
            stamps: g.stamps,
            updates,
            ..GateMap::default()
        };
        for (slot, m) in out.items.iter_mut().zip(map.confirmed()) {
            *slot = MapGate {
                id: m.id,
                observations: m.observations,
                position: [m.position.x, m.position.y, m.position.z],
                yaw: m.yaw,
                variance: m.variances(),
            };
            out.count += 1;
        }
        out.stamps.mapper_ns = now_ns();
        tx.send(&out)?;
        stage.frame_out(started, g.stamps.capture_ns);
        Ok(())
    })
}
