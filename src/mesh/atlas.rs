//! A UV atlas of our own (no unwrapping crate builds here without a C++ toolchain fuss) and the
//! texel rasteriser and seam dilation used to bake textures into it.
//!
//! **Charts.** Each triangle is given the axis its normal points along most (±X, ±Y, ±Z: six
//! classes); triangles of one class that share an edge form a chart (union-find over edges).
//! A chart is projected orthographically onto the plane of its axis (u, v = the other two axes
//! in right-handed order, u mirrored for the negative axes so no chart is mirrored). Every
//! normal of a chart is within 54.7° of its axis, so the projection never folds a triangle and
//! stretches lengths by at most 1/cos 54.7° = √3 (mean far less on smooth surfaces). A chart can
//! still overlap itself in projection (a spiral ramp); such texels are shared by two surface
//! points, which this simple method does not detect.
//!
//! **Packing.** Charts are scaled by one texel density (texels per unit, the same everywhere, so
//! texture detail is uniform over the surface), each gets its bounding rectangle plus a `gutter`
//! of texels on every side, and the rectangles are shelf-packed (tallest first, rows left to
//! right) into the `res`² atlas; the density is the largest that fits (bisection).
//!
//! **Seams.** Vertices are split where charts meet (one copy per chart), so the result has more
//! vertices than the input but the same triangles in the same order. Texels outside every
//! triangle are filled by [`dilate`], which pushes colours outward from covered texels into the
//! gutters, so bilinear filtering and the first mip levels never read the background.
//!
//! UVs follow `Mesh`'s (OBJ) convention: v = 0 at the bottom; texel row 0 is the top.

use super::{Mesh, Texture};
use crate::{Error, Result};
use glam::Vec3;

