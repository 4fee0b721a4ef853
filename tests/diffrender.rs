//! The differentiable renderer against independent f64 references: the rasterizer's and the
//! interpolator's backward (central differences of a CPU resolve with the triangle of each
//! pixel held fixed), determinism of the scatter, antialiasing, vertex normals, the rendered
//! losses, and the whole chain SDF grid → DMC → raster → loss.

mod common;

use common::{gpu_test, Rng};
use dimer::ops::binary::mul;
use dimer::ops::reduce::sum_all;
use dimer::render::antialias::{antialias, coverage, EdgeTable};
use dimer::render::camera::Camera;
use dimer::render::interpolate::interpolate_raster;
use dimer::render::losses::{view_losses, ViewTargets};
use dimer::render::normals::{shading_normals, vertex_normals};
use dimer::render::raster::raster;
use dimer::{Context, Tape, Tensor};
use glam::{DMat4, DVec2, DVec3, DVec4};

/// A small scene: `n` random triangles in front of `cam`, inside the frame.
fn scene(rng: &mut Rng, n: usize) -> (Vec<f32>, Vec<u32>) {
    let mut pos = Vec::new();
    let mut tris = Vec::new();
    for t in 0..n {
        let c = DVec3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), rng.range(-0.5, 0.5));
        for _ in 0..3 {
            let p = c + DVec3::new(rng.range(-0.7, 0.7), rng.range(-0.7, 0.7), rng.range(-0.7, 0.7));
            pos.extend([p.x as f32, p.y as f32, p.z as f32]);
        }
        tris.extend([3 * t as u32, 3 * t as u32 + 1, 3 * t as u32 + 2]);
    }
    (pos, tris)
}

/// CPU resolve in f64: (u, v, z, dist) of triangle `t` at pixel (x, y), as glsl/raster.comp.
fn resolve(pos: &[f64], tris: &[u32], t: usize, cam: &Camera, res: u32, x: u32, y: u32) -> [f64; 4] {
    let w2c: DMat4 = cam.w2c().as_dmat4();
    let f = cam.focal() as f64;
    let s = res as f64;
    let v = |k: usize| {
        let i = tris[3 * t + k] as usize;
        (w2c * DVec4::new(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2], 1.0)).truncate()
    };
    let (a, b, c) = (v(0), v(1), v(2));
    let d = DVec3::new(((x as f64 + 0.5) / s - 0.5) / f, (0.5 - (y as f64 + 0.5) / s) / f, -1.0);
    let (wa, wb, wc) = (d.dot(b.cross(c)), d.dot(c.cross(a)), d.dot(a.cross(b)));
    let sum = wa + wb + wc;
    let z = a.dot(b.cross(c)) / sum;
    [wa / sum, wb / sum, z, z * d.length()]
}

/// Σ W_attr·interpolate(attr) + Σ W_bary·bary over the pixels `ids` covers (ids held fixed).
#[allow(clippy::too_many_arguments)]
fn cpu_loss(
    pos: &[f64],
    attr: &[f64],
    c: usize,
    tris: &[u32],
    ids: &[u32],
    cam: &Camera,
    res: u32,
    w_attr: &[f32],
    w_bary: &[f32],
) -> f64 {
    let mut l = 0.0;
    for (i, &id) in ids.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let t = id as usize - 1;
        let b = resolve(pos, tris, t, cam, res, i as u32 % res, i as u32 / res);
        let lam = [b[0], b[1], 1.0 - b[0] - b[1]];
        for ch in 0..c {
            let val: f64 = (0..3).map(|k| lam[k] * attr[tris[3 * t + k] as usize * c + ch]).sum();
            l += w_attr[i * c + ch] as f64 * val;
        }
        for (k, bk) in b.iter().enumerate() {
            l += w_bary[4 * i + k] as f64 * bk;
        }
    }
    l
}

