//! Parity of the Rust forward pass with `tools/reference_dimer.py`, an independent float64 numpy
//! implementation written from the architecture notes. Both load the same safetensors file
//! (PyTorch-default initialisation from `model::init`).
//!
//! - `tiny` end to end: encoder tokens, triplanes, SDF / RGB / material at random points and on
//!   the whole extraction grid, and identical face counts after extraction;
//! - `official` widths (768-d ViT layer with adaLN, 1024-d triplane block with 16 heads, 80-channel
//!   planes, 240-64-64-64 heads) with one layer each, few tokens.
//!
//! Tolerance: max |rust − numpy| ≤ 1e-4 · max|numpy| per array (f32 against f64).

#[path = "common/mod.rs"]
mod common;

use common::*;
use dimer::geometry::flexicubes::{extract, Method};
use dimer::model::heads::{Head, PackedHead};
use dimer::model::init::write_init;
use dimer::model::{load, triplane, vit, Config, FileDtype, LoadDtype, LoadOptions};
use dimer::render::camera::ViewSet;
use dimer::Tensor;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn have_python() -> bool {
    match python_with("numpy, safetensors, scipy") {
        Ok(()) => true,
        Err(why) => {
            // CI installs these (tools/setup.sh); a bare user machine may not have them.
            eprintln!(
                "skipping parity: python3 with numpy, scipy and safetensors is needed ({why}; bash tools/setup.sh)"
            );
            false
        }
    }
}

fn write_npy(path: &Path, shape: &[usize], data: &[f32]) {
    let dims = shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ");
    let dims = if shape.len() == 1 { format!("{dims},") } else { dims };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({dims}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(bytemuck::cast_slice(data));
    std::fs::write(path, bytes).unwrap();
}

/// Runs the reference and returns its arrays as f32 (via raw dumps, no npz reader needed here).
fn reference(dir: &Path, weights: &Path, extra: &[&str]) -> HashMap<String, Vec<f32>> {
    let out = dir.join("ref.npz");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/reference_dimer.py");
    let mut args: Vec<String> = vec![
        script.display().to_string(),
        "--weights".into(),
        weights.display().to_string(),
        "--images".into(),
        dir.join("images.npy").display().to_string(),
        "--cameras".into(),
        dir.join("cameras.npy").display().to_string(),
        "--points".into(),
        dir.join("points.npy").display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let o = Command::new("python3").args(&args).output().unwrap();
    assert!(o.status.success(), "reference_dimer.py failed:\n{}", String::from_utf8_lossy(&o.stderr));
    let dump = format!(
        "import numpy as np\nd=np.load(r'{}')\nfor k in d.files:\n    np.ascontiguousarray(d[k], dtype='<f4').tofile(r'{}/'+k+'.f32')\nprint(' '.join(d.files))",
        out.display(),
        dir.display()
    );
    let o = Command::new("python3").args(["-c", &dump]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout)
        .split_whitespace()
        .map(|k| {
            let b = std::fs::read(dir.join(format!("{k}.f32"))).unwrap();
            (k.to_string(), bytemuck::cast_slice::<u8, f32>(&b).to_vec())
        })
        .collect()
}

fn compare(what: &str, got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: {} values vs the reference's {}", got.len(), want.len());
    let scale = want.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64)).max(1e-12);
    let err = got.iter().zip(want).fold(0.0f64, |m, (&a, &b)| m.max((a as f64 - b as f64).abs()));
    let rel = err / scale;
    eprintln!("parity {what}: max |diff| {err:.3e} = {rel:.2e} of max |ref| {scale:.3e}");
    assert!(rel <= 1e-4, "{what}: max error {rel:.3e} of the reference's scale exceeds 1e-4");
    rel
}

struct Case {
    dir: PathBuf,
    weights: PathBuf,
    images: Vec<f32>,
    cameras: Vec<f32>,
    points: Vec<f32>,
    k: usize,
}

