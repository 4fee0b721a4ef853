//! glTF 2.0 reading (.gltf with external files or `data:` URIs, .glb) and GLB writing.
//!
//! The JSON is parsed and validated by the `gltf` crate; the GLB container, buffers, accessors
//! (strides, normalised integers, sparse substitution) and images are read here with bounds
//! checks, so a corrupt file is an error naming it, never a panic or a huge allocation.
//! The default scene (or the first) is flattened: each node's mesh is instanced with the product
//! of the transforms from the root; normals use the inverse transpose, and a node whose transform
//! mirrors (negative determinant) gets its triangles reversed so they stay outward. Triangle
//! strips and fans are converted; points and lines are skipped with a warning.
//! glTF's texture v (0 at the top) is flipped into the OBJ convention used by `Mesh`.

use super::{smooth_normals, texture, LoadOptions, Material, Mesh, Texture};
use crate::{Error, Result};
use ::gltf::accessor::{DataType, Dimensions};
use ::gltf::mesh::Mode;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const GLB_MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

pub fn load(path: &Path, opts: &LoadOptions, warnings: &mut Vec<String>) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse(&bytes, path.parent(), path, opts, warnings)
}

/// Where and how an accessor's elements lie in a buffer view.
#[derive(Clone, Copy)]
struct Elements {
    offset: usize,
    count: usize,
    comps: usize,
    ty: DataType,
    norm: bool,
}

/// Parses .gltf or .glb bytes (GLB recognised by its magic). External files are resolved
/// against `base` (`None`: any external reference is an error); `path` names the file in errors.
pub fn parse(
    bytes: &[u8],
    base: Option<&Path>,
    path: &Path,
    opts: &LoadOptions,
    warnings: &mut Vec<String>,
) -> Result<Mesh> {
    let fail = |msg: String| Error::format(path, msg);
    let (json, bin) = if bytes.len() >= 4 && bytes[..4] == *b"glTF" {
        split_glb(bytes).map_err(fail)?
    } else if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("glb")) {
        let got: Vec<u8> = bytes.iter().take(4).copied().collect();
        return Err(fail(format!("not a GLB file: bad magic {got:02x?} (expected \"glTF\")")));
    } else {
        (bytes, None)
    };
    let mut root = ::gltf::json::Root::from_slice(json).map_err(|e| fail(format!("invalid glTF JSON: {e}")))?;
    // POSITION accessors must carry min/max by the specification, but many exporters omit them
    // and nothing here uses them: fill placeholders so validation checks everything else.
    for acc in &mut root.accessors {
        let n = match &acc.type_ {
            ::gltf::json::validation::Checked::Valid(t) => t.multiplicity(),
            _ => 1,
        };
        let zeros = || Some(serde_json::Value::Array(vec![serde_json::Value::from(0.0); n]));
        if acc.min.is_none() {
            acc.min = zeros();
        }
        if acc.max.is_none() {
            acc.max = zeros();
        }
    }
    if !root.asset.version.starts_with("2.") {
        return Err(fail(format!("glTF version {} is not supported (need 2.x)", root.asset.version)));
    }
    let doc = ::gltf::Document::from_json(root).map_err(|e| fail(format!("invalid glTF: {e}")))?;
    Loader { doc: &doc, bin, base, path, opts, warnings, buffers: Vec::new() }.run()
}