#[allow(clippy::too_many_arguments)]
fn grads_on_gpu(
    ctx: &Context,
    pos: &[f32],
    attr: &[f32],
    c: usize,
    tris: &[u32],
    cam: &Camera,
    res: u32,
    w: (&[f32], &[f32]),
) -> (Vec<u32>, Vec<f32>, Vec<f32>) {
    let (nv, r) = (pos.len() / 3, res as usize);
    let tape = Tape::new();
    let p = tape.watch(&Tensor::from_f32(ctx, pos, vec![nv, 3]).unwrap());
    let a = tape.watch(&Tensor::from_f32(ctx, attr, vec![nv, c]).unwrap());
    let t = Tensor::from_u32(ctx, tris, vec![tris.len() / 3, 3]).unwrap();
    let rast = raster(&p, &t, cam, res).unwrap();
    let out = interpolate_raster(&rast, &a).unwrap();
    let wa = Tensor::from_f32(ctx, w.0, vec![r, r, c]).unwrap();
    let wb = Tensor::from_f32(ctx, w.1, vec![r, r, 4]).unwrap();
    let loss = dimer::ops::axpy::add(
        &sum_all(&mul(&out, &wa).unwrap()).unwrap(),
        &sum_all(&mul(&rast.bary, &wb).unwrap()).unwrap(),
    )
    .unwrap();
    let g = tape.backward(&loss).unwrap();
    (rast.ids.to_vec_u32().unwrap(), g.get(&p).unwrap().to_vec_f32().unwrap(), g.get(&a).unwrap().to_vec_f32().unwrap())
}

#[test]
fn raster_and_interpolate_gradients_match_f64_finite_differences() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(11);
        let (pos, tris) = scene(&mut rng, 8);
        let (nv, c, res) = (pos.len() / 3, 3, 23u32);
        let attr = rng.vec_uniform(nv * c, -1.0, 1.0);
        let cam = Camera::orbit(40.0, 20.0, 3.0, 40.0);
        let npix = (res * res) as usize;
        let w_attr = rng.vec_uniform(npix * c, -1.0, 1.0);
        let w_bary = rng.vec_uniform(npix * 4, -1.0, 1.0);
        let (ids, gp, ga) = grads_on_gpu(ctx, &pos, &attr, c, &tris, &cam, res, (&w_attr, &w_bary));
        let covered = ids.iter().filter(|&&i| i != 0).count();
        assert!(covered > 60, "only {covered} pixels covered");
        let p64: Vec<f64> = pos.iter().map(|&x| x as f64).collect();
        let a64: Vec<f64> = attr.iter().map(|&x| x as f64).collect();
        let f = |p: &[f64], a: &[f64]| cpu_loss(p, a, c, &tris, &ids, &cam, res, &w_attr, &w_bary);
        let h = 1e-6;
        let check = |what: &str, got: &[f32], base: &[f64], is_pos: bool| {
            let mut worst: f64 = 0.0;
            let scale = got.iter().map(|g| g.abs() as f64).fold(0.0, f64::max);
            for i in 0..base.len() {
                let mut q = base.to_vec();
                q[i] += h;
                let fp = if is_pos { f(&q, &a64) } else { f(&p64, &q) };
                q[i] -= 2.0 * h;
                let fm = if is_pos { f(&q, &a64) } else { f(&p64, &q) };
                let fd = (fp - fm) / (2.0 * h);
                worst = worst.max((got[i] as f64 - fd).abs() / scale);
            }
            assert!(worst < 2e-4, "{what}: max error {worst:.2e} relative to the largest gradient {scale:.3e}");
            eprintln!("{what}: max error {worst:.2e} of {scale:.3e}");
        };
        check("d positions", &gp, &p64, true);
        check("d attributes", &ga, &a64, false);
        // The default scatter is fixed point: the same gradients, bit for bit, on a second run.
        let (_, gp2, ga2) = grads_on_gpu(ctx, &pos, &attr, c, &tris, &cam, res, (&w_attr, &w_bary));
        if ctx.deterministic_scatter() {
            assert!(gp == gp2 && ga == ga2, "fixed-point scatter is not bit-deterministic");
        }
    });
}

/// Pixel coordinates (centre of pixel i at i, rows down) of a world point.
fn to_pixel(cam: &Camera, res: u32, q: DVec3) -> (DVec2, f64) {
    let c = (cam.w2c().as_dmat4() * q.extend(1.0)).truncate();
    let (f, s, zc) = (cam.focal() as f64, res as f64, -c.z);
    (DVec2::new((c.x / zc * f + 0.5) * s - 0.5, (0.5 - c.y / zc * f) * s - 0.5), zc)
}

