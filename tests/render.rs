//! Ground-truth rendering: the compute rasterizer and shading passes against analytic CPU
//! ray casts (sphere, cube, random triangle soups), a textured quad, frame conversions, and the
//! `dimer render` CLI end to end.

#[path = "common/mod.rs"]
mod common;

use common::{dimer, gpu_test, Rng};
use dimer::io::image::{linear_to_srgb, srgb_to_linear, to_u8};
use dimer::mesh::{Material, Mesh, Texture};
use dimer::render::camera::*;
use dimer::render::gt::{render_view, GtOptions, GtView, Pass};
use dimer::render::interpolate::interpolate;
use dimer::render::raster::{rasterize, GpuMesh, NormalMode};
use dimer::Tensor;
use glam::Vec3;

/// Icosphere of radius `r`, `level` subdivisions (20·4^level triangles), outward winding.
fn icosphere(r: f32, level: u32) -> Mesh {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut v: Vec<Vec3> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|p| Vec3::from_array(*p).normalize())
    .collect();
    let mut f: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..level {
        let mut mid = std::collections::HashMap::new();
        let mut nf = Vec::new();
        let mut m = |a: u32, b: u32, v: &mut Vec<Vec3>| -> u32 {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push(((v[a as usize] + v[b as usize]) * 0.5).normalize());
                v.len() as u32 - 1
            })
        };
        for [a, b, c] in f {
            let (ab, bc, ca) = (m(a, b, &mut v), m(b, c, &mut v), m(c, a, &mut v));
            nf.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = nf;
    }
    Mesh { positions: v.iter().map(|p| (*p * r).to_array()).collect(), triangles: f, ..Default::default() }
}

/// Axis-aligned cube of half-size h, 12 triangles.
fn cube(h: f32) -> Mesh {
    let mut positions = Vec::new();
    for i in 0..8u32 {
        positions.push([
            if i & 1 != 0 { h } else { -h },
            if i & 2 != 0 { h } else { -h },
            if i & 4 != 0 { h } else { -h },
        ]);
    }
    let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
    Mesh { positions, triangles, ..Default::default() }
}

fn ray_sphere(o: Vec3, d: Vec3, r: f32) -> Option<f32> {
    let (o, d) = (o.as_dvec3(), d.as_dvec3());
    let b = o.dot(d);
    let c = o.dot(o) - (r as f64).powi(2);
    let disc = b * b - c;
    (disc >= 0.0).then(|| (-b - disc.sqrt()) as f32)
}

/// Slab test: (t, outward normal of the hit face).
fn ray_box(o: Vec3, d: Vec3, h: f32) -> Option<(f32, Vec3)> {
    let (mut t0, mut t1, mut axis) = (f32::NEG_INFINITY, f32::INFINITY, 0);
    for k in 0..3 {
        let (a, b) = ((-h - o[k]) / d[k], (h - o[k]) / d[k]);
        let (lo, hi) = (a.min(b), a.max(b));
        if lo > t0 {
            t0 = lo;
            axis = k;
        }
        t1 = t1.min(hi);
    }
    if t0 > t1 || t1 < 0.0 {
        return None;
    }
    let mut n = Vec3::ZERO;
    n[axis] = if d[axis] > 0.0 { -1.0 } else { 1.0 };
    Some((t0, n))
}

fn ss1(res: u32) -> GtOptions {
    GtOptions { res, ss: 1, ..Default::default() }
}

