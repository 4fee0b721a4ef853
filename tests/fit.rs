//! `dimer fit` end to end at small sizes: views of the spot cow rendered by `dimer render`, a
//! short coarse-to-fine fit, scored against the mesh and against the depth hull it starts from;
//! a rerun resumes from the finished checkpoint; two fits agree byte for byte; changed options
//! and bad folders are clear errors.

mod common;

use common::{dimer, tmp_dir};
use std::path::Path;

fn run(args: &[&str]) -> std::process::Output {
    let o = dimer().arg("--validate").args(args).output().unwrap();
    assert!(o.status.success(), "dimer {args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn cd_of(eval_out: &Path) -> f64 {
    let csv = std::fs::read_to_string(eval_out.join("eval.csv")).unwrap();
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    row[header.iter().position(|h| *h == "cd_l2_mean").unwrap()].parse().unwrap()
}

#[test]
fn fit_recovers_spot_better_than_its_hull_and_resumes() {
    let d = tmp_dir("fit");
    let mesh = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj");
    let mesh = mesh.to_str().unwrap();
    let views = d.join("views");
    run(&["render", mesh, "--views", "zero123pp", "--res", "128", "--frame", "fit", "--out", views.to_str().unwrap()]);
    let out = d.join("spot.glb");
    let stages = "32:40:64,48:25:128";
    let o = run(&["fit", views.to_str().unwrap(), "--out", out.to_str().unwrap(), "--stages", stages]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(text.contains("seen by no view"), "{text}");
    let work = d.join("spot.glb.fit");
    for f in ["loss.png", "log.jsonl", "state.json", "sdf.bin", "sheet.png"] {
        assert!(work.join(f).is_file(), "{f} missing from the work folder");
    }
    let log = std::fs::read_to_string(work.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 65, "one log line per step");
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    let last: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    let (l0, l1) = (first["loss"].as_f64().unwrap(), last["loss"].as_f64().unwrap());
    assert!(l1 < 0.7 * l0, "the loss went from {l0} to {l1}");
    // Scored against the mesh, beside the depth hull at the last grid (the fit's start).
    let ev = d.join("ev");
    run(&["eval", "--pred", out.to_str().unwrap(), "--gt", mesh, "--out", ev.to_str().unwrap()]);
    let hull = d.join("hull.glb");
    run(&["baseline", views.to_str().unwrap(), "--kind", "hull", "--grid", "48", "--out", hull.to_str().unwrap()]);
    let evh = d.join("evh");
    run(&["eval", "--pred", hull.to_str().unwrap(), "--gt", mesh, "--out", evh.to_str().unwrap()]);
    let (cd, cdh) = (cd_of(&ev), cd_of(&evh));
    eprintln!("fit CD {cd:.4}, visual hull CD {cdh:.4}");
    assert!(cd < 0.8 * cdh && cd < 0.04, "fit CD {cd} vs the visual hull's {cdh}");
    // A rerun finds the finished checkpoint: no new steps, the same mesh.
    let before = std::fs::read(&out).unwrap();
    run(&["fit", views.to_str().unwrap(), "--out", out.to_str().unwrap(), "--stages", stages]);
    assert_eq!(std::fs::read(&out).unwrap(), before, "resuming a finished fit changed the mesh");
    // Deterministic: two short fits from scratch give the same mesh, byte for byte (every
    // scatter in the renderer, DMC and the eikonal term sums in fixed point).
    let (a, b) = (d.join("a.glb"), d.join("b.glb"));
    for o in [&a, &b] {
        run(&["fit", views.to_str().unwrap(), "--out", o.to_str().unwrap(), "--stages", "24:8:64"]);
    }
    if common::ctx().deterministic_scatter() {
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "two identical fits differ");
    }
    // Other options against the same work folder: refused, naming the file.
    let o = dimer()
        .args(["fit", views.to_str().unwrap(), "--out", out.to_str().unwrap(), "--stages", "32:10:64"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("state.json") && e.contains("other fit options"), "{e}");
}

#[test]
fn fit_names_the_missing_or_broken_input() {
    let d = tmp_dir("fit-bad");
    let o = dimer().args(["fit", d.to_str().unwrap(), "--out", d.join("x.glb").to_str().unwrap()]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("cameras.json") && e.contains("missing"), "{e}");
    // A views folder whose view image is gone.
    let mesh = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj");
    let views = d.join("views");
    run(&["render", mesh.to_str().unwrap(), "--views", "demo4", "--res", "32", "--out", views.to_str().unwrap()]);
    std::fs::remove_file(views.join("view_01.exr")).unwrap();
    std::fs::remove_file(views.join("view_01_mask.png")).unwrap();
    let o =
        dimer().args(["fit", views.to_str().unwrap(), "--out", d.join("x.glb").to_str().unwrap()]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("view_01") && e.contains("missing"), "{e}");
    // A stage whose render size does not divide the views'.
    run(&[
        "render",
        mesh.to_str().unwrap(),
        "--views",
        "demo4",
        "--res",
        "32",
        "--out",
        d.join("v2").to_str().unwrap(),
    ]);
    let o = dimer()
        .args([
            "fit",
            d.join("v2").to_str().unwrap(),
            "--out",
            d.join("y.glb").to_str().unwrap(),
            "--stages",
            "16:5:24",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("render size") && e.contains("32"), "{e}");
}
