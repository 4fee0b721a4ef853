//! The model's key list against the official checkpoint's (§7.2).

use dimer::model::{expected_keys, Config};

#[test]
fn official_key_list_has_511_tensors_and_378m_parameters() {
    let keys = expected_keys(&Config::official());
    assert_eq!(keys.len(), 511);
    let params: usize = keys.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert_eq!(params, 378_524_950);
    let get = |n: &str| keys.iter().find(|(k, _)| k == n).map(|(_, s)| s.clone()).unwrap();
    assert_eq!(get("encoder.model.embeddings.position_embeddings"), vec![1, 197, 768]);
    assert_eq!(get("transformer.layers.15.self_attn.in_proj_weight"), vec![3072, 1024]);
    assert_eq!(get("transformer.layers.3.cross_attn.k_proj_weight"), vec![1024, 768]);
    assert_eq!(get("transformer.deconv.weight"), vec![1024, 80, 2, 2]);
    assert_eq!(get("synthesizer.decoder.net_material.6.weight"), vec![2, 64]);
    assert_eq!(get("encoder.model.encoder.layer.11.adaLN_modulation.1.weight"), vec![3072, 768]);
    let mut names: Vec<&String> = keys.iter().map(|(k, _)| k).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 511, "names are unique");
}

#[test]
fn small_configs_keep_the_structure() {
    for c in [Config::small(), Config::tiny()] {
        assert_eq!(c.input_res % c.patch, 0);
        assert_eq!(c.enc_dim % c.enc_heads, 0);
        assert_eq!(c.tf_dim % c.tf_heads, 0);
        let official: std::collections::HashSet<String> =
            expected_keys(&Config::official()).into_iter().map(|k| k.0).collect();
        let keys = expected_keys(&c);
        assert!(keys.iter().all(|(k, _)| official.contains(k)), "{}: every name is an official name", c.name);
        let per_enc = 18;
        let per_tf = 16;
        assert_eq!(keys.len(), 511 - 12 * per_enc - 16 * per_tf + c.enc_layers * per_enc + c.tf_layers * per_tf);
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<Config>(&json).unwrap(), c);
    }
}

// ---------------------------------------------------------------------------------------------
// Weight files: safetensors load/save, init, the header check, and the Python tools.

mod common;