#[test]
fn sphere_normals_depth_and_mask_match_the_analytic_ray_cast() {
    gpu_test(|ctx| {
        let r = 0.8;
        let mesh = icosphere(r, 5);
        let gpu = GpuMesh::upload(ctx, &mesh, NormalMode::Vertex).unwrap();
        let res = 128;
        for cam in [Camera::orbit(30.0, 20.0, 4.0, 30.0), Camera::orbit(250.0, -40.0, 3.5, 30.0)] {
            let v = render_view(&gpu, &cam, &ss1(res)).unwrap();
            let (mut both, mut disagree, mut worst_deg, mut worst_d) = (0, 0, 0.0f32, 0.0f32);
            for py in 0..res {
                for px in 0..res {
                    let i = (py * res + px) as usize;
                    let (o, d) = cam.ray(px as f32, py as f32, res);
                    match (ray_sphere(o, d, r), v.mask(i) > 0.0) {
                        (Some(t), true) => {
                            both += 1;
                            let n = (o + t * d).normalize();
                            // Off the silhouette (grazing rays amplify the tessellation error).
                            if n.dot(-d) > 0.2 {
                                worst_deg = worst_deg.max(v.normal_world(i).angle_between(n).to_degrees());
                                worst_d = worst_d.max((v.distance(i) - t).abs());
                            }
                            // z-depth is the distance projected on the view axis.
                            let fwd = -cam.c2w.z_axis.truncate();
                            assert!((v.zdepth(i) - v.distance(i) * d.dot(fwd)).abs() < 1e-4);
                        }
                        (None, false) => {}
                        _ => disagree += 1,
                    }
                }
            }
            // The tessellated sphere is inscribed: misses only at the silhouette, a sliver.
            let ring = (2.0 * std::f32::consts::PI * (r / 4.0) * cam.focal() * res as f32) as usize;
            assert!(both > 1000, "{both} pixels hit");
            assert!(disagree < ring / 10, "{disagree} mask disagreements (silhouette {ring} px)");
            assert!(worst_deg < 0.5, "normal off by {worst_deg}°");
            assert!(worst_d < 2e-3, "distance off by {worst_d}");
        }
    });
}

#[test]
fn antialiased_mask_area_matches_the_projected_area() {
    gpu_test(|ctx| {
        let res = 96u32;
        // Sphere seen from distance D: a disc of angular radius asin(r/D) around the centre.
        let (r, dist) = (0.8f32, 4.0f32);
        let gpu = GpuMesh::upload(ctx, &icosphere(r, 5), NormalMode::Face).unwrap();
        let cam = Camera::orbit(10.0, 30.0, dist, 30.0);
        let v = render_view(&gpu, &cam, &GtOptions { res, ss: 4, ..Default::default() }).unwrap();
        let area: f64 = (0..(res * res) as usize).map(|i| v.mask(i) as f64).sum();
        let rho = (cam.focal() * res as f32) as f64 * ((r / dist).asin() as f64).tan();
        let want = std::f64::consts::PI * rho * rho;
        assert!((area / want - 1.0).abs() < 0.01, "sphere mask area {area} vs analytic {want}");
        assert!(v.data.chunks(16).any(|p| p[0] > 0.05 && p[0] < 0.95), "no fractional coverage at the edge");
        // Cube: the convex hull of the 8 projected corners.
        let h = 0.6;
        let gpu = GpuMesh::upload(ctx, &cube(h), NormalMode::Face).unwrap();
        let cam = Camera::orbit(35.0, 25.0, 4.0, 30.0);
        let v = render_view(&gpu, &cam, &GtOptions { res, ss: 4, ..Default::default() }).unwrap();
        let area: f64 = (0..(res * res) as usize).map(|i| v.mask(i) as f64).sum();
        let mut pts: Vec<(f64, f64)> = cube(h)
            .positions
            .iter()
            .map(|p| {
                let (x, y, _) = project(&cam, Vec3::from_array(*p), res).unwrap();
                (x as f64, y as f64)
            })
            .collect();
        let want = hull_area(&mut pts);
        assert!((area / want - 1.0).abs() < 0.01, "cube mask area {area} vs analytic {want}");
    });
}

