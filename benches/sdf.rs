//! GT SDF benchmark: the 193³ DiMeR grid (N = 192) of a ~100K-triangle mesh on each backend
//! (`SdfBackend::Host`, the host threads; `Device`, `glsl/sdf.comp`), point throughput, peak GPU
//! memory, the two backends' values compared, libigl's `signed_distance` (exact distance + fast
//! winding number, `tools/igl_sdf.py`, when `pip install libigl` is there) timed on the same
//! grid in the same run and compared with ours, and a brute-force CPU reference (f64, one
//! thread) on a subset of points.
//!
//!   cargo bench --bench sdf                      (tower_holes from ../shared/data, else spot ×16)
//!   DIMER_BENCH_RES=128 cargo bench --bench sdf  (another grid resolution)
//!   DIMER_BENCH_MESH=path.obj cargo bench --bench sdf
//!   DIMER_BENCH_SDF=host cargo bench --bench sdf (one backend; default host,device)

mod common;

use dimer::geometry::{Grid, SdfBackend, SdfMesh};
use dimer::mesh::Mesh;
use dimer::{Context, Tensor};
use std::path::Path;
use std::time::Instant;

/// Splits every triangle into 4 (midpoints shared along edges): ×4 triangles per level.
fn subdivide(m: &Mesh) -> Mesh {
    let mut pos = m.positions.clone();
    let mut mid = std::collections::HashMap::new();
    let mut tris = Vec::with_capacity(m.triangles.len() * 4);
    for &[a, b, c] in &m.triangles {
        let mut e = |i: u32, j: u32| {
            *mid.entry((i.min(j), i.max(j))).or_insert_with(|| {
                let (p, q) = (pos[i as usize], pos[j as usize]);
                pos.push([0, 1, 2].map(|k| 0.5 * (p[k] + q[k])));
                pos.len() as u32 - 1
            })
        };
        let (ab, bc, ca) = (e(a, b), e(b, c), e(c, a));
        tris.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
    }
    Mesh { positions: pos, triangles: tris, ..Default::default() }
}

fn dist_tri(p: [f64; 3], t: [[f64; 3]; 3]) -> f64 {
    // Ericson's closest point in f64.
    let s = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let d = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let [a, b, c] = t;
    let (ab, ac, ap) = (s(b, a), s(c, a), s(p, a));
    let (d1, d2) = (d(ab, ap), d(ac, ap));
    let at = |v: f64, w: f64| [0, 1, 2].map(|k| a[k] + v * ab[k] + w * ac[k]);
    let q = if d1 <= 0.0 && d2 <= 0.0 {
        a
    } else {
        let bp = s(p, b);
        let (d3, d4) = (d(ab, bp), d(ac, bp));
        let cp = s(p, c);
        let (d5, d6) = (d(ab, cp), d(ac, cp));
        let (vc, vb, va) = (d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4);
        if d3 >= 0.0 && d4 <= d3 {
            b
        } else if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            at(d1 / (d1 - d3), 0.0)
        } else if d6 >= 0.0 && d5 <= d6 {
            c
        } else if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            at(0.0, d2 / (d2 - d6))
        } else if va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0 {
            let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
            [0, 1, 2].map(|k| b[k] + w * (c[k] - b[k]))
        } else {
            let den = 1.0 / (va + vb + vc);
            at(vb * den, vc * den)
        }
    };
    d(s(p, q), s(p, q)).sqrt()
}

