//! The DiMeR forward pass, stage by stage, against f64 CPU references written here from the
//! description (../shared/design/dimer-architecture.md §2, §4.3), on seeded random weights with
//! non-zero biases and non-unit LayerNorm parameters. Tolerance: |got − want| ≤ 1e-4·|want| +
//! 1e-4·rms(want) per element, in f32.

#[path = "common/mod.rs"]
mod common;

use common::{dimer, gpu_test, Rng};
use dimer::io::image::Image;
use dimer::model::heads::{Head, HeadKernel, PackedHead};
use dimer::model::infer::{self, CameraInput, ReconstructOptions};
use dimer::model::preprocess::{self, NormalEncoding};
use dimer::model::{triplane, vit, Config, Weights};
use dimer::render::camera::{triplane_to_render, world_to_local_normal, Camera, ViewSet};
use dimer::{Context, Tensor};
use std::collections::{BTreeMap, HashMap};

// ---------------------------------------------------------------------------------------------
// Random weights with host copies

struct Host(HashMap<String, Vec<f64>>);

impl Host {
    fn get(&self, n: &str) -> &[f64] {
        self.0.get(n).unwrap_or_else(|| panic!("no host tensor {n}"))
    }
}

fn random_weights(ctx: &Context, config: Config, seed: u64) -> (Weights, Host) {
    let (w, host) = common::lively_weights(ctx, config, seed);
    (w, Host(host))
}

// ---------------------------------------------------------------------------------------------
// f64 reference ops (row-major, tokens as [N, C])

fn lin(x: &[f64], k: usize, w: &[f64], b: Option<&[f64]>) -> Vec<f64> {
    let n_out = w.len() / k;
    let rows = x.len() / k;
    let mut y = vec![0.0; rows * n_out];
    for r in 0..rows {
        let xr = &x[r * k..(r + 1) * k];
        for o in 0..n_out {
            let wr = &w[o * k..(o + 1) * k];
            y[r * n_out + o] = xr.iter().zip(wr).map(|(a, b)| a * b).sum::<f64>() + b.map_or(0.0, |b| b[o]);
        }
    }
    y
}

fn ln(x: &[f64], c: usize, w: &[f64], b: &[f64], eps: f64) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (xr, yr) in x.chunks(c).zip(y.chunks_mut(c)) {
        let mean = xr.iter().sum::<f64>() / c as f64;
        let var = xr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / c as f64;
        let rstd = 1.0 / (var + eps).sqrt();
        for i in 0..c {
            yr[i] = (xr[i] - mean) * rstd * w[i] + b[i];
        }
    }
    y
}

/// erf: Taylor series below 2.5, Lentz continued fraction of erfc above (|err| < 1e-14).
fn erf(x: f64) -> f64 {
    let z = x.abs();
    let r = if z < 2.5 {
        let (mut term, mut sum, mut n) = (z, z, 0.0);
        loop {
            n += 1.0;
            term *= -z * z / n;
            let t = term / (2.0 * n + 1.0);
            sum += t;
            if t.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc(z) = exp(−z²)/√π · 1/(z + (1/2)/(z + 1/(z + (3/2)/(z + ...))))
        let mut f = z;
        for k in (1..60).rev() {
            f = z + (k as f64 / 2.0) / f;
        }
        1.0 - (-z * z).exp() / std::f64::consts::PI.sqrt() / f
    };
    r.copysign(x)
}

fn gelu(x: f64) -> f64 {
    0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
}
fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}
fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// Multi-head softmax attention, q [Nq, C], k, v [Nk, C], heads of C/h, scale 1/√(C/h).
fn mha(q: &[f64], k: &[f64], v: &[f64], c: usize, h: usize) -> Vec<f64> {
    let (nq, nk, dh) = (q.len() / c, k.len() / c, c / h);
    let scale = 1.0 / (dh as f64).sqrt();
    let mut o = vec![0.0; nq * c];
    for hd in 0..h {
        for i in 0..nq {
            let qi = &q[i * c + hd * dh..i * c + hd * dh + dh];
            let s: Vec<f64> = (0..nk)
                .map(|j| qi.iter().zip(&k[j * c + hd * dh..]).map(|(a, b)| a * b).sum::<f64>() * scale)
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for d in 0..dh {
                o[i * c + hd * dh + d] = (0..nk).map(|j| e[j] * v[j * c + hd * dh + d]).sum::<f64>() / z;
            }
        }
    }
    o
}

// ---------------------------------------------------------------------------------------------
// Reference model

/// Independent bicubic (A = −0.75) resize, one axis at a time through a [P, g] matrix.
fn ref_pos_resize(grid: &[f64], g: usize, d: usize, p: usize) -> Vec<f64> {
    if p == g {
        return grid.to_vec();
    }
    let a = -0.75;
    let kern = |x: f64| {
        let x = x.abs();
        if x <= 1.0 {
            (a + 2.0) * x.powi(3) - (a + 3.0) * x * x + 1.0
        } else if x < 2.0 {
            a * x.powi(3) - 5.0 * a * x * x + 8.0 * a * x - 4.0 * a
        } else {
            0.0
        }
    };
    let mut m = vec![0.0; p * g];
    for o in 0..p {
        let src = (o as f64 + 0.5) * g as f64 / (p as f64 + 0.1) - 0.5;
        let f = src.floor();
        for tap in -1..=2 {
            let pos = f + tap as f64;
            let idx = (pos as i64).clamp(0, g as i64 - 1) as usize;
            m[o * g + idx] += kern(src - pos);
        }
    }
    let mut out = vec![0.0; p * p * d];
    for oy in 0..p {
        for ox in 0..p {
            for iy in 0..g {
                for ix in 0..g {
                    let w = m[oy * g + iy] * m[ox * g + ix];
                    if w != 0.0 {
                        for c in 0..d {
                            out[(oy * p + ox) * d + c] += w * grid[(iy * g + ix) * d + c];
                        }
                    }
                }
            }
        }
    }
    out
}

/// images [K, S, S, 3] → tokens [K·T, d] (CLS + patches + position embeddings).
fn ref_embed(c: &Config, h: &Host, images: &[f64], k: usize) -> Vec<f64> {
    let (d, ps, s) = (c.enc_dim, c.patch, c.input_res);
    let p = s / ps;
    let pw = h.get("encoder.model.embeddings.patch_embeddings.projection.weight");
    let pb = h.get("encoder.model.embeddings.patch_embeddings.projection.bias");
    let cls = h.get("encoder.model.embeddings.cls_token");
    let pos_all = h.get("encoder.model.embeddings.position_embeddings");
    let mut pos = pos_all[..d].to_vec();
    pos.extend(ref_pos_resize(&pos_all[d..], c.pos_grid, d, p));
    let t = p * p + 1;
    let mut out = vec![0.0; k * t * d];
    for v in 0..k {
        for o in 0..d {
            out[v * t * d + o] = cls[o] + pos[o];
        }
        for py in 0..p {
            for px in 0..p {
                let tok = 1 + py * p + px;
                for o in 0..d {
                    let mut acc = pb[o];
                    for ch in 0..3 {
                        for ky in 0..ps {
                            for kx in 0..ps {
                                let x = images[((v * s + py * ps + ky) * s + px * ps + kx) * 3 + ch] * 2.0 - 1.0;
                                acc += pw[((o * 3 + ch) * ps + ky) * ps + kx] * x;
                            }
                        }
                    }
                    out[(v * t + tok) * d + o] = acc + pos[tok * d + o];
                }
            }
        }
    }
    out
}