fn hull_area(p: &mut [(f64, f64)]) -> f64 {
    p.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut h: Vec<(f64, f64)> = Vec::new();
    for pass in 0..2 {
        let start = h.len();
        let it: Box<dyn Iterator<Item = &(f64, f64)>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in it {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    let n = h.len();
    (0..n).map(|i| h[i].0 * h[(i + 1) % n].1 - h[(i + 1) % n].0 * h[i].1).sum::<f64>().abs() / 2.0
}

#[test]
fn cube_face_normals_and_depth_match_the_slab_test() {
    gpu_test(|ctx| {
        let h = 0.7;
        let gpu = GpuMesh::upload(ctx, &cube(h), NormalMode::Face).unwrap();
        let res = 128;
        for cam in [Camera::orbit(35.0, 25.0, 4.0, 30.0), Camera::orbit(200.0, -50.0, 3.5, 30.0)] {
            let v = render_view(&gpu, &cam, &ss1(res)).unwrap();
            let (mut both, mut bad_mask, mut bad_normal, mut worst_d) = (0, 0, 0, 0.0f32);
            for py in 0..res {
                for px in 0..res {
                    let i = (py * res + px) as usize;
                    let (o, d) = cam.ray(px as f32, py as f32, res);
                    match (ray_box(o, d, h), v.mask(i) > 0.0) {
                        (Some((t, n)), true) => {
                            both += 1;
                            if v.normal_world(i).distance(n) > 1e-4 {
                                bad_normal += 1; // a pixel centre on a cube edge
                            }
                            worst_d = worst_d.max((v.distance(i) - t).abs());
                        }
                        (None, false) => {}
                        _ => bad_mask += 1,
                    }
                }
            }
            assert!(both > 2000);
            assert!(bad_mask <= 4, "{bad_mask} mask disagreements");
            assert!(bad_normal <= 4, "{bad_normal} wrong face normals");
            assert!(worst_d < 1e-4 * 4.0, "distance off by {worst_d}");
        }
    });
}

/// Random triangles in a ball; some share edges (quads split in two) to exercise the fill rule.
fn soup(rng: &mut Rng, n: usize) -> Mesh {
    let mut m = Mesh::default();
    for _ in 0..n {
        let c = Vec3::new(rng.range(-0.8, 0.8) as f32, rng.range(-0.8, 0.8) as f32, rng.range(-0.8, 0.8) as f32);
        let mut p =
            || c + Vec3::new(rng.range(-0.3, 0.3) as f32, rng.range(-0.3, 0.3) as f32, rng.range(-0.3, 0.3) as f32);
        let (a, b, cc, d) = (p(), p(), p(), p());
        let k = m.positions.len() as u32;
        m.positions.extend([a, b, cc, d].map(|v| v.to_array()));
        m.triangles.push([k, k + 1, k + 2]);
        m.triangles.push([k, k + 2, k + 3]);
    }
    m
}

/// Brute-force nearest hit over all triangles (f64 Möller–Trumbore): (t, triangle).
fn cpu_cast(m: &Mesh, o: Vec3, d: Vec3) -> Option<(f64, usize)> {
    let (o, d) = (o.as_dvec3(), d.as_dvec3());
    let mut best: Option<(f64, usize)> = None;
    for (k, t) in m.triangles.iter().enumerate() {
        let [a, b, c] = t.map(|i| Vec3::from_array(m.positions[i as usize]).as_dvec3());
        let (e1, e2) = (b - a, c - a);
        let pv = d.cross(e2);
        let det = e1.dot(pv);
        if det.abs() < 1e-14 {
            continue;
        }
        let s = o - a;
        let u = s.dot(pv) / det;
        let q = s.cross(e1);
        let v = d.dot(q) / det;
        let tt = e2.dot(q) / det;
        if u >= 0.0 && v >= 0.0 && u + v <= 1.0 && tt > 0.0 && best.is_none_or(|(bt, _)| tt < bt) {
            best = Some((tt, k));
        }
    }
    best
}

#[test]
fn triangle_ids_and_barycentrics_reproduce_the_nearest_hit() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(7);
        let mut mesh = soup(&mut rng, 150);
        // Random winding: the rasterizer is two-sided.
        for t in mesh.triangles.iter_mut() {
            if rng.uniform() < 0.5 {
                t.swap(1, 2);
            }
        }
        let gpu = GpuMesh::upload(ctx, &mesh, NormalMode::Face).unwrap();
        // At 64² most boxes stay below the tiled pass's 256 pixels, at 157² most go to it.
        for res in [64u32, 157] {
            let cam = Camera::orbit(70.0, 15.0, 3.5, 30.0);
            let rast = rasterize(&gpu, &cam, res).unwrap();
            let ids = rast.ids.to_vec_u32().unwrap();
            let bary = rast.bary.to_vec_f32().unwrap();
            let pos: Vec<f32> = mesh.positions.iter().flatten().copied().collect();
            let hit =
                interpolate(&gpu, &rast, &Tensor::from_f32(ctx, &pos, vec![mesh.positions.len(), 3]).unwrap()).unwrap();
            let hit = hit.to_vec_f32().unwrap();
            let (mut covered, mut wrong, mut coverage_diff) = (0, 0, 0u32);
            for py in 0..res {
                for px in 0..res {
                    let i = (py * res + px) as usize;
                    let (o, d) = cam.ray(px as f32, py as f32, res);
                    let cpu = cpu_cast(&mesh, o, d);
                    let id = ids[i];
                    match cpu {
                        None => coverage_diff += (id != 0) as u32,
                        Some(_) if id == 0 => coverage_diff += 1,
                        Some((t, k)) => {
                            covered += 1;
                            let p = Vec3::new(hit[3 * i], hit[3 * i + 1], hit[3 * i + 2]);
                            let (u, v, z, dist) = (bary[4 * i], bary[4 * i + 1], bary[4 * i + 2], bary[4 * i + 3]);
                            assert!(u >= -1e-5 && v >= -1e-5 && u + v <= 1.0 + 1e-5, "barycentrics ({u}, {v})");
                            // The interpolated point lies on the pixel's ray at the reported distance
                            // (to f32 precision relative to the distance: grazing triangles at 157²
                            // reach ~4e-5 of it).
                            assert!(
                                (p - (o + d * dist)).length() < 1e-4 * dist,
                                "hit {p} vs ray point {} (distance {dist}, pixel {px},{py}, res {res})",
                                o + d * dist
                            );
                            if id - 1 == k as u32 {
                                assert!(((t as f32) - dist).abs() < 1e-4 * dist, "distance {dist} vs CPU {t}");
                            }
                            let zc = -(cam.w2c() * p.extend(1.0)).z;
                            assert!((zc - z).abs() < 1e-4 * z, "z-depth {z} vs {zc}");
                            if id - 1 != k as u32 {
                                wrong += 1; // only legitimate where two triangles meet at that depth
                                assert!(
                                    ((t as f32) - dist).abs() < 1e-4,
                                    "pixel ({px},{py}): triangle {} at {dist}, CPU {k} at {t}",
                                    id - 1
                                );
                            }
                        }
                    }
                }
            }
            assert!(covered > 500, "{covered}");
            assert!(wrong <= 3, "{res}²: {wrong} pixels chose another triangle than the nearest");
            assert!(coverage_diff <= 2, "{res}²: {coverage_diff} pixels where GPU and CPU coverage differ");
        }
    });
}

