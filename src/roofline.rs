//! The device's measured limits (`glsl/roofline.comp`): register-only FMA throughput (f32, f16),
//! streaming read bandwidth by load width and write bandwidth, uniform / scattered / subgroup
//! broadcast / shared-memory / private-array access rates, dispatch and barrier overhead.
//!
//! `dimer info --bench` and `cargo bench --bench roofline` print them; `measure` caches the result
//! per device in the user cache folder (`roofline-<device>.json`), and the `DIMER_PROFILE=1` table
//! reads that file to give each kernel's GFLOP/s and GB/s as a fraction of these peaks.
//!
//! Every pass is first run at a small size and its output compared with the same computation on
//! the CPU, so a kernel the compiler emptied (or a driver that skipped it) is an error, not a
//! fantastic number. Times are the best of three wall-clock measurements of `reps` back-to-back
//! dispatches around `ctx.sync()`, `reps` doubled until one measurement takes ≥ 40 ms.

use crate::gpu::{push_block, Args, Shader, WINDOW_FLOATS};
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Instant;

push_block! {
    /// Mirrors `Push` in glsl/roofline.comp (checked at launch).
    struct Push { src: u64, dst: u64, n: u32, iters: u32, total: u32, a: f32, b: f32, _pad: u32 }
}

const WG: u32 = 64;
const A: f32 = 0.5;
const B: f32 = 0.25;

/// One measured limit: what it is, the rate and its unit.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Rate {
    pub name: String,
    pub value: f64,
    pub unit: String,
}

/// The measured limits of one device.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Roofline {
    pub device: String,
    pub driver: String,
    pub subgroup_size: u32,
    pub rates: Vec<Rate>,
}

impl Roofline {
    /// The rate called `name`, if measured.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.rates.iter().find(|r| r.name == name).map(|r| r.value)
    }

    /// Peak f32 arithmetic, GFLOP/s (the register-only FMA pass).
    pub fn peak_gflops(&self) -> f64 {
        self.get("fma f32").unwrap_or(0.0)
    }

    /// Peak streaming bandwidth, GB/s: the best of the read widths and the write pass.
    pub fn peak_gbps(&self) -> f64 {
        self.rates
            .iter()
            .filter(|r| r.unit == "GB/s" && !r.name.starts_with("shared"))
            .map(|r| r.value)
            .fold(0.0, f64::max)
    }

    /// A printable table.
    pub fn report(&self) -> String {
        let mut s = format!("roofline of {} ({}), subgroup {}\n", self.device, self.driver, self.subgroup_size);
        for r in &self.rates {
            s += &format!("  {:<34} {:>10.3} {}\n", r.name, r.value, r.unit);
        }
        s += &format!(
            "  ridge point: {:.2} flop/byte (peak {:.2} GFLOP/s over {:.2} GB/s)\n",
            self.peak_gflops() / self.peak_gbps().max(1e-9),
            self.peak_gflops(),
            self.peak_gbps()
        );
        s
    }

    /// Where `measure` caches this device's roofline (`None` without a cache folder).
    pub fn cache_path(device: &str) -> Option<PathBuf> {
        let name: String = device.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
        crate::io::fs::cache_dir().map(|d| d.join(format!("roofline-{name}.json")))
    }

    /// The cached roofline of `device`, if `measure` wrote one (a corrupt file reads as none).
    pub fn cached(device: &str) -> Option<Roofline> {
        let text = std::fs::read_to_string(Self::cache_path(device)?).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Writes the cache file (atomically).
    pub fn save(&self) -> Result<Option<PathBuf>> {
        let Some(path) = Self::cache_path(&self.device) else { return Ok(None) };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.to_path_buf(), source: e })?;
        }
        let text = serde_json::to_string_pretty(self).expect("roofline serialises");
        crate::io::fs::write_file(&path, text.as_bytes())?;
        Ok(Some(path))
    }
}

/// The passes of glsl/roofline.comp.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pass {
    FmaF32,
    FmaF16,
    Read1,
    Read2,
    Read4,
    Read4U64,
    Write4,
    Uniform,
    Uniform4,
    Gather,
    Broadcast,
    BroadcastUnrolled,
    Shared,
    Local,
    Window,
    WindowSame,
    Texel,
    TexelSame,
}