/// `mesh` with its vertices split along chart borders and UVs into a `res`² atlas (any UVs,
/// normals are carried over per vertex; colours too). Returns the mesh and its chart count.
pub fn unwrap(mesh: &Mesh, res: u32, gutter: u32) -> Result<(Mesh, usize)> {
    if res < 16 {
        return Err(Error::invalid("atlas", format!("atlas size {res} is below 16 texels")));
    }
    let tris = &mesh.triangles;
    let pos: Vec<Vec3> = mesh.positions.iter().map(|p| Vec3::from_array(*p)).collect();
    if tris.is_empty() {
        return Err(Error::invalid("atlas", "a mesh without triangles has no atlas"));
    }
    // Classes: 2·axis + (normal negative along it).
    let class: Vec<u8> = tris
        .iter()
        .map(|t| {
            let n = (pos[t[1] as usize] - pos[t[0] as usize]).cross(pos[t[2] as usize] - pos[t[0] as usize]);
            let a = n.abs();
            let k = if a.x >= a.y && a.x >= a.z {
                0
            } else if a.y >= a.z {
                1
            } else {
                2
            };
            (2 * k + usize::from(n[k] < 0.0)) as u8
        })
        .collect();
    // Union-find over edges shared by triangles of one class.
    let mut parent: Vec<u32> = (0..tris.len() as u32).collect();
    fn find(p: &mut [u32], mut i: u32) -> u32 {
        while p[i as usize] != i {
            p[i as usize] = p[p[i as usize] as usize];
            i = p[i as usize];
        }
        i
    }
    let mut edges: std::collections::HashMap<(u32, u32), u32> = std::collections::HashMap::new();
    for (f, t) in tris.iter().enumerate() {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            let key = (a.min(b), a.max(b));
            match edges.get(&key) {
                Some(&g) if class[g as usize] == class[f] => {
                    let (ra, rb) = (find(&mut parent, g), find(&mut parent, f as u32));
                    parent[ra.max(rb) as usize] = ra.min(rb);
                }
                Some(_) => {}
                None => {
                    edges.insert(key, f as u32);
                }
            }
        }
    }
    let mut chart_of = vec![u32::MAX; tris.len()];
    let mut roots: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for f in 0..tris.len() {
        let r = find(&mut parent, f as u32);
        let n = roots.len() as u32;
        chart_of[f] = *roots.entry(r).or_insert(n);
    }
    let charts = roots.len();
    // Split vertices per chart and project.
    let mut remap: std::collections::HashMap<(u32, u32), u32> = std::collections::HashMap::new();
    let mut src: Vec<u32> = Vec::new();
    let mut plane: Vec<[f32; 2]> = Vec::new();
    let mut vchart: Vec<u32> = Vec::new();
    let mut out_tris = Vec::with_capacity(tris.len());
    for (f, t) in tris.iter().enumerate() {
        let c = chart_of[f];
        let cls = class[f];
        let mut nt = [0u32; 3];
        for (k, &v) in t.iter().enumerate() {
            nt[k] = *remap.entry((c, v)).or_insert_with(|| {
                let p = pos[v as usize];
                let (u, w) = match cls / 2 {
                    0 => (p.y, p.z),
                    1 => (p.z, p.x),
                    _ => (p.x, p.y),
                };
                let u = if cls % 2 == 1 { -u } else { u };
                src.push(v);
                plane.push([u, w]);
                vchart.push(c);
                (src.len() - 1) as u32
            });
        }
        out_tris.push(nt);
    }
    // Chart boxes in plane units.
    let mut lo = vec![[f32::MAX; 2]; charts];
    let mut hi = vec![[f32::MIN; 2]; charts];
    for (p, &c) in plane.iter().zip(&vchart) {
        for k in 0..2 {
            lo[c as usize][k] = lo[c as usize][k].min(p[k]);
            hi[c as usize][k] = hi[c as usize][k].max(p[k]);
        }
    }
    let size: Vec<[f32; 2]> = lo.iter().zip(&hi).map(|(l, h)| [h[0] - l[0], h[1] - l[1]]).collect();
    if size.iter().flatten().any(|s| !s.is_finite()) {
        return Err(Error::invalid("atlas", "the mesh has non-finite positions"));
    }
    let mut order: Vec<usize> = (0..charts).collect();
    order.sort_by(|&a, &b| size[b][1].total_cmp(&size[a][1]).then(a.cmp(&b)));
    let g = gutter as f32;
    let rect = |c: usize, d: f32| [(size[c][0] * d).ceil() + 1.0 + 2.0 * g, (size[c][1] * d).ceil() + 1.0 + 2.0 * g];
    // Shelf packing at density d: the corner of each chart's rectangle, or None when it overflows.
    let pack = |d: f32| -> Option<Vec<[f32; 2]>> {
        let r = res as f32;
        let mut at = vec![[0f32; 2]; charts];
        let (mut x, mut y, mut row_h) = (0f32, 0f32, 0f32);
        for &c in &order {
            let [w, h] = rect(c, d);
            if w > r {
                return None;
            }
            if x + w > r {
                y += row_h;
                x = 0.0;
                row_h = 0.0;
            }
            if y + h > r {
                return None;
            }
            at[c] = [x, y];
            x += w;
            row_h = row_h.max(h);
        }
        Some(at)
    };
    let extent = size.iter().flatten().fold(0f32, |m, &s| m.max(s)).max(1e-12);
    let (mut d_lo, mut d_hi) = (0f32, res as f32 / extent);
    let mut best = pack(0.0).ok_or_else(|| {
        Error::invalid(
            "atlas",
            format!("{charts} charts with a {gutter}-texel gutter do not fit a {res}² atlas: raise the texture size"),
        )
    })?;
    for _ in 0..40 {
        let mid = 0.5 * (d_lo + d_hi);
        match pack(mid) {
            Some(at) => {
                best = at;
                d_lo = mid;
            }
            None => d_hi = mid,
        }
    }
    let d = d_lo;
    let r = res as f32;
    let uvs: Vec<[f32; 2]> = plane
        .iter()
        .zip(&vchart)
        .map(|(p, &c)| {
            let c = c as usize;
            let x = best[c][0] + g + 0.5 + (p[0] - lo[c][0]) * d;
            let y = best[c][1] + g + 0.5 + (hi[c][1] - p[1]) * d;
            [x / r, 1.0 - y / r]
        })
        .collect();
    let pick = |v: &Option<Vec<[f32; 3]>>| v.as_ref().map(|a| src.iter().map(|&i| a[i as usize]).collect());
    let out = Mesh {
        positions: src.iter().map(|&i| mesh.positions[i as usize]).collect(),
        triangles: out_tris,
        normals: pick(&mesh.normals),
        uvs: Some(uvs),
        colors: mesh.colors.as_ref().map(|a| src.iter().map(|&i| a[i as usize]).collect()),
        materials: mesh.materials.clone(),
        triangle_material: mesh.triangle_material.clone(),
    };
    Ok((out, charts))
}