#[test]
fn shared_edges_are_watertight_and_never_double_counted() {
    gpu_test(|ctx| {
        // A fan of triangles around the centre whose edges pass exactly through pixel centres
        // (the quad's diagonal, the axes): every covered pixel has exactly one owner, and the
        // per-pixel sum over separately rasterized halves equals the whole.
        let cam = Camera::orbit(0.0, 0.0, 4.0, 30.0);
        let m = Mesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
                [0.0, -1.0, 0.0],
                [0.0, 0.0, -1.0],
                [0.0, 1.0, 1.0],
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 5, 2]],
            ..Default::default()
        };
        // Odd resolution: the centre row and column rays have d.x = 0 / d.y = 0 exactly, so the
        // edges along the world axes give edge functions that are exactly zero there.
        let res = 65;
        let full = GpuMesh::upload(ctx, &m, NormalMode::Face).unwrap();
        let all = rasterize(&full, &cam, res).unwrap().ids.to_vec_u32().unwrap();
        let mut count = vec![0u32; (res * res) as usize];
        for k in 0..m.triangles.len() {
            let single = Mesh { positions: m.positions.clone(), triangles: vec![m.triangles[k]], ..Default::default() };
            let g = GpuMesh::upload(ctx, &single, NormalMode::Face).unwrap();
            for (c, id) in count.iter_mut().zip(rasterize(&g, &cam, res).unwrap().ids.to_vec_u32().unwrap()) {
                *c += (id > 0) as u32;
            }
        }
        assert!(count.iter().all(|&c| c <= 1), "a pixel is covered by two triangles of a fan");
        for (i, (&c, &id)) in count.iter().zip(&all).enumerate() {
            assert_eq!(c > 0, id > 0, "pixel {i}: coverage differs between the mesh and its triangles");
        }
        // No holes along the shared edges: the centre row and column are covered inside the
        // square, each pixel by exactly one triangle (the vertex pixel included).
        let c = res / 2;
        for k in (c - 20)..=(c + 20) {
            assert_eq!(count[(c * res + k) as usize], 1, "centre row pixel {k}");
            assert_eq!(count[(k * res + c) as usize], 1, "centre column pixel {k}");
        }
    });
}