fn ref_camera(h: &Host, cams: &[f64], d: usize) -> Vec<f64> {
    let x: Vec<f64> =
        lin(cams, 16, h.get("encoder.camera_embedder.0.weight"), Some(h.get("encoder.camera_embedder.0.bias")))
            .into_iter()
            .map(silu)
            .collect();
    lin(&x, d, h.get("encoder.camera_embedder.2.weight"), Some(h.get("encoder.camera_embedder.2.bias")))
}

/// One adaLN ViT layer: x [K·T, d], cond [K, d].
fn ref_encoder_layer(c: &Config, h: &Host, i: usize, x: &[f64], cond: &[f64], k: usize) -> Vec<f64> {
    let d = c.enc_dim;
    let t = x.len() / d / k;
    let g = |n: &str| h.get(&format!("encoder.model.encoder.layer.{i}.{n}"));
    let sc: Vec<f64> = cond.iter().map(|&v| silu(v)).collect();
    let m = lin(&sc, d, g("adaLN_modulation.1.weight"), Some(g("adaLN_modulation.1.bias")));
    let mut out = Vec::with_capacity(x.len());
    for v in 0..k {
        let mv = &m[v * 4 * d..(v + 1) * 4 * d];
        let (shift_msa, scale_msa, shift_mlp, scale_mlp) = (&mv[..d], &mv[d..2 * d], &mv[2 * d..3 * d], &mv[3 * d..]);
        let xv = &x[v * t * d..(v + 1) * t * d];
        let modulate = |y: Vec<f64>, scale: &[f64], shift: &[f64]| -> Vec<f64> {
            y.iter().enumerate().map(|(j, val)| val * (1.0 + scale[j % d]) + shift[j % d]).collect()
        };
        let hh = modulate(
            ln(xv, d, g("layernorm_before.weight"), g("layernorm_before.bias"), c.enc_eps as f64),
            scale_msa,
            shift_msa,
        );
        let q = lin(&hh, d, g("attention.attention.query.weight"), Some(g("attention.attention.query.bias")));
        let kk = lin(&hh, d, g("attention.attention.key.weight"), Some(g("attention.attention.key.bias")));
        let vv = lin(&hh, d, g("attention.attention.value.weight"), Some(g("attention.attention.value.bias")));
        let a = lin(
            &mha(&q, &kk, &vv, d, c.enc_heads),
            d,
            g("attention.output.dense.weight"),
            Some(g("attention.output.dense.bias")),
        );
        let x1 = add(xv, &a);
        let hh = modulate(
            ln(&x1, d, g("layernorm_after.weight"), g("layernorm_after.bias"), c.enc_eps as f64),
            scale_mlp,
            shift_mlp,
        );
        let hh: Vec<f64> = lin(&hh, d, g("intermediate.dense.weight"), Some(g("intermediate.dense.bias")))
            .into_iter()
            .map(gelu)
            .collect();
        let hh = lin(&hh, c.enc_mlp, g("output.dense.weight"), Some(g("output.dense.bias")));
        out.extend(add(&x1, &hh));
    }
    out
}

fn ref_encode(c: &Config, h: &Host, images: &[f64], cams: &[f64], k: usize) -> Vec<f64> {
    let mut x = ref_embed(c, h, images, k);
    let cond = ref_camera(h, cams, c.enc_dim);
    for i in 0..c.enc_layers {
        x = ref_encoder_layer(c, h, i, &x, &cond, k);
    }
    ln(&x, c.enc_dim, h.get("encoder.model.layernorm.weight"), h.get("encoder.model.layernorm.bias"), c.enc_eps as f64)
}

fn ref_block(c: &Config, h: &Host, j: usize, x: &[f64], ctx: &[f64]) -> Vec<f64> {
    let (t, d) = (c.tf_dim, c.enc_dim);
    let g = |n: &str| h.get(&format!("transformer.layers.{j}.{n}"));
    let norm = |x: &[f64], n: &str| ln(x, t, g(&format!("{n}.weight")), g(&format!("{n}.bias")), 1e-5);
    let hh = norm(x, "norm1");
    let q = lin(&hh, t, g("cross_attn.q_proj_weight"), None);
    let k = lin(ctx, d, g("cross_attn.k_proj_weight"), None);
    let v = lin(ctx, d, g("cross_attn.v_proj_weight"), None);
    let x = add(x, &lin(&mha(&q, &k, &v, t, c.tf_heads), t, g("cross_attn.out_proj.weight"), None));
    let hh = norm(&x, "norm2");
    let w = g("self_attn.in_proj_weight");
    let (q, k, v) =
        (lin(&hh, t, &w[..t * t], None), lin(&hh, t, &w[t * t..2 * t * t], None), lin(&hh, t, &w[2 * t * t..], None));
    let x = add(&x, &lin(&mha(&q, &k, &v, t, c.tf_heads), t, g("self_attn.out_proj.weight"), None));
    let hh = norm(&x, "norm3");
    let hh: Vec<f64> = lin(&hh, t, g("mlp.0.weight"), Some(g("mlp.0.bias"))).into_iter().map(gelu).collect();
    add(&x, &lin(&hh, c.tf_mlp, g("mlp.3.weight"), Some(g("mlp.3.bias"))))
}

/// tokens [3R², t] → planes [3, C, 2R, 2R], straight from the ConvTranspose2d definition.
fn ref_deconv(c: &Config, h: &Host, x: &[f64]) -> Vec<f64> {
    let (r, t, ch) = (c.triplane_low_res, c.tf_dim, c.triplane_dim);
    let (w, b) = (h.get("transformer.deconv.weight"), h.get("transformer.deconv.bias"));
    let s = 2 * r;
    let mut out = vec![0.0; 3 * ch * s * s];
    for p in 0..3 {
        for o in 0..ch {
            for oy in 0..s {
                for ox in 0..s {
                    let (i, a, jj, bb) = (oy / 2, oy % 2, ox / 2, ox % 2);
                    let tok = &x[(p * r * r + i * r + jj) * t..][..t];
                    let acc: f64 = (0..t).map(|cc| tok[cc] * w[((cc * ch + o) * 2 + a) * 2 + bb]).sum();
                    out[((p * ch + o) * s + oy) * s + ox] = b[o] + acc;
                }
            }
        }
    }
    out
}

fn ref_planes(c: &Config, h: &Host, ctx: &[f64]) -> Vec<f64> {
    let mut x = h.get("transformer.pos_embed").to_vec();
    for j in 0..c.tf_layers {
        x = ref_block(c, h, j, &x, ctx);
    }
    let x = ln(&x, c.tf_dim, h.get("transformer.norm.weight"), h.get("transformer.norm.bias"), 1e-6);
    ref_deconv(c, h, &x)
}

/// grid_sample(bilinear, zeros, align_corners=False) of the three planes + the MLP head.
fn ref_head(c: &Config, h: &Host, head: Head, planes: &[f64], pts: &[[f64; 3]]) -> Vec<f64> {
    let (ch, r) = (c.triplane_dim, c.plane_res());
    let pre = format!("synthesizer.decoder.{}", head.key());
    let g = |n: &str| h.get(&format!("{pre}.{n}"));
    let mut out = Vec::new();
    for p in pts {
        let mut feat = Vec::with_capacity(3 * ch);
        for (pl, (u, v)) in [(p[0], p[1]), (p[0], p[2]), (p[2], p[1])].into_iter().enumerate() {
            let ix = ((u + 1.0) * r as f64 - 1.0) / 2.0;
            let iy = ((v + 1.0) * r as f64 - 1.0) / 2.0;
            let (x0, y0) = (ix.floor(), iy.floor());
            for cc in 0..ch {
                let mut acc = 0.0;
                for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
                    let (xx, yy) = (x0 + dx, y0 + dy);
                    let w = (1.0 - (ix - xx).abs()) * (1.0 - (iy - yy).abs());
                    if xx >= 0.0 && yy >= 0.0 && xx < r as f64 && yy < r as f64 {
                        acc += w * planes[((pl * ch + cc) * r + yy as usize) * r + xx as usize];
                    }
                }
                feat.push(acc);
            }
        }
        let relu = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x.max(0.0)).collect() };
        let hh = relu(lin(&feat, 3 * ch, g("0.weight"), Some(g("0.bias"))));
        let hh = relu(lin(&hh, c.mlp_hidden, g("2.weight"), Some(g("2.bias"))));
        let hh = relu(lin(&hh, c.mlp_hidden, g("4.weight"), Some(g("4.bias"))));
        let o = lin(&hh, c.mlp_hidden, g("6.weight"), Some(g("6.bias")));
        match head {
            Head::Sdf => out.extend(o),
            Head::Rgb => out.extend(o.iter().map(|&x| sigmoid(x) * 1.002 - 0.001)),
            Head::Material => out.extend([sigmoid(o[0]), sigmoid(o[1]) * (1.0 - 0.0016) + 0.0016]),
        }
    }
    out
}

