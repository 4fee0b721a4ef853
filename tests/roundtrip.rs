//! GT mesh → SDF grid → extraction → Chamfer against the GT: the 3-D supervision and the
//! extraction agree with each other on real meshes.
//!
//! `cargo test --release --test roundtrip` runs spot at 48³ (CLI end to end) and the shared OBJ
//! shapes at 48³. The full protocol, every mesh in ../shared/data/meshes at 192³, is
//! `cargo test --release --test roundtrip -- --ignored --nocapture` (DIMER_ROUNDTRIP_RES to
//! change the grid); about 1–3 minutes per mesh at 192³ on lavapipe, 40 s for all 17 at 64³.

#[path = "common/mod.rs"]
mod common;

use dimer::eval::chamfer::{score_points, Align};
use dimer::eval::sample::sample_surface;
use dimer::geometry::flexicubes::{extract, Method};
use dimer::geometry::{sdf_grid, Grid};
use dimer::mesh::Mesh;
use std::path::Path;
use std::process::Command;

/// Total length of the edges used by a single triangle after welding equal positions, in the
/// normalised frame: the perimeter of the mesh's holes (0 for a closed mesh; UV seams and
/// split normals do not count).
fn hole_perimeter(m: &Mesh) -> f64 {
    let mut id = std::collections::HashMap::new();
    let weld: Vec<usize> = m
        .positions
        .iter()
        .map(|p| {
            let n = id.len();
            *id.entry(p.map(f32::to_bits)).or_insert(n)
        })
        .collect();
    let mut uses: std::collections::HashMap<(usize, usize), (u32, usize, usize)> = std::collections::HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b) = (t[k] as usize, t[(k + 1) % 3] as usize);
            let (wa, wb) = (weld[a], weld[b]);
            uses.entry((wa.min(wb), wa.max(wb))).or_insert((0, a, b)).0 += 1;
        }
    }
    uses.values()
        .filter(|u| u.0 == 1)
        .map(|&(_, a, b)| {
            let (p, q) = (m.positions[a], m.positions[b]);
            (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum::<f64>().sqrt()
        })
        .sum::<f64>()
        + 0.0 // an empty f64 sum is -0.0
}

/// (CD-L2, F1@0.1, triangles, hole perimeter) of the round trip of `path` at `res`³, both meshes
/// normalised.
fn round_trip(ctx: &dimer::Context, path: &Path, res: u32) -> (f64, f64, usize, f64) {
    let mut gt = Mesh::load(path).unwrap();
    gt.normalize();
    let holes = hole_perimeter(&gt);
    let grid = Grid::new(res, 2.1);
    let sdf = sdf_grid(ctx, &gt, &grid).unwrap();
    let rec = extract(&sdf, res as usize, 2.1, Method::Dmc).unwrap().to_mesh().unwrap();
    assert!(!rec.triangles.is_empty(), "{}: empty extraction", path.display());
    let p = sample_surface(&rec, 32_000, 0, false, "round trip").unwrap();
    let g = sample_surface(&gt, 32_000, 1, false, "GT").unwrap();
    let s = score_points(ctx, &p.points, &g.points, Align::None, 0.1).unwrap();
    (s.cd_l2_mean, s.fscore.f1, rec.triangles.len(), holes)
}

