//! Eval metrics against independent references: brute-force NN, tools/eval_ref.py (scipy
//! cKDTree, scikit-image), tools/lpips_ref.py (numpy LPIPS), and analytic cases.
#[path = "common/mod.rs"]
mod common;

use common::{dimer, gpu_test, python_with, shared_meshes, tmp_dir, Rng};
use dimer::eval::chamfer::{icp, rigid_fit, transform};
use dimer::eval::image::{psnr, ssim};
use dimer::eval::lpips::{weights_dir, Backbone, Lpips};
use dimer::eval::nn::{brute_force, NnBackend, PointGrid};
use dimer::eval::normals;
use dimer::eval::sample::sample_surface;
use dimer::eval::{score_points, Align};
use dimer::io::image::Image;
use dimer::mesh::Mesh;
use std::path::{Path, PathBuf};
use std::process::Command;

fn write_f32(path: &Path, v: impl IntoIterator<Item = f32>) {
    let b: Vec<u8> = v.into_iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, b).unwrap();
}

/// Runs a tools/ script; None (with the reason printed) when python or its packages are missing.
fn python(script: &str, args: &[String]) -> Option<serde_json::Value> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    if let Err(why) = python_with("numpy, scipy, skimage") {
        eprintln!("SKIP: python3 with numpy/scipy/scikit-image is not available ({why}; run tools/setup.sh)");
        return None;
    }
    let o = Command::new("python3").arg(root.join("tools").join(script)).args(args).output().expect("python3");
    assert!(o.status.success(), "{script} failed: {}", String::from_utf8_lossy(&o.stderr));
    Some(serde_json::from_slice(&o.stdout).expect("reference JSON"))
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-12)
}

fn cloud(rng: &mut Rng, n: usize, lo: f32, hi: f32) -> Vec<[f32; 3]> {
    (0..n).map(|_| [0, 1, 2].map(|_| rng.range(lo as f64, hi as f64) as f32)).collect()
}

#[test]
fn nn_matches_brute_force_awkward_sizes() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(7);
        for &n in &[1usize, 7, 1000, 33333] {
            let mut refs = cloud(&mut rng, n, -1.0, 1.0);
            if n == 33333 {
                // a flat, clustered part as well: cells with many points and empty space
                for p in refs.iter_mut().take(10000) {
                    p[2] = 0.25;
                    p[0] *= 0.1;
                }
            }
            // queries inside, on and far outside the reference bounds
            let mut qs = cloud(&mut rng, 700, -1.6, 1.6);
            qs.push([10.0, -7.0, 3.0]);
            qs.push(refs[0]);
            let want = brute_force(&refs, &qs);
            // Both sets in one cell geometry (the shared-cell search on the host).
            let (qg, rg) = PointGrid::pair(ctx, &qs, &refs).unwrap();
            let (got, back) = (qg.query_self_against(&rg).unwrap(), rg.query_self_against(&qg).unwrap());
            let want_back = brute_force(&qs, &refs);
            for (got, want, what) in [(&got, &want, "queries"), (&back, &want_back, "refs")] {
                for i in 0..want.dist2.len() {
                    let (g, w) = (got.dist2[i] as f64, want.dist2[i] as f64);
                    assert!((g - w).abs() <= 1e-5 * w.max(1e-6), "pair n={n} {what} {i}: d² {g} vs brute force {w}");
                }
            }
            for backend in [NnBackend::Device, NnBackend::Host] {
                let grid = PointGrid::with_backend(ctx, &refs, backend).unwrap();
                assert_eq!(grid.backend(), backend);
                // Both the given queries and the grid's own points (the Chamfer path).
                let got = grid.query(&qs).unwrap();
                for i in 0..qs.len() {
                    let g = got.dist2[i] as f64;
                    let w = want.dist2[i] as f64;
                    assert!(
                        (g - w).abs() <= 1e-5 * w.max(1e-6),
                        "{backend:?} n={n} query {i}: d² {g} vs brute force {w}"
                    );
                    let j = got.index[i] as usize;
                    let dj: f64 = (0..3).map(|k| (qs[i][k] as f64 - refs[j][k] as f64).powi(2)).sum();
                    assert!(
                        (dj - w).abs() <= 1e-5 * w.max(1e-6),
                        "{backend:?} n={n} query {i}: returned index {j} is at d² {dj}, best {w}"
                    );
                }
                let qgrid = PointGrid::with_backend(ctx, &qs, backend).unwrap();
                let own = qgrid.query_self_against(&grid).unwrap();
                assert_eq!(own.index.len(), qs.len());
                for i in 0..qs.len() {
                    let (g, w) = (own.dist2[i] as f64, want.dist2[i] as f64);
                    assert!((g - w).abs() <= 1e-5 * w.max(1e-6), "{backend:?} n={n} own query {i}: d² {g} vs {w}");
                }
            }
        }
    });
}

