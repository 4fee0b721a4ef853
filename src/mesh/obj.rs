//! Wavefront OBJ reading and writing: `v` (optionally `v x y z r g b`, sRGB-encoded vertex
//! colours), `vt`, `vn`, `f` (triangles, quads and n-gons fanned), negative indices, `mtllib` and
//! `usemtl`. Vertices are split where a face corner combines position, uv and normal differently.
//! `parse` reads OBJ text only (materials named, default-valued); `load_with` also reads the MTL
//! files (see `mtl`) and their `map_Kd` textures, relative to the OBJ and MTL folders.

use super::{mtl, texture, LoadOptions, Material, Mesh};
use crate::io::image::{linear_to_srgb, srgb_to_linear};
use crate::io::write_file;
use crate::{Error, Result};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Loads strictly (missing MTL or texture files are errors); warnings are dropped.
pub fn load(path: &Path) -> Result<Mesh> {
    load_with(path, &LoadOptions::default(), &mut Vec::new())
}

/// Loads an OBJ with its MTL files and textures.
pub fn load_with(path: &Path, opts: &LoadOptions, warnings: &mut Vec<String>) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let text = String::from_utf8_lossy(&bytes);
    let (mut mesh, mtllibs) = parse_impl(&text, path)?;
    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mut defs: HashMap<String, (mtl::MtlMaterial, PathBuf)> = HashMap::new();
    for lib in &mtllibs {
        let mtl_path = dir.join(lib.replace('\\', "/"));
        let text = match std::fs::read(&mtl_path) {
            Ok(b) => String::from_utf8_lossy(&b).into_owned(),
            Err(e) => {
                let msg =
                    format!("{}: material library `{lib}` referenced by {}: {e}", mtl_path.display(), path.display());
                if opts.lenient {
                    warnings.push(msg);
                    continue;
                }
                return Err(Error::format(
                    path,
                    format!("material library {} cannot be read: {e}", mtl_path.display()),
                ));
            }
        };
        for m in mtl::parse(&text, &mtl_path)? {
            defs.entry(m.name.clone()).or_insert((m, mtl_path.clone()));
        }
    }
    let mut cache: HashMap<PathBuf, Option<super::Texture>> = HashMap::new();
    for mat in &mut mesh.materials {
        let Some((def, mtl_path)) = defs.get(&mat.name) else {
            if !mtllibs.is_empty() || mat.name != "default" {
                warnings.push(format!(
                    "{}: material `{}` is not defined in any MTL file; using defaults",
                    path.display(),
                    mat.name
                ));
            }
            continue;
        };
        if let Some(kd) = def.kd {
            mat.base_color = [kd[0], kd[1], kd[2], mat.base_color[3]];
        }
        if let Some(d) = def.d {
            mat.base_color[3] = d;
        }
        if let Some(m) = def.metallic {
            mat.metallic = m;
        }
        if let Some(r) = def.roughness {
            mat.roughness = r;
        }
        let mut map = |statement: &str, file: &Option<String>| -> Result<Option<super::Texture>> {
            let Some(file) = file else { return Ok(None) };
            let tex_path = mtl_path.parent().unwrap_or(Path::new(".")).join(file);
            if let Some(t) = cache.get(&tex_path) {
                return Ok(t.clone());
            }
            let t = match texture::load(&tex_path) {
                Ok(t) => Some(t),
                Err(e) => {
                    let msg = format!(
                        "texture {} ({statement} of material `{}` in {}): {e}",
                        tex_path.display(),
                        mat.name,
                        mtl_path.display()
                    );
                    if !opts.lenient {
                        return Err(Error::format(path, msg));
                    }
                    warnings.push(format!("{}: {msg}; material left without it", path.display()));
                    None
                }
            };
            cache.insert(tex_path, t.clone());
            Ok(t)
        };
        let kd = map("map_Kd", &def.map_kd)?;
        let pm = map("map_Pm", &def.map_pm)?;
        let pr = map("map_Pr", &def.map_pr)?;
        mat.base_color_texture = kd;
        if pm.is_some() || pr.is_some() {
            match metallic_roughness(pm.as_ref(), pr.as_ref()) {
                Some(t) => {
                    // A map gives the value itself unless a factor is stated.
                    if pm.is_some() && def.metallic.is_none() {
                        mat.metallic = 1.0;
                    }
                    if pr.is_some() && def.roughness.is_none() {
                        mat.roughness = 1.0;
                    }
                    mat.metallic_roughness_texture = Some(t);
                }
                None => warnings.push(format!(
                    "{}: material `{}`: map_Pm and map_Pr differ in size; both ignored",
                    path.display(),
                    mat.name
                )),
            }
        }
    }
    Ok(mesh)
}