fn setup(tag: &str, config: &Config, k: usize, m: usize, seed: u64) -> Case {
    let dir = common::tmp_dir(&format!("parity-{tag}"));
    let weights = dir.join("w.safetensors");
    write_init(&weights, config, seed, FileDtype::F32).unwrap();
    let mut rng = Rng::new(seed ^ 0xABCD);
    let s = config.input_res;
    let images = rng.vec_uniform(k * s * s * 3, 0.0, 1.0);
    let cams: Vec<f32> = ViewSet::Random { n: k, seed }.cameras().iter().flat_map(|c| c.embedding()).collect();
    let points = rng.vec_uniform(m * 3, -1.1, 1.1);
    write_npy(&dir.join("images.npy"), &[k, s, s, 3], &images);
    write_npy(&dir.join("cameras.npy"), &[k, 16], &cams);
    write_npy(&dir.join("points.npy"), &[m, 3], &points);
    Case { dir, weights, images, cameras: cams, points, k }
}

/// Encoder tokens, triplanes and the three heads at the case's points, each compared with the
/// reference's arrays; returns the planes.
fn forward_and_compare(
    tag: &str,
    ctx: &dimer::Context,
    w: &dimer::model::Weights,
    case: &Case,
    r: &HashMap<String, Vec<f32>>,
) -> Tensor {
    let s = w.config.input_res;
    let images = Tensor::from_f32(ctx, &case.images, [case.k, s, s, 3]).unwrap();
    let cams = Tensor::from_f32(ctx, &case.cameras, [case.k, 16]).unwrap();
    let tokens = vit::encode(w, &images, &cams).unwrap();
    compare(&format!("{tag} tokens"), &tokens.to_vec_f32().unwrap(), &r["tokens"]);
    let planes = triplane::planes(w, &tokens).unwrap();
    compare(&format!("{tag} planes"), &planes.to_vec_f32().unwrap(), &r["planes"]);
    let pts = Tensor::from_f32(ctx, &case.points, [case.points.len() / 3, 3]).unwrap();
    for (head, key) in [(Head::Sdf, "sdf"), (Head::Rgb, "rgb"), (Head::Material, "material")] {
        let got = PackedHead::new(w, head).unwrap().query(&planes, &pts).unwrap().to_vec_f32().unwrap();
        compare(&format!("{tag} {key}"), &got, &r[key]);
    }
    planes
}

#[test]
fn tiny_end_to_end_matches_numpy_reference() {
    if !have_python() {
        return;
    }
    gpu_test(|ctx| {
        let config = Config::tiny();
        let case = setup("tiny", &config, 3, 1001, 7);
        let w = load(ctx, &case.weights, &LoadOptions { dtype: LoadDtype::F32, config: None }).unwrap();
        let r = reference(&case.dir, &case.weights, &[]);
        let planes = forward_and_compare("tiny", ctx, &w, &case, &r);
        // The whole extraction grid through the reference, then DMC on both SDFs.
        let n = config.grid_res;
        let mut grid = Vec::with_capacity((n + 1).pow(3) * 3);
        for i in 0..=n {
            for j in 0..=n {
                for k in 0..=n {
                    for c in [i, j, k] {
                        grid.push(((c as f64 / n as f64 - 0.5) * config.grid_scale as f64) as f32);
                    }
                }
            }
        }
        write_npy(&case.dir.join("points.npy"), &[(n + 1).pow(3), 3], &grid);
        let r = reference(&case.dir, &case.weights, &[]);
        let sdf = PackedHead::new(&w, Head::Sdf).unwrap().query_grid(&planes, n, config.grid_scale).unwrap();
        let ours = sdf.to_vec_f32().unwrap();
        compare("tiny SDF grid", &ours, &r["sdf"]);
        let a = extract(&Tensor::from_f32(ctx, &ours, ours.len()).unwrap(), n, config.grid_scale, Method::Dmc).unwrap();
        let b =
            extract(&Tensor::from_f32(ctx, &r["sdf"], ours.len()).unwrap(), n, config.grid_scale, Method::Dmc).unwrap();
        eprintln!("parity tiny extraction: {} vs {} faces", a.num_faces(), b.num_faces());
        assert!(a.num_faces() > 0, "random tiny weights should give a surface somewhere in the grid");
        assert_eq!(a.num_faces(), b.num_faces(), "face counts after extraction");
        let _ = std::fs::remove_dir_all(&case.dir);
    });
}

