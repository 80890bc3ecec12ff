#!/usr/bin/env bash
# Cross-builds gatelight for the Jetson (aarch64-unknown-linux-gnu) on an x86-64 Debian or
# Ubuntu host, with the live camera (the `gstreamer` feature) linked against Debian's
# arm64 GStreamer, optionally proves the build under qemu-user, and packs a tarball with
# the binary, the configs, the shipped weights, the unit and the install script. The ROS 2
# bridge (the `ros2` feature, pure Rust) is built in.
#
#   deploy/jetson/build.sh [--install-deps] [--test] [--features cuda] [--no-gstreamer]
#                          [--out DIR]
#
#   --install-deps  apt-get the cross toolchain, qemu-user-static and (multiarch) the
#                   arm64 GStreamer libraries; rustup the target
#   --test          under qemu-user: the vision, network, dataset, ipc and sensors tests, a
#                   short `gatelight run` of every stage, the board's live pipeline on
#                   GStreamer's test source, and `systemd-analyze verify` of the unit
#                   installed into a staging root
#   --features F    more cargo features of the binary (`cuda`: the GPU path; needs nvcc)
#   --no-gstreamer  without the live camera (no arm64 GStreamer needed; the board can
#                   then only replay: install.sh --replay)
#   --out DIR       where the tarball goes [default: target/jetson]
#
# docs/DEPLOY.md records what this printed on the build machine.
set -euo pipefail
cd "$(dirname "$0")/../.."

TARGET=aarch64-unknown-linux-gnu
MULTIARCH=/usr/lib/aarch64-linux-gnu
install_deps=0 test=0 features="ros2" gstreamer=1 out=target/jetson
while [ $# -gt 0 ]; do
    case "$1" in
        --install-deps) install_deps=1 ;;
        --test) test=1 ;;
        --features) features="ros2,$2"; shift ;;
        --no-gstreamer) gstreamer=0 ;;
        --out) out="$2"; shift ;;
        -h|--help) sed -n '2,22p' "$0"; exit 0 ;;
        *) echo "build.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

step() { echo; echo "== $*"; }

# Debian's arm64 GStreamer runtime (and its arm64 libc) installs beside the host's by
# multiarch; its arm64 -dev packages do not (they conflict with the host's), so their
# .pc files and link names are unpacked into a sysroot of their own, which pkg-config
# reads (PKG_CONFIG_SYSROOT_DIR) and the linker follows to the multiarch libraries.
GST_RUNTIME=(libgstreamer1.0-0:arm64 libgstreamer-plugins-base1.0-0:arm64
    gstreamer1.0-plugins-base:arm64)
GST_DEV=(libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev libglib2.0-dev
    libpcre2-dev libffi-dev libmount-dev libselinux1-dev libblkid-dev libsepol-dev
    libunwind-dev libdw-dev libelf-dev zlib1g-dev liblzma-dev liborc-0.4-dev)
gst_sysroot="$PWD/target/jetson/gst-sysroot"

if [ "$install_deps" = 1 ]; then
    step "cross toolchain and emulator"
    apt-get install -y --no-install-recommends \
        gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static systemd file
    if [ "$gstreamer" = 1 ]; then
        step "arm64 GStreamer (multiarch)"
        dpkg --add-architecture arm64
        apt-get update
        apt-get install -y --no-install-recommends "${GST_RUNTIME[@]}"
    fi
    rustup target add "$TARGET"
fi
for tool in aarch64-linux-gnu-gcc; do
    command -v "$tool" >/dev/null || {
        echo "build.sh: $tool not found; run with --install-deps (Debian: gcc-aarch64-linux-gnu)" >&2
        exit 1
    }
done
rustup target list --installed 2>/dev/null | grep -qx "$TARGET" || {
    echo "build.sh: the Rust target $TARGET is not installed; run with --install-deps" >&2
    exit 1
}