/// Splits a GLB container into its JSON chunk and optional BIN chunk.
fn split_glb(b: &[u8]) -> std::result::Result<(&[u8], Option<&[u8]>), String> {
    let u32_at = |o: usize| b.get(o..o + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]));
    if b.len() < 12 {
        return Err(format!("truncated GLB: {} bytes, the header alone is 12", b.len()));
    }
    if u32_at(0) != Some(GLB_MAGIC) {
        return Err("not a GLB file: bad magic".into());
    }
    let version = u32_at(4).unwrap_or(0);
    if version != 2 {
        return Err(format!("GLB container version {version} is not supported (need 2)"));
    }
    let total = u32_at(8).unwrap_or(0) as usize;
    if total > b.len() {
        return Err(format!("truncated GLB: header declares {total} bytes, file has {}", b.len()));
    }
    if total < 20 {
        return Err(format!("GLB header declares a length of {total} bytes, too short for a JSON chunk"));
    }
    let b = &b[..total];
    let mut off = 12;
    let mut json = None;
    let mut bin = None;
    while off + 8 <= b.len() {
        let len = u32_at(off).unwrap_or(0) as usize;
        let ty = u32_at(off + 4).unwrap_or(0);
        let start = off + 8;
        let end = start.checked_add(len).filter(|&e| e <= b.len()).ok_or_else(|| {
            format!("truncated GLB: chunk at byte {off} declares {len} bytes, only {} remain", b.len() - start)
        })?;
        match ty {
            CHUNK_JSON if json.is_none() && off == 12 => json = Some(&b[start..end]),
            CHUNK_JSON => return Err("GLB: the JSON chunk must come first and only once".into()),
            CHUNK_BIN if bin.is_none() => bin = Some(&b[start..end]),
            _ => {}
        }
        off = end.div_ceil(4) * 4;
    }
    let json = json.ok_or("GLB has no JSON chunk")?;
    Ok((json, bin))
}

/// Decodes standard or URL-safe base64 (padding optional, whitespace ignored).
fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3);
    let (mut acc, mut bits) = (0u32, 0u32);
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' | b' ' | b'\n' | b'\r' | b'\t' => continue,
            _ => return None,
        } as u32;
        acc = (acc << 6) | v;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Some(out)
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let Ok(x) = u8::from_str_radix(std::str::from_utf8(&b[i + 1..i + 3]).unwrap_or("zz"), 16) {
                out.push(x);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

type Mat4 = [[f64; 4]; 4]; // column-major: m[col][row]

fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut r = [[0.0; 4]; 4];
    for c in 0..4 {
        for rr in 0..4 {
            r[c][rr] = (0..4).map(|k| a[k][rr] * b[c][k]).sum();
        }
    }
    r
}

const IDENTITY: Mat4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

struct Loader<'a> {
    doc: &'a ::gltf::Document,
    bin: Option<&'a [u8]>,
    base: Option<&'a Path>,
    path: &'a Path,
    opts: &'a LoadOptions,
    warnings: &'a mut Vec<String>,
    buffers: Vec<Vec<u8>>,
}