fn grid_points(n: usize, scale: f32) -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    let f = |i: usize| ((i as f32 / n as f32 - 0.5) * scale) as f64;
    for ix in 0..=n {
        for iy in 0..=n {
            for iz in 0..=n {
                v.push([f(ix), f(iy), f(iz)]);
            }
        }
    }
    v
}

// ---------------------------------------------------------------------------------------------
// Checks

fn check(what: &str, got: &[f32], want: &[f64]) {
    let rms = (want.iter().map(|x| x * x).sum::<f64>() / want.len().max(1) as f64).sqrt();
    assert!(rms > 1e-6, "{what}: the reference is all (near) zero, the test would be vacuous");
    common::assert_close(what, got, want, 1e-4, 1e-4 * rms);
    eprintln!(
        "{what}: {} values, max |err|/rms {:.2e}",
        want.len(),
        got.iter().zip(want).map(|(&g, w)| (g as f64 - w).abs()).fold(0.0, f64::max) / rms
    );
}

fn host(t: &Tensor) -> Vec<f32> {
    t.to_vec_f32().unwrap()
}

fn upload(ctx: &Context, v: &[f64], shape: &[usize]) -> Tensor {
    let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    Tensor::from_f32(ctx, &f, shape.to_vec()).unwrap()
}

/// f32-rounded random values as f64, so the GPU and the reference see the same inputs.
fn rand_f64(rng: &mut Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| rng.range(lo, hi) as f32 as f64).collect()
}

fn demo_cams() -> Vec<f64> {
    ViewSet::Demo4.cameras().iter().flat_map(|c| c.embedding()).map(|x| x as f64).collect()
}

// ---------------------------------------------------------------------------------------------
// Position-embedding resize: analytic checks

#[test]
fn pos_embed_resize_reproduces_quadratics_with_keys_a_half_and_has_the_known_linear_bias_at_a_075() {
    let (g, p, d) = (14usize, 32usize, 2usize);
    let quad = |x: f64, y: f64| 0.3 + 0.7 * x - 0.2 * y + 0.05 * x * x - 0.03 * x * y + 0.08 * y * y;
    let affine = |x: f64, y: f64| -0.4 + 1.3 * x + 0.6 * y;
    let mut grid = vec![0.0; g * g * d];
    for iy in 0..g {
        for ix in 0..g {
            grid[(iy * g + ix) * d] = quad(ix as f64, iy as f64);
            grid[(iy * g + ix) * d + 1] = affine(ix as f64, iy as f64);
        }
    }
    let src = |o: usize| (o as f64 + 0.5) * g as f64 / (p as f64 + 0.1) - 0.5;
    let interior = |o: usize| src(o).floor() >= 1.0 && src(o).floor() + 2.0 <= (g - 1) as f64;
    let half = vit::resize_pos_embed_with(&grid, g, d, p, -0.5).unwrap();
    let torch = vit::resize_pos_embed(&grid, g, d, p).unwrap();
    let bias = |t: f64| -2.0 * (-0.75 + 0.5) * t * (1.0 - t) * (1.0 - 2.0 * t);
    let mut checked = 0;
    for oy in (0..p).filter(|&o| interior(o)) {
        for ox in (0..p).filter(|&o| interior(o)) {
            let (sx, sy) = (src(ox), src(oy));
            let o = (oy * p + ox) * d;
            assert!(
                (half[o] - quad(sx, sy)).abs() < 1e-12,
                "A=-0.5 quadratic at ({ox},{oy}): {} vs {}",
                half[o],
                quad(sx, sy)
            );
            let (bx, by) = (bias(sx - sx.floor()), bias(sy - sy.floor()));
            let want = affine(sx + bx, sy + by);
            assert!((torch[o + 1] - want).abs() < 1e-12, "A=-0.75 affine at ({ox},{oy}): {} vs {want}", torch[o + 1]);
            checked += 1;
        }
    }
    assert!(checked > 400, "only {checked} interior samples");
    // The +0.1 rule: output 0 maps to source (0.5·14/32.1 − 0.5), not (0.5·14/32 − 0.5).
    assert!((src(0) - (0.5 * 14.0 / 32.1 - 0.5)).abs() < 1e-15);
    // Same size: unchanged; wrong sizes: an error.
    assert_eq!(vit::resize_pos_embed(&grid, g, d, g).unwrap(), grid);
    assert!(vit::resize_pos_embed(&grid[1..], g, d, p).is_err());
    // The whole grid (borders included) against the independent reference.
    let r = ref_pos_resize(&grid, g, d, p);
    for (a, b) in torch.iter().zip(&r) {
        assert!((a - b).abs() < 1e-12);
    }
}

// ---------------------------------------------------------------------------------------------
// Stages on tiny weights

#[test]
fn patch_embedding_cls_and_position_embeddings_match_the_reference() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 11);
        let mut rng = Rng::new(1);
        let k = 3;
        let imgs = rand_f64(&mut rng, k * c.input_res * c.input_res * 3, 0.0, 1.0);
        let it = upload(ctx, &imgs, &[k, c.input_res, c.input_res, 3]);
        let pos = vit::position_embeddings(&w).unwrap();
        let got = host(&vit::embed(&w, &it, &pos).unwrap());
        assert_eq!(got.len(), k * c.tokens_per_view() * c.enc_dim);
        check("patch embed + CLS + pos", &got, &ref_embed(&c, &h, &imgs, k));
        // Wrong input size is an error, not a panic.
        let bad = Tensor::zeros(ctx, [1, 32, 32, 3], dimer::DType::F32).unwrap();
        assert!(vit::embed(&w, &bad, &pos).is_err());
    });
}

#[test]
fn one_encoder_layer_with_camera_adaln_matches_the_reference() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 12);
        let mut rng = Rng::new(2);
        let (k, t, d) = (2, c.tokens_per_view(), c.enc_dim);
        let x = rand_f64(&mut rng, k * t * d, -1.5, 1.5);
        let cams: Vec<f64> = demo_cams()[..k * 16].to_vec();
        let cond_gpu = vit::camera_embedding(&w, &upload(ctx, &cams, &[k, 16])).unwrap();
        let cond = ref_camera(&h, &cams, d);
        check("camera embedder", &host(&cond_gpu), &cond);
        let got = vit::encoder_layer(&w, 1, &upload(ctx, &x, &[k, t, d]), &upload(ctx, &cond, &[k, d])).unwrap();
        check("encoder layer 1", &host(&got), &ref_encoder_layer(&c, &h, 1, &x, &cond, k));
    });
}