/// The antialias forward in f64 (the module doc of src/render/antialias.rs, written again):
/// ids and the front-triangle choice from the GPU raster (`ids`, `z`), everything else from
/// `pos` and `color`.
#[allow(clippy::too_many_arguments)]
fn cpu_antialias(
    pos: &[f64],
    tris: &[u32],
    ids: &[u32],
    z: &[f32],
    color: &[f64],
    c: usize,
    cam: &Camera,
    res: u32,
) -> Vec<f64> {
    let s = res as usize;
    let mut wings: std::collections::HashMap<(u32, u32), Vec<u32>> = Default::default();
    for t in tris.chunks(3) {
        for k in 0..3 {
            let (a, b) = (t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3]));
            wings.entry((a, b)).or_default().push(t[(k + 2) % 3]);
        }
    }
    let p3 = |i: u32| DVec3::new(pos[3 * i as usize], pos[3 * i as usize + 1], pos[3 * i as usize + 2]);
    let mut out = color.to_vec();
    for p0 in 0..s * s {
        for axis in 0..2 {
            let (x, y) = (p0 % s, p0 / s);
            if (axis == 0 && x + 1 >= s) || (axis == 1 && y + 1 >= s) {
                continue;
            }
            let p1 = if axis == 0 { p0 + 1 } else { p0 + s };
            let (i0, i1) = (ids[p0], ids[p1]);
            if i0 == i1 {
                continue;
            }
            let first = i1 == 0 || (i0 != 0 && z[p0] <= z[p1]);
            let (rf, q, t, sg) = if first { (p0, p1, i0 - 1, 1.0) } else { (p1, p0, i1 - 1, -1.0) };
            let v: Vec<u32> = tris[3 * t as usize..3 * t as usize + 3].to_vec();
            let centre = DVec2::new((rf % s) as f64, (rf / s) as f64);
            let local = |q: DVec3| {
                let d = to_pixel(cam, res, q).0 - centre;
                if axis == 0 {
                    d
                } else {
                    DVec2::new(d.y, d.x)
                }
            };
            let xs: Vec<DVec2> = v.iter().map(|&i| local(p3(i))).collect();
            let mut best = None;
            for k in 0..3 {
                let (a, b) = (xs[k], xs[(k + 1) % 3]);
                if a.y * b.y < 0.0 {
                    let tc = sg * (a.x * b.y - a.y * b.x) / (b.y - a.y);
                    if best.is_none_or(|(_, tb)| tc > tb) {
                        best = Some((k, tc));
                    }
                }
            }
            let Some((k, tb)) = best else { continue };
            let (a, b) = (xs[k], xs[(k + 1) % 3]);
            if !(0.0..=1.0).contains(&tb) || (b.y - a.y).abs() < (b.x - a.x).abs() {
                continue;
            }
            let (va, vb, vo) = (v[k], v[(k + 1) % 3], v[(k + 2) % 3]);
            let wing = wings[&(va.min(vb), va.max(vb))].iter().copied().find(|&w| w != vo);
            if let Some(w) = wing {
                let (e, po, pw) = (b - a, xs[(k + 2) % 3] - a, local(p3(w)) - a);
                if (e.x * po.y - e.y * po.x) * (e.x * pw.y - e.y * pw.x) <= 0.0 {
                    continue;
                }
            }
            let (target, src, alpha) = if tb >= 0.5 { (q, rf, tb - 0.5) } else { (rf, q, 0.5 - tb) };
            for ch in 0..c {
                out[target * c + ch] += alpha * (color[src * c + ch] - color[target * c + ch]);
            }
        }
    }
    out
}

