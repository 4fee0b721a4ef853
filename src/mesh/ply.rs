//! Stanford PLY reading (ascii, binary_little_endian, binary_big_endian) and writing (binary
//! little endian).
//!
//! Read: `vertex` element with `x y z`, optional `nx ny nz`, colours `red green blue [alpha]`
//! (or `r g b [a]`, `diffuse_red...`; uchar/ushort scaled to [0,1], floats taken as [0,1]; all
//! sRGB-encoded, decoded to linear), uvs `s t` / `u v` / `texture_u texture_v`; `face` element
//! with a list property `vertex_indices` (or `vertex_index`), polygons fanned. Other elements and
//! properties are skipped. Header counts are checked against the data before anything is
//! allocated, so a corrupt header cannot exhaust memory.

use super::Mesh;
use crate::io::image::{linear_to_srgb8, srgb_to_linear};
use crate::{Error, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    /// Full-scale value for colour normalisation (1 for floats).
    fn scale(self) -> f64 {
        match self {
            Ty::U8 | Ty::I8 => 255.0,
            Ty::U16 | Ty::I16 => 65535.0,
            Ty::U32 | Ty::I32 => u32::MAX as f64,
            Ty::F32 | Ty::F64 => 1.0,
        }
    }
}

#[derive(Clone, Debug)]
struct Prop {
    name: String,
    /// `Some(count type)` for a list property.
    list: Option<Ty>,
    ty: Ty,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Format {
    Ascii,
    Le,
    Be,
}

pub fn load(path: &Path) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse(&bytes, path)
}

/// Sequential reader over the body: ascii tokens or binary values.
struct Body<'a> {
    data: &'a [u8],
    pos: usize,
    fmt: Format,
}

