//! The whole geometry loss's gradient (L_g = w_sdf·L_sdf + w_eik·L_eik through encoder, camera
//! modulation, triplane transformer, deconv, sampling and the SDF head; `tiny` config) against an
//! independent autodiff gradient: `tools/jax_geometry_loss.py`, the float64 numpy reference
//! (`tools/reference_dimer.py`) ported to jax.numpy and differentiated by `jax.grad` in float64.
//!
//! Every weight tensor is compared: ‖ours − jax‖ ≤ rtol·‖jax‖ (rtol 2e-4 unless a test says
//! otherwise); a tensor whose JAX gradient is zero but for round-off (the attention key biases:
//! softmax ignores a shift shared by all keys) must have ‖ours‖ ≤ 1e-6·‖G‖ (‖G‖ the global
//! norm); the tensors we give no gradient (net_rgb, net_material) must have all-zero JAX
//! gradients; the loss terms must agree to 1e-4. We are f32 on the GPU, JAX is f64: the measured
//! worst relative error is 8e-6 (docs/training-checks.md), so 2e-4 leaves a margin of 25× while a
//! 1% error in one tensor, or a missing gradient, fails (checked on a perturbed copy).
//!
//! Skips, saying why, when python3 cannot import jax (tools/setup.sh installs it).
mod common;

