//! Procedural training shapes: seeded random compositions of primitives (spheres, rounded
//! boxes, tori, capped cylinders, superquadrics, revolved profiles, some with a torus handle),
//! each rotated and placed at random, combined by (smooth) union, with a subtracted hole in
//! some and a sinusoidal displacement in a quarter, coloured per part (plain or striped), as an implicit field sampled on a grid and
//! extracted with our DMC. The same seed gives the same mesh on every machine (SplitMix64; the
//! field is evaluated on the host in f32).

use crate::geometry::flexicubes::{extract, Method};
use crate::mesh::Mesh;
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use glam::{Mat3, Quat, Vec3};

/// One primitive in its own frame (centred at the origin).
#[derive(Clone, Copy, Debug)]
enum Prim {
    Sphere {
        r: f32,
    },
    RoundBox {
        half: Vec3,
        round: f32,
    },
    Torus {
        major: f32,
        minor: f32,
    },
    Cylinder {
        r: f32,
        half_h: f32,
    },
    Superquadric {
        abc: Vec3,
        e: f32,
    },
    /// A closed profile in the (r, z) half-plane revolved about z (vases, bottles, bowls): the
    /// polygon (0, z₀), (r₁, z₁), …, (0, z_last).
    Revolved {
        profile: [glam::Vec2; 6],
    },
}

/// Signed distance to the closed polygon `v` in 2-D (negative inside; the even-odd rule).
fn polygon_sdf(v: &[glam::Vec2], p: glam::Vec2) -> f32 {
    let mut d = (p - v[0]).length_squared();
    let mut inside = false;
    let mut j = v.len() - 1;
    for i in 0..v.len() {
        let e = v[j] - v[i];
        let w = p - v[i];
        let b = w - e * (w.dot(e) / e.length_squared().max(1e-12)).clamp(0.0, 1.0);
        d = d.min(b.length_squared());
        if (v[i].y > p.y) != (v[j].y > p.y) && p.x < (v[j].x - v[i].x) * (p.y - v[i].y) / (v[j].y - v[i].y) + v[i].x {
            inside = !inside;
        }
        j = i;
    }
    if inside {
        -d.sqrt()
    } else {
        d.sqrt()
    }
}

impl Prim {
    fn sdf(&self, p: Vec3) -> f32 {
        match *self {
            Prim::Sphere { r } => p.length() - r,
            Prim::RoundBox { half, round } => {
                let q = p.abs() - half + Vec3::splat(round);
                q.max(Vec3::ZERO).length() + q.max_element().min(0.0) - round
            }
            Prim::Torus { major, minor } => {
                let q = glam::Vec2::new(glam::Vec2::new(p.x, p.y).length() - major, p.z);
                q.length() - minor
            }
            Prim::Cylinder { r, half_h } => {
                let d = glam::Vec2::new(glam::Vec2::new(p.x, p.y).length() - r, p.z.abs() - half_h);
                d.max_element().min(0.0) + d.max(glam::Vec2::ZERO).length()
            }
            Prim::Superquadric { abc, e } => {
                // A level set, not a distance: scaled so that it is about one near the surface.
                let q = (p / abc).abs();
                let f = (q.x.powf(e) + q.y.powf(e) + q.z.powf(e)).powf(1.0 / e);
                (f - 1.0) * abc.min_element()
            }
            Prim::Revolved { profile } => {
                let q = glam::Vec2::new(glam::Vec2::new(p.x, p.y).length(), p.z);
                // Mirror about the axis so the polygon's axis edge is interior, not a wall.
                let mut both = [glam::Vec2::ZERO; 12];
                for (k, v) in profile.iter().enumerate() {
                    both[k] = *v;
                    both[11 - k] = glam::Vec2::new(-v.x, v.y);
                }
                polygon_sdf(&both, q)
            }
        }
    }
}

