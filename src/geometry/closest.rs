//! Closest points on a triangle mesh, on the host: a depth-first traversal of the SDF's BVH
//! (`bvh`, nearer child first, subtrees farther than the best hit skipped) with the exact
//! point–triangle distance (Ericson, *Real-Time Collision Detection* §5.1.5, by Voronoi
//! regions), returning the triangle and the barycentric coordinates of the closest point, so a
//! caller can read any surface attribute there (`Mesh::base_color_at`). Used to transfer a
//! mesh's colours onto another surface (`eval::texture_quality`).

use super::bvh::Bvh;
use crate::mesh::Mesh;
use crate::Result;
use glam::Vec3;

/// The closest surface point to a query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// The mesh's triangle index.
    pub triangle: u32,
    /// Weights of the triangle's corners 0, 1, 2 (sum 1, each in [0, 1]).
    pub bary: [f32; 3],
    pub distance: f32,
}

/// A mesh prepared for closest-point queries.
pub struct ClosestPoints {
    bvh: Bvh,
}

impl ClosestPoints {
    /// Builds the BVH; errors on a mesh without triangles or with bad indices (`op` names the
    /// caller).
    pub fn new(op: &'static str, mesh: &Mesh) -> Result<ClosestPoints> {
        Ok(ClosestPoints { bvh: Bvh::build(op, mesh)? })
    }

    /// The closest point of the mesh to `p`.
    pub fn query(&self, p: [f32; 3]) -> Hit {
        let q = Vec3::from_array(p);
        let nodes = &self.bvh.nodes;
        let mut best = Hit { triangle: 0, bary: [1.0, 0.0, 0.0], distance: f32::INFINITY };
        let mut best_d2 = f32::INFINITY;
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let n = &nodes[i as usize];
            if box_distance2(q, n.lo, n.hi) >= best_d2 {
                continue;
            }
            if n.count > 0 {
                for k in n.first..n.first + n.count {
                    let t = &self.bvh.tris[k as usize];
                    let [a, b, c] = [0, 4, 8].map(|o| Vec3::new(t[o], t[o + 1], t[o + 2]));
                    let (x, bary) = closest_on_triangle(q, a, b, c);
                    let d2 = (x - q).length_squared();
                    if d2 < best_d2 {
                        best_d2 = d2;
                        best = Hit { triangle: self.bvh.tri_ids[k as usize], bary, distance: d2.sqrt() };
                    }
                }
                continue;
            }
            let (l, r) = (i + 1, n.first);
            let dl = box_distance2(q, nodes[l as usize].lo, nodes[l as usize].hi);
            let dr = box_distance2(q, nodes[r as usize].lo, nodes[r as usize].hi);
            // Nearer child on top of the stack.
            if dl < dr {
                stack.extend([r, l]);
            } else {
                stack.extend([l, r]);
            }
        }
        best
    }

    /// [`query`](Self::query) for every point, split over the machine's threads.
    pub fn query_all(&self, points: &[[f32; 3]]) -> Vec<Hit> {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(16);
        let chunk = points.len().div_ceil(threads).max(1);
        std::thread::scope(|s| {
            let parts: Vec<_> = points
                .chunks(chunk)
                .map(|c| s.spawn(move || c.iter().map(|&p| self.query(p)).collect::<Vec<Hit>>()))
                .collect();
            parts.into_iter().flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect()
        })
    }
}

/// Squared distance from `q` to the box [lo, hi] (0 inside).
fn box_distance2(q: Vec3, lo: [f32; 3], hi: [f32; 3]) -> f32 {
    let d = (Vec3::from_array(lo) - q).max(q - Vec3::from_array(hi)).max(Vec3::ZERO);
    d.length_squared()
}

/// The closest point to `p` on triangle (a, b, c) and its barycentric coordinates.
fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> (Vec3, [f32; 3]) {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + v * ab, [1.0 - v, v, 0.0]);
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + w * ac, [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + w * (c - b), [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if denom == 0.0 || !denom.is_finite() {
        // A degenerate triangle: its first corner stands for it.
        return (a, [1.0, 0.0, 0.0]);
    }
    let (v, w) = (vb / denom, vc / denom);
    (a + ab * v + ac * w, [1.0 - v - w, v, w])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force over every triangle agrees with the BVH traversal, on and off the surface.
    #[test]
    fn the_traversal_finds_the_brute_force_closest_point() {
        let mesh = Mesh::icosphere(3, 1.0, [0.1, -0.2, 0.3]);
        let cp = ClosestPoints::new("test", &mesh).unwrap();
        let mut rng = crate::seeded::SplitMix64::new(7);
        for _ in 0..300 {
            let p = [0, 1, 2].map(|_| (rng.uniform() * 4.0 - 2.0) as f32);
            let hit = cp.query(p);
            let q = Vec3::from_array(p);
            let brute = mesh
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|v| Vec3::from_array(mesh.positions[v as usize]));
                    (closest_on_triangle(q, a, b, c).0 - q).length()
                })
                .fold(f32::INFINITY, f32::min);
            assert!((hit.distance - brute).abs() < 1e-5, "{p:?}: {} vs {brute}", hit.distance);
            // The barycentrics reproduce the point at that distance.
            let t = mesh.triangles[hit.triangle as usize];
            let x: Vec3 = (0..3).map(|k| hit.bary[k] * Vec3::from_array(mesh.positions[t[k] as usize])).sum();
            assert!(((x - q).length() - hit.distance).abs() < 1e-5);
            assert!(hit.bary.iter().all(|&w| (-1e-6..=1.0 + 1e-6).contains(&w)));
        }
        assert_eq!(cp.query_all(&[[0.0, 0.0, 5.0], [0.1, -0.2, 0.3]]).len(), 2);
    }
}
