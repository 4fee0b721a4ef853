//! Ground-truth SDF (src/geometry): GPU distances and signs against brute-force f64 CPU
//! references on real and analytic meshes, the grid layout, open-mesh behaviour, the cache file
//! and `dimer sdf`.

#[path = "common/mod.rs"]
mod common;

use common::{gpu_test, Rng};
use dimer::geometry::{
    mesh_hash, sdf_grid, sdf_grid_cached, sdf_points, Grid, Precision, SdfBackend, SdfCache, SdfMesh,
};
use dimer::mesh::Mesh;
use dimer::{Context, Tensor};
use std::path::{Path, PathBuf};

type V = [f64; 3];

fn sub(a: V, b: V) -> V {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V, b: V) -> V {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn norm(a: V) -> f64 {
    dot(a, a).sqrt()
}

/// Distance from p to segment ab.
fn seg_dist(p: V, a: V, b: V) -> f64 {
    let ab = sub(b, a);
    let t = (dot(sub(p, a), ab) / dot(ab, ab).max(1e-300)).clamp(0.0, 1.0);
    norm(sub(p, [a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2]]))
}

/// Point–triangle distance, formulated independently of the kernel's Voronoi-region walk:
/// the plane distance when the projection falls inside (barycentric signs), else the nearest
/// of the three edges.
fn tri_dist(p: V, a: V, b: V, c: V) -> f64 {
    let n = cross(sub(b, a), sub(c, a));
    let nn = dot(n, n);
    if nn > 1e-300 {
        let h = dot(sub(p, a), n) / nn;
        let q = [p[0] - h * n[0], p[1] - h * n[1], p[2] - h * n[2]];
        let inside = dot(cross(sub(b, a), sub(q, a)), n) >= 0.0
            && dot(cross(sub(c, b), sub(q, b)), n) >= 0.0
            && dot(cross(sub(a, c), sub(q, c)), n) >= 0.0;
        if inside {
            return h.abs() * nn.sqrt();
        }
    }
    seg_dist(p, a, b).min(seg_dist(p, b, c)).min(seg_dist(p, c, a))
}

fn corners(m: &Mesh, t: usize) -> [V; 3] {
    m.triangles[t].map(|i| m.positions[i as usize].map(|x| x as f64))
}

/// Brute force over every triangle: (unsigned distance, exact generalised winding number).
fn reference(m: &Mesh, p: V) -> (f64, f64) {
    let mut d = f64::INFINITY;
    let mut w = 0.0;
    for t in 0..m.triangles.len() {
        let [a, b, c] = corners(m, t);
        d = d.min(tri_dist(p, a, b, c));
        let (x, y, z) = (sub(a, p), sub(b, p), sub(c, p));
        let (lx, ly, lz) = (norm(x), norm(y), norm(z));
        let det = dot(x, cross(y, z));
        let den = lx * ly * lz + dot(x, y) * lz + dot(x, z) * ly + dot(y, z) * lx;
        w += 2.0 * det.atan2(den) / (4.0 * std::f64::consts::PI);
    }
    (d, w)
}

/// Query points: uniform in the grid box, near the surface (random surface points pushed along
/// the face normal by up to ±0.03), exactly on the surface, and near vertices.
fn sample_points(m: &Mesh, rng: &mut Rng, n_uniform: usize, n_near: usize) -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    for _ in 0..n_uniform {
        pts.push([0; 3].map(|_| rng.range(-1.05, 1.05) as f32));
    }
    for i in 0..n_near {
        let t = (rng.next_u64() % m.triangles.len() as u64) as usize;
        let [a, b, c] = corners(m, t);
        let (mut u, mut v) = (rng.uniform(), rng.uniform());
        if u + v > 1.0 {
            u = 1.0 - u;
            v = 1.0 - v;
        }
        let n = cross(sub(b, a), sub(c, a));
        let nl = norm(n).max(1e-300);
        let off = match i % 4 {
            0 => 0.0,
            1 => rng.range(-1e-3, 1e-3),
            _ => rng.range(-0.03, 0.03),
        };
        pts.push([0, 1, 2].map(|k| (a[k] + u * (b[k] - a[k]) + v * (c[k] - a[k]) + off * n[k] / nl) as f32));
    }
    for _ in 0..n_near / 4 {
        let p = m.positions[(rng.next_u64() % m.positions.len() as u64) as usize];
        pts.push(p.map(|x| x + rng.range(-0.01, 0.01) as f32));
    }
    pts
}

