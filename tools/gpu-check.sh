#!/usr/bin/env bash
# On a machine with a real GPU: build (or reuse prebuilt binaries), report the device, run the
# test suite and the benchmarks (gemm, extract, sdf, eval, render), and collect everything in one
# folder.
#
#   tools/gpu-check.sh [OUT_DIR]        (default: $OUT if set, else out/gpu-check)
#
# Without cargo on the GPU machine, build here first with `tools/gpu-check.sh --build-only`
# (which also lists the test and benchmark executables) and carry target/release. NVIDIA
# containers may lack the Vulkan loader: unpack Debian's libvulkan1 .debs into / first (see README "GPU check"); if no ICD is found, the script points
# VK_DRIVER_FILES at the NVIDIA one. Tests there run with validation when the layer is installed,
# else with DIMER_TEST_VALIDATE=0 (said in the log).
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-out/gpu-check}"
[ -n "${1:-}" ] && [ "${1:-}" != "--build-only" ] && out="$1"
mkdir -p "$out"
log() { echo "== $*" | tee -a "$out/summary.txt"; }
: >"$out/summary.txt"
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
nv=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$nv" ] && ! ls /usr/share/vulkan/icd.d/nvidia* >/dev/null 2>&1; then
  export VK_DRIVER_FILES=$nv __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
fi
# The test and benchmark executables are listed at build time (their names alone do not say
# which is which: tests/extract.rs and benches/extract.rs are both `extract-<hash>`).
list_bins() {  # $1 = test | bench, stdin = cargo's JSON messages
  python3 -c 'import json, os, sys
kind = sys.argv[1]
for line in sys.stdin:
    try: j = json.loads(line)
    except ValueError: continue
    if j.get("reason") == "compiler-artifact" and j.get("executable") and kind in j["target"]["kind"]:
        print(os.path.relpath(j["executable"]))' "$1"
}
if command -v cargo >/dev/null; then
  log "build"; cargo build --release 2>&1 | tail -3 | tee -a "$out/summary.txt"
  cargo test --release --no-run --message-format=json 2>>"$out/summary.txt" | list_bins test >target/release/gpu-check-tests.txt
  cargo bench --no-run --message-format=json 2>>"$out/summary.txt" | list_bins bench >target/release/gpu-check-benches.txt
  pwd >target/release/gpu-check-root.txt
  [ "${1:-}" = "--build-only" ] && { log "built; carry target/release"; exit 0; }
fi
# Test and bench executables find tests/data and tools/ through the checkout path they were
# built in (CARGO_MANIFEST_DIR); on a machine where the checkout lives elsewhere, point that
# path here.
built_in=$(cat target/release/gpu-check-root.txt 2>/dev/null || true)
if [ -n "$built_in" ] && [ "$built_in" != "$(pwd)" ] && [ ! -e "$built_in" ]; then
  mkdir -p "$(dirname "$built_in")" && ln -s "$(pwd)" "$built_in" && log "linked $built_in -> $(pwd) for the prebuilt binaries"
fi
bin=target/release/dimer
[ -x "$bin" ] || { log "no $bin: build it first"; exit 1; }
log "dimer info"; "$bin" info 2>&1 | tee "$out/info.txt"
if ! ls /usr/share/vulkan/explicit_layer.d/*validation* >/dev/null 2>&1; then
  log "validation layer not installed here: tests run with DIMER_TEST_VALIDATE=0"; export DIMER_TEST_VALIDATE=0
fi
rc=0
# Every test executable (each under a time limit), then the benchmarks; their references
# (numpy, scikit-image, scipy) are skipped with a printed reason where python lacks them.
for t in $(cat target/release/gpu-check-tests.txt 2>/dev/null); do
  log "test $t"; timeout 300 "$t" 2>&1 | tee -a "$out/tests.txt" | tail -3 || rc=1
done
for b in $(cat target/release/gpu-check-benches.txt 2>/dev/null); do
  name=$(basename "$b" | sed 's/-[0-9a-f]*$//')
  log "bench $name"; DIMER_PROFILE=1 timeout 300 "$b" --bench 2>&1 | tee "$out/bench-$name.txt" || rc=1
done
log "done (rc=$rc); results in $out"
exit $rc
