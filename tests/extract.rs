//! Mesh extraction (dual and classic marching cubes) and the SDF losses: analytic shapes,
//! topology on random fields, scikit-image cross-check, gradient checks.

#[path = "common/mod.rs"]
mod common;

use common::{gpu_test, gradcheck, gradcheck_in, python_with, Rng};
use dimer::geometry::flexicubes::{extract, Method};
use dimer::geometry::losses::{eikonal_loss, sdf_l2_loss, Eikonal};
use dimer::mesh::Mesh;
use dimer::{Context, Tensor};
use std::collections::HashMap;
use std::f64::consts::PI;

const SCALE: f32 = 2.1;
const METHODS: [Method; 3] = [Method::Dmc, Method::DmcTraining, Method::Mc];

fn grid_pos(i: usize, res: usize) -> f64 {
    (i as f64 / res as f64 - 0.5) * SCALE as f64
}

fn field(res: usize, f: impl Fn([f64; 3]) -> f64) -> Vec<f32> {
    let r = res + 1;
    let mut v = Vec::with_capacity(r * r * r);
    for ix in 0..r {
        for iy in 0..r {
            for iz in 0..r {
                v.push(f([grid_pos(ix, res), grid_pos(iy, res), grid_pos(iz, res)]) as f32);
            }
        }
    }
    v
}

fn len3(p: [f64; 3]) -> f64 {
    (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
}

struct Shape {
    name: &'static str,
    sdf: fn([f64; 3]) -> f64,
    area: f64,
    volume: f64,
}

// Rounded box: half-extents (A, B, C) of the core, radius RB (a sharp box loses O(h) area to
// chamfered edges in any marching-cubes variant, so the 1% test uses an exactly known rounded one).
const A: f64 = 0.45;
const B: f64 = 0.35;
const C: f64 = 0.25;
const RB: f64 = 0.15;
const TR: f64 = 0.6;
const TRR: f64 = 0.25;
const CL: f64 = 0.4;
const CR: f64 = 0.35;

fn shapes() -> Vec<Shape> {
    vec![
        Shape { name: "sphere", sdf: |p| len3(p) - 0.7, area: 4.0 * PI * 0.49, volume: 4.0 / 3.0 * PI * 0.343 },
        Shape {
            name: "rounded box",
            sdf: |p| {
                let q = [p[0].abs() - A, p[1].abs() - B, p[2].abs() - C];
                len3([q[0].max(0.0), q[1].max(0.0), q[2].max(0.0)]) + q[0].max(q[1]).max(q[2]).min(0.0) - RB
            },
            area: 8.0 * (A * B + B * C + C * A) + 4.0 * PI * RB * (A + B + C) + 4.0 * PI * RB * RB,
            volume: 8.0 * A * B * C
                + 8.0 * RB * (A * B + B * C + C * A)
                + 2.0 * PI * RB * RB * (A + B + C)
                + 4.0 / 3.0 * PI * RB.powi(3),
        },
        Shape {
            name: "torus",
            sdf: |p| {
                let q = (p[0] * p[0] + p[1] * p[1]).sqrt() - TR;
                (q * q + p[2] * p[2]).sqrt() - TRR
            },
            area: 4.0 * PI * PI * TR * TRR,
            volume: 2.0 * PI * PI * TR * TRR * TRR,
        },
        Shape {
            name: "capsule",
            sdf: |p| len3([p[0] - p[0].clamp(-CL, CL), p[1], p[2]]) - CR,
            area: 2.0 * PI * CR * 2.0 * CL + 4.0 * PI * CR * CR,
            volume: PI * CR * CR * 2.0 * CL + 4.0 / 3.0 * PI * CR.powi(3),
        },
    ]
}

fn area_volume(m: &Mesh) -> (f64, f64) {
    let (mut area, mut vol) = (0.0, 0.0);
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.positions[i as usize].map(|x| x as f64));
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        area += 0.5 * len3(n);
        vol += (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))
            / 6.0;
    }
    (area, vol)
}