fn upload_points(c: &Context, pts: &[[f32; 3]]) -> Tensor {
    let flat: Vec<f32> = pts.iter().flatten().copied().collect();
    Tensor::from_f32(c, &flat, [pts.len(), 3]).unwrap()
}

/// Both backends: the kernel on the device and the host threads (auto picks the host on lavapipe).
const BACKENDS: [SdfBackend; 2] = [SdfBackend::Device, SdfBackend::Host];

fn mesh_on(c: &Context, m: &Mesh, b: SdfBackend) -> SdfMesh {
    let s = SdfMesh::with_backend(c, "test", m, b).unwrap();
    assert_eq!(s.backend(), b);
    s
}
/// Signed distances at `pts` on backend `b`.
fn sdf_on(c: &Context, m: &Mesh, pts: &Tensor, b: SdfBackend) -> Vec<f32> {
    mesh_on(c, m, b).points(pts, false).unwrap().0.to_vec_f32().unwrap()
}
/// Winding numbers at `pts` on backend `b`.
fn winding_on(c: &Context, m: &Mesh, pts: &Tensor, b: SdfBackend) -> Vec<f32> {
    mesh_on(c, m, b).points(pts, true).unwrap().1.unwrap().to_vec_f32().unwrap()
}
/// The grid SDF on backend `b`.
fn grid_on(c: &Context, m: &Mesh, g: &Grid, b: SdfBackend) -> Vec<f32> {
    mesh_on(c, m, b).grid(g, false).unwrap().0.to_vec_f32().unwrap()
}

/// The SDF at `pts` on each backend against the brute-force reference: |sdf| within `atol` of the exact
/// distance everywhere; sign equal to the exact winding number's (|w| > 0.5) wherever the point
/// is not on the surface (d > 1e-4) and w is not ambiguous (||w| − 0.5| > 0.05).
fn check_against_reference(c: &Context, name: &str, m: &Mesh, pts: &[[f32; 3]], atol: f64) {
    let t = upload_points(c, pts);
    for b in BACKENDS {
        check_backend_against_reference(&format!("{name} ({b:?})"), m, pts, &sdf_on(c, m, &t, b), atol);
    }
}

fn check_backend_against_reference(name: &str, m: &Mesh, pts: &[[f32; 3]], got: &[f32], atol: f64) {
    let (mut worst, mut sign_checked, mut inside) = (0f64, 0usize, 0usize);
    for (i, p) in pts.iter().enumerate() {
        let (d, w) = reference(m, p.map(|x| x as f64));
        let err = (got[i].abs() as f64 - d).abs();
        worst = worst.max(err);
        assert!(err <= atol, "{name}: point {i} {p:?}: |sdf| {} vs exact distance {d} (err {err:.2e})", got[i].abs());
        if d > 1e-4 && (w.abs() - 0.5).abs() > 0.05 {
            sign_checked += 1;
            let want_inside = w.abs() > 0.5;
            inside += want_inside as usize;
            assert_eq!(got[i] < 0.0, want_inside, "{name}: point {i} {p:?}: sdf {} but winding number {w}", got[i]);
        }
    }
    eprintln!(
        "{name}: {} points, worst distance error {worst:.2e}, {sign_checked} signs checked ({inside} inside)",
        pts.len()
    );
    assert!(inside > 0 && inside < sign_checked, "{name}: the sample should have points on both sides");
}

fn spot() -> Mesh {
    let mut m = Mesh::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj")).unwrap();
    m.normalize();
    m
}

