//! Split-sum PBR (src/render/pbr): the env preprocessing and the light maps against an
//! independent numpy reference (tools/pbr_ref.py), the BRDF table against brute-force
//! quadrature, the prefiltered lobes and the irradiance against direct integration of a
//! synthetic environment, the frame convention, the shading op's gradients against finite
//! differences (r = 1 included), the on-disk cache, and bad inputs.

#[path = "common/mod.rs"]
mod common;

use common::{gpu_test, python_with, tmp_dir, Rng};
use dimer::io::Image;
use dimer::ops::layout::concat;
use dimer::render::camera::Camera;
use dimer::render::pbr::envmap::{self, cache_file, cone_cut};
use dimer::render::pbr::*;
use dimer::{Context, Shape, Tape, Tensor};
use std::f64::consts::PI;
use std::path::Path;

type V3 = [f64; 3];

/// Samples per texel of the BRDF tables the shading tests use (the table's own accuracy test
/// uses the default, `lut::LUT_SAMPLES`).
const LUT_TEST_SAMPLES: u32 = 1024;

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: V3) -> V3 {
    let l = dot(a, a).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

/// The synthetic environment: radiance in the render-frame (Y-up) unit direction `d`, a smooth
/// sky with a sun lobe of about 18°.
fn sky(d: V3) -> V3 {
    let sun = normalize([0.5, 0.6, -0.62]);
    let s = 4.0 * (-(1.0 - dot(d, sun)) / 0.05).exp();
    [0.3 + 0.2 * d[1] + 0.1 * d[0] + s, 0.25 + 0.15 * d[2] + 0.6 * s, 0.2 + 0.1 * d[1] * d[1] + 0.3 * s]
}

/// An equirect image of `f` (pixel centres; u = atan2(d.x, −d.z)/2π + 0.5, v = acos(d.y)/π).
fn equirect(w: usize, h: usize, f: impl Fn(V3) -> V3) -> Image {
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let th = (y as f64 + 0.5) / h as f64 * PI;
            let ph = ((x as f64 + 0.5) / w as f64 - 0.5) * 2.0 * PI;
            let c = f([th.sin() * ph.sin(), th.cos(), -th.sin() * ph.cos()]);
            data.extend(c.map(|v| v as f32));
        }
    }
    Image::new(w, h, 3, data).unwrap()
}

fn opts(res: u32, min_res: u32) -> EnvOptions {
    EnvOptions { res, min_res, ..Default::default() }
}

/// `M` points of a Fibonacci sphere (equal-area, weight 4π/M each).
fn fibonacci(m: usize) -> Vec<V3> {
    let ga = PI * (3.0 - 5f64.sqrt());
    (0..m)
        .map(|k| {
            let z = 1.0 - (2 * k + 1) as f64 / m as f64;
            let r = (1.0 - z * z).sqrt();
            let p = k as f64 * ga;
            [r * p.cos(), r * p.sin(), z]
        })
        .collect()
}

/// The texel-centre direction of (face, row j, column i) on an n² face (nvdiffrec
/// `cube_to_dir`, written out from the table in docs/pbr.md).
fn texel_dir(f: usize, j: usize, i: usize, n: usize) -> V3 {
    let u = 2.0 * (i as f64 + 0.5) / n as f64 - 1.0;
    let v = 2.0 * (j as f64 + 0.5) / n as f64 - 1.0;
    normalize(match f {
        0 => [1.0, -v, -u],
        1 => [-1.0, -v, u],
        2 => [u, 1.0, v],
        3 => [u, -1.0, -v],
        4 => [u, -v, 1.0],
        _ => [-u, -v, -1.0],
    })
}

fn texel(t: &[f32], f: usize, j: usize, i: usize, n: usize) -> V3 {
    let k = ((f * n + j) * n + i) * 3;
    [t[k] as f64, t[k + 1] as f64, t[k + 2] as f64]
}

/// A view's inputs: random normals (lengths 0.5–1.5, about half facing away from the camera),
/// positions near the origin, a mask with ~15% background.
struct Scene {
    h: usize,
    w: usize,
    normals: Vec<f32>,
    positions: Vec<f32>,
    mask: Vec<f32>,
    cam: Camera,
}

fn scene(h: usize, w: usize, seed: u64) -> Scene {
    let mut rng = Rng::new(seed);
    let n = h * w;
    let mut normals = Vec::with_capacity(3 * n);
    for _ in 0..n {
        let d = normalize([rng.normal(), rng.normal(), rng.normal()]);
        let l = rng.range(0.5, 1.5);
        normals.extend(d.map(|x| (x * l) as f32));
    }
    let positions = rng.vec_uniform(3 * n, -0.5, 0.5);
    let mask = (0..n).map(|_| if rng.uniform() < 0.85 { 1.0 } else { 0.0 }).collect();
    Scene { h, w, normals, positions, mask, cam: Camera::orbit(30.0, 20.0, 4.0, 30.0) }
}

impl Scene {
    fn tensors(&self, c: &Context) -> (Tensor, Tensor, Tensor) {
        let t = |d: &[f32], s: Vec<usize>| Tensor::from_f32(c, d, s).unwrap();
        (
            t(&self.normals, vec![self.h, self.w, 3]),
            t(&self.positions, vec![self.h, self.w, 3]),
            t(&self.mask, vec![self.h, self.w]),
        )
    }
}

