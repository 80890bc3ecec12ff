//! The mapper stage: gate observations associated with the map's gates and filtered over
//! time; the map's confirmed gates are published after every frame (history 1, so a late
//! reader gets it).

use anyhow::anyhow;
use clap::Args;
use gatelight_ipc::messages::{
    GateMap, GatePoses, LAYOUT_VERSION, MAX_DETECTIONS, MAX_GATES, MapGate, now_ns,
};
use gatelight_ipc::{Receiver, Sender, Stream};
use gatelight_perception::mapping::{GateMap as Map, MapConfig, Observation};
use nalgebra::Vector3;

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
    /// An observation farther than this from every gate starts a new gate, metres.
    #[arg(long, default_value_t = MapConfig::default().gating_m)]
    pub gating_m: f64,
    /// Observations below this confidence are ignored.
    #[arg(long, default_value_t = MapConfig::default().min_confidence)]
    pub min_confidence: f32,
    /// Observations nearer than this are ignored, metres.
    #[arg(long, default_value_t = MapConfig::default().min_range_m)]
    pub min_range_m: f64,
    /// Observations farther than this are ignored, metres.
    #[arg(long, default_value_t = MapConfig::default().max_range_m)]
    pub max_range_m: f64,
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
    /// Standard deviation of a detection's bearing, radians.
    #[arg(long, default_value_t = MapConfig::default().sigma_bearing_rad)]
    pub sigma_bearing_rad: f64,
    /// Confirmed gates nearer than this are merged, metres.
    #[arg(long, default_value_t = MapConfig::default().merge_m)]
    pub merge_m: f64,
}

impl MapOptions {
    /// The settings, checked (a bad one names its flag).
    pub fn config(&self) -> anyhow::Result<MapConfig> {
        let config = MapConfig {
            gating_m: self.gating_m,
            min_confidence: self.min_confidence,
            min_range_m: self.min_range_m,
            max_range_m: self.max_range_m,
            confirm_observations: self.confirm_observations,
            confirm_window_frames: self.confirm_window_frames,
            tentative_frames: self.tentative_frames,
            gating_chi2: self.gating_chi2,
            sigma_range_m: self.sigma_range_m,
            sigma_range_per_m: self.sigma_range_per_m,
            sigma_bearing_rad: self.sigma_bearing_rad,
            merge_m: self.merge_m,
            max_gates: MAX_GATES,
            ..MapConfig::default()
        };
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("--{}: {}", e.key.replace('_', "-"), e.why))?;
        Ok(config)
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
        map.update(&obs);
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
