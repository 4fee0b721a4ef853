//! Triangle meshes: the in-memory type every loader produces and every exporter consumes.
//!
//! # Formats
//! `Mesh::load` / `Mesh::save` dispatch by extension:
//! * `.gltf` (external or `data:` URI buffers and images) and `.glb` — the default scene's whole
//!   node graph is flattened with every node's transform applied (normals by the inverse
//!   transpose; mirrored nodes get their winding reversed); one `Material` per glTF material
//!   (base-colour factor and texture, metallic, roughness); `TEXCOORD_n` of the base-colour
//!   texture, `NORMAL`, `COLOR_0`. Primitives without normals get area-weighted smooth normals.
//! * `.obj` + `.mtl` — `Kd`, `d`, `map_Kd`, `Pm`, `Pr`; several materials via `usemtl`;
//!   quads and n-gons fanned; `v x y z r g b` vertex colours.
//! * `.ply` — ascii, binary little and big endian; vertex normals, colours (uchar or float),
//!   uvs (`s t`, `u v` or `texture_u texture_v`); faces as lists, polygons fanned.
//!
//! Writers: GLB (metallic-roughness material, base-colour texture embedded as PNG or `COLOR_0`
//! vertex colours), OBJ + MTL + PNG, binary little-endian PLY. Every file is written atomically
//! (`io::write_atomic`).
//!
//! # Conventions
//! * **Axes.** A `Mesh` keeps the coordinates of its file: loaders and writers never rotate.
//!   glTF is Y-up by specification and OBJ/PLY files are usually Y-up as well (DiMeR's own OBJ
//!   export is Y-up with the azimuth-0 camera on −Z). DiMeR's triplane and camera-embedding
//!   frame is **Z-up** (docs/architecture.md §2.6); convert explicitly with
//!   `to_triplane_frame` (file/OBJ frame → triplane: (x, y, z) ↦ (−z, x, y)) and
//!   `from_triplane_frame` (its inverse). Both are reflections, so they also reverse the winding.
//! * **UVs** follow OBJ: v = 0 is the *bottom* row of the texture. glTF's v (0 at the top) is
//!   flipped on load and on save.
//! * **Colours.** `Material::base_color` and `Mesh::colors` are linear. glTF `COLOR_0` is linear by
//!   specification and is taken as is. PLY and OBJ vertex colours are display (sRGB-encoded)
//!   values, as MeshLab, trimesh and DiMeR's uint8 vertex colours write them: they are decoded
//!   to linear on load and encoded back on save. Textures stay sRGB-encoded in memory; sampling
//!   (`base_color_at`) decodes them.
//! * **Missing textures and MTL files** are errors naming the missing file, unless
//!   `LoadOptions::lenient` is set: then the material loses its texture and a warning is returned.

pub mod atlas;
pub mod components;
pub mod decimate;
pub mod gltf;
pub mod mtl;
pub mod obj;
pub mod ply;
pub mod texture;

use crate::{Error, Result};
use std::path::Path;

/// A decoded texture: 8-bit RGBA, row 0 at the top, values as stored (sRGB-encoded for colour).
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub rgba8: Vec<u8>,
}

/// A metallic-roughness material (glTF's model; OBJ's `Kd`/`map_Kd` map to base colour).
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    /// Linear RGBA factor, multiplied with the texture.
    pub base_color: [f32; 4],
    pub base_color_texture: Option<Texture>,
    pub metallic: f32,
    pub roughness: f32,
    /// glTF's `metallicRoughnessTexture`: linear values, G = roughness, B = metallic (R and A
    /// unused), multiplied by `roughness` and `metallic`.
    pub metallic_roughness_texture: Option<Texture>,
}

impl Default for Material {
    fn default() -> Self {
        Material {
            name: "default".into(),
            base_color: [1.0; 4],
            base_color_texture: None,
            metallic: 0.0,
            roughness: 1.0,
            metallic_roughness_texture: None,
        }
    }
}

