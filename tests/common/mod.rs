//! Shared by every test binary: one validated Context, a seeded RNG, closeness checks, the
//! finite-difference gradient check, and the file-system helpers (scratch folders, the `dimer`
//! binary, Python availability probes, the shared test meshes). CPU references live next to the
//! tests that use them, in f64.
#![allow(dead_code)]

use dimer::{Context, ContextOptions, Shape, Tape, Tensor};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// A fresh, empty scratch folder under the system temp dir, named after the test binary's
/// `tag` and this process (so parallel runs do not collide).
pub fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dimer-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// The `dimer` binary of this build, with `DIMER_DEVICE` and the launchers' world and rank
/// variables cleared (tests choose the device and the world: a test run inside an `mpirun` or
/// a Slurm job step must not make `dimer train` wait for ranks that never come).
pub fn dimer() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dimer"));
    c.env_remove("DIMER_DEVICE");
    for v in [
        "DIMER_WORLD",
        "DIMER_RANK",
        "DIMER_RENDEZVOUS",
        "OMPI_COMM_WORLD_SIZE",
        "OMPI_COMM_WORLD_RANK",
        "PMI_SIZE",
        "PMIX_RANK",
        "SLURM_STEP_NUM_TASKS",
        "SLURM_NTASKS",
        "SLURM_STEP_ID",
        "SLURM_STEPID",
        "SLURM_PROCID",
        "SLURM_LAUNCH_NODE_IPADDR",
        "SLURM_JOB_ID",
    ] {
        c.env_remove(v);
    }
    c
}

/// `Ok` when `python3 -c 'import MODULES'` succeeds (`modules`: e.g. `"numpy, scipy"`), else
/// the reason (the last line of Python's error, or why python3 could not run).
pub fn python_with(modules: &str) -> Result<(), String> {
    let out = Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .map_err(|e| format!("python3: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("").to_string())
    }
}

/// `../shared/data/meshes` (the project's real test meshes) when present; `None`, with a note,
/// in a user's clone, which has no `shared/`.
pub fn shared_meshes() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipping: ../shared/data/meshes is absent (a user's clone has no shared/)");
        None
    }
}

/// The test device, with VK_LAYER_KHRONOS_validation on (a missing layer fails the tests).
/// `DIMER_TEST_VALIDATE=0` turns validation off, for GPU machines without the layer
/// (tools/gpu-check.sh says so in its log); CI never sets it.
pub fn ctx() -> Context {
    static CTX: OnceLock<Context> = OnceLock::new();
    CTX.get_or_init(|| {
        let validate = std::env::var("DIMER_TEST_VALIDATE").map(|v| v != "0").unwrap_or(true);
        let ctx = Context::with_options(ContextOptions { validate, ..Default::default() })
            .unwrap_or_else(|e| panic!("cannot create a validated Vulkan context: {e}"));
        eprintln!("test device: {} ({})", ctx.info().name, ctx.caps().driver);
        ctx
    })
    .clone()
}

/// Runs `f` on the test device, then fails if the validation layer said anything.
pub fn gpu_test(f: impl FnOnce(&Context)) {
    let c = ctx();
    f(&c);
    c.sync().expect("sync");
    let msgs = c.validation_messages();
    assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
}

/// SplitMix64, written out again on purpose (src/seeded.rs has the crate's): the tests' inputs
/// stay independent of the code under test.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_add(0x9E3779B97F4A7C15))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    pub fn vec_uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.range(lo as f64, hi as f64) as f32).collect()
    }
    pub fn vec_normal(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n).map(|_| (self.normal() * std as f64) as f32).collect()
    }
}

/// erf in f64, independent of any kernel: Maclaurin series for |x| < 3, continued fraction for
/// erfc beyond.
pub fn erf64(x: f64) -> f64 {
    // Maclaurin series (|x| < 3) / continued fraction for erfc, in f64; independent of the kernel.
    if x.abs() < 3.0 {
        let (mut sum, mut term, mut n) = (x, x, 0.0);
        loop {
            n += 1.0;
            term *= -x * x / n;
            let add = term / (2.0 * n + 1.0);
            sum += add;
            if add.abs() < 1e-17 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        let z = x.abs();
        let mut f = 0.0;
        for k in (1..60).rev() {
            f = (k as f64 / 2.0) / (z + f);
        }
        x.signum() * (1.0 - (-z * z).exp() / std::f64::consts::PI.sqrt() / (z + f))
    }
}

/// Row-major multi-index of linear index `i` in `dims`.
pub fn unravel(mut i: usize, dims: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; dims.len()];
    for d in (0..dims.len()).rev() {
        idx[d] = i % dims[d];
        i /= dims[d];
    }
    idx
}

