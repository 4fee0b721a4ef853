#!/usr/bin/env bash
# Scores trained geometry weights against the baselines, computed the same way from the same views:
# per object, `dimer reconstruct` (the model), `dimer baseline --kind sphere` and
# `dimer baseline --kind hull` (the visual hull carved from the masks), each scored by `dimer eval`
# (CD-L2 mean and F1@0.1 on 32K points, `rescale` alignment) against the original mesh. Model and
# hull both on a 64³ grid.
#
#   tools/eval_geometry.sh WEIGHTS OUT val DATA_DIR [K]      held-out objects of a `dimer dataset` folder
#   tools/eval_geometry.sh WEIGHTS OUT meshes MESH_DIR [K]   one folder per mesh (../shared/data/meshes):
#                                                            rendered from the zero123pp cameras first
#
# K: input views (default 4; the first K of the object's views, or of the 6 zero123pp views).
# Results: OUT/<method>/eval.csv per method and OUT/summary.csv (mean CD and F1 per method).
# A failing object is reported and the others go on.
set -uo pipefail
cd "$(dirname "$0")/.."
weights="$1"; out="$2"; mode="$3"; src="$4"; k="${5:-4}"
bin="${DIMER_BIN:-target/release/dimer}"
[ -x "$bin" ] || cargo build --release --quiet || exit 1
res=$(python3 -c "import json,sys,struct; f=open(sys.argv[1],'rb'); n=struct.unpack('<Q',f.read(8))[0]; h=json.loads(f.read(n)); print(json.loads(h['__metadata__']['dimer_config'])['input_res'])" "$weights")
mkdir -p "$out/views" "$out/gt" "$out/model" "$out/sphere" "$out/hull" "$out/oracle" "$out/logs"
# subset VIEWS_IN VIEWS_OUT: the first K views (cameras.json rewritten, images linked).
subset() {
  python3 - "$1" "$2" "$k" <<'EOF'
import json, os, sys
src, dst, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
os.makedirs(dst, exist_ok=True)
cams = json.load(open(os.path.join(src, "cameras.json")))
cams["views"] = cams["views"][:k]
for v in cams["views"]:
    for f in os.listdir(src):
        if f.startswith(v["name"] + "_"):
            t = os.path.join(dst, f)
            if not os.path.exists(t):
                os.symlink(os.path.abspath(os.path.join(src, f)), t)
json.dump(cams, open(os.path.join(dst, "cameras.json"), "w"), indent=1)
EOF
}
n=0; failed=0
if [ "$mode" = val ] || [ "$mode" = train ]; then
  for d in "$src"/*/; do
    grep -q "\"split\": \"$mode\"" "$d/object.json" 2>/dev/null || continue
    name=$(basename "$d")
    mesh=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['mesh'])" "$d/object.json")
    ln -sf "$(readlink -f "$mesh")" "$out/gt/$name.${mesh##*.}"
    # what an OBJ refers to (its MTL), under the name it refers to
    for f in "$(dirname "$mesh")/$(basename "${mesh%.*}")".mtl; do
      [ -f "$f" ] && ln -sf "$(readlink -f "$f")" "$out/gt/"
    done
    subset "$d/views" "$out/views/$name"
    n=$((n + 1))
  done
else
  for d in "$src"/*/; do
    name=$(basename "$d")
    mesh=$(find "$d" -maxdepth 1 -type f \( -name '*.obj' -o -name '*.glb' -o -name '*.gltf' -o -name '*.ply' \) | sort | head -1)
    [ -n "$mesh" ] || continue
    if [ ! -f "$out/views/$name-all/cameras.json" ] &&
       ! "$bin" render "$mesh" --views zero123pp --res "$res" --out "$out/views/$name-all" >"$out/logs/$name.render.log" 2>&1; then
      echo "$name: render failed: $(tail -1 "$out/logs/$name.render.log")" >&2; failed=$((failed + 1)); continue
    fi
    ln -sf "$(readlink -f "$mesh")" "$out/gt/$name.${mesh##*.}"
    for f in "$d"/*; do   # what the mesh file refers to (MTL, textures, .bin), not other meshes
      case "$f" in *.obj|*.glb|*.gltf|*.ply|*.OBJ|*.GLB) continue ;; esac
      ln -sf "$(readlink -f "$f")" "$out/gt/" 2>/dev/null
    done
    subset "$out/views/$name-all" "$out/views/$name"
    n=$((n + 1))
  done
fi
for v in "$out"/views/*/; do
  name=$(basename "$v")
  case "$name" in *-all) continue ;; esac
  "$bin" reconstruct --weights "$weights" --normals "$v" --cameras "$v/cameras.json" --grid-res 64 --out "$out/model/$name.glb" \
    >"$out/logs/$name.model.log" 2>&1 || { echo "$name: reconstruct failed: $(tail -1 "$out/logs/$name.model.log")" >&2; failed=$((failed + 1)); }
  "$bin" baseline "$v" --kind sphere --out "$out/sphere/$name.glb" >"$out/logs/$name.sphere.log" 2>&1 ||
    echo "$name: sphere failed: $(tail -1 "$out/logs/$name.sphere.log")" >&2
  "$bin" baseline "$v" --kind hull --grid 64 --out "$out/hull/$name.glb" >"$out/logs/$name.hull.log" 2>&1 ||
    echo "$name: hull failed: $(tail -1 "$out/logs/$name.hull.log")" >&2
  gt=$(find "$out/gt" -maxdepth 1 \( -name "$name.obj" -o -name "$name.glb" -o -name "$name.gltf" -o -name "$name.ply" \) | head -1)
  { "$bin" sdf "$gt" --res 64 --out "$out/logs/$name.sdf" && "$bin" extract "$out/logs/$name.sdf" --method dmc --out "$out/oracle/$name.glb"; } \
    >"$out/logs/$name.oracle.log" 2>&1 || echo "$name: oracle failed: $(tail -1 "$out/logs/$name.oracle.log")" >&2
done
echo "method,objects,cd_l2_mean,f1_mean,failed" >"$out/summary.csv"
for m in model sphere hull oracle; do
  "$bin" eval --pred "$out/$m" --gt "$out/gt" --out "$out/eval-$m" >"$out/logs/eval-$m.log" 2>&1
  python3 - "$out/eval-$m/eval.csv" "$m" >>"$out/summary.csv" <<'EOF'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
ok = [r for r in rows if r["cd_l2_mean"] and not r["error"]]
cd = sum(float(r["cd_l2_mean"]) for r in ok) / max(1, len(ok))
f1 = sum(float(r["f1"]) for r in ok) / max(1, len(ok))
print(f"{sys.argv[2]},{len(ok)},{cd:.4f},{f1:.4f},{len(rows) - len(ok)}")
EOF
done
cat "$out/summary.csv"
echo "eval_geometry: $n objects, $failed failures; per-object tables in $out/eval-*/eval.csv"