impl Loader<'_> {
    fn fail(&self, msg: String) -> Error {
        Error::format(self.path, msg)
    }

    /// Bytes of a URI: `data:` decoded, otherwise a file relative to `base`.
    fn uri_bytes(&self, uri: &str, what: &str) -> Result<Vec<u8>> {
        if let Some(rest) = uri.strip_prefix("data:") {
            let (meta, data) = rest.split_once(',').ok_or_else(|| self.fail(format!("{what}: malformed data URI")))?;
            if !meta.ends_with(";base64") {
                return Ok(percent_decode(data).into_bytes());
            }
            return base64_decode(data).ok_or_else(|| self.fail(format!("{what}: invalid base64 in data URI")));
        }
        let Some(base) = self.base else {
            return Err(self.fail(format!("{what}: external file `{uri}` but no folder to resolve it against")));
        };
        let p: PathBuf = base.join(percent_decode(uri));
        std::fs::read(&p).map_err(|e| self.fail(format!("{what}: cannot read {}: {e}", p.display())))
    }

    fn load_buffers(&mut self) -> Result<()> {
        for b in self.doc.buffers() {
            let what = format!("buffer {}", b.index());
            let data = match b.source() {
                ::gltf::buffer::Source::Bin => self
                    .bin
                    .ok_or_else(|| self.fail(format!("{what} refers to the GLB BIN chunk, which is absent")))?
                    .to_vec(),
                ::gltf::buffer::Source::Uri(uri) => self.uri_bytes(uri, &what)?,
            };
            if data.len() < b.length() {
                return Err(self.fail(format!(
                    "{what} declares {} bytes but has {} (truncated?)",
                    b.length(),
                    data.len()
                )));
            }
            self.buffers.push(data);
        }
        Ok(())
    }

    fn view_bytes(&self, view: &::gltf::buffer::View) -> Result<&[u8]> {
        let buf = &self.buffers[view.buffer().index()];
        let end = view.offset().checked_add(view.length());
        end.filter(|&e| e <= buf.len() && e <= view.buffer().length()).map(|e| &buf[view.offset()..e]).ok_or_else(
            || {
                self.fail(format!(
                    "buffer view {} (offset {}, length {}) runs past buffer {} ({} bytes)",
                    view.index(),
                    view.offset(),
                    view.length(),
                    view.buffer().index(),
                    view.buffer().length()
                ))
            },
        )
    }

    /// Reads `count` elements of `comps` components of type `ty` from a view at `offset`.
    fn read_raw(&self, view: &::gltf::buffer::View, l: Elements, what: &str) -> Result<Vec<f64>> {
        let Elements { offset, count, comps, ty, norm } = l;
        let bytes = self.view_bytes(view)?;
        let csize = ty.size();
        let elem = csize * comps;
        let stride = view.stride().unwrap_or(elem);
        if stride < elem {
            return Err(self.fail(format!("{what}: byte stride {stride} is smaller than the element ({elem} bytes)")));
        }
        let need = if count == 0 { 0 } else { offset as u128 + stride as u128 * (count as u128 - 1) + elem as u128 };
        if need > bytes.len() as u128 {
            return Err(self.fail(format!(
                "{what}: {count} elements at offset {offset} need {need} bytes, buffer view {} has {}",
                view.index(),
                bytes.len()
            )));
        }
        let mut out = Vec::with_capacity(count * comps);
        for i in 0..count {
            let base = offset + i * stride;
            for c in 0..comps {
                let o = base + c * csize;
                let s = &bytes[o..o + csize];
                let v = match ty {
                    DataType::I8 => {
                        let x = s[0] as i8 as f64;
                        if norm {
                            (x / 127.0).max(-1.0)
                        } else {
                            x
                        }
                    }
                    DataType::U8 => {
                        let x = s[0] as f64;
                        if norm {
                            x / 255.0
                        } else {
                            x
                        }
                    }
                    DataType::I16 => {
                        let x = i16::from_le_bytes([s[0], s[1]]) as f64;
                        if norm {
                            (x / 32767.0).max(-1.0)
                        } else {
                            x
                        }
                    }
                    DataType::U16 => {
                        let x = u16::from_le_bytes([s[0], s[1]]) as f64;
                        if norm {
                            x / 65535.0
                        } else {
                            x
                        }
                    }
                    DataType::U32 => u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f64,
                    DataType::F32 => f32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f64,
                };
                out.push(v);
            }
        }
        Ok(out)
    }

    /// An accessor as f64 components (row-major, `comps` per element), sparse applied.
    fn read_accessor(&self, acc: &::gltf::Accessor, want: &[Dimensions], what: &str) -> Result<(Vec<f64>, usize)> {
        let what = format!("{what} (accessor {})", acc.index());
        let dims = acc.dimensions();
        if !want.contains(&dims) {
            return Err(self.fail(format!("{what}: type {dims:?}, expected one of {want:?}")));
        }
        let comps = dims.multiplicity();
        let count = acc.count();
        let mut data = match acc.view() {
            Some(view) => {
                let l = Elements { offset: acc.offset(), count, comps, ty: acc.data_type(), norm: acc.normalized() };
                self.read_raw(&view, l, &what)?
            }
            None => {
                if count > 1 << 28 {
                    return Err(self.fail(format!("{what}: implausible count {count}")));
                }
                vec![0.0; count * comps]
            }
        };
        if let Some(sp) = acc.sparse() {
            let n = sp.count();
            let it = match sp.indices().index_type() {
                ::gltf::accessor::sparse::IndexType::U8 => DataType::U8,
                ::gltf::accessor::sparse::IndexType::U16 => DataType::U16,
                ::gltf::accessor::sparse::IndexType::U32 => DataType::U32,
            };
            let l = Elements { offset: sp.indices().offset(), count: n, comps: 1, ty: it, norm: false };
            let idx = self.read_raw(&sp.indices().view(), l, &what)?;
            let l =
                Elements { offset: sp.values().offset(), count: n, comps, ty: acc.data_type(), norm: acc.normalized() };
            let vals = self.read_raw(&sp.values().view(), l, &what)?;
            for (k, &i) in idx.iter().enumerate() {
                let i = i as usize;
                if i >= count {
                    return Err(self.fail(format!("{what}: sparse index {i} past the {count} elements")));
                }
                data[i * comps..(i + 1) * comps].copy_from_slice(&vals[k * comps..(k + 1) * comps]);
            }
        }
        Ok((data, comps))
    }

    fn image(&mut self, img: ::gltf::Image, cache: &mut HashMap<usize, Option<Texture>>) -> Result<Option<Texture>> {
        if let Some(t) = cache.get(&img.index()) {
            return Ok(t.clone());
        }
        let what = format!("image {}", img.index());
        let res = match img.source() {
            ::gltf::image::Source::View { view, .. } => self.view_bytes(&view).map(|b| b.to_vec()),
            ::gltf::image::Source::Uri { uri, .. } => self.uri_bytes(uri, &what),
        }
        .and_then(|b| texture::decode(&b, self.path).map_err(|e| self.fail(format!("{what}: {e}"))));
        let t = match res {
            Ok(t) => Some(t),
            Err(e) if self.opts.lenient => {
                self.warnings.push(format!("{e}; material left untextured"));
                None
            }
            Err(e) => return Err(e),
        };
        cache.insert(img.index(), t.clone());
        Ok(t)
    }

    fn run(mut self) -> Result<Mesh> {
        self.load_buffers()?;
        let doc = self.doc;
        let mut mesh = Mesh::default();
        let (mut normals, mut uvs, mut colors) = (Vec::new(), Vec::new(), Vec::new());
        let (mut any_n, mut any_uv, mut any_c) = (false, false, false);
        let mut mat_ids: HashMap<Option<usize>, (u32, u32)> = HashMap::new(); // gltf material → (ours, texcoord set)
        let mut tex_cache = HashMap::new();

        // Instances: (mesh index, world matrix), depth-first from the scene roots.
        let roots: Vec<::gltf::Node> = match doc.default_scene().or_else(|| doc.scenes().next()) {
            Some(s) => s.nodes().collect(),
            None => {
                // No scene: every node that is nobody's child is a root.
                let children: std::collections::HashSet<usize> =
                    doc.nodes().flat_map(|n| n.children().map(|c| c.index())).collect();
                doc.nodes().filter(|n| !children.contains(&n.index())).collect()
            }
        };
        let mut instances = Vec::new();
        let mut stack: Vec<(::gltf::Node, Mat4, usize)> = roots.into_iter().map(|n| (n, IDENTITY, 0)).collect();
        let mut visits = 0usize;
        while let Some((node, parent, depth)) = stack.pop() {
            visits += 1;
            if depth > 256 || visits > 1_000_000 {
                return Err(self.fail("node hierarchy is cyclic or too deep".into()));
            }
            let local = node.transform().matrix().map(|c| c.map(|x| x as f64));
            let world = mat_mul(&parent, &local);
            if let Some(m) = node.mesh() {
                instances.push((m, world));
            }
            for c in node.children() {
                stack.push((c, world, depth + 1));
            }
        }
        instances.reverse();

        for (gmesh, m) in instances {
            // Normal matrix = inverse transpose of the upper 3×3 (via the cofactor matrix).
            let a = |r: usize, c: usize| m[c][r];
            let cof = [
                [
                    a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1),
                    a(1, 2) * a(2, 0) - a(1, 0) * a(2, 2),
                    a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0),
                ],
                [
                    a(0, 2) * a(2, 1) - a(0, 1) * a(2, 2),
                    a(0, 0) * a(2, 2) - a(0, 2) * a(2, 0),
                    a(0, 1) * a(2, 0) - a(0, 0) * a(2, 1),
                ],
                [
                    a(0, 1) * a(1, 2) - a(0, 2) * a(1, 1),
                    a(0, 2) * a(1, 0) - a(0, 0) * a(1, 2),
                    a(0, 0) * a(1, 1) - a(0, 1) * a(1, 0),
                ],
            ];
            let det = a(0, 0) * cof[0][0] + a(0, 1) * cof[0][1] + a(0, 2) * cof[0][2];
            for prim in gmesh.primitives() {
                let what = format!("mesh {} primitive {}", gmesh.index(), prim.index());
                let mode = prim.mode();
                if !matches!(mode, Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan) {
                    self.warnings
                        .push(format!("{}: {what}: mode {mode:?} skipped (not triangles)", self.path.display()));
                    continue;
                }
                let pos_acc = prim
                    .get(&::gltf::Semantic::Positions)
                    .ok_or_else(|| self.fail(format!("{what} has no POSITION")))?;
                let (p, _) = self.read_accessor(&pos_acc, &[Dimensions::Vec3], &format!("{what} POSITION"))?;
                let nv = p.len() / 3;
                let first = mesh.positions.len();
                if first + nv > u32::MAX as usize {
                    return Err(self.fail("more than 2^32 vertices".into()));
                }
                let idx: Vec<u32> = match prim.indices() {
                    Some(ia) => {
                        if !matches!(ia.data_type(), DataType::U8 | DataType::U16 | DataType::U32) || ia.normalized() {
                            return Err(self.fail(format!("{what}: indices must be unsigned integers")));
                        }
                        let (ix, _) = self.read_accessor(&ia, &[Dimensions::Scalar], &format!("{what} indices"))?;
                        if let Some((k, &bad)) = ix.iter().enumerate().find(|(_, &i)| i as usize >= nv) {
                            return Err(self.fail(format!("{what}: index {k} is {bad}, past the {nv} vertices")));
                        }
                        ix.into_iter().map(|i| i as u32).collect()
                    }
                    None => (0..nv as u32).collect(),
                };
                let mut tris: Vec<[u32; 3]> = match mode {
                    Mode::Triangles => idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                    Mode::TriangleStrip => (2..idx.len())
                        .map(|i| {
                            if i % 2 == 0 {
                                [idx[i - 2], idx[i - 1], idx[i]]
                            } else {
                                [idx[i - 1], idx[i - 2], idx[i]]
                            }
                        })
                        .collect(),
                    _ => (2..idx.len()).map(|i| [idx[0], idx[i - 1], idx[i]]).collect(),
                };
                if det < 0.0 {
                    for t in &mut tris {
                        t.swap(1, 2);
                    }
                }
                // Material.
                let gm = prim.material();
                let key = gm.index();
                let (mid, tc_set) = match mat_ids.get(&key) {
                    Some(&v) => v,
                    None => {
                        let pbr = gm.pbr_metallic_roughness();
                        let mut mat = Material {
                            name: gm.name().map(str::to_string).unwrap_or_else(|| match key {
                                Some(i) => format!("material_{i}"),
                                None => "default".into(),
                            }),
                            base_color: pbr.base_color_factor(),
                            base_color_texture: None,
                            metallic: pbr.metallic_factor(),
                            roughness: pbr.roughness_factor(),
                            metallic_roughness_texture: None,
                        };
                        let mut set = 0;
                        if let Some(info) = pbr.base_color_texture() {
                            set = info.tex_coord();
                            mat.base_color_texture = self.image(info.texture().source(), &mut tex_cache)?;
                        }
                        if let Some(info) = pbr.metallic_roughness_texture() {
                            if info.tex_coord() == set || pbr.base_color_texture().is_none() {
                                set = info.tex_coord();
                                mat.metallic_roughness_texture = self.image(info.texture().source(), &mut tex_cache)?;
                            } else {
                                self.warnings.push(format!(
                                    "{}: material `{}`: the metallic-roughness texture uses TEXCOORD_{} and the base colour \
                                     TEXCOORD_{set}; one UV set is kept, so the metallic-roughness texture is dropped",
                                    self.path.display(),
                                    mat.name,
                                    info.tex_coord()
                                ));
                            }
                        }
                        let id = mesh.materials.len() as u32;
                        mesh.materials.push(mat);
                        mat_ids.insert(key, (id, set));
                        (id, set)
                    }
                };
                // Attributes.
                let world_p: Vec<[f32; 3]> = p
                    .chunks_exact(3)
                    .map(|v| {
                        std::array::from_fn(|r| (m[0][r] * v[0] + m[1][r] * v[1] + m[2][r] * v[2] + m[3][r]) as f32)
                    })
                    .collect();
                let prim_n: Vec<[f32; 3]> = match prim.get(&::gltf::Semantic::Normals) {
                    Some(acc) => {
                        any_n = true;
                        let (n, _) = self.read_accessor(&acc, &[Dimensions::Vec3], &format!("{what} NORMAL"))?;
                        if n.len() != p.len() {
                            return Err(self.fail(format!("{what}: {} normals for {nv} positions", n.len() / 3)));
                        }
                        n.chunks_exact(3)
                            .map(|v| {
                                // cof = det · (M⁻¹)ᵀ: the sign of det matters, its magnitude does not.
                                let sg = if det < 0.0 { -1.0 } else { 1.0 };
                                let w: [f64; 3] = std::array::from_fn(|r| {
                                    sg * (cof[r][0] * v[0] + cof[r][1] * v[1] + cof[r][2] * v[2])
                                });
                                let l = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
                                if l > 0.0 && l.is_finite() {
                                    w.map(|x| (x / l) as f32)
                                } else {
                                    [0.0, 0.0, 1.0]
                                }
                            })
                            .collect()
                    }
                    None => {
                        let local: Vec<[u32; 3]> = tris.clone();
                        smooth_normals(&world_p, &local)
                    }
                };
                match prim.get(&::gltf::Semantic::TexCoords(tc_set)) {
                    Some(acc) => {
                        any_uv = true;
                        let (t, _) =
                            self.read_accessor(&acc, &[Dimensions::Vec2], &format!("{what} TEXCOORD_{tc_set}"))?;
                        if t.len() / 2 != nv {
                            return Err(self.fail(format!("{what}: {} uvs for {nv} positions", t.len() / 2)));
                        }
                        uvs.extend(t.chunks_exact(2).map(|c| [c[0] as f32, 1.0 - c[1] as f32]));
                    }
                    None => uvs.extend(std::iter::repeat_n([0.0f32; 2], nv)),
                }
                match prim.get(&::gltf::Semantic::Colors(0)) {
                    Some(acc) => {
                        any_c = true;
                        let (c, k) = self.read_accessor(
                            &acc,
                            &[Dimensions::Vec3, Dimensions::Vec4],
                            &format!("{what} COLOR_0"),
                        )?;
                        if c.len() / k != nv {
                            return Err(self.fail(format!("{what}: {} colours for {nv} positions", c.len() / k)));
                        }
                        colors.extend(
                            c.chunks_exact(k).map(|c| {
                                [c[0] as f32, c[1] as f32, c[2] as f32, if k == 4 { c[3] as f32 } else { 1.0 }]
                            }),
                        );
                    }
                    None => colors.extend(std::iter::repeat_n([1.0f32; 4], nv)),
                }
                normals.extend(prim_n);
                mesh.positions.extend(world_p);
                mesh.triangles.extend(tris.iter().map(|t| t.map(|i| i + first as u32)));
                mesh.triangle_material.extend(std::iter::repeat_n(mid, tris.len()));
            }
        }
        if mesh.triangles.is_empty() {
            return Err(self.fail("no triangles in the scene".into()));
        }
        if any_n {
            mesh.normals = Some(normals);
        }
        if any_uv {
            mesh.uvs = Some(uvs);
        }
        if any_c {
            mesh.colors = Some(colors);
        }
        Ok(mesh)
    }
}