impl Pass {
    pub const ALL: [Pass; 18] = [
        Pass::FmaF32,
        Pass::FmaF16,
        Pass::Read1,
        Pass::Read2,
        Pass::Read4,
        Pass::Read4U64,
        Pass::Write4,
        Pass::Uniform,
        Pass::Uniform4,
        Pass::Gather,
        Pass::Broadcast,
        Pass::BroadcastUnrolled,
        Pass::Shared,
        Pass::Local,
        Pass::Window,
        Pass::WindowSame,
        Pass::Texel,
        Pass::TexelSame,
    ];

    fn shader(self) -> Shader {
        match self {
            Pass::FmaF32 => Shader::RoofFma,
            Pass::FmaF16 => Shader::RoofFmaF16,
            Pass::Read1 => Shader::RoofRead1,
            Pass::Read2 => Shader::RoofRead2,
            Pass::Read4 => Shader::RoofRead4,
            Pass::Read4U64 => Shader::RoofRead4U64,
            Pass::Write4 => Shader::RoofWrite4,
            Pass::Uniform => Shader::RoofUniform,
            Pass::Uniform4 => Shader::RoofUniform4,
            Pass::Gather => Shader::RoofGather,
            Pass::Broadcast => Shader::RoofBroadcast,
            Pass::BroadcastUnrolled => Shader::RoofBroadcastUnrolled,
            Pass::Shared => Shader::RoofShared,
            Pass::Local => Shader::RoofLocal,
            Pass::Window => Shader::RoofWindow,
            Pass::WindowSame => Shader::RoofWindowSame,
            Pass::Texel => Shader::RoofTexel,
            Pass::TexelSame => Shader::RoofTexelSame,
        }
    }

    /// Name and unit of the rate this pass measures.
    pub fn label(self) -> (&'static str, &'static str) {
        match self {
            Pass::FmaF32 => ("fma f32", "GFLOP/s"),
            Pass::FmaF16 => ("fma f16", "GFLOP/s"),
            Pass::Read1 => ("read 4-byte loads", "GB/s"),
            Pass::Read2 => ("read 8-byte loads (vec2)", "GB/s"),
            Pass::Read4 => ("read 16-byte loads (vec4)", "GB/s"),
            Pass::Read4U64 => ("read vec4 as 2 x u64", "GB/s"),
            Pass::Write4 => ("write 16-byte stores", "GB/s"),
            Pass::Uniform => ("uniform-address loads", "G lane-values/s"),
            Pass::Uniform4 => ("uniform-address vec4 loads", "G lane-values/s"),
            Pass::Gather => ("scattered 4-byte loads", "G loads/s"),
            Pass::Broadcast => ("subgroup broadcasts, run-time lane", "G lane-values/s"),
            Pass::BroadcastUnrolled => ("subgroup broadcasts, constant lane", "G lane-values/s"),
            Pass::Shared => ("shared-memory reads", "GB/s"),
            Pass::Local => ("private array, run-time index", "G loads/s"),
            Pass::Window => ("uniform window, 4-byte loads", "GB/s"),
            Pass::WindowSame => ("uniform window, same address", "G lane-values/s"),
            Pass::Texel => ("texel buffer, 16-byte fetches", "GB/s"),
            Pass::TexelSame => ("texel buffer, same texel", "G lane-values/s"),
        }
    }

    /// Floats per load (read passes), else 1.
    fn width(self) -> u32 {
        match self {
            Pass::Read2 => 2,
            Pass::Read4 | Pass::Read4U64 | Pass::Write4 => 4,
            _ => 1,
        }
    }

    fn is_stream(self) -> bool {
        matches!(self, Pass::Read1 | Pass::Read2 | Pass::Read4 | Pass::Read4U64 | Pass::Write4)
    }
}

/// One sizing of a pass: `total` invocations, `iters` steps each.
#[derive(Clone, Copy, Debug)]
pub struct Size {
    pub total: u32,
    pub iters: u32,
}

