//! The `dimer` binary: device report, device choice, and errors without a usable Vulkan.

mod common;

use common::dimer;
use std::process::Command;

#[test]
fn info_reports_the_device_and_runs_a_kernel_with_validation() {
    let cache = common::tmp_dir("cli-cache");
    let o = dimer().args(["--validate", "info"]).env("DIMER_CACHE_DIR", &cache).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "dimer info failed:\n{out}\n{err}");
    assert!(out.contains("chosen: [0]"), "{out}");
    assert!(out.contains("subgroup size:"), "{out}");
    assert!(out.contains("smoke test:              ok"), "{out}");
    assert!(!err.contains("[vulkan"), "validation messages:\n{err}");
    let saved: Vec<_> = std::fs::read_dir(&cache).map(|d| d.flatten().collect()).unwrap_or_default();
    assert!(
        saved.iter().any(|e| e.file_name().to_string_lossy().starts_with("pipelines-")),
        "pipeline cache not saved in {}",
        cache.display()
    );
    // A second run loads the saved cache without complaint.
    let o2 = dimer().arg("info").env("DIMER_CACHE_DIR", &cache).output().unwrap();
    assert!(o2.status.success());
    let _ = std::fs::remove_dir_all(&cache);
}

#[test]
fn corrupt_pipeline_cache_is_ignored() {
    let cache = common::tmp_dir("cli-badcache");
    let o = dimer().arg("info").env("DIMER_CACHE_DIR", &cache).output().unwrap();
    assert!(o.status.success());
    for e in std::fs::read_dir(&cache).unwrap().flatten() {
        std::fs::write(e.path(), b"garbage, not a pipeline cache").unwrap();
    }
    let o = dimer().arg("info").env("DIMER_CACHE_DIR", &cache).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let _ = std::fs::remove_dir_all(&cache);
}