if [ "$gstreamer" = 1 ]; then
    [ -e "$MULTIARCH/libgstreamer-1.0.so.0" ] && [ -e "$MULTIARCH/libgstapp-1.0.so.0" ] || {
        echo "build.sh: Debian's arm64 GStreamer is not installed; run with --install-deps" \
            "(or --no-gstreamer)" >&2
        exit 1
    }
    if [ ! -f "$gst_sysroot/.unpacked" ]; then
        step "arm64 GStreamer development files into $gst_sysroot"
        debs=$(mktemp -d)
        chmod 777 "$debs" # apt downloads as its own user, _apt
        (cd "$debs" && apt-get download "${GST_DEV[@]/%/:arm64}")
        rm -rf "$gst_sysroot"
        mkdir -p "$gst_sysroot"
        for deb in "$debs"/*.deb; do dpkg-deb -x "$deb" "$gst_sysroot"; done
        rm -rf "$debs"
        # The link names point at runtime libraries the -dev packages do not hold.
        for link in "$gst_sysroot$MULTIARCH"/*.so; do
            [ -L "$link" ] && [ ! -e "$link" ] &&
                ln -sfn "$MULTIARCH/$(basename "$(readlink "$link")")" "$link"
        done
        touch "$gst_sysroot/.unpacked"
    fi
    export PKG_CONFIG_ALLOW_CROSS=1
    export PKG_CONFIG_SYSROOT_DIR_aarch64_unknown_linux_gnu="$gst_sysroot"
    export PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu="$gst_sysroot$MULTIARCH/pkgconfig:$gst_sysroot/usr/share/pkgconfig"
    features="gstreamer${features:+,$features}"
fi
feature_args=()
[ -n "$features" ] && feature_args=(--features "$features")

# qemu-user runs the aarch64 binary with Debian's arm64 loader and libc where multiarch
# installed them (GStreamer needs them); otherwise with the cross toolchain's. Never the
# cross loader with the multiarch libc: a mismatched pair hangs in pthread_create.
QEMU="qemu-aarch64-static"
[ -e /lib/ld-linux-aarch64.so.1 ] || export QEMU_LD_PREFIX=/usr/aarch64-linux-gnu

step "cargo build --release --target $TARGET -p gatelight ${feature_args[*]}"
# The linker and the qemu runner come from .cargo/config.toml.
time cargo build --release --target "$TARGET" -p gatelight "${feature_args[@]}"
bin="target/$TARGET/release/gatelight"
file "$bin"

if [ "$test" = 1 ]; then
    command -v qemu-aarch64-static >/dev/null || {
        echo "build.sh: qemu-aarch64-static not found; run with --install-deps" >&2
        exit 1
    }
    # Children of the binary (test children, stages) go through qemu too: no binfmt_misc.
    export GATELIGHT_EXEC_WRAPPER="$QEMU"

    # GStreamer scans its plugins in the process: its scanner helper is an aarch64
    # program that the kernel cannot start here.
    export GST_REGISTRY_FORK=no

    step "tests under qemu-user: vision, network, dataset, ipc, sensors (and the live camera's build)"
    sensor_features=()
    [ "$gstreamer" = 1 ] && sensor_features=(-p gatelight-live-camera --features gatelight-live-camera/gstreamer)
    time cargo test --release --target "$TARGET" \
        -p gatelight-vision -p gatelight-network -p gatelight-dataset -p gatelight-ipc -p gatelight-sensors \
        "${sensor_features[@]}"

    step "a short gatelight run under qemu-user (every stage, 60 frames)"
    work=$(mktemp -d)
    trap 'rm -rf "$work"' EXIT
    time $QEMU "$bin" run --frames 60 --cache "$work/cache" --domain "jetson-qemu-$$" \
        --summary-json "$work/summary.json"
    python3 - "$work/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["frames_captured"] == 60, s["frames_captured"]
for name in ["camera", "pencil", "infer", "pose", "mapper"]:
    st = s["stages"][name]
    assert st["frames_out"] > 0, (name, st)
    assert st["restarts"] == 0, (name, st)
assert not s["given_up"], s["given_up"]
print("every stage moved frames under qemu:",
      {k: v["frames_out"] for k, v in s["stages"].items()})
PY
    leftover=$(ls /dev/shm | grep -c "jetson-qemu-$$" || true)
    [ "$leftover" = 0 ] || { echo "build.sh: $leftover shared-memory files left" >&2; exit 1; }

    if [ "$gstreamer" = 1 ]; then
        step "the board's live pipeline under qemu-user, on GStreamer's test source (10 s)"
        live_root="$work/live-root"
        GATELIGHT_BIN="$bin" deploy/jetson/install.sh --root "$live_root" --no-recording >/dev/null
        # What only the board has is swapped for what stands in for it: the CSI camera
        # for videotestsrc at 320x240 and 30 Hz (emulated, a full-size frame takes
        # seconds), the UART for a UDP port no flight controller sends to; the board's
        # cores and real-time priorities are left out.
        sed -e "s|/etc/gatelight|$live_root/etc/gatelight|g" \
            -e 's|"--source", "csi", "--sensor-id", "0"|"--source", "test"|' \
            -e 's|"1440", "--height", "1080", "--fps", "60"|"320", "--height", "240", "--fps", "30"|' \
            -e 's|serial:/dev/ttyTHS0:921600|udpin:127.0.0.1:0|' \
            -e '/^cpus = /d' -e '/^realtime_priority = /d' \
            "$live_root/etc/gatelight/pipeline.toml" >"$work/live.toml"
        for swapped in '"--source", "test"' '"--fps", "30"' 'udpin:'; do
            grep -qF "$swapped" "$work/live.toml" || {
                echo "build.sh: the board's pipeline changed; $swapped not swapped in" >&2
                exit 1
            }
        done
        # The learner's memory starts from the recording the run above rendered.
        time $QEMU "$bin" run --pipeline "$work/live.toml" --frames 60 --cache "$work/cache" \
            --duration 10 --domain "jetson-qemu-live-$$" --state-dir "$work/state" \
            --summary-json "$work/live.json"
        python3 - "$work/live.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
for name in ["camera", "odometry", "pencil", "infer", "pose", "mapper", "learner"]:
    st = s["stages"][name]
    assert st["restarts"] == 0, (name, st)
for name in ["camera", "pencil", "infer"]:
    assert s["stages"][name]["frames_out"] > 0, (name, s["stages"][name])
pose = s["stages"]["pose"]
assert pose["frames_out"] == 0 and pose["no_pose"] > 0, pose
assert not s["given_up"], s["given_up"]
print("the board's live pipeline ran under qemu:",
      {k: v["frames_out"] for k, v in s["stages"].items()},
      "frames without a pose:", pose["no_pose"])
PY
        leftover=$(ls /dev/shm | grep -c "jetson-qemu-live-$$" || true)
        [ "$leftover" = 0 ] || { echo "build.sh: $leftover shared-memory files left" >&2; exit 1; }
    fi

    step "the unit, installed into a staging root, checked by systemd-analyze verify"
    stage="$work/root"
    GATELIGHT_BIN="$bin" deploy/jetson/install.sh --root "$stage" --no-recording
    # The unit names /opt/gatelight: verified with those paths moved into the staging
    # root (`--root` would need a whole system's units beside it).
    sed "s|/opt/gatelight|$stage/opt/gatelight|g" "$stage/etc/systemd/system/gatelight.service" \
        >"$work/gatelight.service"
    said=$(systemd-analyze verify "$work/gatelight.service" 2>&1) || true
    [ -z "$said" ] || { echo "$said" >&2; echo "build.sh: the unit does not verify" >&2; exit 1; }
    echo "systemd-analyze verify gatelight.service: no complaints"
fi

step "tarball"
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
name="gatelight-$version-$TARGET${features:+-${features//,/+}}"
pack="$out/$name"
rm -rf "$pack"
mkdir -p "$pack/bin" "$pack/deploy/jetson" "$pack/docs"
aarch64-linux-gnu-strip -o "$pack/bin/gatelight" "$bin"
cp -r config models "$pack/"
cp deploy/jetson/{gatelight.service,pipeline.toml,pipeline-replay.toml,install.sh,check-shm.sh} \
    "$pack/deploy/jetson/"
cp docs/DEPLOY.md docs/IPC.md docs/SENSORS.md README.md "$pack/docs/"
tar -C "$out" -czf "$out/$name.tar.gz" "$name"
ls -l "$out/$name.tar.gz"
echo "install on the board: tar xzf $name.tar.gz && sudo $name/deploy/jetson/install.sh"