use common::{dimer, gpu_test, python_with, tmp_dir};
use dimer::model::safetensors::FileDtype;
use dimer::model::{check_header, init, load, save, LoadDtype, LoadOptions, SaveDtype, Weights};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A safetensors file written by hand (independent of the crate's writer): `tensors` are
/// (name, dtype, shape, bytes). `sparse` leaves the data area as a hole of the right size.
fn write_st(
    path: &Path,
    config: Option<&str>,
    tensors: &[(String, &str, Vec<usize>, Vec<u8>)],
    sparse_len: Option<u64>,
) {
    let mut header = serde_json::Map::new();
    if let Some(c) = config {
        header.insert("__metadata__".into(), serde_json::json!({ "dimer_config": c }));
    }
    let mut off = 0u64;
    for (name, dtype, shape, bytes) in tensors {
        let len = sparse_len.map(|s| shape.iter().product::<usize>() as u64 * s).unwrap_or(bytes.len() as u64);
        header.insert(
            name.clone(),
            serde_json::json!({ "dtype": dtype, "shape": shape, "data_offsets": [off, off + len] }),
        );
        off += len;
    }
    let h = serde_json::to_vec(&header).unwrap();
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    if sparse_len.is_none() {
        for t in tensors {
            out.extend_from_slice(&t.3);
        }
    }
    std::fs::write(path, &out).unwrap();
    if sparse_len.is_some() {
        std::fs::OpenOptions::new().write(true).open(path).unwrap().set_len(out.len() as u64 + off).unwrap();
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Every tensor of `config` as hand-written F32 entries with values from `init`.
fn tiny_entries(config: &Config, seed: u64) -> Vec<(String, &'static str, Vec<usize>, Vec<u8>)> {
    init::rules(config)
        .unwrap()
        .into_iter()
        .map(|(n, s, r)| {
            let v = init::sample(r, s.iter().product(), seed, &n);
            (n, "F32", s, f32_bytes(&v))
        })
        .collect()
}

fn err_text<T>(r: dimer::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn values(w: &Weights) -> Vec<(String, Vec<f32>)> {
    w.iter().map(|(n, t)| (n.to_string(), t.to_vec_f32().unwrap())).collect()
}

#[test]
fn safetensors_round_trip_f32_and_f16() {
    gpu_test(|ctx| {
        let d = tmp_dir("roundtrip");
        let w = init::init_weights(ctx, &Config::tiny(), 11).unwrap();
        let p32 = d.join("w32.safetensors");
        save(&p32, &w, SaveDtype::Keep).unwrap();
        let back = load(ctx, &p32, &LoadOptions::default()).unwrap();
        assert_eq!(back.config, Config::tiny(), "config from the metadata");
        let (a, b) = (values(&w), values(&back));
        assert_eq!(a.len(), b.len());
        for ((na, va), (nb, vb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert!(va.iter().zip(vb).all(|(x, y)| x.to_bits() == y.to_bits()), "`{na}` bit-identical");
        }
        // Saving what was loaded gives the same bytes.
        let p32b = d.join("w32b.safetensors");
        save(&p32b, &back, SaveDtype::Keep).unwrap();
        assert_eq!(std::fs::read(&p32).unwrap(), std::fs::read(&p32b).unwrap());

        // F16 storage: kept as F16 on load, values rounded once; loads as F32 when asked.
        let p16 = d.join("w16.safetensors");
        save(&p16, &w, SaveDtype::F16).unwrap();
        assert!(std::fs::metadata(&p16).unwrap().len() < std::fs::metadata(&p32).unwrap().len() * 6 / 10);
        let h = load(ctx, &p16, &LoadOptions { dtype: LoadDtype::Keep, config: None }).unwrap();
        let f = load(ctx, &p16, &LoadOptions { dtype: LoadDtype::F32, config: Some(Config::tiny()) }).unwrap();
        for ((n, orig), (_, t16)) in a.iter().zip(h.iter()) {
            assert_eq!(t16.dtype(), dimer::DType::F16, "`{n}` kept F16");
            let got = t16.to_vec_f32().unwrap();
            let want: Vec<f32> = orig.iter().map(|x| half::f16::from_f32(*x).to_f32()).collect();
            assert_eq!(got, want, "`{n}` = f16(original)");
            assert_eq!(f.get(n).unwrap().dtype(), dimer::DType::F32);
            assert_eq!(f.get(n).unwrap().to_vec_f32().unwrap(), want);
        }
        // F32 file loaded as F16.
        let h2 = load(ctx, &p32, &LoadOptions { dtype: LoadDtype::F16, config: None }).unwrap();
        assert_eq!(h2.get("transformer.pos_embed").unwrap().dtype(), dimer::DType::F16);
        // The f16 fast path straight from either file: tensor for tensor what converting the
        // loaded f32 weights gives (dtype and bits), with projections in f16 and heads in f32.
        for file in [&p32, &p16] {
            let opts = LoadOptions { dtype: LoadDtype::F16Projections, config: None };
            let got = load(ctx, file, &opts).unwrap();
            let src = load(ctx, file, &LoadOptions { dtype: LoadDtype::F32, config: None }).unwrap();
            let want = src.with_f16_projections().unwrap();
            let mut halves = 0;
            for (n, t) in want.iter() {
                let g = got.get(n).unwrap();
                assert_eq!(g.dtype(), t.dtype(), "`{n}` dtype");
                assert_eq!(g.to_vec_f32().unwrap(), t.to_vec_f32().unwrap(), "`{n}` values");
                halves += (t.dtype() == dimer::DType::F16) as usize;
                if n.starts_with("synthesizer.") {
                    assert_eq!(g.dtype(), dimer::DType::F32, "`{n}`: heads stay f32");
                }
            }
            assert!(halves > 10, "only {halves} f16 tensors");
        }
        std::fs::remove_dir_all(&d).ok();
    });
}

#[test]
fn init_weights_is_seeded_and_follows_pytorch_defaults() {
    let d = tmp_dir("init");
    let c = Config::tiny();
    let (p1, p2, p3) = (d.join("a.safetensors"), d.join("b.safetensors"), d.join("c.safetensors"));
    init::write_init(&p1, &c, 3, FileDtype::F32).unwrap();
    init::write_init(&p2, &c, 3, FileDtype::F32).unwrap();
    init::write_init(&p3, &c, 4, FileDtype::F32).unwrap();
    let (b1, b2, b3) = (std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap(), std::fs::read(&p3).unwrap());
    assert_eq!(b1, b2, "same seed, same bytes");
    assert_eq!(b1.len(), b3.len());
    assert_ne!(b1, b3, "another seed, other values");
    let h = check_header(&p1, None).unwrap();
    assert_eq!(h.config, c);

    // Distributions: bounds from PyTorch's formulas, fan_in = size(1) * receptive field.
    let rules = init::rules(&c).unwrap();
    let get = |n: &str| rules.iter().find(|r| r.0 == n).unwrap().clone();
    let draw = |n: &str| {
        let (name, shape, r) = get(n);
        (init::sample(r, shape.iter().product(), 3, &name), r)
    };
    let uniform_ok = |n: &str, bound: f64| {
        let (v, r) = draw(n);
        assert_eq!(r, init::Init::Uniform(bound), "{n}");
        let max = v.iter().fold(0f64, |m, x| m.max(x.abs() as f64));
        assert!(max <= bound, "{n}: max |x| {max} vs bound {bound}");
        // U(±b): the maximum reaches near b and the mean is within 4 standard errors of 0.
        assert!(v.len() < 64 || max > 0.8 * bound, "{n}: max |x| {max} vs bound {bound}");
        let mean = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 4.0 * bound / (3.0 * v.len() as f64).sqrt(), "{n}: mean {mean}");
    };
    let (dd, t) = (c.enc_dim as f64, c.tf_dim as f64);
    uniform_ok("encoder.model.encoder.layer.0.attention.attention.query.weight", 1.0 / dd.sqrt());
    uniform_ok("encoder.model.encoder.layer.0.intermediate.dense.bias", 1.0 / dd.sqrt());
    uniform_ok("encoder.model.encoder.layer.1.output.dense.weight", 1.0 / (c.enc_mlp as f64).sqrt());
    uniform_ok(
        "encoder.model.embeddings.patch_embeddings.projection.weight",
        1.0 / ((3 * c.patch * c.patch) as f64).sqrt(),
    );
    uniform_ok(
        "encoder.model.embeddings.patch_embeddings.projection.bias",
        1.0 / ((3 * c.patch * c.patch) as f64).sqrt(),
    );
    uniform_ok("transformer.deconv.weight", 1.0 / ((c.triplane_dim * 4) as f64).sqrt());
    uniform_ok("transformer.deconv.bias", 1.0 / ((c.triplane_dim * 4) as f64).sqrt());
    uniform_ok("transformer.layers.0.cross_attn.k_proj_weight", (6.0 / (t + dd)).sqrt());
    uniform_ok("transformer.layers.1.self_attn.in_proj_weight", (6.0 / (4.0 * t)).sqrt());
    uniform_ok("transformer.layers.0.cross_attn.out_proj.weight", 1.0 / t.sqrt());
    uniform_ok("synthesizer.decoder.net_sdf.0.weight", 1.0 / ((3 * c.triplane_dim) as f64).sqrt());
    for (n, v) in [
        ("transformer.layers.0.norm2.weight", 1.0),
        ("transformer.norm.bias", 0.0),
        ("encoder.model.encoder.layer.0.layernorm_before.weight", 1.0),
        ("encoder.model.layernorm.bias", 0.0),
        ("synthesizer.decoder.net_rgb.2.bias", 0.0),
        ("synthesizer.decoder.net_sdf.6.bias", 0.0),
    ] {
        assert_eq!(get(n).2, init::Init::Const(v), "{n}");
    }
    let (pe, r) = draw("transformer.pos_embed");
    assert_eq!(r, init::Init::Normal(1.0 / t.sqrt()));
    let std = (pe.iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / pe.len() as f64).sqrt();
    assert!((std * t.sqrt() - 1.0).abs() < 0.1, "pos_embed std {std}");
    assert_eq!(get("encoder.model.embeddings.position_embeddings").2, init::Init::Normal(0.02));
    // Official ConvTranspose: weight [1024, 80, 2, 2] -> fan_in = 80*2*2 (PyTorch uses dim 1).
    let o = Config::official();
    let (_, s, r) = init::rules(&o).unwrap().into_iter().find(|r| r.0 == "transformer.deconv.weight").unwrap();
    assert_eq!(s, vec![1024, 80, 2, 2]);
    assert_eq!(r, init::Init::Uniform(1.0 / 320f64.sqrt()));

    // The CLI writes the same file.
    let p4 = d.join("cli.safetensors");
    let out = dimer().args(["init-weights", "--config", "tiny", "--seed", "3", "--out"]).arg(&p4).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read(&p4).unwrap(), b1);
    let out = dimer()
        .args(["init-weights", "--config", "tiny", "--seed", "3", "--f16", "--out"])
        .arg(d.join("cli16.safetensors"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let h = check_header(d.join("cli16.safetensors"), None).unwrap();
    assert!(h.entries.iter().all(|e| e.dtype == FileDtype::F16));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn loader_lists_every_problem_and_names_the_file() {
    gpu_test(|ctx| {
        let d = tmp_dir("errors");
        let c = Config::tiny();
        let cj = serde_json::to_string(&c).unwrap();
        let good = tiny_entries(&c, 1);

        // Missing, unexpected, wrong shape, wrong dtype: all in one error.
        let mut bad = good.clone();
        bad.retain(|e| e.0 != "transformer.norm.bias" && e.0 != "encoder.camera_embedder.0.weight");
        bad.push(("transformer.extra.weight".into(), "F32", vec![2], f32_bytes(&[1.0, 2.0])));
        let i = bad.iter().position(|e| e.0 == "transformer.deconv.bias").unwrap();
        bad[i] = ("transformer.deconv.bias".into(), "F32", vec![3], f32_bytes(&[0.0; 3]));
        let i = bad.iter().position(|e| e.0 == "synthesizer.decoder.net_sdf.6.bias").unwrap();
        bad[i] = ("synthesizer.decoder.net_sdf.6.bias".into(), "I64", vec![1], vec![0; 8]);
        let p = d.join("bad.safetensors");
        write_st(&p, Some(&cj), &bad, None);
        let e = err_text(load(ctx, &p, &LoadOptions::default()));
        for want in [
            p.display().to_string(),
            "5 problems".into(),
            format!("missing `transformer.norm.bias` [{}]", c.tf_dim),
            "missing `encoder.camera_embedder.0.weight`".into(),
            "unexpected `transformer.extra.weight`".into(),
            format!("`transformer.deconv.bias` has shape [3], expected [{}]", c.triplane_dim),
            "`synthesizer.decoder.net_sdf.6.bias` has dtype I64".into(),
        ] {
            assert!(e.contains(&want), "error lacks {want:?}:\n{e}");
        }

        // Truncated file.
        let pg = d.join("good.safetensors");
        write_st(&pg, Some(&cj), &good, None);
        load(ctx, &pg, &LoadOptions::default()).unwrap();
        let bytes = std::fs::read(&pg).unwrap();
        let pt = d.join("trunc.safetensors");
        std::fs::write(&pt, &bytes[..bytes.len() - 100]).unwrap();
        let e = err_text(load(ctx, &pt, &LoadOptions::default()));
        assert!(e.contains(&pt.display().to_string()) && e.contains("truncated"), "{e}");
        std::fs::write(&pt, &bytes[..5]).unwrap();
        assert!(err_text(check_header(&pt, None)).contains("truncated"));
        std::fs::write(&pt, &bytes[..200]).unwrap();
        assert!(err_text(check_header(&pt, None)).contains("truncated"));
        // Corrupt header.
        let mut corrupt = bytes.clone();
        corrupt[10] = b'#';
        std::fs::write(&pt, &corrupt).unwrap();
        let e = err_text(check_header(&pt, None));
        assert!(e.contains(&pt.display().to_string()) && e.contains("corrupt"), "{e}");

        // NaN and Inf: every bad tensor is named.
        let mut nan = good.clone();
        for (name, v) in [("transformer.pos_embed", f32::NAN), ("synthesizer.decoder.net_rgb.0.weight", f32::INFINITY)]
        {
            let i = nan.iter().position(|e| e.0 == name).unwrap();
            nan[i].3[8..12].copy_from_slice(&v.to_le_bytes());
        }
        let pn = d.join("nan.safetensors");
        write_st(&pn, Some(&cj), &nan, None);
        let e = err_text(load(ctx, &pn, &LoadOptions::default()));
        assert!(e.contains(&pn.display().to_string()), "{e}");
        assert!(e.contains("`transformer.pos_embed`: 1 NaN, 0 Inf (first at flat index 2)"), "{e}");
        assert!(e.contains("`synthesizer.decoder.net_rgb.0.weight`: 0 NaN, 1 Inf"), "{e}");
        // f32 values that overflow f16 are caught when loading as F16.
        let mut big = good.clone();
        let i = big.iter().position(|e| e.0 == "transformer.pos_embed").unwrap();
        big[i].3[0..4].copy_from_slice(&1e6f32.to_le_bytes());
        let pb = d.join("big.safetensors");
        write_st(&pb, Some(&cj), &big, None);
        load(ctx, &pb, &LoadOptions::default()).unwrap();
        let e = err_text(load(ctx, &pb, &LoadOptions { dtype: LoadDtype::F16, config: None }));
        assert!(e.contains("`transformer.pos_embed`: 0 NaN, 1 Inf after conversion to F16"), "{e}");

        // No config in the file: needs an explicit one, which must agree when both exist.
        let pc = d.join("noconfig.safetensors");
        write_st(&pc, None, &good, None);
        let e = err_text(load(ctx, &pc, &LoadOptions::default()));
        assert!(e.contains(&pc.display().to_string()) && e.contains("--config official"), "{e}");
        load(ctx, &pc, &LoadOptions { config: Some(c.clone()), ..Default::default() }).unwrap();
        let e = err_text(load(ctx, &pg, &LoadOptions { config: Some(Config::small()), ..Default::default() }));
        assert!(e.contains("`tiny`") && e.contains("`small`"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    });
}

#[test]
fn loader_strips_the_official_prefix_and_reads_bf16() {
    gpu_test(|ctx| {
        let d = tmp_dir("prefix");
        let c = Config::tiny();
        // BF16 values: the top 16 bits of f32 values (exactly representable).
        let mut entries: Vec<(String, &str, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut want = std::collections::BTreeMap::new();
        for (n, s, r) in init::rules(&c).unwrap() {
            let v: Vec<f32> = init::sample(r, s.iter().product(), 9, &n)
                .into_iter()
                .map(|x| f32::from_bits(x.to_bits() & 0xFFFF_0000))
                .collect();
            let bytes = v.iter().flat_map(|x| ((x.to_bits() >> 16) as u16).to_le_bytes()).collect();
            entries.push((format!("{}{n}", dimer::model::safetensors::OFFICIAL_PREFIX), "BF16", s, bytes));
            want.insert(n, v);
        }
        entries.push(("lpips.net.slice1.0.weight".into(), "F32", vec![2], f32_bytes(&[1.0, 2.0])));
        entries.push(("encoder.stray".into(), "F32", vec![1], f32_bytes(&[1.0])));
        let p = d.join("official-like.safetensors");
        write_st(&p, None, &entries, None);
        let h = check_header(&p, Some(&c)).unwrap();
        let mut ignored = h.ignored.clone();
        ignored.sort();
        assert_eq!(ignored, vec!["encoder.stray".to_string(), "lpips.net.slice1.0.weight".to_string()]);
        let w = load(ctx, &p, &LoadOptions { config: Some(c.clone()), ..Default::default() }).unwrap();
        for (n, v) in &want {
            let t = w.get(n).unwrap();
            assert_eq!(t.dtype(), dimer::DType::F32, "bf16 -> f32");
            assert_eq!(&t.to_vec_f32().unwrap(), v, "`{n}`");
        }
        let w16 = load(ctx, &p, &LoadOptions { config: Some(c.clone()), dtype: LoadDtype::F16 }).unwrap();
        assert_eq!(w16.get("transformer.pos_embed").unwrap().dtype(), dimer::DType::F16);
        std::fs::remove_dir_all(&d).ok();
    });
}

#[test]
fn header_check_against_the_official_key_list() {
    // An official-shaped F32 file (1.5 GB of declared data) as a sparse file: check_header reads
    // only the header, so this costs a few hundred kB of disk.
    let d = tmp_dir("official");
    let o = Config::official();
    let keys = expected_keys(&o);
    let mk = |ks: &[(String, Vec<usize>)]| -> Vec<(String, &'static str, Vec<usize>, Vec<u8>)> {
        ks.iter().map(|(n, s)| (format!("lrm_generator.{n}"), "F32", s.clone(), Vec::new())).collect()
    };
    let p = d.join("official.safetensors");
    write_st(&p, None, &mk(&keys), Some(4));
    let n = {
        let mut f = std::fs::File::open(&p).unwrap();
        let mut n = [0u8; 8];
        std::io::Read::read_exact(&mut f, &mut n).unwrap();
        u64::from_le_bytes(n)
    };
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 8 + n + 378_524_950 * 4);
    let e = err_text(check_header(&p, None));
    assert!(e.contains("--config official"), "{e}");
    let h = check_header(&p, Some(&o)).unwrap();
    assert_eq!(h.entries.len(), 511);
    assert!(!h.config_from_file);
    assert_eq!(h.entries.iter().map(|e| e.shape.iter().product::<usize>()).sum::<usize>(), 378_524_950);

    let mut ks = keys.clone();
    ks.retain(|(n, _)| n != "transformer.layers.7.self_attn.in_proj_weight");
    let i = ks.iter().position(|(n, _)| n == "encoder.model.embeddings.position_embeddings").unwrap();
    ks[i].1 = vec![1, 1025, 768];
    ks.push(("transformer.layers.16.norm1.weight".into(), vec![1024]));
    let pb = d.join("official-bad.safetensors");
    write_st(&pb, None, &mk(&ks), Some(4));
    let e = err_text(check_header(&pb, Some(&o)));
    for want in [
        "3 problems",
        "missing `transformer.layers.7.self_attn.in_proj_weight` [3072, 1024]",
        "`encoder.model.embeddings.position_embeddings` has shape [1, 1025, 768], expected [1, 197, 768]",
        "unexpected `transformer.layers.16.norm1.weight`",
    ] {
        assert!(e.contains(want), "error lacks {want:?}:\n{e}");
    }
    // A tiny file is not an official one.
    let pt = d.join("tiny.safetensors");
    init::write_init(&pt, &Config::tiny(), 0, FileDtype::F16).unwrap();
    let e = err_text(check_header(&pt, Some(&o)));
    assert!(e.contains("differs"), "{e}");
    std::fs::remove_dir_all(&d).ok();
}

/// `python3 <script> args`, or None (with the reason printed) when numpy/safetensors are missing.
fn python(script: &str, args: &[&std::ffi::OsStr]) -> Option<std::process::Output> {
    if let Err(why) = python_with("numpy, safetensors") {
        eprintln!("SKIP: python3 with numpy and safetensors is not available ({why}; run tools/setup.sh)");
        return None;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    Some(Command::new("python3").arg(root.join("tools").join(script)).args(args).output().expect("python3"))
}

#[test]
fn reference_script_self_checks() {
    let Some(o) = python("test_reference_dimer.py", &[]) else { return };
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "tools/test_reference_dimer.py failed:\n{text}");
    assert!(text.contains("all reference checks passed"), "{text}");
}

#[test]
fn python_tools_read_rust_weight_files() {
    gpu_test(|ctx| {
        let d = tmp_dir("python");
        let c = Config::tiny();
        let w = d.join("w.safetensors");
        init::write_init(&w, &c, 21, FileDtype::F32).unwrap();
        // convert_checkpoint.py on a (Rust-written) safetensors input; the result loads in Rust
        // with the config from the Python-written metadata.
        let cfg = d.join("tiny.json");
        std::fs::write(&cfg, serde_json::to_string(&c).unwrap()).unwrap();
        let out = d.join("conv.safetensors");
        let Some(o) = python(
            "convert_checkpoint.py",
            &[w.as_os_str(), out.as_os_str(), "--config-json".as_ref(), cfg.as_os_str()],
        ) else {
            return;
        };
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let a = load(ctx, &w, &LoadOptions::default()).unwrap();
        let b = load(ctx, &out, &LoadOptions::default()).unwrap();
        assert_eq!(b.config, c);
        assert_eq!(values(&a), values(&b));

        // The converter's default config is exactly `Config::official()`.
        let o = Command::new("python3")
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools"))
            .args(["-c", "import json, convert_checkpoint as c; print(json.dumps(c.OFFICIAL))"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let official: Config = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(official, Config::official());

        // The reference runs on the Rust-written file (config from its metadata).
        let k = 2;
        let mut rng = common::Rng::new(5);
        let npy = |name: &str, shape: &[usize], v: Vec<f32>| -> PathBuf {
            let p = d.join(name);
            let mut h = format!(
                "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}), }}",
                shape.iter().map(|s| format!("{s},")).collect::<String>()
            );
            while (10 + h.len() + 1) % 64 != 0 {
                h.push(' ');
            }
            h.push('\n');
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
            bytes.extend_from_slice(h.as_bytes());
            bytes.extend_from_slice(&f32_bytes(&v));
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let r = c.input_res;
        let images = npy("images.npy", &[k, r, r, 3], rng.vec_uniform(k * r * r * 3, 0.0, 1.0));
        let cams = npy("cameras.npy", &[k, 16], rng.vec_uniform(k * 16, -1.0, 1.0));
        let pts = npy("points.npy", &[10, 3], rng.vec_uniform(30, -1.0, 1.0));
        let outz = d.join("ref.npz");
        let args: Vec<&std::ffi::OsStr> = vec![
            "--weights".as_ref(),
            w.as_os_str(),
            "--images".as_ref(),
            images.as_os_str(),
            "--cameras".as_ref(),
            cams.as_os_str(),
            "--points".as_ref(),
            pts.as_os_str(),
            "--out".as_ref(),
            outz.as_os_str(),
        ];
        let o = python("reference_dimer.py", &args).unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let check = format!(
            "import numpy as np; z = np.load({:?}); \
             assert z['tokens'].shape == ({}, {}), z['tokens'].shape; \
             assert z['planes'].shape == (3, {}, {}, {}), z['planes'].shape; \
             assert z['sdf'].shape == (10,) and z['rgb'].shape == (10, 3) and z['material'].shape == (10, 2); \
             assert all(np.isfinite(z[k]).all() for k in z.files); print('ok')",
            outz.display().to_string(),
            k * c.tokens_per_view(),
            c.enc_dim,
            c.triplane_dim,
            c.plane_res(),
            c.plane_res()
        );
        let o = Command::new("python3").args(["-c", &check]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::remove_dir_all(&d).ok();
    });
}