#[test]
fn distances_and_signs_match_brute_force_on_spot() {
    gpu_test(|c| {
        let m = spot();
        let pts = sample_points(&m, &mut Rng::new(1), 600, 800);
        check_against_reference(c, "spot", &m, &pts, 2e-5);
    });
}

#[test]
fn distances_and_signs_match_brute_force_on_shared_meshes() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes");
    if !dir.exists() {
        eprintln!("skipped: {} is absent (the shared test meshes are not checked out)", dir.display());
        return;
    }
    gpu_test(|c| {
        for (k, f) in ["shape_bunny/bunny.obj", "shape_torus/torus.obj", "shape_wingnut/wingnut.obj"].iter().enumerate()
        {
            let mut m = Mesh::load(dir.join(f)).unwrap();
            m.normalize();
            let pts = sample_points(&m, &mut Rng::new(10 + k as u64), 300, 400);
            check_against_reference(c, f, &m, &pts, 2e-5);
        }
    });
}

/// Axis-aligned box [lo, hi], 12 outward triangles.
fn box_mesh(lo: [f32; 3], hi: [f32; 3]) -> Mesh {
    let positions = (0..8).map(|i| [0, 1, 2].map(|k| if i >> k & 1 == 1 { hi[k] } else { lo[k] })).collect();
    // Corner bit k set = hi on axis k. Faces as quads (outward, counter-clockwise).
    let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
    Mesh { positions, triangles, ..Default::default() }
}

fn box_sdf(p: [f64; 3], lo: [f32; 3], hi: [f32; 3]) -> f64 {
    let c = [0, 1, 2].map(|k| (lo[k] as f64 + hi[k] as f64) * 0.5);
    let h = [0, 1, 2].map(|k| (hi[k] as f64 - lo[k] as f64) * 0.5);
    let q = [0, 1, 2].map(|k| (p[k] - c[k]).abs() - h[k]);
    let outside = norm(q.map(|x| x.max(0.0)));
    outside + q[0].max(q[1]).max(q[2]).min(0.0)
}

#[test]
fn box_grid_equals_the_analytic_box_sdf_in_grid_order() {
    gpu_test(|c| {
        // Asymmetric, so a transposed index order or a shifted grid cannot pass.
        let (lo, hi) = ([-0.7f32, -0.2, 0.1], [0.3f32, 0.5, 0.6]);
        let m = box_mesh(lo, hi);
        assert!((m.volume() - 0.35).abs() < 1e-6, "box mesh must be outward");
        let grid = Grid::new(24, 2.1);
        for b in BACKENDS {
            let got = grid_on(c, &m, &grid, b);
            assert_eq!(got.len(), 25 * 25 * 25);
            let mut inside = 0;
            for i in 0..25 {
                for j in 0..25 {
                    for k in 0..25 {
                        let p = [i, j, k].map(|v| (v as f64 / 24.0 - 0.5) * 2.1);
                        let want = box_sdf(p, lo, hi);
                        let g = got[grid.index(i, j, k)] as f64;
                        assert!(
                            (g.abs() - want.abs()).abs() < 1e-5,
                            "{b:?}: vertex ({i},{j},{k}) at {p:?}: {g} vs {want}"
                        );
                        if want.abs() > 1e-4 {
                            assert_eq!(g < 0.0, want < 0.0, "{b:?}: sign at vertex ({i},{j},{k}) {p:?}: {g} vs {want}");
                            inside += (want < 0.0) as usize;
                        }
                    }
                }
            }
            assert!(inside > 100);
            assert!(got[0] > 0.0, "the grid corner must be outside");
        }
    });
}

