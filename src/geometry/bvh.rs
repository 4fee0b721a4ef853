//! A bounding-volume hierarchy over a mesh's triangles, built on the host and flattened for the
//! GPU (`glsl/sdf.comp`). Binned SAH splits (16 bins on the longest centroid axis), leaves of at
//! most `MAX_LEAF` triangles, depth-first layout: an internal node's left child follows it, the
//! right child's index is stored. Each node also carries what the winding-number far field
//! needs: the area-weighted centroid of its triangles, the radius of a sphere around that
//! centroid holding every vertex, and the sum of area-weighted normals (½·Σ (b−a)×(c−a)).

use crate::mesh::Mesh;
use crate::{Error, Result};

/// Triangles per leaf, at most.
pub const MAX_LEAF: usize = 16;
/// Deepest node allowed; the GPU traversal stacks hold 32 entries and a depth-first traversal
/// needs at most depth + 1 of them. Deeper subtrees become (larger) leaves.
pub const MAX_DEPTH: usize = 30;
const BINS: usize = 16;

/// One flattened node, 64 bytes; mirrors the layout comment in glsl/sdf.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuNode {
    pub lo: [f32; 3],
    /// Leaf: first triangle; internal: index of the right child (the left one is next).
    pub first: u32,
    pub hi: [f32; 3],
    /// Triangles in the leaf; 0 for an internal node.
    pub count: u32,
    pub centre: [f32; 3],
    pub radius: f32,
    pub normal_sum: [f32; 3],
    pub _pad: f32,
}

/// A built BVH: nodes (root first) and the triangles' corners in leaf order, 3 × vec4 each.
pub struct Bvh {
    pub nodes: Vec<GpuNode>,
    /// [a.xyz, 0, b.xyz, 0, c.xyz, 0] per triangle, in the order the leaves reference.
    pub tris: Vec<[f32; 12]>,
    /// The mesh's index of each triangle in `tris` (leaf order), for host queries that report
    /// which triangle they hit (`geometry::closest`).
    pub tri_ids: Vec<u32>,
    pub depth: usize,
}

struct Prim {
    lo: [f32; 3],
    hi: [f32; 3],
    centroid: [f32; 3],
}

struct Builder<'a> {
    mesh: &'a Mesh,
    prims: Vec<Prim>,
    order: Vec<u32>,
    nodes: Vec<GpuNode>,
    depth: usize,
}

fn area(lo: [f32; 3], hi: [f32; 3]) -> f32 {
    let d = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    if d.iter().any(|&x| x < 0.0) {
        return 0.0;
    }
    2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])
}

fn grow(lo: &mut [f32; 3], hi: &mut [f32; 3], plo: [f32; 3], phi: [f32; 3]) {
    for k in 0..3 {
        lo[k] = lo[k].min(plo[k]);
        hi[k] = hi[k].max(phi[k]);
    }
}

const EMPTY_LO: [f32; 3] = [f32::INFINITY; 3];
const EMPTY_HI: [f32; 3] = [f32::NEG_INFINITY; 3];

impl Bvh {
    /// Builds the hierarchy. Errors on a mesh without triangles (`op` names the caller).
    pub fn build(op: &'static str, mesh: &Mesh) -> Result<Bvh> {
        if mesh.triangles.is_empty() {
            return Err(Error::invalid(op, "the mesh has no triangles"));
        }
        if let Some(t) = mesh.triangles.iter().find(|t| t.iter().any(|&v| v as usize >= mesh.positions.len())) {
            return Err(Error::invalid(
                op,
                format!("triangle {t:?} indexes past the {} vertices", mesh.positions.len()),
            ));
        }
        let prims = mesh
            .triangles
            .iter()
            .map(|t| {
                let (mut lo, mut hi) = (EMPTY_LO, EMPTY_HI);
                for &v in t {
                    let p = mesh.positions[v as usize];
                    grow(&mut lo, &mut hi, p, p);
                }
                Prim { lo, hi, centroid: [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5, (lo[2] + hi[2]) * 0.5] }
            })
            .collect();
        let mut b = Builder {
            mesh,
            prims,
            order: (0..mesh.triangles.len() as u32).collect(),
            nodes: Vec::with_capacity(2 * mesh.triangles.len() / MAX_LEAF + 1),
            depth: 0,
        };
        b.build(0, mesh.triangles.len(), 0);
        let tris = b
            .order
            .iter()
            .map(|&t| {
                let [a, bb, c] = mesh.triangles[t as usize].map(|v| mesh.positions[v as usize]);
                [a[0], a[1], a[2], 0.0, bb[0], bb[1], bb[2], 0.0, c[0], c[1], c[2], 0.0]
            })
            .collect();
        Ok(Bvh { nodes: b.nodes, tris, tri_ids: b.order, depth: b.depth })
    }