/// Closed and consistently oriented: every directed edge appears once and its reverse once.
/// Returns the number of undirected edges.
fn check_closed(what: &str, m: &Mesh) -> usize {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for (i, t) in m.triangles.iter().enumerate() {
        assert!(t[0] != t[1] && t[1] != t[2] && t[0] != t[2], "{what}: triangle {i} repeats a vertex: {t:?}");
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &c) in &directed {
        assert_eq!(c, 1, "{what}: directed edge ({a},{b}) used {c} times (non-manifold or inconsistent winding)");
        assert_eq!(directed.get(&(b, a)), Some(&1), "{what}: edge ({a},{b}) has no opposite half-edge (hole)");
    }
    directed.len() / 2
}

fn run(ctx: &Context, sdf: &[f32], res: usize, method: Method) -> Mesh {
    let t = Tensor::from_f32(ctx, sdf, [sdf.len()]).unwrap();
    extract(&t, res, SCALE, method).unwrap().to_mesh().unwrap()
}

#[test]
fn analytic_shapes_area_volume_closed_outward() {
    gpu_test(|ctx| {
        let res = 128;
        let h = SCALE as f64 / res as f64;
        for s in shapes() {
            let sdf = field(res, s.sdf);
            // The training split shares vertices and crossings with Dmc; one shape covers it here
            // (the random-field, scikit-image and gradient tests run it everywhere).
            let methods: &[Method] = if s.name == "sphere" { &METHODS } else { &[Method::Dmc, Method::Mc] };
            for &method in methods {
                let what = format!("{} {method:?}", s.name);
                let m = run(ctx, &sdf, res, method);
                assert!(!m.triangles.is_empty(), "{what}: empty");
                let edges = check_closed(&what, &m);
                let (area, vol) = area_volume(&m);
                let (ea, ev) = ((area - s.area) / s.area, (vol - s.volume) / s.volume);
                eprintln!(
                    "{what}: V {} F {} area {area:.5} ({:+.3}%) volume {vol:.5} ({:+.3}%)",
                    m.positions.len(),
                    m.triangles.len(),
                    ea * 100.0,
                    ev * 100.0
                );
                assert!(vol > 0.0, "{what}: signed volume {vol} is not positive (faces point inward)");
                assert!(ea.abs() < 0.01, "{what}: area {area} vs analytic {} ({:+.3}%)", s.area, ea * 100.0);
                assert!(ev.abs() < 0.01, "{what}: volume {vol} vs analytic {} ({:+.3}%)", s.volume, ev * 100.0);
                // Vertices lie on the surface: linear crossings to O(h²), group means a bit inside
                // curved surfaces.
                let eps = if method == Method::Mc { 0.02 * h } else { 0.25 * h };
                let worst = m.positions.iter().map(|p| (s.sdf)(p.map(|x| x as f64)).abs()).fold(0.0, f64::max);
                assert!(worst < eps, "{what}: a vertex lies {worst:.2e} from the surface (allowed {eps:.2e})");
                let chi = m.positions.len() as i64 - edges as i64 + m.triangles.len() as i64;
                let genus0 = if s.name == "torus" { 0 } else { 2 };
                assert_eq!(chi, genus0, "{what}: Euler characteristic");
            }
        }
    });
}

#[test]
fn random_fields_give_closed_manifold_meshes() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(7);
        let res = 20;
        for trial in 0..6 {
            // Noise on a sphere, rough enough to hit every ambiguous case, and pure noise; the
            // border is kept positive so the surface cannot leave the grid.
            let r = res + 1;
            let amp = if trial < 3 { 0.3 } else { 1.0 };
            let mut sdf = field(res, |p| len3(p) - 0.6);
            for (i, v) in sdf.iter_mut().enumerate() {
                let (x, y, z) = (i / (r * r), (i / r) % r, i % r);
                let border = [x, y, z].iter().any(|&c| c == 0 || c == res);
                *v = if border { 1.0 } else { *v * (1.0 - amp as f32) + amp as f32 * rng.range(-1.0, 1.0) as f32 };
            }
            for method in METHODS {
                let m = run(ctx, &sdf, res, method);
                let what = format!("trial {trial} {method:?}");
                assert!(!m.triangles.is_empty(), "{what}: empty");
                check_closed(&what, &m);
                let (_, vol) = area_volume(&m);
                assert!(vol > 0.0, "{what}: signed volume {vol}");
            }
        }
    });
}