/// Antialiased interpolated colours of a closed mesh with silhouettes, Σ W·aa(interp(attr)):
/// gradients to positions and attributes against f64 central differences of the CPU
/// reference with the ids held fixed.
#[test]
fn antialias_gradients_match_f64_finite_differences() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(5);
        // A jittered octahedron: closed, shared vertices, silhouettes everywhere.
        let mut pos: Vec<f32> = Vec::new();
        for d in [[1., 0., 0.], [-1., 0., 0.], [0., 1., 0.], [0., -1., 0.], [0., 0., 1.], [0., 0., -1.]] {
            for x in d {
                pos.push(0.8 * x as f32 + rng.range(-0.1, 0.1) as f32);
            }
        }
        let tris: Vec<u32> = vec![0, 2, 4, 2, 1, 4, 1, 3, 4, 3, 0, 4, 2, 0, 5, 1, 2, 5, 3, 1, 5, 0, 3, 5];
        let (nv, c, res) = (6, 2, 29u32);
        let attr = rng.vec_uniform(nv * c, 0.0, 1.0);
        let cam = Camera::orbit(25.0, 30.0, 3.0, 40.0);
        let npix = (res * res) as usize;
        let w = rng.vec_uniform(npix * c, -1.0, 1.0);
        let run = || {
            let tape = Tape::new();
            let p = tape.watch(&Tensor::from_f32(ctx, &pos, vec![nv, 3]).unwrap());
            let a = tape.watch(&Tensor::from_f32(ctx, &attr, vec![nv, c]).unwrap());
            let t = Tensor::from_u32(ctx, &tris, vec![8, 3]).unwrap();
            let rast = raster(&p, &t, &cam, res).unwrap();
            let col = interpolate_raster(&rast, &a).unwrap();
            let edges = EdgeTable::build(ctx, &t).unwrap();
            let aa = antialias(&col, &rast, &p, &edges).unwrap();
            let wt = Tensor::from_f32(ctx, &w, vec![res as usize, res as usize, c]).unwrap();
            let loss = sum_all(&mul(&aa, &wt).unwrap()).unwrap();
            let g = tape.backward(&loss).unwrap();
            let bary = rast.bary.to_vec_f32().unwrap();
            (
                rast.ids.to_vec_u32().unwrap(),
                bary.chunks(4).map(|b| b[2]).collect::<Vec<f32>>(),
                aa.to_vec_f32().unwrap(),
                g.get(&p).unwrap().to_vec_f32().unwrap(),
                g.get(&a).unwrap().to_vec_f32().unwrap(),
            )
        };
        let (ids, z, aa, gp, ga) = run();
        let p64: Vec<f64> = pos.iter().map(|&x| x as f64).collect();
        let a64: Vec<f64> = attr.iter().map(|&x| x as f64).collect();
        let forward = |p: &[f64], a: &[f64]| {
            let mut col = vec![0.0; npix * c];
            for (i, &id) in ids.iter().enumerate() {
                if id == 0 {
                    continue;
                }
                let t = id as usize - 1;
                let b = resolve(p, &tris, t, &cam, res, i as u32 % res, i as u32 / res);
                let lam = [b[0], b[1], 1.0 - b[0] - b[1]];
                for ch in 0..c {
                    col[i * c + ch] = (0..3).map(|k| lam[k] * a[tris[3 * t + k] as usize * c + ch]).sum();
                }
            }
            cpu_antialias(p, &tris, &ids, &z, &col, c, &cam, res)
        };
        let want = forward(&p64, &a64);
        common::assert_close("antialias forward", &aa, &want, 1e-4, 1e-4);
        let loss = |p: &[f64], a: &[f64]| -> f64 { forward(p, a).iter().zip(&w).map(|(x, &y)| x * y as f64).sum() };
        let h = 1e-6;
        for (what, got, is_pos) in [("d positions", &gp, true), ("d attributes", &ga, false)] {
            let base = if is_pos { &p64 } else { &a64 };
            let scale = got.iter().map(|g| g.abs() as f64).fold(0.0, f64::max);
            let mut worst: f64 = 0.0;
            for i in 0..base.len() {
                let mut q = base.clone();
                q[i] += h;
                let fp = if is_pos { loss(&q, &a64) } else { loss(&p64, &q) };
                q[i] -= 2.0 * h;
                let fm = if is_pos { loss(&q, &a64) } else { loss(&p64, &q) };
                worst = worst.max((got[i] as f64 - (fp - fm) / (2.0 * h)).abs() / scale);
            }
            eprintln!("{what}: max error {worst:.2e} of {scale:.3e}");
            assert!(worst < 1e-3, "{what}: max error {worst:.2e} relative to the largest gradient {scale:.3e}");
        }
    });
}