/// Linear index of multi-index `idx` in `dims` (row-major).
pub fn ravel(idx: &[usize], dims: &[usize]) -> usize {
    idx.iter().zip(dims).fold(0, |acc, (&i, &n)| acc * n + i)
}

pub fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Fails unless |got - want| <= atol + rtol·|want| everywhere; reports the worst element.
pub fn assert_close(what: &str, got: &[f32], want: &[f64], rtol: f64, atol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length mismatch");
    let mut worst = (0usize, 0.0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let g = g as f64;
        assert!(g.is_finite() || !w.is_finite(), "{what}[{i}]: got {g}, want {w}");
        let excess = (g - w).abs() - (atol + rtol * w.abs());
        if excess > worst.1 {
            worst = (i, excess);
        }
    }
    if worst.1 > 0.0 {
        let i = worst.0;
        panic!(
            "{what}: element {i} differs: got {}, want {} (|diff| {:.3e}, allowed {:.3e})",
            got[i],
            want[i],
            (got[i] as f64 - want[i]).abs(),
            atol + rtol * want[i].abs()
        );
    }
}

/// Largest |got - want| / max(|want|, floor): a relative error that stays sane near zero.
pub fn max_rel_err(got: &[f32], want: &[f64], floor: f64) -> f64 {
    got.iter().zip(want).map(|(&g, &w)| (g as f64 - w).abs() / w.abs().max(floor)).fold(0.0, f64::max)
}

/// Checks the tape's vector-Jacobian products of `f` against central finite differences.
///
/// `inputs` are host tensors (data, shape). The output is contracted with a fixed random
/// weight vector `w`, so one backward pass gives d(w·f)/d(input) for every input; finite
/// differences perturb each input element by ±eps (on a subset of at most `max_probe` elements
/// per input, chosen at random) and evaluate w·f on the host in f64.
pub fn gradcheck(
    name: &str,
    inputs: &[(Vec<f32>, Vec<usize>)],
    f: impl Fn(&[Tensor]) -> dimer::Result<Tensor>,
    eps: f32,
    tol: f64,
    max_probe: usize,
) {
    gradcheck_in(&ctx(), name, inputs, f, eps, tol, max_probe)
}

/// `gradcheck` on a given context (e.g. one with other `ContextOptions`).
#[allow(dead_code, clippy::too_many_arguments)]
pub fn gradcheck_in(
    c: &Context,
    name: &str,
    inputs: &[(Vec<f32>, Vec<usize>)],
    f: impl Fn(&[Tensor]) -> dimer::Result<Tensor>,
    eps: f32,
    tol: f64,
    max_probe: usize,
) {
    let c = c.clone();
    let tape = Tape::new();
    let ts: Vec<Tensor> =
        inputs.iter().map(|(d, s)| tape.watch(&Tensor::from_f32(&c, d, Shape::new(s.clone())).unwrap())).collect();
    let out = f(&ts).unwrap();
    let n_out = out.numel();
    let mut rng = Rng::new(0xC0FFEE ^ n_out as u64);
    let w = rng.vec_uniform(n_out, -1.0, 1.0);
    let seed = Tensor::from_f32(&c, &w, out.shape().clone()).unwrap();
    let grads = tape.backward_with(&out, &seed).unwrap();
    let eval = |k: usize, data: &[f32]| -> f64 {
        let mut ins: Vec<Tensor> = Vec::new();
        for (j, (d, s)) in inputs.iter().enumerate() {
            let src = if j == k { data } else { &d[..] };
            ins.push(Tensor::from_f32(&c, src, Shape::new(s.clone())).unwrap());
        }
        let o = f(&ins).unwrap().to_vec_f32().unwrap();
        o.iter().zip(&w).map(|(&a, &b)| a as f64 * b as f64).sum()
    };
    for (k, (d, _)) in inputs.iter().enumerate() {
        let g = match grads.get(&ts[k]) {
            Some(g) => g.to_vec_f32().unwrap(),
            None => vec![0.0; d.len()],
        };
        assert_eq!(g.len(), d.len(), "{name}: gradient of input {k} has the wrong size");
        let mut idx: Vec<usize> = (0..d.len()).collect();
        if d.len() > max_probe {
            for i in 0..max_probe {
                let j = i + (rng.next_u64() as usize) % (d.len() - i);
                idx.swap(i, j);
            }
            idx.truncate(max_probe);
        }
        for &i in &idx {
            let mut p = d.clone();
            p[i] = d[i] + eps;
            let fp = eval(k, &p);
            p[i] = d[i] - eps;
            let fm = eval(k, &p);
            let fd = (fp - fm) / (2.0 * eps as f64);
            let err = (g[i] as f64 - fd).abs();
            let scale = fd.abs().max(g[i].abs() as f64).max(1.0);
            assert!(
                err <= tol * scale,
                "{name}: d/d input{k}[{i}]: tape {} vs finite difference {fd} (err {err:.3e}, tol {:.3e})",
                g[i],
                tol * scale
            );
        }
    }
}

