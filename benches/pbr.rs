//! Split-sum PBR benchmark: the preprocessing of one 1k environment map (cube 512², box mips,
//! GGX prefilter, irradiance), the BRDF table, and the light-map pass (diffuse, specular and
//! shaded) of 6 views (zero123++) at 512² on a unit-sphere G-buffer, forward and forward +
//! backward; then the numpy reference (tools/pbr_ref.py, brute force without culling) beside
//! ours on a reduced cube for the ratio.
//!
//! `cargo bench --bench pbr` (env: DIMER_BENCH_ENV=path.hdr, DIMER_BENCH_RES=n (view side),
//! DIMER_BENCH_CUBE=n (cube side), DIMER_BENCH_PROFILE=1).

mod common;

use common::{best_of, cpu_seconds};
use dimer::io::Image;
use dimer::ops::layout::concat;
use dimer::render::camera::ViewSet;
use dimer::render::pbr::{brdf_lut, load_equirect, shade, EnvMap, EnvOptions, GBuffer, Material, ShadeOptions};
use dimer::{Context, ContextOptions, Tape, Tensor};
use std::time::Instant;

/// Box-downsamples an equirect by an integer factor.
fn downsample(img: &Image, k: usize) -> Image {
    let (w, h) = (img.width / k, img.height / k);
    let mut data = vec![0f32; w * h * 3];
    for y in 0..h * k {
        for x in 0..w * k {
            for c in 0..3 {
                data[((y / k) * w + x / k) * 3 + c] += img.at(x, y, c) / (k * k) as f32;
            }
        }
    }
    Image::new(w, h, 3, data).unwrap()
}

/// A G-buffer of the unit sphere seen from `cam`: normals, hit points, mask, each [res, res, ·].
fn sphere_view(cam: &dimer::render::camera::Camera, res: u32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = (res * res) as usize;
    let (mut nrm, mut pos, mut mask) = (vec![0f32; 3 * n], vec![0f32; 3 * n], vec![0f32; n]);
    for py in 0..res {
        for px in 0..res {
            let (o, d) = cam.ray(px as f32, py as f32, res);
            let b = o.dot(d);
            let disc = b * b - (o.length_squared() - 1.0);
            let i = (py * res + px) as usize;
            if disc > 0.0 {
                let p = o + d * (-b - disc.sqrt());
                nrm[3 * i..3 * i + 3].copy_from_slice(&p.to_array());
                pos[3 * i..3 * i + 3].copy_from_slice(&p.to_array());
                mask[i] = 1.0;
            }
        }
    }
    (nrm, pos, mask)
}