/// The analytic check: the antialiased mask of a square facing the camera sums to its area in
/// pixels, and moving its right edge by δ px changes that sum by δ·(edge length in px): the
/// silhouette gradient of Σ mask with respect to the edge's x equals its length in pixels, up
/// to a row at each end (each pixel row the edge crosses contributes 1; at a corner the pair
/// can fall in the other triangle, whose exit edge is the interior diagonal). The diagonal is an interior
/// edge and must give nothing (else the left/right sums would be off by its rows).
#[test]
fn antialiased_mask_area_and_its_silhouette_gradient_are_exact_for_a_square() {
    gpu_test(|ctx| {
        let res = 64u32;
        let cam = Camera::orbit(0.0, 0.0, 3.0, 40.0); // at +X looking at the origin; image x = world +Y
        let (y0, y1, z0, z1) = (-0.413f32, 0.377f32, -0.291f32, 0.452f32);
        let pos = vec![0.0, y0, z0, 0.0, y1, z0, 0.0, y1, z1, 0.0, y0, z1];
        let tris = vec![0u32, 1, 2, 0, 2, 3];
        let tape = Tape::new();
        let p = tape.watch(&Tensor::from_f32(ctx, &pos, vec![4, 3]).unwrap());
        let t = Tensor::from_u32(ctx, &tris, vec![2, 3]).unwrap();
        let rast = raster(&p, &t, &cam, res).unwrap();
        let edges = EdgeTable::build(ctx, &t).unwrap();
        let m = antialias(&coverage(&rast).unwrap(), &rast, &p, &edges).unwrap();
        let total = sum_all(&m).unwrap();
        let g = tape.backward(&total).unwrap().get(&p).unwrap().to_vec_f32().unwrap();
        let area = total.item().unwrap() as f64;
        let corner = |y: f32, z: f32| to_pixel(&cam, res, DVec3::new(0.0, y as f64, z as f64)).0;
        let (a, b) = (corner(y0, z0), corner(y1, z1));
        let (w, h) = ((b.x - a.x).abs(), (b.y - a.y).abs());
        assert!((area - w * h).abs() < 0.5, "Σ mask {area} vs the projected area {:.3}", w * h);
        // px per world unit along y at this depth.
        let k = corner(1e-3, 0.0).x - corner(0.0, 0.0).x;
        let d_right = (g[3 + 1] + g[6 + 1]) as f64 / (k / 1e-3);
        let d_left = (g[1] + g[9 + 1]) as f64 / (k / 1e-3);
        assert!((d_right - h).abs() <= 2.0, "d Σ mask / d right edge {d_right:.3} px vs its length {h:.3} px");
        assert!((d_left + h).abs() <= 2.0, "d Σ mask / d left edge {d_left:.3} px vs −{h:.3} px");
        // Top and bottom edges are horizontal in the image: vertical pairs carry them.
        let d_top = (g[2 + 6] + g[2 + 9]) as f64 / (k / 1e-3);
        assert!((d_top - w).abs() <= 2.0, "d Σ mask / d top edge {d_top:.3} px vs its length {w:.3} px");
    });
}

