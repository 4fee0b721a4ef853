#!/usr/bin/env python3
"""Independent numpy reference of FlexiCubes' forward pass as DiMeR runs it (no deformation,
beta = alpha = 1, gamma equal everywhere, no QEF), built on FlexiCubes' own published tables
(tests/data/flexicubes/tables.json, Apache-2.0) rather than on dimer's derived ones.

It follows the structure of kaolin/FlexiCubes' FlexiCubes.__call__ step by step, on a regular
grid of RES cubes per side with vertex (i/RES - 0.5)*SCALE and flat index ix*(RES+1)^2 + iy*(RES+1)
+ iz (dimer's / DiMeR's layout):
  * occupancy s < 0; surface cubes have 1..7 occupied corners; case id = sum occ_c << c;
  * C16/C19: a cube whose case is flagged in check_table switches to check_table[case][4] when the
    cube at offset check_table[case][1:4] is in range and also flagged;
  * surface edges: unique cube edges (corner pairs in FlexiCubes' edge order) with exactly one
    occupied end; crossing (x0*s1 - x1*s0)/(s1 - s0);
  * dual vertices: per surface cube and per non-empty row of dmc_table[case], the mean of its
    edges' crossings;
  * quads: surface edges shared by 4 surface cubes, their 4 dual vertices in cube order; if the
    SDF at the edge's first vertex is > 0 the quad is [0,1,3,2], else [2,3,1,0];
  * triangles: inference split (0,1,3), (3,1,2), or (--training) 4 triangles around the mean of the
    4 dual vertices (the gamma-weighted mean of the two diagonal midpoints with equal gammas).

Usage: ref_flexicubes.py SDF.f32 RES SCALE OUT_PREFIX [--training]
Writes OUT_PREFIX.verts.f64 (V x 3 float64) and OUT_PREFIX.faces.i64 (F x 3 int64), prints one
JSON line with the counts. Used by tests/extract.rs.
"""
import json
import os
import sys

import numpy as np

TABLES = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "flexicubes", "tables.json")
# FlexiCubes' cube edges as corner pairs (corner c at (c&1, c>>1&1, c>>2&1)).
CUBE_EDGES = np.array([0, 1, 1, 5, 4, 5, 0, 4, 2, 3, 3, 7, 6, 7, 2, 6, 2, 0, 3, 1, 7, 5, 6, 4]).reshape(12, 2)
CORNERS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    training = "--training" in sys.argv
    path, res, scale, out = args[0], int(args[1]), float(args[2]), args[3]
    t = json.load(open(TABLES))
    dmc = np.array(t["dmc_table"], dtype=np.int64)        # 256 x 4 x 7
    check = np.array(t["check_table"], dtype=np.int64)    # 256 x 5
    r = res + 1
    s = np.fromfile(path, dtype="<f4").astype(np.float64)
    assert s.size == r ** 3, f"{path}: {s.size} values, expected {r ** 3}"
    occ = s < 0

    # Cubes in lexicographic (x, y, z) order, their 8 corner vertex ids.
    cx, cy, cz = np.meshgrid(np.arange(res), np.arange(res), np.arange(res), indexing="ij")
    cube = np.stack([cx.ravel(), cy.ravel(), cz.ravel()], 1)
    corner_xyz = cube[:, None, :] + CORNERS[None]                      # N x 8 x 3
    corner_id = (corner_xyz[..., 0] * r + corner_xyz[..., 1]) * r + corner_xyz[..., 2]
    occ8 = occ[corner_id]
    nocc = occ8.sum(1)
    surf = (nocc > 0) & (nocc < 8)
    case = (occ8 * (1 << np.arange(8))).sum(1)

    # C16/C19 ambiguity, resolved against the neighbour named by check_table.
    flagged_full = np.zeros(res ** 3, dtype=bool)
    flagged_full[surf] = check[case[surf], 0] == 1
    case_final = case.copy()
    for i in np.nonzero(flagged_full)[0]:
        d = check[case[i], 1:4]
        nb = cube[i] + d
        if np.all(nb >= 0) and np.all(nb < res):
            j = (nb[0] * res + nb[1]) * res + nb[2]
            if flagged_full[j]:
                case_final[i] = check[case[i], 4]

    sc = np.nonzero(surf)[0]                                            # surface cubes, in order
    cid = corner_id[sc]                                                 # M x 8
    all_edges = cid[:, CUBE_EDGES].reshape(-1, 2)                       # (M*12) x 2
    uniq, inv, counts = np.unique(all_edges, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    surf_edge = occ[uniq].sum(1) == 1
    # Crossings of the surface edges.
    pos = lambda v: np.stack([v // (r * r), (v // r) % r, v % r], -1) / res * scale - scale / 2
    x0, x1 = pos(uniq[:, 0]), pos(uniq[:, 1])
    s0, s1 = s[uniq[:, 0]][:, None], s[uniq[:, 1]][:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ue = (x0 * s1 - x1 * s0) / (s1 - s0)

    # Dual vertices: cube by cube, group (row) by row. FlexiCubes numbers them grouped by the
    # cubes' vertex count; the numbering does not change the mesh, so the order here is plain.
    verts = []
    vd_of = -np.ones((len(sc), 12), dtype=np.int64)                     # cube-edge -> dual vertex
    for k, i in enumerate(sc):
        for row in dmc[case_final[i]]:
            edges = row[row >= 0]
            if len(edges) == 0:
                continue
            ids = inv[k * 12 + edges]
            assert np.all(surf_edge[ids]), "a dmc_table group lists a non-surface edge"
            vd_of[k, edges] = len(verts)
            verts.append(ue[ids].mean(0))
    verts = np.array(verts).reshape(-1, 3)

    # Quads: surface edges shared by 4 surface cubes, vertices in cube order.
    occurrences = {}
    for flat in range(len(sc) * 12):
        e = inv[flat]
        if surf_edge[e] and counts[e] == 4:
            occurrences.setdefault(e, []).append(vd_of[flat // 12, flat % 12])
    faces = []
    extra = []
    for e in sorted(occurrences):
        q = occurrences[e]
        assert len(q) == 4 and min(q) >= 0
        q = [q[0], q[1], q[3], q[2]] if s[uniq[e, 0]] > 0 else [q[2], q[3], q[1], q[0]]
        if training:
            mid = len(verts) + len(extra)
            extra.append(verts[q].mean(0))
            faces += [[q[0], q[1], mid], [q[1], q[2], mid], [q[2], q[3], mid], [q[3], q[0], mid]]
        else:
            faces += [[q[0], q[1], q[3]], [q[3], q[1], q[2]]]
    if extra:
        verts = np.concatenate([verts, np.array(extra)], 0)
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    verts.astype("<f8").tofile(out + ".verts.f64")
    faces.astype("<i8").tofile(out + ".faces.i64")
    print(json.dumps({"vertices": int(len(verts)), "faces": int(len(faces)), "surface_cubes": int(len(sc)),
                      "inverted": int((case_final != case).sum())}))


if __name__ == "__main__":
    main()
