//! The differentiable renderer against Mitsuba 3 on the CPU (shared design §D.2/D.3(a)).
//!
//! Scene: a seeded lat-long bumpy sphere (50,178 vertices / 100,352 triangles, generated here),
//! 6 cameras on a ring (elevation 17°, radius 3, fov 40°), targets rendered from the unperturbed
//! mesh, positions perturbed by N(0, 0.005). One iteration: `Surface::new` (vertex normals, edge
//! table), per view the two-sided normals, Euclidean depth and antialiased mask
//! (`render_geometry`), L_nor + L_dep + L_mask (`view_losses`), the backward to the positions and
//! a gradient step. Median of `DIMER_BENCH_ITERS` (5) iterations after 2 warm-ups, forward
//! (everything up to the loss, synchronised) and backward (tape, step, synchronised) apart.
//!
//! Then, in the same run, `tools/mitsuba_diffrender.py` on the same mesh files and cameras:
//! `aov` (depth + sh_normal, L2, interior gradients only) and `direct_projective` (silhouette
//! gradients), each skipped with the printed reason when Mitsuba (or the libLLVM 19 that
//! `direct_projective` needs) is missing. Ratios: ours / Mitsuba (target: ours ≤ 0.5 × aov).
//!
//! Correctness column: the cosines between our position gradients of L_nor, L_dep and their
//! sum (mask term off) and Mitsuba's gradients of the same terms written on its AOVs (M_gt =
//! its target depth > 0, 4 spp, the same sampler seed for target and render); what differs by
//! definition is printed with it.
//!
//! `cargo bench --bench diffrender` (env: DIMER_BENCH_RES=512,256, DIMER_BENCH_ITERS=5,
//! DIMER_BENCH_MITSUBA=0 to skip Mitsuba, DIMER_PYTHON=python3, DIMER_PROFILE=1 for the
//! per-kernel table of our steady-state iterations).

mod common;

use common::cpu_seconds;
use dimer::ops::axpy::{add, axpby};
use dimer::ops::binary::mul;
use dimer::ops::reduce::sum_all;
use dimer::render::camera::Camera;
use dimer::render::diff::{render_geometry, Surface};
use dimer::render::losses::{view_losses, ViewTargets};
use dimer::seeded::SplitMix64;
use dimer::{Context, Tape, Tensor};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

const WARMUP: usize = 2;
const LR: f32 = 1e-4;

/// The lat-long bumpy sphere: `rings` latitude rings of `seg` vertices plus two poles, radius
/// 0.8 with a few seeded low-frequency bumps (± ~0.05).
fn bumpy_sphere(rings: usize, seg: usize, seed: u64) -> (Vec<f32>, Vec<u32>) {
    let mut rng = SplitMix64::new(seed);
    let bumps: Vec<[f64; 5]> = (0..6)
        .map(|_| {
            let u = |r: &mut SplitMix64, lo: f64, hi: f64| lo + (hi - lo) * r.uniform();
            [
                u(&mut rng, 0.006, 0.012),
                u(&mut rng, 2.0, 9.0).round(),
                u(&mut rng, 2.0, 9.0).round(),
                u(&mut rng, 0.0, 6.3),
                u(&mut rng, 0.0, 6.3),
            ]
        })
        .collect();
    let radius = |th: f64, ph: f64| {
        0.8 + bumps.iter().map(|b| b[0] * (b[1] * th + b[3]).sin() * (b[2] * ph + b[4]).cos()).sum::<f64>()
    };
    let mut pos = vec![0.0, 0.0, radius(0.0, 0.0) as f32];
    for i in 1..=rings {
        let th = std::f64::consts::PI * i as f64 / (rings + 1) as f64;
        for j in 0..seg {
            let ph = 2.0 * std::f64::consts::PI * j as f64 / seg as f64;
            let r = radius(th, ph);
            pos.extend([(r * th.sin() * ph.cos()) as f32, (r * th.sin() * ph.sin()) as f32, (r * th.cos()) as f32]);
        }
    }
    pos.extend([0.0, 0.0, -radius(std::f64::consts::PI, 0.0) as f32]);
    let (s, south) = (seg as u32, (1 + rings * seg) as u32);
    let ring = |i: u32, j: u32| 1 + i * s + j % s;
    let mut tris = Vec::new();
    for j in 0..s {
        tris.extend([0, ring(0, j), ring(0, j + 1)]);
    }
    for i in 0..rings as u32 - 1 {
        for j in 0..s {
            let (a, b, c, d) = (ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1));
            tris.extend([a, c, b, b, c, d]);
        }
    }
    for j in 0..s {
        tris.extend([ring(rings as u32 - 1, j), south, ring(rings as u32 - 1, j + 1)]);
    }
    (pos, tris)
}