/// The buffers and push block of one pass at one size.
struct Setup {
    src: Tensor,
    dst: Tensor,
    src_host: Vec<f32>,
    push_n: u32,
}

fn setup(ctx: &Context, pass: Pass, size: Size) -> Result<Setup> {
    let t = size.total as usize;
    let n = match pass {
        p if p.is_stream() => t * size.iters as usize * p.width() as usize,
        Pass::Uniform => size.iters as usize,
        Pass::Uniform4 => 4 * size.iters as usize,
        Pass::Gather => 1 << 20,
        Pass::Broadcast | Pass::BroadcastUnrolled => t,
        Pass::Shared | Pass::Local => 1 << 16,
        Pass::Window | Pass::WindowSame | Pass::Texel | Pass::TexelSame => WINDOW_FLOATS,
        _ => 1,
    };
    // Small integers: every sum the passes form is exact in f32.
    let src_host: Vec<f32> = if pass == Pass::Write4 { vec![0.0] } else { (0..n).map(|j| (j % 7) as f32).collect() };
    let src = Tensor::from_f32(ctx, &src_host, src_host.len())?;
    let dst_len = if pass == Pass::Write4 { n } else { t };
    let dst = Tensor::empty(ctx, dst_len, DType::F32)?;
    Ok(Setup { src, dst, src_host, push_n: n as u32 })
}

fn launch(ctx: &Context, pass: Pass, size: Size, s: &Setup) -> Result<()> {
    let mut g = Args::new();
    if matches!(pass, Pass::Window | Pass::WindowSame) {
        g.uniform(&s.src, 0, WINDOW_FLOATS as u64 * 4);
    }
    if matches!(pass, Pass::Texel | Pass::TexelSame) {
        g.texel(&s.src)?;
    }
    let push = Push {
        src: g.read(&s.src),
        dst: g.write(&s.dst),
        n: s.push_n,
        iters: size.iters,
        total: size.total,
        a: A,
        b: B,
        ..Default::default()
    };
    let groups = size.total / WG;
    let spec = [WG, ctx.caps().subgroup_size];
    ctx.launch(
        pass.shader(),
        &push,
        g.spec(&spec).flops(work(pass, size, ctx.caps().subgroup_size) as u64),
        [groups, 1, 1],
    )?;
    Ok(())
}

/// The pass's work in the unit of its rate (flop, byte or load).
fn work(pass: Pass, size: Size, subgroup: u32) -> f64 {
    let steps = size.total as f64 * size.iters as f64;
    match pass {
        Pass::FmaF32 | Pass::FmaF16 => steps * 64.0,
        p if p.is_stream() => steps * 4.0 * p.width() as f64,
        Pass::Shared | Pass::Window => steps * 4.0,
        Pass::Uniform4 | Pass::TexelSame => steps * 4.0,
        Pass::Texel => steps * 16.0,
        Pass::BroadcastUnrolled => steps * subgroup as f64,
        _ => steps,
    }
}