impl Body<'_> {
    fn token(&mut self) -> Option<&str> {
        while self.pos < self.data.len() && self.data[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        let start = self.pos;
        while self.pos < self.data.len() && !self.data[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        if start == self.pos {
            None
        } else {
            std::str::from_utf8(&self.data[start..self.pos]).ok()
        }
    }

    fn read(&mut self, ty: Ty) -> std::result::Result<f64, String> {
        if self.fmt == Format::Ascii {
            let t = self.token().ok_or("unexpected end of data")?;
            return t.parse::<f64>().map_err(|_| format!("bad number `{t}`"));
        }
        let n = ty.size();
        let b = self.data.get(self.pos..self.pos + n).ok_or("unexpected end of data (file truncated?)")?;
        self.pos += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(b);
        if self.fmt == Format::Be {
            a[..n].reverse();
        }
        Ok(match ty {
            Ty::I8 => a[0] as i8 as f64,
            Ty::U8 => a[0] as f64,
            Ty::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Ty::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Ty::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::F64 => f64::from_le_bytes(a),
        })
    }
}

/// Parses PLY bytes; `path` names the file in errors.
pub fn parse(bytes: &[u8], path: &Path) -> Result<Mesh> {
    let fail = |msg: String| Error::format(path, msg);
    if !bytes.starts_with(b"ply") {
        return Err(fail("not a PLY file (no `ply` magic line)".into()));
    }
    // Header: lines up to `end_header`.
    let mut pos = 0usize;
    let mut fmt = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut ended = false;
    let mut line_no = 0;
    while pos < bytes.len() {
        let end = bytes[pos..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |i| pos + i);
        let line = String::from_utf8_lossy(&bytes[pos..end]).trim().to_string();
        pos = (end + 1).min(bytes.len());
        line_no += 1;
        let herr = |msg: String| fail(format!("header line {line_no}: {msg}"));
        let mut it = line.split_whitespace();
        match it.next() {
            Some("ply") if line_no == 1 => {}
            Some("format") => {
                fmt = Some(match it.next() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::Le,
                    Some("binary_big_endian") => Format::Be,
                    f => return Err(herr(format!("unknown format `{}`", f.unwrap_or("")))),
                });
            }
            Some("comment") | Some("obj_info") | None => {}
            Some("element") => {
                let name = it.next().ok_or_else(|| herr("element without a name".into()))?.to_string();
                let count = it
                    .next()
                    .and_then(|c| c.parse::<usize>().ok())
                    .ok_or_else(|| herr(format!("bad element count in `{line}`")))?;
                elements.push(Element { name, count, props: Vec::new() });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| herr("property before any element".into()))?;
                let t = it.next().ok_or_else(|| herr("property without a type".into()))?;
                let prop = if t == "list" {
                    let ct = it
                        .next()
                        .and_then(Ty::parse)
                        .ok_or_else(|| herr(format!("bad list count type in `{line}`")))?;
                    let it_ty =
                        it.next().and_then(Ty::parse).ok_or_else(|| herr(format!("bad list item type in `{line}`")))?;
                    if matches!(ct, Ty::F32 | Ty::F64) {
                        return Err(herr(format!("list count type must be an integer in `{line}`")));
                    }
                    Prop { name: it.next().unwrap_or("").to_string(), list: Some(ct), ty: it_ty }
                } else {
                    let ty = Ty::parse(t).ok_or_else(|| herr(format!("unknown property type `{t}`")))?;
                    Prop {
                        name: it.next().ok_or_else(|| herr("property without a name".into()))?.to_string(),
                        list: None,
                        ty,
                    }
                };
                el.props.push(prop);
            }
            Some("end_header") => {
                ended = true;
                break;
            }
            Some(k) => return Err(herr(format!("unknown header keyword `{k}` (missing `end_header`?)"))),
        }
    }
    if !ended {
        return Err(fail("header has no `end_header` line (truncated?)".into()));
    }
    let fmt = fmt.ok_or_else(|| fail("header has no `format` line".into()))?;
    let data = &bytes[pos..];
    // Plausibility of counts before allocating: each element needs at least one byte (binary:
    // the fixed part's size; ascii: one character and a separator per value).
    for el in &elements {
        let min_row: usize = if fmt == Format::Ascii {
            2 * el.props.len().max(1)
        } else {
            el.props.iter().map(|p| p.list.map_or(p.ty.size(), |c| c.size())).sum::<usize>().max(1)
        };
        if el.count.checked_mul(min_row).is_none_or(|need| need > data.len()) {
            return Err(fail(format!(
                "element `{}` declares {} rows but only {} bytes of data follow the header (truncated or corrupt)",
                el.name,
                el.count,
                data.len()
            )));
        }
    }

    let mut body = Body { data, pos: 0, fmt };
    let mut mesh = Mesh::default();
    let mut normals = Vec::new();
    let mut colors = Vec::new();
    let mut uvs = Vec::new();
    let mut have_vertex = false;
    for el in &elements {
        let rerr = |row: usize, e: String| fail(format!("element `{}` row {row}: {e}", el.name));
        if el.name == "vertex" {
            have_vertex = true;
            let find = |names: &[&str]| {
                names.iter().find_map(|n| el.props.iter().position(|p| p.name == *n && p.list.is_none()))
            };
            let xyz = [find(&["x"]), find(&["y"]), find(&["z"])];
            let [Some(xi), Some(yi), Some(zi)] = xyz else {
                return Err(fail("vertex element lacks x, y or z".into()));
            };
            let nrm = [find(&["nx"]), find(&["ny"]), find(&["nz"])];
            let col = [
                find(&["red", "r", "diffuse_red"]),
                find(&["green", "g", "diffuse_green"]),
                find(&["blue", "b", "diffuse_blue"]),
                find(&["alpha", "a", "diffuse_alpha"]),
            ];
            let uv = [find(&["s", "u", "texture_u"]), find(&["t", "v", "texture_v"])];
            let has_n = nrm.iter().all(Option::is_some);
            let has_c = col[..3].iter().all(Option::is_some);
            let has_uv = uv.iter().all(Option::is_some);
            let mut vals = vec![0.0f64; el.props.len()];
            for row in 0..el.count {
                for (k, p) in el.props.iter().enumerate() {
                    if let Some(ct) = p.list {
                        let n = body.read(ct).map_err(|e| rerr(row, e))?;
                        for _ in 0..(n.max(0.0) as usize).min(data.len()) {
                            body.read(p.ty).map_err(|e| rerr(row, e))?;
                        }
                    } else {
                        vals[k] = body.read(p.ty).map_err(|e| rerr(row, e))?;
                    }
                }
                mesh.positions.push([vals[xi] as f32, vals[yi] as f32, vals[zi] as f32]);
                if has_n {
                    normals.push(nrm.map(|i| vals[i.unwrap_or(0)] as f32));
                }
                if has_c {
                    let ch = |i: usize| -> f32 {
                        let p = &el.props[i];
                        (vals[i] / p.ty.scale()).clamp(0.0, 1.0) as f32
                    };
                    let (r, g, b) = (ch(col[0].unwrap_or(0)), ch(col[1].unwrap_or(0)), ch(col[2].unwrap_or(0)));
                    let a = col[3].map_or(1.0, ch);
                    colors.push([srgb_to_linear(r), srgb_to_linear(g), srgb_to_linear(b), a]);
                }
                if has_uv {
                    uvs.push([vals[uv[0].unwrap_or(0)] as f32, vals[uv[1].unwrap_or(0)] as f32]);
                }
            }
            if has_n {
                mesh.normals = Some(std::mem::take(&mut normals));
            }
            if has_c {
                mesh.colors = Some(std::mem::take(&mut colors));
            }
            if has_uv {
                mesh.uvs = Some(std::mem::take(&mut uvs));
            }
        } else if el.name == "face" {
            let fi = el
                .props
                .iter()
                .position(|p| p.list.is_some() && (p.name == "vertex_indices" || p.name == "vertex_index"))
                .ok_or_else(|| fail("face element lacks a `vertex_indices` list".into()))?;
            let mut poly: Vec<u32> = Vec::new();
            for row in 0..el.count {
                for (k, p) in el.props.iter().enumerate() {
                    match p.list {
                        Some(ct) => {
                            let n = body.read(ct).map_err(|e| rerr(row, e))?;
                            if !(0.0..=1e6).contains(&n) || n.fract() != 0.0 {
                                return Err(rerr(row, format!("bad list length {n}")));
                            }
                            if k == fi {
                                poly.clear();
                            }
                            for _ in 0..n as usize {
                                let x = body.read(p.ty).map_err(|e| rerr(row, e))?;
                                if k == fi {
                                    if !(0.0..u32::MAX as f64).contains(&x) || x.fract() != 0.0 {
                                        return Err(rerr(row, format!("bad vertex index {x}")));
                                    }
                                    poly.push(x as u32);
                                }
                            }
                        }
                        None => {
                            body.read(p.ty).map_err(|e| rerr(row, e))?;
                        }
                    }
                }
                if poly.len() < 3 {
                    return Err(rerr(row, format!("face with {} corners", poly.len())));
                }
                for k in 1..poly.len() - 1 {
                    mesh.triangles.push([poly[0], poly[k], poly[k + 1]]);
                }
            }
        } else {
            for row in 0..el.count {
                for p in &el.props {
                    if let Some(ct) = p.list {
                        let n = body.read(ct).map_err(|e| rerr(row, e))?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(rerr(row, format!("bad list length {n}")));
                        }
                        for _ in 0..n as usize {
                            body.read(p.ty).map_err(|e| rerr(row, e))?;
                        }
                    } else {
                        body.read(p.ty).map_err(|e| rerr(row, e))?;
                    }
                }
            }
        }
    }
    if !have_vertex {
        return Err(fail("no `vertex` element".into()));
    }
    if mesh.triangles.is_empty() {
        return Err(fail("no faces (a point cloud is not a mesh)".into()));
    }
    if let Some((i, t)) =
        mesh.triangles.iter().enumerate().find(|(_, t)| t.iter().any(|&v| v as usize >= mesh.positions.len()))
    {
        return Err(fail(format!("face {i} {t:?} indexes past the {} vertices", mesh.positions.len())));
    }
    Ok(mesh)
}

