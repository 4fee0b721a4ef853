//! `dimer fit` end to end at small sizes: views of the spot cow rendered by `dimer render`, a
//! short coarse-to-fine fit, scored against the mesh and against the depth hull it starts from;
//! a rerun resumes from the finished checkpoint; two fits agree byte for byte; changed options
//! and bad folders are clear errors; `fit_from` starts at a given grid and a resume with another
//! start is refused.

mod common;

use common::{dimer, gpu_test, tmp_dir};
use dimer::train::fit::{fit, fit_from, FitOptions, Stage};
use dimer::train::fit_views::FitViews;
use dimer::Tensor;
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

/// The signed distance of a sphere of radius `r` on the `g`-cube grid over [−scale/2, scale/2]³.
fn sphere_grid(g: u32, scale: f32, r: f32) -> Vec<f32> {
    let n = g as usize + 1;
    let c = |i: usize| (i as f32 / g as f32 - 0.5) * scale;
    let mut v = Vec::with_capacity(n * n * n);
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                v.push((c(i) * c(i) + c(j) * c(j) + c(k) * c(k)).sqrt() - r);
            }
        }
    }
    v
}

/// (min, max) of the vertices' distances from the origin.
fn radii(m: &dimer::mesh::Mesh) -> (f32, f32) {
    let d = m.positions.iter().map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt());
    d.fold((f32::MAX, 0f32), |(lo, hi), x| (lo.min(x), hi.max(x)))
}

#[test]
fn fit_from_starts_at_the_given_grid_and_a_resume_from_another_start_is_refused() {
    gpu_test(|ctx| {
        let d = tmp_dir("fit-from");
        let mesh = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj");
        let views = d.join("views");
        run(&["render", mesh.to_str().unwrap(), "--views", "zero123pp", "--res", "64", "--frame", "fit", "--out"]
            .into_iter()
            .chain([views.to_str().unwrap()])
            .collect::<Vec<_>>());
        let v = FitViews::load(&views).unwrap();
        assert!(v.frame_scale != 1.0, "--frame fit records a scale");
        // One step at a negligible rate: the result is the start's surface.
        let g = 24;
        let fo = FitOptions {
            stages: vec![Stage { grid: g, iterations: 1, res: 32 }],
            lr: 1e-7,
            eikonal_points: 1000,
            ..Default::default()
        };
        let r = 0.6;
        let init = sphere_grid(g, fo.scale, r);
        let t = Tensor::from_f32(ctx, &init, init.len()).unwrap();
        let got = fit_from(ctx, &v, &fo, Some(&t), &d.join("w-sphere"), &mut |_, _, _| {}).unwrap();
        // The init is in the views' frame; the result comes back divided by frame_scale.
        let want = r / v.frame_scale;
        let (lo, hi) = radii(&got.mesh);
        let cell = fo.scale / g as f32 / v.frame_scale;
        assert!(lo > want - 0.25 * cell && hi < want + 0.05 * cell, "radii {lo}..{hi}, want {want}");
        assert_eq!(t.to_vec_f32().unwrap(), init, "the caller's grid was updated in place");
        // From the hull (the default), the same stage gives spot's shape, not a sphere.
        let hull = fit(ctx, &v, &fo, &d.join("w-hull"), &mut |_, _, _| {}).unwrap();
        let (hlo, hhi) = radii(&hull.mesh);
        assert!(hhi - hlo > 5.0 * (hi - lo), "hull radii {hlo}..{hhi} vs the sphere's {lo}..{hi}");
        // Resuming the finished sphere fit with the same start: no new step, the same mesh.
        let again = fit_from(ctx, &v, &fo, Some(&t), &d.join("w-sphere"), &mut |_, _, _| panic!("a step ran")).unwrap();
        assert_eq!(again.mesh.positions, got.mesh.positions);
        // Another start against the same work folder: refused, naming the file.
        for other in [None, Some(Tensor::from_f32(ctx, &sphere_grid(g, fo.scale, 0.5), init.len()).unwrap())] {
            let e = match fit_from(ctx, &v, &fo, other.as_ref(), &d.join("w-sphere"), &mut |_, _, _| {}) {
                Ok(_) => panic!("resumed from another start"),
                Err(e) => e.to_string(),
            };
            assert!(e.contains("state.json") && e.contains("was started from grid"), "{e}");
        }
        let e = fit(ctx, &v, &fo, &d.join("w-hull"), &mut |_, _, _| {}).map(|_| ());
        assert!(e.is_ok(), "the hull fit resumes: {e:?}");
        let e = fit_from(ctx, &v, &fo, Some(&t), &d.join("w-hull"), &mut |_, _, _| {}).err().unwrap().to_string();
        assert!(e.contains("was started from the views' hull"), "{e}");
        // A wrong-sized or surface-less start is an error, not a panic.
        let small = Tensor::from_f32(ctx, &init[..1000], 1000).unwrap();
        let e = fit_from(ctx, &v, &fo, Some(&small), &d.join("w-x"), &mut |_, _, _| {}).err().unwrap().to_string();
        assert!(e.contains("24-cube grid needs"), "{e}");
        let flat = Tensor::from_f32(ctx, &vec![1.0; init.len()], init.len()).unwrap();
        let e = fit_from(ctx, &v, &fo, Some(&flat), &d.join("w-y"), &mut |_, _, _| {}).err().unwrap().to_string();
        assert!(e.contains("no surface"), "{e}");
    });
}
