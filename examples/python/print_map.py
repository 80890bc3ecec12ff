"""Prints the live gate map of a running gatelight stack (docs/IPC.md).

    python print_map.py --domain demo [--updates N]

Needs the `iceoryx2` package of the stack's version (pip install "iceoryx2==0.10.*").
The ctypes structures mirror ipc/src/messages.rs byte for byte.
"""

import argparse
import ctypes
import sys

import iceoryx2 as iox2

MAX_GATES = 16
LAYOUT_VERSION = 6


class Stamps(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint64) for name in (
        "capture_ns", "camera_ns", "pencil_ns", "infer_ns", "pose_ns", "mapper_ns")]

    @staticmethod
    def type_name() -> str:
        return "gatelight::Stamps"


class MapGate(ctypes.Structure):
    _fields_ = [
        ("id", ctypes.c_uint32),
        ("observations", ctypes.c_uint32),
        ("position", ctypes.c_double * 3),
        ("yaw", ctypes.c_double),
        ("variance", ctypes.c_double * 4),
    ]

    @staticmethod
    def type_name() -> str:
        return "gatelight::MapGate"


class GateMap(ctypes.Structure):
    _fields_ = [
        ("version", ctypes.c_uint32),
        ("count", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("stamps", Stamps),
        ("updates", ctypes.c_uint64),
        ("items", MapGate * MAX_GATES),
    ]

    @staticmethod
    def type_name() -> str:
        return "gatelight::GateMap"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", required=True, help="the stack's --domain")
    parser.add_argument("--updates", type=int, default=0,
                        help="stop after this many map updates (0: run until interrupted)")
    parser.add_argument("--timeout-s", type=float, default=0,
                        help="give up after this many seconds without an update (0: never)")
    args = parser.parse_args()
    assert ctypes.sizeof(GateMap) == 1224, "layout differs from docs/IPC.md"

    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"gl_{args.domain}_")
    node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)
    service = (
        node.service_builder(iox2.ServiceName.new("gatelight/map"))
        .publish_subscribe(GateMap)
        .open_or_create()
    )
    subscriber = service.subscriber_builder().create()
    seen, idle = 0, 0.0
    cycle = 0.1
    try:
        while args.updates == 0 or seen < args.updates:
            node.wait(iox2.Duration.from_millis(int(cycle * 1000)))
            latest = None
            while (sample := subscriber.receive()) is not None:
                latest = sample.payload().contents
                # Copy out before the sample goes back to the publisher.
                latest = GateMap.from_buffer_copy(bytes(latest))
            if latest is None:
                idle += cycle
                if args.timeout_s and idle > args.timeout_s:
                    print("no map update", file=sys.stderr)
                    return 1
                continue
            idle = 0.0
            if latest.version != LAYOUT_VERSION:
                print(f"layout version {latest.version}, expected {LAYOUT_VERSION}", file=sys.stderr)
                return 1
            seen += 1
            print(f"map after frame {latest.seq}: {latest.count} gates, {latest.updates} updates")
            for g in latest.items[: latest.count]:
                x, y, z = g.position
                print(f"  gate {g.id:2}: ({x:6.2f}, {y:6.2f}, {z:5.2f}) m, "
                      f"yaw {g.yaw:5.2f} rad, {g.observations} observations")
            sys.stdout.flush()
    except iox2.NodeWaitFailure:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