/// The texels of a `res`² atlas whose centres lie in a triangle of `mesh` (which has UVs), with
/// the surface point there (barycentric in the triangle's positions): (row-major texel index,
/// point). A texel in several triangles appears once per triangle, the last one wins.
pub fn texel_points(mesh: &Mesh, res: u32) -> Result<Vec<(u32, [f32; 3])>> {
    let uvs = mesh.uvs.as_ref().ok_or_else(|| Error::invalid("atlas", "the mesh has no UVs"))?;
    let r = res as f32;
    let mut out = Vec::new();
    for t in &mesh.triangles {
        let q = t.map(|i| {
            let uv = uvs[i as usize];
            [uv[0] * r, (1.0 - uv[1]) * r]
        });
        let p = t.map(|i| Vec3::from_array(mesh.positions[i as usize]));
        let area = (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * (q[1][1] - q[0][1]);
        if area.abs() < 1e-12 {
            continue;
        }
        let x0 = q.iter().map(|v| v[0]).fold(f32::MAX, f32::min).floor().max(0.0) as u32;
        let x1 = (q.iter().map(|v| v[0]).fold(f32::MIN, f32::max).ceil() as u32).min(res);
        let y0 = q.iter().map(|v| v[1]).fold(f32::MAX, f32::min).floor().max(0.0) as u32;
        let y1 = (q.iter().map(|v| v[1]).fold(f32::MIN, f32::max).ceil() as u32).min(res);
        for y in y0..y1 {
            for x in x0..x1 {
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                let edge = |a: [f32; 2], b: [f32; 2]| (b[0] - a[0]) * (py - a[1]) - (px - a[0]) * (b[1] - a[1]);
                let w0 = edge(q[1], q[2]) / area;
                let w1 = edge(q[2], q[0]) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 >= -1e-4 && w1 >= -1e-4 && w2 >= -1e-4 {
                    let s = p[0] * w0 + p[1] * w1 + p[2] * w2;
                    out.push((y * res + x, s.to_array()));
                }
            }
        }
    }
    Ok(out)
}

/// Pushes values from covered texels outward: `passes` times, every uncovered texel with a
/// covered 8-neighbour takes their mean; then what is still uncovered takes the mean of all
/// covered texels (nothing reads the background, not even coarse mip levels). `data` holds
/// `channels` floats per texel of a `res`² image.
pub fn dilate(data: &mut [f32], covered: &mut [bool], res: u32, channels: usize, passes: u32) {
    let n = res as usize;
    for _ in 0..passes {
        let before = covered.to_vec();
        let mut any = false;
        for y in 0..n {
            for x in 0..n {
                let i = y * n + x;
                if before[i] {
                    continue;
                }
                let mut sum = vec![0f32; channels];
                let mut k = 0;
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx < 0 || yy < 0 || xx >= n as i64 || yy >= n as i64 {
                            continue;
                        }
                        let j = yy as usize * n + xx as usize;
                        if before[j] {
                            k += 1;
                            for c in 0..channels {
                                sum[c] += data[j * channels + c];
                            }
                        }
                    }
                }
                if k > 0 {
                    for c in 0..channels {
                        data[i * channels + c] = sum[c] / k as f32;
                    }
                    covered[i] = true;
                    any = true;
                }
            }
        }
        if !any {
            break;
        }
    }
    let cov = covered.iter().filter(|&&c| c).count();
    if cov == 0 {
        return;
    }
    let mut mean = vec![0f32; channels];
    for (i, _) in covered.iter().enumerate().filter(|(_, &c)| c) {
        for c in 0..channels {
            mean[c] += data[i * channels + c] / cov as f32;
        }
    }
    for (i, c) in covered.iter_mut().enumerate() {
        if !*c {
            data[i * channels..(i + 1) * channels].copy_from_slice(&mean);
            *c = true;
        }
    }
}

