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
