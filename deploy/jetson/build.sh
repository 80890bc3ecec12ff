#!/usr/bin/env bash
# Cross-builds gatelight for the Jetson (aarch64-unknown-linux-gnu) on an x86-64 Debian or
# Ubuntu host, optionally proves the build under qemu-user, and packs a tarball with the
# binary, the configs, the shipped weights, the unit and the install script.
#
#   deploy/jetson/build.sh [--install-deps] [--test] [--features cuda] [--out DIR]
#
#   --install-deps  apt-get the cross toolchain and qemu-user-static, rustup the target
#   --test          under qemu-user: the perception, dataset and ipc tests, a short
#                   `gatelight run` of every stage, and `systemd-analyze verify` of the
#                   unit installed into a staging root
#   --features F    cargo features of the binary (`cuda`: the GPU path; needs nvcc)
#   --out DIR       where the tarball goes [default: target/jetson]
#
# docs/DEPLOY.md records what this printed on the build machine.
set -euo pipefail
cd "$(dirname "$0")/../.."

TARGET=aarch64-unknown-linux-gnu
SYSROOT=/usr/aarch64-linux-gnu
QEMU="qemu-aarch64-static -L $SYSROOT"
install_deps=0 test=0 features="" out=target/jetson
while [ $# -gt 0 ]; do
    case "$1" in
        --install-deps) install_deps=1 ;;
        --test) test=1 ;;
        --features) features="$2"; shift ;;
        --out) out="$2"; shift ;;
        -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
        *) echo "build.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

step() { echo; echo "== $*"; }

if [ "$install_deps" = 1 ]; then
    step "cross toolchain and emulator"
    apt-get install -y --no-install-recommends \
        gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user-static systemd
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

feature_args=()
[ -n "$features" ] && feature_args=(--features "$features")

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

    step "tests under qemu-user: perception, dataset, ipc"
    time cargo test --release --target "$TARGET" \
        -p gatelight-perception -p gatelight-dataset -p gatelight-ipc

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
name="gatelight-$version-$TARGET${features:+-$features}"
pack="$out/$name"
rm -rf "$pack"
mkdir -p "$pack/bin" "$pack/deploy/jetson" "$pack/docs"
aarch64-linux-gnu-strip -o "$pack/bin/gatelight" "$bin"
cp -r config models "$pack/"
cp deploy/jetson/{gatelight.service,pipeline.toml,install.sh,check-shm.sh} "$pack/deploy/jetson/"
cp docs/DEPLOY.md docs/IPC.md README.md "$pack/docs/"
tar -C "$out" -czf "$out/$name.tar.gz" "$name"
ls -l "$out/$name.tar.gz"
echo "install on the board: tar xzf $name.tar.gz && sudo $name/deploy/jetson/install.sh"