fn main() -> dimer::Result<()> {
    let env_u32 = |k: &str, d: u32| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let res = env_u32("DIMER_BENCH_RES", 512);
    let cube = env_u32("DIMER_BENCH_CUBE", 512);
    let path = std::env::var("DIMER_BENCH_ENV").unwrap_or_else(|_| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/envmaps/studio_small_03_1k.hdr").into()
    });
    let img = match load_equirect(&path) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("skipping the pbr bench: {e}");
            return Ok(());
        }
    };
    let profile = std::env::var("DIMER_BENCH_PROFILE").is_ok_and(|v| v == "1");
    let ctx = Context::with_options(ContextOptions { profile, ..Default::default() })?;
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("pbr bench on {} ({threads} CPU threads)", ctx.info().name);

    // Env preprocessing (the first run includes pipeline creation; report the second).
    let opts = EnvOptions { res: cube, ..Default::default() };
    let mut env = None;
    let mut times = Vec::new();
    for _ in 0..2 {
        let (t0, c0) = (Instant::now(), cpu_seconds());
        let e = EnvMap::from_equirect(&ctx, &img, &opts)?;
        ctx.sync()?;
        times.push((t0.elapsed().as_secs_f64(), cpu_seconds() - c0));
        env = Some(e);
    }
    let env = env.unwrap();
    println!(
        "envmap: {}×{} equirect → cube {cube}² ({} levels, r = {:?}) + irradiance {}²: {:.2} s (first run {:.2} s; CPU {:.1} s)",
        img.width,
        img.height,
        env.specular.len(),
        env.roughness,
        env.diffuse.dims()[1],
        times[1].0,
        times[0].0,
        times[1].1
    );
    let t_lut = {
        brdf_lut(&ctx)?.to_vec_f32()?;
        best_of(2, || {
            brdf_lut(&ctx).unwrap().to_vec_f32().unwrap();
        })
    };
    println!(
        "brdf_lut: 256² × {} samples: {:.2} s ({:.0} M samples/s)",
        dimer::render::pbr::lut::LUT_SAMPLES,
        t_lut,
        65536.0 * dimer::render::pbr::lut::LUT_SAMPLES as f64 / t_lut / 1e6
    );

    // Light maps: 6 views.
    let lut = brdf_lut(&ctx)?;
    let cams = ViewSet::Zero123pp.cameras();
    let r = res as usize;
    let views: Vec<_> = cams
        .iter()
        .map(|c| {
            let (n, p, m) = sphere_view(c, res);
            let t = |d: &[f32], s: Vec<usize>| Tensor::from_f32(&ctx, d, s).unwrap();
            (t(&n, vec![r, r, 3]), t(&p, vec![r, r, 3]), t(&m, vec![r, r]))
        })
        .collect();
    let mat = Material { metallic: 0.3, albedo: [0.8, 0.6, 0.4] };
    let run = |backward: bool| -> dimer::Result<()> {
        let tape = Tape::new();
        for (cam, (n, p, m)) in cams.iter().zip(&views) {
            let (n, p) = if backward { (tape.watch(n), tape.watch(p)) } else { (n.clone(), p.clone()) };
            let mut o = ShadeOptions::new(0.5);
            o.shaded = Some((mat, &lut));
            o.check_inputs = false;
            let lm = shade(&env, &GBuffer { normals: &n, positions: &p, mask: m, camera: cam }, &o)?;
            if backward {
                let all = concat(&[&lm.diffuse, &lm.specular, lm.shaded.as_ref().unwrap()], 2)?;
                let seed = Tensor::full(&ctx, all.shape().clone(), 1.0)?;
                let g = tape.backward_with(&all, &seed)?;
                g.get(&n).unwrap().to_vec_f32()?;
            } else {
                lm.shaded.unwrap().to_vec_f32()?;
            }
        }
        Ok(())
    };
    run(true)?;
    let (c0, t_fwd) = (cpu_seconds(), best_of(3, || run(false).unwrap()));
    let cpu_fwd = (cpu_seconds() - c0) / 3.0;
    let t_bwd = best_of(3, || run(true).unwrap());
    let mpix = 6.0 * (r * r) as f64 / 1e6;
    println!(
        "light maps: 6 views at {res}², diffuse + specular + shaded: forward {:.1} ms/view ({:.1} Mpix/s, CPU {:.2} s for 6), forward + backward {:.1} ms/view ({:.1} Mpix/s) (best of 3, incl. read-back)",
        t_fwd * 1e3 / 6.0,
        mpix / t_fwd,
        cpu_fwd,
        t_bwd * 1e3 / 6.0,
        mpix / t_bwd
    );

    // The numpy reference beside ours on a reduced cube.
    let small = EnvOptions { res: 32, min_res: 8, ..Default::default() };
    let eq = downsample(&img, (img.width / 256).max(1));
    let ours = best_of(3, || {
        EnvMap::from_equirect(&ctx, &eq, &small).unwrap();
        ctx.sync().unwrap();
    });
    let dir = std::env::temp_dir().join(format!("dimer-bench-pbr-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| dimer::Error::io(&dir, e))?;
    std::fs::write(dir.join("equirect.f32"), bytemuck::cast_slice(&eq.data)).map_err(|e| dimer::Error::io(&dir, e))?;
    let params = serde_json::json!({"eq_w": eq.width, "eq_h": eq.height, "res": small.res, "min_res": small.min_res, "cutoff": small.cutoff, "max_cone_texels": small.max_cone_texels});
    std::fs::write(dir.join("params.json"), params.to_string()).map_err(|e| dimer::Error::io(&dir, e))?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/pbr_ref.py");
    match std::process::Command::new("python3").arg(script).arg(&dir).arg("--bench").output() {
        Ok(o) if o.status.success() => {
            let line = String::from_utf8_lossy(&o.stdout);
            let secs: Option<f64> = line.split_whitespace().rev().nth(1).and_then(|s| s.parse().ok());
            match secs {
                Some(s) => println!(
                    "envmap at cube {}² ({}×{} equirect): ours {:.3} s, numpy reference {s:.3} s (brute force, no culling): ×{:.1}",
                    small.res,
                    eq.width,
                    eq.height,
                    ours,
                    s / ours
                ),
                None => println!("numpy reference: unexpected output {line:?}"),
            }
        }
        Ok(o) => {
            println!("numpy reference failed: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""))
        }
        Err(e) => println!("numpy reference not run: python3: {e}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
    if let Some(r) = ctx.profile_report() {
        println!("{r}");
    }
    Ok(())
}