#[test]
fn sphere_signs_and_distances_match_the_analytic_sphere() {
    gpu_test(|c| {
        let (r, centre) = (0.7f32, [0.1f32, -0.05, 0.2]);
        let m = Mesh::icosphere(4, r, centre);
        // The polyhedron lies inside the sphere, at most the sagitta below it.
        let sag = m
            .triangles
            .iter()
            .map(|t| {
                let [a, b, cc] = t.map(|i| m.positions[i as usize].map(|x| x as f64));
                let g = [0, 1, 2].map(|k| (a[k] + b[k] + cc[k]) / 3.0 - centre[k] as f64);
                r as f64 - norm(g)
            })
            .fold(0.0, f64::max);
        let mut rng = Rng::new(7);
        let pts: Vec<[f32; 3]> = (0..4000).map(|_| [0; 3].map(|_| rng.range(-1.05, 1.05) as f32)).collect();
        let t = upload_points(c, &pts);
        for b in BACKENDS {
            let got = sdf_on(c, &m, &t, b);
            let mut inside = 0;
            for (p, &g) in pts.iter().zip(&got) {
                let want = norm([0, 1, 2].map(|k| p[k] as f64 - centre[k] as f64)) - r as f64;
                assert!((g as f64 - want).abs() <= sag + 1e-5, "{p:?}: {g} vs analytic {want} (sagitta {sag:.2e})");
                if want.abs() > sag + 1e-4 {
                    assert_eq!(g < 0.0, want < 0.0, "{p:?}: {g} vs {want}");
                }
                inside += (g < 0.0) as usize;
            }
            // Volume fraction of the ball in the box, ≈ (4/3 π 0.7³) / 2.1³ = 0.155.
            let frac = inside as f64 / pts.len() as f64;
            assert!((frac - 0.155).abs() < 0.03, "inside fraction {frac}");

            // The grid kernel and the points kernel agree at the grid's vertices.
            let grid = Grid::new(20, 2.1);
            let gv = grid_on(c, &m, &grid, b);
            let mut gp = Vec::new();
            for i in 0..21 {
                for j in 0..21 {
                    for k in 0..21 {
                        gp.push(grid.position(i, j, k));
                    }
                }
            }
            let pv = sdf_on(c, &m, &upload_points(c, &gp), b);
            let pv: Vec<f64> = pv.iter().map(|&v| v as f64).collect();
            common::assert_close(&format!("{b:?}: grid vs points"), &gv, &pv, 0.0, 2e-6);

            // Reversed winding (an inside-out file) gives the same field: the sign uses |w|.
            let mut inv = m.clone();
            inv.reverse_winding();
            let got_inv = sdf_on(c, &inv, &t, b);
            let want: Vec<f64> = got.iter().map(|&v| v as f64).collect();
            common::assert_close(&format!("{b:?}: inside-out sphere"), &got_inv, &want, 0.0, 1e-6);
            assert!(got.iter().zip(&got_inv).all(|(a, b)| (*a < 0.0) == (*b < 0.0)));
        }
    });
}