/// An indexed triangle mesh. Optional attributes, when present, have one entry per position.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Linear RGBA vertex colours.
    pub colors: Option<Vec<[f32; 4]>>,
    pub materials: Vec<Material>,
    /// Material index per triangle; empty means material 0 (or none) everywhere.
    pub triangle_material: Vec<u32>,
}

impl Mesh {
    /// Loads a mesh by extension (`.obj`, `.gltf`, `.glb`, `.ply`), strictly: a missing texture
    /// or MTL file is an error. Warnings (skipped point/line primitives, unknown materials...) go
    /// to stderr; use `load_with` to get them instead.
    pub fn load(path: impl AsRef<Path>) -> Result<Mesh> {
        let (mesh, warnings) = Mesh::load_with(path, &LoadOptions::default())?;
        for w in warnings {
            eprintln!("warning: {w}");
        }
        Ok(mesh)
    }

    /// Loads a mesh by extension with options; returns the mesh and the warnings, each naming
    /// its file. The mesh is validated (`validate`).
    pub fn load_with(path: impl AsRef<Path>, opts: &LoadOptions) -> Result<(Mesh, Vec<String>)> {
        let path = path.as_ref();
        let mut warnings = Vec::new();
        let mesh = match ext_of(path).as_str() {
            "obj" => obj::load_with(path, opts, &mut warnings)?,
            "gltf" | "glb" => gltf::load(path, opts, &mut warnings)?,
            "ply" => ply::load(path)?,
            ext => return Err(Error::format(path, format!("unsupported mesh format `.{ext}`"))),
        };
        if mesh.triangles.is_empty() {
            return Err(Error::format(path, "no triangles"));
        }
        mesh.validate(path)?;
        Ok((mesh, warnings))
    }