/// Writes binary little-endian PLY: x y z, nx ny nz (if normals), red green blue alpha uchar
/// (sRGB-encoded, if colours), s t (if uvs), and `uchar int vertex_indices` faces. Materials and
/// textures are not stored (PLY has no standard for them).
pub fn save(mesh: &Mesh, path: &Path) -> Result<()> {
    let mut h = String::from("ply\nformat binary_little_endian 1.0\ncomment written by dimer\n");
    h += &format!("element vertex {}\nproperty float x\nproperty float y\nproperty float z\n", mesh.positions.len());
    if mesh.normals.is_some() {
        h += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if mesh.colors.is_some() {
        h += "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n";
    }
    if mesh.uvs.is_some() {
        h += "property float s\nproperty float t\n";
    }
    h += &format!("element face {}\nproperty list uchar int vertex_indices\nend_header\n", mesh.triangles.len());
    let mut b = h.into_bytes();
    for i in 0..mesh.positions.len() {
        let mut f = |x: f32| b.extend_from_slice(&x.to_le_bytes());
        mesh.positions[i].iter().for_each(|&x| f(x));
        if let Some(n) = &mesh.normals {
            n[i].iter().for_each(|&x| f(x));
        }
        if let Some(c) = &mesh.colors {
            let c = c[i];
            b.extend_from_slice(&[
                linear_to_srgb8(c[0]),
                linear_to_srgb8(c[1]),
                linear_to_srgb8(c[2]),
                (c[3].clamp(0.0, 1.0) * 255.0).round() as u8,
            ]);
        }
        if let Some(uv) = &mesh.uvs {
            uv[i].iter().for_each(|&x| b.extend_from_slice(&x.to_le_bytes()));
        }
    }
    for t in &mesh.triangles {
        b.push(3);
        for &i in t {
            b.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    crate::io::write_file(path, &b)
}
