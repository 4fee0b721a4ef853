//! The `dimer` binary: device report, device choice, and errors without a usable Vulkan.

use std::process::Command;

fn dimer() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dimer"));
    c.env_remove("DIMER_DEVICE");
    c
}

#[test]
fn info_reports_the_device_and_runs_a_kernel_with_validation() {
    let cache = std::env::temp_dir().join(format!("dimer-cli-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cache);
    let o = dimer().args(["--validate", "info"]).env("DIMER_CACHE_DIR", &cache).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "dimer info failed:\n{out}\n{err}");
    assert!(out.contains("chosen: [0]"), "{out}");
    assert!(out.contains("subgroup size:"), "{out}");
    assert!(out.contains("smoke test:              ok"), "{out}");
    assert!(!err.contains("[vulkan"), "validation messages:\n{err}");
    let saved: Vec<_> = std::fs::read_dir(&cache).map(|d| d.flatten().collect()).unwrap_or_default();
    assert!(saved.iter().any(|e| e.file_name().to_string_lossy().starts_with("pipelines-")), "pipeline cache not saved in {}", cache.display());
    // A second run loads the saved cache without complaint.
    let o2 = dimer().arg("info").env("DIMER_CACHE_DIR", &cache).output().unwrap();
    assert!(o2.status.success());
    let _ = std::fs::remove_dir_all(&cache);
}

#[test]
fn corrupt_pipeline_cache_is_ignored() {
    let cache = std::env::temp_dir().join(format!("dimer-cli-badcache-{}", std::process::id()));
    std::fs::create_dir_all(&cache).unwrap();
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
