//! Mesh loading and the DiMeR normalisation.

use dimer::mesh::{obj, Mesh};
use std::path::Path;

fn shared() -> Option<std::path::PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipping: ../shared/data/meshes is absent (a user's clone has no shared/)");
        None
    }
}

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
    let Some(dir) = shared() else { return };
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

use dimer::mesh::{gltf as mgltf, ply, texture, LoadOptions, Material, Texture};
use std::path::PathBuf;
use std::process::Command;

fn spot_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj")
}

/// A fresh scratch folder under the system temp dir.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dimer-mesh-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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
            let q = |x: u32| texture::srgb8_to_linear((x % 256) as u8);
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
        Material { name: "top".into(), base_color: [1.0, 0.9, 0.8, 1.0], base_color_texture: textured.then_some(tex), metallic: 0.0, roughness: 0.5 },
        Material { name: "bottom".into(), base_color: [0.2, 0.4, 0.6, 1.0], base_color_texture: None, metallic: 0.25, roughness: 0.75 },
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
                assert!((ua[0] - ub[0]).abs() < 1e-6 && (ua[1] - ub[1]).abs() < 1e-6, "{what}: tri {ti} uv {ua:?} vs {ub:?}");
            }
            if check_color {
                let (ca, cb) = (a.colors.as_ref().unwrap()[ia], b.colors.as_ref().unwrap()[ib]);
                assert!(ca.iter().zip(cb).all(|(x, y)| (x - y).abs() < 1e-6), "{what}: tri {ti} colour {ca:?} vs {cb:?}");
            }
        }
        // Material appearance through the public sampler, at the centroid.
        let (ca, cb) = (a.base_color_at(ti, [1.0 / 3.0; 3]), b.base_color_at(ti, [1.0 / 3.0; 3]));
        if check_uv {
            assert!(ca.iter().zip(cb).all(|(x, y)| (x - y).abs() < 1e-4), "{what}: tri {ti} base colour {ca:?} vs {cb:?}");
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
    let Some(dir) = shared() else { return };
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
    for (i, (f, m)) in files.iter().zip(&loaded).enumerate() {
        let s = &stats[i];
        let name = f.display();
        assert_eq!(m.triangles.len() as u64, s["triangles"].as_u64().unwrap(), "{name}: triangles vs trimesh");
        let mut distinct: Vec<[u32; 3]> = m.triangles.iter().flatten().map(|&v| m.positions[v as usize].map(f32::to_bits)).collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len() as u64, s["distinct_positions"].as_u64().unwrap(), "{name}: distinct positions vs trimesh");
        let (lo, hi) = m.bounds().unwrap();
        let ext = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f32, f32::max) as f64;
        for k in 0..3 {
            let (tl, th) = (s["min"][k].as_f64().unwrap(), s["max"][k].as_f64().unwrap());
            assert!((lo[k] as f64 - tl).abs() <= 1e-5 * ext && (hi[k] as f64 - th).abs() <= 1e-5 * ext, "{name}: bounds axis {k}: {lo:?}..{hi:?} vs trimesh {tl}..{th}");
        }
        let ta = s["area"].as_f64().unwrap();
        assert!((m.area() - ta).abs() <= 1e-4 * ta, "{name}: area {} vs trimesh {ta}", m.area());
    }
}

// ---------------------------------------------------------------------------------------------
// Writers: round trips and the Khronos validator

#[test]
fn round_trips_keep_geometry_colours_and_texture_pixels() {
    let dir = scratch("roundtrip");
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
            if m.normals.is_some() && ext != "obj" {
                let (na, nb) = (m.normals.as_ref().unwrap(), back.normals.as_ref().unwrap());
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
    let leftovers: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().filter(|e| e.file_name().to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn written_glbs_pass_the_khronos_validator() {
    let Some(script) = node_validator() else { return };
    let dir = scratch("validator");
    let mut files = Vec::new();
    let spot = Mesh::load(spot_path()).unwrap();
    let mut spot_col = spot.clone();
    spot_col.materials.clear();
    spot_col.triangle_material.clear();
    spot_col.uvs = None;
    spot_col.colors = Some(spot.positions.iter().map(|p| [p[0].abs().min(1.0), p[1].abs().min(1.0), p[2].abs().min(1.0), 1.0]).collect());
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
    if let Some(sh) = shared() {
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
