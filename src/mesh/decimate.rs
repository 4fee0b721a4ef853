//! Decimation to a triangle budget: meshoptimizer's quadric-error edge collapse (the `meshopt`
//! crate, `simplify_with_attributes_and_locks`), which keeps the topology (a closed manifold
//! stays closed and manifold) and never collapses across attribute seams (vertices split for
//! UVs or normals stay split). Normals, UVs and colours are carried: the collapses keep a
//! subset of the input's vertices, so every attribute of a kept vertex is the input's, and the
//! attributes weigh in the collapse error so colour and UV detail is kept where it matters.
//!
//! Several materials: each material's triangles are decimated on their own, with the borders
//! between materials locked, so the parts still meet vertex for vertex and every output
//! triangle keeps its material; the budget is shared out by triangle count.
//!
//! The budget is a hard limit: when the topology-preserving collapse stalls above it (many
//! small components, locked borders), the rest is done by meshoptimizer's "sloppy" vertex
//! clustering, which reaches any budget but may join or open components; the report says so.

use super::Mesh;
use crate::{Error, Result};
use meshopt::{SimplifyOptions, VertexDataAdapter};

/// What [`decimate`] did.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DecimateReport {
    pub max_triangles: usize,
    pub triangles_before: usize,
    pub triangles_after: usize,
    pub vertices_before: usize,
    pub vertices_after: usize,
    /// meshoptimizer's error estimate, relative to the mesh's extent (0 when nothing was done).
    pub relative_error: f32,
    /// The topology-preserving collapse stalled above the budget and vertex clustering finished
    /// the job (components may have merged or opened).
    pub sloppy: bool,
}

/// Attribute weights in the collapse error, relative to position error in units of the mesh's
/// extent (meshoptimizer's convention): normals a little below positions, UVs and colours at
/// par (a colour step of 1 costs as much as a shift by the whole extent).
const NORMAL_WEIGHT: f32 = 0.5;
const UV_WEIGHT: f32 = 1.0;
const COLOR_WEIGHT: f32 = 1.0;

/// `mesh` with at most `max_triangles` triangles (a copy when it has no more). Vertices the
/// collapses remove are dropped; the others keep their attributes. `max_triangles` 0 is an
/// error.
pub fn decimate(mesh: &Mesh, max_triangles: usize) -> Result<(Mesh, DecimateReport)> {
    if max_triangles == 0 {
        return Err(Error::invalid("decimate", "a triangle budget of 0 leaves no mesh"));
    }
    mesh.validate(std::path::Path::new("<decimate input>"))?;
    let mut report = DecimateReport {
        max_triangles,
        triangles_before: mesh.triangles.len(),
        triangles_after: mesh.triangles.len(),
        vertices_before: mesh.positions.len(),
        vertices_after: mesh.positions.len(),
        relative_error: 0.0,
        sloppy: false,
    };
    if mesh.triangles.len() <= max_triangles {
        return Ok((mesh.clone(), report));
    }
    let attrs = attributes(mesh);
    let groups = material_groups(mesh);
    let several = groups.len() > 1;
    let mut tris: Vec<[u32; 3]> = Vec::with_capacity(max_triangles);
    let mut tri_mat: Vec<u32> = Vec::new();
    let budgets = share_budget(&groups, max_triangles);
    for ((mat, indices), budget) in groups.iter().zip(budgets) {
        let (kept, err, sloppy) = simplify_group(mesh, &attrs, indices, budget, several)?;
        report.relative_error = report.relative_error.max(err);
        report.sloppy |= sloppy;
        for t in kept.chunks_exact(3) {
            tris.push([t[0], t[1], t[2]]);
            if several {
                tri_mat.push(*mat);
            }
        }
    }
    let out = compact(mesh, &tris, tri_mat);
    report.triangles_after = out.triangles.len();
    report.vertices_after = out.positions.len();
    Ok((out, report))
}

/// The vertex attributes meshoptimizer weighs, interleaved per vertex, and their weights.
struct Attributes {
    data: Vec<f32>,
    weights: Vec<f32>,
}

fn attributes(mesh: &Mesh) -> Attributes {
    let mut weights = Vec::new();
    if mesh.normals.is_some() {
        weights.extend([NORMAL_WEIGHT; 3]);
    }
    if mesh.uvs.is_some() {
        weights.extend([UV_WEIGHT; 2]);
    }
    if mesh.colors.is_some() {
        weights.extend([COLOR_WEIGHT; 4]);
    }
    let mut data = Vec::with_capacity(weights.len() * mesh.positions.len());
    for i in 0..mesh.positions.len() {
        if let Some(n) = &mesh.normals {
            data.extend(n[i]);
        }
        if let Some(uv) = &mesh.uvs {
            data.extend(uv[i]);
        }
        if let Some(c) = &mesh.colors {
            data.extend(c[i]);
        }
    }
    Attributes { data, weights }
}

/// The flat index lists of each material's triangles, by material id (one group, id 0, for a
/// mesh without per-triangle materials).
fn material_groups(mesh: &Mesh) -> Vec<(u32, Vec<u32>)> {
    let mut groups: std::collections::BTreeMap<u32, Vec<u32>> = std::collections::BTreeMap::new();
    for (f, t) in mesh.triangles.iter().enumerate() {
        groups.entry(mesh.material_of(f) as u32).or_default().extend(t);
    }
    groups.into_iter().collect()
}