/// The gutter of a `res`² atlas: 2 texels, more for large textures (their coarse mip levels).
pub fn gutter(res: u32) -> u32 {
    (res / 256).max(2)
}

/// Unwraps `mesh` into a `res`² atlas ([`unwrap`]) and bakes `field` into it: `field` gets the
/// surface point of every covered texel ([`texel_points`]) and returns one colour each, stored
/// as given (sRGB-encoded values in [0, 1]) in 8 bits; the seams are dilated ([`dilate`]).
/// Returns the unwrapped mesh, the texture and the number of charts.
pub fn bake(
    mesh: &Mesh,
    res: u32,
    field: impl FnOnce(&[[f32; 3]]) -> Result<Vec<[f32; 3]>>,
) -> Result<(Mesh, Texture, usize)> {
    let (m, mut maps, charts) = bake_maps(mesh, res, |pts| Ok(vec![field(pts)?]))?;
    let tex = maps.pop().ok_or_else(|| Error::invalid("atlas", "no map baked"))?;
    Ok((m, tex, charts))
}

/// [`bake`] for several maps in one atlas (base colour and metallic-roughness): `field` returns
/// one list of values per map, each a value per texel point, stored as given in 8 bits (RGB,
/// alpha 255); every map is dilated the same way, so all are filled on the same texels.
pub fn bake_maps(
    mesh: &Mesh,
    res: u32,
    field: impl FnOnce(&[[f32; 3]]) -> Result<Vec<Vec<[f32; 3]>>>,
) -> Result<(Mesh, Vec<Texture>, usize)> {
    let g = gutter(res);
    let (m, charts) = unwrap(mesh, res, g)?;
    let texels = texel_points(&m, res)?;
    let points: Vec<[f32; 3]> = texels.iter().map(|(_, p)| *p).collect();
    let maps = field(&points)?;
    let mut out = Vec::with_capacity(maps.len());
    for (k, values) in maps.iter().enumerate() {
        if values.len() != points.len() {
            return Err(Error::invalid(
                "atlas",
                format!("map {k}: {} values for {} texels", values.len(), points.len()),
            ));
        }
        out.push(fill_map(&texels, values, res, g));
    }
    Ok((m, out, charts))
}