#[test]
fn two_sided_normals_face_the_camera() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(11);
        let mut mesh = soup(&mut rng, 80);
        for t in mesh.triangles.iter_mut() {
            if rng.uniform() < 0.5 {
                t.swap(1, 2);
            }
        }
        let cam = Camera::orbit(140.0, -20.0, 3.5, 30.0);
        let res = 64;
        for mode in [NormalMode::Face, NormalMode::Vertex] {
            let gpu = GpuMesh::upload(ctx, &mesh, mode).unwrap();
            let v = render_view(&gpu, &cam, &ss1(res)).unwrap();
            let (mut n, mut facing) = (0, 0);
            for py in 0..res {
                for px in 0..res {
                    let i = (py * res + px) as usize;
                    if v.mask(i) == 0.0 {
                        continue;
                    }
                    n += 1;
                    let (_, d) = cam.ray(px as f32, py as f32, res);
                    let nw = v.normal_world(i);
                    assert!((nw.length() - 1.0).abs() < 1e-4);
                    if mode == NormalMode::Face {
                        assert!(nw.dot(-d) > 0.0, "pixel ({px},{py}) normal {nw} faces away");
                    } else if nw.dot(-d) > 0.0 {
                        facing += 1;
                    }
                }
            }
            // Interpolated normals are oriented with the camera-facing face; on a random soup
            // a few still tilt away at grazing angles, but without the flip half would.
            assert!(
                mode == NormalMode::Face || facing as f64 > 0.9 * n as f64,
                "{facing} of {n} vertex normals face the camera"
            );
            assert!(n > 300);
        }
        // An inside-out sphere renders the same normals as the outward one.
        let out = icosphere(0.7, 3);
        let mut inv = out.clone();
        inv.reverse_winding();
        let a = render_view(&GpuMesh::upload(ctx, &out, NormalMode::Face).unwrap(), &cam, &ss1(res)).unwrap();
        let b = render_view(&GpuMesh::upload(ctx, &inv, NormalMode::Face).unwrap(), &cam, &ss1(res)).unwrap();
        for i in 0..(res * res) as usize {
            assert!(a.normal_world(i).distance(b.normal_world(i)) < 1e-5);
        }
    });
}

