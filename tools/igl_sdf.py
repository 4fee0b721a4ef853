#!/usr/bin/env python3
"""libigl's signed distance on DiMeR's grid: the reference `cargo bench --bench sdf` times ours against.

    python3 tools/igl_sdf.py MESH.bin RES SCALE [OURS.f32]

MESH.bin: u32 vertex count V, u32 triangle count T, then V×3 f32 positions and T×3 u32 indices
(the bench writes the normalised mesh so both sides measure the same triangles). The grid is
dimer's: vertex (i, j, k) at ((i/N − 0.5)·scale, …), flat index i·(N+1)² + j·(N+1) + k.
The reference is libigl's exact unsigned distance (`igl.signed_distance`, AABB tree,
SIGNED_DISTANCE_TYPE_UNSIGNED) and, for the sign, `igl.fast_winding_number` (Barill et al.,
second-order expansion, β = 2): inside where |w| > 0.5, as ours. Both float64 on libigl's own
threads, timed together. (Its FAST_WINDING_NUMBER mode of `signed_distance` was not used: on
tower_holes its magnitudes differ from the exact distance by up to 0.36.) With OURS ((N+1)³ raw
f32 values), prints the largest |distance| difference and where the signs disagree.
"""
import sys
import time

import numpy as np

try:
    import igl
except ImportError:
    print("libigl: not installed (pip install libigl); no reference timing")
    sys.exit(0)

mesh_path, res, scale = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
raw = open(mesh_path, "rb").read()
nv, nt = np.frombuffer(raw[:8], dtype="<u4")
V = np.frombuffer(raw[8 : 8 + 12 * nv], dtype="<f4").reshape(nv, 3).astype(np.float64)
F = np.frombuffer(raw[8 + 12 * nv : 8 + 12 * nv + 12 * nt], dtype="<u4").reshape(nt, 3).astype(np.int64)
n = res + 1
g = (np.arange(n, dtype=np.float32) / np.float32(res) - np.float32(0.5)) * np.float32(scale)
P = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float64)
t = time.perf_counter()
U, _, _, _ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)
W = igl.fast_winding_number(V, F, P)
dt = time.perf_counter() - t
S = np.where(np.abs(W) > 0.5, -np.abs(U), np.abs(U))
print(f"libigl (exact distance + fast winding number, f64): {n}³ = {len(P)} vertices in {dt:.2f} s, "
      f"{len(P) / dt / 1e6:.3f} M points/s, {100 * (S < 0).mean():.2f}% inside")
if len(sys.argv) > 4:
    ours = np.fromfile(sys.argv[4], dtype="<f4").astype(np.float64)
    assert len(ours) == len(S), f"{len(ours)} values of ours for {len(S)} vertices"
    derr = np.abs(np.abs(ours) - np.abs(U))
    flips = (ours < 0) != (S < 0)
    amb = np.abs(np.abs(W) - 0.5) < 0.05
    print(f"ours vs libigl: worst |distance| difference {derr.max():.2e}; sign differs at {flips.sum()} vertices, "
          f"{(flips & amb).sum()} of them where libigl's |w| is within 0.05 of the 0.5 cut")
print(f"REF_SECONDS {dt:.4f}")
