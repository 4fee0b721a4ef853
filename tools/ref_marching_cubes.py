#!/usr/bin/env python3
"""Reference marching cubes (scikit-image, Lewiner) on a dimer SDF grid.

Usage: ref_marching_cubes.py SDF.f32 RES SCALE [OUT_VERTS.f32] [--repeat K]
SDF.f32 holds (RES+1)^3 little-endian f32 values, flat index ix*(RES+1)^2 + iy*(RES+1) + iz, so a
reshape to [R, R, R] is indexed [ix][iy][iz]. Vertices are mapped to world space as
index * (SCALE / RES) - SCALE / 2, the dimer grid. Prints one JSON line: vertex and face counts,
surface area, the best of K timings of marching_cubes (seconds), and writes the vertices when asked.
Used by tests/extract.rs and benches/extract.rs.
"""
import json
import sys
import time

import numpy as np
from skimage.measure import marching_cubes


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    repeat = 1
    if "--repeat" in sys.argv:
        repeat = int(sys.argv[sys.argv.index("--repeat") + 1])
        args = [a for a in args if a != str(repeat)]
    path, res, scale = args[0], int(args[1]), float(args[2])
    out = args[3] if len(args) > 3 else None
    r = res + 1
    vol = np.fromfile(path, dtype="<f4").reshape(r, r, r)
    h = scale / res
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(h, h, h), method="lewiner")
        best = min(best, time.perf_counter() - t0)
    verts = verts - scale / 2
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    if out:
        verts.astype("<f4").tofile(out)
    print(json.dumps({"vertices": int(len(verts)), "faces": int(len(faces)), "area": float(area), "seconds": best}))


if __name__ == "__main__":
    main()
