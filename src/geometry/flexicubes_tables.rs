//! Dual-marching-cubes case tables, derived here from first principles at start-up.
//!
//! FlexiCubes (nv-tlabs/FlexiCubes, Apache-2.0) ships `dmc_table`, `num_vd_table` and
//! `check_table`; this module computes an equivalent set and documents how, and the tests compare
//! it with the published tables (a copy lives in tests/data/flexicubes for that purpose only). Conventions are FlexiCubes' (and DiMeR's): corner
//! `c` sits at `(c&1, c>>1&1, c>>2&1)`, the 12 edges are [`EDGES`], and a corner is *occupied*
//! (inside) when its SDF is < 0; `case = Σ occ_c·2^c`.
//!
//! Derivation, for each of the 256 cases:
//! 1. On each of the 6 cube faces, walk the 4 corners counter-clockwise as seen from outside the
//!    cube. Every edge whose ends differ in occupancy is a *surface edge*; the iso-contour on the
//!    face joins them in pairs by directed segments, each segment running from an inside→outside
//!    crossing to an outside→inside one, so that the inside corners lie on the segment's left. A
//!    face with 2 crossings has one segment. A face with 4 crossings (diagonal corners alike) is
//!    ambiguous: the default resolution *separates the inside corners* (each inside corner is cut
//!    off on its own, i.e. the outside is connected across the face); the alternative *joins* them.
//!    Both cubes sharing a face see the same 4 corners, so a fixed rule is consistent across cubes.
//! 2. Every surface edge then has exactly one outgoing segment (from the face on which the CCW walk
//!    crosses it inside→outside) and one incoming one, so following the segments splits the
//!    surface edges into closed loops. Each loop bounds one disk of the iso-surface inside the cube
//!    and is one DMC edge group: one dual vertex (`num_vd` = number of loops), placed at the mean
//!    of its edges' zero crossings. The same loops, triangulated as fans, are the marching-cubes
//!    polygons (the loop order is what orients them).
//! 3. The C16/C19-type ambiguity: when one loop runs through *both* segments of an ambiguous face,
//!    and the neighbouring cube's loop does the same through that face, the two dual vertices
//!    would be joined by a dual edge carried by 4 quads (non-manifold). Such faces are flagged per
//!    case (`flags`, FlexiCubes' `check_table`); at extraction, when a cube and its neighbour across
//!    a flagged face are both flagged for it, both switch that face to the alternative resolution
//!    (FlexiCubes' "inverted case"), which splits the loop. Every case therefore has one variant
//!    per subset of its flagged faces.
//!
//! Checked by tests: against FlexiCubes' published `dmc_table`, `num_vd_table` and `check_table`
//! (copied unchanged into tests/data/flexicubes with their Apache-2.0 notice), every case has the
//! same edge groups, the same 36 cases are flagged with the same neighbour direction, and the
//! switched resolution gives FlexiCubes' inverted case; the neighbour test the kernel uses agrees
//! with FlexiCubes'. Extraction of random and analytic fields gives closed, edge-manifold,
//! outward-oriented meshes (tests/extract.rs).
//!
//! The FlexiCubes method is © 2023 NVIDIA Corporation, Apache License 2.0
//! (http://www.apache.org/licenses/LICENSE-2.0); this file re-derives its tables' content and
//! keeps its conventions.

use std::sync::OnceLock;

/// Cube edges as corner pairs, in FlexiCubes order.
pub const EDGES: [[usize; 2]; 12] =
    [[0, 1], [1, 5], [4, 5], [0, 4], [2, 3], [3, 7], [6, 7], [2, 6], [2, 0], [3, 1], [7, 5], [6, 4]];

/// Face `f = 2·axis + side` (side 1 = the +axis face).
pub const NUM_FACES: usize = 6;

/// One resolved configuration: loops of surface edges (in traversal order) and, per edge, its
/// loop (255 = not a surface edge).
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    pub loops: Vec<Vec<usize>>,
    pub group: [u8; 12],
    /// Faces on which one loop passes through both segments (ambiguous faces only).
    pub double_faces: u8,
}