#[test]
fn spot_round_trips_through_the_cli() {
    let dir = common::tmp_dir("roundtrip");
    let bin = env!("CARGO_BIN_EXE_dimer");
    let spot = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj");
    let sdf = dir.join("spot.sdf");
    let glb = dir.join("spot.glb");
    let run = |args: &[&str]| {
        let o = Command::new(bin).args(args).current_dir(&dir).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    run(&["sdf", spot.to_str().unwrap(), "--res", "48", "--out", sdf.to_str().unwrap()]);
    run(&["extract", sdf.to_str().unwrap(), "--method", "dmc", "--out", glb.to_str().unwrap()]);
    let report = run(&[
        "eval",
        "--pred",
        glb.to_str().unwrap(),
        "--gt",
        spot.to_str().unwrap(),
        "--out",
        dir.join("ev").to_str().unwrap(),
    ]);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("ev/eval.json")).unwrap()).unwrap();
    let text = json.to_string();
    assert!(text.contains("cd_l2"), "{report}\n{text}");
    let cd = find_number(&json, "cd_l2_mean").expect("eval.json has cd_l2_mean");
    let f1 = find_number(&json, "f1").expect("eval.json has f1");
    eprintln!("spot 48³ round trip: CD-L2 {cd:.5}, F1 {f1:.4}");
    assert!(cd < 0.02, "CD {cd}: the round trip should reproduce the surface within a grid cell");
    assert!(f1 > 0.99, "F1 {f1}");
    // A corrupt .sdf is a clear error.
    std::fs::write(&sdf, b"DIMERSDF junk").unwrap();
    let o =
        Command::new(bin).args(["extract", sdf.to_str().unwrap(), "--out", glb.to_str().unwrap()]).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("spot.sdf"));
    let _ = std::fs::remove_dir_all(&dir);
}

fn find_number(v: &serde_json::Value, key: &str) -> Option<f64> {
    match v {
        serde_json::Value::Object(m) => {
            m.get(key).and_then(|x| x.as_f64()).or_else(|| m.values().find_map(|x| find_number(x, key)))
        }
        serde_json::Value::Array(a) => a.iter().find_map(|x| find_number(x, key)),
        _ => None,
    }
}

#[test]
fn shared_shapes_round_trip_at_48() {
    let Some(dir) = common::shared_meshes() else { return };
    common::gpu_test(|ctx| {
        for name in ["shape_torus/torus.obj", "shape_bunny/bunny.obj"] {
            let (cd, f1, tris, _) = round_trip(ctx, &dir.join(name), 48);
            eprintln!("{name} 48³: CD-L2 {cd:.5}, F1 {f1:.4}, {tris} triangles");
            assert!(cd < 0.02 && f1 > 0.99, "{name}: CD {cd}, F1 {f1}");
        }
    });
}

#[test]
#[ignore = "minutes per mesh on lavapipe: run with --ignored"]
fn every_shared_mesh_round_trips_at_192() {
    let Some(dir) = common::shared_meshes() else { return };
    let res: u32 = std::env::var("DIMER_ROUNDTRIP_RES").ok().and_then(|v| v.parse().ok()).unwrap_or(192);
    common::gpu_test(|ctx| {
        let mut rows: Vec<(String, f64, f64, f64)> = Vec::new();
        let mut entries: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().filter(|e| e.path().is_dir()).collect();
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let Some(file) = std::fs::read_dir(e.path())
                .unwrap()
                .flatten()
                .map(|f| f.path())
                .find(|p| matches!(p.extension().and_then(|x| x.to_str()), Some("obj" | "glb" | "gltf" | "ply")))
            else {
                continue;
            };
            let t = std::time::Instant::now();
            let (cd, f1, tris, holes) = round_trip(ctx, &file, res);
            let line = format!(
                "{:<22} CD-L2 {cd:.5}  F1 {f1:.4}  {tris:>8} tris  holes {holes:.2}  {:.1} s",
                e.file_name().to_string_lossy(),
                t.elapsed().as_secs_f64()
            );
            eprintln!("{line}");
            rows.push((line, cd, f1, holes));
        }
        // A closed mesh must come back within a grid cell or so. A mesh with large holes (hole
        // perimeter above 5τ = 0.5, e.g. tower_holes' cut-out windows and door) is signed by the
        // generalised winding number, whose 0.5 level set spans each hole with a membrane the GT
        // does not have (src/geometry/sdf_grid.rs): those get F1 > 0.9. Below 64³ thin parts are
        // under-resolved and nothing is asserted.
        if res >= 64 {
            let bad: Vec<&String> = rows
                .iter()
                .filter(|(_, cd, f1, holes)| !(*cd < 0.05 && *f1 > if *holes > 0.5 { 0.9 } else { 0.95 }))
                .map(|r| &r.0)
                .collect();
            assert!(bad.is_empty(), "round trip too far from GT:\n{bad:#?}");
        }
    });
}