fn load_normalized(rel_path: &str) -> Option<Mesh> {
    let p = shared_meshes()?.join(rel_path);
    if !p.exists() {
        eprintln!("SKIP: {} not found (../shared absent)", p.display());
        return None;
    }
    let mut m = Mesh::load(&p).unwrap();
    m.normalize();
    Some(m)
}

#[test]
fn chamfer_and_fscore_match_scipy_on_real_meshes() {
    gpu_test(|ctx| {
        let dir = tmp_dir("cd");
        for (k, name) in ["shape_bunny/bunny.obj", "shape_torus/torus.obj", "spot/spot.obj"].iter().enumerate() {
            let Some(m) = load_normalized(name) else { return };
            let gt = sample_surface(&m, 32000, 11 + k as u64, false, name).unwrap().points;
            let pred: Vec<[f32; 3]> = sample_surface(&m, 25000, 99 + k as u64, false, name)
                .unwrap()
                .points
                .into_iter()
                .map(|p| [p[0] * 1.05 + 0.03 * (6.0 * p[1]).sin(), p[1] + 0.02, p[2] * 0.97])
                .collect();
            write_f32(&dir.join("p.f32"), pred.iter().flatten().copied());
            write_f32(&dir.join("g.f32"), gt.iter().flatten().copied());
            let s = score_points(ctx, &pred, &gt, Align::None, 0.05).unwrap();
            let args: Vec<String> = vec![
                "points".into(),
                "--pred".into(),
                dir.join("p.f32").display().to_string(),
                "--gt".into(),
                dir.join("g.f32").display().to_string(),
                "--tau".into(),
                "0.05".into(),
            ];
            let Some(r) = python("eval_ref.py", &args) else { return };
            let f = |k: &str| r[k].as_f64().unwrap();
            for (what, got, want) in [
                ("cd_l2_mean", s.cd_l2_mean, f("cd_l2_mean")),
                ("cd_sq_sum", s.cd_sq_sum, f("cd_sq_sum")),
                ("pred_to_gt", s.pred_to_gt, f("pred_to_gt")),
                ("gt_to_pred", s.gt_to_pred, f("gt_to_pred")),
                ("precision", s.fscore.precision, f("precision")),
                ("recall", s.fscore.recall, f("recall")),
                ("f1", s.fscore.f1, f("f1")),
            ] {
                eprintln!("{name} {what}: dimer {got:.8} scipy {want:.8} rel {:.2e}", rel(got, want));
                assert!(rel(got, want) <= 1e-4, "{name} {what}: dimer {got} vs scipy {want}");
            }
            // the perturbation is large enough that F1 is neither 0 nor 1: the test can fail
            assert!(s.fscore.f1 > 0.05 && s.fscore.f1 < 0.999, "{name}: degenerate F1 {}", s.fscore.f1);
        }
        let _ = std::fs::remove_dir_all(&dir);
    });
}

