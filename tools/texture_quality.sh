#!/usr/bin/env bash
# The texture-quality table (docs/batch.md): baked texture vs vertex colours against the GT
# renders, for every textured mesh under MESH_DIR (default ../shared/data/meshes).
#   tools/texture_quality.sh OUT [MESH_DIR]
# Writes OUT/texture_quality.csv and OUT/NAME_view0.png; prints the table.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT [MESH_DIR]" >&2
  exit 2
fi
HERE="$(cd "$(dirname "$0")" && pwd)"
OUT="$(mkdir -p "$1" && cd "$1" && pwd)"
ARGS=("$OUT")
if [ $# -ge 2 ]; then
  ARGS+=("$(cd "$2" && pwd)")
fi
cd "$HERE/.."
exec cargo bench --bench texture_quality -- "${ARGS[@]}"
