//! Environment maps: equirectangular `.hdr` / `.exr` → cube level 0 → 2×2 box mips down to
//! `min_res` → GGX-prefiltered levels on PRM's roughness ladder → cosine irradiance from the
//! last box level (nvdiffrec's `EnvironmentLight.build_mips`, PRM's `light2map.py`). Every step
//! is a kernel of `glsl/pbr_env.comp`; the result is cached on disk (`EnvMap::load`).

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::io::image::Image;
use crate::seeded::Fnv1a;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use std::path::{Path, PathBuf};

/// Roughness of specular level 0 (PRM `light2map.py`: `MIN_ROUGHNESS`).
pub const MIN_ROUGHNESS: f32 = 0.04;
/// Roughness of the second-to-last specular level (`MAX_ROUGHNESS`); the last level is 1.0 too.
pub const MAX_ROUGHNESS: f32 = 1.0;

push_block! {
    /// Mirrors `Push` in glsl/pbr_env.comp (checked at launch).
    struct EnvPush { src: u64, dst: u64, n: u32, src_w: u32, src_h: u32, alpha2: f32, cos_cut: f32, _pad: u32 }
}

const WG: u32 = 64;

/// How an environment map is preprocessed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnvOptions {
    /// Side of cube level 0 (PRM: 512).
    pub res: u32,
    /// Side of the last box mip, which also gives the irradiance map (`LIGHT_MIN_RES`, 16).
    pub min_res: u32,
    /// Fraction of the uniform-θ cumulative GGX NDF kept by the cone cut (nvdiffrec: 0.99).
    pub cutoff: f64,
    /// Texel budget of one lobe: a level whose cone would cover more texels of its own box
    /// level (3·n²·(1 − cos cut)) sums over the first coarser box level within the budget
    /// (nvdiffrec always uses the own level; this bounds the cost of the mid roughnesses,
    /// whose lobes span ≥ 7 source texels at the default, docs/pbr.md).
    pub max_cone_texels: f64,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions { res: 512, min_res: 16, cutoff: 0.99, max_cone_texels: 4096.0 }
    }
}

impl EnvOptions {
    /// The level sides res, res/2, …, down to the first ≤ `min_res` (at least 3 levels, so
    /// that the roughness ladder has two ends and the r = 1 level).
    pub fn sizes(&self) -> Result<Vec<u32>> {
        const OP: &str = "EnvOptions";
        if self.res == 0
            || self.min_res == 0
            || !(self.cutoff > 0.0 && self.cutoff <= 1.0)
            || self.max_cone_texels.is_nan()
            || self.max_cone_texels < 1.0
        {
            return Err(Error::invalid(OP, format!("bad options {self:?}")));
        }
        let mut sizes = vec![self.res];
        while *sizes.last().unwrap() > self.min_res {
            let n = *sizes.last().unwrap();
            if n % 2 != 0 {
                return Err(Error::invalid(
                    OP,
                    format!("res {} does not halve down to min_res {}", self.res, self.min_res),
                ));
            }
            sizes.push(n / 2);
        }
        if sizes.len() < 3 {
            return Err(Error::invalid(
                OP,
                format!("res {} / min_res {} gives {} levels, need ≥ 3", self.res, self.min_res, sizes.len()),
            ));
        }
        Ok(sizes)
    }
}

/// The roughness each specular level is filtered with, for `levels` levels: MIN..MAX evenly over
/// levels 0..L−2, and 1.0 for the last (PRM: 0.04, 0.28, 0.52, 0.76, 1.0, 1.0).
pub fn roughness_ladder(levels: usize) -> Vec<f32> {
    (0..levels)
        .map(|k| {
            if k + 1 == levels {
                1.0
            } else {
                MIN_ROUGHNESS + k as f32 / (levels - 2) as f32 * (MAX_ROUGHNESS - MIN_ROUGHNESS)
            }
        })
        .collect()
}

/// nvdiffrec's cone cut (`__ndfBounds`): cos θ at the first of 1,000,000 uniform θ in [0, π/2]
/// where the running sum of D_GGX(α² = r⁴, cos θ) reaches `cutoff` of the total. (No sin θ
/// Jacobian, as the original: a heuristic, applied to N·L.)
pub fn cone_cut(roughness: f32, cutoff: f64) -> f64 {
    const S: usize = 1_000_000;
    let a2 = (roughness as f64).powi(4);
    let ndf = |c: f64| {
        let c = c.clamp(0.0, 1.0);
        let d = (c * a2 - c) * c + 1.0;
        a2 / (d * d * std::f64::consts::PI)
    };
    let theta = |k: usize| k as f64 * std::f64::consts::FRAC_PI_2 / (S - 1) as f64;
    let mut cum = Vec::with_capacity(S);
    let mut acc = 0.0;
    for k in 0..S {
        acc += ndf(theta(k).cos());
        cum.push(acc);
    }
    let target = acc * cutoff;
    let idx = cum.iter().position(|&v| v >= target).unwrap_or(S - 1);
    theta(idx).cos()
}

