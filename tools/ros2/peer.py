"""A ROS 2 graph's side of the bridge, without ROS: a Zenoh peer (eclipse-zenoh) that
reads what `gatelight stage ros2` publishes and decodes it with rosbags' CDR (pure Python,
no code shared with gatelight), and publishes a drone pose topic as a VIO node would.
tests/e2e/ros2.rs runs it beside the stack.

    python peer.py --listen tcp/127.0.0.1:PORT --seconds S --out REPORT.json
        [--domain 0] [--distro jazzy|humble] [--namespace /]
        [--poses poses.csv --start-ns T --pose-topic /odom] [--garbage N]

It listens on the endpoint (the bridge connects to it, as to rmw_zenoh's router) and:
- subscribes to the map, detections, pencil image and diagnostics keys of the domain
  with the type hash left open (`*`), decodes every sample of the types
  geometry_msgs/PoseArray, vision_msgs/Detection2DArray, sensor_msgs/Image and
  diagnostic_msgs/DiagnosticArray, and checks its attachment (33 bytes: sequence
  number, source time, a 16-byte GID; sequence numbers rising);
- asks the liveliness tokens of the domain (`@ros2_lv/<domain>/**`) --tokens-at
  seconds after its start (2 s by default), as
  `ros2 node list` and `ros2 topic list` under rmw_zenoh do;
- with --poses: publishes nav_msgs/Odometry at each row's moment (row i at
  T + t_i - t_0 on CLOCK_MONOTONIC), stamped in ROS time (the system clock), and
  half a second before T --garbage payloads that are not Odometry at all;
- writes REPORT.json: per topic its key, count, attachment faults and last message
  (the map's poses in full), the tokens, and what it published.
"""

import argparse
import csv
import json
import struct
import sys
import threading
import time

import numpy as np
import zenoh

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from type_hashes import typestore  # noqa: E402