/// One `res`² RGBA8 texture: `values` at their texels (the last one wins where triangles share
/// a texel), dilated over the gutters (`2·gutter + 2` passes) and the rest.
fn fill_map(texels: &[(u32, [f32; 3])], values: &[[f32; 3]], res: u32, gutter: u32) -> Texture {
    let n = (res * res) as usize;
    let mut data = vec![0f32; 3 * n];
    let mut covered = vec![false; n];
    for ((i, _), c) in texels.iter().zip(values) {
        let i = *i as usize;
        data[3 * i..3 * i + 3].copy_from_slice(c);
        covered[i] = true;
    }
    dilate(&mut data, &mut covered, res, 3, 2 * gutter + 2);
    let mut rgba8 = Vec::with_capacity(4 * n);
    for c in data.chunks_exact(3) {
        rgba8.extend(c.iter().map(|&x| crate::io::image::to_u8(x)));
        rgba8.push(255);
    }
    Texture { width: res, height: res, rgba8 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit cube as 12 triangles, outward.
    fn cube() -> Mesh {
        let p: Vec<[f32; 3]> =
            (0..8).map(|i| [(i & 1) as f32 - 0.5, ((i >> 1) & 1) as f32 - 0.5, ((i >> 2) & 1) as f32 - 0.5]).collect();
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        Mesh { positions: p, triangles, ..Default::default() }
    }

    #[test]
    fn a_cube_unwraps_into_six_disjoint_square_charts() {
        let (m, charts) = unwrap(&cube(), 64, 2).unwrap();
        assert_eq!(charts, 6);
        assert_eq!(m.positions.len(), 24, "4 vertices per face after the split");
        assert_eq!(m.triangles.len(), 12);
        // Each texel is covered by at most one chart, and the charts cover a good part.
        let texels = texel_points(&m, 64).unwrap();
        let mut owner = vec![None; 64 * 64];
        for (k, t) in m.triangles.iter().enumerate() {
            let one = Mesh { triangles: vec![*t], ..m.clone() };
            for (i, _) in texel_points(&one, 64).unwrap() {
                let chart = k / 2;
                assert!(owner[i as usize].is_none_or(|c| c == chart), "texel {i} in two charts");
                owner[i as usize] = Some(chart);
            }
        }
        let covered = owner.iter().filter(|o| o.is_some()).count();
        assert!(covered > 64 * 64 / 4, "only {covered} texels used");
        // The surface point of a texel is on the cube and on the face of its chart.
        for (_, p) in texels {
            let m = p.iter().fold(0f32, |a, x| a.max(x.abs()));
            assert!((m - 0.5).abs() < 1e-5, "{p:?} is not on the cube");
        }
    }

    #[test]
    fn a_baked_linear_field_reads_back_at_the_surface() {
        let field = |p: [f32; 3]| p.map(|x| x + 0.5);
        let (m, tex, _) = bake(&cube(), 128, |pts| Ok(pts.iter().map(|p| field(*p)).collect())).unwrap();
        let uvs = m.uvs.as_ref().unwrap();
        let mut worst = 0f32;
        for t in &m.triangles {
            // Points inside each triangle, and its corners (on the chart border: dilated texels).
            for w in [[1.0 / 3.0; 3], [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.98, 0.01, 0.01]] {
                let p: [f32; 3] = std::array::from_fn(|k| (0..3).map(|j| w[j] * m.positions[t[j] as usize][k]).sum());
                let uv: [f32; 2] = std::array::from_fn(|k| (0..3).map(|j| w[j] * uvs[t[j] as usize][k]).sum());
                let got = tex.sample_linear(uv);
                let want = field(p).map(crate::io::image::srgb_to_linear);
                for k in 0..3 {
                    worst = worst.max((got[k] - want[k]).abs());
                }
            }
        }
        // 8-bit storage and the bilinear footprint of a 1/√(texels per face) field.
        assert!(worst < 0.03, "baked field off by {worst}");
    }

    #[test]
    fn dilation_fills_every_texel_from_its_covered_neighbours() {
        let mut data = vec![0f32; 16];
        let mut covered = vec![false; 16];
        data[5] = 2.0;
        covered[5] = true;
        dilate(&mut data, &mut covered, 4, 1, 1);
        assert!(covered.iter().all(|&c| c));
        assert_eq!(data[0], 2.0, "a neighbour of the covered texel");
        assert_eq!(data[15], 2.0, "filled with the mean");
        let mut bad = vec![true; 4];
        let mut d = vec![1.0, 2.0, 3.0, 4.0];
        dilate(&mut d, &mut bad, 2, 1, 3);
        assert_eq!(d, [1.0, 2.0, 3.0, 4.0], "covered texels are kept");
    }
}
