//! Mesh loading and the DiMeR normalisation.

mod common;

use common::{shared_meshes, tmp_dir};
use dimer::mesh::{obj, Mesh};
use std::path::Path;

#[test]
fn obj_quads_and_negative_indices_are_triangulated() {
    let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\nf -4/1 -3/1 -2/2 -1/2\n";
    let m = obj::parse(text, Path::new("mem.obj")).unwrap();
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.positions.len(), 4);
    assert!((m.area() - 1.0).abs() < 1e-9);
    assert!(m.uvs.is_some() && m.normals.is_none());
}

#[test]
fn bad_obj_files_name_the_file_and_line() {
    for (text, want) in [
        ("v 0 0 0\nv 1 0 0\nf 1 2 3\n", "line 3: vertex index 3 out of range"),
        ("v 0 0 nan_x\n", "line 1: bad vertex"),
        ("v 0 0 0\n", "no faces"),
        ("v 0 0 0\nv 1 1 1\nf 1 2\n", "face with 2 corners"),
    ] {
        let e = obj::parse(text, Path::new("bad.obj")).unwrap_err().to_string();
        assert!(e.contains("bad.obj") && e.contains(want), "{e}");
    }
    let e = Mesh::load("/nonexistent/x.obj").unwrap_err().to_string();
    assert!(e.contains("/nonexistent/x.obj"), "{e}");
    let nan = obj::parse("v 0 0 NaN\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", Path::new("nan.obj")).unwrap();
    let e = nan.validate(Path::new("nan.obj")).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
}

#[test]
fn real_meshes_normalise_into_the_unit_box() {
    let Some(dir) = shared_meshes() else { return };
    for name in ["spot/spot.obj", "shape_bunny/bunny.obj", "shape_torus/torus.obj"] {
        let p = dir.join(name);
        let mut m = Mesh::load(&p).unwrap();
        m.normalize();
        let (lo, hi) = m.bounds().unwrap();
        let ext = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max);
        assert!((ext - 2.0).abs() < 1e-5, "{name}: longest side {ext}");
        for k in 0..3 {
            assert!(((lo[k] + hi[k]) * 0.5).abs() < 1e-5, "{name}: centre off on axis {k}");
        }
    }
}

#[test]
fn frame_conversions_invert_and_keep_outward_orientation() {
    let mut m = Mesh::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj")).unwrap();
    m.normalize();
    let v0 = m.volume();
    assert!(v0 > 0.0, "spot is outward-oriented");
    let orig = m.clone();
    m.from_triplane_frame();
    assert!((m.volume() - v0).abs() < 1e-9 * v0.abs().max(1.0), "orientation kept through the reflection");
    m.to_triplane_frame();
    assert_eq!(m, orig);
}

// ---------------------------------------------------------------------------------------------
// Helpers

use dimer::io::image::{linear_to_srgb8, srgb8_to_linear};
use dimer::mesh::{gltf as mgltf, ply, LoadOptions, Material, Texture};
use std::path::PathBuf;
use std::process::Command;

fn spot_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj")
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// A UV sphere with per-vertex uvs, quantised sRGB vertex colours and two materials (upper
/// half textured with a generated 8×4 texture, lower half a plain colour).
fn generated_mesh(textured: bool, colored: bool) -> Mesh {
    let (nu, nv) = (16u32, 9u32);
    let mut m = Mesh::default();
    let mut uvs = Vec::new();
    let mut cols = Vec::new();
    for j in 0..=nv {
        for i in 0..=nu {
            let (u, v) = (i as f32 / nu as f32, j as f32 / nv as f32);
            let (th, ph) = (u * std::f32::consts::TAU, v * std::f32::consts::PI);
            m.positions.push([ph.sin() * th.cos() * 1.5, ph.cos() * 0.75 + 0.25, ph.sin() * th.sin()]);
            uvs.push([u, 1.0 - v]);
            let q = |x: u32| srgb8_to_linear((x % 256) as u8);
            cols.push([q(i * 15), q(j * 27), q(i * j * 7 + 3), 1.0]);
        }
    }
    let id = |i: u32, j: u32| j * (nu + 1) + i;
    for j in 0..nv {
        for i in 0..nu {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            let mat = (j >= nv / 2) as u32;
            for t in [[a, c, b], [a, d, c]] {
                let [p, q, r] = t.map(|k| m.positions[k as usize]);
                let e1 = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
                let e2 = [r[0] - p[0], r[1] - p[1], r[2] - p[2]];
                let cr = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
                if cr.iter().map(|x| x * x).sum::<f32>() > 1e-12 {
                    m.triangles.push(t);
                    m.triangle_material.push(mat);
                }
            }
        }
    }
    m.normals = Some(m.compute_normals());
    m.uvs = Some(uvs);
    if colored {
        m.colors = Some(cols);
    }
    let tex = Texture { width: 8, height: 4, rgba8: (0..8 * 4 * 4).map(|k| (k * 37 % 251) as u8 | 1).collect() };
    m.materials = vec![
        Material {
            name: "top".into(),
            base_color: [1.0, 0.9, 0.8, 1.0],
            base_color_texture: textured.then_some(tex),
            metallic: 0.0,
            roughness: 0.5,
            metallic_roughness_texture: None,
        },
        Material {
            name: "bottom".into(),
            base_color: [0.2, 0.4, 0.6, 1.0],
            base_color_texture: None,
            metallic: 0.25,
            roughness: 0.75,
            metallic_roughness_texture: None,
        },
    ];
    m.validate(Path::new("generated")).unwrap();
    m
}