// ---------------------------------------------------------------------------------------------
// Writing

/// Builds the GLB bytes of `mesh`: one node, one glTF mesh with a primitive per material (all
/// sharing the vertex accessors), metallic-roughness materials, base-colour textures embedded as
/// PNG, vertex colours as float `COLOR_0`. Normals are written unit length (recomputed where a
/// stored normal is zero or not finite). `path` names the target in errors.
pub fn to_glb(mesh: &Mesh, path: &Path) -> Result<Vec<u8>> {
    use serde_json::{json, Value};
    mesh.validate(path)?;
    if mesh.triangles.is_empty() {
        return Err(Error::format(path, "cannot write a mesh without triangles"));
    }
    let mut bin: Vec<u8> = Vec::new();
    let mut views: Vec<Value> = Vec::new();
    let mut accessors: Vec<Value> = Vec::new();
    let mut push_view = |bin: &mut Vec<u8>, data: &[u8], target: Option<u32>| -> usize {
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
        let mut v = json!({ "buffer": 0, "byteOffset": bin.len(), "byteLength": data.len() });
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        bin.extend_from_slice(data);
        views.push(v);
        views.len() - 1
    };
    let f32_bytes = |v: &mut dyn Iterator<Item = f32>| -> Vec<u8> { v.flat_map(|x| x.to_le_bytes()).collect() };
    let minmax = |rows: &mut dyn Iterator<Item = Vec<f32>>| -> (Vec<f32>, Vec<f32>) {
        let mut lo: Vec<f32> = Vec::new();
        let mut hi: Vec<f32> = Vec::new();
        for r in rows {
            if lo.is_empty() {
                lo = r.clone();
                hi = r;
                continue;
            }
            for k in 0..r.len() {
                lo[k] = lo[k].min(r[k]);
                hi[k] = hi[k].max(r[k]);
            }
        }
        (lo, hi)
    };
    const ARRAY: u32 = 34962;
    const ELEMENT: u32 = 34963;
    let n = mesh.positions.len();
    let mut attrs = serde_json::Map::new();

    let pv = push_view(&mut bin, &f32_bytes(&mut mesh.positions.iter().flatten().copied()), Some(ARRAY));
    let (lo, hi) = minmax(&mut mesh.positions.iter().map(|p| p.to_vec()));
    accessors
        .push(json!({ "bufferView": pv, "componentType": 5126, "count": n, "type": "VEC3", "min": lo, "max": hi }));
    attrs.insert("POSITION".into(), json!(accessors.len() - 1));

    let normals: Vec<[f32; 3]> = match &mesh.normals {
        Some(nr) => {
            let mut smooth: Option<Vec<[f32; 3]>> = None;
            nr.iter()
                .enumerate()
                .map(|(i, v)| {
                    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    if l > 1e-12 && l.is_finite() {
                        [v[0] / l, v[1] / l, v[2] / l]
                    } else {
                        smooth.get_or_insert_with(|| mesh.compute_normals())[i]
                    }
                })
                .collect()
        }
        None => Vec::new(),
    };
    if !normals.is_empty() {
        let nv = push_view(&mut bin, &f32_bytes(&mut normals.iter().flatten().copied()), Some(ARRAY));
        accessors.push(json!({ "bufferView": nv, "componentType": 5126, "count": n, "type": "VEC3" }));
        attrs.insert("NORMAL".into(), json!(accessors.len() - 1));
    }
    if let Some(uv) = &mesh.uvs {
        let ok = |x: f32| if x.is_finite() { x } else { 0.0 };
        let flipped: Vec<f32> = uv.iter().flat_map(|t| [ok(t[0]), 1.0 - ok(t[1])]).collect();
        let tv = push_view(&mut bin, &f32_bytes(&mut flipped.iter().copied()), Some(ARRAY));
        accessors.push(json!({ "bufferView": tv, "componentType": 5126, "count": n, "type": "VEC2" }));
        attrs.insert("TEXCOORD_0".into(), json!(accessors.len() - 1));
    }
    if let Some(c) = &mesh.colors {
        let cl = |x: f32| if x.is_finite() { x.clamp(0.0, 1.0) } else { 0.0 };
        let cv = push_view(&mut bin, &f32_bytes(&mut c.iter().flat_map(|c| c.map(cl))), Some(ARRAY));
        accessors.push(json!({ "bufferView": cv, "componentType": 5126, "count": n, "type": "VEC4" }));
        attrs.insert("COLOR_0".into(), json!(accessors.len() - 1));
    }

    // Materials, textures, images.
    let nmat = mesh.materials.len().max(1);
    let names = super::obj::material_names(mesh);
    let (mut materials, mut textures, mut images) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..nmat {
        let mat = mesh.materials.get(i).cloned().unwrap_or_default();
        let cl = |x: f32| if x.is_finite() { x.clamp(0.0, 1.0) } else { 1.0 };
        let mut pbr = json!({
            "baseColorFactor": mat.base_color.map(cl),
            "metallicFactor": cl(mat.metallic),
            "roughnessFactor": cl(mat.roughness),
        });
        if let (Some(tex), true) = (&mat.base_color_texture, mesh.uvs.is_some()) {
            let png = texture::encode_png(tex, path)?;
            let iv = push_view(&mut bin, &png, None);
            images.push(json!({ "bufferView": iv, "mimeType": "image/png" }));
            textures.push(json!({ "sampler": 0, "source": images.len() - 1 }));
            pbr["baseColorTexture"] = json!({ "index": textures.len() - 1 });
        }
        if let (Some(tex), true) = (&mat.metallic_roughness_texture, mesh.uvs.is_some()) {
            let png = texture::encode_png(tex, path)?;
            let iv = push_view(&mut bin, &png, None);
            images.push(json!({ "bufferView": iv, "mimeType": "image/png" }));
            textures.push(json!({ "sampler": 0, "source": images.len() - 1 }));
            pbr["metallicRoughnessTexture"] = json!({ "index": textures.len() - 1 });
        }
        let mut m = json!({ "name": names[i], "pbrMetallicRoughness": pbr });
        if mat.base_color[3] < 1.0 {
            m["alphaMode"] = json!("BLEND");
        }
        materials.push(m);
    }

    // One primitive per used material; indices grouped by material, in triangle order.
    let mut by_mat: Vec<Vec<u32>> = vec![Vec::new(); nmat];
    for (ti, t) in mesh.triangles.iter().enumerate() {
        by_mat[mesh.material_of(ti).min(nmat - 1)].extend_from_slice(t);
    }
    let mut prims = Vec::new();
    for (mi, idx) in by_mat.iter().enumerate() {
        if idx.is_empty() {
            continue;
        }
        let iv = push_view(&mut bin, &idx.iter().flat_map(|i| i.to_le_bytes()).collect::<Vec<u8>>(), Some(ELEMENT));
        let (lo, hi) = (idx.iter().min().copied().unwrap_or(0), idx.iter().max().copied().unwrap_or(0));
        accessors.push(json!({ "bufferView": iv, "componentType": 5125, "count": idx.len(), "type": "SCALAR", "min": [lo], "max": [hi] }));
        prims.push(json!({ "attributes": attrs, "indices": accessors.len() - 1, "material": mi, "mode": 4 }));
    }
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let mut root = json!({
        "asset": { "version": "2.0", "generator": "dimer" },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": "mesh" }],
        "meshes": [{ "primitives": prims }],
        "materials": materials,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{ "byteLength": bin.len() }],
    });
    if !textures.is_empty() {
        root["textures"] = json!(textures);
        root["images"] = json!(images);
        root["samplers"] = json!([{ "magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497 }]);
    }
    let mut js = serde_json::to_vec(&root).map_err(|e| Error::format(path, format!("JSON: {e}")))?;
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&GLB_MAGIC.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&js);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
    out.extend_from_slice(&bin);
    Ok(out)
}

/// Writes `mesh` as GLB, atomically.
pub fn save_glb(mesh: &Mesh, path: &Path) -> Result<()> {
    let bytes = to_glb(mesh, path)?;
    crate::io::write_file(path, &bytes)
}