#[test]
fn whole_encoder_matches_the_reference() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 13);
        let mut rng = Rng::new(3);
        let k = 4;
        let imgs = rand_f64(&mut rng, k * c.input_res * c.input_res * 3, 0.0, 1.0);
        let cams = demo_cams();
        let got =
            vit::encode(&w, &upload(ctx, &imgs, &[k, c.input_res, c.input_res, 3]), &upload(ctx, &cams, &[k, 16]))
                .unwrap();
        assert_eq!(got.dims(), &[1, k * c.tokens_per_view(), c.enc_dim]);
        check("encoder", &host(&got), &ref_encode(&c, &h, &imgs, &cams, k));
    });
}

#[test]
fn one_triplane_block_and_the_deconv_scatter_match_the_reference() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 14);
        let mut rng = Rng::new(4);
        let (n, l) = (c.triplane_tokens(), 37);
        let x = rand_f64(&mut rng, n * c.tf_dim, -1.0, 1.0);
        let cx = rand_f64(&mut rng, l * c.enc_dim, -1.0, 1.0);
        let got =
            triplane::block(&w, 1, &upload(ctx, &x, &[1, n, c.tf_dim]), &upload(ctx, &cx, &[1, l, c.enc_dim])).unwrap();
        check("triplane block 1", &host(&got), &ref_block(&c, &h, 1, &x, &cx));
        let planes = triplane::deconv(&w, &upload(ctx, &x, &[1, n, c.tf_dim])).unwrap();
        assert_eq!(planes.dims(), &[3, c.triplane_dim, c.plane_res(), c.plane_res()]);
        check("deconv scatter", &host(&planes), &ref_deconv(&c, &h, &x));
    });
}

#[test]
fn whole_triplane_decoder_matches_the_reference() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 15);
        let mut rng = Rng::new(5);
        let l = 2 * c.tokens_per_view();
        let cx = rand_f64(&mut rng, l * c.enc_dim, -1.0, 1.0);
        let got = triplane::planes(&w, &upload(ctx, &cx, &[1, l, c.enc_dim])).unwrap();
        check("planes", &host(&got), &ref_planes(&c, &h, &cx));
        let bad = Tensor::zeros(ctx, [1, 4, c.enc_dim + 1], dimer::DType::F32).unwrap();
        assert!(triplane::planes(&w, &bad).is_err());
    });
}

/// Random planes and heads at awkward sizes (C = 5, hidden 13, planes 6×6, and 8×8, where the
/// sg kernel reads the planes from uniform windows too), points inside and outside [-1, 1]³
/// (zero padding), exactly on texel centres and plane edges; all three heads, arbitrary points
/// and the grid mode.
#[test]
fn fused_triplane_sampler_and_mlp_match_the_reference_at_awkward_sizes() {
    gpu_test(|ctx| {
        for low_res in [3, 4] {
            let mut c = Config::tiny();
            c.triplane_dim = 5;
            c.mlp_hidden = 13;
            c.triplane_low_res = low_res;
            let (w, h) = random_weights(ctx, c.clone(), 16);
            let mut rng = Rng::new(6);
            let r = c.plane_res();
            let planes = rand_f64(&mut rng, 3 * c.triplane_dim * r * r, -2.0, 2.0);
            let pt = upload(ctx, &planes, &[3, c.triplane_dim, r, r]);
            let m = 1037;
            let mut pts: Vec<[f64; 3]> =
                (0..m - 5).map(|_| [0; 3].map(|_: i32| rng.range(-1.3, 1.3) as f32 as f64)).collect();
            pts.extend([
                [-1.0, 1.0, 0.0],
                [1.0, -1.0, 1.0],
                [1.0 / 6.0 - 1.0, 0.0, 0.5],
                [0.0, 0.0, 0.0],
                [-1.2, 0.3, 1.05],
            ]);
            let flat: Vec<f64> = pts.iter().flatten().copied().collect();
            let ptens = upload(ctx, &flat, &[m, 3]);
            // Every forward kernel: the subgroup-tiled one, its in-shader fallback (specialised for a
            // subgroup size the device does not have) and the one-point-per-invocation one.
            for kernel in
                [HeadKernel::Subgroup, HeadKernel::SubgroupBuffers, HeadKernel::SubgroupFallback, HeadKernel::Point]
            {
                for head in [Head::Sdf, Head::Rgb, Head::Material] {
                    let mut ph = PackedHead::new(&w, head).unwrap();
                    ph.kernel = kernel;
                    let got = ph.query(&pt, &ptens).unwrap();
                    assert_eq!(got.dims(), &[m, head.outputs()]);
                    check(
                        &format!("{kernel:?} {head:?} at {m} points, planes {r}²"),
                        &host(&got),
                        &ref_head(&c, &h, head, &planes, &pts),
                    );
                }
                let mut ph = PackedHead::new(&w, Head::Sdf).unwrap();
                ph.kernel = kernel;
                let n = 7;
                let got = ph.query_grid(&pt, n, 2.1).unwrap();
                assert_eq!(got.dims(), &[(n + 1).pow(3), 1]);
                check(
                    &format!("{kernel:?} sdf on the 8³ grid"),
                    &host(&got),
                    &ref_head(&c, &h, Head::Sdf, &planes, &grid_points(n, 2.1)),
                );
            }
            if low_res == 4 {
                continue;
            }
            // The proj pass stores its rows lane-major when the subgroup size divides H, read
            // as vec4s (H = 32 on 8 lanes), 64-bit pairs (16) or one by one (24); 13 above is
            // the plain layout.
            for hidden in [16, 24, 32] {
                let mut c2 = c.clone();
                c2.mlp_hidden = hidden;
                let (w2, h2) = random_weights(ctx, c2.clone(), 17);
                for kernel in [HeadKernel::Subgroup, HeadKernel::SubgroupBuffers] {
                    let mut ph = PackedHead::new(&w2, Head::Sdf).unwrap();
                    ph.kernel = kernel;
                    let got = ph.query_grid(&pt, 9, 2.1).unwrap();
                    check(
                        &format!("{kernel:?} sdf on the 10³ grid, H = {hidden}"),
                        &host(&got),
                        &ref_head(&c2, &h2, Head::Sdf, &planes, &grid_points(9, 2.1)),
                    );
                }
            }
            let ph = PackedHead::new(&w, Head::Sdf).unwrap();
            // Wrong planes, wrong points: errors.
            assert!(ph.query(&Tensor::zeros(ctx, [3, 4, r, r], dimer::DType::F32).unwrap(), &ptens).is_err());
            assert!(ph.query(&pt, &Tensor::zeros(ctx, [4, 2], dimer::DType::F32).unwrap()).is_err());
            assert_eq!(ph.query(&pt, &Tensor::zeros(ctx, [0, 3], dimer::DType::F32).unwrap()).unwrap().dims(), &[0, 1]);
        }
    });
}