fn write_f32(path: &Path, v: &[f32]) {
    std::fs::write(path, bytemuck::cast_slice(v)).unwrap();
}

fn read_f32(path: &Path) -> Vec<f32> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).fold(0.0, f64::max)
}

/// (a) Every stage against tools/pbr_ref.py on a 24² cube (4 levels: r = 0.04, 0.52, 1, 1) and a
/// 37×23 view, at r = 0.3 (between levels 0 and 1) and r = 1 (level 2), shaded image included.
#[test]
fn env_and_light_maps_match_the_numpy_reference() {
    if let Err(why) = python_with("numpy") {
        eprintln!("skipping: python3 with numpy is not available ({why})");
        return;
    }
    gpu_test(|c| {
        let img = equirect(64, 32, sky);
        // A small texel budget, so that level 1 (12², cut 67.8°: ~270 texels) sums over level 2.
        let o = EnvOptions { max_cone_texels: 100.0, ..opts(24, 3) };
        let env = EnvMap::from_equirect(c, &img, &o).unwrap();
        assert_eq!(env.roughness, [0.04, 0.52, 1.0, 1.0]);
        assert_eq!(envmap::source_level(&o.sizes().unwrap(), 1, cone_cut(0.52, o.cutoff), o.max_cone_texels), 2);
        // A cheaper table than the default (the reference computes the rows it reads with the
        // same sample count).
        let lut = brdf_lut_with(c, LUT_TEST_SAMPLES).unwrap();
        let s = scene(37, 23, 7);
        let (n, p, m) = s.tensors(c);
        let g = GBuffer { normals: &n, positions: &p, mask: &m, camera: &s.cam };
        let mat = Material { metallic: 0.3, albedo: [0.8, 0.5, 0.2] };
        for r in [0.3f32, 1.0] {
            let dir = tmp_dir(&format!("pbr-ref-{r}"));
            write_f32(&dir.join("equirect.f32"), &img.data);
            write_f32(&dir.join("normals.f32"), &s.normals);
            write_f32(&dir.join("positions.f32"), &s.positions);
            write_f32(&dir.join("mask.f32"), &s.mask);
            let cp = s.cam.position();
            let params = serde_json::json!({
                "eq_w": 64, "eq_h": 32, "res": o.res, "min_res": o.min_res, "cutoff": o.cutoff, "max_cone_texels": o.max_cone_texels,
                "H": s.h, "W": s.w, "campos": [cp.x, cp.y, cp.z], "roughness": r, "background": 1.0,
                "shaded": true, "metallic": mat.metallic, "kd": mat.albedo, "lut_samples": LUT_TEST_SAMPLES,
            });
            std::fs::write(dir.join("params.json"), params.to_string()).unwrap();
            let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/pbr_ref.py");
            let st = std::process::Command::new("python3").arg(script).arg(&dir).status().unwrap();
            assert!(st.success(), "tools/pbr_ref.py failed");
            for (k, t) in env.specular.iter().enumerate() {
                let (got, want) = (t.to_vec_f32().unwrap(), read_f32(&dir.join(format!("spec_{k}.f32"))));
                let e = max_abs(&got, &want);
                let at = (0..got.len())
                    .max_by(|&a, &b| (got[a] - want[a]).abs().total_cmp(&(got[b] - want[b]).abs()))
                    .unwrap();
                assert!(e < 2e-4, "specular level {k}: max |Δ| {e:.2e} at {at}: {} vs {}", got[at], want[at]);
            }
            let e = max_abs(&env.diffuse.to_vec_f32().unwrap(), &read_f32(&dir.join("diffuse.f32")));
            assert!(e < 2e-4, "irradiance: max |Δ| {e:.2e}");
            let mut so = ShadeOptions::new(r);
            so.shaded = Some((mat, &lut));
            let lm = shade(&env, &g, &so).unwrap();
            let want = read_f32(&dir.join("out.f32"));
            let (d, sp, sh) = (
                lm.diffuse.to_vec_f32().unwrap(),
                lm.specular.to_vec_f32().unwrap(),
                lm.shaded.unwrap().to_vec_f32().unwrap(),
            );
            write_f32(&dir.join("gpu_diffuse.f32"), &d);
            write_f32(&dir.join("gpu_specular.f32"), &sp);
            let mut worst = [0f64; 3];
            for px in 0..s.h * s.w {
                for ch in 0..3 {
                    for (k, got) in [&d, &sp, &sh].iter().enumerate() {
                        let e = (got[3 * px + ch] as f64 - want[9 * px + 3 * k + ch] as f64).abs();
                        worst[k] = worst[k].max(e);
                    }
                }
            }
            eprintln!("r = {r}: max |Δ| diffuse {:.2e}, specular {:.2e}, shaded {:.2e}", worst[0], worst[1], worst[2]);
            assert!(worst.iter().all(|&e| e < 3e-5), "r = {r}: light maps differ from numpy: {worst:?}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    });
}

/// PRM's r = 1 behaviour behind its flag: the NaN mip clamps to level 0, i.e. the r = 0.04 lobe.
#[test]
fn the_prm_nan_mip_flag_selects_level_zero_at_r_one() {
    gpu_test(|c| {
        let env = EnvMap::from_equirect(c, &equirect(64, 32, sky), &opts(24, 3)).unwrap();
        let s = scene(9, 7, 3);
        let (n, p, m) = s.tensors(c);
        let g = GBuffer { normals: &n, positions: &p, mask: &m, camera: &s.cam };
        let mut prm = ShadeOptions::new(1.0);
        prm.prm_nan_mip = true;
        let a = shade(&env, &g, &prm).unwrap().specular.to_vec_f32().unwrap();
        let b = light_maps(&env, &g, 0.04).unwrap().specular.to_vec_f32().unwrap();
        let ours = light_maps(&env, &g, 1.0).unwrap().specular.to_vec_f32().unwrap();
        assert_eq!(a, b);
        assert!(max_abs(&a, &ours) > 0.05, "r = 1 should differ from the mirror-like level");
    });
}

/// (b) The BRDF table against midpoint quadrature over the hemisphere (uniform in cos θ and φ,
/// 4M points) of the same single-scatter GGX integrand, at texel centres.
#[test]
fn brdf_lut_matches_brute_force_quadrature() {
    gpu_test(|c| {
        let lut = brdf_lut(c).unwrap().to_vec_f32().unwrap();
        assert!(lut.iter().all(|v| v.is_finite() && *v >= 0.0));
        for (row, col) in [(128usize, 128usize), (200, 230), (100, 40), (77, 250), (250, 10)] {
            let nov = (col as f64 + 0.5) / 256.0;
            let r = (row as f64 + 0.5) / 256.0;
            let (a, a2) = (r * r, r.powi(4));
            let v = [(1.0 - nov * nov).sqrt(), 0.0, nov];
            let (k1, k2) = (2000usize, 2000usize);
            let (mut sa, mut sb) = (0.0, 0.0);
            for i in 0..k1 {
                let ct = (i as f64 + 0.5) / k1 as f64;
                let st = (1.0 - ct * ct).sqrt();
                for j in 0..k2 {
                    let ph = (j as f64 + 0.5) / k2 as f64 * 2.0 * PI;
                    let l = [st * ph.cos(), st * ph.sin(), ct];
                    let h = normalize([l[0] + v[0], l[1] + v[1], l[2] + v[2]]);
                    let (nol, noh, voh) = (ct, h[2], dot(v, h));
                    let d = a2 / (PI * ((noh * noh) * (a2 - 1.0) + 1.0).powi(2));
                    let vis =
                        0.5 / (nol * (nov * nov * (1.0 - a2) + a2).sqrt() + nov * (nol * nol * (1.0 - a2) + a2).sqrt());
                    let fc = (1.0 - voh).powi(5);
                    let f = d * vis * nol;
                    sa += (1.0 - fc) * f;
                    sb += fc * f;
                }
            }
            let dw = 2.0 * PI / (k1 * k2) as f64;
            let (wa, wb) = (sa * dw, sb * dw);
            let t = (row * 256 + col) * 2;
            let (ga, gb) = (lut[t] as f64, lut[t + 1] as f64);
            eprintln!("LUT NdotV {nov:.3} r {r:.3} (α {a:.3}): ({ga:.4}, {gb:.4}) vs quadrature ({wa:.4}, {wb:.4})");
            assert!((ga - wa).abs() < 3e-3 && (gb - wb).abs() < 3e-3, "LUT at row {row} col {col}");
        }
    });
}

/// (c) Prefiltered texels against direct integration of the continuous environment over the
/// same GGX lobe and cone (400K Fibonacci directions); r = 0.04 against the radiance itself.
/// The cut itself (not tested away: the reference applies it too) keeps 98% of the r = 0.52
/// lobe's weight; the test prints the full-lobe value beside it.
#[test]
fn prefiltered_lobes_match_direct_integration() {
    gpu_test(|c| {
        let pts = fibonacci(400_000);
        let skies: Vec<V3> = pts.iter().map(|&d| sky(d)).collect();
        let img = equirect(256, 128, sky);
        // The default budget (every level sums its own texels) and one that makes level 1
        // (24², ~1075 texels in its cone) sum over the 12² box level.
        // Measured: ≤ 2.4e-3 with every level's own texels, ≤ 9.3e-3 with the coarser sources.
        for (budget, tol) in [(4096.0, 5e-3), (300.0, 1.5e-2)] {
            let o = EnvOptions { max_cone_texels: budget, ..opts(48, 6) };
            let env = EnvMap::from_equirect(c, &img, &o).unwrap();
            assert_eq!(env.roughness, [0.04, 0.52, 1.0, 1.0]);
            let src = envmap::source_level(&o.sizes().unwrap(), 1, cone_cut(0.52, o.cutoff), budget);
            assert_eq!(src, if budget > 1000.0 { 1 } else { 2 });
            for (k, texels) in [
                (0usize, [(2usize, 5usize, 30usize), (0, 23, 23), (4, 40, 7)]),
                (1, [(2, 5, 15), (0, 11, 11), (5, 0, 23)]),
                (2, [(2, 1, 8), (3, 6, 6), (1, 11, 0)]),
            ] {
                let n = env.level_size(k) as usize;
                let got = env.specular[k].to_vec_f32().unwrap();
                let r = env.roughness[k] as f64;
                let a2 = r.powi(4);
                let cc = cone_cut(r as f32, o.cutoff);
                for (f, j, i) in texels {
                    let (f, j, i) = (f, j % n, i % n);
                    let nd = texel_dir(f, j, i, n);
                    let want = if k == 0 {
                        sky(nd)
                    } else {
                        let (mut acc, mut ws, mut full, mut wfull) = ([0.0; 3], 0.0, [0.0; 3], 0.0);
                        for (l, s) in pts.iter().zip(&skies) {
                            let nl = dot(nd, *l);
                            if nl <= 0.0 {
                                continue;
                            }
                            let nh2 = 0.5 + 0.5 * nl;
                            let d = 1.0 - nh2 * (1.0 - a2);
                            let w = nl * a2 / (d * d);
                            for ch in 0..3 {
                                full[ch] += w * s[ch];
                                if nl >= cc {
                                    acc[ch] += w * s[ch];
                                }
                            }
                            wfull += w;
                            if nl >= cc {
                                ws += w;
                            }
                        }
                        eprintln!(
                        "budget {budget}: level {k} (r {r}): cone cut keeps {:.1}% of the lobe weight; full-lobe red {:.4} vs cut {:.4}",
                        100.0 * ws / wfull,
                        full[0] / wfull,
                        acc[0] / ws
                    );
                        acc.map(|v| v / ws)
                    };
                    let g = texel(&got, f, j, i, n);
                    let worst = (0..3).map(|ch| (g[ch] - want[ch]).abs() / want[ch].abs()).fold(0.0, f64::max);
                    eprintln!("budget {budget}: level {k} texel ({f},{j},{i}): max relative error {worst:.2e}");
                    for ch in 0..3 {
                        let rel = (g[ch] - want[ch]).abs() / want[ch].abs();
                        assert!(
                            rel < tol,
                            "budget {budget}: level {k} texel ({f},{j},{i}) ch {ch}: {} vs {} (rel {rel:.3})",
                            g[ch],
                            want[ch]
                        );
                    }
                }
            }
        }
    });
}

/// (d) Irradiance texels against ∫ L(ω) max(N·ω, 0) dω / π of the continuous environment
/// (measured ≤ 1.4e-3 relative).
#[test]
fn irradiance_matches_cosine_integration() {
    gpu_test(|c| {
        let env = EnvMap::from_equirect(c, &equirect(256, 128, sky), &opts(64, 16)).unwrap();
        let got = env.diffuse.to_vec_f32().unwrap();
        assert_eq!(env.diffuse.dims(), [6, 16, 16, 3]);
        let pts = fibonacci(400_000);
        let dw = 4.0 * PI / pts.len() as f64;
        for (f, j, i) in [(0usize, 0usize, 0usize), (2, 7, 8), (3, 15, 3), (4, 9, 12), (5, 2, 14), (1, 8, 8)] {
            let nd = texel_dir(f, j, i, 16);
            let mut want = [0.0; 3];
            for l in &pts {
                let w = dot(nd, *l).max(0.0) * dw / PI;
                if w > 0.0 {
                    let s = sky(*l);
                    for ch in 0..3 {
                        want[ch] += w * s[ch];
                    }
                }
            }
            let g = texel(&got, f, j, i, 16);
            let worst = (0..3).map(|ch| (g[ch] - want[ch]).abs() / want[ch]).fold(0.0, f64::max);
            eprintln!("irradiance texel ({f},{j},{i}): max relative error {worst:.2e}");
            for ch in 0..3 {
                let rel = (g[ch] - want[ch]).abs() / want[ch];
                assert!(rel < 5e-3, "irradiance texel ({f},{j},{i}) ch {ch}: {} vs {} (rel {rel:.4})", g[ch], want[ch]);
            }
        }
    });
}

/// The frame: world (triplane) Z-up reads the env's up (the image's top rows), and a world
/// direction (x, y, z) reads the env at render (y, z, x): the mirror direction of a camera on
/// +X is render +Z, the image's left/right edge (u = atan2(0, −1)/2π + 0.5 = 1).
#[test]
fn frames_follow_the_official_convention() {
    gpu_test(|c| {
        let img = equirect(128, 64, |d| {
            let u = d[0].atan2(-d[2]) / (2.0 * PI) + 0.5;
            let edge = !(0.1..=0.9).contains(&u);
            if d[1] > 0.0 {
                if edge {
                    [0.5, 0.0, 0.0]
                } else {
                    [0.5, 0.5, 0.5]
                }
            } else {
                [0.0, 0.0, 0.0]
            }
        });
        let env = EnvMap::from_equirect(c, &img, &opts(64, 16)).unwrap();
        let view = |cam: Camera, n: [f32; 3], r: f32| -> ([f32; 3], [f32; 3]) {
            let nt = Tensor::from_f32(c, &n, vec![1, 1, 3]).unwrap();
            let pt = Tensor::zeros(c, vec![1, 1, 3], dimer::DType::F32).unwrap();
            let mt = Tensor::full(c, vec![1, 1], 1.0).unwrap();
            let lm = light_maps(&env, &GBuffer { normals: &nt, positions: &pt, mask: &mt, camera: &cam }, r).unwrap();
            let v = |t: Tensor| -> [f32; 3] { t.to_vec_f32().unwrap().try_into().unwrap() };
            (v(lm.diffuse), v(lm.specular))
        };
        let srgb = dimer::io::image::linear_to_srgb;
        // Up-facing normal seen from above: the whole bright hemisphere (irradiance 0.5).
        let (d, _) = view(Camera::orbit(0.0, 40.0, 4.0, 30.0), [0.0, 0.0, 1.0], 0.5);
        assert!((d[0] - srgb(0.5)).abs() < 0.03, "up: {d:?}");
        // Down-facing normal seen from below: the dark hemisphere.
        let (d, _) = view(Camera::orbit(0.0, -40.0, 4.0, 30.0), [0.0, 0.0, -1.0], 0.5);
        assert!(d[0] < 0.05, "down: {d:?}");
        // Camera on +X at the horizon, normal +X: R = +X (world) = render +Z, near the horizon
        // of the image's edge band (red above the horizon); a sharp lobe reads it half-lit.
        let cam = Camera::orbit(0.0, 0.0, 4.0, 30.0);
        let (d, s) = view(cam, [1.0, 0.0, 0.0], 0.04);
        assert!((d[0] - srgb(0.25)).abs() < 0.03, "horizontal irradiance: {d:?}");
        assert!(s[0] > 0.3 && s[1] < 0.05, "mirror direction should see the red edge band: {s:?}");
        // Tilting the normal up reflects the view into the sky band: red, fully lit.
        let (_, s) = view(cam, [1.0, 0.0, 0.3], 0.04);
        assert!((s[0] - srgb(0.5)).abs() < 0.02 && s[1] < 0.02, "tilted: {s:?}");
    });
}

/// The seam-aware lookup is continuous across cube edges and at cube corners: mirror
/// directions within 1e-4 of an edge or corner read nearly the same value of a checkerboard
/// env at r = 0.04 (level 0 of a 24² cube), where a wrong neighbour texel would jump by the
/// checker contrast.
#[test]
fn cube_lookups_are_continuous_at_edges_and_corners() {
    gpu_test(|c| {
        let img = equirect(256, 128, |d| {
            let u = d[0].atan2(-d[2]) / (2.0 * PI) + 0.5;
            let v = d[1].clamp(-1.0, 1.0).acos() / PI;
            let x = if ((u * 64.0).floor() + (v * 32.0).floor()) as i64 % 2 == 0 { 0.1 } else { 0.9 };
            [x, 1.0 - x, 0.3 + 0.4 * u]
        });
        let env = EnvMap::from_equirect(c, &img, &opts(24, 3)).unwrap();
        // Render-frame points on edges (one coordinate ±1 shared by two faces) and corners.
        let targets: [V3; 8] = [
            [1.0, 1.0, 0.3],
            [1.0, 0.2, -1.0],
            [-0.4, 1.0, 1.0],
            [-1.0, -0.7, -1.0],
            [1.0, 1.0, 1.0],
            [-1.0, 1.0, -1.0],
            [1.0, -1.0, -1.0],
            [-1.0, -1.0, 1.0],
        ];
        let mut rng = Rng::new(9);
        let mut worst = 0f64;
        for t in targets {
            let t = normalize(t);
            let rw = [t[2], t[0], t[1]]; // render (a, b, c) is world (c, a, b)
            let (az, el) = (rw[1].atan2(rw[0]).to_degrees(), rw[2].asin().to_degrees());
            let cam = Camera::orbit(az as f32 + 20.0, el as f32 * 0.5, 4.0, 30.0);
            let p = cam.position();
            let wo = normalize([p.x as f64, p.y as f64, p.z as f64]);
            let mut normals = Vec::new();
            for k in 0..9 {
                let d = if k == 0 {
                    rw
                } else {
                    let q = normalize([rng.normal(), rng.normal(), rng.normal()]);
                    normalize([rw[0] + 1e-4 * q[0], rw[1] + 1e-4 * q[1], rw[2] + 1e-4 * q[2]])
                };
                normals.extend(normalize([wo[0] + d[0], wo[1] + d[1], wo[2] + d[2]]).map(|x| x as f32));
            }
            let nt = Tensor::from_f32(c, &normals, vec![1, 9, 3]).unwrap();
            let pt = Tensor::zeros(c, vec![1, 9, 3], dimer::DType::F32).unwrap();
            let mt = Tensor::full(c, vec![1, 9], 1.0).unwrap();
            let g = GBuffer { normals: &nt, positions: &pt, mask: &mt, camera: &cam };
            let s = light_maps(&env, &g, 0.04).unwrap().specular.to_vec_f32().unwrap();
            for k in 1..9 {
                for ch in 0..3 {
                    worst = worst.max((s[3 * k + ch] - s[ch]).abs() as f64);
                }
            }
        }
        eprintln!("largest change within 1e-4 of an edge or corner: {worst:.2e}");
        assert!(worst < 5e-3, "the cube lookup jumps by {worst} across a seam");
    });
}

/// Central differences with a kink guard: bilinear filtering, the sRGB clamp and the LUT make
/// the op piecewise smooth, so a probe whose one-sided differences disagree has a kink inside
/// [x − ε, x + ε] and is skipped (at most a quarter of the probes may be).
#[allow(clippy::too_many_arguments)]
fn fd_check(
    c: &Context,
    name: &str,
    inputs: &[(Vec<f32>, Vec<usize>)],
    candidates: &[usize],
    f: impl Fn(&[Tensor]) -> dimer::Result<Tensor>,
    eps: f32,
    tol: f64,
    probes: usize,
) -> Vec<Vec<f32>> {
    let tape = Tape::new();
    let ts: Vec<Tensor> =
        inputs.iter().map(|(d, s)| tape.watch(&Tensor::from_f32(c, d, Shape::new(s.clone())).unwrap())).collect();
    let out = f(&ts).unwrap();
    let mut rng = Rng::new(0xFD ^ out.numel() as u64);
    let w = rng.vec_uniform(out.numel(), -1.0, 1.0);
    let seed = Tensor::from_f32(c, &w, out.shape().clone()).unwrap();
    let grads = tape.backward_with(&out, &seed).unwrap();
    let eval = |k: usize, data: &[f32]| -> f64 {
        let ins: Vec<Tensor> = inputs
            .iter()
            .enumerate()
            .map(|(j, (d, s))| Tensor::from_f32(c, if j == k { data } else { d }, Shape::new(s.clone())).unwrap())
            .collect();
        f(&ins).unwrap().to_vec_f32().unwrap().iter().zip(&w).map(|(&a, &b)| a as f64 * b as f64).sum()
    };
    let mut all = Vec::new();
    for (k, (d, _)) in inputs.iter().enumerate() {
        let g = grads.get(&ts[k]).expect("no gradient").to_vec_f32().unwrap();
        assert!(g.iter().all(|v| v.is_finite()), "{name}: non-finite gradient of input {k}");
        let f0 = eval(k, d);
        let (mut checked, mut skipped) = (0, 0);
        for _ in 0..probes {
            let i = candidates[(rng.next_u64() as usize) % candidates.len()] * 3 + (rng.next_u64() as usize) % 3;
            let mut p = d.clone();
            p[i] = d[i] + eps;
            let fp = eval(k, &p);
            p[i] = d[i] - eps;
            let fm = eval(k, &p);
            let (fwd, bwd) = ((fp - f0) / eps as f64, (f0 - fm) / eps as f64);
            let scale = fwd.abs().max(bwd.abs()).max(g[i].abs() as f64).max(1.0);
            if (fwd - bwd).abs() > tol * scale {
                skipped += 1;
                continue;
            }
            checked += 1;
            let fd = 0.5 * (fwd + bwd);
            let err = (g[i] as f64 - fd).abs();
            assert!(
                err <= tol * scale,
                "{name}: d/d input{k}[{i}]: tape {} vs central difference {fd} (err {err:.3e})",
                g[i]
            );
        }
        eprintln!("{name}: input {k}: {checked} probes checked, {skipped} skipped at kinks");
        assert!(skipped * 4 <= probes, "{name}: input {k}: {skipped} of {probes} probes hit kinks");
        all.push(g);
    }
    all
}

/// (e) d/d normals and d/d positions of the light maps and the shaded image against finite
/// differences on a 37×23 view and a 24² cube, at r = 0.3 (two mips mixed) and r = 1.0.
#[test]
fn shading_gradients_match_finite_differences() {
    gpu_test(|c| {
        let env = EnvMap::from_equirect(c, &equirect(64, 32, sky), &opts(24, 3)).unwrap();
        let lut = brdf_lut_with(c, LUT_TEST_SAMPLES).unwrap();
        let s = scene(37, 23, 11);
        let mt = Tensor::from_f32(c, &s.mask, vec![s.h, s.w]).unwrap();
        let inside: Vec<usize> = (0..s.h * s.w).filter(|&i| s.mask[i] > 0.0).collect();
        let inputs = [(s.normals.clone(), vec![s.h, s.w, 3]), (s.positions.clone(), vec![s.h, s.w, 3])];
        let mat = Material { metallic: 0.4, albedo: [0.7, 0.4, 0.3] };
        // (roughness, with the shaded image, which outputs the checked function returns: all
        // three, or a subset, so that the backward runs with only some gradients present).
        let cases: [(f32, bool, &[usize]); 5] = [
            (0.3, true, &[0, 1, 2]),
            (1.0, true, &[0, 1, 2]),
            (1.0, false, &[0, 1]),
            (0.3, true, &[1]),
            (0.7, true, &[0, 2]),
        ];
        for (r, shaded, picks) in cases {
            let f = |ts: &[Tensor]| {
                let g = GBuffer { normals: &ts[0], positions: &ts[1], mask: &mt, camera: &s.cam };
                let mut o = ShadeOptions::new(r);
                if shaded {
                    o.shaded = Some((mat, &lut));
                }
                let lm = shade(&env, &g, &o)?;
                let all = [Some(&lm.diffuse), Some(&lm.specular), lm.shaded.as_ref()];
                let parts: Vec<&Tensor> = picks.iter().map(|&k| all[k].unwrap()).collect();
                if parts.len() == 1 {
                    Ok(parts[0].clone())
                } else {
                    concat(&parts, 2)
                }
            };
            let g = fd_check(
                c,
                &format!("shade r={r} shaded={shaded} outputs {picks:?}"),
                &inputs,
                &inside,
                f,
                5e-4,
                1e-2,
                40,
            );
            // Background pixels get no gradient.
            for (i, m) in s.mask.iter().enumerate() {
                if *m == 0.0 {
                    assert!(g.iter().all(|gk| gk[3 * i..3 * i + 3] == [0.0; 3]), "background pixel {i} has a gradient");
                }
            }
            assert!(g[0].iter().any(|v| v.abs() > 1e-3), "all normal gradients vanish");
        }
    });
}

fn write_hdr(path: &Path, img: &Image) {
    let px: Vec<image::Rgb<f32>> = img.data.chunks_exact(3).map(|p| image::Rgb([p[0], p[1], p[2]])).collect();
    let f = std::fs::File::create(path).unwrap();
    image::codecs::hdr::HdrEncoder::new(std::io::BufWriter::new(f)).encode(&px, img.width, img.height).unwrap();
}

/// `EnvMap::load_in` writes its cache, reads it back bit-identically, and recomputes (with a
/// warning, no error) when the file is corrupt or truncated.
#[test]
fn the_env_cache_round_trips_and_survives_corruption() {
    gpu_test(|c| {
        let dir = tmp_dir("pbr-cache");
        let src = dir.join("sky.hdr");
        write_hdr(&src, &equirect(64, 32, sky));
        let cache = dir.join("cache");
        let o = opts(24, 3);
        let host = |e: &EnvMap| -> Vec<Vec<f32>> {
            e.specular.iter().chain([&e.diffuse]).map(|t| t.to_vec_f32().unwrap()).collect()
        };
        let first = host(&EnvMap::load_in(c, &src, &o, Some(&cache)).unwrap());
        let file = cache_file(&cache, &src, &o).unwrap();
        assert!(file.is_file(), "no cache file at {}", file.display());
        let direct = host(&EnvMap::from_equirect(c, &load_equirect(&src).unwrap(), &o).unwrap());
        assert_eq!(first, direct);
        assert_eq!(host(&EnvMap::load_in(c, &src, &o, Some(&cache)).unwrap()), first);
        let mut bytes = std::fs::read(&file).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x55;
        std::fs::write(&file, &bytes).unwrap();
        assert_eq!(host(&EnvMap::load_in(c, &src, &o, Some(&cache)).unwrap()), first, "after a flipped byte");
        std::fs::write(&file, &bytes[..100]).unwrap();
        assert_eq!(host(&EnvMap::load_in(c, &src, &o, Some(&cache)).unwrap()), first, "after truncation");
        // Other options get another file.
        assert_ne!(cache_file(&cache, &src, &opts(48, 6)).unwrap(), file);
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// An `.exr` source (R, G, B channels, stored sorted by name) gives the same env as its pixels
/// handed to `from_equirect`; an EXR without colour channels is refused by name.
#[test]
fn exr_sources_load_by_channel_name() {
    gpu_test(|c| {
        let dir = tmp_dir("pbr-exr");
        let img = equirect(64, 32, sky);
        let o = opts(24, 3);
        let path = dir.join("sky.exr");
        dimer::io::image::save_exr(&path, &img, &["R", "G", "B"]).unwrap();
        let host = |e: &EnvMap| -> Vec<Vec<f32>> {
            e.specular.iter().chain([&e.diffuse]).map(|t| t.to_vec_f32().unwrap()).collect()
        };
        let loaded = load_equirect(&path).unwrap();
        assert_eq!(loaded.data, img.data, "the R, G, B channels in order");
        let a = host(&EnvMap::load_in(c, &path, &o, None).unwrap());
        let b = host(&EnvMap::from_equirect(c, &img, &o).unwrap());
        assert_eq!(a, b);
        let xy = Image::new(4, 2, 2, vec![0.5; 16]).unwrap();
        let bad = dir.join("xy.exr");
        dimer::io::image::save_exr(&bad, &xy, &["X", "Y"]).unwrap();
        let e = load_equirect(&bad).err().unwrap().to_string();
        assert!(e.contains("xy.exr") && e.contains("R, G, B"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// (f) Bad inputs are errors that name the file or the op, never panics.
#[test]
fn bad_inputs_are_clear_errors() {
    gpu_test(|c| {
        let dir = tmp_dir("pbr-bad");
        let o = opts(24, 3);
        let src = dir.join("sky.hdr");
        write_hdr(&src, &equirect(64, 32, sky));
        let bytes = std::fs::read(&src).unwrap();
        let cases: [(&str, &[u8]); 3] = [
            ("garbage.hdr", b"not a radiance file at all"),
            ("truncated.hdr", &bytes[..bytes.len() / 3]),
            ("bad.exr", b"\x76\x2f\x31\x01 junk"),
        ];
        for (name, content) in cases {
            let p = dir.join(name);
            std::fs::write(&p, content).unwrap();
            let e = EnvMap::load_in(c, &p, &o, None).err().unwrap_or_else(|| panic!("{name} loaded")).to_string();
            assert!(e.contains(name), "{name}: {e}");
        }
        let e = EnvMap::load_in(c, dir.join("missing.hdr"), &o, None).err().unwrap().to_string();
        assert!(e.contains("missing.hdr"), "{e}");
        let e = EnvMap::load_in(c, dir.join("sky.png"), &o, None).err().unwrap().to_string();
        assert!(e.contains("sky.png"), "{e}");
        let e = EnvMap::from_equirect(c, &equirect(8, 4, sky), &opts(24, 16)).err().unwrap().to_string();
        assert!(e.contains("EnvOptions"), "{e}");

        let env = EnvMap::from_equirect(c, &equirect(64, 32, sky), &o).unwrap();
        let s = scene(5, 4, 1);
        let (n, p, m) = s.tensors(c);
        let g = GBuffer { normals: &n, positions: &p, mask: &m, camera: &s.cam };
        let expect_err = |what: &str, r: dimer::Result<LightMaps>, needle: &str| {
            let e = r.err().unwrap_or_else(|| panic!("{what}: no error")).to_string();
            assert!(e.contains("pbr::shade") && e.contains(needle), "{what}: {e}");
        };
        let n4 = Tensor::zeros(c, vec![5, 4, 4], dimer::DType::F32).unwrap();
        expect_err("normals [5,4,4]", light_maps(&env, &GBuffer { normals: &n4, ..g }, 0.5), "[5, 4, 4]");
        let p2 = Tensor::zeros(c, vec![4, 5, 3], dimer::DType::F32).unwrap();
        expect_err("positions [4,5,3]", light_maps(&env, &GBuffer { positions: &p2, ..g }, 0.5), "[4, 5, 3]");
        let m2 = Tensor::zeros(c, vec![5, 5], dimer::DType::F32).unwrap();
        expect_err("mask [5,5]", light_maps(&env, &GBuffer { mask: &m2, ..g }, 0.5), "mask");
        expect_err("roughness 1.5", light_maps(&env, &g, 1.5), "roughness");
        expect_err("roughness NaN", light_maps(&env, &g, f32::NAN), "roughness");
        let bad_lut = Tensor::zeros(c, vec![256, 256], dimer::DType::F32).unwrap();
        let mut so = ShadeOptions::new(0.5);
        so.shaded = Some((Material { metallic: 0.0, albedo: [1.0; 3] }, &bad_lut));
        expect_err("lut [256,256]", shade(&env, &g, &so), "256");
        // A NaN normal and a zero normal inside the mask, and a NaN normal outside it (ignored).
        let mut nn = s.normals.clone();
        let mut mm = s.mask.clone();
        mm[6] = 1.0;
        mm[9] = 1.0;
        mm[13] = 0.0;
        nn[18..21].copy_from_slice(&[f32::NAN, 0.0, 1.0]);
        nn[27..30].copy_from_slice(&[0.0; 3]);
        nn[39..42].copy_from_slice(&[f32::NAN; 3]);
        let nt = Tensor::from_f32(c, &nn, vec![5, 4, 3]).unwrap();
        let mt = Tensor::from_f32(c, &mm, vec![5, 4]).unwrap();
        expect_err("NaN normals", light_maps(&env, &GBuffer { normals: &nt, mask: &mt, ..g }, 0.5), "2 pixels");
        let e = light_maps(&env, &GBuffer { normals: &nt, mask: &mt, ..g }, 0.5).err().unwrap().to_string();
        assert!(e.contains("row 1, column 2"), "{e}");
        // Unchecked, the bad pixels are background and the rest is finite.
        let mut so = ShadeOptions::new(0.5);
        so.check_inputs = false;
        let lm = shade(&env, &GBuffer { normals: &nt, mask: &mt, ..g }, &so).unwrap();
        let d = lm.diffuse.to_vec_f32().unwrap();
        assert!(d.iter().all(|v| v.is_finite()) && d[18..21] == [1.0; 3], "{:?}", &d[18..21]);
        // A [H, W, 1] mask reads like [H, W].
        let m1 = Tensor::from_f32(c, &s.mask, vec![5, 4, 1]).unwrap();
        let a = light_maps(&env, &GBuffer { mask: &m1, ..g }, 0.5).unwrap().specular.to_vec_f32().unwrap();
        assert_eq!(a, light_maps(&env, &g, 0.5).unwrap().specular.to_vec_f32().unwrap());
        // A tracked mask is refused (it would get no gradient).
        let tape = Tape::new();
        let tm = tape.watch(&m);
        expect_err("tracked mask", light_maps(&env, &GBuffer { mask: &tm, ..g }, 0.5), "tracked");
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// The real env maps of the development set, at a reduced cube size: they load, every level is
/// finite and non-negative, and the r = 1 light maps are finite.
#[test]
fn shared_env_maps_preprocess_cleanly() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/envmaps");
    let path = dir.join("studio_small_03_1k.hdr");
    if !path.is_file() {
        eprintln!("skipping: {} is absent (a user's clone has no shared/)", path.display());
        return;
    }
    gpu_test(|c| {
        let env = EnvMap::load_in(c, &path, &opts(64, 16), None).unwrap();
        for t in env.specular.iter().chain([&env.diffuse]) {
            assert!(t.to_vec_f32().unwrap().iter().all(|v| v.is_finite() && *v >= 0.0));
        }
        let s = scene(16, 16, 5);
        let (n, p, m) = s.tensors(c);
        let lm = light_maps(&env, &GBuffer { normals: &n, positions: &p, mask: &m, camera: &s.cam }, 1.0).unwrap();
        assert!(lm.specular.to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
    });
}