/// Per-triangle corner data, independent of vertex order.
fn corners(m: &Mesh) -> Vec<[[f32; 3]; 3]> {
    m.triangles.iter().map(|t| t.map(|i| m.positions[i as usize])).collect()
}

fn assert_same_surface(a: &Mesh, b: &Mesh, what: &str, check_uv: bool, check_color: bool) {
    assert_eq!(a.triangles.len(), b.triangles.len(), "{what}: triangle count");
    assert_eq!(corners(a), corners(b), "{what}: corner positions");
    for (ti, (ta, tb)) in a.triangles.iter().zip(&b.triangles).enumerate() {
        for k in 0..3 {
            let (ia, ib) = (ta[k] as usize, tb[k] as usize);
            if check_uv {
                let (ua, ub) = (a.uvs.as_ref().unwrap()[ia], b.uvs.as_ref().unwrap()[ib]);
                assert!(
                    (ua[0] - ub[0]).abs() < 1e-6 && (ua[1] - ub[1]).abs() < 1e-6,
                    "{what}: tri {ti} uv {ua:?} vs {ub:?}"
                );
            }
            if check_color {
                let (ca, cb) = (a.colors.as_ref().unwrap()[ia], b.colors.as_ref().unwrap()[ib]);
                assert!(
                    ca.iter().zip(cb).all(|(x, y)| (x - y).abs() < 1e-6),
                    "{what}: tri {ti} colour {ca:?} vs {cb:?}"
                );
            }
        }
        // Material appearance through the public sampler, at the centroid.
        let (ca, cb) = (a.base_color_at(ti, [1.0 / 3.0; 3]), b.base_color_at(ti, [1.0 / 3.0; 3]));
        if check_uv {
            assert!(
                ca.iter().zip(cb).all(|(x, y)| (x - y).abs() < 1e-4),
                "{what}: tri {ti} base colour {ca:?} vs {cb:?}"
            );
        }
    }
}

fn node_validator() -> Option<PathBuf> {
    if Command::new("node").arg("--version").output().is_err() {
        eprintln!("skipping glTF validation: node is absent (apt-get install nodejs npm; tools/setup.sh)");
        return None;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(
        root.join("tools/node/node_modules/gltf-validator").is_dir(),
        "node is present but gltf-validator is not installed: run tools/setup.sh"
    );
    Some(root.join("tools/validate_gltf.mjs"))
}

// ---------------------------------------------------------------------------------------------
// Shared real meshes, cross-checked with trimesh

fn shared_mesh_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut subs: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    subs.sort();
    for d in subs {
        let mut files: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("obj" | "gltf" | "glb" | "ply")))
            .collect();
        files.sort();
        out.extend(files);
    }
    out
}

#[test]
fn every_shared_mesh_loads_and_matches_trimesh() {
    let Some(dir) = shared_meshes() else { return };
    let files = shared_mesh_files(&dir);
    assert!(files.len() >= 17, "expected the 17 shared meshes, found {}", files.len());
    let mut loaded = Vec::new();
    for f in &files {
        let (m, warnings) = Mesh::load_with(f, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert!(m.triangles.len() >= 100, "{}: only {} triangles", f.display(), m.triangles.len());
        assert!(m.area() > 0.0);
        for w in &warnings {
            eprintln!("{}: warning: {w}", f.display());
        }
        loaded.push(m);
    }
    // Textures where the data README says so.
    let folder = |f: &Path| f.parent().unwrap().file_name().unwrap().to_string_lossy().into_owned();
    for (f, m) in files.iter().zip(&loaded) {
        let name = folder(f);
        let textured = m.materials.iter().filter(|x| x.base_color_texture.is_some()).count();
        let want = match name.as_str() {
            "armchair" => 2,
            "spot" | "bob" | "avocado" | "duck" | "pizza" => 1,
            n if n.starts_with("hope_") => 1,
            "milk_truck" => 1,
            _ => 0,
        };
        assert!(textured >= want, "{name}: {textured} textured materials, want ≥ {want}");
        if want > 0 {
            assert!(m.uvs.is_some(), "{name}: textured but no uvs");
        }
        if name.starts_with("shape_") {
            assert_eq!(textured, 0, "{name}");
        }
    }
    let pizza = &loaded[files.iter().position(|f| folder(f) == "pizza").unwrap()];
    assert_eq!(pizza.materials.len(), 2, "pizza: toppings + dough");
    let dough = pizza.materials.iter().find(|m| m.name == "dough").unwrap();
    assert!(dough.base_color_texture.is_none() && (dough.base_color[1] - 0.548715).abs() < 1e-6);
    let truck = &loaded[files.iter().position(|f| folder(f) == "milk_truck").unwrap()];
    assert!(truck.materials.len() >= 3, "milk truck has several materials");

    // Independent counts and bounds from trimesh.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/mesh_stats.py");
    let out = match Command::new("python3").arg(&script).args(&files).output() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("skipping the trimesh cross-check: python3 cannot run: {e}");
            return;
        }
    };
    if out.status.code() == Some(3) {
        eprintln!("skipping the trimesh cross-check: {}", String::from_utf8_lossy(&out.stderr).trim());
        return;
    }
    assert!(out.status.success(), "mesh_stats.py failed: {}", String::from_utf8_lossy(&out.stderr));
    let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut uv_checked = 0;
    for (i, (f, m)) in files.iter().zip(&loaded).enumerate() {
        let s = &stats[i];
        let name = f.display();
        assert_eq!(m.triangles.len() as u64, s["triangles"].as_u64().unwrap(), "{name}: triangles vs trimesh");
        let mut distinct: Vec<[u32; 3]> =
            m.triangles.iter().flatten().map(|&v| m.positions[v as usize].map(f32::to_bits)).collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(
            distinct.len() as u64,
            s["distinct_positions"].as_u64().unwrap(),
            "{name}: distinct positions vs trimesh"
        );
        let (lo, hi) = m.bounds().unwrap();
        let ext = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max) as f64;
        for k in 0..3 {
            let (tl, th) = (s["min"][k].as_f64().unwrap(), s["max"][k].as_f64().unwrap());
            assert!(
                (lo[k] as f64 - tl).abs() <= 1e-5 * ext && (hi[k] as f64 - th).abs() <= 1e-5 * ext,
                "{name}: bounds axis {k}: {lo:?}..{hi:?} vs trimesh {tl}..{th}"
            );
        }
        // The uv convention (glTF's v flipped into OBJ's) agrees with trimesh's. Only for one
        // material: trimesh packs several textures into an atlas when it concatenates.
        if let (Some(uvs), Some(tu), 1) = (&m.uvs, s["uv_mean"].as_array(), m.materials.len()) {
            let n = (m.triangles.len() * 3) as f64;
            for k in 0..2 {
                let ours = m.triangles.iter().flatten().map(|&v| uvs[v as usize][k] as f64).sum::<f64>() / n;
                let theirs = tu[k].as_f64().unwrap();
                assert!((ours - theirs).abs() < 1e-4, "{name}: mean uv[{k}] {ours} vs trimesh {theirs}");
            }
            uv_checked += 1;
        }
        let ta = s["area"].as_f64().unwrap();
        assert!((m.area() - ta).abs() <= 1e-4 * ta, "{name}: area {} vs trimesh {ta}", m.area());
    }
    eprintln!("trimesh cross-check: {} meshes, uvs compared on {uv_checked}", files.len());
    assert!(uv_checked >= 5, "trimesh gave uvs for only {uv_checked} meshes");
}