fn write_ply(path: &Path, pos: &[f32], tris: &[u32]) -> std::io::Result<()> {
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        pos.len() / 3,
        tris.len() / 3
    )
    .into_bytes();
    for p in pos {
        b.extend(p.to_le_bytes());
    }
    for t in tris.chunks(3) {
        b.push(3);
        for &i in t {
            b.extend((i as i32).to_le_bytes());
        }
    }
    std::fs::write(path, b)
}

/// Peak resident set of this process (VmHWM), MiB.
fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

fn fmt_runs(v: &[f64]) -> String {
    v.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(", ")
}

/// The loss of all views (weights [L_nor, L_dep, L_mask] per view) and the surface.
fn loss_of(
    p: &Tensor,
    tris: &Tensor,
    cams: &[Camera],
    targets: &[ViewTargets],
    w: &Tensor,
    res: u32,
) -> dimer::Result<Tensor> {
    let surf = Surface::new(p, tris)?;
    let mut total: Option<Tensor> = None;
    for (cam, gt) in cams.iter().zip(targets) {
        let r = render_geometry(&surf, cam, res)?;
        let l = sum_all(&mul(&view_losses(&r.normal, &r.depth, &r.mask, gt)?, w)?)?;
        total = Some(match total {
            None => l,
            Some(t) => add(&t, &l)?,
        });
    }
    Ok(total.expect("at least one view"))
}

struct Ours {
    fwd: Vec<f64>,
    bwd: Vec<f64>,
    tot: Vec<f64>,
    cpu: Vec<f64>,
    first: f64,
    peak_gpu_mib: f64,
    grad_norm: f64,
}

fn run_ours(
    ctx: &Context,
    pos0: &[f32],
    tris: &Tensor,
    cams: &[Camera],
    targets: &[ViewTargets],
    res: u32,
    iters: usize,
) -> dimer::Result<Ours> {
    let nv = pos0.len() / 3;
    let w = Tensor::from_f32(ctx, &[1.0, 1.0, 1.0], vec![3])?;
    let mut pos = Tensor::from_f32(ctx, pos0, vec![nv, 3])?;
    ctx.sync()?;
    ctx.reset_peak_memory();
    let mut o =
        Ours { fwd: vec![], bwd: vec![], tot: vec![], cpu: vec![], first: 0.0, peak_gpu_mib: 0.0, grad_norm: 0.0 };
    for it in 0..WARMUP + iters {
        if it == WARMUP {
            ctx.profile_reset();
        }
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let tape = Tape::new();
        let p = tape.watch(&pos);
        let loss = loss_of(&p, tris, cams, targets, &w, res)?;
        ctx.sync()?;
        let t1 = Instant::now();
        let g = tape.backward(&loss)?;
        let gp = g.get(&p).expect("a gradient for the positions").clone();
        pos = axpby(1.0, &pos, -LR, &gp)?;
        ctx.sync()?;
        let t2 = Instant::now();
        let c1 = cpu_seconds();
        if it == 0 {
            o.first = (t2 - t0).as_secs_f64();
        }
        if it + 1 == WARMUP + iters {
            o.grad_norm = gp.to_vec_f32()?.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        }
        if it >= WARMUP {
            o.fwd.push((t1 - t0).as_secs_f64());
            o.bwd.push((t2 - t1).as_secs_f64());
            o.tot.push((t2 - t0).as_secs_f64());
            o.cpu.push(c1 - c0);
        }
    }
    o.peak_gpu_mib = ctx.memory_stats().peak as f64 / (1 << 20) as f64;
    Ok(o)
}

/// Our gradient of Σ_views (w · [L_nor, L_dep, L_mask]) at `pos0`.
fn our_grad(
    ctx: &Context,
    pos0: &[f32],
    tris: &Tensor,
    cams: &[Camera],
    targets: &[ViewTargets],
    res: u32,
    w: [f32; 3],
) -> dimer::Result<Vec<f32>> {
    let w = Tensor::from_f32(ctx, &w, vec![3])?;
    let tape = Tape::new();
    let p = tape.watch(&Tensor::from_f32(ctx, pos0, vec![pos0.len() / 3, 3])?);
    let loss = loss_of(&p, tris, cams, targets, &w, res)?;
    tape.backward(&loss)?.get(&p).expect("a gradient").to_vec_f32()
}

