#!/usr/bin/env bash
# Installs gatelight on the board (run as root from the unpacked tarball of build.sh, or
# from the repository with GATELIGHT_BIN naming the binary) and starts it under systemd.
#
#   install.sh [--root DIR] [--replay] [--recording DIR] [--no-recording] [--no-start]
#
#   --root DIR       install into DIR instead of / (a staging root: no user is created,
#                    nothing is started; build.sh --test verifies the unit there)
#   --replay         the board's pipeline replays the recording in a loop
#                    (pipeline-replay.toml) instead of flying on the CSI camera and the
#                    flight controller (pipeline.toml)
#   --recording DIR  the recorded sequence the learner's memory starts from and the replay
#                    plays (copied); without it a 30 s synthetic flight is rendered
#   --no-recording   neither (a recording is put in /var/lib/gatelight/recording later)
#   --no-start       install and enable, but do not start now
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
top="$(cd "$here/../.." && pwd)"

root="" recording="" render=1 start=1 pipeline=pipeline.toml
while [ $# -gt 0 ]; do
    case "$1" in
        --root) root="$2"; shift ;;
        --replay) pipeline=pipeline-replay.toml ;;
        --recording) recording="$2"; shift ;;
        --no-recording) render=0 ;;
        --no-start) start=0 ;;
        -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

bin="${GATELIGHT_BIN:-$top/bin/gatelight}"
[ -x "$bin" ] || { echo "install.sh: no gatelight binary at $bin (set GATELIGHT_BIN)" >&2; exit 1; }
docs="$top/docs"

opt="$root/opt/gatelight"
etc="$root/etc/gatelight"
state="$root/var/lib/gatelight"
unit_dir="$root/etc/systemd/system"
install -d "$opt/bin" "$opt/docs" "$etc" "$state/state" "$unit_dir"
install -m 0755 "$bin" "$opt/bin/gatelight"
install -m 0755 "$here/check-shm.sh" "$opt/bin/gatelight-check-shm"
cp -r "$top/models" "$top/config" "$opt/"
for f in DEPLOY.md IPC.md; do
    [ -f "$docs/$f" ] && install -m 0644 "$docs/$f" "$opt/docs/$f"
done
# A pipeline the team has tuned on this board is kept, and so is its camera's
# calibration (the lab camera's until the team calibrates its own).
if [ -f "$etc/pipeline.toml" ]; then
    echo "install.sh: keeping $etc/pipeline.toml (the new one is pipeline.toml.new)"
    install -m 0644 "$here/$pipeline" "$etc/pipeline.toml.new"
else
    install -m 0644 "$here/$pipeline" "$etc/pipeline.toml"
fi
[ -f "$etc/camera.toml" ] ||
    install -m 0644 "$top/config/cameras/lab-1440x1080.toml" "$etc/camera.toml"
[ -f "$etc/gatelight.env" ] || printf '%s\n' \
    "# Overrides for gatelight.service, e.g.:" \
    "# RUST_LOG=debug" \
    "# GATELIGHT_SHM_MIN_MB=512" >"$etc/gatelight.env"
install -m 0644 "$here/gatelight.service" "$unit_dir/gatelight.service"

if [ -n "$recording" ]; then
    rm -rf "$state/recording"
    cp -r "$recording" "$state/recording"
    "$opt/bin/gatelight" check "$state/recording"
elif [ "$render" = 1 ] && [ ! -d "$state/recording" ]; then
    synth="$state/synth"
    "$opt/bin/gatelight" synth --out "$synth" --samples 900 --levels 100 --seed 7 \
        --frame-rate 30 --clip-frames 900
    mv "$synth/light-100" "$state/recording"
    rm -rf "$synth"
fi

if [ -n "$root" ]; then
    echo "installed into $root"
    exit 0
fi
id gatelight >/dev/null 2>&1 ||
    useradd --system --home-dir /var/lib/gatelight --shell /usr/sbin/nologin \
        --groups video,dialout gatelight
chown -R gatelight:gatelight /var/lib/gatelight
systemctl daemon-reload
systemctl enable gatelight.service
if [ "$start" = 1 ]; then
    systemctl restart gatelight.service
    systemctl --no-pager status gatelight.service || true
fi
echo "gatelight installed; follow it with: journalctl -fu gatelight," \
    "gatelight monitor --domain gatelight"
