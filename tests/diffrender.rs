//! The differentiable renderer against independent f64 references: the rasterizer's and the
//! interpolator's backward (central differences of a CPU resolve with the triangle of each
//! pixel held fixed), determinism of the scatter, antialiasing, vertex normals, the rendered
//! losses, and the whole chain SDF grid → DMC → raster → loss.

mod common;

use common::{gpu_test, Rng};
use dimer::ops::binary::mul;
use dimer::ops::reduce::sum_all;
use dimer::render::camera::Camera;
use dimer::render::interpolate::interpolate_raster;
use dimer::render::raster::raster;
use dimer::{Context, Tape, Tensor};
use glam::{DMat4, DVec3, DVec4};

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
    let loss = dimer::ops::axpy::add(&sum_all(&mul(&out, &wa).unwrap()).unwrap(), &sum_all(&mul(&rast.bary, &wb).unwrap()).unwrap())
        .unwrap();
    let g = tape.backward(&loss).unwrap();
    (
        rast.ids.to_vec_u32().unwrap(),
        g.get(&p).unwrap().to_vec_f32().unwrap(),
        g.get(&a).unwrap().to_vec_f32().unwrap(),
    )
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