// ---------------------------------------------------------------------------------------------
// Writers: round trips and the Khronos validator

#[test]
fn round_trips_keep_geometry_colours_and_texture_pixels() {
    let dir = tmp_dir("roundtrip");
    let spot = Mesh::load(spot_path()).unwrap();
    let spot_tex = spot.materials[0].base_color_texture.clone().expect("spot is textured");
    let gen_tex = generated_mesh(true, false);
    let gen_col = generated_mesh(false, true);
    for (label, m) in [("spot", &spot), ("gen_tex", &gen_tex), ("gen_col", &gen_col)] {
        for ext in ["glb", "obj", "ply"] {
            let p = dir.join(format!("{label}.{ext}"));
            m.save(&p).unwrap();
            let back = Mesh::load(&p).unwrap_or_else(|e| panic!("{e}"));
            let what = format!("{label}.{ext}");
            // PLY carries no materials: compare colours and geometry only there.
            let materials = ext != "ply";
            assert_same_surface(m, &back, &what, materials, m.colors.is_some());
            if materials {
                let used: Vec<usize> = (0..m.triangles.len()).map(|t| m.material_of(t)).collect();
                let used_back: Vec<usize> = (0..back.triangles.len()).map(|t| back.material_of(t)).collect();
                for (t, (&a, &b)) in used.iter().zip(&used_back).enumerate() {
                    let (ma, mb) = (&m.materials[a], &back.materials[b]);
                    assert_eq!(ma.base_color, mb.base_color, "{what}: tri {t} factor");
                    assert_eq!(ma.base_color_texture, mb.base_color_texture, "{what}: tri {t} texture pixels");
                }
            }
            if let (Some(na), true) = (m.normals.as_ref(), ext != "obj") {
                let nb = back.normals.as_ref().unwrap();
                for (ta, tb) in m.triangles.iter().zip(&back.triangles) {
                    for k in 0..3 {
                        let (x, y) = (na[ta[k] as usize], nb[tb[k] as usize]);
                        let l = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
                        assert!((0..3).all(|c| (x[c] / l - y[c]).abs() < 1e-5), "{what}: normal {x:?} vs {y:?}");
                    }
                }
            }
        }
    }
    // The spot texture really went through PNG encoding and decoding unchanged.
    let back = Mesh::load(dir.join("spot.glb")).unwrap();
    assert_eq!(back.materials[0].base_color_texture.as_ref(), Some(&spot_tex));
    assert!(dir.join("spot.mtl").is_file() && dir.join("spot_initialShadingGroup.png").is_file());
    // No temporary files left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn written_glbs_pass_the_khronos_validator() {
    let Some(script) = node_validator() else { return };
    let dir = tmp_dir("validator");
    let mut files = Vec::new();
    let spot = Mesh::load(spot_path()).unwrap();
    let mut spot_col = spot.clone();
    spot_col.materials.clear();
    spot_col.triangle_material.clear();
    spot_col.uvs = None;
    spot_col.colors = Some(
        spot.positions.iter().map(|p| [p[0].abs().min(1.0), p[1].abs().min(1.0), p[2].abs().min(1.0), 1.0]).collect(),
    );
    let mut bare = generated_mesh(false, false);
    bare.normals = None;
    bare.uvs = None;
    bare.materials.clear();
    bare.triangle_material.clear();
    for (name, m) in [
        ("spot_textured", spot),
        ("spot_vertex_colours", spot_col),
        ("generated_textured", generated_mesh(true, false)),
        ("generated_coloured", generated_mesh(true, true)),
        ("generated_bare", bare),
    ] {
        let p = dir.join(format!("{name}.glb"));
        m.save(&p).unwrap();
        files.push(p);
    }
    if let Some(sh) = shared_meshes() {
        for f in ["duck/Duck.glb", "milk_truck/CesiumMilkTruck.glb", "pizza/pizza.obj", "armchair/armchair.gltf"] {
            let m = Mesh::load(sh.join(f)).unwrap();
            let p = dir.join(format!("{}.glb", f.split('/').next().unwrap()));
            m.save(&p).unwrap();
            files.push(p);
        }
    }
    let out = Command::new("node").arg(&script).args(&files).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let reports: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(reports.len(), files.len(), "validator output: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    for (f, r) in files.iter().zip(&reports) {
        let issues = &r["issues"];
        eprintln!(
            "{}: {} errors, {} warnings, {} infos",
            f.display(),
            issues["numErrors"],
            issues["numWarnings"],
            issues["numInfos"]
        );
        assert_eq!(issues["numErrors"].as_u64(), Some(0), "{}: {}", f.display(), issues["messages"]);
        assert_eq!(issues["numWarnings"].as_u64(), Some(0), "{}: {}", f.display(), issues["messages"]);
    }
    assert!(out.status.success());
    // The validator itself rejects a broken file (the check can fail).
    let mut bad = std::fs::read(&files[0]).unwrap();
    bad.truncate(bad.len() - 100);
    std::fs::write(dir.join("broken.glb"), &bad).unwrap();
    let out = Command::new("node").arg(&script).arg(dir.join("broken.glb")).output().unwrap();
    assert!(!out.status.success(), "a truncated GLB must not validate");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// glTF specifics: scene graph, embedded and external buffers, bad files

fn b64(data: &[u8]) -> String {
    const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// One triangle (positions, normals +Z, u16 indices) in a buffer; `nodes` JSON supplied.
fn tri_gltf(buffer_uri: &str, indices: [u16; 3], pos: [[f32; 3]; 3], nodes: &str, roots: &str) -> (String, Vec<u8>) {
    let mut bin = Vec::new();
    pos.iter().flatten().for_each(|x| bin.extend_from_slice(&x.to_le_bytes()));
    for _ in 0..3 {
        [0.0f32, 0.0, 1.0].iter().for_each(|x| bin.extend_from_slice(&x.to_le_bytes()));
    }
    indices.iter().for_each(|i| bin.extend_from_slice(&i.to_le_bytes()));
    bin.extend_from_slice(&[0, 0]);
    let uri = if buffer_uri.is_empty() {
        format!("data:application/octet-stream;base64,{}", b64(&bin))
    } else {
        buffer_uri.to_string()
    };
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":{roots}}}],"nodes":{nodes},
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"NORMAL":1}},"indices":2,"material":0}}]}}],
        "materials":[{{"name":"red","pbrMetallicRoughness":{{"baseColorFactor":[1,0,0,1],"metallicFactor":0.5}}}}],
        "accessors":[
          {{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}},
          {{"bufferView":0,"byteOffset":36,"componentType":5126,"count":3,"type":"VEC3"}},
          {{"bufferView":1,"componentType":5123,"count":3,"type":"SCALAR"}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":72}},{{"buffer":0,"byteOffset":72,"byteLength":6}}],
        "buffers":[{{"byteLength":{},"uri":"{uri}"}}]}}"#,
        bin.len()
    );
    (json, bin)
}

