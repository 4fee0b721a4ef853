#!/usr/bin/env bash
# The shipped example, end to end on the default Vulkan device (lavapipe without a GPU):
# ground-truth views of the spot cow, its SDF grid, the mesh extracted from it (GLB), and its
# score against the original mesh. Outputs land in ${1:-out/spot}.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-out/spot}"
mkdir -p "$out"
cargo build --release --quiet
bin=target/release/dimer
mesh=tests/data/spot/spot.obj
"$bin" info | sed -n '1,4p'
"$bin" render "$mesh" --views zero123pp --res 256 --out "$out/views"
"$bin" sdf "$mesh" --res 64 --out "$out/spot.sdf"
"$bin" extract "$out/spot.sdf" --method dmc --out "$out/spot.glb"
"$bin" eval --pred "$out/spot.glb" --gt "$mesh" --out "$out/eval"
echo "demo: views and contact sheet in $out/views, mesh $out/spot.glb, scores in $out/eval"