/// Vertex normals, pixel normalisation with the two-sided flip, and the view losses, each
/// against central differences (smooth ops: the GPU forward is differenced directly).
#[test]
fn normals_and_view_losses_pass_gradient_checks() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(3);
        let (pos, tris) = scene(&mut rng, 7);
        let t = Tensor::from_u32(ctx, &tris, vec![7, 3]).unwrap();
        let nv = pos.len() / 3;
        // Shared vertices too: glue vertex 3 onto vertex 0's faces.
        let mut tris2 = tris.clone();
        tris2[3] = 0;
        let t2 = Tensor::from_u32(ctx, &tris2, vec![7, 3]).unwrap();
        for (name, tt) in [("vertex_normals", &t), ("vertex_normals shared", &t2)] {
            common::gradcheck(name, &[(pos.clone(), vec![nv, 3])], |x| vertex_normals(&x[0], tt), 1e-3, 2e-2, 30);
        }
        let res = 7usize;
        let cam = Camera::orbit(10.0, 20.0, 3.0, 40.0);
        let x = rng.vec_uniform(res * res * 3, -1.0, 1.0);
        common::gradcheck(
            "shading_normals",
            &[(x, vec![res, res, 3])],
            |x| shading_normals(&x[0], &cam),
            1e-3,
            2e-2,
            60,
        );
        let n = res * res;
        let gtn: Vec<[f32; 3]> =
            (0..n).map(|_| [rng.normal() as f32, rng.normal() as f32, rng.normal() as f32]).collect();
        let gtd = rng.vec_uniform(n, 2.0, 3.0);
        let gtm: Vec<f32> = (0..n).map(|i| (i % 3 != 0) as u32 as f32).collect();
        let gt = ViewTargets::new(ctx, res as u32, &gtn, &gtd, &gtm, "test").unwrap();
        let ins = [
            (rng.vec_uniform(n * 3, -1.0, 1.0), vec![res, res, 3]),
            (rng.vec_uniform(n, 1.9, 3.1), vec![res, res, 1]),
            (rng.vec_uniform(n, 0.0, 1.0), vec![res, res, 1]),
        ];
        common::gradcheck("view_losses", &ins, |x| view_losses(&x[0], &x[1], &x[2], &gt), 1e-3, 2e-2, 40);
        // Non-finite targets are refused with the view's name.
        let mut bad = gtd.clone();
        bad[5] = f32::NAN;
        let e = ViewTargets::new(ctx, res as u32, &gtn, &bad, &gtm, "view 3").err().unwrap().to_string();
        assert!(e.contains("view 3") && e.contains("non-finite"), "{e}");
    });
}