fn main() {
    let res: u32 = std::env::var("DIMER_BENCH_RES").ok().and_then(|v| v.parse().ok()).unwrap_or(192);
    let tower = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes/shape_tower_holes/tower_holes.obj");
    let (name, mut mesh) = if let Ok(path) = std::env::var("DIMER_BENCH_MESH") {
        ("DIMER_BENCH_MESH", Mesh::load(&path).expect("DIMER_BENCH_MESH"))
    } else if tower.exists() {
        ("tower_holes", Mesh::load(&tower).expect("tower_holes.obj"))
    } else {
        let spot =
            Mesh::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj")).expect("spot.obj");
        ("spot subdivided ×16", subdivide(&subdivide(&spot)))
    };
    mesh.normalize();
    let backends: Vec<SdfBackend> = std::env::var("DIMER_BENCH_SDF")
        .unwrap_or_else(|_| "host,device".into())
        .split(',')
        .map(|b| match b {
            "host" => SdfBackend::Host,
            "device" => SdfBackend::Device,
            other => panic!("DIMER_BENCH_SDF: {other:?} is neither host nor device"),
        })
        .collect();
    let ctx = Context::new().expect("Vulkan context");
    println!("device: {} ({})", ctx.info().name, ctx.caps().driver);
    println!("mesh: {name}, {} vertices, {} triangles (normalised)", mesh.positions.len(), mesh.triangles.len());
    let grid = Grid::new(res, 2.1);
    let n = grid.num_vertices();
    let m = 1usize << 20;
    let pts: Vec<f32> = common::random(3 * m, 0x1234_5678).iter().map(|v| v * 1.05).collect();
    let pt = Tensor::from_f32(&ctx, &pts, [m, 3]).unwrap();

    let mut grids: Vec<(SdfBackend, Vec<f32>, f64)> = Vec::new();
    let mut point_values = Vec::new();
    for &backend in &backends {
        let t = Instant::now();
        let bvh = SdfMesh::with_backend(&ctx, "bench", &mesh, backend).expect("BVH");
        ctx.sync().unwrap();
        println!(
            "[{backend:?}] BVH build{}: {:.3} s ({} nodes, depth {})",
            if backend == SdfBackend::Device { " + upload" } else { "" },
            t.elapsed().as_secs_f64(),
            bvh.num_nodes,
            bvh.depth
        );
        // Warm-up (pipeline creation) on a tiny grid.
        bvh.grid(&Grid::new(8, 2.1), false).unwrap();
        ctx.sync().unwrap();

        ctx.reset_peak_memory();
        let base = ctx.memory_stats().live;
        let (t, c) = (Instant::now(), common::cpu_seconds());
        let (sdf, _) = bvh.grid(&grid, false).unwrap();
        ctx.sync().unwrap();
        let (dt, dc) = (t.elapsed().as_secs_f64(), common::cpu_seconds() - c);
        let stats = ctx.memory_stats();
        let vals = sdf.to_vec_f32().unwrap();
        let inside = vals.iter().filter(|&&v| v < 0.0).count();
        println!(
            "[{backend:?}] grid {}³ = {n} vertices: {dt:.2} s ({dc:.1} s CPU), {:.3} M points/s, {:.2}% inside, peak GPU memory {:.1} MiB ({:.1} MiB above the BVH)",
            res + 1,
            n as f64 / dt / 1e6,
            100.0 * inside as f64 / n as f64,
            stats.peak as f64 / (1 << 20) as f64,
            (stats.peak - base) as f64 / (1 << 20) as f64
        );
        assert!(vals[0] > 0.0, "grid corner must be outside");

        let t = Instant::now();
        let (ps, _) = bvh.points(&pt, false).unwrap();
        ctx.sync().unwrap();
        let dtp = t.elapsed().as_secs_f64();
        println!(
            "[{backend:?}] points: {m} uniform in [-1.05, 1.05]³: {dtp:.2} s, {:.3} M points/s",
            m as f64 / dtp / 1e6
        );
        point_values.push(ps.to_vec_f32().unwrap());
        grids.push((backend, vals, dt));
    }
    if let [(_, a, ta), (_, b, tb)] = &grids[..] {
        let worst = a.iter().zip(b).map(|(x, y)| (x.abs() - y.abs()).abs()).fold(0f32, f32::max);
        let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
        let flips = a.iter().zip(b).filter(|(x, y)| (**x < 0.0) != (**y < 0.0)).count();
        println!(
            "{:?} vs {:?}: {differ} of {n} grid values differ (worst |distance| difference {worst:.2e}, {flips} signs); time ratio {:.2}×",
            grids[0].0,
            grids[1].0,
            tb / ta
        );
    }

    // libigl on the same grid of the same (normalised) mesh, in the same run.
    let dir = std::env::temp_dir().join(format!("dimer-bench-sdf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut bin = Vec::new();
    bin.extend((mesh.positions.len() as u32).to_le_bytes());
    bin.extend((mesh.triangles.len() as u32).to_le_bytes());
    bin.extend(mesh.positions.iter().flatten().flat_map(|v| v.to_le_bytes()));
    bin.extend(mesh.triangles.iter().flatten().flat_map(|v| v.to_le_bytes()));
    std::fs::write(dir.join("mesh.bin"), bin).unwrap();
    let (first, ours, t_ours) = &grids[0];
    std::fs::write(dir.join("ours.f32"), ours.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/igl_sdf.py");
    match std::process::Command::new("python3")
        .arg(&script)
        .arg(dir.join("mesh.bin"))
        .arg(grid.res.to_string())
        .arg(grid.scale.to_string())
        .arg(dir.join("ours.f32"))
        .output()
    {
        Ok(out) => {
            let text = String::from_utf8_lossy(&out.stdout);
            for line in text.lines().filter(|l| !l.starts_with("REF_SECONDS")) {
                println!("{line}");
            }
            eprint!("{}", String::from_utf8_lossy(&out.stderr));
            if let Some(r) = text.lines().find_map(|l| l.strip_prefix("REF_SECONDS ")?.trim().parse::<f64>().ok()) {
                println!(
                    "[{first:?}] vs libigl on the same grid: {:.2}× its speed ({t_ours:.2} s vs {r:.2} s)",
                    r / t_ours
                );
            }
        }
        Err(e) => println!("libigl reference not run: python3: {e}"),
    }
    let _ = std::fs::remove_dir_all(&dir);

    // CPU brute-force reference (unsigned distance, f64, one thread) on a subset.
    let k = 64;
    let tris: Vec<[[f64; 3]; 3]> =
        mesh.triangles.iter().map(|t| t.map(|i| mesh.positions[i as usize].map(|x| x as f64))).collect();
    let t = Instant::now();
    let mut worst = vec![0f64; point_values.len()];
    for i in 0..k {
        let p = [0, 1, 2].map(|c| pts[3 * i + c] as f64);
        let d = tris.iter().map(|&tr| dist_tri(p, tr)).fold(f64::INFINITY, f64::min);
        for (w, ps) in worst.iter_mut().zip(&point_values) {
            *w = w.max((ps[i].abs() as f64 - d).abs());
        }
    }
    let dtc = t.elapsed().as_secs_f64();
    println!(
        "CPU brute force (f64, 1 thread, all {} triangles): {k} points in {dtc:.2} s = {:.0} points/s; worst |ours − brute force| {:?}",
        tris.len(),
        k as f64 / dtc,
        worst.iter().zip(&backends).map(|(w, b)| format!("{b:?} {w:.2e}")).collect::<Vec<_>>()
    );
    assert!(worst.iter().all(|&w| w < 1e-4), "distances disagree with the CPU reference");
}
