//! The baselines a learned reconstruction must beat, computed from the same inputs (the views'
//! masks and cameras) and scored the same way:
//!
//! * **sphere**: the sphere fitted to the masks' bounding boxes: its centre is the point nearest
//!   (least squares) to the rays through the boxes' centres, its radius the mean over views of the
//!   box's half-diagonal-free half size, `(w + h)/4` in pixels, back-projected at the centre's
//!   depth;
//! * **visual hull**: the grid vertices that project inside the mask in every view (carving), as a
//!   ±1 field on the (N+1)³ grid, extracted with the same DMC as the network's SDF.
//!
//! Everything is in the triplane frame (Z-up) of the views' cameras.

use crate::geometry::flexicubes::{extract, Method};
use crate::mesh::Mesh;
use crate::render::camera::Camera;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use glam::{Mat3, Vec3};

/// A mask: `res`×`res` values in [0, 1], row 0 at the top; inside where ≥ 0.5.
pub struct Mask<'a> {
    pub res: usize,
    pub values: &'a [f32],
}

impl Mask<'_> {
    /// The index of the pixel (x, y) lands in when it is inside the mask.
    fn inside_pixel(&self, px: f32, py: f32) -> Option<usize> {
        let (x, y) = (px.round(), py.round());
        if x < 0.0 || y < 0.0 || x >= self.res as f32 || y >= self.res as f32 {
            return None;
        }
        let i = y as usize * self.res + x as usize;
        (self.values[i] >= 0.5).then_some(i)
    }

    /// (min x, min y, max x, max y) of the inside pixels, or `None` for an empty mask.
    fn bbox(&self) -> Option<[f32; 4]> {
        let mut b = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for (i, &v) in self.values.iter().enumerate() {
            if v >= 0.5 {
                let (x, y) = ((i % self.res) as f32, (i / self.res) as f32);
                b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
            }
        }
        (b[0] <= b[2]).then_some(b)
    }
}

/// The pixel (x, y) where world point `p` lands in a `res`² image of `cam` (the inverse of
/// `Camera::ray`), or `None` behind the camera.
pub fn project(cam: &Camera, p: Vec3, res: usize) -> Option<(f32, f32)> {
    let q = cam.w2c().transform_point3(p);
    if q.z >= -1e-6 {
        return None;
    }
    let f = cam.focal();
    let u = f * q.x / -q.z;
    let v = f * q.y / -q.z;
    Some(((u + 0.5) * res as f32 - 0.5, (0.5 - v) * res as f32 - 0.5))
}

fn check(cams: &[Camera], masks: &[Mask]) -> Result<()> {
    if cams.is_empty() || cams.len() != masks.len() {
        return Err(Error::invalid("baseline", format!("{} cameras and {} masks", cams.len(), masks.len())));
    }
    for (i, m) in masks.iter().enumerate() {
        if m.values.len() != m.res * m.res {
            return Err(Error::invalid("baseline", format!("mask {i}: {} values for {}²", m.values.len(), m.res)));
        }
    }
    Ok(())
}

/// The sphere baseline: (centre, radius).
pub fn fit_sphere(cams: &[Camera], masks: &[Mask]) -> Result<(Vec3, f32)> {
    check(cams, masks)?;
    // Least squares point nearest to the rays: Σ (I − d dᵀ) c = Σ (I − d dᵀ) o.
    let mut a = Mat3::ZERO;
    let mut b = Vec3::ZERO;
    let mut boxes = Vec::new();
    for (cam, m) in cams.iter().zip(masks) {
        let Some(bb) = m.bbox() else { continue };
        let (o, d) = cam.ray(0.5 * (bb[0] + bb[2]), 0.5 * (bb[1] + bb[3]), m.res as u32);
        let p = Mat3::IDENTITY - Mat3::from_cols(d * d.x, d * d.y, d * d.z);
        a += p;
        b += p * o;
        boxes.push((cam, m.res, bb));
    }
    if boxes.len() < 2 {
        return Err(Error::invalid("baseline", "fewer than two views show the object"));
    }
    let c = a.inverse() * b;
    let r = boxes
        .iter()
        .map(|(cam, res, bb)| {
            let half = 0.25 * ((bb[2] - bb[0] + 1.0) + (bb[3] - bb[1] + 1.0)) / *res as f32; // image units
            let depth = -cam.w2c().transform_point3(c).z;
            half / cam.focal() * depth
        })
        .sum::<f32>()
        / boxes.len() as f32;
    Ok((c, r))
}