fn edge_of(a: usize, b: usize) -> usize {
    EDGES.iter().position(|e| (e[0] == a && e[1] == b) || (e[0] == b && e[1] == a)).expect("cube edge")
}

/// The corners of face `f`, counter-clockwise seen from outside the cube.
pub fn face_corners(f: usize) -> [usize; 4] {
    let (a, side) = (f / 2, f % 2);
    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
    // (0,0),(1,0),(1,1),(0,1) in the (b, c) plane is CCW about +a.
    let uv = [(0, 0), (1, 0), (1, 1), (0, 1)];
    let mut out = [0usize; 4];
    for (k, &(u, v)) in uv.iter().enumerate() {
        out[k] = (side << a) | (u << b) | (v << c);
    }
    if side == 0 {
        out.reverse();
    }
    out
}

/// Resolves `case` with the faces in `join_mask` using the joining rule.
pub fn resolve(case: usize, join_mask: u8) -> Config {
    let inside = |c: usize| (case >> c) & 1 == 1;
    let mut next = [usize::MAX; 12];
    // Per ambiguous face, its two segments (by starting edge), for the double-visit check.
    let mut amb: Vec<(usize, usize, usize)> = Vec::new();
    for f in 0..NUM_FACES {
        let v = face_corners(f);
        let e: Vec<usize> = (0..4).map(|k| edge_of(v[k], v[(k + 1) % 4])).collect();
        let crossing: Vec<usize> = (0..4).filter(|&k| inside(v[k]) != inside(v[(k + 1) % 4])).collect();
        match crossing.len() {
            0 => {}
            2 => {
                let (a, b) =
                    if inside(v[crossing[0]]) { (crossing[0], crossing[1]) } else { (crossing[1], crossing[0]) };
                next[e[a]] = e[b];
            }
            4 => {
                let mut segs = Vec::new();
                for k in 0..4 {
                    if inside(v[k]) {
                        let to = if join_mask >> f & 1 == 1 { (k + 1) % 4 } else { (k + 3) % 4 };
                        next[e[k]] = e[to];
                        segs.push(e[k]);
                    }
                }
                amb.push((f, segs[0], segs[1]));
            }
            _ => unreachable!("a face has an even number of crossings"),
        }
    }
    let mut group = [255u8; 12];
    let mut loops = Vec::new();
    for s in 0..12 {
        if next[s] == usize::MAX || group[s] != 255 {
            continue;
        }
        let id = loops.len() as u8;
        let mut l = Vec::new();
        let mut e = s;
        while group[e] == 255 {
            group[e] = id;
            l.push(e);
            e = next[e];
        }
        assert_eq!(e, s, "segments close into loops");
        loops.push(l);
    }
    let mut double_faces = 0u8;
    for (f, a, b) in amb {
        if group[a] == group[b] {
            double_faces |= 1 << f;
        }
    }
    Config { loops, group, double_faces }
}

/// Words per table entry on the GPU.
pub const ENTRY_WORDS: usize = 8;

/// The tables as the extraction kernels read them (one u32 buffer):
/// * words `0..256`: per case, `first_entry | flag_mask << 16` (flag mask: faces of
///   `double_faces` under the default resolution);
/// * then entries of [`ENTRY_WORDS`] words, one per (case, subset of its flagged faces switched),
///   the subset numbered by compressing the mask to the flagged bits (lowest face first):
///   w0 = number of loops | loop lengths (4 bits each) << 4; w1/w2 = edge → loop nibbles for
///   edges 0..8 / 8..12 (15 = none); w3/w4 = the loops' edges in order, nibbles, 0..8 / 8..12.
pub struct Tables {
    pub words: Vec<u32>,
    /// The default-resolution configuration of each case.
    pub base: Vec<Config>,
    pub variants: usize,
}

