//! One object's geometry eval (CD both forms + F1@0.1, 32K points each side, no alignment) on
//! our nearest neighbours (the backend `NnBackend::auto` picks: host threads on a CPU device,
//! the GPU kernel otherwise; both are timed) versus scipy's cKDTree (tools/eval_ref.py, same
//! points, same run).
//! Run: `cargo bench --bench eval` (needs ../shared/data/meshes and python3 with numpy/scipy).

use dimer::eval::sample::sample_surface;
use dimer::eval::{score_points, Align, NnBackend, PointGrid};
use dimer::mesh::Mesh;
use dimer::Context;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

fn write_pts(path: &Path, pts: &[[f32; 3]]) {
    let bytes: Vec<u8> = pts.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
    std::fs::write(path, bytes).unwrap();
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mesh_path = root.join("../shared/data/meshes/shape_bunny/bunny.obj");
    if !mesh_path.exists() {
        println!("eval bench skipped: {} not found", mesh_path.display());
        return;
    }
    let mut mesh = Mesh::load(&mesh_path).expect("load bunny");
    mesh.normalize();
    let n = 32_000;
    let gt = sample_surface(&mesh, n, 1, false, "bunny").unwrap().points;
    // A "prediction": another sample of the surface, displaced by a smooth bump field.
    let pred: Vec<[f32; 3]> = sample_surface(&mesh, n, 2, false, "bunny")
        .unwrap()
        .points
        .into_iter()
        .map(|p| [p[0] + 0.02 * (5.0 * p[1]).sin(), p[1] + 0.02 * (4.0 * p[2]).cos(), p[2]])
        .collect();
    let ctx = Context::new().expect("Vulkan context");
    println!("device: {}", ctx.info().name);
    // warm-up (pipeline creation)
    let s = score_points(&ctx, &pred, &gt, Align::None, 0.1).unwrap();
    println!("auto backend: {:?}", NnBackend::auto(&ctx));
    // Where the time goes: binning (+ upload) and both query directions of a Chamfer, fastest
    // of 5 runs each.
    let split = |build: &dyn Fn() -> (PointGrid, PointGrid)| {
        let mut best = (f64::INFINITY, f64::INFINITY);
        for _ in 0..5 {
            let t = Instant::now();
            let (p, g) = build();
            let tb = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let a = p.query_self_against(&g).unwrap();
            let b = g.query_self_against(&p).unwrap();
            assert_eq!((a.index.len(), b.index.len()), (n, n));
            best = (best.0.min(tb), best.1.min(t.elapsed().as_secs_f64()));
        }
        (best.0 * 1e3, best.1 * 1e3)
    };
    let (b, q) = split(&|| PointGrid::pair(&ctx, &pred, &gt).unwrap());
    println!(
        "{:?} NN, both sets in one cell geometry (what score_points uses): grids built {b:.2} ms, both directions {q:.2} ms",
        NnBackend::auto(&ctx)
    );
    for backend in [NnBackend::Device, NnBackend::Host] {
        let (b, q) = split(&|| {
            (
                PointGrid::with_backend(&ctx, &pred, backend).unwrap(),
                PointGrid::with_backend(&ctx, &gt, backend).unwrap(),
            )
        });
        println!(
            "{backend:?} NN, own cell geometries: two grids built {b:.2} ms, both query directions (2 × 32K) {q:.2} ms"
        );
    }
    let reps = 10;
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let r = score_points(&ctx, &pred, &gt, Align::None, 0.1).unwrap();
        times.push(t.elapsed().as_secs_f64());
        assert_eq!(r.cd_l2_mean, s.cd_l2_mean, "non-deterministic result");
    }
    times.sort_by(f64::total_cmp);
    let ours = times[reps / 2];
    println!(
        "dimer grid NN ({:?}): CD-L2 {:.6} CD-sq {:.6} F1 {:.4}; median {:.2} ms over {reps} runs (min {:.2} ms)",
        NnBackend::auto(&ctx),
        s.cd_l2_mean,
        s.cd_sq_sum,
        s.fscore.f1,
        ours * 1e3,
        times[0] * 1e3
    );
    let dir = std::env::temp_dir().join(format!("dimer-eval-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    write_pts(&dir.join("pred.f32"), &pred);
    write_pts(&dir.join("gt.f32"), &gt);
    let out = Command::new("python3")
        .arg(root.join("tools/eval_ref.py"))
        .args(["points", "--pred"])
        .arg(dir.join("pred.f32"))
        .arg("--gt")
        .arg(dir.join("gt.f32"))
        .args(["--tau", "0.1", "--time", &reps.to_string()])
        .output();
    let _ = std::fs::remove_dir_all(&dir);
    match out {
        Ok(o) if o.status.success() => {
            let txt = String::from_utf8_lossy(&o.stdout);
            let v: serde_json::Value = serde_json::from_str(txt.trim()).expect("reference JSON");
            let rt = v["median_seconds"].as_f64().unwrap();
            println!(
                "scipy cKDTree reference: CD-L2 {:.6} CD-sq {:.6} F1 {:.4}; median {:.2} ms",
                v["cd_l2_mean"].as_f64().unwrap(),
                v["cd_sq_sum"].as_f64().unwrap(),
                v["f1"].as_f64().unwrap(),
                rt * 1e3
            );
            println!("speed-up vs cKDTree: {:.2}x (target >= 5x)", rt / ours);
        }
        Ok(o) => println!("reference skipped: tools/eval_ref.py failed: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => println!("reference skipped: cannot run python3: {e}"),
    }
}