/// The texel forward (`HeadKernel::Texel`, CPU devices with texel buffers) at the sizes it takes:
/// C and H multiples of 4, with 5, 2, 1 and 8 points per invocation (H = 12, 32, 64, 4; 1037
/// points, so the last invocation's points run past M), planes 6² and 8², points inside and outside the
/// planes, all three heads and the grid mode (the proj pass's plain rows). `Auto` takes it there
/// (the profile names the kernel); with C or H not a multiple of 4 it is an error and `Auto` takes
/// the subgroup kernel.
#[test]
fn texel_heads_match_the_reference() {
    gpu_test(|shared| {
        let profiled = Context::with_options(dimer::ContextOptions {
            validate: shared.validation_enabled(),
            profile: true,
            ..Default::default()
        })
        .unwrap();
        let ctx = &profiled;
        let mut c = Config::tiny();
        c.triplane_dim = 8;
        c.mlp_hidden = 12;
        let (w, _) = random_weights(ctx, c.clone(), 16);
        let ph = PackedHead::new(&w, Head::Sdf).unwrap();
        let r = c.plane_res();
        let planes = Tensor::zeros(ctx, [3, c.triplane_dim, r, r], dimer::DType::F32).unwrap();
        if !ph.texel_applies(&planes) {
            eprintln!("skipped: {} has no texel buffers (the texel heads are CPU-device kernels)", ctx.info().name);
            return;
        }
        let mut rng = Rng::new(7);
        for (low_res, channels, hidden) in [(3, 8, 12), (4, 4, 32), (3, 12, 64), (4, 8, 4)] {
            let mut c = Config::tiny();
            c.triplane_dim = channels;
            c.mlp_hidden = hidden;
            c.triplane_low_res = low_res;
            let (w, h) = random_weights(ctx, c.clone(), 18 + hidden as u64);
            let r = c.plane_res();
            let planes = rand_f64(&mut rng, 3 * channels * r * r, -2.0, 2.0);
            let pt = upload(ctx, &planes, &[3, channels, r, r]);
            let m = 1037;
            let mut pts: Vec<[f64; 3]> =
                (0..m - 3).map(|_| [0; 3].map(|_: i32| rng.range(-1.3, 1.3) as f32 as f64)).collect();
            pts.extend([[-1.0, 1.0, 0.0], [1.0 / r as f64 - 1.0, 0.0, 0.5], [-1.2, 0.3, 1.05]]);
            let flat: Vec<f64> = pts.iter().flatten().copied().collect();
            let ptens = upload(ctx, &flat, &[m, 3]);
            for kernel in [HeadKernel::Texel, HeadKernel::Auto] {
                let what = |x: &str| format!("{kernel:?} {x}, C {channels}, H {hidden}, planes {r}²");
                for head in [Head::Sdf, Head::Rgb, Head::Material] {
                    let mut ph = PackedHead::new(&w, head).unwrap();
                    ph.kernel = kernel;
                    let got = ph.query(&pt, &ptens).unwrap();
                    let want = ref_head(&c, &h, head, &planes, &pts);
                    check(&what(&format!("{head:?} at {m} points")), &host(&got), &want);
                }
                let mut ph = PackedHead::new(&w, Head::Sdf).unwrap();
                ph.kernel = kernel;
                let n = 9;
                let got = ph.query_grid(&pt, n, 2.1).unwrap();
                check(
                    &what("sdf on the 10³ grid"),
                    &host(&got),
                    &ref_head(&c, &h, Head::Sdf, &planes, &grid_points(n, 2.1)),
                );
            }
        }
        let report = ctx.profile_report().unwrap_or_default();
        assert!(report.contains("triplane_mlp_t"), "the texel heads did not run:\n{report}");
        assert!(!report.contains("triplane_mlp_sg"), "Auto took the subgroup kernel:\n{report}");
        // Sizes it does not take: an error when asked for, the subgroup kernel under Auto.
        let mut c = Config::tiny();
        c.triplane_dim = 5;
        c.mlp_hidden = 12;
        let (w, h) = random_weights(ctx, c.clone(), 19);
        let r = c.plane_res();
        let planes = rand_f64(&mut rng, 3 * 5 * r * r, -2.0, 2.0);
        let pt = upload(ctx, &planes, &[3, 5, r, r]);
        let mut ph = PackedHead::new(&w, Head::Rgb).unwrap();
        assert!(!ph.texel_applies(&pt));
        let pts = vec![[0.1, -0.2, 0.3]; 5];
        let ptens = upload(ctx, &pts.iter().flatten().copied().collect::<Vec<_>>(), &[5, 3]);
        check("Auto, C 5", &host(&ph.query(&pt, &ptens).unwrap()), &ref_head(&c, &h, Head::Rgb, &planes, &pts));
        ph.kernel = HeadKernel::Texel;
        let err = ph.query(&pt, &ptens).unwrap_err().to_string();
        assert!(err.contains("multiples of 4"), "{err}");
        let msgs = ctx.validation_messages();
        assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
    });
}

/// Central differences of the f64 reference head, one input entry at a time.
fn fd(f: &mut dyn FnMut(f64) -> f64, x: f64) -> f64 {
    let e = 1e-6 * x.abs().max(1.0);
    (f(x + e) - f(x - e)) / (2.0 * e)
}