/// Each group's share of `max` triangles in proportion to its triangle count, by largest
/// remainder: the shares sum to `max` and none exceeds its group. A group far smaller than
/// `max / groups` may get 0 (and vanish) when `max` is below the number of groups.
fn share_budget(groups: &[(u32, Vec<u32>)], max: usize) -> Vec<usize> {
    let sizes: Vec<usize> = groups.iter().map(|(_, g)| g.len() / 3).collect();
    let total: usize = sizes.iter().sum();
    let mut shares: Vec<usize> = sizes.iter().map(|&n| n * max / total).collect();
    let mut order: Vec<usize> = (0..groups.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(sizes[i] * max % total), i));
    let left = max - shares.iter().sum::<usize>();
    let room: Vec<usize> = order.into_iter().filter(|&i| shares[i] < sizes[i]).take(left).collect();
    for i in room {
        shares[i] += 1;
    }
    shares
}

/// Decimates one group's flat index list to at most `budget` triangles: the collapse, then, if
/// that stalls above the budget, vertex clustering. Returns the indices, the relative error and
/// whether clustering was needed.
fn simplify_group(
    mesh: &Mesh,
    attrs: &Attributes,
    indices: &[u32],
    budget: usize,
    part: bool,
) -> Result<(Vec<u32>, f32, bool)> {
    if indices.len() / 3 <= budget {
        return Ok((indices.to_vec(), 0.0, false));
    }
    if budget == 0 {
        return Ok((Vec::new(), 0.0, false));
    }
    let bytes: &[u8] = bytemuck::cast_slice(&mesh.positions);
    let adapter = VertexDataAdapter::new(bytes, 12, 0)
        .map_err(|e| Error::invalid("decimate", format!("meshoptimizer vertex adapter: {e}")))?;
    let locks = vec![false; mesh.positions.len()];
    // A part of the mesh: its borders with the other parts stay put, and `Sparse` keeps the
    // cost proportional to the part.
    let options = if part { SimplifyOptions::Sparse | SimplifyOptions::LockBorder } else { SimplifyOptions::None };
    let target = 3 * budget;
    // A relative error of 1 (the whole extent) never stops the collapse before the budget.
    let mut err = 0f32;
    let mut kept = if attrs.weights.is_empty() {
        meshopt::simplify_with_locks(indices, &adapter, &locks, target, 1.0, options, Some(&mut err))
    } else {
        meshopt::simplify_with_attributes_and_locks(
            indices,
            &adapter,
            &attrs.data,
            &attrs.weights,
            4 * attrs.weights.len(),
            &locks,
            target,
            1.0,
            options,
            Some(&mut err),
        )
    };
    let mut sloppy = false;
    if kept.len() > target {
        let mut e2 = 0f32;
        kept = meshopt::simplify_sloppy(&kept, &adapter, target, 1.0, Some(&mut e2));
        err = err.max(e2);
        sloppy = true;
    }
    if kept.len() > target {
        return Err(Error::invalid(
            "decimate",
            format!("could not reduce {} triangles to {budget} (got {})", indices.len() / 3, kept.len() / 3),
        ));
    }
    Ok((kept, err, sloppy))
}

/// `mesh` restricted to `tris` (indices into its vertices), unused vertices dropped, the order
/// of the kept vertices preserved.
fn compact(mesh: &Mesh, tris: &[[u32; 3]], triangle_material: Vec<u32>) -> Mesh {
    let mut remap = vec![u32::MAX; mesh.positions.len()];
    let mut used: Vec<u32> = tris.iter().flatten().copied().collect();
    used.sort_unstable();
    used.dedup();
    for (new, &old) in used.iter().enumerate() {
        remap[old as usize] = new as u32;
    }
    let pick = |a: &[[f32; 3]]| used.iter().map(|&i| a[i as usize]).collect::<Vec<_>>();
    Mesh {
        positions: pick(&mesh.positions),
        triangles: tris.iter().map(|t| t.map(|v| remap[v as usize])).collect(),
        normals: mesh.normals.as_deref().map(pick),
        uvs: mesh.uvs.as_ref().map(|a| used.iter().map(|&i| a[i as usize]).collect()),
        colors: mesh.colors.as_ref().map(|a| used.iter().map(|&i| a[i as usize]).collect()),
        materials: mesh.materials.clone(),
        triangle_material,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_are_shared_by_size_and_sum_to_the_budget() {
        let groups = vec![(0, vec![0; 3 * 300]), (1, vec![0; 3 * 100]), (2, vec![0; 3 * 2])];
        let s = share_budget(&groups, 101);
        assert_eq!(s.iter().sum::<usize>(), 101);
        assert!(s[0] > s[1], "{s:?}");
        assert!(s.iter().zip(&groups).all(|(&b, (_, g))| b <= g.len() / 3), "{s:?}");
    }

    #[test]
    fn a_two_material_sphere_keeps_its_materials_and_meets_at_the_border() {
        let mut m = Mesh::icosphere(4, 1.0, [0.0; 3]);
        m.materials = vec![Default::default(), super::super::Material { name: "b".into(), ..Default::default() }];
        m.triangle_material = m
            .triangles
            .iter()
            .map(|t| u32::from(t.iter().map(|&v| m.positions[v as usize][2]).sum::<f32>() > 0.0))
            .collect();
        let (d, r) = decimate(&m, 800).unwrap();
        assert!(d.triangles.len() <= 800 && d.triangles.len() > 400, "{r:?}");
        assert_eq!(d.triangle_material.len(), d.triangles.len());
        assert!(d.triangle_material.contains(&0) && d.triangle_material.contains(&1));
        // Closed: every edge has exactly two triangles (the parts share their border vertices).
        let mut edges = std::collections::HashMap::new();
        for t in &d.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
        assert!(edges.values().all(|&c| c == 2), "an edge without its two triangles");
    }

    #[test]
    fn a_zero_budget_is_an_error() {
        assert!(decimate(&Mesh::icosphere(1, 1.0, [0.0; 3]), 0).is_err());
    }
}