/// The grid kernel measures a subgroup's packet of vertices in one traversal (glsl/sdf.comp,
/// packet_dist2). At N = 37 the 38 vertices per side leave partial bricks on three faces, whose
/// lanes past the edge take part without asking for anything. Every vertex must get the points
/// kernel's value (same distance routine, same sign code) and the brute-force distance, on a
/// closed real mesh and on an open one.
#[test]
fn grid_packets_match_the_points_kernel_and_brute_force_at_an_odd_size() {
    gpu_test(|c| {
        let sphere = Mesh::icosphere(4, 0.8, [0.05, -0.1, 0.0]);
        let mut holed = sphere.clone();
        holed.triangles.retain(|t| t.iter().map(|&i| sphere.positions[i as usize][2]).sum::<f32>() / 3.0 <= 0.5);
        let grid = Grid::new(37, 2.1);
        let s = grid.side();
        let mut gp = Vec::new();
        for i in 0..s {
            for j in 0..s {
                for k in 0..s {
                    gp.push(grid.position(i, j, k));
                }
            }
        }
        let gpt = upload_points(c, &gp);
        for (name, m) in [("spot", spot()), ("holed sphere", holed)] {
            let gv = grid_on(c, &m, &grid, SdfBackend::Device);
            let pv = sdf_on(c, &m, &gpt, SdfBackend::Device);
            let pv64: Vec<f64> = pv.iter().map(|&v| v as f64).collect();
            common::assert_close(&format!("{name}: grid kernel vs points kernel"), &gv, &pv64, 0.0, 1e-6);
            let flips = gv.iter().zip(&pv).filter(|(a, b)| (**a < 0.0) != (**b < 0.0)).count();
            assert_eq!(flips, 0, "{name}: {flips} grid vertices with the other sign than the points kernel");
            // The host threads, seeded by each row's previous vertex, on the grid and at points.
            for (what, hv) in [
                ("host grid", grid_on(c, &m, &grid, SdfBackend::Host)),
                ("host points", sdf_on(c, &m, &gpt, SdfBackend::Host)),
            ] {
                common::assert_close(&format!("{name}: {what} vs grid kernel"), &hv, &pv64, 0.0, 1e-6);
                let flips = hv.iter().zip(&gv).filter(|(a, b)| (**a < 0.0) != (**b < 0.0)).count();
                assert_eq!(flips, 0, "{name}: {flips} vertices where the {what} has the kernel's other sign");
            }
            let (mut worst, mut inside) = (0f64, 0usize);
            for idx in (0..gp.len()).step_by(11) {
                let (d, _) = reference(&m, gp[idx].map(|x| x as f64));
                let err = (gv[idx].abs() as f64 - d).abs();
                worst = worst.max(err);
                assert!(err <= 2e-5, "{name}: vertex {idx} {:?}: |sdf| {} vs exact {d}", gp[idx], gv[idx].abs());
                inside += (gv[idx] < 0.0) as usize;
            }
            assert!(inside > 0, "{name}: no sampled vertex inside");
            eprintln!("{name}: {} grid vertices, worst distance error {worst:.2e} on every 11th", gv.len());
        }
    });
}

#[test]
fn open_meshes_keep_exact_distances_and_a_robust_sign() {
    gpu_test(|c| {
        let sphere = Mesh::icosphere(4, 0.8, [0.0; 3]);
        // Punch a hole: drop the cap of triangles whose centroid has z > 0.6 (about 41° wide).
        let mut holed = sphere.clone();
        holed.triangles.retain(|t| t.iter().map(|&i| sphere.positions[i as usize][2]).sum::<f32>() / 3.0 <= 0.6);
        let removed = sphere.triangles.len() - holed.triangles.len();
        assert!(removed > 100 && removed < sphere.triangles.len() / 5, "{removed} triangles removed");

        let mut rng = Rng::new(3);
        let mut pts = Vec::new();
        // Well inside: |p| < 0.6 below the hole; well outside: |p| > 0.95.
        while pts.len() < 1500 {
            let p = [0; 3].map(|_| rng.range(-1.05, 1.05));
            let l = norm(p);
            if (l < 0.6 && p[2] < 0.3) || l > 0.95 {
                pts.push(p.map(|x| x as f32));
            }
        }
        let t = upload_points(c, &pts);
        for b in BACKENDS {
            let got = sdf_on(c, &holed, &t, b);
            let w = winding_on(c, &holed, &t, b);
            let mut werr = 0f64;
            for (i, p) in pts.iter().enumerate() {
                let (d, w_exact) = reference(&holed, p.map(|x| x as f64));
                assert!((got[i].abs() as f64 - d).abs() < 2e-5, "{b:?} {p:?}: |sdf| {} vs {d}", got[i]);
                werr = werr.max((w[i] as f64 - w_exact).abs());
                // First-order far field at β = 2: the measured worst error here is 2.3e-2.
                assert!((w[i] as f64 - w_exact).abs() < 0.03, "{b:?} {p:?}: fast winding {} vs exact {w_exact}", w[i]);
                let inside = norm(p.map(|x| x as f64)) < 0.6;
                assert_eq!(got[i] < 0.0, inside, "{b:?} {p:?}: sdf {} with winding {}", got[i], w[i]);
                if inside {
                    // The hole lowers w below 1 but not to the cut.
                    assert!(w[i] < 0.999 && w[i] > 0.6, "{p:?}: winding {}", w[i]);
                }
            }
            eprintln!("holed sphere ({b:?}): worst fast-winding error {werr:.2e}");

            // A single open sheet has |w| < 0.5 on both sides: an unsigned distance.
            let sheet = Mesh {
                positions: vec![[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]],
                triangles: vec![[0, 1, 2], [0, 2, 3]],
                ..Default::default()
            };
            let q = upload_points(c, &[[0.1, 0.2, 0.3], [0.1, 0.2, -0.3], [0.9, 0.0, 0.0]]);
            let s = sdf_on(c, &sheet, &q, b);
            common::assert_close(&format!("{b:?}: sheet"), &s, &[0.3, 0.3, 0.4], 0.0, 1e-6);
        }
    });
}