#[test]
fn textured_quad_renders_the_checkerboard_srgb_correctly() {
    gpu_test(|ctx| {
        // Camera at +X looking at the origin: image right = +Y, image up = +Z.
        let cam = Camera::orbit(0.0, 0.0, 4.0, 30.0);
        let colors: [[u8; 3]; 2] = [[200, 30, 90], [20, 180, 240]];
        let (tw, th) = (4u32, 4u32);
        let mut rgba = Vec::new();
        for y in 0..th {
            for x in 0..tw {
                let c = colors[((x + y) % 2) as usize];
                rgba.extend_from_slice(&[c[0], c[1], c[2], 255]);
            }
        }
        let factor = [0.5f32, 1.0, 0.8, 1.0];
        let mesh = Mesh {
            positions: vec![[0.0, -1.0, -1.0], [0.0, 1.0, -1.0], [0.0, 1.0, 1.0], [0.0, -1.0, 1.0]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            uvs: Some(vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
            materials: vec![Material {
                base_color: factor,
                base_color_texture: Some(Texture { width: tw, height: th, rgba8: rgba.clone() }),
                ..Default::default()
            }],
            ..Default::default()
        };
        let gpu = GpuMesh::upload(ctx, &mesh, NormalMode::Face).unwrap();
        let res = 96;
        let v = render_view(&gpu, &cam, &ss1(res)).unwrap();
        let rgb8 = v.rgb8(Pass::Albedo);
        // CPU reference: the ray hits x = 0 at (y, z); uv = ((y+1)/2, (z+1)/2); bilinear over
        // linear-decoded texels, repeat wrap, v = 0 at the bottom row.
        let lin = |x: i32, y: i32| -> Vec3 {
            let (x, y) = (x.rem_euclid(tw as i32) as u32, y.rem_euclid(th as i32) as u32);
            let k = ((y * tw + x) * 4) as usize;
            Vec3::new(rgba[k] as f32, rgba[k + 1] as f32, rgba[k + 2] as f32).map(|c| srgb_to_linear(c / 255.0))
        };
        let (mut checked, mut at_centres, mut srgb_wrong) = (0, 0, 0);
        for py in 0..res {
            for px in 0..res {
                let i = (py * res + px) as usize;
                let (o, d) = cam.ray(px as f32, py as f32, res);
                let t = -o.x / d.x;
                let p = o + t * d;
                if p.y.abs() > 0.98 || p.z.abs() > 0.98 {
                    continue;
                }
                assert_eq!(v.mask(i), 1.0);
                let (u, vv) = ((p.y + 1.0) / 2.0, (p.z + 1.0) / 2.0);
                let (x, y) = (u * tw as f32 - 0.5, (1.0 - vv) * th as f32 - 0.5);
                let (x0, y0) = (x.floor(), y.floor());
                let (ax, ay) = (x - x0, y - y0);
                let (x0, y0) = (x0 as i32, y0 as i32);
                let top = lin(x0, y0).lerp(lin(x0 + 1, y0), ax);
                let bot = lin(x0, y0 + 1).lerp(lin(x0 + 1, y0 + 1), ax);
                let want = top.lerp(bot, ay) * Vec3::new(factor[0], factor[1], factor[2]);
                let got = v.albedo(i);
                assert!((got - want).abs().max_element() < 2e-3, "pixel ({px},{py}): albedo {got} vs {want}");
                let enc = [to_u8(linear_to_srgb(want.x)), to_u8(linear_to_srgb(want.y)), to_u8(linear_to_srgb(want.z))];
                for k in 0..3 {
                    assert!((rgb8[3 * i + k] as i32 - enc[k] as i32).abs() <= 1, "pixel ({px},{py}) 8-bit");
                }
                // Filtering the encoded values (the sRGB-incorrect way) would be visibly off.
                let enc_at = |x: i32, y: i32| lin(x, y).map(linear_to_srgb);
                let wrong = enc_at(x0, y0)
                    .lerp(enc_at(x0 + 1, y0), ax)
                    .lerp(enc_at(x0, y0 + 1).lerp(enc_at(x0 + 1, y0 + 1), ax), ay);
                let wrong = wrong.map(srgb_to_linear) * Vec3::new(factor[0], factor[1], factor[2]);
                if (wrong - want).abs().max_element() > 0.02 {
                    srgb_wrong += 1;
                }
                checked += 1;
                // Near a texel centre the colour is the texel's own (decoded × factor, re-encoded).
                if ax.min(1.0 - ax) < 0.04 && ay.min(1.0 - ay) < 0.04 {
                    at_centres += 1;
                }
            }
        }
        assert!(checked > 5000 && at_centres > 4, "{checked} {at_centres}");
        assert!(srgb_wrong > 200, "only {srgb_wrong} pixels tell linear from sRGB-space filtering");
        // Background is white in the composited images.
        assert_eq!(&rgb8[0..3], &[255, 255, 255]);
    });
}

#[test]
fn local_and_world_normal_maps_agree_with_the_camera_conversions() {
    gpu_test(|ctx| {
        let gpu = GpuMesh::upload(ctx, &icosphere(0.8, 4), NormalMode::Vertex).unwrap();
        let res = 64;
        for cam in ViewSet::Zero123pp.cameras().into_iter().take(3) {
            let v: GtView = render_view(&gpu, &cam, &ss1(res)).unwrap();
            let (wimg, limg) = (v.rgb8(Pass::NormalWorld), v.rgb8(Pass::NormalLocal));
            let mut n = 0;
            for i in 0..(res * res) as usize {
                if v.mask(i) < 1.0 {
                    assert!(v.mask(i) > 0.0 || wimg[3 * i..3 * i + 3] == [255, 255, 255]);
                    continue;
                }
                n += 1;
                let (nw, nl) = (v.normal_world(i), v.normal_local(i));
                assert!(local_to_world_normal(&cam, nl).distance(nw) < 1e-4);
                assert!(world_to_local_normal(&cam, nw).distance(nl) < 1e-4);
                // The PNGs decode back to the render-frame world normal and the local normal.
                let dec = |img: &[u8]| {
                    Vec3::new(img[3 * i] as f32, img[3 * i + 1] as f32, img[3 * i + 2] as f32) / 127.5 - Vec3::ONE
                };
                assert!(dec(&wimg).distance(triplane_to_render(nw)) < 0.02);
                assert!(dec(&limg).distance(nl) < 0.02);
            }
            assert!(n > 500);
            // Lotus convention: the sphere's right side (image +x) has n_l.x < 0.
            let mid = (res / 2 * res) as usize;
            assert!(v.normal_local(mid + res as usize - 20).x < -0.3);
            assert!(v.normal_local(mid + 20).x > 0.3);
            assert!(v.normal_local(mid + res as usize / 2).z > 0.95);
        }
    });
}

#[test]
fn cli_renders_spot_zero123pp_end_to_end() {
    let out = common::tmp_dir("render-spot");
    let data = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/spot");
    let o = dimer()
        .args(["--validate", "render", &format!("{data}/spot.obj"), "--views", "zero123pp", "--res", "128", "--out"])
        .arg(&out)
        .args(["--texture", &format!("{data}/spot_texture.png")])
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "dimer render failed:\n{so}\n{se}");
    assert!(!se.contains("[vulkan"), "validation messages:\n{se}");
    assert!(so.contains("rendered 6 views"), "{so}");
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("cameras.json")).unwrap()).unwrap();
    let views = js["views"].as_array().unwrap();
    assert_eq!(views.len(), 6);
    assert_eq!(js["resolution"], 128);
    for (i, (v, cam)) in views.iter().zip(ViewSet::Zero123pp.cameras()).enumerate() {
        let emb: Vec<f32> = v["embedding"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        assert_eq!(emb.len(), 16);
        for (a, b) in emb.iter().zip(cam.embedding()) {
            assert!((a - b).abs() < 1e-6, "view {i} embedding");
        }
        assert_eq!(v["azimuth_deg"].as_f64().unwrap() as f32, cam.azimuth_deg);
        let c2w = v["c2w"].as_array().unwrap();
        for r in 0..4 {
            for c in 0..4 {
                assert!((c2w[r][c].as_f64().unwrap() as f32 - cam.c2w.col(c)[r]).abs() < 1e-6);
            }
        }
        assert!(v["w2c"][3][3].as_f64().unwrap() == 1.0 && v["projection"][3][2].as_f64().unwrap() == -1.0);
        let stem = format!("view_{i:02}");
        for pass in ["rgb", "albedo", "normal_world", "normal_local"] {
            let img = image::open(out.join(format!("{stem}_{pass}.png"))).unwrap();
            assert!(matches!(img, image::DynamicImage::ImageRgb8(_)), "{pass} is 8-bit RGB");
            assert_eq!((img.width(), img.height()), (128, 128));
        }
        let mask = image::open(out.join(format!("{stem}_mask.png"))).unwrap().to_luma8();
        let fg = mask.pixels().filter(|p| p[0] > 0).count();
        assert!(fg > 1000 && fg < 128 * 128 / 2, "view {i}: {fg} foreground pixels");
        let depth = image::open(out.join(format!("{stem}_depth.png"))).unwrap();
        let image::DynamicImage::ImageLuma16(depth) = depth else { panic!("depth is not 16-bit grey") };
        let scale = v["depth_png_scale"].as_f64().unwrap();
        for (m, d) in mask.pixels().zip(depth.pixels()) {
            if m[0] == 255 {
                let dist = d[0] as f64 * scale;
                assert!(dist > 4.0 - 1.8 && dist < 4.0 + 1.8, "distance {dist}");
            } else if m[0] == 0 {
                assert_eq!(d[0], 0);
            }
        }
        let exr = exr::prelude::read_first_flat_layer_from_file(out.join(format!("{stem}.exr"))).unwrap();
        let names: Vec<String> = exr.layer_data.channel_data.list.iter().map(|c| c.name.to_string()).collect();
        for want in ["mask", "depth", "zdepth", "normal_world.X", "normal_local.Z", "albedo.R", "rgb.B"] {
            assert!(names.iter().any(|n| n == want), "EXR lacks {want}: {names:?}");
        }
        // The texture made it: spot's albedo is not uniform white.
        let alb = image::open(out.join(format!("{stem}_albedo.png"))).unwrap().to_rgb8();
        let colourful = alb
            .pixels()
            .zip(mask.pixels())
            .filter(|(c, m)| m[0] == 255 && (c[0] as i32 - c[2] as i32).abs() > 30)
            .count();
        assert!(colourful > 100, "view {i}: the texture does not show ({colourful} coloured pixels)");
    }
    let sheet = image::open(out.join("contact_sheet.png")).unwrap();
    assert!(sheet.width() > 6 * 128 && sheet.height() > 6 * 128);
    assert!(std::fs::read_dir(&out).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().contains(".tmp-")));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn cli_errors_are_clear_and_exit_1() {
    let out = common::tmp_dir("render-bad");
    let spot = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/spot/spot.obj");
    let cases: [(&[&str], &str); 4] = [
        (&["render", "/nonexistent/mesh.obj", "--out"], "/nonexistent/mesh.obj"),
        (&["render", spot, "--views", "sideways", "--out"], "--views `sideways`"),
        (&["render", spot, "--views", "random:0", "--out"], "--views `random:0`"),
        (&["render", spot, "--res", "0", "--out"], "--res 0"),
    ];
    for (args, want) in cases {
        let o = dimer().args(args).arg(&out).output().unwrap();
        let se = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {se}");
        assert!(se.contains(want), "{args:?}: stderr lacks `{want}`:\n{se}");
        assert!(!se.contains("panicked"), "{args:?} panicked:\n{se}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
