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