fn pack(cfg: &Config) -> [u32; ENTRY_WORDS] {
    let mut w = [0u32; ENTRY_WORDS];
    w[0] = cfg.loops.len() as u32;
    for (i, l) in cfg.loops.iter().enumerate() {
        w[0] |= (l.len() as u32) << (4 + 4 * i);
    }
    let mut w12 = 0u64;
    for e in 0..12 {
        let g = if cfg.group[e] == 255 { 15 } else { cfg.group[e] as u64 };
        w12 |= g << (4 * e);
    }
    w[1] = w12 as u32;
    w[2] = (w12 >> 32) as u32;
    let mut w34 = 0u64;
    for (k, &e) in cfg.loops.iter().flatten().enumerate() {
        w34 |= (e as u64) << (4 * k);
    }
    w[3] = w34 as u32;
    w[4] = (w34 >> 32) as u32;
    w
}

pub fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| {
        let mut words = vec![0u32; 256];
        let mut base = Vec::with_capacity(256);
        let mut entries: Vec<u32> = Vec::new();
        let mut variants = 0;
        for case in 0..256 {
            let b = resolve(case, 0);
            let flags = b.double_faces;
            let bits: Vec<usize> = (0..NUM_FACES).filter(|f| flags >> f & 1 == 1).collect();
            let first = variants;
            for sub in 0..(1usize << bits.len()) {
                let mut mask = 0u8;
                for (i, &f) in bits.iter().enumerate() {
                    if sub >> i & 1 == 1 {
                        mask |= 1 << f;
                    }
                }
                entries.extend_from_slice(&pack(&resolve(case, mask)));
                variants += 1;
            }
            words[case] = first as u32 | (flags as u32) << 16;
            base.push(b);
        }
        words.extend_from_slice(&entries);
        Tables { words, base, variants }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corner_pos(c: usize) -> [usize; 3] {
        [c & 1, (c >> 1) & 1, (c >> 2) & 1]
    }

    #[test]
    fn histogram_matches_flexicubes_num_vd_table() {
        let t = tables();
        let mut h = [0usize; 5];
        for c in &t.base {
            h[c.loops.len()] += 1;
        }
        assert_eq!(h, [2, 162, 82, 8, 2]);
    }

    #[test]
    fn ambiguous_cases_match_check_table_and_switch_splits_loops() {
        let t = tables();
        let flagged = t.base.iter().filter(|c| c.double_faces != 0).count();
        let multi = t.base.iter().filter(|c| c.double_faces.count_ones() > 1).count();
        let mut still = 0;
        for case in 0..256 {
            let f = t.base[case].double_faces;
            for face in 0..6 {
                if f >> face & 1 == 1 {
                    let r = resolve(case, 1 << face);
                    if r.double_faces >> face & 1 == 1 {
                        still += 1;
                    }
                }
            }
        }
        eprintln!(
            "flagged cases {flagged}, with >1 flagged face {multi}, switch leaves double {still}, variants {}",
            t.variants
        );
        assert_eq!(flagged, 36, "FlexiCubes' check_table flags 36 cases");
        assert_eq!(multi, 0);
        assert_eq!(still, 0);
    }

    /// FlexiCubes' published tables (tests/data/flexicubes, Apache-2.0, copied unchanged).
    struct Official {
        dmc: Vec<Vec<Vec<i64>>>,
        check: Vec<Vec<i64>>,
        num_vd: Vec<i64>,
    }

    fn official() -> Official {
        let text = include_str!("../../tests/data/flexicubes/tables.json");
        let v: serde_json::Value = serde_json::from_str(text).expect("tables.json parses");
        let ints =
            |x: &serde_json::Value| -> Vec<i64> { x.as_array().unwrap().iter().map(|n| n.as_i64().unwrap()).collect() };
        Official {
            dmc: v["dmc_table"]
                .as_array()
                .unwrap()
                .iter()
                .map(|c| c.as_array().unwrap().iter().map(&ints).collect())
                .collect(),
            check: v["check_table"].as_array().unwrap().iter().map(&ints).collect(),
            num_vd: ints(&v["num_vd_table"]),
        }
    }

    /// A configuration's edge groups as a sorted set of sorted edge lists.
    fn groups_of(cfg: &Config) -> Vec<Vec<i64>> {
        let mut g: Vec<Vec<i64>> = cfg
            .loops
            .iter()
            .map(|l| {
                let mut e: Vec<i64> = l.iter().map(|&x| x as i64).collect();
                e.sort();
                e
            })
            .collect();
        g.sort();
        g
    }

    fn official_groups(rows: &[Vec<i64>]) -> Vec<Vec<i64>> {
        let mut g: Vec<Vec<i64>> =
            rows.iter().filter(|r| r[0] >= 0).map(|r| r.iter().copied().filter(|&e| e >= 0).collect()).collect();
        g.sort();
        g
    }

    fn face_dir(f: usize) -> [i64; 3] {
        let mut d = [0i64; 3];
        d[f / 2] = if f % 2 == 1 { 1 } else { -1 };
        d
    }

    /// The derived tables against FlexiCubes' own: same edge groups for every case, the same 36
    /// flagged cases with the same neighbour direction, and the switched resolution equal to
    /// FlexiCubes' inverted case.
    #[test]
    fn derived_tables_equal_flexicubes_tables() {
        let o = official();
        let t = tables();
        for case in 0..256 {
            let ours = &t.base[case];
            assert_eq!(ours.loops.len() as i64, o.num_vd[case], "case {case}: num_vd");
            let flagged = o.check[case][0] == 1;
            if flagged {
                assert_eq!(ours.double_faces.count_ones(), 1, "case {case}: one flagged face");
                let f = ours.double_faces.trailing_zeros() as usize;
                assert_eq!(face_dir(f).to_vec(), o.check[case][1..4].to_vec(), "case {case}: check direction");
                let inv = o.check[case][4] as usize;
                assert_eq!(
                    groups_of(&resolve(case, 1 << f)),
                    official_groups(&o.dmc[inv]),
                    "case {case}: inverted case {inv}"
                );
            } else {
                assert_eq!(ours.double_faces, 0, "case {case}: not flagged in check_table");
            }
            assert_eq!(groups_of(ours), official_groups(&o.dmc[case]), "case {case}: edge groups");
        }
    }

    /// FlexiCubes inverts a flagged cube when the cube across its flagged face is flagged at all;
    /// the kernel asks that the neighbour's flag point back across the same face. The two rules
    /// agree: every flagged case that can sit across a flagged face (same 4 corners on the
    /// shared face) is flagged toward it.
    #[test]
    fn neighbour_rule_matches_flexicubes() {
        let o = official();
        let corners = |case: usize, f: usize| -> Vec<usize> {
            // Occupancy of the 4 corners of face f, keyed by their position within the face.
            let a = f / 2;
            let mut v: Vec<(usize, usize)> =
                (0..8).filter(|c| (c >> a) & 1 == f % 2).map(|c| (c & !(1 << a), (case >> c) & 1)).collect();
            v.sort();
            v.into_iter().map(|x| x.1).collect()
        };
        let mut pairs = 0;
        for a in (0..256).filter(|&c| o.check[c][0] == 1) {
            let f = tables().base[a].double_faces.trailing_zeros() as usize;
            for b in (0..256).filter(|&c| o.check[c][0] == 1) {
                if corners(a, f) == corners(b, f ^ 1) {
                    pairs += 1;
                    assert_eq!(
                        tables().base[b].double_faces,
                        1 << (f ^ 1),
                        "case {a} flagged toward face {f}; neighbour case {b} is flagged elsewhere"
                    );
                }
            }
        }
        assert!(pairs > 0);
    }

    #[test]
    fn faces_ccw_from_outside() {
        for f in 0..6 {
            let v = face_corners(f).map(|c| corner_pos(c).map(|x| x as i32));
            let d1 = [v[1][0] - v[0][0], v[1][1] - v[0][1], v[1][2] - v[0][2]];
            let d2 = [v[2][0] - v[1][0], v[2][1] - v[1][1], v[2][2] - v[1][2]];
            let n = [d1[1] * d2[2] - d1[2] * d2[1], d1[2] * d2[0] - d1[0] * d2[2], d1[0] * d2[1] - d1[1] * d2[0]];
            let a = f / 2;
            assert_eq!(n[a], if f % 2 == 1 { 1 } else { -1 });
        }
    }
}