#[test]
fn all_positive_field_is_empty_and_bad_inputs_are_errors() {
    gpu_test(|ctx| {
        let res = 16;
        let sdf = vec![0.5f32; 17 * 17 * 17];
        for method in METHODS {
            let m = run(ctx, &sdf, res, method);
            assert!(m.positions.is_empty() && m.triangles.is_empty(), "{method:?}: not empty");
        }
        let neg = vec![-0.5f32; 17 * 17 * 17];
        assert!(run(ctx, &neg, res, Method::Dmc).triangles.is_empty());
        let t = Tensor::from_f32(ctx, &sdf, [sdf.len()]).unwrap();
        let e = extract(&t, 15, SCALE, Method::Dmc).err().expect("wrong size must fail");
        assert!(e.to_string().contains("extract"), "{e}");
        let e = extract(&t, 16, -1.0, Method::Mc).err().expect("bad scale must fail");
        assert!(e.to_string().contains("extract"), "{e}");
        // NaN or infinite values (e.g. from a diverged network) are an error, not NaN vertices.
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut f = field(res, |p| len3(p) - 0.5);
            f[(8 * 17 + 8) * 17 + 3] = bad;
            f[5] = bad;
            let t = Tensor::from_f32(ctx, &f, [f.len()]).unwrap();
            for method in METHODS {
                let e = extract(&t, res, SCALE, method).err().expect("non-finite SDF must fail").to_string();
                assert!(e.contains("2 NaN or infinite"), "{method:?} {bad}: {e}");
            }
        }
    });
}

/// Largest distance from a point of `a` to its nearest point of `b` (grid hash, cell `cell`).
fn directed_hausdorff(a: &[[f32; 3]], b: &[[f32; 3]], cell: f64) -> f64 {
    let key = |p: &[f32; 3]| p.map(|x| (x as f64 / cell).floor() as i64);
    let mut hash: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
    for (i, p) in b.iter().enumerate() {
        hash.entry(key(p)).or_default().push(i);
    }
    let mut worst = 0.0f64;
    for p in a {
        let k = key(p);
        let mut best = f64::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = hash.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &j in v {
                            let q = b[j];
                            let d = len3([(p[0] - q[0]) as f64, (p[1] - q[1]) as f64, (p[2] - q[2]) as f64]);
                            best = best.min(d);
                        }
                    }
                }
            }
        }
        worst = worst.max(best.min(cell));
    }
    worst
}