#[test]
fn bad_inputs_are_errors() {
    gpu_test(|c| {
        let m = Mesh::icosphere(1, 0.5, [0.0; 3]);
        let bad = Tensor::from_f32(c, &[0.0; 8], [4, 2]).unwrap();
        let e = sdf_points(c, &m, &bad).unwrap_err().to_string();
        assert!(e.contains("sdf_points") && e.contains("[M, 3]"), "{e}");
        let e = sdf_grid(c, &Mesh::default(), &Grid::new(8, 2.1)).unwrap_err().to_string();
        assert!(e.contains("sdf_grid") && e.contains("no triangles"), "{e}");
        let e = sdf_grid(c, &m, &Grid::new(0, 2.1)).unwrap_err().to_string();
        assert!(e.contains("resolution 0"), "{e}");
        for b in BACKENDS {
            let e = mesh_on(c, &m, b).points(&bad, false).unwrap_err().to_string();
            assert!(e.contains("[M, 3]"), "{b:?}: {e}");
            let e = mesh_on(c, &m, b).grid(&Grid::new(8, f32::NAN), false).unwrap_err().to_string();
            assert!(e.contains("scale NaN"), "{b:?}: {e}");
            let e = SdfMesh::with_backend(c, "test", &Mesh::default(), b).err().unwrap().to_string();
            assert!(e.contains("no triangles"), "{b:?}: {e}");
        }
    });
}

/// A fresh file path `name` in its own scratch folder (tests run in parallel).
fn tmp(name: &str) -> PathBuf {
    common::tmp_dir(&format!("geometry-{name}")).join(name)
}