/// The whole chain, SDF grid → DMC (training split) → raster, normals, depth, antialiased mask
/// → L_nor + L_dep + L_mask over two views: the tape's directional derivative against central
/// differences of the GPU forward along random directions. The forward is only piecewise
/// smooth (a pixel changing triangle, or a grid value changing sign, jumps), so a direction
/// counts only where both evaluations keep the base's faces and every pixel's triangle; and
/// the antialiasing has jumps of its own where an edge crosses 45° (it moves from the
/// horizontal to the vertical pairs, as nvdiffrast's), so 7 of 8 directions must agree within
/// 2%.
#[test]
fn sdf_to_rendered_losses_gradient_matches_finite_differences() {
    use dimer::geometry::flexicubes::{extract, Method};
    use dimer::render::diff::{render_geometry, Surface};
    gpu_test(|ctx| {
        let (n, scale, res) = (14usize, 2.2f32, 40u32);
        let side = n + 1;
        let mut rng = Rng::new(9);
        // An ellipsoid-ish SDF with a random wobble.
        let mut sdf = Vec::with_capacity(side * side * side);
        for i in 0..side {
            for j in 0..side {
                for k in 0..side {
                    let p = DVec3::new(i as f64, j as f64, k as f64) / n as f64 - DVec3::splat(0.5);
                    let p = p * scale as f64;
                    let q = DVec3::new(p.x / 0.8, p.y / 0.6, p.z / 0.7);
                    sdf.push((q.length() - 1.0) as f32 * 0.6 + rng.range(-0.01, 0.01) as f32);
                }
            }
        }
        let cams = [Camera::orbit(30.0, 20.0, 3.0, 40.0), Camera::orbit(150.0, -10.0, 3.0, 40.0)];
        let npix = (res * res) as usize;
        // Targets: the base render's depth + 0.2 where it is covered (|D − D_gt| stays away from
        // its kink), a fixed normal, and a mask of the top half.
        let base_surface = {
            let t = Tensor::from_f32(ctx, &sdf, sdf.len()).unwrap();
            let ext = extract(&t, n, scale, Method::DmcTraining).unwrap();
            Surface::new(&ext.vertices, &ext.faces).unwrap()
        };
        let targets: Vec<ViewTargets> = cams
            .iter()
            .map(|cam| {
                let r = render_geometry(&base_surface, cam, res).unwrap();
                let d: Vec<f32> =
                    r.depth.to_vec_f32().unwrap().iter().map(|&d| if d > 0.0 { d + 0.2 } else { 1.0 }).collect();
                let nrm: Vec<[f32; 3]> = (0..npix).map(|_| [0.6, 0.0, 0.8]).collect();
                let m: Vec<f32> = (0..npix).map(|i| ((i / res as usize) < 20) as u32 as f32).collect();
                ViewTargets::new(ctx, res, &nrm, &d, &m, "target").unwrap()
            })
            .collect();
        let loss_of = |s: &Tensor| -> (Tensor, Vec<u32>) {
            let ext = extract(s, n, scale, Method::DmcTraining).unwrap();
            let surf = Surface::new(&ext.vertices, &ext.faces).unwrap();
            let mut total: Option<Tensor> = None;
            let mut sig = ext.faces.to_vec_u32().unwrap();
            for (cam, gt) in cams.iter().zip(&targets) {
                let r = render_geometry(&surf, cam, res).unwrap();
                sig.extend(r.raster.ids.to_vec_u32().unwrap());
                let l = sum_all(&view_losses(&r.normal, &r.depth, &r.mask, gt).unwrap()).unwrap();
                total = Some(match total {
                    None => l,
                    Some(t) => dimer::ops::axpy::add(&t, &l).unwrap(),
                });
            }
            (total.unwrap(), sig)
        };
        let tape = Tape::new();
        let s = tape.watch(&Tensor::from_f32(ctx, &sdf, sdf.len()).unwrap());
        let (loss, base) = loss_of(&s);
        let g = tape.backward(&loss).unwrap().get(&s).unwrap().to_vec_f32().unwrap();
        assert!(g.iter().any(|&x| x != 0.0), "no gradient reached the SDF");
        let (mut checked, mut tried, mut agree) = (0, 0, 0);
        while checked < 8 {
            tried += 1;
            assert!(tried <= 40, "only {checked} of {tried} directions kept every pixel's triangle");
            // A few grid values next to the surface move: few pixels can change triangle.
            let near: Vec<usize> = (0..sdf.len()).filter(|&i| sdf[i].abs() < 0.1).collect();
            let mut dir = vec![0f32; sdf.len()];
            for _ in 0..4 {
                dir[near[rng.next_u64() as usize % near.len()]] = rng.normal() as f32;
            }
            let analytic: f64 = g.iter().zip(&dir).map(|(&a, &b)| a as f64 * b as f64).sum();
            let eps = 2e-3f32;
            let at = |sign: f32| {
                let x: Vec<f32> = sdf.iter().zip(&dir).map(|(&a, &b)| a + sign * eps * b).collect();
                let (l, sig) = loss_of(&Tensor::from_f32(ctx, &x, x.len()).unwrap());
                (l.item().unwrap() as f64, sig == base)
            };
            let ((fp, same_p), (fm, same_m)) = (at(1.0), at(-1.0));
            if !(same_p && same_m) {
                continue;
            }
            let fd = (fp - fm) / (2.0 * eps as f64);
            if fd.abs().max(analytic.abs()) < 1e-3 {
                continue; // a direction no view sees
            }
            eprintln!("direction {tried}: tape {analytic:.5e}, central differences {fd:.5e}");
            agree += ((analytic - fd).abs() <= 0.02 * fd.abs().max(analytic.abs())) as u32;
            checked += 1;
        }
        assert!(agree >= 7, "only {agree} of 8 directions agree within 2%");
    });
}