/// The fused head's backward, d(Σ R∘out) for a random R, against central differences of the f64
/// reference, entry by entry: every plane texel, every weight and bias of the head, every point
/// coordinate; all three heads, arbitrary points and the grid mode, with the native float atomics
/// and with the compare-and-swap fallback (there in chunks of 10 points, through a 4 KiB scratch
/// budget); and at C = 8, H = 12 under `Auto`, which on CPU devices with texel buffers runs the
/// texel forward, save and bwd passes (the profile says so).
#[test]
fn fused_head_backward_matches_finite_differences_of_the_reference() {
    for (cas, channels, hidden, kernel) in [
        (false, 5, 13, HeadKernel::Subgroup),
        (true, 5, 13, HeadKernel::SubgroupFallback),
        (false, 8, 12, HeadKernel::Auto),
    ] {
        let scratch_bytes = cas.then_some(4096);
        let profile = kernel == HeadKernel::Auto;
        let opts =
            dimer::ContextOptions { validate: true, cas_atomics: cas, scratch_bytes, profile, ..Default::default() };
        let own = Context::with_options(opts).unwrap();
        let ctx = &own;
        let mut c = Config::tiny();
        c.triplane_dim = channels;
        c.mlp_hidden = hidden;
        c.triplane_low_res = 3;
        let (w, h) = random_weights(ctx, c.clone(), 21);
        let mut rng = Rng::new(9);
        let r = c.plane_res();
        let planes = rand_f64(&mut rng, 3 * c.triplane_dim * r * r, -2.0, 2.0);
        let m = 23;
        let pts: Vec<[f64; 3]> = (0..m).map(|_| [0; 3].map(|_: i32| rng.range(-1.15, 1.15) as f32 as f64)).collect();
        let flat: Vec<f64> = pts.iter().flatten().copied().collect();
        for (head, grid) in [(Head::Sdf, None), (Head::Rgb, None), (Head::Material, None), (Head::Sdf, Some(3))] {
            let k = head.outputs();
            let qpts = match grid {
                Some(n) => grid_points(n, 2.3),
                None => pts.clone(),
            };
            let nq = qpts.len();
            let wr = rand_f64(&mut rng, nq * k, -1.0, 1.0);
            // GPU: watched planes, points and head weights.
            let tape = dimer::autodiff::Tape::new();
            let pt = tape.watch(&upload(ctx, &planes, &[3, c.triplane_dim, r, r]));
            let pp = tape.watch(&upload(ctx, &flat, &[m, 3]));
            let watched: BTreeMap<String, Tensor> = w.iter().map(|(n, t)| (n.to_string(), tape.watch(t))).collect();
            let ww = Weights::new(c.clone(), watched, "<watched>").unwrap();
            // The sg save pass; with CAS, its one-point-per-invocation fallback (the `Point`
            // kernel's save code).
            let mut ph = PackedHead::new(&ww, head).unwrap();
            ph.kernel = kernel;
            let out = match grid {
                Some(n) => ph.query_grid(&pt, n, 2.3).unwrap(),
                None => ph.query(&pt, &pp).unwrap(),
            };
            let rt = upload(ctx, &wr, &[nq, k]);
            let loss = dimer::ops::reduce::sum_all(&dimer::ops::binary::mul(&out, &rt).unwrap()).unwrap();
            let grads = tape.backward(&loss).unwrap();
            let what = format!(
                "{head:?} {} (cas {cas}, {kernel:?}, C {channels}, H {hidden})",
                if grid.is_some() { "grid" } else { "points" }
            );
            if !cas {
                // The fixed-point scatter: a second backward gives the same bits.
                assert!(ctx.deterministic_scatter(), "lavapipe has 64-bit atomics");
                let again = dimer::autodiff::Tape::new();
                let pt2 = again.watch(&pt.detach());
                let ph2 = PackedHead::new(&w, head).unwrap();
                let out2 = match grid {
                    Some(n) => ph2.query_grid(&pt2, n, 2.3).unwrap(),
                    None => ph2.query(&pt2, &pp.detach()).unwrap(),
                };
                let l2 = dimer::ops::reduce::sum_all(&dimer::ops::binary::mul(&out2, &rt).unwrap()).unwrap();
                let g2 = again.backward(&l2).unwrap();
                let (a, b) = (host(grads.get(&pt).unwrap()), host(g2.get(&pt2).unwrap()));
                assert!(
                    a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{what}: d planes not bit-identical"
                );
            }
            let loss_of = |hh: &Host, pl: &[f64], q: &[[f64; 3]]| -> f64 {
                ref_head(&c, hh, head, pl, q).iter().zip(&wr).map(|(a, b)| a * b).sum()
            };
            // Planes.
            let mut want = Vec::with_capacity(planes.len());
            let mut pl = planes.clone();
            for i in 0..planes.len() {
                let x = pl[i];
                want.push(fd(
                    &mut |v| {
                        pl[i] = v;
                        let l = loss_of(&h, &pl, &qpts);
                        pl[i] = x;
                        l
                    },
                    x,
                ));
            }
            check(&format!("{what}: d planes"), &host(grads.get(&pt).expect("planes gradient")), &want);
            // Every weight and bias of the head.
            let pre = format!("synthesizer.decoder.{}", head.key());
            for l in [0, 2, 4, 6] {
                for kind in ["weight", "bias"] {
                    let name = format!("{pre}.{l}.{kind}");
                    let mut hh = Host(h.0.clone());
                    let n = hh.get(&name).len();
                    let mut want = Vec::with_capacity(n);
                    for i in 0..n {
                        let x = hh.0[&name][i];
                        want.push(fd(
                            &mut |v| {
                                hh.0.get_mut(&name).unwrap()[i] = v;
                                let l = loss_of(&hh, &planes, &qpts);
                                hh.0.get_mut(&name).unwrap()[i] = x;
                                l
                            },
                            x,
                        ));
                    }
                    let got =
                        grads.get(ww.get(&name).unwrap()).unwrap_or_else(|| panic!("{what}: no gradient for {name}"));
                    check(&format!("{what}: d {name}"), &host(got), &want);
                }
            }
            // Points (arbitrary-point mode only).
            if grid.is_none() {
                let mut want = Vec::with_capacity(3 * m);
                let mut q = pts.clone();
                for i in 0..3 * m {
                    let x = q[i / 3][i % 3];
                    want.push(fd(
                        &mut |v| {
                            q[i / 3][i % 3] = v;
                            let l = loss_of(&h, &planes, &q);
                            q[i / 3][i % 3] = x;
                            l
                        },
                        x,
                    ));
                }
                check(&format!("{what}: d points"), &host(grads.get(&pp).expect("points gradient")), &want);
            } else {
                assert!(grads.get(&pp).is_none(), "grid mode does not read the points");
            }
        }
        own.sync().unwrap();
        assert!(own.validation_messages().is_empty(), "{:?}", own.validation_messages());
        if profile && dimer::gpu::cpu_windows(ctx) {
            let report = ctx.profile_report().unwrap_or_default();
            for kernel in ["triplane_mlp_t", "triplane_mlp_t_save", "triplane_mlp_bwd_t"] {
                assert!(report.contains(&format!("{kernel} ")), "{kernel} did not run:\n{report}");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Official widths, few tokens

#[test]
fn official_widths_one_encoder_layer_one_triplane_block_and_the_heads() {
    gpu_test(|ctx| {
        let mut c = Config::official();
        c.enc_layers = 1;
        c.tf_layers = 1;
        c.triplane_low_res = 4; // 48 queries
        c.pos_grid = 2;
        c.input_res = 64;
        let (w, h) = random_weights(ctx, c.clone(), 17);
        let mut rng = Rng::new(7);
        let (k, t, d) = (2, 20, c.enc_dim); // K·T = 40 context tokens
        let x = rand_f64(&mut rng, k * t * d, -1.0, 1.0);
        let cams: Vec<f64> = demo_cams()[16..16 + k * 16].to_vec();
        let cond = ref_camera(&h, &cams, d);
        let cond_gpu = vit::camera_embedding(&w, &upload(ctx, &cams, &[k, 16])).unwrap();
        check("official camera embedder", &host(&cond_gpu), &cond);
        let enc = vit::encoder_layer(&w, 0, &upload(ctx, &x, &[k, t, d]), &upload(ctx, &cond, &[k, d])).unwrap();
        let enc_ref = ref_encoder_layer(&c, &h, 0, &x, &cond, k);
        check("official encoder layer", &host(&enc), &enc_ref);
        let n = c.triplane_tokens();
        assert_eq!(n, 48);
        let q = rand_f64(&mut rng, n * c.tf_dim, -1.0, 1.0);
        let got = triplane::block(&w, 0, &upload(ctx, &q, &[1, n, c.tf_dim]), &upload(ctx, &enc_ref, &[1, k * t, d]))
            .unwrap();
        check("official triplane block", &host(&got), &ref_block(&c, &h, 0, &q, &enc_ref));
        let planes = triplane::deconv(&w, &upload(ctx, &q, &[n, c.tf_dim])).unwrap();
        let planes_ref = ref_deconv(&c, &h, &q);
        check("official deconv", &host(&planes), &planes_ref);
        let pts: Vec<[f64; 3]> = (0..301).map(|_| [0; 3].map(|_: i32| rng.range(-1.1, 1.1) as f32 as f64)).collect();
        let flat: Vec<f64> = pts.iter().flatten().copied().collect();
        for head in [Head::Sdf, Head::Rgb, Head::Material] {
            let got = PackedHead::new(&w, head)
                .unwrap()
                .query(&upload(ctx, &planes_ref, planes.dims()), &upload(ctx, &flat, &[301, 3]))
                .unwrap();
            check(
                &format!("official {head:?} (240-64-64-64)"),
                &host(&got),
                &ref_head(&c, &h, head, &planes_ref, &pts),
            );
        }
    });
}

// ---------------------------------------------------------------------------------------------
// Pipeline

fn random_images(rng: &mut Rng, k: usize, s: usize) -> Vec<Image> {
    (0..k).map(|_| Image::new(s, s, 3, rng.vec_uniform(s * s * 3, 0.0, 1.0)).unwrap()).collect()
}

#[test]
fn tiny_end_to_end_sdf_grid_matches_the_reference_and_extraction_runs() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let (w, h) = random_weights(ctx, c.clone(), 18);
        let mut rng = Rng::new(8);
        let imgs = random_images(&mut rng, 4, c.input_res);
        let cams: Vec<CameraInput> = ViewSet::Demo4.cameras().into_iter().map(CameraInput::Camera).collect();
        let n = 20;
        let geo = infer::reconstruct_geometry(
            ctx,
            &w,
            &imgs,
            &cams,
            &ReconstructOptions { grid_res: Some(n), ..Default::default() },
        )
        .unwrap();
        let sdf = host(&geo.sdf);
        assert_eq!(geo.sdf.dims(), &[(n + 1).pow(3), 1]);
        assert!(sdf.iter().all(|v| v.is_finite()));
        let flat: Vec<f64> = imgs.iter().flat_map(|i| i.data.iter().map(|&x| x as f64)).collect();
        let ctx_ref = ref_encode(&c, &h, &flat, &demo_cams(), 4);
        let planes_ref = ref_planes(&c, &h, &ctx_ref);
        check("end-to-end planes", &host(&geo.planes), &planes_ref);
        let sdf_ref = ref_head(&c, &h, Head::Sdf, &planes_ref, &grid_points(n, c.grid_scale));
        check("end-to-end SDF grid", &sdf, &sdf_ref);
        let neg = sdf.iter().filter(|&&v| v < 0.0).count();
        eprintln!(
            "SDF: {neg} of {} negative; {} surface cubes, {} vertices, {} triangles",
            sdf.len(),
            geo.num_surface_cubes,
            geo.mesh.positions.len(),
            geo.mesh.triangles.len()
        );
        if neg == 0 || neg == sdf.len() {
            assert!(geo.mesh.triangles.is_empty() && geo.num_surface_cubes == 0);
        } else {
            assert!(geo.num_surface_cubes > 0 && !geo.mesh.triangles.is_empty());
            let lim = c.grid_scale / 2.0 + 1e-5;
            assert!(geo.mesh.positions.iter().flatten().all(|v| v.abs() <= lim));
        }
        let names: Vec<&str> = geo.stages.iter().map(|s| s.stage).collect();
        assert_eq!(names, ["encoder", "triplane", "sdf grid", "extraction"]);
        // Vertex colours from the same weights used as a texture model.
        let mut stages = Vec::new();
        let col = infer::vertex_colors(ctx, &w, &imgs, &cams, &geo.mesh, &mut stages).unwrap();
        assert_eq!(col.len(), geo.mesh.positions.len());
        if !geo.mesh.positions.is_empty() {
            let pts: Vec<[f64; 3]> = geo.mesh.positions.iter().map(|p| p.map(|x| x as f64)).collect();
            let want: Vec<f64> =
                ref_head(&c, &h, Head::Rgb, &planes_ref, &pts).into_iter().map(|x| x.clamp(0.0, 1.0)).collect();
            let got: Vec<f32> = col.iter().flatten().copied().collect();
            check("vertex colours", &got, &want);
        }
    });
}

#[test]
fn random_tiny_weights_reconstruct_from_resized_views_and_embedding_cameras() {
    gpu_test(|ctx| {
        // Weights::random (zero biases, N(0, 0.02²)) as the CLI's random:tiny uses them.
        let w = Weights::random(ctx, Config::tiny(), 0).unwrap();
        let mut rng = Rng::new(9);
        let imgs = random_images(&mut rng, 4, 80); // not input_res: resized bilinearly
        let cams: Vec<CameraInput> =
            demo_cams().chunks(16).map(|e| CameraInput::Embedding(std::array::from_fn(|i| e[i] as f32))).collect();
        let geo = infer::reconstruct_geometry(ctx, &w, &imgs, &cams, &Default::default()).unwrap();
        assert_eq!(geo.sdf.dims(), &[33 * 33 * 33, 1]);
        assert!(host(&geo.sdf).iter().all(|v| v.is_finite()));
        eprintln!("random:tiny: {} triangles", geo.mesh.triangles.len());
        assert!(
            !geo.mesh.triangles.is_empty(),
            "Weights::random(tiny, 0) has a sign change (the CLI tests rely on it)"
        );
    });
}

#[test]
fn pipeline_input_errors_are_reported() {
    gpu_test(|ctx| {
        let c = Config::tiny();
        let w = Weights::random(ctx, c.clone(), 1).unwrap();
        let mut rng = Rng::new(10);
        let imgs = random_images(&mut rng, 2, c.input_res);
        let cams: Vec<CameraInput> = ViewSet::Demo4.cameras().into_iter().map(CameraInput::Camera).collect();
        let e =
            infer::reconstruct_geometry(ctx, &w, &imgs, &cams, &Default::default()).err().expect("2 images, 4 cameras");
        assert!(e.to_string().contains("2 images but 4 cameras"), "{e}");
        assert!(infer::reconstruct_geometry(ctx, &w, &[], &[], &Default::default()).is_err());
        let opts = ReconstructOptions { encoding: NormalEncoding::DemoExact, ..Default::default() };
        let e = infer::reconstruct_geometry(ctx, &w, &imgs, &cams[..2], &opts).err().expect("demo without masks");
        assert!(e.to_string().contains("mask"), "{e}");
        let mut bad = cams[..2].to_vec();
        bad[1] = CameraInput::Embedding([f32::NAN; 16]);
        assert!(infer::reconstruct_geometry(ctx, &w, &imgs, &bad, &Default::default()).is_err());
        assert!(Image::new(4, 4, 3, vec![0.0; 47]).is_err());
    });
}

// ---------------------------------------------------------------------------------------------
// Normal encodings and resizing

#[test]
fn demo_rotation_maps_decoded_local_normals_to_render_frame_world_normals() {
    let mut rng = Rng::new(11);
    let mut cams = ViewSet::Demo4.cameras();
    cams.extend(ViewSet::Random { n: 5, seed: 3 }.cameras());
    for cam in &cams {
        let m = preprocess::demo_rotation(cam);
        // The same matrix from an embedding round trip.
        let m2 = preprocess::demo_rotation(&CameraInput::Embedding(cam.embedding()).camera());
        assert!(m.abs_diff_eq(m2, 1e-5), "{m} vs {m2}");
        for _ in 0..20 {
            let n = glam::Vec3::new(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32).normalize();
            let l = (world_to_local_normal(cam, n) + 1.0) / 2.0;
            let g = m * (2.0 * l - 1.0);
            assert!(
                g.abs_diff_eq(triplane_to_render(n), 1e-5),
                "az {}: {g} vs {}",
                cam.azimuth_deg,
                triplane_to_render(n)
            );
        }
    }
    // §4.3: at azimuth 0 the composite is ≈ diag(−1, 1, 1): a camera-facing surface's [0,1]
    // local encoding (0.5, 0.5, 1) → normalised (−0.5, 0.5, 1)/‖·‖, R clamped to 0.
    let az0 = Camera::orbit(0.0, 0.0, 3.5, 30.0);
    let d = preprocess::demo_rotation(&az0);
    assert!(d.abs_diff_eq(glam::Mat3::from_diagonal(glam::Vec3::new(-1.0, 1.0, 1.0)), 1e-6), "{d}");
}

#[test]
fn demo_preprocessing_pads_composites_and_resizes() {
    let cam = Camera::orbit(0.0, 5.0, 3.5, 30.0);
    let s = 512;
    let mut data = vec![1.0f32; s * s * 3];
    let mut mask = vec![0.0f32; s * s];
    for y in 200..300 {
        for x in 200..300 {
            data[(y * s + x) * 3..][..3].copy_from_slice(&[0.5, 0.5, 1.0]);
            mask[y * s + x] = 1.0;
        }
    }
    let img = Image::new(s, s, 3, data).unwrap();
    let out = preprocess::demo_preprocess(&img, &mask, &cam, 512).unwrap();
    assert_eq!((out.width, out.height, out.data.len()), (512, 512, 512 * 512 * 3));
    // Background and padding are white.
    assert_eq!(&out.data[..3], &[1.0, 1.0, 1.0]);
    // Source pixel (250, 250) lands at ((250 + 50 + 0.5)·512/612 − 0.5) ≈ 250.9.
    let px = &out.data[(251 * 512 + 251) * 3..][..3];
    let m = preprocess::demo_rotation(&cam);
    let g = (m * glam::Vec3::new(0.5, 0.5, 1.0)).normalize();
    for ch in 0..3 {
        assert!((px[ch] - g[ch].clamp(0.0, 1.0)).abs() < 1e-5, "channel {ch}: {} vs {}", px[ch], g[ch]);
    }
    assert!(px[0] == 0.0, "the az-0 R channel clamps to 0 (§4.3)");
    assert!(preprocess::demo_preprocess(&img, &mask[1..], &cam, 512).is_err());
}

#[test]
fn bilinear_resize_matches_pytorch_align_corners_false() {
    // 4×4 → 3×3 and 2×2 → 5×5 against values worked out from src = (dst+0.5)·in/out − 0.5.
    let img = Image::new(4, 4, 3, (0..48).map(|i| (i / 3) as f32).collect()).unwrap(); // value = y·4 + x
    let r = preprocess::resize_bilinear(&img, 3, 3);
    for oy in 0..3 {
        for ox in 0..3 {
            let s = |o: usize| ((o as f64 + 0.5) * 4.0 / 3.0 - 0.5).max(0.0);
            let want = s(oy) * 4.0 + s(ox);
            assert!((r.data[(oy * 3 + ox) * 3] as f64 - want).abs() < 1e-5);
        }
    }
    let small = Image::new(2, 2, 3, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 3.0, 3.0]).unwrap();
    let up = preprocess::resize_bilinear(&small, 5, 5);
    // Row 0 (src y < 0 → clamped): x coords 0, 0.1, 0.5, 0.9, 1(clamped) → values 0, .1, .5, .9, 1.
    let row0: Vec<f32> = (0..5).map(|x| up.data[x * 3]).collect();
    for (a, b) in row0.iter().zip([0.0, 0.1, 0.5, 0.9, 1.0]) {
        assert!((a - b).abs() < 1e-6, "{row0:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Performance (DIMER_PROFILE=1 cargo test --release --test model_forward -- --ignored --nocapture)

#[test]
#[ignore]
fn profile_tiny_and_small() {
    gpu_test(|ctx| {
        for c in [Config::tiny(), Config::small()] {
            let w = Weights::random(ctx, c.clone(), 0).unwrap();
            let mut rng = Rng::new(12);
            let imgs = random_images(&mut rng, 4, c.input_res);
            let cams: Vec<CameraInput> = ViewSet::Demo4.cameras().into_iter().map(CameraInput::Camera).collect();
            let _ = infer::reconstruct_geometry(ctx, &w, &imgs, &cams, &Default::default()).unwrap(); // warm-up
            let geo = infer::reconstruct_geometry(ctx, &w, &imgs, &cams, &Default::default()).unwrap();
            let mut stages = geo.stages.clone();
            let _ = infer::vertex_colors(ctx, &w, &imgs, &cams, &geo.mesh, &mut stages).unwrap();
            println!(
                "== {} ({} params, grid {}³, {} triangles) on {}",
                c.name,
                w.num_params(),
                geo.grid_res,
                geo.mesh.triangles.len(),
                ctx.info().name
            );
            print!("{}", infer::stage_report(&stages));
        }
        if let Some(r) = ctx.profile_report() {
            println!("{r}");
        }
    });
}

// ---------------------------------------------------------------------------------------------
// CLI: `dimer render` → `dimer reconstruct`

fn run_ok(c: &mut std::process::Command) -> String {
    let o = c.output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{c:?} failed:\n{out}\n{err}");
    assert!(!err.contains("[vulkan"), "validation messages:\n{err}");
    out.into_owned()
}

fn run_err(c: &mut std::process::Command) -> String {
    let o = c.output().unwrap();
    assert!(!o.status.success(), "{c:?} should have failed");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn cli_reconstructs_a_glb_from_dimer_render_output_and_reports_bad_inputs() {
    let dir = common::tmp_dir("reconstruct");
    let views = dir.join("views");
    let spot = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/spot/spot.obj");
    run_ok(
        dimer()
            .args(["--validate", "render", spot, "--views", "demo4", "--res", "64", "--ss", "1", "--out"])
            .arg(&views),
    );
    let cams = views.join("cameras.json");
    let out = dir.join("mesh.glb");
    let base = |c: &mut std::process::Command| {
        c.arg("--validate").arg("reconstruct").arg("--normals").arg(&views).arg("--cameras").arg(&cams);
    };
    // Clean encoding, geometry + texture.
    let mut c = dimer();
    base(&mut c);
    c.args(["--weights", "random:tiny", "--rgb"])
        .arg(&views)
        .args(["--texture-weights", "random:tiny:5", "--out"])
        .arg(&out);
    let stdout = run_ok(&mut c);
    assert!(stdout.contains("encoder") && stdout.contains("sdf grid") && stdout.contains("vertex colours"), "{stdout}");
    let mesh = dimer::mesh::Mesh::load(&out).unwrap();
    assert!(!mesh.triangles.is_empty());
    let colors = mesh.colors.as_ref().expect("vertex colours in the GLB");
    assert_eq!(colors.len(), mesh.positions.len());
    assert!(colors.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
    // Exported Y-up: (y_t, z_t, −x_t) of vertices inside the ±1.05 grid.
    assert!(mesh.positions.iter().flatten().all(|v| v.abs() <= 1.05 + 1e-5));
    // Demo encoding (local maps + masks), another grid size, OBJ output.
    let out_obj = dir.join("mesh_demo.obj");
    let mut c = dimer();
    base(&mut c);
    c.args(["--weights", "random:tiny", "--encoding", "demo", "--grid-res", "24", "--out"]).arg(&out_obj);
    run_ok(&mut c);
    assert!(!dimer::mesh::Mesh::load(&out_obj).unwrap().triangles.is_empty());

    // Errors: unknown encoding, bad weights spec, missing file loader, --rgb alone.
    for (args, want) in [
        (vec!["--weights", "random:tiny", "--encoding", "fancy"], "'fancy' for '--encoding"),
        (vec!["--weights", "random:huge"], "unknown config `huge`"),
        (vec!["--weights", "random:tiny:x"], "seed `x`"),
        (vec!["--weights", "/nonexistent/w.safetensors"], "w.safetensors"),
        (vec!["--weights", "random:tiny", "--texture-weights", "random:tiny"], "--rgb and --texture-weights"),
    ] {
        let mut c = dimer();
        base(&mut c);
        c.args(&args).arg("--out").arg(dir.join("x.glb"));
        let err = run_err(&mut c);
        assert!(err.contains(want), "{args:?}: {err}");
    }
    // A missing view.
    let broken = dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for e in std::fs::read_dir(&views).unwrap().flatten() {
        std::fs::copy(e.path(), broken.join(e.file_name())).unwrap();
    }
    std::fs::remove_file(broken.join("view_02_normal_world.png")).unwrap();
    let mut c = dimer();
    c.args(["reconstruct", "--weights", "random:tiny", "--normals"])
        .arg(&broken)
        .arg("--cameras")
        .arg(&cams)
        .arg("--out")
        .arg(dir.join("x.glb"));
    let err = run_err(&mut c);
    assert!(err.contains("view_02_normal_world.png") && err.contains("missing"), "{err}");
    // A size mismatch.
    let small = image::RgbImage::from_pixel(32, 32, image::Rgb([128, 128, 255]));
    small.save(broken.join("view_02_normal_world.png")).unwrap();
    let err = run_err(&mut c);
    assert!(err.contains("same size"), "{err}");
    // Bad cameras.json: an embedding with 15 values, then not JSON.
    let text = std::fs::read_to_string(&cams).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["views"][1]["embedding"].as_array_mut().unwrap().pop();
    let bad = dir.join("bad_cameras.json");
    std::fs::write(&bad, serde_json::to_string(&v).unwrap()).unwrap();
    let mut c = dimer();
    c.args(["reconstruct", "--weights", "random:tiny", "--normals"])
        .arg(&views)
        .arg("--cameras")
        .arg(&bad)
        .arg("--out")
        .arg(dir.join("x.glb"));
    let err = run_err(&mut c);
    assert!(err.contains("view 1") && err.contains("15 values"), "{err}");
    std::fs::write(&bad, "{ not json").unwrap();
    let err = run_err(&mut c);
    assert!(err.contains("not valid JSON"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
