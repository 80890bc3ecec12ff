"""Writes a recorded sequence as a rosbag2 MCAP flight, the way a team's drone records
one, with mcap-ros2-support (an implementation of ROS 2's CDR and of rosbag2's MCAP
profile that shares no code with gatelight). tests/e2e/rosbag.rs imports the bag again.

    python write_bag.py SEQUENCE_DIR OUT.mcap [--image raw|bgr|mono|png|jpeg] [--pose odometry|pose|transform]

Topics: /camera/image_raw (sensor_msgs/msg/Image, rgb8; bgr8 or mono8 with --image bgr
or mono) or /camera/image_raw/compressed (sensor_msgs/msg/CompressedImage, the frame's
own PNG bytes, or JPEG at quality 95); the drone's pose at each frame's time on /odom
(nav_msgs/msg/Odometry), /drone/pose (geometry_msgs/msg/PoseStamped) or /vicon/drone
(geometry_msgs/msg/TransformStamped); and /status (std_msgs/msg/String), which an
import ignores. Stamps are the sequence's times plus T0_NS, as a real clock gives.
"""

import argparse
import csv
import io
import os

from mcap_ros2.writer import Writer
from PIL import Image

T0_NS = 1_765_000_000_000_000_000

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
POINT = "float64 x\nfloat64 y\nfloat64 z\n"
QUAT = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
POSE = "Point position\nQuaternion orientation\n"
TWIST = "Vector3 linear\nVector3 angular\n"


def msgdef(main, deps):
    """A ROS 2 message definition with its dependencies, as rosbag2 stores it."""
    text = main
    for name, body in deps:
        text += "=" * 80 + "\nMSG: " + name + "\n" + body
    return text


STAMPED = [("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)]
GEOMETRY = [
    ("geometry_msgs/Point", POINT),
    ("geometry_msgs/Quaternion", QUAT),
    ("geometry_msgs/Vector3", POINT),
]

DEFS = {
    "sensor_msgs/msg/Image": msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
        STAMPED,
    ),
    "sensor_msgs/msg/CompressedImage": msgdef(
        "std_msgs/Header header\nstring format\nuint8[] data\n", STAMPED
    ),
    "nav_msgs/msg/Odometry": msgdef(
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        STAMPED
        + [
            ("geometry_msgs/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n"),
            ("geometry_msgs/Pose", POSE),
            ("geometry_msgs/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n"),
            ("geometry_msgs/Twist", TWIST),
        ]
        + GEOMETRY,
    ),
    "geometry_msgs/msg/PoseStamped": msgdef(
        "std_msgs/Header header\nPose pose\n",
        STAMPED + [("geometry_msgs/Pose", POSE)] + GEOMETRY,
    ),
    "geometry_msgs/msg/TransformStamped": msgdef(
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
        STAMPED
        + [("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n")]
        + GEOMETRY,
    ),
    "std_msgs/msg/String": "string data\n",
}


def header(t_ns, frame_id):
    return {
        "stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000},
        "frame_id": frame_id,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sequence")
    ap.add_argument("out")
    ap.add_argument("--image", default="raw", choices=["raw", "bgr", "mono", "png", "jpeg"])
    ap.add_argument("--pose", default="odometry", choices=["odometry", "pose", "transform"])
    a = ap.parse_args()

    with open(os.path.join(a.sequence, "poses.csv")) as f:
        rows = list(csv.DictReader(f))

    with open(a.out, "wb") as f:
        w = Writer(f)
        schemas = {name: w.register_msgdef(name, text) for name, text in DEFS.items()}
        for i, row in enumerate(rows):
            t = T0_NS + int(row["t_ns"])
            p = {k: float(row[k]) for k in ("x", "y", "z")}
            q = {k: float(row["q" + k]) for k in ("x", "y", "z", "w")}
            pose = {"position": p, "orientation": q}
            if a.pose == "odometry":
                cov = [0.0] * 36
                for d in range(6):
                    cov[d * 7] = 1e-4
                w.write_message(
                    "/odom",
                    schemas["nav_msgs/msg/Odometry"],
                    {
                        "header": header(t, "world"),
                        "child_frame_id": "base_link",
                        "pose": {"pose": pose, "covariance": cov},
                        "twist": {
                            "twist": {
                                "linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0},
                            },
                            "covariance": [0.0] * 36,
                        },
                    },
                    log_time=t,
                    publish_time=t,
                    sequence=i,
                )
            elif a.pose == "pose":
                w.write_message(
                    "/drone/pose",
                    schemas["geometry_msgs/msg/PoseStamped"],
                    {"header": header(t, "world"), "pose": pose},
                    log_time=t,
                    publish_time=t,
                    sequence=i,
                )
            else:
                w.write_message(
                    "/vicon/drone",
                    schemas["geometry_msgs/msg/TransformStamped"],
                    {
                        "header": header(t, "world"),
                        "child_frame_id": "drone",
                        "transform": {"translation": p, "rotation": q},
                    },
                    log_time=t,
                    publish_time=t,
                    sequence=i,
                )

            frame = os.path.join(a.sequence, "frames", f"{i:06d}.png")
            # The camera's message arrives a little after its exposure, as on a drone.
            log = t + 4_000_000
            if a.image in ("png", "jpeg"):
                if a.image == "png":
                    with open(frame, "rb") as img:
                        data = img.read()
                else:
                    buf = io.BytesIO()
                    Image.open(frame).convert("RGB").save(buf, format="JPEG", quality=95)
                    data = buf.getvalue()
                w.write_message(
                    "/camera/image_raw/compressed",
                    schemas["sensor_msgs/msg/CompressedImage"],
                    {"header": header(t, "camera"), "format": a.image, "data": data},
                    log_time=log,
                    publish_time=log,
                    sequence=i,
                )
            else:
                img = Image.open(frame)
                mode, encoding, channels = {
                    "raw": ("RGB", "rgb8", 3),
                    "bgr": ("RGB", "bgr8", 3),
                    "mono": ("L", "mono8", 1),
                }[a.image]
                img = img.convert(mode)
                data = img.tobytes()
                if a.image == "bgr":
                    b = bytearray(data)
                    b[0::3], b[2::3] = data[2::3], data[0::3]
                    data = bytes(b)
                w.write_message(
                    "/camera/image_raw",
                    schemas["sensor_msgs/msg/Image"],
                    {
                        "header": header(t, "camera"),
                        "height": img.height,
                        "width": img.width,
                        "encoding": encoding,
                        "is_bigendian": 0,
                        "step": img.width * channels,
                        "data": data,
                    },
                    log_time=log,
                    publish_time=log,
                    sequence=i,
                )
            if i % 10 == 0:
                w.write_message(
                    "/status",
                    schemas["std_msgs/msg/String"],
                    {"data": f"frame {i}"},
                    log_time=log,
                    publish_time=log,
                    sequence=i // 10,
                )
        w.finish()


if __name__ == "__main__":
    main()