#[test]
fn sampling_is_seeded_area_weighted_and_on_the_surface() {
    // two triangles of area 1 and 3 in the z=0 plane
    let mesh = Mesh {
        positions: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [10.0, 0.0, 0.0],
            [13.0, 0.0, 0.0],
            [10.0, 2.0, 0.0],
        ],
        triangles: vec![[0, 1, 2], [3, 4, 5]],
        ..Default::default()
    };
    let a = sample_surface(&mesh, 40000, 5, true, "two").unwrap();
    let b = sample_surface(&mesh, 40000, 5, true, "two").unwrap();
    assert_eq!(a.points, b.points, "same seed, different points");
    let c = sample_surface(&mesh, 40000, 6, false, "two").unwrap();
    assert_ne!(a.points, c.points);
    let big = a.points.iter().filter(|p| p[0] >= 10.0).count() as f64 / 40000.0;
    assert!((big - 0.75).abs() < 0.01, "area weighting: {big} of the samples on the 3x larger triangle");
    for p in &a.points {
        let (x, y) = if p[0] >= 10.0 { ((p[0] - 10.0) / 3.0, p[1] / 2.0) } else { (p[0], p[1] / 2.0) };
        assert!(x >= -1e-6 && y >= -1e-6 && x + y <= 1.0 + 1e-6 && p[2] == 0.0, "{p:?} outside its triangle");
    }
    // uniform inside a triangle: the mean is the centroid
    let small: Vec<&[f32; 3]> = a.points.iter().filter(|p| p[0] < 10.0).collect();
    let mx = small.iter().map(|p| p[0] as f64).sum::<f64>() / small.len() as f64;
    let my = small.iter().map(|p| p[1] as f64).sum::<f64>() / small.len() as f64;
    assert!((mx - 1.0 / 3.0).abs() < 0.01 && (my - 2.0 / 3.0).abs() < 0.02, "centroid ({mx}, {my})");
    assert!(a.normals.unwrap().iter().all(|n| n[2].abs() == 1.0));
    let empty = Mesh { positions: vec![[0.0; 3]; 3], triangles: vec![[0, 1, 2]], ..Default::default() };
    assert!(sample_surface(&empty, 10, 0, false, "degenerate.obj").unwrap_err().to_string().contains("degenerate.obj"));
}

#[test]
fn icp_and_rigid_fit_recover_a_known_motion() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(3);
        let a = cloud(&mut rng, 500, -1.0, 1.0);
        let (ang, axis) = (0.3f64, [0.0, 0.6, 0.8]);
        let (s, c) = ang.sin_cos();
        let [x, y, z] = axis;
        let r = [
            [c + x * x * (1.0 - c), x * y * (1.0 - c) - z * s, x * z * (1.0 - c) + y * s],
            [y * x * (1.0 - c) + z * s, c + y * y * (1.0 - c), y * z * (1.0 - c) - x * s],
            [z * x * (1.0 - c) - y * s, z * y * (1.0 - c) + x * s, c + z * z * (1.0 - c)],
        ];
        let t = [0.1, -0.2, 0.05];
        let mut b = a.clone();
        transform(&mut b, &r, &t);
        let (rf, tf) = rigid_fit(&a, &b);
        for i in 0..3 {
            for j in 0..3 {
                assert!((rf[i][j] - r[i][j]).abs() < 1e-5, "R[{i}][{j}] {} vs {}", rf[i][j], r[i][j]);
            }
            assert!((tf[i] - t[i]).abs() < 1e-5);
        }
        // ICP from a small rotation of a real surface back to ~0 Chamfer
        let Some(m) = load_normalized("shape_bunny/bunny.obj") else { return };
        let gt = sample_surface(&m, 8000, 1, false, "bunny").unwrap().points;
        let small = [[0.9962, -0.0872, 0.0], [0.0872, 0.9962, 0.0], [0.0, 0.0, 1.0]]; // 5° about z
        let mut pred = gt.clone();
        transform(&mut pred, &small, &[0.0; 3]);
        // ICP itself (no rescale): the rotated copy goes back onto the GT
        let grid = PointGrid::new(ctx, &gt).unwrap();
        let before = score_points(ctx, &pred, &gt, Align::None, 0.1).unwrap();
        let mut moved = pred.clone();
        let rms = icp(&mut moved, &gt, &grid, 20).unwrap();
        let after = score_points(ctx, &moved, &gt, Align::None, 0.1).unwrap();
        eprintln!("ICP: CD {} -> {} (final mean d² {rms})", before.cd_l2_mean, after.cd_l2_mean);
        assert!(
            after.cd_l2_mean < 1e-4 && before.cd_l2_mean > 1e-2,
            "ICP did not converge: {} -> {}",
            before.cd_l2_mean,
            after.cd_l2_mean
        );
        // the full Align::Icp protocol (rescale, then ICP) does not do worse than rescale alone
        let resc = score_points(ctx, &pred, &gt, Align::Rescale, 0.1).unwrap();
        let full = score_points(ctx, &pred, &gt, Align::Icp, 0.1).unwrap();
        assert!(full.cd_l2_mean <= resc.cd_l2_mean && full.icp_rms.is_some() && resc.icp_rms.is_none());
    });
}

