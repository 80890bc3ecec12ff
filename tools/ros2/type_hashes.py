"""The ROS 2 type hashes (REP 2011's RIHS01) of the types the bridge speaks, as rmw_zenoh
puts them in key expressions on Jazzy and later.

rosbags computes each hash from its own copy of the message definitions (its `ros2_jazzy`
type store: common_interfaces and rcl_interfaces as Jazzy ships them). vision_msgs is not
in that store: its definitions below are vision_msgs 4.1.1's (ros-perception/vision_msgs,
branch ros2, vision_msgs/msg/*.msg, the version Humble and Jazzy ship), comments left out.

Usage: python type_hashes.py  -> one `type<TAB>hash` line per type, the bridge's table.
"""

import sys

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

VISION_MSGS_4_1_1 = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/Detection2D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
        "BoundingBox2D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nDetection2D[] detections\n",
}

TYPES = [
    "geometry_msgs/msg/PoseArray",
    "geometry_msgs/msg/PoseStamped",
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/Image",
    "diagnostic_msgs/msg/DiagnosticArray",
    "vision_msgs/msg/Detection2DArray",
    # Not spoken by the bridge: the one hash that rmw_zenoh's design document quotes,
    # checked so that a wrong computation shows.
    "std_msgs/msg/String",
]


def typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    for name, text in VISION_MSGS_4_1_1.items():
        store.register(get_types_from_msg(text, name))
    return store


def main():
    store = typestore()
    for name in TYPES:
        print(f"{name}\t{store.hash_rihs01(name)}")


if __name__ == "__main__":
    sys.exit(main())