#[test]
fn cache_round_trips_and_rejects_corrupt_files() {
    gpu_test(|c| {
        let m = Mesh::icosphere(3, 0.6, [0.05, 0.0, -0.1]);
        let grid = Grid::new(16, 2.1);
        let sdf = sdf_grid(c, &m, &grid).unwrap();
        let vals = sdf.to_vec_f32().unwrap();

        let p32 = tmp("sphere32.sdf");
        SdfCache::from_tensor(&sdf, &m, &grid, Precision::F32).unwrap().save(&p32).unwrap();
        let back = SdfCache::load_for(&p32, &m, &grid).unwrap();
        assert_eq!(back.values, vals);
        assert_eq!((back.grid, back.mesh_hash, back.precision), (grid, mesh_hash(&m), Precision::F32));
        assert_eq!(std::fs::metadata(&p32).unwrap().len(), 48 + 17 * 17 * 17 * 4);

        let p16 = tmp("sphere16.sdf");
        SdfCache::from_tensor(&sdf, &m, &grid, Precision::F16).unwrap().save(&p16).unwrap();
        let b16 = SdfCache::load(&p16).unwrap();
        assert_eq!(b16.precision, Precision::F16);
        let want: Vec<f64> = vals.iter().map(|&v| v as f64).collect();
        common::assert_close("f16 cache", &b16.values, &want, 1e-3, 1e-4);
        assert_eq!(std::fs::metadata(&p16).unwrap().len(), 48 + 17 * 17 * 17 * 2);

        // Wrong mesh or grid: stale.
        let other = Mesh::icosphere(3, 0.61, [0.05, 0.0, -0.1]);
        let e = SdfCache::load_for(&p32, &other, &grid).unwrap_err().to_string();
        assert!(e.contains("sphere32.sdf") && e.contains("stale"), "{e}");
        let e = SdfCache::load_for(&p32, &m, &Grid::new(32, 2.1)).unwrap_err().to_string();
        assert!(e.contains("N = 16"), "{e}");

        let bytes = std::fs::read(&p32).unwrap();
        let corrupt = |name: &str, data: &[u8]| {
            let p = tmp(name);
            std::fs::write(&p, data).unwrap();
            SdfCache::load(&p).unwrap_err().to_string()
        };
        let e = corrupt("short.sdf", &bytes[..bytes.len() - 10]);
        assert!(e.contains("short.sdf") && e.contains("truncated"), "{e}");
        let e = corrupt("header.sdf", &bytes[..20]);
        assert!(e.contains("header.sdf") && e.contains("truncated") && e.contains("header"), "{e}");
        let mut b = bytes.clone();
        b[0] = b'X';
        let e = corrupt("magic.sdf", &b);
        assert!(e.contains("magic.sdf") && e.contains("magic"), "{e}");
        let mut b = bytes.clone();
        b.extend_from_slice(&[0; 12]);
        let e = corrupt("long.sdf", &b);
        assert!(e.contains("long.sdf") && e.contains("size mismatch"), "{e}");
        let mut b = bytes.clone();
        b[1000] ^= 0x40;
        let e = corrupt("flip.sdf", &b);
        assert!(e.contains("flip.sdf") && e.contains("checksum"), "{e}");
        let mut b = bytes.clone();
        b[8] = 9;
        let e = corrupt("version.sdf", &b);
        assert!(e.contains("version 9"), "{e}");
        let e = SdfCache::load(tmp("missing.sdf")).unwrap_err().to_string();
        assert!(e.contains("missing.sdf"), "{e}");
        // A well-formed file (valid checksum) holding a NaN: named, with the grid vertex.
        let mut with_nan = SdfCache::load(&p32).unwrap();
        with_nan.values[(3 * 17 + 4) * 17 + 5] = f32::NAN;
        let pn = tmp("nan.sdf");
        with_nan.save(&pn).unwrap();
        let e = SdfCache::load(&pn).unwrap_err().to_string();
        assert!(e.contains("nan.sdf") && e.contains("non-finite") && e.contains("(3, 4, 5)"), "{e}");

        // The cached entry point: a miss computes and saves, a hit reloads the same values.
        let pc = tmp("cached.sdf");
        let _ = std::fs::remove_file(&pc);
        let (a, hit) = sdf_grid_cached(c, &m, &grid, &pc, Precision::F32).unwrap();
        assert!(!hit && pc.exists());
        let (b, hit) = sdf_grid_cached(c, &m, &grid, &pc, Precision::F32).unwrap();
        assert!(hit);
        assert_eq!(a.to_vec_f32().unwrap(), b.to_vec_f32().unwrap());
        // No temporary files are left behind.
        let leftovers: Vec<_> = std::fs::read_dir(pc.parent().unwrap())
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    });
}

#[test]
fn cli_writes_a_cache_matching_the_library() {
    let out = tmp("spot-cli.sdf");
    let o = common::dimer()
        .args(["--validate", "sdf"])
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj"))
        .args(["--res", "12", "--f16", "--out"])
        .arg(&out)
        .env_remove("DIMER_DEVICE")
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "dimer sdf failed:\n{so}\n{se}");
    assert!(so.contains("normalised") && so.contains("13³"), "{so}");
    let m = spot();
    let cache = SdfCache::load_for(&out, &m, &Grid::new(12, 2.1)).unwrap();
    assert_eq!(cache.precision, Precision::F16);
    gpu_test(|c| {
        let want = sdf_grid(c, &m, &Grid::new(12, 2.1)).unwrap().to_vec_f32().unwrap();
        let want: Vec<f64> = want.iter().map(|&v| v as f64).collect();
        common::assert_close("dimer sdf vs sdf_grid", &cache.values, &want, 1e-3, 1e-4);
    });
    let o = common::dimer().args(["sdf", "/nonexistent/mesh.obj", "--out"]).arg(&out).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/mesh.obj"));
}