/// Runs the Mitsuba script; Ok(json) or Err(reason to print).
fn mitsuba(dir: &Path, path: &str, iters: usize, grad_out: Option<&Path>) -> Result<Value, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/mitsuba_diffrender.py");
    let python = std::env::var("DIMER_PYTHON").unwrap_or_else(|_| "python3".into());
    let mut cmd = Command::new(&python);
    cmd.arg(&script).arg(dir.join("scene.json")).args([
        "--path",
        path,
        "--threads",
        "2",
        "--iters",
        &iters.to_string(),
        "--warmup",
        &WARMUP.to_string(),
        "--fetch-llvm",
    ]);
    if let Some(g) = grad_out {
        cmd.arg("--grad-out").arg(g);
    }
    let out = cmd.output().map_err(|e| format!("cannot run {python}: {e}"))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    // The last line holding `{"path"` (a log line's colour codes may stand before it).
    let last = stdout.lines().rev().find_map(|l| l.find("{\"path\"").map(|i| &l[i..]));
    match last.and_then(|l| serde_json::from_str::<Value>(l).ok()) {
        Some(v) if v.get("skipped").is_some() => Err(v["skipped"].as_str().unwrap_or("?").to_string()),
        Some(v) if out.status.success() => Ok(v),
        _ => {
            let err = String::from_utf8_lossy(&out.stderr);
            let tail: Vec<&str> = err.lines().rev().take(3).collect();
            Err(format!(
                "{} exited with {}: {}",
                script.display(),
                out.status,
                tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
            ))
        }
    }
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    ab / (aa.sqrt() * bb.sqrt()).max(1e-300)
}