use common::{gpu_test, python_with, tmp_dir, Rng};
use dimer::autodiff::Tape;
use dimer::model::{Config, SaveDtype, Weights};
use dimer::render::camera::ViewSet;
use dimer::train::geometry::{geometry_loss, Extras, GeometryOpts, GeometrySample};
use dimer::train::{named_grads, watch};
use dimer::{Context, ContextOptions, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn have_jax() -> bool {
    match python_with("jax, numpy, safetensors") {
        Ok(()) => true,
        Err(why) => {
            eprintln!("skipping: python3 with jax, numpy and safetensors is needed ({why}; bash tools/setup.sh)");
            false
        }
    }
}

/// The GT: a sphere of radius 0.55 centred off the origin, on the (n+1)³ grid with vertex
/// (i/n − 0.5)·scale, flat index ix·(n+1)² + iy·(n+1) + iz.
fn sphere_sdf(n: usize, scale: f32) -> Vec<f32> {
    let c = [0.1f32, -0.05, 0.08];
    let mut sdf = Vec::with_capacity((n + 1).pow(3));
    for ix in 0..=n {
        for iy in 0..=n {
            for iz in 0..=n {
                let p = [ix, iy, iz].map(|i| (i as f32 / n as f32 - 0.5) * scale);
                let d: f32 = (0..3).map(|k| (p[k] - c[k]).powi(2)).sum();
                sdf.push(d.sqrt() - 0.55);
            }
        }
    }
    sdf
}

/// One training object: `k` random "normal maps", the camera embeddings of `k` random views,
/// the sphere's SDF on the n-grid. The one place a `GeometrySample` is built here.
fn geometry_sample(ctx: &Context, c: &Config, k: usize, n: usize, seed: u64) -> GeometrySample {
    let mut rng = Rng::new(seed);
    let s = c.input_res;
    let cams: Vec<f32> = ViewSet::Random { n: k, seed }.cameras().iter().flat_map(|v| v.embedding()).collect();
    let scale = c.grid_scale;
    GeometrySample {
        images: Tensor::from_f32(ctx, &rng.vec_uniform(k * s * s * 3, 0.0, 1.0), [k, s, s, 3]).unwrap(),
        cameras: Tensor::from_f32(ctx, &cams, [k, 16]).unwrap(),
        sdf: Tensor::from_f32(ctx, &sphere_sdf(n, scale), [(n + 1).pow(3)]).unwrap(),
        grid_n: n,
        grid_scale: scale,
        views: Vec::new(),
        gt: None,
    }
}

/// `named` f32 tensors (name, shape, data) as a safetensors file with `metadata`.
fn write_f32(path: &Path, named: &[(String, Vec<usize>, Vec<f32>)], metadata: HashMap<String, String>) {
    let bytes: Vec<Vec<u8>> = named.iter().map(|(_, _, d)| bytemuck::cast_slice(d).to_vec()).collect();
    let views: Vec<(String, TensorView)> = named
        .iter()
        .zip(&bytes)
        .map(|((n, shape, _), b)| (n.clone(), TensorView::new(Dtype::F32, shape.clone(), b).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, Some(metadata), path).unwrap();
}

fn host(name: &str, t: &Tensor) -> (String, Vec<usize>, Vec<f32>) {
    (name.to_string(), t.dims().to_vec(), t.to_vec_f32().unwrap())
}

/// The sample file `tools/jax_geometry_loss.py` reads (see its docstring).
fn write_sample(path: &Path, s: &GeometrySample, points: &[[f32; 3]], o: &GeometryOpts) {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    let named = vec![
        host("normals", &s.images),
        host("cameras", &s.cameras),
        host("sdf", &s.sdf),
        ("points".to_string(), vec![points.len(), 3], flat),
    ];
    let meta = serde_json::json!({
        "grid_n": s.grid_n, "grid_scale": s.grid_scale, "eik_h": o.eik_h, "w_sdf": o.w_sdf, "w_eik": o.w_eik,
    });
    write_f32(path, &named, HashMap::from([("dimer_sample".to_string(), meta.to_string())]));
}

/// Our gradients by weight name, with the loss terms as `dimer_loss` metadata.
fn write_grads(path: &Path, grads: &[(String, Vec<usize>, Vec<f32>)], loss: (f32, f32, f32)) {
    let meta = serde_json::json!({ "loss": loss.0, "l_sdf": loss.1, "l_eik": loss.2 });
    write_f32(path, grads, HashMap::from([("dimer_loss".to_string(), meta.to_string())]));
}

fn tool(args: &[&str]) -> (bool, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/jax_geometry_loss.py");
    let o = Command::new("python3").arg(script).args(args).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    (o.status.success(), text)
}

struct Run {
    dir: PathBuf,
    weights: PathBuf,
    sample: PathBuf,
    points: Vec<[f32; 3]>,
    opts: GeometryOpts,
    grads: Named,
    loss: (f32, f32, f32),
}

/// Eikonal points per sample: 1000, or `DIMER_TEST_EIK_POINTS` (20000 is `dimer train`'s default,
/// 200000 the paper's; docs/training-checks.md has what the comparison then shows).
fn eik_points() -> usize {
    std::env::var("DIMER_TEST_EIK_POINTS").ok().and_then(|v| v.parse().ok()).unwrap_or(1000)
}

/// Our loss and gradients of `w` on a 4-view sample (grid n = 16, `eik_points()` eikonal points,
/// the default GeometryOpts: w_sdf = w_eik = 1, h = 0.01), with the files the tool needs.
fn ours(ctx: &Context, tag: &str, w: &Weights, seed: u64) -> Run {
    let dir = tmp_dir(&format!("train-jax-{tag}"));
    let s = geometry_sample(ctx, &w.config, 4, 16, seed);
    let mut rng = Rng::new(seed ^ 0xE1C);
    let points: Vec<[f32; 3]> = (0..eik_points()).map(|_| [0; 3].map(|_: i32| rng.range(-1.0, 1.0) as f32)).collect();
    let o = GeometryOpts { eik_points: points.len(), ..Default::default() };
    let (grads, loss) = gradients(w, &s, &points, &o);
    let weights = dir.join("weights.safetensors");
    dimer::model::save(&weights, w, SaveDtype::F32).unwrap();
    let sample = dir.join("sample.safetensors");
    write_sample(&sample, &s, &points, &o);
    Run { dir, weights, sample, points, opts: o, grads, loss }
}

type Named = Vec<(String, Vec<usize>, Vec<f32>)>;

/// Our d L_g / d(every weight that gets a gradient) and (L_g, L_sdf, L_eik).
fn gradients(w: &Weights, s: &GeometrySample, points: &[[f32; 3]], o: &GeometryOpts) -> (Named, (f32, f32, f32)) {
    let tape = Tape::new();
    let watched = watch(&tape, w).unwrap();
    let (loss, parts) = geometry_loss(&watched, s, points, o, &Extras::default(), &[]).unwrap();
    let (l_sdf, l_eik) = (parts.l_sdf, parts.l_eik);
    let grads = named_grads(&tape.backward(&loss).unwrap(), &watched).iter().map(|(n, g)| host(n, g)).collect();
    (grads, (loss.item().unwrap(), l_sdf, l_eik))
}

/// Compares `grads` (ours) with JAX's: computed afresh (and saved as jax.safetensors) when
/// `fresh`, else read from there; `extra` goes to the tool. Returns the tool's report.
fn compare_with_jax(
    r: &Run,
    tag: &str,
    grads: &Named,
    loss: (f32, f32, f32),
    fresh: bool,
    extra: &[&str],
) -> (bool, String) {
    let ours_path = r.dir.join(format!("ours-{}.safetensors", tag.replace(' ', "-")));
    write_grads(&ours_path, grads, loss);
    let jax_path = r.dir.join("jax.safetensors");
    let mut args = vec!["--weights", r.weights.to_str().unwrap(), "--sample", r.sample.to_str().unwrap()];
    args.extend(["--compare", ours_path.to_str().unwrap(), "--worst", "8"]);
    args.extend([if fresh { "--out" } else { "--jax-in" }, jax_path.to_str().unwrap()]);
    args.extend(extra);
    let (ok, text) = tool(&args);
    eprintln!("{tag}:\n{text}");
    (ok, text)
}

fn assert_agrees(ok: bool, text: &str) {
    assert!(ok && text.contains("ok: every gradient within tolerance"), "our gradients disagree with JAX's:\n{text}");
}

/// At the weights `dimer train` starts from (`Weights::random`: N(0, 0.02²), LayerNorm weights
/// 1, biases 0), with the device's scatter and with float atomics. Here the head's gradient
/// contributions to the planes are tiny (~1e-10 each: small weights and L_eik's 1/(6M)), so
/// the deterministic fixed-point scatter, which rounds each to 2^-32, leaves everything above
/// the planes (deconv, transformer, encoder) ~0.4% off at 1000 points (measured 4.5e-3; more
/// with more points, docs/training-checks.md): that comparison gets 1e-2; float atomics,
/// which round relative to the sum, get the default 2e-4 (measured 7e-6).
#[test]
fn geometry_gradient_matches_jax_at_the_training_init() {
    if !have_jax() {
        return;
    }
    gpu_test(|ctx| {
        let w = Weights::random(ctx, Config::tiny(), 21).unwrap();
        let r = ours(ctx, "init", &w, 22);
        let fixed = ctx.deterministic_scatter();
        let (ok, text) = compare_with_jax(
            &r,
            "device scatter",
            &r.grads,
            r.loss,
            true,
            if fixed { &["--rtol", "1e-2"] } else { &[] },
        );
        assert_agrees(ok, &text);
        // The same sample on a device context with float compare-and-swap atomics.
        let cas =
            Context::with_options(ContextOptions { validate: true, cas_atomics: true, ..Default::default() }).unwrap();
        assert!(!cas.deterministic_scatter());
        let w2 = Weights::new(
            w.config.clone(),
            w.iter()
                .map(|(n, t)| {
                    (n.to_string(), Tensor::from_f32(&cas, &t.to_vec_f32().unwrap(), t.dims().to_vec()).unwrap())
                })
                .collect(),
            "<copy>",
        )
        .unwrap();
        let s2 = geometry_sample(&cas, &w.config, 4, 16, 22);
        let (g2, l2) = gradients(&w2, &s2, &r.points, &r.opts);
        let (ok, text) = compare_with_jax(&r, "float atomics", &g2, l2, false, &[]);
        assert_agrees(ok, &text);
        cas.sync().unwrap();
        assert!(cas.validation_messages().is_empty(), "{:?}", cas.validation_messages());
    });
}

/// At weights with O(1) activations everywhere (`common::lively_weights`), where every layer's
/// gradient is large; the JAX port is also checked against the numpy reference's forward here
/// (`--self-check`), and a copy of our gradients with one tensor off by 1% and one tensor
/// missing must fail the comparison, naming both.
#[test]
fn geometry_gradient_matches_jax_with_lively_weights() {
    if !have_jax() {
        return;
    }
    gpu_test(|ctx| {
        let (w, _) = common::lively_weights(ctx, Config::tiny(), 31);
        let r = ours(ctx, "lively", &w, 32);
        let (ok, text) = compare_with_jax(&r, "lively", &r.grads, r.loss, true, &["--self-check"]);
        assert_agrees(ok, &text);
        assert!(text.contains("self-check: JAX vs numpy reference SDF"), "{text}");

        // The comparison can fail: one element moved by 1% of its tensor's norm, one tensor gone.
        let moved = "encoder.camera_embedder.0.weight";
        let dropped = "transformer.deconv.bias";
        let mut bad: Vec<_> = r.grads.iter().filter(|(n, _, _)| n != dropped).cloned().collect();
        assert_eq!(bad.len() + 1, r.grads.len(), "{dropped} has a gradient");
        let g = &mut bad.iter_mut().find(|(n, _, _)| n == moved).expect("camera embedder gradient").2;
        let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
        g[0] += 0.01 * norm;
        let (ok, text) = compare_with_jax(&r, "perturbed copy", &bad, r.loss, false, &[]);
        assert!(!ok, "a 1% error and a missing gradient passed:\n{text}");
        assert!(text.contains(&format!("{moved}: rel")), "{text}");
        assert!(text.contains(&format!("{dropped}: no gradient in ours")), "{text}");
    });
}