/// The values the pass must write, computed on the CPU.
fn expected(pass: Pass, size: Size, src: &[f32], subgroup: u32) -> Vec<f32> {
    let t = size.total as usize;
    let it = size.iters as usize;
    let n = src.len();
    (0..t)
        .map(|i| match pass {
            Pass::FmaF32 | Pass::FmaF16 => {
                let base = (i % 64) as f32 / 64.0;
                let mut x = [0f32; 8];
                for (c, v) in x.iter_mut().enumerate() {
                    *v = base + 0.125 * c as f32;
                }
                for _ in 0..it {
                    for v in x.iter_mut() {
                        *v = *v * A + B;
                    }
                }
                4.0 * x.iter().sum::<f32>()
            }
            p if p.is_stream() => {
                let w = p.width() as usize;
                (0..it).map(|k| (0..w).map(|c| src[(i + k * t) * w + c]).sum::<f32>()).sum()
            }
            Pass::Uniform => src[..it].iter().sum::<f32>() + i as f32,
            Pass::Uniform4 => {
                let c = |o: usize| (0..it).map(|k| src[4 * k + o]).sum::<f32>();
                (c(0) + c(1)) + (c(2) + c(3)) + i as f32
            }
            Pass::Gather => {
                let h = (i as u32).wrapping_mul(2654435761);
                (0..it as u32).map(|k| src[(h.wrapping_add(k.wrapping_mul(40503)) as usize) & (n - 1)]).sum()
            }
            Pass::Broadcast => {
                let sg = subgroup as usize;
                let base = i - i % sg;
                (0..it).map(|k| src[base + k % sg] * (k + 1) as f32).sum()
            }
            Pass::BroadcastUnrolled => {
                let sg = subgroup as usize;
                let base = i - i % sg;
                (0..it).map(|k| (0..sg).map(|t| src[base + t] * (k * sg + t + 1) as f32).sum::<f32>()).sum()
            }
            Pass::Shared => {
                let lid = i % WG as usize;
                let group = i / WG as usize;
                (0..it).map(|k| src[(group * 1024 + ((lid * 5 + k) & 1023)) % n]).sum()
            }
            Pass::Local => (0..it).map(|k| src[(i * 32 + ((i + 7 * k) & 31)) % n]).sum(),
            Pass::Window => (0..it).map(|k| src[(i + k * t) & (WINDOW_FLOATS - 1)]).sum(),
            Pass::WindowSame => (0..it).map(|k| src[k & (WINDOW_FLOATS - 1)]).sum::<f32>() + i as f32,
            Pass::Texel | Pass::TexelSame => {
                let texels = WINDOW_FLOATS / 4;
                let at = |k: usize| if pass == Pass::Texel { (i + k * t) & (texels - 1) } else { k & (texels - 1) };
                let c = |o: usize| (0..it).map(|k| src[4 * at(k) + o]).sum::<f32>();
                (c(0) + c(1)) + (c(2) + c(3)) + if pass == Pass::TexelSame { i as f32 } else { 0.0 }
            }
            _ => unreachable!(),
        })
        .collect()
}

/// Whether this device can run `pass`.
pub fn supported(ctx: &Context, pass: Pass) -> bool {
    match pass {
        Pass::FmaF16 => ctx.caps().shader_float16,
        Pass::Window | Pass::WindowSame | Pass::Texel | Pass::TexelSame => ctx.caps().uniform_slots > 0,
        _ => true,
    }
}

/// Runs `pass` once at `size` and compares its output with the CPU; an error names the pass and
/// the first wrong value.
pub fn check(ctx: &Context, pass: Pass, size: Size) -> Result<()> {
    let s = setup(ctx, pass, size)?;
    launch(ctx, pass, size, &s)?;
    let got = s.dst.to_vec_f32()?;
    let bad = |i: usize, g: f32, w: f32| Error::Invalid {
        op: "roofline",
        msg: format!("pass {:?} (glsl/roofline.comp) wrote {g} at {i}, the CPU computes {w}", pass),
    };
    if pass == Pass::Write4 {
        for (j, &g) in got.iter().enumerate() {
            let w = (j / 4) as f32;
            if g != w {
                return Err(bad(j, g, w));
            }
        }
        return Ok(());
    }
    let want = expected(pass, size, &s.src_host, ctx.caps().subgroup_size);
    let tol = match pass {
        Pass::FmaF32 => 1e-5,
        Pass::FmaF16 => 2e-2,
        _ => 0.0,
    };
    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
        let close = (g - w).abs() <= tol * w.abs().max(1.0); // false for NaN too
        if !close {
            return Err(bad(i, g, w));
        }
    }
    Ok(())
}

/// The check sizes: small enough for a test, large enough to cover several work groups and
/// subgroups.
pub fn check_size(pass: Pass) -> Size {
    match pass {
        Pass::FmaF32 | Pass::FmaF16 => Size { total: 256, iters: 37 },
        Pass::Broadcast => Size { total: 256, iters: 45 },
        Pass::BroadcastUnrolled => Size { total: 256, iters: 5 },
        _ => Size { total: 512, iters: 19 },
    }
}