const TRI: [[f32; 3]; 3] = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

#[test]
fn gltf_scene_graph_transforms_and_mirrors() {
    let nodes = r#"[{"translation":[10,0,0],"children":[1]},{"scale":[2,2,2],"mesh":0},
        {"matrix":[-1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,5,1],"mesh":0},
        {"rotation":[0,0,0.7071067811865476,0.7071067811865476],"mesh":0}]"#;
    let (json, _) = tri_gltf("", [0, 1, 2], TRI, nodes, "[0,2,3]");
    let dir = tmp_dir("gltf-graph");
    let p = dir.join("graph.gltf");
    std::fs::write(&p, &json).unwrap();
    let m = Mesh::load(&p).unwrap();
    assert_eq!(m.triangles.len(), 3, "three instances of one triangle");
    assert_eq!(m.materials.len(), 1);
    assert_eq!(m.materials[0].base_color, [1.0, 0.0, 0.0, 1.0]);
    assert_eq!(m.materials[0].metallic, 0.5);
    let c = corners(&m);
    let close = |a: [f32; 3], b: [f32; 3]| (0..3).all(|k| (a[k] - b[k]).abs() < 1e-6);
    // translate(10) ∘ scale(2)
    assert!(close(c[0][1], [12.0, 0.0, 0.0]) && close(c[0][2], [10.0, 2.0, 0.0]), "{:?}", c[0]);
    // mirror x, then z + 5: the triangle is reversed to stay consistent with its normal
    assert!(c[1].iter().any(|&q| close(q, [-1.0, 0.0, 5.0])) && c[1].iter().all(|q| (q[2] - 5.0).abs() < 1e-6));
    // 90° about z: (1,0,0) → (0,1,0)
    assert!(close(c[2][1], [0.0, 1.0, 0.0]) && close(c[2][2], [-1.0, 0.0, 0.0]), "{:?}", c[2]);
    let n = m.normals.as_ref().unwrap();
    for (ti, t) in m.triangles.iter().enumerate() {
        let [a, b, cc] = c[ti];
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
        let g = e1[0] * e2[1] - e1[1] * e2[0];
        let nz = n[t[0] as usize][2];
        assert!(g > 0.0 && (nz - 1.0).abs() < 1e-6, "triangle {ti}: winding z {g}, normal z {nz}");
    }
    // External buffer: the same scene with tri.bin beside it; then missing.
    let (json, bin) = tri_gltf("tri%20data.bin", [0, 1, 2], TRI, nodes, "[0,2,3]");
    std::fs::write(dir.join("ext.gltf"), &json).unwrap();
    std::fs::write(dir.join("tri data.bin"), &bin).unwrap();
    let ext = Mesh::load(dir.join("ext.gltf")).unwrap();
    assert_eq!(corners(&ext), c);
    std::fs::remove_file(dir.join("tri data.bin")).unwrap();
    let e = Mesh::load(dir.join("ext.gltf")).unwrap_err().to_string();
    assert!(e.contains("ext.gltf") && e.contains("tri data.bin"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_gltf_and_glb_files_name_the_file_and_problem() {
    let dir = tmp_dir("gltf-bad");
    let opts = LoadOptions::default();
    let parse = |bytes: &[u8], name: &str| {
        mgltf::parse(bytes, None, Path::new(name), &opts, &mut Vec::new()).map(|_| ()).unwrap_err().to_string()
    };
    let nodes = r#"[{"mesh":0}]"#;
    let (json, _) = tri_gltf("", [0, 1, 7], TRI, nodes, "[0]");
    let e = parse(json.as_bytes(), "idx.gltf");
    assert!(e.contains("idx.gltf") && e.contains("index 2 is 7, past the 3 vertices"), "{e}");
    let (json, _) = tri_gltf("", [0, 1, 2], [[0.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]], nodes, "[0]");
    std::fs::write(dir.join("nan.gltf"), &json).unwrap();
    let e = Mesh::load(dir.join("nan.gltf")).unwrap_err().to_string();
    assert!(e.contains("nan.gltf") && e.contains("vertex 1 is not finite"), "{e}");
    let e = parse(b"{\"asset\":{\"version\":\"2.0\"}, \"meshes\": [", "json.gltf");
    assert!(e.contains("json.gltf") && e.contains("invalid glTF JSON"), "{e}");
    let e = parse(br#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[3]}]}"#, "ref.gltf");
    assert!(e.contains("ref.gltf") && e.contains("invalid glTF"), "{e}");

    let glb = mgltf::to_glb(&generated_mesh(true, true), Path::new("g.glb")).unwrap();
    assert!(mgltf::parse(&glb, None, Path::new("g.glb"), &opts, &mut Vec::new()).is_ok());
    for cut in [5, 11, 16, 40, glb.len() / 2, glb.len() - 1] {
        let e = parse(&glb[..cut], "cut.glb");
        assert!(e.contains("cut.glb") && e.contains("truncated"), "cut at {cut}: {e}");
    }
    let mut bad = glb.clone();
    bad[0] = b'X';
    let e = parse(&bad, "magic.glb");
    assert!(e.contains("magic.glb") && e.contains("bad magic"), "{e}");
    let mut v1 = glb.clone();
    v1[4] = 1;
    assert!(parse(&v1, "v1.glb").contains("version 1"));
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Missing textures: an error naming the file, or a warning with `lenient`

#[test]
fn missing_textures_and_mtl_are_errors_unless_lenient() {
    let dir = tmp_dir("missing-tex");
    let src = spot_path();
    std::fs::copy(&src, dir.join("spot.obj")).unwrap();
    std::fs::copy(src.with_extension("mtl"), dir.join("spot.mtl")).unwrap();
    let e = Mesh::load(dir.join("spot.obj")).unwrap_err().to_string();
    assert!(e.contains("spot.obj") && e.contains("spot_texture.png"), "{e}");
    let (m, w) = Mesh::load_with(dir.join("spot.obj"), &LoadOptions { lenient: true }).unwrap();
    assert!(m.materials[0].base_color_texture.is_none());
    assert!(w.iter().any(|w| w.contains("spot_texture.png")), "{w:?}");
    std::fs::remove_file(dir.join("spot.mtl")).unwrap();
    let e = Mesh::load(dir.join("spot.obj")).unwrap_err().to_string();
    assert!(e.contains("spot.mtl"), "{e}");
    let (_, w) = Mesh::load_with(dir.join("spot.obj"), &LoadOptions { lenient: true }).unwrap();
    assert!(w.iter().any(|w| w.contains("spot.mtl")), "{w:?}");
    // A corrupt texture is an error as well.
    std::fs::copy(src.with_extension("mtl"), dir.join("spot.mtl")).unwrap();
    std::fs::write(dir.join("spot_texture.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = Mesh::load(dir.join("spot.obj")).unwrap_err().to_string();
    assert!(e.contains("spot_texture.png") && e.contains("decode"), "{e}");
    // glTF with an external image that is missing.
    if let Some(sh) = shared_meshes() {
        let a = dir.join("avocado");
        std::fs::create_dir_all(&a).unwrap();
        for f in ["avocado.gltf", "avocado.bin"] {
            std::fs::copy(sh.join("avocado").join(f), a.join(f)).unwrap();
        }
        let e = Mesh::load(a.join("avocado.gltf")).unwrap_err().to_string();
        assert!(e.contains("avocado.gltf") && e.contains("Avocado_baseColor.png"), "{e}");
        let (m, w) = Mesh::load_with(a.join("avocado.gltf"), &LoadOptions { lenient: true }).unwrap();
        assert!(m.materials.iter().all(|m| m.base_color_texture.is_none()) && !w.is_empty());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// PLY: three encodings, colours, polygons, bad headers

fn ply_bytes(fmt: &str, float_colours: bool) -> Vec<u8> {
    let verts: [[f32; 3]; 6] =
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.5, 0.0], [0.5, 0.5, 1.5]];
    let cols: [[u8; 3]; 6] = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [200, 100, 50], [128, 128, 128]];
    let faces: Vec<Vec<i32>> = vec![vec![0, 1, 2, 3], vec![1, 4, 2], vec![0, 1, 5, 2, 3]];
    let ct = if float_colours { "float" } else { "uchar" };
    let mut h = format!(
        "ply\r\nformat {fmt} 1.0\ncomment test\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\nproperty {ct} red\nproperty {ct} green\nproperty {ct} blue\nproperty double quality\n\
         element face 3\nproperty list uchar int vertex_indices\nproperty uchar flags\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n"
    );
    if fmt == "ascii" {
        for (v, c) in verts.iter().zip(cols) {
            let c = if float_colours {
                c.map(|x| format!("{}", x as f32 / 255.0)).join(" ")
            } else {
                c.map(|x| x.to_string()).join(" ")
            };
            h += &format!("{} {} {} {c} 0.5\n", v[0], v[1], v[2]);
        }
        for f in &faces {
            h += &format!("{} {} 7\n", f.len(), f.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(" "));
        }
        h += "0 1\n";
        return h.into_bytes();
    }
    let be = fmt == "binary_big_endian";
    let mut b = h.into_bytes();
    let f32b = |x: f32| if be { x.to_be_bytes() } else { x.to_le_bytes() };
    for (v, c) in verts.iter().zip(cols) {
        v.iter().for_each(|&x| b.extend_from_slice(&f32b(x)));
        for x in c {
            if float_colours {
                b.extend_from_slice(&f32b(x as f32 / 255.0));
            } else {
                b.push(x);
            }
        }
        b.extend_from_slice(&if be { 0.5f64.to_be_bytes() } else { 0.5f64.to_le_bytes() });
    }
    for f in &faces {
        b.push(f.len() as u8);
        f.iter().for_each(|&i| b.extend_from_slice(&if be { i.to_be_bytes() } else { i.to_le_bytes() }));
        b.push(7);
    }
    for i in [0i32, 1] {
        b.extend_from_slice(&if be { i.to_be_bytes() } else { i.to_le_bytes() });
    }
    b
}

#[test]
fn ply_encodings_agree_and_polygons_are_fanned() {
    let reference = ply::parse(&ply_bytes("ascii", false), Path::new("a.ply")).unwrap();
    assert_eq!(reference.positions.len(), 6);
    assert_eq!(reference.triangles.len(), 2 + 1 + 3, "quad + triangle + pentagon");
    assert!((reference.area() - (1.0 + 0.5 + ply_pentagon_area())).abs() < 1e-6);
    let c = reference.colors.as_ref().unwrap();
    assert_eq!(c[0], [1.0, 0.0, 0.0, 1.0]);
    assert!(
        (c[5][0] - srgb8_to_linear(128)).abs() < 1e-7 && (c[5][0] - 0.2158605).abs() < 1e-6,
        "sRGB decoded: {:?}",
        c[5]
    );
    for fmt in ["ascii", "binary_little_endian", "binary_big_endian"] {
        for float_colours in [false, true] {
            let m = ply::parse(&ply_bytes(fmt, float_colours), Path::new("x.ply")).unwrap();
            assert_eq!(m.positions, reference.positions, "{fmt} {float_colours}");
            assert_eq!(m.triangles, reference.triangles, "{fmt} {float_colours}");
            let (a, b) = (m.colors.as_ref().unwrap(), reference.colors.as_ref().unwrap());
            assert!(
                a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| (x - y).abs() < 1e-6),
                "{fmt} {float_colours}"
            );
        }
    }
}

fn ply_pentagon_area() -> f64 {
    // Fan of (0,1,5,2,3) as written: (0,1,5), (0,5,2), (0,2,3); computed independently here.
    let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.5, 0.0], [0.5, 0.5, 1.5f64]];
    let tri = |a: usize, b: usize, c: usize| {
        let u: Vec<f64> = (0..3).map(|k| p[b][k] - p[a][k]).collect();
        let v: Vec<f64> = (0..3).map(|k| p[c][k] - p[a][k]).collect();
        let x = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
    };
    tri(0, 1, 5) + tri(0, 5, 2) + tri(0, 2, 3)
}

#[test]
fn bad_ply_files_name_the_file_and_problem() {
    let good = String::from_utf8(ply_bytes("ascii", false)).unwrap();
    let cases: Vec<(String, &str)> = vec![
        ("plx\n".into(), "no `ply` magic"),
        (good.replace("end_header\n", ""), "missing `end_header`"),
        (good.replace("end_header\n", "").lines().take(17).collect::<Vec<_>>().join("\n"), "no `end_header`"),
        (good.replace("format ascii", "format binary_middle_endian"), "unknown format"),
        (good.replace("property float x", "property quad x"), "unknown property type `quad`"),
        (good.replace("element vertex 6", "element vertex 600000000"), "declares 600000000 rows"),
        (good.replace("element vertex 6\n", "element vertex 6\nproperty list float int bad\n"), "list count type"),
        (good.replace("\n4 0 1 2 3 7", "\n4 0 1 2 9 7"), "indexes past the 6 vertices"),
        (good.replace("\n4 0 1 2 3 7", "\n2 0 1 7"), "face with 2 corners"),
        (good.replace("0 0 0 255 0 0", "0 zero 0 255 0 0"), "bad number `zero`"),
        (good.replace("property float x\n", ""), "lacks x, y or z"),
        ("ply\nformat ascii 1.0\nproperty float x\nend_header\n".into(), "property before any element"),
        (good.replace("element face 3", "element face 0"), "no faces"),
    ];
    for (text, want) in cases {
        let e = ply::parse(text.as_bytes(), Path::new("bad.ply")).unwrap_err().to_string();
        assert!(e.contains("bad.ply") && e.contains(want), "want `{want}`: {e}");
    }
    let bin = ply_bytes("binary_little_endian", false);
    let e = ply::parse(&bin[..bin.len() - 12], Path::new("cut.ply")).unwrap_err().to_string();
    assert!(e.contains("cut.ply") && e.contains("truncated"), "{e}");
    let dir = tmp_dir("ply-nan");
    std::fs::write(dir.join("nan.ply"), good.replacen("0 0 0 255 0 0", "0 nan 0 255 0 0", 1)).unwrap();
    let e = Mesh::load(dir.join("nan.ply")).unwrap_err().to_string();
    assert!(e.contains("nan.ply") && e.contains("vertex 0 is not finite"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// OBJ + MTL details and the base-colour sampler

#[test]
fn obj_mtl_materials_colours_and_ngons() {
    let dir = tmp_dir("obj-mtl");
    std::fs::write(
        dir.join("two.mtl"),
        "newmtl red\nKd 1 0 0\nd 0.5\nnewmtl tex\nKd 0.5 0.5 0.5\nmap_Kd -s 1 1 1 -bm 1 sub dir/t x.png\n",
    )
    .unwrap();
    std::fs::create_dir_all(dir.join("sub dir")).unwrap();
    let t = image::RgbaImage::from_raw(2, 1, vec![10, 20, 30, 255, 40, 50, 60, 255]).unwrap();
    t.save(dir.join("sub dir/t x.png")).unwrap();
    std::fs::write(
        dir.join("two.obj"),
        "mtllib two.mtl\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\nv 0.5 1.5 0 0.5 0.5 0.5\nvt 0 0\nvt 1 0\nvt 1 1\n\
         f 1 2 3 4\nusemtl red\nf 1 2 3 4 5\nusemtl tex\nf 1/1 2/2 3/3\nusemtl red\nf 3 4 5\n",
    )
    .unwrap();
    let (m, w) = Mesh::load_with(dir.join("two.obj"), &LoadOptions::default()).unwrap();
    assert_eq!(m.triangles.len(), 2 + 3 + 1 + 1);
    let names: Vec<&str> = m.materials.iter().map(|x| x.name.as_str()).collect();
    assert_eq!(names, ["red", "tex", "default"], "faces before usemtl get a default material");
    assert_eq!(m.triangle_material, [2, 2, 0, 0, 0, 1, 0]);
    assert_eq!(m.materials[0].base_color, [1.0, 0.0, 0.0, 0.5]);
    let tex = m.materials[1].base_color_texture.as_ref().expect("map_Kd with options and a space in the path");
    assert_eq!((tex.width, tex.height, &tex.rgba8[..4]), (2, 1, &[10u8, 20, 30, 255][..]));
    assert!(w.iter().any(|w| w.contains("default")) || w.is_empty());
    let c = m.colors.as_ref().unwrap();
    assert_eq!(c[0], [1.0, 0.0, 0.0, 1.0]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn base_color_at_samples_bilinearly_in_linear_light() {
    let tex = Texture {
        width: 2,
        height: 2,
        rgba8: vec![255, 0, 0, 255, 0, 255, 0, 255, 188, 188, 188, 255, 255, 255, 255, 0],
    };
    let mut m = Mesh {
        positions: TRI.to_vec(),
        triangles: vec![[0, 1, 2]],
        // Texel centres: top-left (0.25, 0.75), top-right (0.75, 0.75), bottom-left (0.25, 0.25).
        uvs: Some(vec![[0.25, 0.75], [0.75, 0.75], [0.25, 0.25]]),
        materials: vec![Material {
            base_color: [0.5, 1.0, 1.0, 1.0],
            base_color_texture: Some(tex),
            ..Default::default()
        }],
        ..Default::default()
    };
    let close = |a: [f32; 4], b: [f32; 4]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert!(close(m.base_color_at(0, [1.0, 0.0, 0.0]), [0.5, 0.0, 0.0, 1.0]));
    assert!(close(m.base_color_at(0, [0.0, 1.0, 0.0]), [0.0, 1.0, 0.0, 1.0]));
    // sRGB 188 is 0.50289 linear (IEC 61966-2-1).
    let g = m.base_color_at(0, [0.0, 0.0, 1.0]);
    assert!(close(g, [0.5 * 0.502886, 0.502886, 0.502886, 1.0]), "{g:?}");
    // Halfway between red and green, blended after decoding: 0.5 each, not 0.5^2.2.
    assert!(close(m.base_color_at(0, [0.5, 0.5, 0.0]), [0.25, 0.5, 0.0, 1.0]));
    // Vertex colours multiply; uvs wrap (repeat).
    m.colors = Some(vec![[1.0, 1.0, 1.0, 1.0], [0.0, 0.5, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]]);
    assert!(close(m.base_color_at(0, [0.0, 1.0, 0.0]), [0.0, 0.5, 0.0, 1.0]));
    m.colors = None;
    m.uvs = Some(vec![[1.25, 0.75], [-0.25, 1.75], [0.25, 0.25]]);
    assert!(close(m.base_color_at(0, [1.0, 0.0, 0.0]), [0.5, 0.0, 0.0, 1.0]));
    assert!(close(m.base_color_at(0, [0.0, 1.0, 0.0]), [0.0, 1.0, 0.0, 1.0]));
    for b in 0..=255u8 {
        assert_eq!(linear_to_srgb8(srgb8_to_linear(b)), b);
    }
}

// ---------------------------------------------------------------------------------------------
// Fuzz-ish: mutated and truncated real files never panic

fn mutate(rng: &mut Rng, src: &[u8]) -> Vec<u8> {
    let mut b = src.to_vec();
    match rng.below(5) {
        0 => b.truncate(rng.below(src.len())),
        1 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(b.len());
                b[i] = rng.next() as u8;
            }
        }
        2 => {
            let i = rng.below(b.len().saturating_sub(4));
            let v = [0u32, 1, 0x7FFF_FFFF, 0xFFFF_FFFF, 0x8000_0000, rng.next() as u32][rng.below(6)];
            b[i..i + 4].copy_from_slice(&v.to_le_bytes());
        }
        3 => {
            let i = rng.below(b.len());
            let n = 1 + rng.below(64);
            let junk: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            b.splice(i..i, junk);
        }
        _ => {
            // Replace a digit run or a keyword-like byte with another ASCII digit/sign.
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(b.len());
                b[i] = b"0123456789-.e,:]}\n "[rng.below(19)];
            }
        }
    }
    b
}

#[test]
fn mutated_files_never_panic_the_loaders() {
    let start = std::time::Instant::now();
    let budget = std::time::Duration::from_secs(90);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let spot = Mesh::load(spot_path()).unwrap();
    let mut corpus: Vec<(String, Vec<u8>, Option<PathBuf>)> = Vec::new();
    corpus.push(("spot.glb".into(), mgltf::to_glb(&spot, Path::new("spot.glb")).unwrap(), None));
    corpus.push(("gen.glb".into(), mgltf::to_glb(&generated_mesh(true, true), Path::new("gen.glb")).unwrap(), None));
    let dir = tmp_dir("fuzz");
    spot.save(dir.join("spot.ply")).unwrap();
    corpus.push(("spot.ply".into(), std::fs::read(dir.join("spot.ply")).unwrap(), None));
    corpus.push(("ascii.ply".into(), ply_bytes("ascii", false), None));
    corpus.push(("be.ply".into(), ply_bytes("binary_big_endian", true), None));
    corpus.push(("spot.obj".into(), std::fs::read(spot_path()).unwrap(), None));
    corpus.push(("spot.mtl".into(), std::fs::read(spot_path().with_extension("mtl")).unwrap(), None));
    let (graph, _) = tri_gltf("", [0, 1, 2], TRI, r#"[{"translation":[1,0,0],"children":[1]},{"mesh":0}]"#, "[0]");
    corpus.push(("graph.gltf".into(), graph.into_bytes(), None));
    if let Some(sh) = shared_meshes() {
        corpus.push(("Duck.glb".into(), std::fs::read(sh.join("duck/Duck.glb")).unwrap(), None));
        // Avocado's JSON against its buffer, without its (large) textures: lenient warnings.
        let a = dir.join("avocado");
        std::fs::create_dir_all(&a).unwrap();
        std::fs::copy(sh.join("avocado/avocado.bin"), a.join("avocado.bin")).unwrap();
        corpus.push(("avocado.gltf".into(), std::fs::read(sh.join("avocado/avocado.gltf")).unwrap(), Some(a)));
        corpus.push(("pizza.mtl".into(), std::fs::read(sh.join("pizza/pizza.mtl")).unwrap(), None));
    }
    let lenient = LoadOptions { lenient: true };
    let (mut ok, mut err, mut runs) = (0, 0, 0);
    for (name, src, base) in &corpus {
        for _ in 0..120 {
            if start.elapsed() > budget {
                break;
            }
            let bytes = mutate(&mut rng, src);
            let p = Path::new(name.as_str());
            let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(), String> {
                let m = match p.extension().unwrap().to_str().unwrap() {
                    "glb" | "gltf" => mgltf::parse(&bytes, base.as_deref(), p, &lenient, &mut Vec::new()),
                    "ply" => ply::parse(&bytes, p),
                    "obj" => obj::parse(&String::from_utf8_lossy(&bytes), p),
                    _ => {
                        return dimer::mesh::mtl::parse(&String::from_utf8_lossy(&bytes), p)
                            .map(|_| ())
                            .map_err(|e| e.to_string());
                    }
                }
                .map_err(|e| e.to_string())?;
                m.validate(p).map_err(|e| e.to_string())?;
                // Whatever loads must be usable downstream.
                let _ = m.base_color_at(0, [0.2, 0.3, 0.5]);
                let _ = m.bounds();
                mgltf::to_glb(&m, p).map_err(|e| e.to_string())?;
                Ok(())
            }));
            runs += 1;
            match res {
                Ok(Ok(())) => ok += 1,
                Ok(Err(e)) => {
                    assert!(e.contains(name.as_str()), "error does not name the file: {e}");
                    err += 1
                }
                Err(_) => {
                    let keep = dir.join(format!("crash-{name}"));
                    std::fs::write(&keep, &bytes).unwrap();
                    panic!("loader panicked on a mutation of {name} (kept in {})", keep.display());
                }
            }
        }
    }
    eprintln!("fuzz: {runs} mutations, {ok} loaded, {err} rejected, {:.1}s", start.elapsed().as_secs_f64());
    assert!(runs >= 400, "only {runs} mutations ran in the time budget");
    assert!(ok > 0 && err > 0);
    let _ = std::fs::remove_dir_all(&dir);
}
