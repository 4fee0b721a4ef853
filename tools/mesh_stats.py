#!/usr/bin/env python3
"""Independent mesh statistics with trimesh, for cross-checking dimer's loaders.

Prints one JSON object per file (a list): triangle count, distinct referenced positions,
bounds and surface area of the whole scene flattened with its node transforms.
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
    }


print(json.dumps([stats(p) for p in sys.argv[1:]]))
