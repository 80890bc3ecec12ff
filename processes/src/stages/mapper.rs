//! The mapper stage: gate observations associated with the map's gates and filtered over
//! time; the map's confirmed gates are published after every frame (history 1, so a late
//! reader gets it).

use anyhow::anyhow;
use clap::Args;
use gatelight_ipc::messages::{
    GateMap, GatePoses, LAYOUT_VERSION, MAX_DETECTIONS, MapGate, now_ns,
};
use gatelight_ipc::{Follow, Receiver, Sender, Stream};
use gatelight_vision::labels::Pose;
use gatelight_vision::map::{GateMap as Map, Observation};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::{Stage, StageCommon, event_loop, waitset};
use crate::common::map_options::MapOptions;

#[derive(Debug, Args, Clone)]
pub struct MapperArgs {
    #[command(flatten)]
    pub common: StageCommon,
    #[command(flatten)]
    pub map: MapOptions,
}

/// Runs the mapper stage until it is stopped.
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
    let mut follow = Follow::upstream(&["pose"]);
    event_loop(&mut stage, &ws, |stage, id| {
        if !id.has_event_from(&input) {
            return Ok(());
        }
        let g = rx.newest_followed(&mut follow)?;
        stage.foreign_input(&mut follow);
        let Some(g) = g else {
            return Ok(());
        };
        let started = now_ns();
        let g = *g.payload();
        stage.frame_in_followed(&mut follow, g.seq);
        if g.version != LAYOUT_VERSION {
            stage.refuse(
                &mut follow,
                format_args!("gate poses {} have layout version {}", g.seq, g.version),
            );
            return Ok(());
        }
        observations_of(&g, &mut obs);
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

/// The observations of one frame's gate poses: a fitted distance is `fitted` = 1, any
/// other value the network's.
fn observations_of(g: &GatePoses, out: &mut Vec<Observation>) {
    out.clear();
    out.extend(g.filled().iter().map(|p| Observation {
        position: Vector3::from(p.position),
        yaw: p.yaw,
        confidence: p.confidence,
        range: p.range_m as f64,
        camera: Vector3::from(g.camera_position),
        fitted: p.fitted == 1,
    }));
}

#[cfg(test)]
mod tests {
    use super::*;
    use gatelight_ipc::messages::GatePose;

    #[test]
    fn gate_poses_become_observations_with_their_kind_of_distance() {
        let mut g = GatePoses {
            count: 3,
            camera_position: [1.0, 2.0, 1.5],
            ..GatePoses::default()
        };
        for (k, fitted) in [1, 0, 7].into_iter().enumerate() {
            g.items[k] = GatePose {
                position: [3.0 + k as f64, 2.0, 1.5],
                yaw: 0.2,
                confidence: 0.9,
                range_m: 2.0 + k as f32,
                fitted,
                _reserved: 0,
            };
        }
        let mut obs = vec![];
        observations_of(&g, &mut obs);
        assert_eq!(
            obs.iter().map(|o| o.fitted).collect::<Vec<_>>(),
            [true, false, false]
        );
        assert_eq!(obs[1].position, Vector3::new(4.0, 2.0, 1.5));
        assert_eq!(obs[2].range, 4.0);
        assert_eq!(obs[0].camera, Vector3::new(1.0, 2.0, 1.5));
    }
}
