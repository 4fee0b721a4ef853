#!/usr/bin/env bash
# Round trip of every mesh in a folder through the CLI: GT mesh → `dimer sdf` (N³ cubes) →
# `dimer extract` (DMC) → `dimer eval` against the GT (CD, F1@0.1, side-by-side sheet).
#
#   tools/roundtrip.sh [RES] [OUT] [MESH_DIR]     (defaults: 192, out/roundtrip-RES, ../shared/data/meshes)
#
# MESH_DIR holds one folder per mesh (the first .obj/.glb/.gltf/.ply in it is used). The SDF grids
# are cached in OUT/sdf (a rerun skips the ones already written, so an interrupted run resumes);
# a mesh that fails is reported and the others go on. Results: OUT/table.csv (one row per mesh,
# with the seconds each step took), OUT/eval/<name>/ (eval.json and the sheet PNG).
set -uo pipefail
cd "$(dirname "$0")/.."
res="${1:-192}"
out="${2:-out/roundtrip-$res}"
src="${3:-../shared/data/meshes}"
bin="${DIMER_BIN:-target/release/dimer}"   # DIMER_BIN: another dimer binary (the tests pass theirs)
[ -x "$bin" ] || cargo build --release --quiet || exit 1
[ -d "$src" ] || { echo "roundtrip: $src is not a folder of meshes" >&2; exit 1; }
mkdir -p "$out/sdf" "$out/pred" "$out/eval"
table="$out/table.csv"
echo "mesh,cd_l2,f1,triangles,sdf_s,extract_s,status" >"$table"
now() { date +%s%N; }
failed=0
for d in "$src"/*/; do
  name=$(basename "$d")
  mesh=$(find "$d" -maxdepth 1 -type f \( -name '*.obj' -o -name '*.glb' -o -name '*.gltf' -o -name '*.ply' \) | sort | head -1)
  [ -n "$mesh" ] || continue
  sdf="$out/sdf/$name.sdf"
  t0=$(now)
  if [ ! -f "$sdf" ] && ! "$bin" sdf "$mesh" --res "$res" --out "$sdf" >"$out/eval/$name.sdf.log" 2>&1; then
    echo "$name: dimer sdf failed: $(tail -1 "$out/eval/$name.sdf.log")" >&2
    echo "$name,,,,,,sdf failed" >>"$table"; failed=$((failed + 1)); continue
  fi
  t1=$(now)
  if ! "$bin" extract "$sdf" --method dmc --out "$out/pred/$name.glb" >"$out/eval/$name.extract.log" 2>&1; then
    echo "$name: dimer extract failed: $(tail -1 "$out/eval/$name.extract.log")" >&2
    echo "$name,,,,,,extract failed" >>"$table"; failed=$((failed + 1)); continue
  fi
  t2=$(now)
  # The GT is normalised the way `dimer sdf` normalised it; `rescale` puts both in the DiMeR box.
  if ! "$bin" eval --pred "$out/pred/$name.glb" --gt "$mesh" --out "$out/eval/$name" >"$out/eval/$name.eval.log" 2>&1; then
    echo "$name: dimer eval failed: $(tail -1 "$out/eval/$name.eval.log")" >&2
    echo "$name,,,,,,eval failed" >>"$table"; failed=$((failed + 1)); continue
  fi
  tris=$(grep -o '[0-9]* triangles' "$out/eval/$name.extract.log" | head -1 | cut -d' ' -f1)
  python3 - "$out/eval/$name/eval.json" "$tris" "$name" "$((t1 - t0))" "$((t2 - t1))" >>"$table" <<'EOF'
import json, sys
j = json.load(open(sys.argv[1]))
def find(v, k):
    if isinstance(v, dict):
        if k in v and isinstance(v[k], (int, float)):
            return v[k]
        for x in v.values():
            r = find(x, k)
            if r is not None:
                return r
    if isinstance(v, list):
        for x in v:
            r = find(x, k)
            if r is not None:
                return r
    return None
print(f"{sys.argv[3]},{find(j, 'cd_l2_mean'):.5f},{find(j, 'f1'):.4f},{sys.argv[2]},{int(sys.argv[4]) / 1e9:.1f},{int(sys.argv[5]) / 1e9:.2f},ok")
EOF
  tail -1 "$table"
done
echo "table: $table ($failed failed)"
exit $((failed > 0))
