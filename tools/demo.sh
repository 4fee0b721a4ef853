#!/usr/bin/env bash
# The shipped example, end to end on the default Vulkan device (lavapipe without a GPU):
# ground-truth views of the spot cow, its SDF grid, the mesh extracted from it (GLB), its score
# against the original mesh, and the DiMeR network run on the rendered views with freshly
# initialised (untrained) `tiny` weights saved to and loaded from safetensors (that mesh is noise:
# the run proves the pipeline), then the shipped trained geometry model on the same object, scored
# beside the visual-hull baseline; last, `dimer fit` recovers the cow from six framed views by
# optimisation through the differentiable renderer (a few minutes on lavapipe), scored too.
# Outputs land in ${1:-out/spot}.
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
"$bin" render "$mesh" --views demo4 --res 64 --out "$out/demo4"
"$bin" init-weights --config tiny --seed 0 --out "$out/tiny-untrained.safetensors"
"$bin" reconstruct --normals "$out/demo4" --rgb "$out/demo4" --cameras "$out/demo4/cameras.json" \
  --weights "$out/tiny-untrained.safetensors" --texture-weights "$out/tiny-untrained.safetensors" \
  --out "$out/reconstruct-untrained.glb"
# The shipped geometry model (assets/models, trained by `dimer train`, see its README) on the six
# zero123pp views, scored against the original next to the visual hull of the same views' masks.
model=assets/models/dimer-mini-geometry-v0.safetensors
mkdir -p "$out/trained" "$out/hull"
"$bin" reconstruct --normals "$out/views" --cameras "$out/views/cameras.json" --weights "$model" --grid-res 64 \
  --out "$out/trained/spot.glb"
"$bin" baseline "$out/views" --kind hull --grid 64 --out "$out/hull/spot.glb"
"$bin" eval --pred "$out/trained/spot.glb" --gt "$mesh" --out "$out/eval-trained"
"$bin" eval --pred "$out/hull/spot.glb" --gt "$mesh" --out "$out/eval-hull"
# dimer fit: six zero123pp views framed so nothing is clipped, a short coarse-to-fine schedule.
"$bin" render "$mesh" --views zero123pp --res 256 --frame fit --out "$out/views-framed"
"$bin" fit "$out/views-framed" --stages 48:80:128,96:60:256 --out "$out/fit/spot.glb"
"$bin" eval --pred "$out/fit/spot.glb" --gt "$mesh" --out "$out/eval-fit"
echo "demo: views and contact sheet in $out/views, mesh $out/spot.glb, scores and sheet in $out/eval,"
echo "      untrained-network mesh $out/reconstruct-untrained.glb, trained-model mesh $out/trained/spot.glb"
echo "      (scored in $out/eval-trained, beside the visual hull in $out/eval-hull),"
echo "      the fitted mesh $out/fit/spot.glb (scored in $out/eval-fit; loss curve in $out/fit/spot.glb.fit)"
