//! The geometry trainer: the whole network's gradient against finite differences, a short run
//! that lowers the loss, and checkpoint / resume.
mod common;

use common::{tmp_dir, Rng};
use dimer::autodiff::Tape;
use dimer::model::{Config, Weights};
use dimer::ops::adamw::Hyper;
use dimer::ops::binary::mul;
use dimer::ops::reduce::sum_all;
use dimer::train::geometry::{geometry_loss, Extras, GeometryOpts, GeometrySample, Trainer};
use dimer::train::losses::{eikonal_loss, sdf_grid_loss};
use dimer::train::optim::Schedule;
use dimer::train::{named_grads, watch};
use dimer::{Context, ContextOptions, Tensor};
use std::collections::BTreeMap;

fn own_ctx() -> Context {
    Context::with_options(ContextOptions { validate: true, ..Default::default() }).unwrap()
}

/// A sphere of radius 0.55 on the (n+1)³ grid, random "normal maps" and camera embeddings.
fn sample(ctx: &Context, c: &Config, n: usize, seed: u64) -> GeometrySample {
    let mut rng = Rng::new(seed);
    let k = 2;
    let s = c.input_res;
    let normals = rng.vec_uniform(k * s * s * 3, 0.0, 1.0);
    let cams = rng.vec_normal(k * 16, 0.5);
    let scale = 2.1f32;
    let mut sdf = Vec::with_capacity((n + 1).pow(3));
    for i in 0..=n {
        for j in 0..=n {
            for l in 0..=n {
                let p = [i, j, l].map(|v| (v as f32 / n as f32 - 0.5) * scale);
                sdf.push((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.55);
            }
        }
    }
    GeometrySample {
        images: Tensor::from_f32(ctx, &normals, [k, s, s, 3]).unwrap(),
        cameras: Tensor::from_f32(ctx, &cams, [k, 16]).unwrap(),
        sdf: Tensor::from_f32(ctx, &sdf, [(n + 1).pow(3)]).unwrap(),
        grid_n: n,
        grid_scale: scale,
        views: Vec::new(),
        gt: None,
    }
}

fn points(rng: &mut Rng, m: usize) -> Vec<[f32; 3]> {
    (0..m).map(|_| [0; 3].map(|_: i32| rng.range(-1.0, 1.0) as f32)).collect()
}

/// The weights with `name` moved by `eps·dir`.
fn nudged(ctx: &Context, w: &Weights, name: &str, dir: &[f32], eps: f32) -> Weights {
    let m: BTreeMap<String, Tensor> = w
        .iter()
        .map(|(n, t)| {
            let t = if n == name {
                let v: Vec<f32> = t.to_vec_f32().unwrap().iter().zip(dir).map(|(a, d)| a + eps * d).collect();
                Tensor::from_f32(ctx, &v, t.dims().to_vec()).unwrap()
            } else {
                t.clone()
            };
            (n.to_string(), t)
        })
        .collect();
    Weights::new(w.config.clone(), m, "<nudged>").unwrap()
}

/// d L_g / d(weights) for the tiny config: every tensor the geometry branch uses gets a
/// gradient (no silent zeros anywhere in encoder, camera modulation, triplane transformer,
/// deconv or SDF head), and along a random direction in each of 16 tensors, one per kind of
/// layer, and in the encoder's output, the tape agrees with central differences.
#[test]
fn whole_geometry_network_gradient_matches_finite_differences() {
    let ctx = own_ctx();
    let c = Config::tiny();
    let (w, _) = common::lively_weights(&ctx, c.clone(), 3);
    let s = sample(&ctx, &c, 8, 4);
    let mut rng = Rng::new(5);
    let pts = points(&mut rng, 96);
    let o = GeometryOpts { eik_points: pts.len(), ..Default::default() };
    let tape = Tape::new();
    let watched = watch(&tape, &w).unwrap();
    let (loss, parts) = geometry_loss(&watched, &s, &pts, &o, &Extras::default(), &[]).unwrap();
    let (l_sdf, l_eik) = (parts.l_sdf, parts.l_eik);
    assert!(l_sdf > 0.0 && l_eik > 0.0, "{l_sdf} {l_eik}");
    let grads = tape.backward(&loss).unwrap();
    let g: BTreeMap<String, Tensor> = named_grads(&grads, &watched).into_iter().collect();
    let geometry_names: Vec<&str> =
        w.names().filter(|n| !n.contains("net_rgb") && !n.contains("net_material")).collect();
    let missing: Vec<&&str> = geometry_names.iter().filter(|n| !g.contains_key(**n)).collect();
    assert!(missing.is_empty(), "no gradient reached {missing:?}");
    for (n, t) in &g {
        let v = t.to_vec_f32().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{n}: non-finite gradient");
        assert!(v.iter().any(|&x| x != 0.0), "{n}: all-zero gradient");
    }
    assert!(!g.keys().any(|n| n.contains("net_rgb")), "the texture head is not part of L_g");
    // Directional derivatives, stage by stage so that each read-out is sensitive enough for f32
    // differences: the encoder through a random projection of its output, the triplane decoder
    // and the head (and d context) through random projections of the SDF. The losses' own
    // gradients are checked below, with respect to the planes. The steps are short: the heads'
    // ReLUs make the read-outs piecewise linear, and longer steps cross kinks.
    let ctx_out = dimer::model::vit::encode(&w, &s.images, &s.cameras).unwrap();
    let proj = Tensor::from_f32(&ctx, &rng.vec_normal(ctx_out.numel(), 1.0), ctx_out.dims().to_vec()).unwrap();
    let enc_loss = |ww: &Weights| -> dimer::Result<Tensor> {
        let e = dimer::model::vit::encode(ww, &s.images, &s.cameras)?;
        sum_all(&mul(&e, &proj)?)
    };
    // The decoder and head through a random projection of the SDF they give on the grid and at
    // the eikonal points (linear read-outs keep the derivatives large against f32 rounding).
    let n1 = (s.grid_n + 1).pow(3);
    let r_grid = Tensor::from_f32(&ctx, &rng.vec_normal(n1, 1.0), [n1, 1]).unwrap();
    let flat: Vec<f32> = pts.iter().flatten().copied().collect();
    let pts_t = Tensor::from_f32(&ctx, &flat, [pts.len(), 3]).unwrap();
    let r_pts = Tensor::from_f32(&ctx, &rng.vec_normal(pts.len(), 1.0), [pts.len(), 1]).unwrap();
    let dec_loss = |ww: &Weights, context: &Tensor| -> dimer::Result<Tensor> {
        let planes = dimer::model::triplane::planes(ww, context)?;
        let head = dimer::model::heads::PackedHead::new(ww, dimer::model::heads::Head::Sdf)?;
        let a = mul(&head.query_grid(&planes, s.grid_n, s.grid_scale)?, &r_grid)?;
        let b = mul(&head.query(&planes, &pts_t)?, &r_pts)?;
        dimer::ops::axpy::add(&sum_all(&a)?, &sum_all(&b)?)
    };
    let tape_a = Tape::new();
    let wa = watch(&tape_a, &w).unwrap();
    let ga: BTreeMap<String, Tensor> =
        named_grads(&tape_a.backward(&enc_loss(&wa).unwrap()).unwrap(), &wa).into_iter().collect();
    let tape_b = Tape::new();
    let wb = watch(&tape_b, &w).unwrap();
    let ctx_leaf = tape_b.watch(&ctx_out);
    let gb_all = tape_b.backward(&dec_loss(&wb, &ctx_leaf).unwrap()).unwrap();
    let d_context = gb_all.get(&ctx_leaf).expect("d context").to_vec_f32().unwrap();
    let gb: BTreeMap<String, Tensor> = named_grads(&gb_all, &wb).into_iter().collect();
    let encoder_probes = [
        "encoder.model.embeddings.patch_embeddings.projection.weight",
        "encoder.model.embeddings.position_embeddings",
        "encoder.model.embeddings.cls_token",
        "encoder.camera_embedder.0.weight",
        "encoder.model.encoder.layer.0.adaLN_modulation.1.weight",
        "encoder.model.encoder.layer.0.attention.attention.query.weight",
        "encoder.model.encoder.layer.1.output.dense.weight",
        "encoder.model.layernorm.weight",
    ];
    let decoder_probes = [
        "transformer.pos_embed",
        "transformer.layers.0.cross_attn.q_proj_weight",
        "transformer.layers.1.self_attn.in_proj_weight",
        "transformer.layers.1.mlp.0.weight",
        "transformer.norm.weight",
        "transformer.deconv.weight",
        "synthesizer.decoder.net_sdf.0.weight",
        "synthesizer.decoder.net_sdf.6.bias",
    ];
    let mut check = |name: &str, grad: &[f32], eps: f32, f: &dyn Fn(&[f32], f32) -> f64| {
        let mut dir = rng.vec_normal(grad.len(), 1.0);
        let norm = dir.iter().map(|d| d * d).sum::<f32>().sqrt();
        dir.iter_mut().for_each(|d| *d /= norm);
        let analytic: f64 = grad.iter().zip(&dir).map(|(a, b)| *a as f64 * *b as f64).sum();
        let fd = (f(&dir, eps) - f(&dir, -eps)) / (2.0 * eps as f64);
        let err = (analytic - fd).abs();
        eprintln!("{name}: tape {analytic:.6e}, finite difference {fd:.6e}, |err| {err:.2e}");
        assert!(analytic.abs() > 1e-5, "{name}: directional derivative {analytic} too small to check");
        assert!(err <= 5e-2 * analytic.abs().max(fd.abs()), "{name}: tape {analytic} vs finite difference {fd}");
    };
    let mut checked = 0;
    for name in encoder_probes {
        let g = ga.get(name).unwrap_or_else(|| panic!("{name}: no encoder gradient")).to_vec_f32().unwrap();
        // The camera path moves the output little: a longer step for it.
        let eps = if name.contains("camera") || name.contains("adaLN") { 1.0 } else { 0.02 };
        check(name, &g, eps, &|dir, e| enc_loss(&nudged(&ctx, &w, name, dir, e)).unwrap().item().unwrap() as f64);
        checked += 1;
    }
    for name in decoder_probes {
        let g = gb.get(name).unwrap_or_else(|| panic!("{name}: no decoder gradient")).to_vec_f32().unwrap();
        check(name, &g, 0.005, &|dir, e| {
            dec_loss(&nudged(&ctx, &w, name, dir, e), &ctx_out).unwrap().item().unwrap() as f64
        });
        checked += 1;
    }
    let base = ctx_out.to_vec_f32().unwrap();
    check("d context", &d_context, 0.005, &|dir, e| {
        let moved: Vec<f32> = base.iter().zip(dir).map(|(a, d)| a + e * d).collect();
        let c2 = Tensor::from_f32(&ctx, &moved, ctx_out.dims().to_vec()).unwrap();
        dec_loss(&w, &c2).unwrap().item().unwrap() as f64
    });
    // L_sdf and L_eik themselves, with respect to the planes.
    let planes = dimer::model::triplane::planes(&w, &ctx_out).unwrap();
    let head = dimer::model::heads::PackedHead::new(&w, dimer::model::heads::Head::Sdf).unwrap();
    let losses = |p: &Tensor| -> dimer::Result<Tensor> {
        let l_sdf = sdf_grid_loss(&head, p, &s.sdf, s.grid_n, s.grid_scale)?;
        let l_eik = eikonal_loss(&head, p, &pts, o.eik_h)?;
        dimer::ops::axpy::add(&l_sdf, &l_eik)
    };
    let tape_c = Tape::new();
    let pl = tape_c.watch(&planes);
    let d_planes = tape_c.backward(&losses(&pl).unwrap()).unwrap().get(&pl).expect("d planes").to_vec_f32().unwrap();
    let pbase = planes.to_vec_f32().unwrap();
    check("d planes of L_sdf + L_eik", &d_planes, 0.01, &|dir, e| {
        let moved: Vec<f32> = pbase.iter().zip(dir).map(|(a, d)| a + e * d).collect();
        losses(&Tensor::from_f32(&ctx, &moved, planes.dims().to_vec()).unwrap()).unwrap().item().unwrap() as f64
    });
    let probes = [&encoder_probes[..], &decoder_probes[..]].concat();
    assert_eq!(checked, probes.len());
    ctx.sync().unwrap();
    assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
}

fn trainer(ctx: &Context, seed: u64) -> Trainer {
    let c = Config::tiny();
    let w = Weights::random(ctx, c, 11).unwrap();
    let hyper = Hyper { lr: 1e-2, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 };
    let schedule = Schedule { lr: 1e-2, warmup: 2, total: 40, min_ratio: 0.1 };
    let opts = GeometryOpts { eik_points: 512, w_eik: 0.1, ..Default::default() };
    Trainer::new(w, hyper, schedule, opts, seed)
}

/// A short run on one object lowers L_g; a run stopped after 3 steps, saved and loaded into a
/// fresh trainer continues with exactly the losses of the uninterrupted run (bit for bit where
/// the device has 64-bit atomics, as lavapipe does); a checkpoint that was being written when
/// the run died (no `latest` update) is ignored.
#[test]
fn training_lowers_the_loss_and_resumes_from_its_checkpoint() {
    let ctx = own_ctx();
    let s = sample(&ctx, &Config::tiny(), 8, 4);
    let mut a = trainer(&ctx, 77);
    let straight: Vec<f32> = (0..20).map(|_| a.step(&s).unwrap().loss).collect();
    eprintln!("losses: {straight:?}");
    assert!(straight[19] < 0.5 * straight[0], "20 steps did not halve the loss: {straight:?}");

    let dir = tmp_dir("train-resume");
    let mut b = trainer(&ctx, 77);
    let first: Vec<f32> = (0..3).map(|_| b.step(&s).unwrap().loss).collect();
    b.save(&dir).unwrap();
    // A later checkpoint that never completed: its folder exists, `latest` was not moved.
    let torn = dir.join("ckpt-00000004");
    std::fs::create_dir_all(&torn).unwrap();
    std::fs::write(torn.join("weights.safetensors"), b"torn").unwrap();
    drop(b);
    let mut r = Trainer::load(&ctx, &dir).unwrap();
    assert_eq!(r.steps(), 3);
    let rest: Vec<f32> = (0..3).map(|_| r.step(&s).unwrap().loss).collect();
    let resumed: Vec<f32> = first.iter().chain(&rest).copied().collect();
    // With 64-bit fixed-point scatters every gradient is bit-identical from run to run, and so
    // is the loss sequence; with float atomics only up to their rounding.
    let exact = ctx.deterministic_scatter();
    for (i, (x, y)) in straight.iter().zip(&resumed).enumerate() {
        let ok = if exact { x.to_bits() == y.to_bits() } else { (x - y).abs() <= 1e-4 * x.abs().max(1e-6) };
        assert!(ok, "step {}: straight {x} vs resumed {y} (bit-exact expected: {exact})", i + 1);
    }
    // Missing pieces are errors naming the file.
    std::fs::write(dir.join("latest"), "ckpt-00000004").unwrap();
    let e = Trainer::load(&ctx, &dir).err().expect("a torn checkpoint must not load").to_string();
    assert!(e.contains("ckpt-00000004"), "{e}");
    ctx.sync().unwrap();
    assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
}

/// `dimer dataset` builds objects from a folder (a corrupt mesh is reported and skipped, a rerun
/// keeps finished objects), and `dimer train` killed with SIGKILL mid-run and resumed writes
/// exactly the log of an uninterrupted run.
#[test]
fn cli_dataset_and_train_survive_kill_and_resume() {
    let tmp = tmp_dir("train-cli");
    let meshes = tmp.join("meshes");
    std::fs::create_dir_all(&meshes).unwrap();
    std::fs::write(meshes.join("cube.obj"), common::cube_obj(0.6)).unwrap();
    std::fs::write(meshes.join("slab.obj"), common::cube_obj(0.3)).unwrap();
    std::fs::write(meshes.join("broken.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    let data = tmp.join("data");
    let ds = |extra: &[&str]| {
        let out = common::dimer()
            .args(["dataset", meshes.to_str().unwrap(), "--out", data.to_str().unwrap(), "--views", "4"])
            .args(["--res", "64", "--grid", "12"])
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
        )
    };
    let (ok, text) = ds(&[]);
    assert!(ok, "{text}");
    assert!(text.contains("2 built") && text.contains("1 failed") && text.contains("broken.obj"), "{text}");
    let (ok, text) = ds(&[]);
    assert!(ok && text.contains("0 built, 2 already complete"), "{text}");
    let train = |run: &std::path::Path, steps: u32, resume: bool| {
        let mut c = common::dimer();
        c.args(["train", "--data", data.to_str().unwrap(), "--out", run.to_str().unwrap()])
            .args(["--steps", &steps.to_string(), "--checkpoint-every", "2", "--eik-points", "500", "--lr", "1e-3"])
            .args(["--warmup", "2", "--views", "3", "--sup-views", "2", "--sup-res", "32"]);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let straight = tmp.join("straight");
    let out = train(&straight, 8, false).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let want = common::log_of(&straight);
    assert_eq!(want.len(), 8);
    assert!(straight.join("loss.png").is_file() && straight.join("model.safetensors").is_file());
    // Killed once at least one checkpoint exists and some steps past it are logged.
    let killed = tmp.join("killed");
    let mut child = train(&killed, 8, false).stdout(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(killed.join("log.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
        if (n >= 3 && killed.join("latest").is_file()) || t0.elapsed().as_secs() > 120 {
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break; // finished before the kill: the resume below must still agree
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = child.kill(); // SIGKILL
    let _ = child.wait();
    let out = train(&killed, 8, true).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got = common::log_of(&killed);
    // Bit-exact where the device sums gradients in fixed point (lavapipe does).
    assert_eq!(got, want, "resumed log differs from the uninterrupted run");
    // SIGTERM: the run finishes its step, checkpoints it and exits with a message; resuming
    // completes the same log.
    let termed = tmp.join("termed");
    let child = train(&termed, 8, false)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(termed.join("log.jsonl")).map(|t| t.lines().count()).unwrap_or(0) < 1
        && t0.elapsed().as_secs() < 120
    {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let _ = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let logged = common::log_of(&termed).len();
    if logged < 8 {
        assert!(!out.status.success() && err.contains("interrupted after step"), "{err}");
        let latest = std::fs::read_to_string(termed.join("latest")).unwrap();
        assert_eq!(latest.trim(), format!("ckpt-{logged:08}"), "the checkpoint is the last logged step");
    }
    let out = train(&termed, 8, true).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(common::log_of(&termed), want, "log after SIGTERM and resume differs");
}

/// Gradient accumulation: a batch of two copies of a sample (no eikonal term, whose points each
/// sample draws afresh) takes exactly the step that sample takes alone.
#[test]
fn a_batch_of_copies_takes_the_single_sample_step() {
    let ctx = own_ctx();
    let s = sample(&ctx, &Config::tiny(), 8, 4);
    let mut one = trainer(&ctx, 5);
    let mut two = trainer(&ctx, 5);
    one.opts.w_eik = 0.0;
    two.opts.w_eik = 0.0;
    for _ in 0..2 {
        let a = one.step(&s).unwrap();
        let b = two.step_batch(&[sample(&ctx, &Config::tiny(), 8, 4), sample(&ctx, &Config::tiny(), 8, 4)]).unwrap();
        assert_eq!(a.loss.to_bits(), b.loss.to_bits(), "{a:?} vs {b:?}");
        assert_eq!(a.grad_norm.to_bits(), b.grad_norm.to_bits(), "{a:?} vs {b:?}");
    }
    for (n, t) in one.weights.iter() {
        let (x, y) = (t.to_vec_f32().unwrap(), two.weights.get(n).unwrap().to_vec_f32().unwrap());
        assert!(x.iter().zip(&y).all(|(a, b)| a.to_bits() == b.to_bits()), "{n} differs");
    }
    assert!(two.step_batch(&[]).is_err());
}

/// `--sdf-bias`: the default random init starts the SDF head's output bias at the training
/// objects' mean GT SDF (read here from their cache files), a number sets it, `none` keeps 0, and
/// a bad value is an error naming the option. One step of Adam moves it by at most ~lr.
#[test]
fn cli_train_initialises_the_sdf_bias_from_the_data() {
    let tmp = tmp_dir("train-sdf-bias");
    let data = common::tiny_dataset(&tmp, 3);
    let (mut sum, mut n) = (0f64, 0usize);
    for e in std::fs::read_dir(&data).unwrap().flatten() {
        let info = e.path().join("object.json");
        if std::fs::read_to_string(&info).is_ok_and(|t| t.contains("\"split\": \"train\"")) {
            let c = dimer::geometry::SdfCache::load(e.path().join("sdf.sdf")).unwrap();
            sum += c.values.iter().map(|&v| v as f64).sum::<f64>();
            n += c.values.len();
        }
    }
    assert!(n > 0, "no training object");
    let mean = sum / n as f64;
    let ctx = own_ctx();
    let run = |name: &str, bias: &str| {
        let dir = tmp.join(name);
        let out = common::dimer()
            .args(["train", "--data", data.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--steps", "1"])
            .args(["--eik-points", "500", "--lr", "1e-3", "--warmup", "1", "--views", "3", "--sup-views", "1"])
            .args(["--sup-res", "32", "--val-objects", "0", "--sdf-bias", bias])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        if !out.status.success() {
            return (None, err);
        }
        let w = dimer::model::load_weights(&ctx, dir.join("model.safetensors").to_str().unwrap(), None).unwrap();
        let b = w.get("synthesizer.decoder.net_sdf.6.bias").unwrap().to_vec_f32().unwrap()[0] as f64;
        (Some(b), err)
    };
    let (b, err) = run("mean", "mean");
    assert!(err.contains(&format!("initialised to {mean:.4}")), "mean {mean}: {err}");
    assert!((b.unwrap() - mean).abs() < 2e-3, "bias {b:?} after one step, data mean {mean}");
    let (b, _) = run("fixed", "0.25");
    assert!((b.unwrap() - 0.25).abs() < 2e-3, "bias {b:?}");
    let (b, err) = run("none", "none");
    assert!(b.unwrap().abs() < 2e-3 && !err.contains("initialised"), "bias {b:?}: {err}");
    let (b, err) = run("bad", "lots");
    assert!(b.is_none() && err.contains("--sdf-bias") && err.contains("lots"), "{err}");
}