    /// The nodes as bytes (the GPU tensor's contents).
    pub fn node_bytes(&self) -> &[u8] {
        bytemuck::cast_slice(&self.nodes)
    }
}

impl Builder<'_> {
    /// Builds the subtree over `order[start..end]` and returns its node index.
    fn build(&mut self, start: usize, end: usize, depth: usize) -> u32 {
        self.depth = self.depth.max(depth);
        let idx = self.nodes.len() as u32;
        self.nodes.push(GpuNode::default());
        let (mut lo, mut hi) = (EMPTY_LO, EMPTY_HI);
        let (mut clo, mut chi) = (EMPTY_LO, EMPTY_HI);
        for &t in &self.order[start..end] {
            let p = &self.prims[t as usize];
            grow(&mut lo, &mut hi, p.lo, p.hi);
            grow(&mut clo, &mut chi, p.centroid, p.centroid);
        }
        self.fill_far_field(idx as usize, start, end, lo, hi);
        let n = end - start;
        let split = if n <= MAX_LEAF || depth >= MAX_DEPTH { None } else { self.sah_split(start, end, clo, chi) };
        let node = &mut self.nodes[idx as usize];
        node.lo = lo;
        node.hi = hi;
        match split {
            None => {
                node.first = start as u32;
                node.count = n as u32;
            }
            Some(mid) => {
                let left = self.build(start, mid, depth + 1);
                debug_assert_eq!(left, idx + 1);
                let right = self.build(mid, end, depth + 1);
                self.nodes[idx as usize].first = right;
                self.nodes[idx as usize].count = 0;
            }
        }
        idx
    }

    /// Area-weighted centroid, enclosing radius and normal sum, accumulated in f64.
    fn fill_far_field(&mut self, idx: usize, start: usize, end: usize, lo: [f32; 3], hi: [f32; 3]) {
        let mut nsum = [0f64; 3];
        let mut csum = [0f64; 3];
        let mut asum = 0f64;
        for &t in &self.order[start..end] {
            let [a, b, c] = self.mesh.triangles[t as usize].map(|v| self.mesh.positions[v as usize].map(|x| x as f64));
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let x = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let ar = 0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
            for k in 0..3 {
                nsum[k] += 0.5 * x[k];
                csum[k] += ar * (a[k] + b[k] + c[k]) / 3.0;
            }
            asum += ar;
        }
        let centre = if asum > 0.0 {
            [csum[0] / asum, csum[1] / asum, csum[2] / asum]
        } else {
            [
                (lo[0] as f64 + hi[0] as f64) * 0.5,
                (lo[1] as f64 + hi[1] as f64) * 0.5,
                (lo[2] as f64 + hi[2] as f64) * 0.5,
            ]
        };
        let mut r2 = 0f64;
        for &t in &self.order[start..end] {
            for &v in &self.mesh.triangles[t as usize] {
                let p = self.mesh.positions[v as usize];
                let d: f64 = (0..3).map(|k| (p[k] as f64 - centre[k]).powi(2)).sum();
                r2 = r2.max(d);
            }
        }
        let node = &mut self.nodes[idx];
        node.centre = centre.map(|x| x as f32);
        // Rounded up a little so the f32 acceptance test never treats a touching point as far.
        node.radius = (r2.sqrt() * (1.0 + 1e-6)) as f32;
        node.normal_sum = nsum.map(|x| x as f32);
    }

    /// Binned SAH over the longest centroid axis; `None` when no split beats a leaf (or all
    /// centroids coincide and the count is small enough), else the partition point.
    fn sah_split(&mut self, start: usize, end: usize, clo: [f32; 3], chi: [f32; 3]) -> Option<usize> {
        let ext = [chi[0] - clo[0], chi[1] - clo[1], chi[2] - clo[2]];
        let axis = (0..3).max_by(|&a, &b| ext[a].total_cmp(&ext[b])).unwrap();
        let n = end - start;
        if ext[axis].partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            // Coincident centroids: split in the middle of the list to keep leaves small.
            return Some(start + n / 2);
        }
        let bin_of = |c: f32| (((c - clo[axis]) / ext[axis] * BINS as f32) as usize).min(BINS - 1);
        let mut bins = [(0usize, EMPTY_LO, EMPTY_HI); BINS];
        for &t in &self.order[start..end] {
            let p = &self.prims[t as usize];
            let b = &mut bins[bin_of(p.centroid[axis])];
            b.0 += 1;
            grow(&mut b.1, &mut b.2, p.lo, p.hi);
        }
        // Sweep from the right, then from the left, costing every boundary.
        let mut right_cost = [0f32; BINS];
        let (mut rlo, mut rhi, mut rn) = (EMPTY_LO, EMPTY_HI, 0usize);
        for i in (1..BINS).rev() {
            rn += bins[i].0;
            grow(&mut rlo, &mut rhi, bins[i].1, bins[i].2);
            right_cost[i] = rn as f32 * area(rlo, rhi);
        }
        let (mut llo, mut lhi, mut ln) = (EMPTY_LO, EMPTY_HI, 0usize);
        let mut best = (f32::INFINITY, 0usize);
        for i in 0..BINS - 1 {
            ln += bins[i].0;
            grow(&mut llo, &mut lhi, bins[i].1, bins[i].2);
            if ln == 0 || ln == n {
                continue;
            }
            let cost = ln as f32 * area(llo, lhi) + right_cost[i + 1];
            if cost < best.0 {
                best = (cost, i + 1);
            }
        }
        if best.1 == 0 {
            return Some(start + n / 2);
        }
        let prims = &self.prims;
        let slice = &mut self.order[start..end];
        let mut mid = 0;
        for i in 0..slice.len() {
            if bin_of(prims[slice[i] as usize].centroid[axis]) < best.1 {
                slice.swap(i, mid);
                mid += 1;
            }
        }
        Some(start + mid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_triangle_in_exactly_one_leaf_and_boxes_nest() {
        let mut mesh = Mesh::default();
        let mut s = 12345u64;
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        for i in 0..500u32 {
            let c = [r(), r(), r()];
            for _ in 0..3 {
                mesh.positions.push([c[0] + 0.05 * r(), c[1] + 0.05 * r(), c[2] + 0.05 * r()]);
            }
            mesh.triangles.push([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        let bvh = Bvh::build("test", &mesh).unwrap();
        assert_eq!(bvh.tris.len(), 500);
        let mut seen = vec![0u32; 500];
        fn walk(b: &Bvh, i: usize, seen: &mut [u32]) {
            let n = &b.nodes[i];
            if n.count > 0 {
                for t in n.first..n.first + n.count {
                    seen[t as usize] += 1;
                    for v in 0..3 {
                        for k in 0..3 {
                            let x = b.tris[t as usize][4 * v + k];
                            assert!(x >= n.lo[k] && x <= n.hi[k]);
                        }
                    }
                }
            } else {
                for c in [i + 1, n.first as usize] {
                    for k in 0..3 {
                        assert!(b.nodes[c].lo[k] >= n.lo[k] && b.nodes[c].hi[k] <= n.hi[k]);
                    }
                    walk(b, c, seen);
                }
            }
        }
        walk(&bvh, 0, &mut seen);
        assert!(seen.iter().all(|&c| c == 1));
        assert!(bvh.depth < MAX_DEPTH);
    }
}
