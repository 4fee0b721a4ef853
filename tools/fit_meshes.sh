#!/usr/bin/env bash
# The `dimer fit` quality table (issue 10): per mesh folder of MESH_DIR (../shared/data/meshes),
# 6 zero123pp views at 512² framed so nothing is clipped (`dimer render --frame fit`; normals,
# masks, depth), then
#   fit:    `dimer fit` at the given stages (default: dimer fit's default),
#   hull:   `dimer baseline --kind hull` from the same masks (grid = the last stage's),
#   oracle: the GT SDF on the same grid (`dimer sdf`) → DMC (`dimer extract`): the best any
#           method extracting with DMC at that grid can do,
# each scored by `dimer eval` (CD-L2 mean form and F1@0.1 on 32K points, `rescale` alignment)
# against the original mesh, and fit time and the unseen-area fraction per mesh.
#
#   tools/fit_meshes.sh OUT [MESH_DIR] [STAGES] [NAMES...]
#
# Results: OUT/table.csv (one row per mesh) and OUT/eval-{fit,hull,oracle}/NAME/ (scores, sheets). A failing
# mesh is reported and the others go on; rerunning skips finished fits.
set -uo pipefail
cd "$(dirname "$0")/.."
out="$1"; src="${2:-../shared/data/meshes}"; stages="${3:-}"; shift $(( $# < 3 ? $# : 3 ))
bin="${DIMER_BIN:-target/release/dimer}"
[ -x "$bin" ] || cargo build --release --quiet || exit 1
stage_args=(); [ -n "$stages" ] && stage_args=(--stages "$stages")
grid=$(echo "${stages:-64:120:256,128:80:256}" | awk -F, '{print $NF}' | cut -d: -f1)
mkdir -p "$out/views" "$out/gt" "$out/fit" "$out/hull" "$out/oracle" "$out/logs" "$out/work"
names=("$@")
[ ${#names[@]} -eq 0 ] && for d in "$src"/*/; do names+=("$(basename "$d")"); done
for name in "${names[@]}"; do
  d="$src/$name"
  mesh=$(find "$d" -maxdepth 1 -type f \( -name '*.obj' -o -name '*.glb' -o -name '*.gltf' -o -name '*.ply' \) | sort | head -1)
  [ -n "$mesh" ] || continue
  v="$out/views/$name"
  if [ ! -f "$v/cameras.json" ] &&
     ! "$bin" render "$mesh" --views zero123pp --res 512 --frame fit --out "$v" >"$out/logs/$name.render.log" 2>&1; then
    echo "$name: render failed: $(tail -1 "$out/logs/$name.render.log")" >&2; continue
  fi
  readlink -f "$mesh" >"$out/gt/$name.path"   # scored against the file itself (its textures resolve)
  if [ ! -f "$out/fit/$name.glb" ]; then
    start=$(date +%s.%N)
    if "$bin" fit "$v" --out "$out/fit/$name.glb" --work "$out/work/$name" "${stage_args[@]}" >"$out/logs/$name.fit.log" 2>&1; then
      echo "$(echo "$(date +%s.%N) - $start" | bc)" >"$out/logs/$name.fit.seconds"
    else
      echo "$name: fit failed: $(tail -1 "$out/logs/$name.fit.log")" >&2
    fi
  fi
  "$bin" baseline "$v" --kind hull --grid "$grid" --out "$out/hull/$name.glb" >"$out/logs/$name.hull.log" 2>&1 ||
    echo "$name: hull failed: $(tail -1 "$out/logs/$name.hull.log")" >&2
  "$bin" sdf "$mesh" --res "$grid" --out "$out/work/$name.sdf" >"$out/logs/$name.oracle.log" 2>&1 &&
    "$bin" extract "$out/work/$name.sdf" --out "$out/oracle/$name.glb" >>"$out/logs/$name.oracle.log" 2>&1 ||
    echo "$name: oracle failed: $(tail -1 "$out/logs/$name.oracle.log")" >&2
done
for m in fit hull oracle; do
  for p in "$out"/gt/*.path; do
    name=$(basename "$p" .path)
    [ -f "$out/$m/$name.glb" ] || continue
    "$bin" eval --pred "$out/$m/$name.glb" --gt "$(cat "$p")" --out "$out/eval-$m/$name" >"$out/logs/eval-$m-$name.log" 2>&1 ||
      echo "$name: eval $m failed: $(tail -1 "$out/logs/eval-$m-$name.log")" >&2
  done
done
python3 - "$out" <<'PY'
import csv, os, re, sys
out = sys.argv[1]
def rows(m):
    d, got = os.path.join(out, f"eval-{m}"), {}
    for name in (os.listdir(d) if os.path.isdir(d) else []):
        p = os.path.join(d, name, "eval.csv")
        if os.path.exists(p):
            for r in csv.DictReader(open(p)):
                got[name] = r
    return got
fit, hull, oracle = rows("fit"), rows("hull"), rows("oracle")
with open(os.path.join(out, "table.csv"), "w") as f:
    w = csv.writer(f)
    w.writerow(["mesh", "fit_cd", "fit_f1", "oracle_cd", "oracle_f1", "hull_cd", "hull_f1", "fit_seconds", "unseen_pct"])
    for name in sorted(set(fit) | set(hull) | set(oracle)):
        sec = os.path.join(out, "logs", f"{name}.fit.seconds")
        secs = open(sec).read().strip() if os.path.exists(sec) else ""
        log = os.path.join(out, "logs", f"{name}.fit.log")
        m = re.search(r"([0-9.]+)% of the surface area is seen by no view", open(log).read()) if os.path.exists(log) else None
        g = lambda d, k: d.get(name, {}).get(k, "")
        w.writerow([name, g(fit, "cd_l2_mean"), g(fit, "f1"), g(oracle, "cd_l2_mean"), g(oracle, "f1"), g(hull, "cd_l2_mean"), g(hull, "f1"),
                    secs[:6], m.group(1) if m else ""])
print(open(os.path.join(out, "table.csv")).read())
PY
