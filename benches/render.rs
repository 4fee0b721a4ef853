//! Ground-truth rendering benchmark: 6 views (zero123++) at 512² with every pass (raster at
//! 1024² for 2×2 supersampling, shading, read-back) of a ~100K-triangle mesh:
//! ../shared/data/meshes/shape_tower_holes/tower_holes.obj when present, else a subdivided
//! icosphere (81,920 triangles, level 6 — a bit under 100K; the shared mesh has 97K).
//!
//! `cargo bench --bench render` (env: DIMER_BENCH_MESH=path, DIMER_BENCH_SS=n, DIMER_BENCH_RES=n).

mod common;

use common::cpu_seconds;
use dimer::mesh::Mesh;
use dimer::render::camera::ViewSet;
use dimer::render::gt::{render_view, GtOptions};
use dimer::render::raster::{rasterize, GpuMesh, NormalMode};
use dimer::{Context, ContextOptions};
use std::time::Instant;

fn main() -> dimer::Result<()> {
    let env_u32 = |k: &str, d: u32| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let res = env_u32("DIMER_BENCH_RES", 512);
    let ss = env_u32("DIMER_BENCH_SS", 2);
    let path = std::env::var("DIMER_BENCH_MESH").unwrap_or_else(|_| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/meshes/shape_tower_holes/tower_holes.obj").into()
    });
    let (name, mut mesh) = match Mesh::load(&path) {
        Ok(m) => (path.clone(), m),
        Err(e) => {
            eprintln!("({e}; using a level-6 icosphere)");
            ("icosphere level 6".to_string(), Mesh::icosphere(6, 1.0, [0.0; 3]))
        }
    };
    mesh.normalize();
    mesh.to_triplane_frame();
    let profile = std::env::var("DIMER_BENCH_PROFILE").is_ok_and(|v| v == "1");
    let ctx = Context::with_options(ContextOptions { profile, ..Default::default() })?;
    let gpu = GpuMesh::upload(&ctx, &mesh, NormalMode::Vertex)?;
    let cams = ViewSet::Zero123pp.cameras();
    let opts = GtOptions { res, ss, ..Default::default() };
    // Warm-up: pipeline creation.
    render_view(&gpu, &cams[0], &opts)?;
    let mut best_all = f64::INFINITY;
    let mut best_raster = f64::INFINITY;
    let mut cpu_all = f64::INFINITY;
    let reps = env_u32("DIMER_BENCH_REPS", 3);
    for _ in 0..reps {
        let (t0, c0) = (Instant::now(), cpu_seconds());
        for c in &cams {
            render_view(&gpu, c, &opts)?;
        }
        best_all = best_all.min(t0.elapsed().as_secs_f64());
        cpu_all = cpu_all.min(cpu_seconds() - c0);
        let t0 = Instant::now();
        for c in &cams {
            let r = rasterize(&gpu, c, res)?;
            r.ids.to_vec_u32()?;
        }
        best_raster = best_raster.min(t0.elapsed().as_secs_f64());
    }
    println!(
        "render: {name} ({} triangles) on {}: 6 views at {res}² all passes (ss {ss}, raster {}²) {:.3} s ({:.1} ms/view); raster only at {res}²: {:.1} ms/view (best of {reps}); CPU time of the 6 views {:.2} s on {} threads",
        mesh.triangles.len(),
        ctx.info().name,
        res * ss,
        best_all,
        best_all * 1000.0 / 6.0,
        best_raster * 1000.0 / 6.0,
        cpu_all,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
    );
    if let Some(r) = ctx.profile_report() {
        println!("{r}");
    }
    Ok(())
}
