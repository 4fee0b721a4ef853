#!/usr/bin/env bash
# On a machine with a real GPU: build (or reuse prebuilt binaries), report the device, run the
# test suite and the benchmarks, and collect everything in one folder.
#
#   tools/gpu-check.sh [OUT_DIR]        (default: $OUT if set, else out/gpu-check)
#
# Without cargo on the GPU machine, build here first with
#   cargo build --release && cargo test --release --no-run && cargo bench --no-run
# and carry target/release. NVIDIA containers may lack the Vulkan loader: unpack Debian's
# libvulkan1 .debs into / first (see README "GPU check"); if no ICD is found, the script points
# VK_DRIVER_FILES at the NVIDIA one. Tests there run with validation when the layer is installed,
# else with DIMER_TEST_VALIDATE=0 (said in the log).
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-out/gpu-check}}"
mkdir -p "$out"
log() { echo "== $*" | tee -a "$out/summary.txt"; }
: >"$out/summary.txt"
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
nv=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$nv" ] && ! ls /usr/share/vulkan/icd.d/nvidia* >/dev/null 2>&1; then
  export VK_DRIVER_FILES=$nv __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
fi
if command -v cargo >/dev/null; then
  log "build"; cargo build --release 2>&1 | tail -3 | tee -a "$out/summary.txt"
  cargo test --release --no-run 2>&1 | tail -2 >>"$out/summary.txt"
  cargo bench --no-run 2>&1 | tail -2 >>"$out/summary.txt"
fi
bin=target/release/dimer
[ -x "$bin" ] || { log "no $bin: build it first"; exit 1; }
log "dimer info"; "$bin" info 2>&1 | tee "$out/info.txt"
if ! ls /usr/share/vulkan/explicit_layer.d/*validation* >/dev/null 2>&1; then
  log "validation layer not installed here: tests run with DIMER_TEST_VALIDATE=0"; export DIMER_TEST_VALIDATE=0
fi
rc=0
for t in $(ls target/release/deps/ 2>/dev/null | grep -E '^(ops|cli)-[0-9a-f]+$'); do
  log "test $t"; "target/release/deps/$t" 2>&1 | tee -a "$out/tests.txt" | tail -3 || rc=1
done
for b in $(ls target/release/deps/ 2>/dev/null | grep -E '^gemm-[0-9a-f]+$'); do
  log "bench $b"; DIMER_PROFILE=1 "target/release/deps/$b" --bench 2>&1 | tee "$out/bench-gemm.txt" || rc=1
done
log "done (rc=$rc); results in $out"
exit $rc
