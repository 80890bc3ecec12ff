//! The mapper stage: gate observations associated with the map's gates and filtered over
//! time; the map is published after every frame (history 1, so a late reader gets it).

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
    /// An observation farther than this from every gate starts a new gate, metres.
    #[arg(long, default_value_t = MapConfig::default().gating_m)]
    pub gating_m: f64,
    /// Observations below this confidence are ignored.
    #[arg(long, default_value_t = MapConfig::default().min_confidence)]
    pub min_confidence: f32,
}

pub fn run(args: &MapperArgs) -> anyhow::Result<()> {
    let mut stage = Stage::open("mapper", &args.common)?;
    let rx = Receiver::<GatePoses>::open(&stage.node, Stream::GatePoses)?;
    let tx = Sender::<GateMap>::open(&stage.node, Stream::Map)?;
    let mut map = Map::new(MapConfig {
        gating_m: args.gating_m,
        min_confidence: args.min_confidence,
        max_gates: MAX_GATES,
        ..MapConfig::default()
    });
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
            });
        }
        map.update(&obs);
        updates += 1;
        let mut out = GateMap {
            version: LAYOUT_VERSION,
            count: map.gates().len().min(MAX_GATES) as u32,
            seq: g.seq,
            stamps: g.stamps,
            updates,
            ..GateMap::default()
        };
        for (slot, m) in out.items.iter_mut().zip(map.gates()) {
            *slot = MapGate {
                id: m.id,
                observations: m.observations,
                position: [m.position.x, m.position.y, m.position.z],
                yaw: m.yaw,
                variance: m.variance,
            };
        }
        out.stamps.mapper_ns = now_ns();
        tx.send(&out)?;
        stage.frame_out(started, g.stamps.capture_ns);
        Ok(())
    })
}