/// The box level whose texels the prefilter of level `k` sums over: the first `s ≥ k` with
/// 3·n_s²·(1 − cos_cut) ≤ `max_cone_texels`, else the last level.
pub fn source_level(sizes: &[u32], k: usize, cos_cut: f64, max_cone_texels: f64) -> usize {
    let mut s = k;
    while s + 1 < sizes.len() && 3.0 * (sizes[s] as f64).powi(2) * (1.0 - cos_cut) > max_cone_texels {
        s += 1;
    }
    s
}

/// A preprocessed environment: what split-sum shading reads (cheap to clone: the tensors are
/// shared). Cube tensors are
/// `[6, n, n, 3]` f32, OpenGL face order, in the env's (render, Y-up) frame (docs/pbr.md).
#[derive(Clone)]
pub struct EnvMap {
    /// GGX-prefiltered radiance, level k of side `res >> k`, filtered with `roughness[k]`.
    pub specular: Vec<Tensor>,
    /// Cosine-weighted irradiance / π, `[6, min, min, 3]` (from the last box level).
    pub diffuse: Tensor,
    /// The roughness of each specular level.
    pub roughness: Vec<f32>,
    pub options: EnvOptions,
}

impl EnvMap {
    /// Side of specular level `k`.
    pub fn level_size(&self, k: usize) -> u32 {
        self.specular[k].dims()[1] as u32
    }

    /// PRM's `get_mip(r)`, generalised to L levels and without the r = 1 NaN (docs/pbr.md):
    /// (clamp(r, MIN, MAX) − MIN)/(MAX − MIN)·(L − 2), so r = 1 selects level L − 2 (PRM: 4).
    pub fn mip_level(&self, roughness: f32) -> f32 {
        let l = self.specular.len();
        (roughness.clamp(MIN_ROUGHNESS, MAX_ROUGHNESS) - MIN_ROUGHNESS) / (MAX_ROUGHNESS - MIN_ROUGHNESS)
            * (l - 2) as f32
    }

    pub fn ctx(&self) -> &Context {
        self.diffuse.ctx()
    }

