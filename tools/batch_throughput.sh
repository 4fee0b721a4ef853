#!/usr/bin/env bash
# The batch throughput table (docs/batch.md): renders zero123++ views of the meshes of MESH_DIR
# (default ../shared/data/meshes, else the shipped spot), then times `dimer batch` over them in
# each mode and prints items/min and the seconds per item by stage of every run.
#   tools/batch_throughput.sh OUT [MESH_DIR] [RUNS]
# RUNS (comma-separated, default all): shipped, small, small2, fit. OUT is reused: the renders
# are kept, every batch run starts from an empty output folder. DIMER=path picks the binary.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT [MESH_DIR] [RUNS]" >&2
  exit 2
fi
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$HERE/.."
OUT="$(mkdir -p "$1" && cd "$1" && pwd)"
MESHES="${2:-$ROOT/../shared/data/meshes}"
RUNS="${3:-shipped,small,small2,fit}"
DIMER="${DIMER:-$ROOT/target/release/dimer}"
[ -x "$DIMER" ] || (cd "$ROOT" && cargo build --release --quiet)

items="$OUT/items"
mkdir -p "$items"
names=()
if [ -d "$MESHES" ]; then
  for d in "$MESHES"/*/; do
    name="$(basename "$d")"
    obj="$(find "$d" -maxdepth 1 -name '*.obj' | sort | head -n 1)"
    [ -n "$obj" ] || continue
    names+=("$name")
    if [ ! -f "$items/$name/cameras.json" ]; then
      "$DIMER" render "$obj" --views zero123pp --res 256 --frame fit --out "$items/$name" >/dev/null
    fi
  done
else
  echo "$MESHES is absent: timing the shipped spot only" >&2
  names=(spot)
  [ -f "$items/spot/cameras.json" ] ||
    "$DIMER" render "$ROOT/tests/data/spot/spot.obj" --views zero123pp --res 256 --frame fit --out "$items/spot" >/dev/null
fi
echo "${#names[@]} items: ${names[*]}"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"

run() {
  local tag="$1"
  shift
  rm -rf "$OUT/run-$tag"
  echo "== $tag: dimer batch ITEMS --out run-$tag $*"
  "$DIMER" batch "$items" --out "$OUT/run-$tag" --preview-tile 96 "$@" 2>"$OUT/run-$tag.log" |
    grep -E "items/min|seconds per item|FAILED"
  echo "   load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
}

IFS=',' read -ra want <<<"$RUNS"
for r in "${want[@]}"; do
  case "$r" in
  shipped) run shipped --mode feedforward ;;
  # Random weights leave a noisy surface of tens of thousands of UV charts: vertex colours.
  small) run small --mode feedforward --weights random:small --texture-weights random:small:1 --colors vertex ;;
  small2) run small2 --mode feedforward --weights random:small --texture-weights random:small:1 --colors vertex --devices 0,0 ;;
  # A fitted surface, coloured by the (random) small texture model into a baked 1024² atlas.
  fit) run fit --mode fit --stages 32:40:64,64:30:128 --texture-weights random:small:1 ;;
  *) echo "unknown run $r (shipped, small, small2, fit)" >&2 && exit 2 ;;
  esac
done