/// One glTF-layout metallic-roughness texture (G = roughness, B = metallic) from OBJ's separate
/// grey maps (their red channel); a missing map is 255 (the factor alone). `None` when both are
/// given and differ in size.
fn metallic_roughness(pm: Option<&super::Texture>, pr: Option<&super::Texture>) -> Option<super::Texture> {
    let (w, h) = match (pm, pr) {
        (Some(a), Some(b)) if (a.width, a.height) != (b.width, b.height) => return None,
        (Some(a), _) | (None, Some(a)) => (a.width, a.height),
        (None, None) => return None,
    };
    let n = (w * h) as usize;
    let chan = |t: Option<&super::Texture>, i: usize| t.map_or(255, |t| t.rgba8[4 * i]);
    let rgba8 = (0..n).flat_map(|i| [255, chan(pr, i), chan(pm, i), 255]).collect();
    Some(super::Texture { width: w, height: h, rgba8 })
}

/// `tex`'s channel `c` as a grey RGBA texture (OBJ's single-value maps).
fn channel(tex: &super::Texture, c: usize) -> super::Texture {
    let rgba8 = tex.rgba8.chunks_exact(4).flat_map(|t| [t[c], t[c], t[c], 255]).collect();
    super::Texture { width: tex.width, height: tex.height, rgba8 }
}

/// Parses OBJ text; `path` only names the source in errors. No file is read.
pub fn parse(text: &str, path: &Path) -> Result<Mesh> {
    parse_impl(text, path).map(|(m, _)| m)
}

fn parse_impl(text: &str, path: &Path) -> Result<(Mesh, Vec<String>)> {
    let err = |line: usize, msg: String| Error::format(path, format!("line {line}: {msg}"));
    let mut v: Vec<[f32; 3]> = Vec::new();
    let mut vc: Vec<Option<[f32; 3]>> = Vec::new();
    let mut vt: Vec<[f32; 2]> = Vec::new();
    let mut vn: Vec<[f32; 3]> = Vec::new();
    let mut mesh = Mesh::default();
    let mut corner_map: HashMap<(u32, u32, u32), u32> = HashMap::new();
    let mut uvs: Vec<[f32; 2]> = Vec::new();
    let mut normals: Vec<[f32; 3]> = Vec::new();
    let mut colors: Vec<[f32; 4]> = Vec::new();
    let (mut any_uv, mut any_n, mut any_c) = (false, false, false);
    let mut material_ids: HashMap<String, u32> = HashMap::new();
    let mut current_mat = u32::MAX;
    let mut mtllibs = Vec::new();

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
            Some("v") => {
                let p = floats::<3>(&mut it, 3).ok_or_else(|| err(line, format!("bad vertex `{l}`")))?;
                let rest: Vec<&str> = it.collect();
                let c = if rest.len() >= 3 {
                    let c: Option<Vec<f32>> = rest[..3].iter().map(|s| s.parse::<f32>().ok()).collect();
                    let c = c.ok_or_else(|| err(line, format!("bad vertex colour `{l}`")))?;
                    any_c = true;
                    Some([c[0], c[1], c[2]])
                } else {
                    None
                };
                v.push(p);
                vc.push(c);
            }
            Some("vt") => {
                vt.push(floats::<2>(&mut it, 1).ok_or_else(|| err(line, format!("bad texture coordinate `{l}`")))?)
            }
            Some("vn") => vn.push(floats::<3>(&mut it, 3).ok_or_else(|| err(line, format!("bad normal `{l}`")))?),
            Some("mtllib") => {
                let rest: Vec<&str> = it.collect();
                if !rest.is_empty() {
                    mtllibs.push(rest.join(" "));
                }
            }
            Some("usemtl") => {
                let name = it.collect::<Vec<_>>().join(" ");
                let next = material_ids.len() as u32;
                current_mat = *material_ids.entry(name.clone()).or_insert_with(|| {
                    mesh.materials.push(Material { name, ..Default::default() });
                    next
                });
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
                        let c = vc[pi as usize].map_or([1.0; 4], |c| {
                            [srgb_to_linear(c[0]), srgb_to_linear(c[1]), srgb_to_linear(c[2]), 1.0]
                        });
                        colors.push(c);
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
        return Err(Error::format(path, "no faces"));
    }
    if any_uv {
        mesh.uvs = Some(uvs);
    }
    if any_n {
        if normals.iter().any(|n| n.iter().all(|&c| c == 0.0)) {
            // Corners without `vn` get smooth normals from the geometry.
            let smooth = mesh.compute_normals();
            for (n, s) in normals.iter_mut().zip(smooth) {
                if n.iter().all(|&c| c == 0.0) {
                    *n = s;
                }
            }
        }
        mesh.normals = Some(normals);
    }
    if any_c {
        mesh.colors = Some(colors);
    }
    if mesh.materials.is_empty() {
        mesh.triangle_material.clear();
    } else if mesh.triangle_material.contains(&u32::MAX) {
        // Faces before the first `usemtl` get a default material.
        let d = mesh.materials.len() as u32;
        mesh.materials.push(Material::default());
        for m in &mut mesh.triangle_material {
            if *m == u32::MAX {
                *m = d;
            }
        }
    }
    Ok((mesh, mtllibs))
}