/// The visual-hull field on the (N+1)³ grid (vertex (i/N − 0.5)·scale): −1 where the vertex
/// projects inside every mask, +1 elsewhere, in grid order.
pub fn visual_hull_field(cams: &[Camera], masks: &[Mask], n: usize, scale: f32) -> Result<Vec<f32>> {
    carved_field(cams, masks, None, n, scale, 0.0)
}

/// `visual_hull_field`, also carved by depth (space carving): with `depths` (per view, the
/// Euclidean depth at each mask pixel, 0 = unknown), a vertex is outside too where some view
/// sees it nearer than that pixel's depth by more than `tol`, i.e. in the free space in front
/// of the visible surface.
pub fn carved_field(
    cams: &[Camera],
    masks: &[Mask],
    depths: Option<&[&[f32]]>,
    n: usize,
    scale: f32,
    tol: f32,
) -> Result<Vec<f32>> {
    check(cams, masks)?;
    if let Some(d) = depths {
        if d.len() != masks.len() || d.iter().zip(masks).any(|(d, m)| d.len() != m.values.len()) {
            return Err(Error::invalid("baseline", "one depth map per mask, of the mask's size"));
        }
    }
    let r = n + 1;
    let mut out = Vec::with_capacity(r * r * r);
    for i in 0..r {
        for j in 0..r {
            for k in 0..r {
                let p = Vec3::new(i as f32, j as f32, k as f32) / n as f32 - 0.5;
                let p = p * scale;
                let inside = cams.iter().zip(masks).enumerate().all(|(v, (cam, m))| {
                    let Some((x, y)) = project(cam, p, m.res) else { return false };
                    let Some(px) = m.inside_pixel(x, y) else { return false };
                    let d = depths.map_or(0.0, |d| d[v][px]);
                    !(d > 0.0 && (p - cam.position()).length() < d - tol)
                });
                out.push(if inside { -1.0 } else { 1.0 });
            }
        }
    }
    Ok(out)
}

/// The visual hull as a mesh (DMC of the ±1 field); empty when no vertex survives carving.
pub fn visual_hull(ctx: &Context, cams: &[Camera], masks: &[Mask], n: usize, scale: f32) -> Result<Mesh> {
    let field = visual_hull_field(cams, masks, n, scale)?;
    let t = Tensor::from_f32(ctx, &field, [field.len()])?;
    extract(&t, n, scale, Method::Dmc)?.to_mesh()
}

/// The fitted sphere as a mesh (icosphere, 5120 triangles).
pub fn sphere(cams: &[Camera], masks: &[Mask]) -> Result<Mesh> {
    let (c, r) = fit_sphere(cams, masks)?;
    Ok(Mesh::icosphere(4, r, c.to_array()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Masks of a sphere rendered analytically (ray-sphere tests) give back its centre and
    /// radius, and its visual hull from 6 views contains the sphere and lies inside its bounding
    /// box.
    #[test]
    fn sphere_masks_give_back_the_sphere() {
        let (c0, r0) = (Vec3::new(0.1, -0.2, 0.05), 0.6f32);
        let res = 96;
        let cams: Vec<Camera> = crate::render::camera::ViewSet::Zero123pp.cameras();
        let masks: Vec<Vec<f32>> = cams
            .iter()
            .map(|cam| {
                (0..res * res)
                    .map(|i| {
                        let (o, d) = cam.ray((i % res) as f32, (i / res) as f32, res as u32);
                        let oc = o - c0;
                        let bq = oc.dot(d);
                        let disc = bq * bq - (oc.dot(oc) - r0 * r0);
                        if disc >= 0.0 {
                            1.0
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect();
        let m: Vec<Mask> = masks.iter().map(|v| Mask { res, values: v }).collect();
        let (c, r) = fit_sphere(&cams, &m).unwrap();
        assert!((c - c0).length() < 0.03, "centre {c}");
        assert!((r - r0).abs() < 0.04, "radius {r}");
        let n = 32;
        let field = visual_hull_field(&cams, &m, n, 2.1).unwrap();
        for (idx, &v) in field.iter().enumerate() {
            let (i, j, k) = (idx / (33 * 33), (idx / 33) % 33, idx % 33);
            let p = (Vec3::new(i as f32, j as f32, k as f32) / n as f32 - 0.5) * 2.1;
            let d = (p - c0).length();
            if d < r0 - 0.05 {
                assert_eq!(v, -1.0, "a point inside the sphere was carved: {p}");
            }
            if (p - c0).abs().max_element() > r0 + 0.1 {
                assert_eq!(v, 1.0, "a point outside the bounding box survived: {p}");
            }
        }
    }
}