TOPICS = {
    "map": ("gatelight/gates", "geometry_msgs/msg/PoseArray"),
    "detections": ("gatelight/detections", "vision_msgs/msg/Detection2DArray"),
    "image": ("gatelight/pencil", "sensor_msgs/msg/Image"),
    "diagnostics": ("diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
}


def dds_name(type_name):
    package, _, base = type_name.rpartition("/")
    return package.replace("/", "::") + "::dds_::" + base + "_"


def summary(kind, msg):
    if kind == "map":
        return {
            "frame_id": msg.header.frame_id,
            "stamp": [msg.header.stamp.sec, msg.header.stamp.nanosec],
            "poses": [
                [p.position.x, p.position.y, p.position.z, p.orientation.z, p.orientation.w]
                for p in msg.poses
            ],
        }
    if kind == "detections":
        return {
            "frame_id": msg.header.frame_id,
            "detections": [
                {
                    "id": d.id,
                    "class_id": d.results[0].hypothesis.class_id,
                    "score": d.results[0].hypothesis.score,
                    "u": d.bbox.center.position.x,
                    "v": d.bbox.center.position.y,
                    "z": d.results[0].pose.pose.position.z,
                }
                for d in msg.detections
            ],
        }
    if kind == "image":
        return {
            "width": msg.width,
            "height": msg.height,
            "encoding": msg.encoding,
            "step": msg.step,
            "bytes": len(msg.data),
        }
    return {
        "status": [
            {"name": s.name, "level": int(s.level), "values": {v.key: v.value for v in s.values}}
            for s in msg.status
        ]
    }


def attachment(seq, gid):
    return struct.pack("<qqB", seq, time.time_ns(), 16) + gid


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--distro", default="jazzy")
    ap.add_argument("--poses")
    ap.add_argument("--start-ns", type=int)
    ap.add_argument("--pose-topic", default="/odom")
    ap.add_argument("--garbage", type=int, default=0)
    ap.add_argument("--tokens-at", type=float, default=2.0)
    args = ap.parse_args()

    store = typestore()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)

    report = {kind: {"count": 0, "faults": [], "keys": []} for kind in TOPICS}
    last_seq = {}

    def listener(kind, type_name):
        def on_sample(sample):
            r = report[kind]
            key = str(sample.key_expr)
            if key not in r["keys"]:
                r["keys"].append(key)
            att = sample.attachment
            att = bytes(att.to_bytes()) if att is not None else b""
            if len(att) != 33 or att[16] != 16:
                r["faults"].append(f"attachment of {len(att)} bytes")
            else:
                seq = struct.unpack_from("<q", att, 0)[0]
                gid = att[17:].hex()
                if last_seq.get(gid, 0) >= seq:
                    r["faults"].append(f"sequence {seq} after {last_seq.get(gid)}")
                last_seq[gid] = seq
            try:
                msg = store.deserialize_cdr(bytes(sample.payload.to_bytes()), type_name)
            except Exception as e:  # a payload that is not the type is the bridge's fault
                r["faults"].append(f"not a {type_name}: {e}")
                return
            r["count"] += 1
            r["last"] = summary(kind, msg)

        return on_sample

    subscribers = []
    for kind, (topic, type_name) in TOPICS.items():
        key = f"{args.domain}/{topic}/{dds_name(type_name)}/*"
        subscribers.append(session.declare_subscriber(key, listener(kind, type_name)))

    started = time.monotonic()
    tokens = []

    def ask_tokens():
        # Once the bridge is up: `--tokens-at` seconds after the start.
        while time.monotonic() - started < args.tokens_at:
            time.sleep(0.05)
        replies = session.liveliness().get(f"@ros2_lv/{args.domain}/**")
        tokens.extend(str(r.ok.key_expr) for r in replies if r.ok)

    asker = threading.Thread(target=ask_tokens)
    asker.start()
    published = {"poses": 0, "garbage": 0}
    rows = []
    if args.poses:
        with open(args.poses) as f:
            rows = [[float(v) for v in row] for row in list(csv.reader(f))[1:]]
        ty = "nav_msgs/msg/Odometry"
        hash_ = store.hash_rihs01(ty) if args.distro == "jazzy" else "TypeHashNotSupported"
        key = f"{args.domain}/{args.pose_topic.strip('/')}/{dds_name(ty)}/{hash_}"
        pose_pub = session.declare_publisher(key)
        gid = bytes(range(16))
        seq = 0
        # Once the bridge is up, half a second before the flight.
        while time.monotonic_ns() < args.start_ns - 500_000_000:
            time.sleep(0.01)
        for _ in range(args.garbage):
            seq += 1
            pose_pub.put(b"\x00\x01\x00\x00 not an odometry", attachment=attachment(seq, gid))
            published["garbage"] += 1
        T = store.types
        t0 = rows[0][0]
        offset = time.time_ns() - time.monotonic_ns()
        cov = np.zeros(36, dtype=np.float64)
        for row in rows:
            due = args.start_ns + int(row[0] - t0)
            while time.monotonic_ns() < due:
                time.sleep(min(0.002, max(0.0, (due - time.monotonic_ns()) / 1e9)))
            stamp_ns = due + offset
            header = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](
                    sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
                ),
                frame_id="world",
            )
            point = T["geometry_msgs/msg/Point"](x=row[1], y=row[2], z=row[3])
            quat = T["geometry_msgs/msg/Quaternion"](x=row[5], y=row[6], z=row[7], w=row[4])
            vec = T["geometry_msgs/msg/Vector3"]
            msg = T["nav_msgs/msg/Odometry"](
                header=header,
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=point, orientation=quat),
                    covariance=cov,
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)
                    ),
                    covariance=cov,
                ),
            )
            seq += 1
            pose_pub.put(bytes(store.serialize_cdr(msg, ty)), attachment=attachment(seq, gid))
            published["poses"] += 1

    asker.join()
    while time.monotonic() - started < args.seconds:
        time.sleep(0.05)
    report["tokens"] = sorted(tokens)
    report["published"] = published
    for s in subscribers:
        s.undeclare()
    session.close()
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
