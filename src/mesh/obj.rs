//! Wavefront OBJ reading: `v`, `vt`, `vn`, `f` (triangles, quads and n-gons fanned), negative
//! indices, `usemtl` groups. Vertices are split where a face corner combines position, uv and
//! normal differently. Materials (MTL) are named here; their contents are read by the MTL code.

use super::{Material, Mesh};
use crate::{Error, Result};
use std::collections::HashMap;
use std::path::Path;

pub fn load(path: &Path) -> Result<Mesh> {
    let text = std::fs::read(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
    let text = String::from_utf8_lossy(&text);
    parse(&text, path)
}

/// Parses OBJ text; `path` only names the source in errors.
pub fn parse(text: &str, path: &Path) -> Result<Mesh> {
    let err = |line: usize, msg: String| Error::Format { path: path.into(), msg: format!("line {line}: {msg}") };
    let mut v: Vec<[f32; 3]> = Vec::new();
    let mut vt: Vec<[f32; 2]> = Vec::new();
    let mut vn: Vec<[f32; 3]> = Vec::new();
    let mut mesh = Mesh::default();
    let mut corner_map: HashMap<(u32, u32, u32), u32> = HashMap::new();
    let mut uvs: Vec<[f32; 2]> = Vec::new();
    let mut normals: Vec<[f32; 3]> = Vec::new();
    let (mut any_uv, mut any_n) = (false, false);
    let mut material_ids: HashMap<String, u32> = HashMap::new();
    let mut current_mat = 0u32;
    let mut used_mat = false;

    fn floats<const N: usize>(it: &mut std::str::SplitWhitespace<'_>, min: usize) -> Option<[f32; N]> {
        let mut out = [0.0f32; N];
        for (k, o) in out.iter_mut().enumerate() {
            match it.next() {
                Some(s) => *o = s.parse().ok()?,
                None if k >= min => break,
                None => return None,
            }
        }
        Some(out)
    }

    for (ln, raw) in text.lines().enumerate() {
        let line = ln + 1;
        let l = raw.split('#').next().unwrap_or("").trim();
        let mut it = l.split_whitespace();
        match it.next() {
            Some("v") => v.push(floats::<3>(&mut it, 3).ok_or_else(|| err(line, format!("bad vertex `{l}`")))?),
            Some("vt") => vt.push(floats::<2>(&mut it, 1).ok_or_else(|| err(line, format!("bad texture coordinate `{l}`")))?),
            Some("vn") => vn.push(floats::<3>(&mut it, 3).ok_or_else(|| err(line, format!("bad normal `{l}`")))?),
            Some("usemtl") => {
                let name = it.collect::<Vec<_>>().join(" ");
                let next = material_ids.len() as u32;
                current_mat = *material_ids.entry(name.clone()).or_insert_with(|| {
                    mesh.materials.push(Material { name, ..Default::default() });
                    next
                });
                used_mat = true;
            }
            Some("f") => {
                let mut corners = Vec::with_capacity(4);
                for c in it {
                    let mut parts = c.split('/');
                    let resolve = |s: Option<&str>, n: usize, what: &str| -> Result<u32> {
                        match s {
                            None | Some("") => Ok(u32::MAX),
                            Some(s) => {
                                let i: i64 = s.parse().map_err(|_| err(line, format!("bad {what} index `{s}`")))?;
                                let idx = if i < 0 { n as i64 + i } else { i - 1 };
                                if idx < 0 || idx as usize >= n {
                                    return Err(err(line, format!("{what} index {i} out of range (have {n})")));
                                }
                                Ok(idx as u32)
                            }
                        }
                    };
                    let pi = resolve(parts.next(), v.len(), "vertex")?;
                    if pi == u32::MAX {
                        return Err(err(line, "face corner without a vertex index".into()));
                    }
                    let ti = resolve(parts.next(), vt.len(), "texture coordinate")?;
                    let ni = resolve(parts.next(), vn.len(), "normal")?;
                    any_uv |= ti != u32::MAX;
                    any_n |= ni != u32::MAX;
                    let key = (pi, ti, ni);
                    let id = *corner_map.entry(key).or_insert_with(|| {
                        mesh.positions.push(v[pi as usize]);
                        uvs.push(if ti == u32::MAX { [0.0; 2] } else { vt[ti as usize] });
                        normals.push(if ni == u32::MAX { [0.0; 3] } else { vn[ni as usize] });
                        (mesh.positions.len() - 1) as u32
                    });
                    corners.push(id);
                }
                if corners.len() < 3 {
                    return Err(err(line, format!("face with {} corners", corners.len())));
                }
                for k in 1..corners.len() - 1 {
                    mesh.triangles.push([corners[0], corners[k], corners[k + 1]]);
                    mesh.triangle_material.push(current_mat);
                }
            }
            _ => {}
        }
    }
    if mesh.triangles.is_empty() {
        return Err(Error::Format { path: path.into(), msg: "no faces".into() });
    }
    if any_uv {
        mesh.uvs = Some(uvs);
    }
    if any_n {
        mesh.normals = Some(normals);
    }
    if !used_mat {
        mesh.triangle_material.clear();
    }
    Ok(mesh)
}
