//! Triangle meshes: the in-memory type every loader produces and every exporter consumes.
//!
//! Frames: files are usually Y-up; DiMeR's triplane frame is Z-up (see
//! ../shared/design/dimer-architecture.md §2.6). A `Mesh` keeps the coordinates of its file;
//! conversions are explicit (`to_triplane_frame`, `from_triplane_frame`).

pub mod obj;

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
}

impl Default for Material {
    fn default() -> Self {
        Material { name: "default".into(), base_color: [1.0; 4], base_color_texture: None, metallic: 0.0, roughness: 1.0 }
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
    /// Loads a mesh by extension (.obj for now; glTF and PLY come with the mesh I/O work).
    pub fn load(path: impl AsRef<Path>) -> Result<Mesh> {
        let path = path.as_ref();
        let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
        let mesh = match ext.as_str() {
            "obj" => obj::load(path)?,
            _ => return Err(Error::Format { path: path.into(), msg: format!("unsupported mesh format `.{ext}`") }),
        };
        mesh.validate(path)?;
        Ok(mesh)
    }

    /// Checks indices, attribute lengths and finiteness; the error names `path`.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let n = self.positions.len();
        let bad = |msg: String| Err(Error::Format { path: path.into(), msg });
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
                return bad(format!("{} material ids for {} triangles", self.triangle_material.len(), self.triangles.len()));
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
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0]))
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