/// Seconds per dispatch of `pass` at `size`: the best of three timings of `reps` dispatches,
/// `reps` doubled until one timing takes ≥ `min_s`.
pub fn time(ctx: &Context, pass: Pass, size: Size, min_s: f64) -> Result<f64> {
    let s = setup(ctx, pass, size)?;
    launch(ctx, pass, size, &s)?; // warm-up (pipeline creation)
    ctx.sync()?;
    let mut reps = 1usize;
    loop {
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t0 = Instant::now();
            for _ in 0..reps {
                launch(ctx, pass, size, &s)?;
            }
            ctx.sync()?;
            best = best.min(t0.elapsed().as_secs_f64());
            if best < min_s / 4.0 {
                break; // far too short: grow first
            }
        }
        if best >= min_s || reps >= 1 << 14 {
            return Ok(best / reps as f64);
        }
        reps *= 2;
    }
}

/// The timing size of each pass on this device: CPUs (lavapipe) get fewer invocations.
fn timing_size(ctx: &Context, pass: Pass) -> Size {
    let cpu = ctx.info().kind == "CPU";
    let total = if cpu { 1 << 13 } else { 1 << 20 };
    let iters = match pass {
        Pass::FmaF32 | Pass::FmaF16 => 1024,
        Pass::BroadcastUnrolled => 1024 / ctx.caps().subgroup_size.max(1),
        // 64 MiB streamed on a CPU, 512 MiB on a GPU.
        p if p.is_stream() => ((if cpu { 64u64 } else { 512 } << 20) / (total as u64 * 4 * p.width() as u64)) as u32,
        _ => 1024,
    };
    Size { total, iters }
}

/// Seconds per empty dispatch (`barrier` false: each writes its own buffer, so none waits;
/// true: all write one buffer, so the tracker puts a barrier between every two).
pub fn dispatch_seconds(ctx: &Context, barrier: bool, count: usize) -> Result<f64> {
    let bufs: Vec<Tensor> = (0..if barrier { 1 } else { count })
        .map(|_| Tensor::empty(ctx, WG as usize, DType::F32))
        .collect::<Result<_>>()?;
    let run = || -> Result<f64> {
        let t0 = Instant::now();
        for k in 0..count {
            let mut g = Args::new();
            let dst = &bufs[k % bufs.len()];
            let push = Push { dst: g.write(dst), n: WG, ..Default::default() };
            ctx.launch(Shader::RoofEmpty, &push, g.spec(&[WG]), [1, 1, 1])?;
        }
        ctx.sync()?;
        Ok(t0.elapsed().as_secs_f64() / count as f64)
    };
    run()?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        best = best.min(run()?);
    }
    let got = bufs[0].to_vec_f32()?;
    if got.iter().enumerate().any(|(i, &v)| v != i as f32) {
        return Err(Error::Invalid {
            op: "roofline",
            msg: "the empty pass (glsl/roofline.comp) wrote wrong values".into(),
        });
    }
    Ok(best)
}

/// Checks and times every pass this device supports; `progress` is told each pass's name.
pub fn measure(ctx: &Context, mut progress: impl FnMut(&str)) -> Result<Roofline> {
    let mut rates = Vec::new();
    for pass in Pass::ALL {
        if !supported(ctx, pass) {
            continue;
        }
        let (name, unit) = pass.label();
        progress(name);
        check(ctx, pass, check_size(pass))?;
        let size = timing_size(ctx, pass);
        let secs = time(ctx, pass, size, 0.04)?;
        rates.push(Rate {
            name: name.into(),
            value: work(pass, size, ctx.caps().subgroup_size) / secs / 1e9,
            unit: unit.into(),
        });
    }
    progress("dispatch");
    let d = dispatch_seconds(ctx, false, 256)?;
    rates.push(Rate { name: "dispatch, no barrier".into(), value: d * 1e6, unit: "µs".into() });
    let b = dispatch_seconds(ctx, true, 256)?;
    rates.push(Rate { name: "dispatch + barrier".into(), value: b * 1e6, unit: "µs".into() });
    Ok(Roofline {
        device: ctx.info().name.clone(),
        driver: ctx.caps().driver.clone(),
        subgroup_size: ctx.caps().subgroup_size,
        rates,
    })
}