/// scikit-image marching cubes (tools/ref_marching_cubes.py) on `sdf` at `res`, through files in
/// `dir`: (surface area, vertices in the grid frame).
fn skimage_marching_cubes(dir: &std::path::Path, sdf: &[f32], res: usize) -> (f64, Vec<[f32; 3]>) {
    let path = dir.join("sdf.f32");
    let vpath = dir.join("verts.f32");
    std::fs::write(&path, bytemuck_bytes(sdf)).unwrap();
    let out = std::process::Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tools/ref_marching_cubes.py"))
        .args([path.to_str().unwrap(), &res.to_string(), &SCALE.to_string(), vpath.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "ref_marching_cubes.py failed: {}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout).to_string();
    let area: f64 = line.split("\"area\": ").nth(1).unwrap().split([',', '}']).next().unwrap().trim().parse().unwrap();
    let raw = std::fs::read(&vpath).unwrap();
    let verts = raw
        .chunks_exact(12)
        .map(|c| [0, 1, 2].map(|k| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().unwrap())))
        .collect();
    (area, verts)
}

#[test]
fn matches_scikit_image_marching_cubes() {
    if let Err(why) = python_with("skimage.measure") {
        eprintln!("SKIPPED matches_scikit_image_marching_cubes: python3 with scikit-image is unavailable ({why}); run tools/setup.sh");
        return;
    }
    gpu_test(|ctx| {
        let res = 96;
        let h = SCALE as f64 / res as f64;
        let dir = common::tmp_dir("extract");
        for s in [&shapes()[0], &shapes()[2]] {
            let sdf = field(res, s.sdf);
            let (ref_area, ref_v) = skimage_marching_cubes(&dir, &sdf, res);
            for method in METHODS {
                let m = run(ctx, &sdf, res, method);
                let (area, _) = area_volume(&m);
                let rel = (area - ref_area) / ref_area;
                let hd = directed_hausdorff(&m.positions, &ref_v, 2.0 * h).max(directed_hausdorff(
                    &ref_v,
                    &m.positions,
                    2.0 * h,
                ));
                eprintln!(
                    "{} {method:?}: area {area:.5} vs skimage {ref_area:.5} ({:+.3}%), vertex Hausdorff {:.3} h",
                    s.name,
                    rel * 100.0,
                    hd / h
                );
                assert!(rel.abs() < 0.01, "{} {method:?}: area {area} vs skimage {ref_area}", s.name);
                // MC shares skimage's edge crossings; dual vertices sit inside cubes, within a cell.
                let allowed = if method == Method::Mc { 1e-3 * h } else { h };
                assert!(hd < allowed, "{} {method:?}: Hausdorff {hd} (allowed {allowed})", s.name);
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// Sizes around the 32-bit word boundaries of the packed occupancy (R = res + 1 vertices per
/// column, 32 per word): MC must give one vertex per sign-changing grid edge, each at one of
/// scikit-image's crossings, and DMC a closed, consistently oriented mesh, on a noisy field with
/// many ambiguous cubes.
#[test]
fn word_boundary_sizes_match_scikit_image() {
    if let Err(why) = python_with("skimage.measure") {
        eprintln!("SKIPPED word_boundary_sizes_match_scikit_image: python3 with scikit-image is unavailable ({why}); run tools/setup.sh");
        return;
    }
    gpu_test(|ctx| {
        let dir = common::tmp_dir("extract-wb");
        for (i, res) in [1usize, 30, 31, 32, 33, 63, 64, 65].into_iter().enumerate() {
            let h = SCALE as f64 / res as f64;
            let sdf = if res == 1 {
                // One cube: corner 5 inside only.
                (0..8).map(|k| if k == 5 { -0.3 } else { 0.4 + 0.1 * k as f32 }).collect()
            } else {
                small_field(res, 40 + i as u64, 0.0)
            };
            let (_, ref_v) = skimage_marching_cubes(&dir, &sdf, res);
            let mc = run(ctx, &sdf, res, Method::Mc);
            // One MC vertex per grid edge with a sign change, counted here on the CPU.
            let r = res + 1;
            let at = |x: usize, y: usize, z: usize| sdf[(x * r + y) * r + z] < 0.0;
            let mut edges = 0;
            for x in 0..r {
                for y in 0..r {
                    for z in 0..r {
                        edges += [(x + 1, y, z), (x, y + 1, z), (x, y, z + 1)]
                            .iter()
                            .filter(|&&(a, b, c)| a < r && b < r && c < r && at(a, b, c) != at(x, y, z))
                            .count();
                    }
                }
            }
            assert_eq!(mc.positions.len(), edges, "res {res}: MC vertices vs sign-changing grid edges");
            // Every one of them is one of scikit-image's crossings (Lewiner adds interior vertices
            // for some ambiguous subcases, so only this direction is exact).
            let hd = directed_hausdorff(&mc.positions, &ref_v, 2.0 * h);
            assert!(hd < 1e-3 * h, "res {res}: MC vertex to skimage distance {hd}");
            assert!(
                ref_v.len() >= edges,
                "res {res}: skimage has fewer vertices ({}) than surface edges ({edges})",
                ref_v.len()
            );
            for method in [Method::Dmc, Method::DmcTraining] {
                let m = run(ctx, &sdf, res, method);
                if res == 1 {
                    // DMC quads live on grid edges shared by 4 cubes; a single cube has none.
                    assert!(m.triangles.is_empty(), "res 1 {method:?}: a lone cube has no interior edge");
                } else {
                    check_closed(&format!("res {res} {method:?}"), &m);
                    assert!(!m.triangles.is_empty(), "res {res} {method:?}: empty");
                }
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// Extraction gradients at sizes whose columns straddle occupancy words, as a directional
/// derivative over the whole grid: ⟨dL/ds, δ⟩ against (L(s + εδ) − L(s − εδ)) / 2ε for a random
/// δ on every grid value and L = Σ w·vertices (random w), so every surface vertex is exercised.
#[test]
fn extraction_gradient_at_word_boundaries() {
    gpu_test(|ctx| {
        for res in [31usize, 32, 33] {
            let sdf = small_field(res, 7 + res as u64, 0.02);
            let mut rng = Rng::new(res as u64);
            let delta = rng.vec_uniform(sdf.len(), -1.0, 1.0);
            for method in METHODS {
                let t = Tensor::from_f32(ctx, &sdf, [sdf.len()]).unwrap();
                let ex = extract(&t, res, SCALE, method).unwrap();
                let w = rng.vec_uniform(ex.num_vertices() * 3, -1.0, 1.0);
                let wt = Tensor::from_f32(ctx, &w, [ex.num_vertices(), 3]).unwrap();
                let g = ex.backward(&wt).unwrap().to_vec_f32().unwrap();
                let analytic: f64 = g.iter().zip(&delta).map(|(&a, &b)| a as f64 * b as f64).sum();
                let magnitude: f64 = g.iter().zip(&delta).map(|(&a, &b)| (a as f64 * b as f64).abs()).sum();
                let eps = 2e-3f32;
                let loss = |sign: f32| -> f64 {
                    let s: Vec<f32> = sdf.iter().zip(&delta).map(|(&v, &d)| v + sign * eps * d).collect();
                    let v = run(ctx, &s, res, method).positions;
                    assert_eq!(v.len() * 3, w.len(), "res {res} {method:?}: the perturbation changed the topology");
                    v.iter().flatten().zip(&w).map(|(&a, &b)| a as f64 * b as f64).sum()
                };
                let fd = (loss(1.0) - loss(-1.0)) / (2.0 * eps as f64);
                // Relative to Σ|g·δ|: cancellation in the sum must not inflate the f32 noise.
                let err = (analytic - fd).abs() / magnitude;
                eprintln!("res {res} {method:?}: directional derivative {analytic:.6} vs finite difference {fd:.6} (rel {err:.2e})");
                assert!(g.iter().any(|&x| x != 0.0));
                assert!(err < 1e-2, "res {res} {method:?}: {analytic} vs {fd}");
            }
        }
    });
}

/// Cyclic rotation that starts a triangle at its smallest index (orientation kept).
fn canonical(t: [usize; 3]) -> [usize; 3] {
    let k = (0..3).min_by_key(|&i| t[i]).unwrap();
    [t[k], t[(k + 1) % 3], t[(k + 2) % 3]]
}

/// DMC against an independent numpy port of FlexiCubes' forward pass on FlexiCubes' published
/// tables (tools/ref_flexicubes.py): every vertex at the same place (1e-5), and the same
/// triangles with the same orientation, in both splits, on fields full of ambiguous cubes.
#[test]
fn dmc_matches_flexicubes_reference() {
    if let Err(why) = python_with("numpy") {
        eprintln!(
            "SKIPPED dmc_matches_flexicubes_reference: python3 with numpy is unavailable ({why}); run tools/setup.sh"
        );
        return;
    }
    gpu_test(|ctx| {
        let dir = common::tmp_dir("extract-fc");
        let mut rng = Rng::new(77);
        let fields: Vec<(&str, usize, Vec<f32>)> = vec![
            ("noisy sphere", 20, small_field(20, 11, 0.0)),
            ("noisy sphere", 33, small_field(33, 12, 0.0)),
            ("uniform noise", 12, rng.vec_uniform(13 * 13 * 13, -1.0, 1.0)),
            ("sphere", 32, field(32, |p| len3(p) - 0.7)),
        ];
        for (name, res, sdf) in &fields {
            let path = dir.join("sdf.f32");
            std::fs::write(&path, bytemuck_bytes(sdf)).unwrap();
            for method in [Method::Dmc, Method::DmcTraining] {
                let prefix = dir.join("ref");
                let mut cmd = std::process::Command::new("python3");
                cmd.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tools/ref_flexicubes.py")).args([
                    path.to_str().unwrap(),
                    &res.to_string(),
                    &SCALE.to_string(),
                    prefix.to_str().unwrap(),
                ]);
                if method == Method::DmcTraining {
                    cmd.arg("--training");
                }
                let out = cmd.output().unwrap();
                assert!(out.status.success(), "ref_flexicubes.py failed: {}", String::from_utf8_lossy(&out.stderr));
                let info = String::from_utf8_lossy(&out.stdout).trim().to_string();
                let rv: Vec<[f64; 3]> = std::fs::read(dir.join("ref.verts.f64"))
                    .unwrap()
                    .chunks_exact(24)
                    .map(|c| [0, 1, 2].map(|k| f64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap())))
                    .collect();
                let rf: Vec<[usize; 3]> = std::fs::read(dir.join("ref.faces.i64"))
                    .unwrap()
                    .chunks_exact(24)
                    .map(|c| [0, 1, 2].map(|k| i64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap()) as usize))
                    .collect();
                let m = run(ctx, sdf, *res, method);
                let what = format!("{name} {res}³ {method:?} (reference {info})");
                assert_eq!(m.positions.len(), rv.len(), "{what}: vertex count");
                assert_eq!(m.triangles.len(), rf.len(), "{what}: face count");
                // Our vertex i -> the reference vertex at the same place (a bijection).
                let mut order: Vec<usize> = (0..rv.len()).collect();
                order.sort_by(|&a, &b| rv[a][0].partial_cmp(&rv[b][0]).unwrap());
                let xs: Vec<f64> = order.iter().map(|&i| rv[i][0]).collect();
                let mut map = vec![usize::MAX; m.positions.len()];
                let mut taken = vec![false; rv.len()];
                for (i, p) in m.positions.iter().enumerate() {
                    let p = p.map(|v| v as f64);
                    let lo = xs.partition_point(|&x| x < p[0] - 1e-5);
                    let mut best = (f64::INFINITY, usize::MAX);
                    for &j in order[lo..].iter().take_while(|&&j| rv[j][0] <= p[0] + 1e-5) {
                        let d = (0..3).map(|k| (rv[j][k] - p[k]).powi(2)).sum::<f64>().sqrt();
                        if d < best.0 && !taken[j] {
                            best = (d, j);
                        }
                    }
                    assert!(best.0 < 1e-5, "{what}: our vertex {i} at {p:?} has no reference vertex within 1e-5");
                    taken[best.1] = true;
                    map[i] = best.1;
                }
                let mut ours: Vec<[usize; 3]> =
                    m.triangles.iter().map(|t| canonical(t.map(|v| map[v as usize]))).collect();
                let mut theirs: Vec<[usize; 3]> = rf.iter().map(|&t| canonical(t)).collect();
                ours.sort();
                theirs.sort();
                let diff = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
                assert!(diff == 0, "{what}: {diff} of {} triangles differ", ours.len());
                eprintln!("{what}: identical ({} vertices, {} triangles)", rv.len(), rf.len());
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    });
}

fn bytemuck_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A small sphere-plus-noise field with no value within `gap` of 0, so that ±eps perturbations
/// keep the topology (and the output size) fixed.
fn small_field(res: usize, seed: u64, gap: f32) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    field(res, |p| len3(p) - 0.55)
        .into_iter()
        .map(|v| {
            let v = v + rng.range(-0.08, 0.08) as f32;
            if v.abs() < gap {
                if v < 0.0 {
                    -gap
                } else {
                    gap
                }
            } else {
                v
            }
        })
        .collect()
}

#[test]
fn extraction_gradient_matches_finite_differences() {
    gpu_test(|_| {
        let res = 8;
        let sdf = small_field(res, 3, 0.02);
        let n = sdf.len();
        for method in METHODS {
            gradcheck(
                &format!("extract {method:?}"),
                &[(sdf.clone(), vec![n])],
                |x| Ok(extract(&x[0], res, SCALE, method)?.vertices),
                2e-3,
                2e-2,
                200,
            );
        }
    });
}

#[test]
fn explicit_backward_equals_tape() {
    gpu_test(|ctx| {
        let res = 10;
        let sdf = small_field(res, 5, 0.0);
        let t = Tensor::from_f32(ctx, &sdf, [sdf.len()]).unwrap();
        let tape = dimer::Tape::new();
        let w = tape.watch(&t);
        let ex = extract(&w, res, SCALE, Method::DmcTraining).unwrap();
        let mut rng = Rng::new(1);
        let g = rng.vec_uniform(ex.num_vertices() * 3, -1.0, 1.0);
        let gt = Tensor::from_f32(ctx, &g, [ex.num_vertices(), 3]).unwrap();
        let a = tape.backward_with(&ex.vertices, &gt).unwrap().get(&w).unwrap().to_vec_f32().unwrap();
        let b = ex.backward(&gt).unwrap().to_vec_f32().unwrap();
        assert_eq!(a, b);
        assert!(a.iter().any(|&x| x != 0.0));
    });
}

#[test]
fn losses_values_and_gradients() {
    gpu_test(|ctx| {
        // Trilinear interpolation and central differences are exact on linear fields.
        let res = 12;
        for (k, want) in [(1.0f64, 0.0f64), (2.0, 1.0), (0.5, 0.25)] {
            let f = field(res, |p| k * (0.6 * p[0] - 0.8 * p[2]));
            let t = Tensor::from_f32(ctx, &f, [f.len()]).unwrap();
            let l = eikonal_loss(&t, res, SCALE, Eikonal { points: 5000, seed: 9, h: None }).unwrap().item().unwrap()
                as f64;
            assert!((l - want).abs() < 1e-4, "eikonal of a field with |grad| = {k}: {l}, want {want}");
        }
        let mut rng = Rng::new(11);
        let a = rng.vec_normal(1000, 1.0);
        let b = rng.vec_normal(1000, 1.0);
        let want: f64 = a.iter().zip(&b).map(|(&x, &y)| ((x - y) as f64).powi(2)).sum::<f64>() / 1000.0;
        let ta = Tensor::from_f32(ctx, &a, [1000]).unwrap();
        let tb = Tensor::from_f32(ctx, &b, [1000]).unwrap();
        let got = sdf_l2_loss(&ta, &tb).unwrap().item().unwrap() as f64;
        assert!((got - want).abs() < 1e-5 * want, "sdf_l2 {got} vs {want}");

        gradcheck(
            "sdf_l2_loss",
            &[(a.clone(), vec![1000]), (b.clone(), vec![1000])],
            |x| sdf_l2_loss(&x[0], &x[1]),
            1e-2,
            1e-3,
            50,
        );
        let res = 6;
        let g = small_field(res, 13, 0.0);
        let n = g.len();
        gradcheck(
            "eikonal_loss",
            &[(g.clone(), vec![n])],
            |x| eikonal_loss(&x[0], res, SCALE, Eikonal { points: 400, seed: 3, h: None }),
            1e-2,
            2e-3,
            120,
        );
        // The compare-and-swap atomics of the scatter (devices without float atomic add).
        let cas = dimer::Context::with_options(dimer::ContextOptions {
            validate: true,
            cas_atomics: true,
            ..Default::default()
        })
        .unwrap();
        assert!(!cas.native_float_atomics());
        gradcheck_in(
            &cas,
            "eikonal_loss (cas atomics)",
            &[(g, vec![n])],
            |x| eikonal_loss(&x[0], res, SCALE, Eikonal { points: 400, seed: 3, h: None }),
            1e-2,
            2e-3,
            120,
        );
        cas.sync().unwrap();
        assert!(cas.validation_messages().is_empty(), "{:?}", cas.validation_messages());
    });
}