/// Random weights whose signals propagate (fan-in scaled matrices, O(1) norms and embeddings),
/// with their f64 host copies: for references and gradient checks through the whole network.
pub fn lively_weights(
    ctx: &Context,
    config: dimer::model::Config,
    seed: u64,
) -> (dimer::model::Weights, std::collections::HashMap<String, Vec<f64>>) {
    let mut rng = Rng::new(seed);
    let mut tensors = std::collections::BTreeMap::new();
    let mut host = std::collections::HashMap::new();
    for (name, shape) in dimer::model::expected_keys(&config) {
        let n: usize = shape.iter().product();
        let is_norm = (name.contains("norm") && !name.contains("proj")) || name.contains("layernorm");
        let data: Vec<f32> = if is_norm && name.ends_with(".weight") {
            (0..n).map(|_| (1.0 + 0.2 * rng.normal()) as f32).collect()
        } else if name.ends_with(".bias") || is_norm {
            rng.vec_normal(n, 0.1)
        } else if shape.len() == 2 || name.ends_with("projection.weight") || name.ends_with("deconv.weight") {
            let fan_in = if name.ends_with("deconv.weight") { shape[0] } else { n / shape[0] };
            rng.vec_normal(n, 1.0 / (fan_in as f32).sqrt())
        } else {
            rng.vec_normal(n, 0.5)
        };
        host.insert(name.clone(), data.iter().map(|&x| x as f64).collect());
        tensors.insert(name, Tensor::from_f32(ctx, &data, shape).unwrap());
    }
    (dimer::model::Weights::new(config, tensors, "<test>").unwrap(), host)
}

/// An axis-aligned cube of half-size `h` as OBJ text (12 triangles).
/// A dataset of two box objects (`dimer dataset`, `views` views of 64², grid 12) under `tmp`.
pub fn tiny_dataset(tmp: &Path, views: usize) -> PathBuf {
    let meshes = tmp.join("meshes");
    std::fs::create_dir_all(&meshes).unwrap();
    std::fs::write(meshes.join("cube.obj"), cube_obj(0.6)).unwrap();
    std::fs::write(meshes.join("slab.obj"), cube_obj(0.3)).unwrap();
    let data = tmp.join("data");
    let out = dimer()
        .args(["dataset", meshes.to_str().unwrap(), "--out", data.to_str().unwrap(), "--views", &views.to_string()])
        .args(["--res", "64", "--grid", "12"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    data
}

pub fn cube_obj(h: f32) -> String {
    let mut s = String::new();
    for i in 0..8 {
        let p = [(i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32].map(|v| (2.0 * v - 1.0) * h);
        s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    for f in [[1, 3, 4, 2], [5, 6, 8, 7], [1, 2, 6, 5], [3, 7, 8, 4], [1, 5, 7, 3], [2, 4, 8, 6]] {
        s += &format!("f {} {} {}\nf {} {} {}\n", f[0], f[1], f[2], f[0], f[2], f[3]);
    }
    s
}

/// The lines of a run folder's `log.jsonl`.
pub fn log_of(run: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(run.join("log.jsonl")).unwrap().lines().map(|l| l.to_string()).collect()
}