/// L_spec + L_diff (light maps of the predicted surface against the truth's, MSE part): zero
/// on the truth itself, and on a perturbed surface its gradient to the positions agrees with
/// central differences of the GPU forward along random directions (each pixel's triangle held).
#[test]
fn light_map_loss_is_zero_on_the_truth_and_its_gradient_matches_finite_differences() {
    use dimer::io::Image;
    use dimer::render::diff::{render_geometry, Surface};
    use dimer::render::pbr::{EnvMap, EnvOptions};
    use dimer::train::losses::{light_map_loss, light_maps_of};
    gpu_test(|ctx| {
        let mut rng = Rng::new(21);
        // A smooth synthetic environment (equirect 64×32).
        let (w, h) = (64usize, 32usize);
        let mut px = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 / w as f32 * std::f32::consts::TAU, y as f32 / h as f32 * std::f32::consts::PI);
                px.extend([1.0 + 0.8 * u.sin() * v.sin(), 0.6 + 0.5 * (2.0 * v).cos(), 0.8 + 0.6 * (u + v).cos()]);
            }
        }
        let env = EnvMap::from_equirect(
            ctx,
            &Image::new(w, h, 3, px).unwrap(),
            &EnvOptions { res: 32, min_res: 8, ..Default::default() },
        )
        .unwrap();
        let mut pos: Vec<f32> = Vec::new();
        for d in [[1., 0., 0.], [-1., 0., 0.], [0., 1., 0.], [0., -1., 0.], [0., 0., 1.], [0., 0., -1.]] {
            for x in d {
                pos.push(0.8 * x as f32);
            }
        }
        let tris: Vec<u32> = vec![0, 2, 4, 2, 1, 4, 1, 3, 4, 3, 0, 4, 2, 0, 5, 1, 2, 5, 3, 1, 5, 0, 3, 5];
        let t = Tensor::from_u32(ctx, &tris, vec![8, 3]).unwrap();
        let cam = Camera::orbit(25.0, 30.0, 3.0, 40.0);
        let (res, r) = (31u32, 0.4f32);
        let truth = {
            let p = Tensor::from_f32(ctx, &pos, vec![6, 3]).unwrap();
            let s = Surface::new(&p, &t).unwrap();
            let v = render_geometry(&s, &cam, res).unwrap();
            light_maps_of(&env, &s, &v, r).unwrap()
        };
        let loss_at = |p: &[f32], tape: Option<&Tape>| {
            let x = Tensor::from_f32(ctx, p, vec![6, 3]).unwrap();
            let x = tape.map_or(x.clone(), |tp| tp.watch(&x));
            let s = Surface::new(&x, &t).unwrap();
            let v = render_geometry(&s, &cam, res).unwrap();
            let ids = v.raster.ids.to_vec_u32().unwrap();
            (light_map_loss(&env, &s, &v, &truth, r, None, 2.0).unwrap(), x, ids)
        };
        let (l0, _, _) = loss_at(&pos, None);
        assert!(l0.item().unwrap().abs() < 1e-7, "the truth against itself: {}", l0.item().unwrap());
        let pert: Vec<f32> = pos.iter().map(|&x| x + rng.range(-0.05, 0.05) as f32).collect();
        let tape = Tape::new();
        let (l, x, base) = loss_at(&pert, Some(&tape));
        assert!(l.item().unwrap() > 1e-4, "a perturbed surface scores {}", l.item().unwrap());
        let g = tape.backward(&l).unwrap().get(&x).unwrap().to_vec_f32().unwrap();
        let (mut agree, mut checked, mut tried) = (0, 0, 0);
        while checked < 6 && tried < 40 {
            tried += 1;
            let dir = rng.vec_normal(pert.len(), 1.0);
            let eps = 1e-4f32; // at 1e-3 the sRGB clamp and the texel lookups' kinks are in reach
            let at = |s: f32| {
                let p: Vec<f32> = pert.iter().zip(&dir).map(|(&a, &b)| a + s * eps * b).collect();
                let (l, _, ids) = loss_at(&p, None);
                (l.item().unwrap() as f64, ids == base)
            };
            let ((fp, sp), (fm, sm)) = (at(1.0), at(-1.0));
            if !(sp && sm) {
                continue;
            }
            let fd = (fp - fm) / (2.0 * eps as f64);
            let an: f64 = g.iter().zip(&dir).map(|(&a, &b)| a as f64 * b as f64).sum();
            eprintln!("light maps, direction {tried}: tape {an:.5e}, central differences {fd:.5e}");
            agree += ((an - fd).abs() <= 0.03 * fd.abs().max(an.abs())) as u32;
            checked += 1;
        }
        assert!(checked >= 4 && agree + 1 >= checked, "{agree} of {checked} directions agree within 3%");
    });
}