    /// Preprocesses an equirectangular image (linear RGB; 1 channel is grey; extra channels
    /// are ignored) on the GPU.
    pub fn from_equirect(ctx: &Context, img: &Image, opts: &EnvOptions) -> Result<EnvMap> {
        const OP: &str = "EnvMap::from_equirect";
        let sizes = opts.sizes()?;
        if img.width < 2 || img.height < 2 {
            return Err(Error::invalid(OP, format!("a {}×{} image is too small", img.width, img.height)));
        }
        let rgb = rgb_of(img);
        if let Some(i) = rgb.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(OP, format!("non-finite value at pixel {}", i / 3)));
        }
        let src = Tensor::from_f32(ctx, &rgb, vec![img.height, img.width, 3])?;
        let cube = |n: u32| Tensor::empty(ctx, vec![6, n as usize, n as usize, 3], DType::F32);
        let run = |shader: Shader, src: &Tensor, dst: &Tensor, n: u32, w: u32, h: u32, a2: f32, cc: f32| {
            let mut a = Args::new();
            let push = EnvPush {
                src: a.read(src),
                dst: a.write(dst),
                n,
                src_w: w,
                src_h: h,
                alpha2: a2,
                cos_cut: cc,
                _pad: 0,
            };
            ctx.launch(shader, &push, a.spec(&[WG]), grid_1d(6 * (n as u64) * (n as u64), WG))
        };
        let mut base = vec![cube(sizes[0])?];
        run(Shader::PbrLatlong, &src, &base[0], sizes[0], img.width as u32, img.height as u32, 0.0, 0.0)?;
        for &n in &sizes[1..] {
            let t = cube(n)?;
            run(Shader::PbrMip, base.last().unwrap(), &t, n, 0, 0, 0.0, 0.0)?;
            base.push(t);
        }
        let roughness = roughness_ladder(sizes.len());
        let mut specular = Vec::with_capacity(sizes.len());
        for (k, &n) in sizes.iter().enumerate() {
            let t = cube(n)?;
            let r = roughness[k];
            let cc = cone_cut(r, opts.cutoff);
            let s = source_level(&sizes, k, cc, opts.max_cone_texels);
            run(Shader::PbrPrefilter, &base[s], &t, n, sizes[s], 0, r.powi(4), cc as f32)?;
            specular.push(t);
        }
        let m = *sizes.last().unwrap();
        let diffuse = cube(m)?;
        run(Shader::PbrIrradiance, base.last().unwrap(), &diffuse, m, m, 0, 0.0, 0.0)?;
        Ok(EnvMap { specular, diffuse, roughness, options: *opts })
    }

    /// Loads and preprocesses `path` (`.hdr` or `.exr`), through the cache in
    /// `io::cache_dir()/envmaps` (none when no cache folder is known).
    pub fn load(ctx: &Context, path: impl AsRef<Path>, opts: &EnvOptions) -> Result<EnvMap> {
        let dir = crate::io::cache_dir().map(|d| d.join("envmaps"));
        Self::load_in(ctx, path, opts, dir.as_deref())
    }

    /// `load` with an explicit cache folder (`None`: no cache). The cache file is keyed by the
    /// source's content hash and the options; a corrupt or stale one is recomputed, and a
    /// cache that cannot be written is skipped, each with a warning on stderr.
    pub fn load_in(ctx: &Context, path: impl AsRef<Path>, opts: &EnvOptions, cache: Option<&Path>) -> Result<EnvMap> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let mut h = Fnv1a::default();
        h.update(&bytes);
        let hash = h.finish();
        let sizes = opts.sizes()?;
        let file = cache.map(|d| d.join(cache_name(path, hash, opts)));
        if let Some(f) = file.as_ref().filter(|f| f.exists()) {
            match read_cache(ctx, f, hash, opts, &sizes) {
                Ok(env) => return Ok(env),
                Err(e) => eprintln!("warning: ignoring the envmap cache file ({e}); recomputing"),
            }
        }
        let img = decode_equirect(&bytes, path)?;
        let env = Self::from_equirect(ctx, &img, opts).map_err(|e| match e {
            Error::Invalid { msg, .. } => Error::format(path, msg),
            e => e,
        })?;
        if let (Some(f), Some(dir)) = (file, cache) {
            // A cache that cannot be written costs time next run, not this result.
            let written =
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e)).and_then(|_| write_cache(&env, &f, hash));
            if let Err(e) = written {
                eprintln!("warning: could not write the envmap cache ({e})");
            }
        }
        Ok(env)
    }
}

/// Reads an equirectangular environment image: Radiance `.hdr` or OpenEXR `.exr` (R, G, B
/// channels by name; a single channel is grey), linear f32 RGB.
pub fn load_equirect(path: impl AsRef<Path>) -> Result<Image> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_equirect(&bytes, path)
}

fn decode_equirect(bytes: &[u8], path: &Path) -> Result<Image> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let img = match ext.as_str() {
        "hdr" => {
            let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Hdr)
                .map_err(|e| Error::format(path, format!("cannot decode the Radiance HDR image: {e}")))?;
            let (w, h) = (img.width() as usize, img.height() as usize);
            Image::new(w, h, 3, img.to_rgb32f().into_raw()).map_err(|e| Error::format(path, e.to_string()))?
        }
        "exr" => {
            let (img, names) = crate::io::image::load_exr(path)?;
            exr_rgb(&img, &names).ok_or_else(|| {
                Error::format(path, format!("the EXR has channels {names:?}; expected R, G, B or one channel"))
            })?
        }
        _ => return Err(Error::format(path, "not an environment map: expected a .hdr or .exr file")),
    };
    if img.width < 2 || img.height < 2 {
        return Err(Error::format(path, format!("a {}×{} image is too small", img.width, img.height)));
    }
    if let Some(i) = img.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::format(path, format!("non-finite value at pixel {}", i / img.channels)));
    }
    Ok(img)
}

/// The R, G, B channels of an EXR (names compared case-insensitively after any layer prefix).
fn exr_rgb(img: &Image, names: &[String]) -> Option<Image> {
    if img.channels == 1 {
        return Some(rgb_image(img));
    }
    let find = |c: &str| names.iter().position(|n| n.rsplit('.').next().is_some_and(|s| s.eq_ignore_ascii_case(c)));
    let idx = [find("R")?, find("G")?, find("B")?];
    let data = img.data.chunks_exact(img.channels).flat_map(|px| idx.map(|k| px[k])).collect();
    Some(Image { width: img.width, height: img.height, channels: 3, data })
}

