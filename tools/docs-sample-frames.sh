#!/usr/bin/env bash
# Regenerates docs/images/: one frame of the same flight at each light level, raw
# (320x240, as stored) and pencil-filtered at the model input (160x120).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release/gatelight
cargo build --release -p gatelight
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$bin" synth --out "$tmp/d" --samples 150 --same-flights --seed 4 > /dev/null
frame=000013
for level in 100 050 040 020 010; do
  cp "$tmp/d/light-$level/frames/$frame.png" "docs/images/light-$level.png"
  "$bin" filter "docs/images/light-$level.png" --resize 160x120 --out "$tmp/p" > /dev/null
  cp "$tmp/p/light-$level.png" "docs/images/light-$level-pencil.png"
done
echo "docs/images/: frame $frame of seed 4 at every level"
# One frame of each of six layouts at full light (variety, docs/DATA.md).
"$bin" synth --out "$tmp/v" --samples 312 --levels 100 --seed 4 > /dev/null
for i in 0 1 2 3 4 5; do
  cp "$tmp/v/light-100/frames/$(printf '%06d' $((i * 52 + 10))).png" "docs/images/variety-$i.png"
done
echo "docs/images/variety-*.png: frame 10 of each of six layouts of seed 4"