fn test_image(rng: &mut Rng, w: usize, h: usize) -> Image {
    // smooth structure plus texture, in [0,1]
    let mut d = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let v =
                    0.5 + 0.3 * ((x as f64 * 0.21 + c as f64).sin() * (y as f64 * 0.13).cos()) + 0.1 * rng.uniform();
                d.push(v.clamp(0.0, 1.0) as f32);
            }
        }
    }
    Image::new(w, h, 3, d).unwrap()
}

#[test]
fn psnr_ssim_match_scikit_image_and_known_cases() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(11);
        let (w, h) = (67, 45);
        let a = test_image(&mut rng, w, h);
        // known cases
        assert_eq!(psnr(&a, &a).unwrap(), f64::INFINITY);
        assert!((ssim(ctx, &a, &a).unwrap() - 1.0).abs() < 1e-6);
        let shifted = Image::new(w, h, 3, a.data.iter().map(|v| v - 0.05).collect()).unwrap();
        let p = psnr(&a, &shifted).unwrap();
        assert!((p - 20.0 * (1.0f64 / 0.05).log10()).abs() < 1e-3, "PSNR of a 0.05 offset: {p}");
        let dir = tmp_dir("img");
        let noisy = Image::new(
            w,
            h,
            3,
            a.data.iter().map(|v| (v + 0.1 * (rng.uniform() as f32 - 0.5)).clamp(0.0, 1.0)).collect(),
        )
        .unwrap();
        let scaled = Image::new(w, h, 3, a.data.iter().map(|v| v * 0.8 + 0.1).collect()).unwrap();
        let other = test_image(&mut rng, w, h);
        for (what, b) in [("shifted", &shifted), ("noisy", &noisy), ("contrast", &scaled), ("other", &other)] {
            write_f32(&dir.join("a.f32"), a.data.iter().copied());
            write_f32(&dir.join("b.f32"), b.data.iter().copied());
            let args: Vec<String> = [
                "images",
                "--a",
                &dir.join("a.f32").display().to_string(),
                "--b",
                &dir.join("b.f32").display().to_string(),
                "--w",
                &w.to_string(),
                "--h",
                &h.to_string(),
                "--c",
                "3",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            let Some(r) = python("eval_ref.py", &args) else { return };
            let (gp, gs) = (psnr(&a, b).unwrap(), ssim(ctx, &a, b).unwrap());
            let (wp, ws) = (r["psnr"].as_f64().unwrap(), r["ssim"].as_f64().unwrap());
            eprintln!("{what}: PSNR {gp:.6} vs {wp:.6}, SSIM {gs:.7} vs {ws:.7}");
            assert!(rel(gp, wp) <= 1e-4, "{what}: PSNR {gp} vs skimage-side {wp}");
            assert!(rel(gs, ws) <= 1e-4, "{what}: SSIM {gs} vs skimage {ws}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    });
}

#[test]
fn normal_metrics_match_reference_both_poolings() {
    let mut rng = Rng::new(5);
    let (w, h) = (40, 30);
    let dir = tmp_dir("nrm");
    let mut pairs = Vec::new();
    let (mut pa, mut ga, mut ma) = (vec![], vec![], vec![]);
    for img in 0..3 {
        let mut gd = Vec::new();
        let mut pd = Vec::new();
        let mut md = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let n = [rng.normal(), rng.normal(), rng.normal().abs() + 0.5];
                let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                let noise = 0.1 + 0.2 * img as f64;
                let p = [n[0] / l + noise * rng.normal(), n[1] / l + noise * rng.normal(), n[2] / l];
                let pl = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                for k in 0..3 {
                    gd.push(((n[k] / l + 1.0) / 2.0) as f32);
                    pd.push(((p[k] / pl + 1.0) / 2.0) as f32);
                }
                md.push(if (x + y + img) % 3 == 0 || x < 5 * (img + 1) { 0.0 } else { 1.0 });
            }
        }
        let f = |n: &str| dir.join(format!("{n}{img}.f32"));
        write_f32(&f("p"), pd.iter().copied());
        write_f32(&f("g"), gd.iter().copied());
        write_f32(&f("m"), md.iter().copied());
        pa.push(f("p").display().to_string());
        ga.push(f("g").display().to_string());
        ma.push(f("m").display().to_string());
        pairs.push((
            Image::new(w, h, 3, pd).unwrap(),
            Image::new(w, h, 3, gd).unwrap(),
            Some(Image::new(w, h, 1, md).unwrap()),
        ));
    }
    let r = normals::evaluate(&pairs).unwrap();
    let args: Vec<String> = vec![
        "normals".into(),
        "--pred".into(),
        pa.join(","),
        "--gt".into(),
        ga.join(","),
        "--mask".into(),
        ma.join(","),
        "--w".into(),
        w.to_string(),
        "--h".into(),
        h.to_string(),
    ];
    let Some(want) = python("eval_ref.py", &args) else { return };
    for (pool, got) in [("pooled", &r.pooled), ("per_image", &r.per_image)] {
        let wv = &want[pool];
        for (k, g) in [
            ("mean", got.mean),
            ("median", got.median),
            ("rmse", got.rmse),
            ("within_11_25", got.within_11_25),
            ("within_22_5", got.within_22_5),
            ("within_30", got.within_30),
        ] {
            let wk = wv[k].as_f64().unwrap();
            eprintln!("{pool} {k}: {g:.6} vs {wk:.6}");
            assert!(rel(g, wk) <= 1e-4, "{pool} {k}: dimer {g} vs numpy {wk}");
        }
    }
    assert!((r.pooled.median - r.per_image.median).abs() > 1e-3, "the poolings should differ on unequal images");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn lpips_matches_numpy_reference() {
    gpu_test(|ctx| {
        let mut any = false;
        for bb in [Backbone::Alex, Backbone::Vgg] {
            let path = weights_dir().join(bb.file_name());
            let lp = match Lpips::load(ctx, bb) {
                Ok(l) => l,
                Err(e) => {
                    assert!(e.to_string().contains(&path.display().to_string()), "error must name the file: {e}");
                    eprintln!("SKIP LPIPS {}: {e}", bb.name());
                    continue;
                }
            };
            any = true;
            let dir = tmp_dir(&format!("lpips-{}", bb.name()));
            let mut rng = Rng::new(21);
            let mut vals = Vec::new();
            // VGG is ~10x AlexNet's work and the numpy reference convolves naively: one smaller
            // pair keeps the test short while still covering every layer.
            let (pairs, side) = if bb == Backbone::Vgg { (2, 32) } else { (3, 64) };
            for k in 0..pairs {
                let a = test_image(&mut rng, side, side);
                let b = if k == 0 {
                    test_image(&mut rng, side, side)
                } else {
                    Image::new(
                        side,
                        side,
                        3,
                        a.data
                            .iter()
                            .map(|v| (v + 0.15 * k as f32 * (rng.uniform() as f32 - 0.5)).clamp(0.0, 1.0))
                            .collect(),
                    )
                    .unwrap()
                };
                let (got, gl) = lp.distance_layers(&a, &b).unwrap();
                write_f32(&dir.join("a.f32"), a.data.iter().copied());
                write_f32(&dir.join("b.f32"), b.data.iter().copied());
                let args: Vec<String> = [
                    "--net",
                    bb.name(),
                    "--a",
                    &dir.join("a.f32").display().to_string(),
                    "--b",
                    &dir.join("b.f32").display().to_string(),
                    "--w",
                    &side.to_string(),
                    "--h",
                    &side.to_string(),
                    "--weights",
                    &path.display().to_string(),
                ]
                .iter()
                .map(|s| s.to_string())
                .collect();
                let Some(r) = python("lpips_ref.py", &args) else { return };
                let want = r["lpips"].as_f64().unwrap();
                eprintln!(
                    "LPIPS {} pair {k}: dimer {got:.7} numpy {want:.7} rel {:.2e} layers {gl:?}",
                    bb.name(),
                    rel(got, want)
                );
                assert!(rel(got, want) <= 2e-4, "LPIPS {} pair {k}: {got} vs {want}", bb.name());
                vals.push(got);
            }
            assert!(vals.iter().all(|&v| v > 1e-3), "LPIPS of different images must be > 0: {vals:?}");
            assert!(
                lp.distance(&test_image(&mut Rng::new(1), side, side), &test_image(&mut Rng::new(1), side, side))
                    .unwrap()
                    .abs()
                    < 1e-6
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
        if !any {
            eprintln!("SKIP: no LPIPS weights in {} (python3 tools/convert_lpips.py)", weights_dir().display());
        }
    });
}

#[test]
fn lpips_missing_weights_error_names_the_file() {
    gpu_test(|ctx| {
        let p = std::env::temp_dir().join("dimer-no-such-dir/alex.safetensors");
        let e = Lpips::load_from(ctx, Backbone::Alex, &p).err().expect("must fail");
        let s = e.to_string();
        assert!(s.contains(&p.display().to_string()) && s.contains("convert_lpips.py"), "{s}");
    });
}

fn run_ok(c: &mut Command, what: &str) -> String {
    let o = c.output().unwrap();
    let (so, se) = (String::from_utf8_lossy(&o.stdout).to_string(), String::from_utf8_lossy(&o.stderr).to_string());
    assert!(o.status.success(), "{what} failed:\n{so}\n{se}");
    assert!(!se.contains("[vulkan"), "{what}: validation messages:\n{se}");
    so
}

/// Blue share of an sRGB pixel: viridis runs from blue-purple (≈0.55) to yellow (≈0.07), and a
/// share is unchanged by the shading's uniform scaling up to the sRGB curve.
fn blue_share(p: &[u8]) -> f64 {
    p[2] as f64 / (p[0] as f64 + p[1] as f64 + p[2] as f64).max(1.0)
}

#[test]
fn eval_sheet_colours_prediction_by_distance() {
    let dir = tmp_dir("sheet");
    let (gd, pd, out) = (dir.join("gt"), dir.join("pred"), dir.join("out"));
    for d in [&gd, &pd] {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut gt = Mesh::load(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/spot/spot.obj")).unwrap();
    gt.normalize();
    gt.uvs = None;
    gt.materials.clear();
    gt.triangle_material.clear();
    // The prediction: the upper part (file Y-up; height t > 0.62) pushed out along the normal by
    // 0.09, blended in over t in [0.5, 0.62]; the lower part untouched.
    let (lo, hi) = gt.bounds().unwrap();
    let nrm = gt.compute_normals();
    let mut pred = gt.clone();
    for (p, n) in pred.positions.iter_mut().zip(&nrm) {
        let t = (p[1] - lo[1]) / (hi[1] - lo[1]);
        let w = ((t - 0.5) / 0.12).clamp(0.0, 1.0);
        for k in 0..3 {
            p[k] += 0.09 * w * n[k];
        }
    }
    pred.normals = None;
    gt.save(gd.join("spot.obj")).unwrap();
    pred.save(pd.join("spot.obj")).unwrap();
    let res = 128u32;
    let so = run_ok(
        dimer()
            .args([
                "--validate",
                "eval",
                "--align",
                "none",
                "--points",
                "20000",
                "--sheet-res",
                &res.to_string(),
                "--pred",
            ])
            .arg(&pd)
            .arg("--gt")
            .arg(&gd)
            .arg("--out")
            .arg(&out),
        "dimer eval",
    );
    assert!(
        so.contains("sheets: top row GT") && so.contains("spot_sheet.png"),
        "report does not mention the sheet:\n{so}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    assert_eq!(doc["sheet"]["range"], serde_json::json!([0.0, 0.1]));
    assert!(doc["pairs"][0]["sheet"].as_str().unwrap().ends_with("spot_sheet.png"));
    let img = image::open(out.join("spot_sheet.png")).unwrap().to_rgb8();
    let legend = (res / 6).max(24);
    assert_eq!((img.width(), img.height()), (4 * res, 2 * res + legend));
    let px = |x: u32, y: u32| img.get_pixel(x, y).0;
    let fg = |p: [u8; 3]| p.iter().any(|&c| c < 245);
    for v in 0..4 {
        let (x0, x1) = (v * res, (v + 1) * res);
        // GT panel: an object, not white.
        let gt_fg = (0..res).flat_map(|y| (x0..x1).map(move |x| (x, y))).filter(|&(x, y)| fg(px(x, y))).count();
        assert!(gt_fg > (res * res / 20) as usize, "view {v}: GT panel is almost white ({gt_fg} px)");
        // Prediction panel: the top third of the object (displaced) is yellower than the bottom third.
        let pts: Vec<(u32, u32)> =
            (res..2 * res).flat_map(|y| (x0..x1).map(move |x| (x, y))).filter(|&(x, y)| fg(px(x, y))).collect();
        assert!(pts.len() > (res * res / 20) as usize, "view {v}: prediction panel is almost white");
        let (ymin, ymax) = (pts.iter().map(|p| p.1).min().unwrap(), pts.iter().map(|p| p.1).max().unwrap());
        let third = (ymax - ymin) / 3;
        let mean = |sel: &dyn Fn(u32) -> bool| {
            let v: Vec<f64> = pts.iter().filter(|p| sel(p.1)).map(|&(x, y)| blue_share(&px(x, y))).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let (top, bottom) = (mean(&|y| y < ymin + third), mean(&|y| y > ymax - third));
        eprintln!("view {v}: blue share top {top:.3} bottom {bottom:.3}");
        assert!(bottom > 0.45, "view {v}: undisplaced part should be near viridis(0) (blue share {bottom:.3})");
        assert!(top < bottom - 0.15, "view {v}: displaced part not yellower: top {top:.3} vs bottom {bottom:.3}");
    }
    // The legend: viridis from purple (left) to yellow (right).
    let ly = 2 * res + legend / 4;
    let (l, r) = (px(4 * res / 10 + 1, ly), px(4 * res - 4 * res / 10 - 2, ly));
    assert!(blue_share(&l) > 0.5 && blue_share(&r) < 0.1, "legend ends {l:?} {r:?}");
    // --no-sheet writes none.
    let out2 = dir.join("out2");
    run_ok(
        dimer()
            .args(["eval", "--no-sheet", "--points", "2000", "--pred"])
            .arg(pd.join("spot.obj"))
            .arg("--gt")
            .arg(gd.join("spot.obj"))
            .arg("--out")
            .arg(&out2),
        "dimer eval --no-sheet",
    );
    assert!(out2.join("eval.json").exists() && !out2.join("spot_sheet.png").exists());
}

/// Every mesh of ../shared/data/meshes (the first .obj/.glb/.gltf/.ply of each folder) renders
/// and scores perfectly against itself (independent samplings, so CD is small, not 0).
#[test]
fn every_shared_mesh_renders_and_evaluates() {
    let Some(root) = shared_meshes() else { return };
    let t0 = std::time::Instant::now();
    let mut folders: Vec<PathBuf> =
        std::fs::read_dir(&root).unwrap().filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    folders.sort();
    let dir = tmp_dir("shared");
    let mut done = 0;
    for f in &folders {
        let mut files: Vec<PathBuf> = std::fs::read_dir(f)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension()
                    .map(|e| ["obj", "glb", "gltf", "ply"].contains(&e.to_string_lossy().to_lowercase().as_str()))
                    .unwrap_or(false)
            })
            .collect();
        files.sort();
        let Some(mesh) = files.first() else { continue };
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let (r_out, e_out) = (dir.join(format!("{name}-render")), dir.join(format!("{name}-eval")));
        let t = std::time::Instant::now();
        run_ok(
            dimer()
                .args(["--validate", "render"])
                .arg(mesh)
                .args(["--views", "demo4", "--res", "64", "--out"])
                .arg(&r_out),
            &format!("render {name}"),
        );
        for i in 0..4 {
            let p = r_out.join(format!("view_{i:02}_rgb.png"));
            let img = image::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).to_rgb8();
            assert_eq!(img.dimensions(), (64, 64), "{}", p.display());
            assert!(img.pixels().any(|p| p.0 != [255, 255, 255]), "{}: all white", p.display());
        }
        assert!(
            r_out.join("cameras.json").is_file() && r_out.join("contact_sheet.png").is_file(),
            "{name}: render outputs missing"
        );
        run_ok(
            dimer()
                .args(["--validate", "eval", "--pred"])
                .arg(mesh)
                .arg("--gt")
                .arg(mesh)
                .args(["--points", "4000", "--no-sheet", "--out"])
                .arg(&e_out),
            &format!("eval {name}"),
        );
        assert!(e_out.join("eval.csv").is_file(), "{name}: eval.csv missing");
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(e_out.join("eval.json")).unwrap()).unwrap();
        let p = &doc["pairs"][0];
        let (cd, f1) =
            (p["cd_l2_mean"].as_f64().unwrap_or_else(|| panic!("{name}: no CD in {p}")), p["f1"].as_f64().unwrap());
        eprintln!(
            "{name:<20} {} CD {cd:.5} F1 {f1:.5} ({:.2} s)",
            mesh.file_name().unwrap().to_string_lossy(),
            t.elapsed().as_secs_f64()
        );
        // Two independent 4000-point samplings of one surface in the [-1,1] box: the mean
        // nearest-neighbour gap is about half the sample spacing (sqrt(area/4000) <= 0.08).
        assert!(cd > 0.0 && cd < 0.04, "{name}: self CD {cd}");
        assert!(f1 >= 0.999, "{name}: self F1 {f1}");
        assert!(
            doc["sheet"].is_null()
                && !e_out.join(format!("{}_sheet.png", mesh.file_stem().unwrap().to_string_lossy())).exists()
        );
        done += 1;
    }
    assert!(done >= 10, "only {done} meshes found in {}", root.display());
    eprintln!("{done} meshes rendered and evaluated in {:.1} s", t0.elapsed().as_secs_f64());
}