    /// Saves by extension: `.glb`, `.obj` (with `.mtl` and one PNG per textured material beside
    /// it), `.ply` (binary little endian). Each file is written atomically.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate(path)?;
        match ext_of(path).as_str() {
            "glb" => gltf::save_glb(self, path),
            "obj" => obj::save(self, path),
            "ply" => ply::save(self, path),
            ext => Err(Error::format(path, format!("cannot write mesh format `.{ext}` (use .glb, .obj or .ply)"))),
        }
    }

    /// Material index of triangle `tri` (0 when the mesh has no per-triangle ids).
    pub fn material_of(&self, tri: usize) -> usize {
        self.triangle_material.get(tri).map_or(0, |&m| m as usize)
    }

    /// Linear RGBA base colour at barycentric coordinates `bary` (weights of the triangle's
    /// corners 0, 1, 2) of triangle `tri`: material factor × bilinear texture sample (texels
    /// decoded sRGB → linear before filtering, see `texture`) × interpolated vertex colour.
    /// Missing parts count as 1. Panics if `tri` is out of range.
    pub fn base_color_at(&self, tri: usize, bary: [f32; 3]) -> [f32; 4] {
        let t = self.triangles[tri];
        let mut c = [1.0f32; 4];
        if let Some(mat) = self.materials.get(self.material_of(tri)) {
            c = mat.base_color;
            if let (Some(tex), Some(uvs)) = (&mat.base_color_texture, &self.uvs) {
                let mut uv = [0.0f32; 2];
                for k in 0..3 {
                    let q = uvs[t[k] as usize];
                    uv[0] += bary[k] * q[0];
                    uv[1] += bary[k] * q[1];
                }
                let s = tex.sample_linear(uv);
                for k in 0..4 {
                    c[k] *= s[k];
                }
            }
        }
        if let Some(cols) = &self.colors {
            for ch in 0..4 {
                c[ch] *= (0..3).map(|k| bary[k] * cols[t[k] as usize][ch]).sum::<f32>();
            }
        }
        c
    }

    /// (metallic, roughness) at barycentric coordinates `bary` of triangle `tri`: the material's
    /// factors × the bilinear sample of its metallic-roughness texture (B, G; linear, not
    /// decoded), when it has one and the mesh has UVs. (0, 1) without a material. Panics if
    /// `tri` is out of range.
    pub fn metallic_roughness_at(&self, tri: usize, bary: [f32; 3]) -> [f32; 2] {
        let Some(mat) = self.materials.get(self.material_of(tri)) else { return [0.0, 1.0] };
        let mut mr = [mat.metallic, mat.roughness];
        if let (Some(tex), Some(uvs)) = (&mat.metallic_roughness_texture, &self.uvs) {
            let t = self.triangles[tri];
            let uv = [0, 1].map(|c| (0..3).map(|k| bary[k] * uvs[t[k] as usize][c]).sum::<f32>());
            let s = tex.sample_raw(uv);
            mr[0] *= s[2];
            mr[1] *= s[1];
        }
        mr
    }

    /// Area-weighted smooth vertex normals from the geometry (unit length; [0,0,1] where a vertex
    /// only touches degenerate triangles).
    pub fn compute_normals(&self) -> Vec<[f32; 3]> {
        smooth_normals(&self.positions, &self.triangles)
    }

    /// Checks indices, attribute lengths and finiteness; the error names `path`.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let n = self.positions.len();
        let bad = |msg: String| Err(Error::format(path, msg));

        if let Some((i, p)) = self.positions.iter().enumerate().find(|(_, p)| p.iter().any(|c| !c.is_finite())) {
            return bad(format!("vertex {i} is not finite: {p:?}"));
        }
        if let Some((i, t)) = self.triangles.iter().enumerate().find(|(_, t)| t.iter().any(|&v| v as usize >= n)) {
            return bad(format!("triangle {i} {t:?} indexes past the {n} vertices"));
        }
        for (name, len) in [
            ("normals", self.normals.as_ref().map(|v| v.len())),
            ("uvs", self.uvs.as_ref().map(|v| v.len())),
            ("colors", self.colors.as_ref().map(|v| v.len())),
        ] {
            if let Some(len) = len {
                if len != n {
                    return bad(format!("{len} {name} for {n} vertices"));
                }
            }
        }
        if !self.triangle_material.is_empty() {
            if self.triangle_material.len() != self.triangles.len() {
                return bad(format!(
                    "{} material ids for {} triangles",
                    self.triangle_material.len(),
                    self.triangles.len()
                ));
            }
            if let Some(&m) = self.triangle_material.iter().find(|&&m| m as usize >= self.materials.len().max(1)) {
                return bad(format!("material index {m} past the {} materials", self.materials.len()));
            }
        }
        Ok(())
    }

    /// Axis-aligned bounds (min, max); `None` for a mesh without vertices.
    pub fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let mut it = self.positions.iter();
        let first = *it.next()?;
        Some(it.fold((first, first), |(mut lo, mut hi), p| {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
            (lo, hi)
        }))
    }

    /// DiMeR's normalisation: AABB centre to the origin, longest side spanning [-1, 1]
    /// (`utils/obj.py::normalize_mesh`). Returns (centre, scale) so it can be undone:
    /// p' = (p − centre)·scale.
    pub fn normalize(&mut self) -> ([f32; 3], f32) {
        let Some((lo, hi)) = self.bounds() else { return ([0.0; 3], 1.0) };
        let c = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5, (lo[2] + hi[2]) * 0.5];
        let ext = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max);
        let s = if ext > 0.0 { 2.0 / ext } else { 1.0 };
        for p in &mut self.positions {
            for k in 0..3 {
                p[k] = (p[k] - c[k]) * s;
            }
        }
        (c, s)
    }

    /// An icosphere: the icosahedron subdivided `levels` times (20·4^levels triangles), vertices
    /// projected onto the sphere of radius `r` around `centre`, outward winding. For analytic
    /// tests and benchmarks.
    pub fn icosphere(levels: u32, r: f32, centre: [f32; 3]) -> Mesh {
        let t = (1.0 + 5f32.sqrt()) / 2.0;
        let mut pos: Vec<[f32; 3]> = vec![
            [-1., t, 0.],
            [1., t, 0.],
            [-1., -t, 0.],
            [1., -t, 0.],
            [0., -1., t],
            [0., 1., t],
            [0., -1., -t],
            [0., 1., -t],
            [t, 0., -1.],
            [t, 0., 1.],
            [-t, 0., -1.],
            [-t, 0., 1.],
        ];
        let mut tris: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        let unit = |p: [f32; 3]| {
            let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            p.map(|x| x / l)
        };
        for p in &mut pos {
            *p = unit(*p);
        }
        for _ in 0..levels {
            let mut mid = std::collections::HashMap::new();
            let mut next = Vec::new();
            for [a, b, c] in tris {
                let mut m = |i: u32, j: u32| {
                    *mid.entry((i.min(j), i.max(j))).or_insert_with(|| {
                        let (p, q) = (pos[i as usize], pos[j as usize]);
                        pos.push(unit([p[0] + q[0], p[1] + q[1], p[2] + q[2]]));
                        pos.len() as u32 - 1
                    })
                };
                let (ab, bc, ca) = (m(a, b), m(b, c), m(c, a));
                next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            tris = next;
        }
        let positions = pos.iter().map(|p| [0, 1, 2].map(|k| p[k] * r + centre[k])).collect();
        Mesh { positions, triangles: tris, ..Default::default() }
    }

    /// Flips every triangle's orientation.
    pub fn reverse_winding(&mut self) {
        for t in &mut self.triangles {
            t.swap(1, 2);
        }
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize].map(|x| x as f64));
                let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let x = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
                0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
            })
            .sum()
    }

    /// Signed volume (positive for a closed, outward-oriented mesh).
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize].map(|x| x as f64));
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                    + a[2] * (b[0] * c[1] - b[1] * c[0]))
                    / 6.0
            })
            .sum()
    }

    /// DiMeR's exported OBJ frame (Y-up, the azimuth-0 camera on −Z) → triplane frame (Z-up).
    /// Inverse of `from_triplane_frame`: (y_t, z_t, −x_t) → (x_t, y_t, z_t).
    pub fn to_triplane_frame(&mut self) {
        self.reverse_winding();
        for p in &mut self.positions {
            *p = [-p[2], p[0], p[1]];
        }
        if let Some(n) = &mut self.normals {
            for p in n {
                *p = [-p[2], p[0], p[1]];
            }
        }
    }

    /// Triplane frame (Z-up) → DiMeR's exported OBJ frame: (x, y, z) ↦ (y, z, −x) (§2.6). The map
    /// is a reflection (determinant −1), so faces are reversed to stay outward, as `save_obj` does.
    pub fn from_triplane_frame(&mut self) {
        self.reverse_winding();
        for p in &mut self.positions {
            *p = [p[1], p[2], -p[0]];
        }
        if let Some(n) = &mut self.normals {
            for p in n {
                *p = [p[1], p[2], -p[0]];
            }
        }
    }
}

/// Options for `Mesh::load_with`.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Missing or undecodable texture files and missing MTL files become warnings (the material
    /// is kept, untextured) instead of errors.
    pub lenient: bool,
}

fn ext_of(path: &Path) -> String {
    path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default()
}

/// Area-weighted smooth normals of `tris` over `pos`.
pub(crate) fn smooth_normals(pos: &[[f32; 3]], tris: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut acc = vec![[0.0f64; 3]; pos.len()];
    for t in tris {
        if t.iter().any(|&i| i as usize >= pos.len()) {
            continue;
        }
        let [a, b, c] = t.map(|i| pos[i as usize].map(|x| x as f64));
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        for &i in t {
            for k in 0..3 {
                acc[i as usize][k] += n[k];
            }
        }
    }
    acc.into_iter()
        .map(|n| {
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if l > 0.0 && l.is_finite() {
                [(n[0] / l) as f32, (n[1] / l) as f32, (n[2] / l) as f32]
            } else {
                [0.0, 0.0, 1.0]
            }
        })
        .collect()
}