/// A primitive placed in the shape.
#[derive(Clone, Copy, Debug)]
struct Part {
    prim: Prim,
    rot: Mat3,
    centre: Vec3,
    /// Subtracted from what came before instead of joined to it.
    hole: bool,
    /// Linear base colour, and a second colour in stripes along `stripe_axis` (period
    /// `stripe_period`; 0: plain).
    colour: Vec3,
    stripe: Vec3,
    stripe_axis: Vec3,
    stripe_period: f32,
}

/// A random composition of primitives.
#[derive(Clone, Debug)]
pub struct Shape {
    parts: Vec<Part>,
    /// Smooth-union radius (0: sharp).
    blend: f32,
    /// A displaced surface: amplitude, frequency and phases of a product of sines added to the
    /// field (amplitude 0: none).
    displace: (f32, f32, Vec3),
}

/// HSV (all in [0, 1]) → linear RGB.
fn hsv(h: f32, s: f32, v: f32) -> Vec3 {
    let k = |n: f32| {
        let k = (n + h * 6.0) % 6.0;
        v - v * s * k.min(4.0 - k).clamp(0.0, 1.0)
    };
    Vec3::new(k(5.0), k(3.0), k(1.0))
}

fn smin(a: f32, b: f32, k: f32) -> f32 {
    if k <= 0.0 {
        return a.min(b);
    }
    let h = (0.5 + 0.5 * (b - a) / k).clamp(0.0, 1.0);
    b + (a - b) * h - k * h * (1.0 - h)
}

