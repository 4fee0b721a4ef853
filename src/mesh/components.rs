//! Connected components of a triangle mesh and floater removal: the small disconnected pieces a
//! reconstruction leaves around the object (SDF noise in empty space, thin shells behind the
//! views) are dropped before export.
//!
//! Two triangles are connected when they share a vertex index (so a mesh whose vertices are
//! welded, as DMC's are, splits into its geometric pieces; a mesh with duplicated seam vertices
//! would split at the seams: weld first). A component is kept when its surface area is at least
//! `min_fraction` × the area of the largest component.

use super::Mesh;

/// What `remove_floaters` did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FloaterReport {
    /// Components before removal.
    pub components: usize,
    /// Components dropped.
    pub removed_components: usize,
    /// Triangles dropped.
    pub removed_triangles: usize,
    /// Fraction of the total area dropped.
    pub removed_area_fraction: f64,
}

/// The component id of every triangle (0..count, numbered in order of first triangle) and the
/// count.
pub fn triangle_components(mesh: &Mesh) -> (Vec<u32>, usize) {
    let n = mesh.positions.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in &mesh.triangles {
        for &v in &t[1..] {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, v));
            if a != b {
                parent[a.max(b) as usize] = a.min(b);
            }
        }
    }
    let mut id_of_root = vec![u32::MAX; n];
    let mut count = 0usize;
    let ids = mesh
        .triangles
        .iter()
        .map(|t| {
            let r = find(&mut parent, t[0]) as usize;
            if id_of_root[r] == u32::MAX {
                id_of_root[r] = count as u32;
                count += 1;
            }
            id_of_root[r]
        })
        .collect();
    (ids, count)
}

fn triangle_area(mesh: &Mesh, t: &[u32; 3]) -> f64 {
    let [a, b, c] = t.map(|i| glam::Vec3::from_array(mesh.positions[i as usize]).as_dvec3());
    (b - a).cross(c - a).length() * 0.5
}

/// Drops every component whose area is below `min_fraction` × the largest component's area
/// (`min_fraction` ≤ 0 keeps everything), then the vertices no triangle uses; per-vertex
/// attributes and per-triangle materials follow.
pub fn remove_floaters(mesh: &mut Mesh, min_fraction: f64) -> FloaterReport {
    let (ids, count) = triangle_components(mesh);
    let mut area = vec![0f64; count];
    for (t, &c) in mesh.triangles.iter().zip(&ids) {
        area[c as usize] += triangle_area(mesh, t);
    }
    let total: f64 = area.iter().sum();
    let largest = area.iter().copied().fold(0.0, f64::max);
    let keep: Vec<bool> = area.iter().map(|&a| min_fraction <= 0.0 || a >= min_fraction * largest).collect();
    let mut report = FloaterReport { components: count, ..Default::default() };
    report.removed_components = keep.iter().filter(|k| !**k).count();
    if report.removed_components == 0 {
        return report;
    }
    let dropped: f64 = area.iter().zip(&keep).filter(|(_, k)| !**k).map(|(a, _)| a).sum();
    report.removed_area_fraction = if total > 0.0 { dropped / total } else { 0.0 };
    let kept_tris: Vec<usize> = (0..mesh.triangles.len()).filter(|&i| keep[ids[i] as usize]).collect();
    report.removed_triangles = mesh.triangles.len() - kept_tris.len();
    let mut remap = vec![u32::MAX; mesh.positions.len()];
    let mut order = Vec::new();
    for &i in &kept_tris {
        for &v in &mesh.triangles[i] {
            if remap[v as usize] == u32::MAX {
                remap[v as usize] = order.len() as u32;
                order.push(v as usize);
            }
        }
    }
    fn gather<T: Copy>(v: &[T], order: &[usize]) -> Vec<T> {
        order.iter().map(|&i| v[i]).collect()
    }
    mesh.positions = gather(&mesh.positions, &order);
    mesh.normals = mesh.normals.as_ref().map(|v| gather(v, &order));
    mesh.uvs = mesh.uvs.as_ref().map(|v| gather(v, &order));
    mesh.colors = mesh.colors.as_ref().map(|v| gather(v, &order));
    if !mesh.triangle_material.is_empty() {
        mesh.triangle_material = kept_tris.iter().map(|&i| mesh.triangle_material[i]).collect();
    }
    mesh.triangles = kept_tris.iter().map(|&i| mesh.triangles[i].map(|v| remap[v as usize])).collect();
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    fn merge(parts: &[Mesh]) -> Mesh {
        let mut m = Mesh::default();
        for p in parts {
            let base = m.positions.len() as u32;
            m.positions.extend(&p.positions);
            m.triangles.extend(p.triangles.iter().map(|t| t.map(|v| v + base)));
        }
        m
    }

    #[test]
    fn small_pieces_go_and_the_big_one_stays_intact() {
        let big = Mesh::icosphere(2, 1.0, [0.0; 3]);
        let small = Mesh::icosphere(1, 0.1, [3.0, 0.0, 0.0]);
        let mid = Mesh::icosphere(1, 0.5, [-3.0, 0.0, 0.0]);
        let mut m = merge(&[small.clone(), big.clone(), mid.clone()]);
        m.colors = Some(m.positions.iter().map(|p| [p[0], 0.0, 0.0, 1.0]).collect());
        let (ids, count) = triangle_components(&m);
        assert_eq!(count, 3);
        assert_eq!(ids[0], 0);
        assert_eq!(ids[small.triangles.len()], 1);
        // Area ratios: small/big ≈ 0.01, mid/big ≈ 0.25.
        let r = remove_floaters(&mut m, 0.05);
        assert_eq!((r.components, r.removed_components, r.removed_triangles), (3, 1, small.triangles.len()));
        assert_eq!(m.triangles.len(), big.triangles.len() + mid.triangles.len());
        assert_eq!(m.positions.len(), big.positions.len() + mid.positions.len());
        assert!(m.validate(std::path::Path::new("t")).is_ok());
        assert!(m.positions.iter().all(|p| p[0] < 2.0), "the far small sphere is gone");
        let c = m.colors.as_ref().unwrap();
        assert!(m.positions.iter().zip(c).all(|(p, c)| p[0] == c[0]), "colours follow their vertices");
        assert!((m.area() - big.area() - mid.area()).abs() < 1e-4);
        let r = remove_floaters(&mut m, 0.5);
        assert_eq!(r.removed_components, 1);
        assert!((m.area() - big.area()).abs() < 1e-4);
        assert!((m.volume() - big.volume()).abs() < 1e-4, "the kept piece keeps its winding");
        // Threshold 0 keeps everything; a single component is never removed.
        let mut all = merge(&[small.clone(), big.clone()]);
        assert_eq!(remove_floaters(&mut all, 0.0).removed_components, 0);
        assert_eq!(remove_floaters(&mut all, 1.0).removed_components, 1);
        assert_eq!(remove_floaters(&mut all, 1.0).removed_components, 0);
    }

    #[test]
    fn components_join_through_shared_vertices_in_any_order() {
        // A strip whose triangles link up only at the end: 0-1-2, 3-4-5, then 2-3-6 joins them.
        let mut m = Mesh {
            positions: (0..7).map(|i| [i as f32, (i % 2) as f32, 0.0]).collect(),
            triangles: vec![[0, 1, 2], [3, 4, 5], [2, 3, 6]],
            ..Default::default()
        };
        assert_eq!(triangle_components(&m).1, 1);
        m.triangles.push([6, 5, 4]);
        assert_eq!(triangle_components(&m), (vec![0, 0, 0, 0], 1));
    }
}