fn rgb_image(img: &Image) -> Image {
    Image { width: img.width, height: img.height, channels: 3, data: rgb_of(img) }
}

/// RGB values of an image: grey replicated, channels past the third dropped.
fn rgb_of(img: &Image) -> Vec<f32> {
    img.data
        .chunks_exact(img.channels)
        .flat_map(|px| if px.len() >= 3 { [px[0], px[1], px[2]] } else { [px[0]; 3] })
        .collect()
}

/// Bumped whenever the preprocessing changes what it computes.
const CACHE_VERSION: u32 = 1;
const MAGIC: &[u8; 8] = b"DIMERENV";

fn cache_name(path: &Path, hash: u64, o: &EnvOptions) -> String {
    let stem: String = path
        .file_stem()
        .map(|s| s.to_string_lossy().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '_').take(48).collect())
        .unwrap_or_default();
    format!("{stem}-{hash:016x}-{}-{}-{}-{}.v{CACHE_VERSION}.env", o.res, o.min_res, o.cutoff, o.max_cone_texels)
}

fn header(hash: u64, o: &EnvOptions, levels: usize) -> Vec<u8> {
    let mut h = MAGIC.to_vec();
    for v in [CACHE_VERSION, o.res, o.min_res, levels as u32] {
        h.extend_from_slice(&v.to_le_bytes());
    }
    h.extend_from_slice(&o.cutoff.to_le_bytes());
    h.extend_from_slice(&o.max_cone_texels.to_le_bytes());
    h.extend_from_slice(&hash.to_le_bytes());
    h
}

/// Layout: header (magic, version, res, min_res, levels, cutoff, source hash), the roughness
/// ladder, every specular level then the irradiance as f32 LE, and an FNV-1a of all of it.
fn write_cache(env: &EnvMap, file: &Path, hash: u64) -> Result<()> {
    let mut body = header(hash, &env.options, env.specular.len());
    for r in &env.roughness {
        body.extend_from_slice(&r.to_le_bytes());
    }
    for t in env.specular.iter().chain([&env.diffuse]) {
        body.extend_from_slice(bytemuck::cast_slice(&t.to_vec_f32()?));
    }
    let mut h = Fnv1a::default();
    h.update(&body);
    crate::io::write_atomic(file, |w| {
        w.write_all(&body).map_err(|e| Error::io(file, e))?;
        w.write_all(&h.finish().to_le_bytes()).map_err(|e| Error::io(file, e))
    })
}

fn read_cache(ctx: &Context, file: &Path, hash: u64, o: &EnvOptions, sizes: &[u32]) -> Result<EnvMap> {
    let bytes = std::fs::read(file).map_err(|e| Error::io(file, e))?;
    let head = header(hash, o, sizes.len());
    let texels: usize = sizes.iter().map(|&n| 6 * (n as usize).pow(2) * 3).sum::<usize>()
        + 6 * (*sizes.last().unwrap() as usize).pow(2) * 3;
    let want = head.len() + 4 * sizes.len() + 4 * texels + 8;
    if bytes.len() != want {
        return Err(Error::format(file, format!("{} bytes, expected {want}", bytes.len())));
    }
    let (body, sum) = bytes.split_at(want - 8);
    let mut h = Fnv1a::default();
    h.update(body);
    if h.finish().to_le_bytes() != sum {
        return Err(Error::format(file, "checksum mismatch"));
    }
    if body[..head.len()] != head[..] {
        return Err(Error::format(file, "header does not match the source or the options"));
    }
    let floats: Vec<f32> =
        body[head.len()..].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let (roughness, mut rest) = floats.split_at(sizes.len());
    let mut take = |n: u32| -> Result<Tensor> {
        let len = 6 * (n as usize).pow(2) * 3;
        let (a, b) = rest.split_at(len);
        rest = b;
        Tensor::from_f32(ctx, a, vec![6, n as usize, n as usize, 3])
    };
    let specular = sizes.iter().map(|&n| take(n)).collect::<Result<Vec<_>>>()?;
    let diffuse = take(*sizes.last().unwrap())?;
    Ok(EnvMap { specular, diffuse, roughness: roughness.to_vec(), options: *o })
}

/// The cache file `load` uses for `path` under `dir` (for tests and tools).
pub fn cache_file(dir: &Path, path: &Path, opts: &EnvOptions) -> Result<PathBuf> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut h = Fnv1a::default();
    h.update(&bytes);
    Ok(dir.join(cache_name(path, h.finish(), opts)))
}