fn main() -> anyhow::Result<()> {
    let resolutions: Vec<u32> = std::env::var("DIMER_BENCH_RES")
        .unwrap_or_else(|_| "512,256".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let iters = std::env::var("DIMER_BENCH_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(5usize).max(1);
    let use_mitsuba = std::env::var("DIMER_BENCH_MITSUBA").map_or(true, |v| v != "0");

    let (base, tris) = bumpy_sphere(196, 256, 7);
    let nv = base.len() / 3;
    let mut rng = SplitMix64::new(11);
    let perturbed: Vec<f32> = base
        .iter()
        .map(|&x| {
            let (u1, u2) = (rng.uniform().max(1e-300), rng.uniform());
            x + (0.005 * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
        })
        .collect();
    let cams: Vec<Camera> = (0..6).map(|k| Camera::orbit(60.0 * k as f32, 17.0, 3.0, 40.0)).collect();

    let ctx = Context::new()?;
    let info = ctx.info();
    println!(
        "diffrender: bumpy sphere, {nv} vertices / {} triangles, 6 views (elevation 17°, radius 3, fov 40°), perturbation N(0, 0.005); device {} ({}, driver {:#x}, Vulkan {}); {} CPU threads",
        tris.len() / 3,
        info.name,
        info.kind,
        info.driver_version,
        info.api_version,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
    );
    let tris_t = Tensor::from_u32(&ctx, &tris, vec![tris.len() / 3, 3])?;
    let dir = std::env::temp_dir().join(format!("dimer-bench-diffrender-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    write_ply(&dir.join("base.ply"), &base, &tris)?;
    write_ply(&dir.join("perturbed.ply"), &perturbed, &tris)?;

    for &res in &resolutions {
        // Targets from the unperturbed mesh.
        let surf = Surface::new(&Tensor::from_f32(&ctx, &base, vec![nv, 3])?, &tris_t)?;
        let npix = (res * res) as usize;
        let mut targets = Vec::new();
        for cam in &cams {
            let r = render_geometry(&surf, cam, res)?;
            let n = r.normal.to_vec_f32()?;
            let nrm: Vec<[f32; 3]> = (0..npix).map(|i| [n[3 * i], n[3 * i + 1], n[3 * i + 2]]).collect();
            targets.push(ViewTargets::new(&ctx, res, &nrm, &r.depth.to_vec_f32()?, &r.mask.to_vec_f32()?, "target")?);
        }
        drop(surf);
        let o = run_ours(&ctx, &perturbed, &tris_t, &cams, &targets, res, iters)?;
        let ours = median(&o.tot);
        println!("\n== {res}² × 6 views ==");
        println!(
            "ours (normal + depth + AA mask, L_nor + L_dep + L_mask, backward to positions, step): forward {:.3} s, backward {:.3} s, total {ours:.3} s per iteration (median of {iters} after {WARMUP} warm-ups; totals [{}]); CPU time {:.2} s/iter; first iteration {:.2} s; peak GPU memory {:.0} MiB; process peak RSS {:.0} MiB; |grad| {:.3e}",
            median(&o.fwd),
            median(&o.bwd),
            fmt_runs(&o.tot),
            median(&o.cpu),
            o.first,
            o.peak_gpu_mib,
            peak_rss_mib(),
            o.grad_norm,
        );
        if let Some(r) = ctx.profile_report() {
            println!("profile of our {iters} steady-state iterations at {res}²:\n{r}");
            ctx.profile_reset();
        }
        if !use_mitsuba {
            println!("mitsuba: skipped (DIMER_BENCH_MITSUBA=0)");
            continue;
        }
        let scene = serde_json::json!({
            "mesh": "base.ply",
            "perturbed": "perturbed.ply",
            "cameras": cams.iter().map(|c| {
                let p = c.position();
                serde_json::json!({"position": [p.x, p.y, p.z], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": c.fov_deg, "res": res})
            }).collect::<Vec<_>>(),
        });
        std::fs::write(dir.join("scene.json"), scene.to_string())?;
        let grad_file = dir.join(format!("mitsuba_grad_{res}.f32"));
        for path in ["aov", "direct_projective"] {
            let grad_out: Option<PathBuf> = (path == "aov").then(|| grad_file.clone());
            match mitsuba(&dir, path, iters, grad_out.as_deref()) {
                Ok(v) => {
                    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
                    let runs: Vec<f64> = v["runs_total_s"]
                        .as_array()
                        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                        .unwrap_or_default();
                    println!(
                        "mitsuba {} {path} ({}, {} threads, libLLVM {}): forward {:.3} s, backward {:.3} s, total {:.3} s per iteration (median of {iters} after {WARMUP} warm-ups; totals [{}]); first iteration {:.2} s; peak RSS {:.0} MiB; |grad| {:.3e} → ours / {path} = {:.2}{}",
                        v["mitsuba"].as_str().unwrap_or("?"),
                        v["variant"].as_str().unwrap_or("?"),
                        v["threads"],
                        v["libllvm"].as_str().unwrap_or("?"),
                        f("forward_s"),
                        f("backward_s"),
                        f("total_s"),
                        fmt_runs(&runs),
                        f("first_iteration_s"),
                        f("peak_rss_mib"),
                        f("grad_norm"),
                        ours / f("total_s"),
                        if path == "aov" { " (target ≤ 0.50)" } else { "" },
                    );
                }
                Err(why) => println!("mitsuba {path}: skipped: {why}"),
            }
        }
        // Correctness column.
        match std::fs::read(&grad_file) {
            Ok(bytes) if bytes.len() == 4 * 6 * nv => {
                let theirs: Vec<f32> = bytes.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                let (tn, td) = theirs.split_at(3 * nv);
                let t_sum: Vec<f32> = tn.iter().zip(td).map(|(a, b)| a + b).collect();
                let on = our_grad(&ctx, &perturbed, &tris_t, &cams, &targets, res, [1.0, 0.0, 0.0])?;
                let od = our_grad(&ctx, &perturbed, &tris_t, &cams, &targets, res, [0.0, 1.0, 0.0])?;
                let o_sum: Vec<f32> = on.iter().zip(&od).map(|(a, b)| a + b).collect();
                let norm = |v: &[f32]| v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
                println!(
                    "gradient cosine, ours vs Mitsuba aov, w.r.t. the perturbed positions: L_nor + L_dep {:.3}, L_nor alone {:.3} (|ours| {:.3e}, |mitsuba| {:.3e}), L_dep alone {:.3} (|ours| {:.3e}, |mitsuba| {:.3e}); L_nor = Σ_views mean(M_gt(1 − N·N_gt)), L_dep = Σ_views mean(M_gt|D − D_gt|). Differs by definition: our normals are area-weighted vertex normals at pixel centres, M_gt our AA target mask; Mitsuba's are its own vertex normals, 4 spp box-filtered (target and render with the same samples), M_gt = (target depth > 0); both depths Euclidean; neither has silhouette terms here. Caveat: on a 2.3K-vertex sphere at 64², Mitsuba 3.9.1's AOV gradients disagreed with its own central differences over interior pixels (depth ≈ 2× off, sh_normal x channel of opposite sign), so a low cosine does not by itself fault ours (ours is checked against f64 finite differences in tests/diffrender.rs)",
                    cosine(&o_sum, &t_sum),
                    cosine(&on, tn),
                    norm(&on),
                    norm(tn),
                    cosine(&od, td),
                    norm(&od),
                    norm(td),
                );
            }
            Ok(_) => println!("gradient cosine: skipped (Mitsuba's gradient file has the wrong size)"),
            Err(_) => println!("gradient cosine: skipped (no Mitsuba aov gradient)"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