#[test]
fn official_widths_match_numpy_reference() {
    if !have_python() {
        return;
    }
    gpu_test(|ctx| {
        // Official widths and heads; one layer each and few tokens so lavapipe stays quick.
        let config = Config {
            name: "official-widths".into(),
            input_res: 32,
            enc_layers: 1,
            tf_layers: 1,
            triplane_low_res: 4,
            grid_res: 8,
            ..Config::official()
        };
        let case = setup("official", &config, 2, 257, 11);
        let w = load(ctx, &case.weights, &LoadOptions { dtype: LoadDtype::F32, config: None }).unwrap();
        let r = reference(&case.dir, &case.weights, &[]);
        forward_and_compare("official-width", ctx, &w, &case, &r);
        let _ = std::fs::remove_dir_all(&case.dir);
    });
}

/// The f16 fast path (f16 projection weights and activations, f32 accumulation) against the
/// exact f32 path on the same tiny model and inputs.
#[test]
fn f16_fast_path_tracks_the_f32_path() {
    gpu_test(|ctx| {
        if !ctx.caps().storage_16bit {
            eprintln!("skipping: the device has no 16-bit storage / shaderFloat16");
            return;
        }
        let config = Config::tiny();
        let case = setup("f16", &config, 3, 1001, 5);
        let w32 = load(ctx, &case.weights, &LoadOptions { dtype: LoadDtype::F32, config: None }).unwrap();
        let w16 = w32.with_f16_projections().unwrap();
        let n16 = w16.iter().filter(|(_, t)| t.dtype() == dimer::DType::F16).count();
        assert!(n16 >= 2 * 6 + 2 * 6, "projection matrices should be f16 ({n16} are)");
        let s = config.input_res;
        let images = Tensor::from_f32(ctx, &case.images, [case.k, s, s, 3]).unwrap();
        let cams = Tensor::from_f32(ctx, &case.cameras, [case.k, 16]).unwrap();
        let run = |w: &dimer::model::Weights| {
            let tokens = vit::encode(w, &images, &cams).unwrap();
            let planes = triplane::planes(w, &tokens).unwrap();
            let sdf =
                PackedHead::new(w, Head::Sdf).unwrap().query_grid(&planes, config.grid_res, config.grid_scale).unwrap();
            (tokens.to_vec_f32().unwrap(), planes.to_vec_f32().unwrap(), sdf.to_vec_f32().unwrap())
        };
        let (t32, p32, s32) = run(&w32);
        let (t16, p16, s16) = run(&w16);
        let rel = |a: &[f32], b: &[f32]| {
            let scale = b.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64));
            a.iter().zip(b).fold(0.0f64, |m, (&x, &y)| m.max((x as f64 - y as f64).abs())) / scale
        };
        let (et, ep, es) = (rel(&t16, &t32), rel(&p16, &p32), rel(&s16, &s32));
        eprintln!("f16 path vs f32: tokens {et:.2e}, planes {ep:.2e}, SDF grid {es:.2e} (of max |f32|)");
        assert!(et > 0.0, "the f16 path must actually round (identical results mean it did not run)");
        assert!(et < 2e-2 && ep < 2e-2 && es < 5e-2, "f16 fast path drifted: {et} {ep} {es}");
        let _ = std::fs::remove_dir_all(&case.dir);
    });
}