/// Unique, whitespace-free material names for writing (the originals where possible).
pub(crate) fn material_names(mesh: &Mesh) -> Vec<String> {
    let mut seen = std::collections::HashSet::new();
    let n = mesh.materials.len().max(1);
    (0..n)
        .map(|i| {
            let orig = mesh.materials.get(i).map(|m| m.name.trim().to_string()).unwrap_or_default();
            let ok = !orig.is_empty() && !orig.contains(char::is_whitespace) && !orig.contains('#');
            let mut name = if ok { orig } else { format!("material_{i}") };
            while !seen.insert(name.clone()) {
                name = format!("{name}_{i}");
            }
            name
        })
        .collect()
}

/// Writes `path` (.obj), `<stem>.mtl` and one `<stem>_<material>.png` per textured material
/// beside it; a metallic-roughness texture becomes two grey maps of the PBR extension,
/// `<stem>_<material>_metallic.png` (`map_Pm`) and `<stem>_<material>_roughness.png` (`map_Pr`). Vertex colours are written as `v x y z r g b` (sRGB-encoded). Faces keep their
/// order, with a `usemtl` wherever the material changes.
pub fn save(mesh: &Mesh, path: &Path) -> Result<()> {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "mesh".into());
    let dir = path.parent().unwrap_or(Path::new("."));
    let names = material_names(mesh);
    let mtl_name = format!("{stem}.mtl");
    let mut mtl = String::from("# written by dimer\n");
    for (i, name) in names.iter().enumerate() {
        let mat = mesh.materials.get(i).cloned().unwrap_or_default();
        let c = mat.base_color;
        let _ = write!(
            mtl,
            "\nnewmtl {name}\nKd {} {} {}\nd {}\nPm {}\nPr {}\nillum 1\n",
            c[0], c[1], c[2], c[3], mat.metallic, mat.roughness
        );
        if let Some(tex) = &mat.base_color_texture {
            let png_name = format!("{stem}_{name}.png");
            let png = texture::encode_png(tex, &dir.join(&png_name))?;
            write_file(dir.join(&png_name), &png)?;
            let _ = writeln!(mtl, "map_Kd {png_name}");
        }
        if let Some(tex) = &mat.metallic_roughness_texture {
            for (key, what, c) in [("map_Pm", "metallic", 2), ("map_Pr", "roughness", 1)] {
                let png_name = format!("{stem}_{name}_{what}.png");
                let png = texture::encode_png(&channel(tex, c), &dir.join(&png_name))?;
                write_file(dir.join(&png_name), &png)?;
                let _ = writeln!(mtl, "{key} {png_name}");
            }
        }
    }
    write_file(dir.join(&mtl_name), mtl.as_bytes())?;

    let mut s = String::with_capacity(mesh.positions.len() * 80 + mesh.triangles.len() * 40);
    let _ = writeln!(
        s,
        "# written by dimer: {} vertices, {} triangles\nmtllib {mtl_name}",
        mesh.positions.len(),
        mesh.triangles.len()
    );
    for (i, p) in mesh.positions.iter().enumerate() {
        let _ = write!(s, "v {} {} {}", p[0], p[1], p[2]);
        if let Some(c) = &mesh.colors {
            let c = c[i];
            let e = |x: f32| linear_to_srgb(x);
            let _ = write!(s, " {} {} {}", e(c[0]), e(c[1]), e(c[2]));
        }
        s.push('\n');
    }
    if let Some(uv) = &mesh.uvs {
        for t in uv {
            let _ = writeln!(s, "vt {} {}", t[0], t[1]);
        }
    }
    if let Some(nr) = &mesh.normals {
        for n in nr {
            let _ = writeln!(s, "vn {} {} {}", n[0], n[1], n[2]);
        }
    }
    let (has_t, has_n) = (mesh.uvs.is_some(), mesh.normals.is_some());
    let mut cur = usize::MAX;
    for (ti, t) in mesh.triangles.iter().enumerate() {
        let m = mesh.material_of(ti);
        if m != cur {
            let _ = writeln!(s, "usemtl {}", names[m.min(names.len() - 1)]);
            cur = m;
        }
        s.push('f');
        for &i in t {
            let i = i + 1;
            let _ = match (has_t, has_n) {
                (false, false) => write!(s, " {i}"),
                (true, false) => write!(s, " {i}/{i}"),
                (false, true) => write!(s, " {i}//{i}"),
                (true, true) => write!(s, " {i}/{i}/{i}"),
            };
        }
        s.push('\n');
    }
    write_file(path, s.as_bytes())
}