#[test]
fn unknown_device_is_a_clear_error() {
    let o = dimer().args(["--device", "no-such-gpu-xyz", "info"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("no Vulkan device matches `no-such-gpu-xyz`") && err.contains("available: 0:"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let o = dimer().arg("info").env("DIMER_DEVICE", "7").output().unwrap();
    assert_eq!(o.status.code(), Some(1));
}

#[test]
fn no_vulkan_driver_is_a_clear_error() {
    // Point the loader at a driver manifest that does not exist: no devices at all.
    let o = dimer()
        .arg("info")
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("dimer: error:") && err.contains("install"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// tools/roundtrip.sh over a folder with a good mesh and a corrupt one: the good one is scored
/// (CSV row, eval.json, sheet), the bad one is a named failure, and the exit code says so.
#[test]
fn roundtrip_script_survives_a_bad_mesh() {
    let root = common::tmp_dir("rt-script");
    let meshes = root.join("meshes");
    let out = root.join("out");
    std::fs::create_dir_all(meshes.join("spot")).unwrap();
    std::fs::create_dir_all(meshes.join("broken")).unwrap();
    let spot = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot");
    for f in std::fs::read_dir(&spot).unwrap().flatten() {
        std::fs::copy(f.path(), meshes.join("spot").join(f.file_name())).unwrap();
    }
    std::fs::write(meshes.join("broken/broken.obj"), "v 0 0 0\nv 1 0 0\nf 1 2 9\n").unwrap();
    let script = || {
        Command::new("bash")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tools/roundtrip.sh"))
            .args(["24", out.to_str().unwrap(), meshes.to_str().unwrap()])
            .env("DIMER_BIN", env!("CARGO_BIN_EXE_dimer"))
            .env("DIMER_VALIDATE", "1")
            .output()
            .unwrap()
    };
    let o = script();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "one mesh failed: {stderr}");
    assert!(
        stderr.contains("broken") && stderr.contains("broken.obj"),
        "the failure names the mesh and the file: {stderr}"
    );
    let table = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let spot_row = table.lines().find(|l| l.starts_with("spot,")).expect("a row for spot");
    let cols: Vec<&str> = spot_row.split(',').collect();
    assert_eq!(cols[6], "ok", "{table}");
    let cd: f64 = cols[1].parse().unwrap();
    let f1: f64 = cols[2].parse().unwrap();
    assert!(cd < 0.03 && f1 > 0.98, "spot at 24³: CD {cd}, F1 {f1}");
    assert!(table.lines().any(|l| l.starts_with("broken,") && l.ends_with("sdf failed")), "{table}");
    assert!(out.join("eval/spot/spot_sheet.png").is_file());
    // A rerun reuses the cached SDF grids (resumable) and gives the same scores.
    let o2 = script();
    assert_eq!(o2.status.code(), Some(1));
    let table2 = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let row2 = table2.lines().find(|l| l.starts_with("spot,")).unwrap();
    assert_eq!(row2.split(',').take(4).collect::<Vec<_>>(), cols[..4].to_vec());
    let _ = std::fs::remove_dir_all(&root);
}

/// A thin hexagonal rod along the cube diagonal, (−1,−1,−1) → (1,1,1): normalised, its ends
/// reach √3 from the origin, beyond what the zero123pp cameras (radius 4, fov 30°) see.
fn diagonal_rod_obj() -> String {
    let d = [1.0f64, 1.0, 1.0].map(|v| v / 3f64.sqrt());
    let u = [1.0f64, -1.0, 0.0].map(|v| v / 2f64.sqrt());
    let w = [d[1] * u[2] - d[2] * u[1], d[2] * u[0] - d[0] * u[2], d[0] * u[1] - d[1] * u[0]];
    let mut s = String::new();
    for end in [-1.0f64, 1.0] {
        for k in 0..6 {
            let a = k as f64 * std::f64::consts::PI / 3.0;
            let p: Vec<f64> =
                (0..3).map(|i| end * 3f64.sqrt() * d[i] + 0.08 * (a.cos() * u[i] + a.sin() * w[i])).collect();
            s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
        }
    }
    for k in 0..6 {
        let (a, b) = (k + 1, (k + 1) % 6 + 1);
        s += &format!("f {a} {b} {}\nf {a} {} {}\n", b + 6, b + 6, a + 6);
    }
    s += "f 1 3 5\nf 7 11 9\n";
    s
}

/// Foreground pixels on the image border, over every view's mask.
fn border_pixels(dir: &std::path::Path, views: usize) -> usize {
    (0..views)
        .map(|i| {
            let m = image::open(dir.join(format!("view_{i:02}_mask.png"))).unwrap().to_luma8();
            let (w, h) = m.dimensions();
            m.enumerate_pixels()
                .filter(|(x, y, p)| (*x == 0 || *y == 0 || *x == w - 1 || *y == h - 1) && p[0] > 0)
                .count()
        })
        .sum()
}

#[test]
fn render_frame_fit_keeps_the_object_inside_every_view_and_box_is_unchanged() {
    let dir = common::tmp_dir("cli-frame");
    let mesh = dir.join("rod.obj");
    std::fs::write(&mesh, diagonal_rod_obj()).unwrap();
    let render = |frame: Option<&str>, out: &str| {
        let mut c = dimer();
        c.args(["--validate", "render"]).arg(&mesh).args(["--views", "zero123pp", "--res", "64", "--ss", "1"]);
        if let Some(f) = frame {
            c.args(["--frame", f]);
        }
        let o = c.arg("--out").arg(dir.join(out)).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "dimer render --frame {frame:?} failed:\n{err}");
        assert!(!err.contains("[vulkan"), "validation messages:\n{err}");
        dir.join(out)
    };
    let (default, boxed, fit) = (render(None, "default"), render(Some("box"), "box"), render(Some("fit"), "fit"));
    // --frame box is the default, and writes what dimer wrote before the option: no frame_scale.
    let mut names: Vec<_> = std::fs::read_dir(&default).unwrap().flatten().map(|e| e.file_name()).collect();
    names.sort();
    assert!(names.len() > 40, "{names:?}");
    for n in &names {
        if n.to_string_lossy().ends_with(".exr") {
            // The EXR writer's block order varies from run to run (already before --frame): the
            // decoded channels are what must match.
            let read = |d: &std::path::Path| exr::prelude::read_first_flat_layer_from_file(d.join(n)).unwrap();
            let (a, b) = (read(&default), read(&boxed));
            assert!(a.layer_data.channel_data.list == b.layer_data.channel_data.list, "{n:?} differs");
        } else {
            assert!(std::fs::read(default.join(n)).unwrap() == std::fs::read(boxed.join(n)).unwrap(), "{n:?} differs");
        }
    }
    let cams = std::fs::read_to_string(default.join("cameras.json")).unwrap();
    assert!(!cams.contains("frame_scale"), "--frame box must not write frame_scale");
    assert!(border_pixels(&default, 6) > 0, "the rod should be cut by some view with --frame box");
    // --frame fit: nothing on the border, the factor recorded (numeric and in the transform).
    assert_eq!(border_pixels(&fit, 6), 0, "--frame fit left foreground on an image border");
    let f = dimer::io::views::ViewsFile::read(fit.join("cameras.json")).unwrap();
    let s = f.frame_scale();
    assert!(f.transform.contains("frame_scale"), "{}", f.transform);
    // Every zero123pp camera looks at the origin from 4.0 with fov 30°: the sphere that fits has
    // radius 4·sin(0.95·15°), over the farthest vertex of the normalised rod (computed here).
    let ext = {
        let text = diagonal_rod_obj();
        let vs: Vec<[f64; 3]> = text
            .lines()
            .filter_map(|l| l.strip_prefix("v "))
            .map(|l| {
                let v: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
                [v[0], v[1], v[2]]
            })
            .collect();
        let lo = (0..3).map(|k| vs.iter().map(|v| v[k]).fold(f64::INFINITY, f64::min)).collect::<Vec<_>>();
        let hi = (0..3).map(|k| vs.iter().map(|v| v[k]).fold(f64::NEG_INFINITY, f64::max)).collect::<Vec<_>>();
        let c: Vec<f64> = (0..3).map(|k| 0.5 * (lo[k] + hi[k])).collect();
        let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
        let r = vs.iter().map(|v| (0..3).map(|k| (v[k] - c[k]).powi(2)).sum::<f64>().sqrt()).fold(0.0, f64::max);
        r * 2.0 / side
    };
    let want = 4.0 * (0.95 * 15f64.to_radians()).sin() / ext;
    eprintln!("frame_scale {s} (expected {want:.6})");
    assert!(s < 1.0 && (s as f64 - want).abs() < 1e-4, "frame_scale {s}, expected {want}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn warm_up_compiles_into_a_fresh_shader_cache() {
    // A fresh Mesa cache: the warm-up must fill it (lavapipe writes compiled shaders there).
    let mesa = common::tmp_dir("cli-warm-mesa");
    let o = dimer()
        .args(["--validate", "warm-up", "--configs", "tiny", "--grid-res", "16", "--res", "64"])
        .env("MESA_SHADER_CACHE_DIR", &mesa)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "warm-up failed:\n{out}\n{}", String::from_utf8_lossy(&o.stderr));
    for step in ["render", "reconstruct tiny", "reconstruct (shipped model)", "done"] {
        assert!(out.contains(&format!("warm-up: {step}")), "no `{step}` line:\n{out}");
    }
    let files = walk_count(&mesa);
    assert!(files > 0, "the shader cache {} is still empty", mesa.display());
}

fn walk_count(d: &std::path::Path) -> usize {
    std::fs::read_dir(d)
        .map(|rd| rd.flatten().map(|e| if e.path().is_dir() { walk_count(&e.path()) } else { 1 }).sum())
        .unwrap_or(0)
}

#[test]
fn a_pipeline_plan_is_learned_used_and_never_changes_the_mesh() {
    // `dimer reconstruct` names a plan (src/gpu/pipeline.rs): a helper context compiles its
    // kernels ahead from the end. The run writes what it used as the plan for next time; a run
    // with that plan, one with a corrupt plan file and one with plans off write the same mesh,
    // and validation (on for the helper's zero-work-group dispatches too) stays silent.
    let dir = common::tmp_dir("cli-plan");
    let views = dir.join("views");
    let o = dimer()
        .args(["render", "tests/data/spot/spot.obj", "--views", "demo4", "--res", "32", "--out"])
        .arg(&views)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cache = dir.join("cache");
    let run = |out: &str, extra_env: Option<(&str, &str)>| -> Vec<u8> {
        let mut c = dimer();
        c.args(["--validate", "reconstruct", "--normals"])
            .arg(&views)
            .arg("--rgb")
            .arg(&views)
            .arg("--cameras")
            .arg(views.join("cameras.json"))
            .args(["--weights", "random:tiny", "--texture-weights", "random:tiny", "--grid-res", "16", "--out"])
            .arg(dir.join(out))
            .env("DIMER_CACHE_DIR", &cache);
        if let Some((k, v)) = extra_env {
            c.env(k, v);
        }
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{out}: {err}");
        assert!(!err.contains("validation"), "{out}: validation messages:\n{err}");
        std::fs::read(dir.join(out)).unwrap()
    };
    let plans = cache.join("plans");
    let plan_file = || -> std::path::PathBuf {
        let files: Vec<_> = std::fs::read_dir(&plans).unwrap().flatten().map(|e| e.path()).collect();
        assert_eq!(files.len(), 1, "{files:?}");
        files[0].clone()
    };
    // First run: on lavapipe the shipped reconstruct-tiny-rgb plan applies; either way the run
    // leaves this machine's plan.
    let first = run("a.glb", None);
    let learned = std::fs::read_to_string(plan_file()).unwrap();
    assert!(plan_file().file_name().unwrap().to_string_lossy().starts_with("reconstruct-tiny-rgb-"));
    assert!(learned.contains("# signature: "), "{learned}");
    let kernels = learned.lines().filter(|l| !l.starts_with('#')).count();
    assert!(kernels >= 10, "only {kernels} pipelines in the plan:\n{learned}");
    for name in ["layer_norm_fwd", "fc_faces", "triplane_mlp"] {
        assert!(learned.contains(name), "no {name} in the plan:\n{learned}");
    }
    // On lavapipe the shipped plan (recorded at a larger grid, which adds a scan pass) must hold
    // every kernel this run used (else a kernel or its specialisation changed: regenerate
    // assets/pipelines/, README "Runtime design").
    let kernels_of = |t: &str| -> std::collections::BTreeSet<String> {
        t.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).map(str::to_string).collect()
    };
    let shipped = include_str!("../assets/pipelines/reconstruct-tiny-rgb.txt");
    let sig = |t: &str| t.lines().find_map(|l| l.strip_prefix("# signature: ").map(str::to_string));
    if sig(shipped) == sig(&learned) {
        let missing: Vec<_> = kernels_of(&learned).difference(&kernels_of(shipped)).cloned().collect();
        assert!(missing.is_empty(), "assets/pipelines/reconstruct-tiny-rgb.txt is stale: it lacks {missing:?}");
    } else {
        eprintln!("not lavapipe's signature: the shipped plan is not compared");
    }
    assert_eq!(run("b.glb", None), first, "the learned plan changed the mesh");
    std::fs::write(plan_file(), "# signature: garbage\nnot_a_variant 1,2\n").unwrap();
    assert_eq!(run("c.glb", None), first, "a corrupt plan changed the mesh");
    assert_eq!(std::fs::read_to_string(plan_file()).unwrap(), learned, "the corrupt plan was not rewritten");
    assert_eq!(run("d.glb", Some(("DIMER_NO_PREFETCH", "1"))), first, "plans off changed the mesh");
    let _ = std::fs::remove_dir_all(&dir);
}
