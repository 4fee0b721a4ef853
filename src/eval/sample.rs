//! Area-weighted, seeded surface sampling of a triangle mesh (on the host).
//!
//! RNG: SplitMix64 (Steele et al. 2014; the state advances by 0x9E3779B97F4A7C15 and the output
//! is the standard mix), seeded with `seed`; uniforms are the top 53 bits / 2^53. For each
//! sample one uniform picks a triangle by inverse CDF over the triangle areas (computed in f64,
//! binary search), and two more give a uniform point inside it: with r1 = √u1, the barycentrics
//! are (1 − r1, r1(1 − u2), r1·u2) (Osada et al. 2002). The same seed and mesh always give the
//! same points on every machine.

use crate::mesh::Mesh;
use crate::{Error, Result};

/// The default sample count of the evaluation protocol.
pub const DEFAULT_POINTS: usize = 32_000;

pub use crate::seeded::SplitMix64;

/// Sampled surface points, with the unit face normal of the triangle each came from when asked.
#[derive(Clone, Debug, Default)]
pub struct Samples {
    pub points: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Samples `n` points uniformly by area from `mesh`. `what` names the mesh in errors.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64, with_normals: bool, what: &str) -> Result<Samples> {
    let pos = |i: u32| -> [f64; 3] {
        let p = mesh.positions[i as usize];
        [p[0] as f64, p[1] as f64, p[2] as f64]
    };
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in &mesh.triangles {
        if t.iter().any(|&v| v as usize >= mesh.positions.len()) {
            return Err(Error::invalid(
                "eval::sample_surface",
                format!("{what}: triangle {t:?} indexes past the vertices"),
            ));
        }
        let c = cross(sub(pos(t[1]), pos(t[0])), sub(pos(t[2]), pos(t[0])));
        total += 0.5 * (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        cdf.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(Error::invalid(
            "eval::sample_surface",
            format!(
                "{what}: the mesh has no surface to sample ({} triangles, total area {total})",
                mesh.triangles.len()
            ),
        ));
    }
    let mut rng = SplitMix64::new(seed);
    let mut points = Vec::with_capacity(n);
    let mut normals = if with_normals { Some(Vec::with_capacity(n)) } else { None };
    for _ in 0..n {
        let u = rng.uniform() * total;
        // first triangle whose cumulative area exceeds u (skips zero-area triangles)
        let ti = cdf.partition_point(|&c| c <= u).min(cdf.len() - 1);
        let t = mesh.triangles[ti];
        let (a, b, c) = (pos(t[0]), pos(t[1]), pos(t[2]));
        let r1 = rng.uniform().sqrt();
        let u2 = rng.uniform();
        let (w0, w1, w2) = (1.0 - r1, r1 * (1.0 - u2), r1 * u2);
        points.push([0, 1, 2].map(|k| (w0 * a[k] + w1 * b[k] + w2 * c[k]) as f32));
        if let Some(ns) = normals.as_mut() {
            let nv = cross(sub(b, a), sub(c, a));
            let l = (nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2]).sqrt().max(1e-300);
            ns.push([0, 1, 2].map(|k| (nv[k] / l) as f32));
        }
    }
    Ok(Samples { points, normals })
}
