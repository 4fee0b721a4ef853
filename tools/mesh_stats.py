#!/usr/bin/env python3
"""Independent mesh statistics with trimesh, for cross-checking dimer's loaders.

Prints one JSON object per file (a list): triangle count, distinct referenced positions,
bounds, surface area and mean face-corner uv of the whole scene flattened with its node transforms.
Exits 3 if trimesh is not importable (callers skip then).
    python3 tools/mesh_stats.py a.glb b.obj ...
"""
import json
import sys

try:
    import numpy as np
    import trimesh
except ImportError as e:  # pragma: no cover
    print(f"mesh_stats: {e}", file=sys.stderr)
    sys.exit(3)


def stats(path):
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception:  # textures trimesh cannot open: geometry only
        m = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    faces = np.asarray(m.faces)
    v = np.asarray(m.vertices, dtype=np.float64)
    used = v[faces.ravel()] if len(faces) else v[:0]
    distinct = len(np.unique(used.astype(np.float32), axis=0))
    return {
        "path": path,
        "triangles": int(len(faces)),
        "distinct_positions": int(distinct),
        "min": used.min(axis=0).tolist(),
        "max": used.max(axis=0).tolist(),
        "area": float(m.area),
        # Mean uv over face corners, in trimesh's convention (v = 0 at the image bottom).
        "uv_mean": uv_mean(m, faces),
    }


def uv_mean(m, faces):
    uv = getattr(m.visual, "uv", None)
    if uv is None or len(uv) != len(m.vertices) or not len(faces):
        return None
    return np.asarray(uv, dtype=np.float64)[faces.ravel()].mean(axis=0).tolist()


print(json.dumps([stats(p) for p in sys.argv[1:]]))