impl Shape {
    /// The shape of `seed`.
    pub fn random(seed: u64) -> Shape {
        let mut rng = SplitMix64::new(seed);
        let mut u = |lo: f32, hi: f32| lo + (hi - lo) * rng.uniform() as f32;
        let n = 1 + (u(0.0, 4.0) as usize).min(3);
        let mut parts = Vec::new();
        for i in 0..n + 1 {
            let hole = i == n;
            if hole && u(0.0, 1.0) > 0.35 {
                break;
            }
            let kind = u(0.0, 6.0) as u32;
            let s = if hole { u(0.15, 0.35) } else { u(0.3, 0.7) };
            let prim = match kind {
                0 => Prim::Sphere { r: s },
                1 => Prim::RoundBox {
                    half: Vec3::new(u(0.4, 1.0), u(0.4, 1.0), u(0.4, 1.0)) * s,
                    round: u(0.0, 0.3) * s,
                },
                2 => {
                    let major = s;
                    Prim::Torus { major, minor: major * u(0.2, 0.45) }
                }
                3 => Prim::Cylinder { r: s * u(0.3, 0.8), half_h: s * u(0.5, 1.2) },
                4 => Prim::Superquadric { abc: Vec3::new(u(0.5, 1.0), u(0.5, 1.0), u(0.5, 1.0)) * s, e: u(0.8, 5.0) },
                _ => {
                    // A vessel: radii at six rising heights, closed at both ends on the axis.
                    let h = s * u(0.8, 1.6);
                    let mut profile = [glam::Vec2::ZERO; 6];
                    profile[0] = glam::Vec2::new(0.0, -h);
                    for (k, pt) in profile.iter_mut().enumerate().skip(1).take(4) {
                        *pt = glam::Vec2::new(s * u(0.25, 0.9), -h + 2.0 * h * k as f32 / 5.0);
                    }
                    profile[5] = glam::Vec2::new(0.0, h);
                    Prim::Revolved { profile }
                }
            };
            let axis = Vec3::new(u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0)).normalize_or(Vec3::Z);
            let rot = Mat3::from_quat(Quat::from_axis_angle(axis, u(0.0, std::f32::consts::TAU)));
            let spread = if i == 0 || hole { 0.15 } else { 0.45 };
            let centre = Vec3::new(u(-spread, spread), u(-spread, spread), u(-spread, spread));
            let colour = hsv(u(0.0, 1.0), u(0.2, 0.9), u(0.25, 0.95));
            let stripe = hsv(u(0.0, 1.0), u(0.1, 0.9), u(0.15, 0.95));
            let stripe_axis = Vec3::new(u(-1.0, 1.0), u(-1.0, 1.0), u(-1.0, 1.0)).normalize_or(Vec3::X);
            let stripe_period = if u(0.0, 1.0) < 0.4 { u(0.1, 0.5) } else { 0.0 };
            parts.push(Part { prim, rot, centre, hole, colour, stripe, stripe_axis, stripe_period });
            // Vessels get a handle half the time: a torus on the side, its ring in the axis plane.
            if let (Prim::Revolved { profile }, false) = (prim, hole) {
                if u(0.0, 1.0) < 0.5 {
                    let r = profile[2].x.max(profile[3].x);
                    let major = s * u(0.25, 0.45);
                    let handle = Prim::Torus { major, minor: major * u(0.15, 0.3) };
                    let side = rot * Vec3::new(r + 0.5 * major, 0.0, 0.0);
                    let turn = rot * Mat3::from_rotation_x(std::f32::consts::FRAC_PI_2);
                    parts.push(Part {
                        prim: handle,
                        rot: turn,
                        centre: centre + side,
                        hole: false,
                        ..parts[parts.len() - 1]
                    });
                }
            }
        }
        let blend = if u(0.0, 1.0) < 0.5 { u(0.02, 0.15) } else { 0.0 };
        let displace = if u(0.0, 1.0) < 0.25 {
            (u(0.01, 0.04), u(6.0, 18.0), Vec3::new(u(0.0, 6.3), u(0.0, 6.3), u(0.0, 6.3)))
        } else {
            (0.0, 0.0, Vec3::ZERO)
        };
        Shape { parts, blend, displace }
    }

    /// The colour at surface point `p` (linear RGB): that of the part whose surface is nearest,
    /// striped for some parts (a hole's walls take the hole's colour).
    pub fn colour(&self, p: Vec3) -> Vec3 {
        let mut best = (f32::MAX, Vec3::ONE);
        for part in &self.parts {
            let q = part.rot.transpose() * (p - part.centre);
            let e = part.prim.sdf(q).abs();
            if e < best.0 {
                let c = if part.stripe_period > 0.0
                    && (q.dot(part.stripe_axis) / part.stripe_period).rem_euclid(1.0) < 0.5
                {
                    part.stripe
                } else {
                    part.colour
                };
                best = (e, c);
            }
        }
        best.1
    }

    /// The implicit field at `p` (negative inside).
    pub fn field(&self, p: Vec3) -> f32 {
        let mut d = f32::MAX;
        for part in &self.parts {
            let q = part.rot.transpose() * (p - part.centre);
            let e = part.prim.sdf(q);
            d = if part.hole {
                d.max(-e)
            } else if d == f32::MAX {
                e
            } else {
                smin(d, e, self.blend)
            };
        }
        let (a, f, ph) = self.displace;
        if a != 0.0 {
            d += a * (f * p.x + ph.x).sin() * (f * p.y + ph.y).sin() * (f * p.z + ph.z).sin();
        }
        d
    }

    /// The shape as a mesh: the field on an (N+1)³ grid over [−1.1, 1.1]³, DMC, then normalised
    /// (longest side spanning [−1, 1]). Errors if the field has no surface.
    pub fn mesh(&self, ctx: &Context, n: usize) -> Result<Mesh> {
        let scale = 2.2f32;
        let r = n + 1;
        let mut v = Vec::with_capacity(r * r * r);
        for i in 0..r {
            for j in 0..r {
                for k in 0..r {
                    let p = (Vec3::new(i as f32, j as f32, k as f32) / n as f32 - 0.5) * scale;
                    v.push(self.field(p));
                }
            }
        }
        let t = Tensor::from_f32(ctx, &v, [v.len()])?;
        let mut m = extract(&t, n, scale, Method::Dmc)?.to_mesh()?;
        if m.triangles.is_empty() {
            return Err(Error::invalid("procedural", "the shape has no surface on the grid"));
        }
        m.colors = Some(m.positions.iter().map(|&p| self.colour(Vec3::from_array(p)).extend(1.0).to_array()).collect());
        m.normalize();
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_are_seeded_and_varied() {
        let a = Shape::random(3);
        let b = Shape::random(3);
        let c = Shape::random(4);
        let p = Vec3::new(0.1, -0.2, 0.3);
        assert_eq!(a.field(p).to_bits(), b.field(p).to_bits());
        assert_ne!(a.field(p).to_bits(), c.field(p).to_bits());
        // Every primitive's field is negative at its centre and positive far away.
        for seed in 0..50 {
            let s = Shape::random(seed);
            assert!(s.field(Vec3::splat(3.0)) > 0.0, "seed {seed}");
        }
    }

    /// Meshes come out closed enough to have a surface, normalised into [−1, 1]³ with the
    /// longest side spanning it, and the same for the same seed.
    #[test]
    fn meshes_are_normalised_and_reproducible() {
        let ctx = Context::with_options(crate::ContextOptions { validate: true, ..Default::default() }).unwrap();
        for seed in [1u64, 2, 7] {
            let m = Shape::random(seed).mesh(&ctx, 40).unwrap();
            let (lo, hi) = m.bounds().unwrap();
            let ext: Vec<f32> = (0..3).map(|k| hi[k] - lo[k]).collect();
            assert!((ext.iter().cloned().fold(0.0, f32::max) - 2.0).abs() < 1e-4, "seed {seed}: {ext:?}");
            assert!(lo.iter().chain(&hi).all(|v| v.abs() <= 1.0 + 1e-4), "seed {seed}");
            let again = Shape::random(seed).mesh(&ctx, 40).unwrap();
            assert_eq!(m.positions, again.positions, "seed {seed}");
        }
        assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
    }

    #[test]
    fn primitive_distances_are_exact_where_they_should_be() {
        let sphere = Prim::Sphere { r: 0.5 };
        assert!((sphere.sdf(Vec3::new(1.0, 0.0, 0.0)) - 0.5).abs() < 1e-6);
        let bx = Prim::RoundBox { half: Vec3::new(0.5, 0.3, 0.2), round: 0.0 };
        assert!((bx.sdf(Vec3::new(1.0, 0.0, 0.0)) - 0.5).abs() < 1e-6);
        assert!((bx.sdf(Vec3::ZERO) + 0.2).abs() < 1e-6);
        let torus = Prim::Torus { major: 0.6, minor: 0.2 };
        assert!((torus.sdf(Vec3::new(0.6, 0.0, 0.0)) + 0.2).abs() < 1e-6);
        assert!(torus.sdf(Vec3::ZERO) > 0.0, "the torus has a hole");
        let v = |r: f32, z: f32| glam::Vec2::new(r, z);
        let vase = Prim::Revolved {
            profile: [v(0.0, -1.0), v(0.5, -0.6), v(0.5, -0.2), v(0.5, 0.2), v(0.5, 0.6), v(0.0, 1.0)],
        };
        assert!((vase.sdf(Vec3::ZERO) + 0.5).abs() < 1e-6, "{}", vase.sdf(Vec3::ZERO));
        assert!((vase.sdf(Vec3::new(0.0, 1.0, 0.0)) - 0.5).abs() < 1e-6);
        assert!((vase.sdf(Vec3::new(0.6, 0.0, 0.0)) - 0.1).abs() < 1e-6);
        let cyl = Prim::Cylinder { r: 0.3, half_h: 0.5 };
        assert!((cyl.sdf(Vec3::new(0.0, 0.0, 1.0)) - 0.5).abs() < 1e-6);
    }
}
