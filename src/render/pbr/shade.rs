//! Per-pixel split-sum shading (`glsl/pbr_shade.comp`): PRM's `shade_with_env` light maps and
//! the optional shaded image, differentiable with respect to the normals and the positions
//! (per-pixel gradients, no atomics). One forward dispatch writes every output, and one backward
//! dispatch takes the gradients of whichever outputs received one, evaluating only the lookups
//! those read (diffuse: the irradiance; specular: the two prefiltered levels; shaded: all and the
//! LUT).

use super::envmap::EnvMap;
use super::lut::LUT_SIZE;
use crate::autodiff::{record, refuse_tracked, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::render::camera::Camera;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};
use std::sync::{Arc, Mutex};

push_block! {
    /// Mirrors `Push` in glsl/pbr_shade.comp (checked at launch).
    struct ShadePush {
        nrm: u64, pos: u64, mask: u64, diffuse: u64, spec_lo: u64, spec_hi: u64, lut: u64, prm: u64,
        d: u64, s: u64, h: u64, gn: u64, gp: u64,
        npix: u32, n_diff: u32, n_lo: u32, n_hi: u32, mode: u32, _pad: u32,
    }
}

/// The outputs, as `MODE_*` bits of glsl/pbr_shade.comp and indices of `Routed`.
const OUTPUTS: [u32; 3] = [1, 2, 4];

/// The gradients the outputs' records received, waiting for the anchor's backward.
type Routed = Arc<Mutex<[Option<Tensor>; 3]>>;

const WG: u32 = 64;
const OP: &str = "pbr::shade";

/// One view's geometry buffers (the rasterizer's output), all in the triplane (world) frame.
#[derive(Clone, Copy)]
pub struct GBuffer<'a> {
    /// [H, W, 3] f32 per-pixel normals, any length (normalised here); may be tracked.
    pub normals: &'a Tensor,
    /// [H, W, 3] f32 per-pixel surface points (the view direction is `campos − pos`); may be
    /// tracked.
    pub positions: &'a Tensor,
    /// [H, W] (or [H, W, 1]) f32; pixels with mask ≤ 0 get the background. Not differentiated
    /// (a tracked mask is refused).
    pub mask: &'a Tensor,
    pub camera: &'a Camera,
}

/// A constant material for the shaded image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    pub metallic: f32,
    /// Linear base colour kd.
    pub albedo: [f32; 3],
}

/// What `shade` computes besides the two light maps.
#[derive(Clone, Copy)]
pub struct ShadeOptions<'a> {
    /// GGX roughness of the view, in [0, 1] (clamped to [0.04, 1] for the mip, as PRM).
    pub roughness: f32,
    /// Also the shaded image, with this material and BRDF table ([256, 256, 2], `brdf_lut`).
    pub shaded: Option<(Material, &'a Tensor)>,
    /// Output value of background pixels (PRM composites light maps over white: 1).
    pub background: f32,
    /// PRM's r = 1 behaviour (docs/pbr.md): `get_mip(1)` is NaN there and nvdiffrast clamps it to
    /// mip 0. Off by default (we use mip L − 2); for parity tests only.
    pub prm_nan_mip: bool,
    /// Read back the kernel's count of bad pixels (non-finite or zero normals or positions
    /// inside the mask) and fail if any: one 8-byte read-back, i.e. a sync. A trainer may turn
    /// it off; bad pixels are then shaded as background with zero gradient.
    pub check_inputs: bool,
}

impl ShadeOptions<'_> {
    pub fn new(roughness: f32) -> Self {
        ShadeOptions { roughness, shaded: None, background: 1.0, prm_nan_mip: false, check_inputs: true }
    }
}

/// The outputs, sRGB-encoded and clamped to [0, 1], each [H, W, 3] f32 (tracked when the
/// normals or positions are).
pub struct LightMaps {
    /// Irradiance at the shading normal.
    pub diffuse: Tensor,
    /// Prefiltered radiance at the reflected view direction, at mip `get_mip(roughness)`.
    pub specular: Tensor,
    /// `spec·(spec_col·FG.x + FG.y) + diffuse·kd·(1 − m)`, when asked for.
    pub shaded: Option<Tensor>,
}

/// DiMeR's diffuse and specular light maps of one view: `shade` without the shaded image.
pub fn light_maps(env: &EnvMap, g: &GBuffer, roughness: f32) -> Result<LightMaps> {
    shade(env, g, &ShadeOptions::new(roughness))
}

/// The split-sum shading of one view (module docs; formulas in glsl/pbr_shade.comp).
pub fn shade(env: &EnvMap, g: &GBuffer, o: &ShadeOptions) -> Result<LightMaps> {
    let ctx = env.ctx();
    let (h, w, c3) = g.normals.shape().dims3(OP)?;
    g.normals.expect_dtype(OP, DType::F32)?;
    g.positions.expect_dtype(OP, DType::F32)?;
    g.mask.expect_dtype(OP, DType::F32)?;
    if c3 != 3 || h == 0 || w == 0 {
        return Err(Error::Shape { op: OP, expected: "normals [H, W, 3]".into(), got: g.normals.dims().to_vec() });
    }
    g.positions.expect_shape(OP, &[h, w, 3])?;
    if g.mask.dims() != [h, w] && g.mask.dims() != [h, w, 1] {
        return Err(Error::Shape { op: OP, expected: format!("mask [{h}, {w}]"), got: g.mask.dims().to_vec() });
    }
    refuse_tracked("pbr::shade (mask)", &[g.mask])?;
    if !(0.0..=1.0).contains(&o.roughness) {
        return Err(Error::invalid(OP, format!("roughness {} is not in [0, 1]", o.roughness)));
    }
    if !o.background.is_finite() {
        return Err(Error::invalid(OP, "the background is not finite"));
    }
    let (mat, lut) = match o.shaded {
        Some((m, lut)) => {
            lut.expect_shape(OP, &[LUT_SIZE, LUT_SIZE, 2])?;
            refuse_tracked("pbr::shade (lut)", &[lut])?;
            if !(m.metallic.is_finite() && m.albedo.iter().all(|v| v.is_finite())) {
                return Err(Error::invalid(OP, format!("non-finite material {m:?}")));
            }
            (m, Some(lut))
        }
        None => (Material { metallic: 0.0, albedo: [0.0; 3] }, None),
    };
    let levels = env.specular.len();
    let level = if o.prm_nan_mip && o.roughness >= 1.0 { 0.0 } else { env.mip_level(o.roughness) };
    let lo = (level.floor() as usize).min(levels - 1);
    let hi = (lo + 1).min(levels - 1);
    let frac = if hi == lo { 0.0 } else { level - lo as f32 };
    let cam = g.camera.position();
    let prm = [
        cam.x,
        cam.y,
        cam.z,
        frac,
        o.roughness,
        mat.metallic,
        mat.albedo[0],
        mat.albedo[1],
        mat.albedo[2],
        o.background,
    ];
    let (h3, hw) = (vec![h, w, 3], h * w);
    let k = Kernel {
        prm: Tensor::from_f32(ctx, &prm, vec![prm.len()])?,
        diffuse: env.diffuse.clone(),
        lo: env.specular[lo].clone(),
        hi: env.specular[hi].clone(),
        lut: lut.cloned(),
        npix: hw as u32,
        normals: g.normals.detach(),
        positions: g.positions.detach(),
        mask: g.mask.detach(),
    };
    let status = Tensor::from_u32(ctx, &[0, u32::MAX], vec![2])?;
    let d = Tensor::empty(ctx, h3.clone(), DType::F32)?;
    let s = Tensor::empty(ctx, h3.clone(), DType::F32)?;
    let sh = lut.map(|_| Tensor::empty(ctx, h3, DType::F32)).transpose()?;
    let mut a = Args::new();
    let push = ShadePush {
        d: a.write(&d),
        s: a.write(&s),
        h: a.write_opt(sh.as_ref()),
        gp: a.write(&status),
        mode: if sh.is_some() { OUTPUTS[2] } else { 0 },
        ..k.push(&mut a)
    };
    ctx.launch(Shader::PbrShadeFwd, &push, a.spec(&[WG]), grid_1d(hw as u64, WG))?;
    if o.check_inputs {
        let st = status.to_vec_u32()?;
        if st[0] > 0 {
            return Err(Error::invalid(
                OP,
                format!(
                    "{} pixels inside the mask have a non-finite or zero-length normal or position \
                     (first at row {}, column {})",
                    st[0],
                    st[1] as usize / w,
                    st[1] as usize % w
                ),
            ));
        }
    }
    // A multi-output op on a single-output tape: a hidden one-element `anchor` is recorded on
    // the inputs, each output is recorded on the anchor. Backward visits the outputs first (they
    // were recorded later); each parks its gradient in `routed` and hands the anchor a zero, and
    // the anchor's backward then runs one kernel for all the gradients that arrived.
    let routed: Routed = Arc::default();
    let anchor = record(&[g.normals, g.positions], Tensor::zeros(ctx, vec![1], DType::F32)?, || {
        Box::new(ShadeBwd { k, routed: routed.clone() })
    });
    let rec = |t: Tensor, which: usize| record(&[&anchor], t, || Box::new(Route { which, routed: routed.clone() }));
    Ok(LightMaps { diffuse: rec(d, 0), specular: rec(s, 1), shaded: sh.map(|t| rec(t, 2)) })
}

/// Parks one output's gradient for the anchor (see `shade`).
struct Route {
    which: usize,
    routed: Routed,
}

impl Backward for Route {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        self.routed.lock().unwrap()[self.which] = Some(gy.clone());
        Ok(vec![Some(Tensor::zeros(gy.ctx(), vec![1], DType::F32)?)])
    }
    fn name(&self) -> &'static str {
        OP
    }
}

/// What both passes read: the per-pixel inputs (detached) and the env levels, table and
/// parameters of the view.
#[derive(Clone)]
struct Kernel {
    prm: Tensor,
    diffuse: Tensor,
    lo: Tensor,
    hi: Tensor,
    lut: Option<Tensor>,
    npix: u32,
    normals: Tensor,
    positions: Tensor,
    mask: Tensor,
}

impl Kernel {
    /// The push fields of the inputs (outputs, status and mode are the caller's).
    fn push<'a>(&'a self, a: &mut Args<'a>) -> ShadePush {
        let side = |t: &Tensor| t.dims()[1] as u32;
        ShadePush {
            nrm: a.read(&self.normals),
            pos: a.read(&self.positions),
            mask: a.read(&self.mask),
            diffuse: a.read(&self.diffuse),
            spec_lo: a.read(&self.lo),
            spec_hi: a.read(&self.hi),
            lut: a.read_opt(self.lut.as_ref()),
            prm: a.read(&self.prm),
            npix: self.npix,
            n_diff: side(&self.diffuse),
            n_lo: side(&self.lo),
            n_hi: side(&self.hi),
            ..Default::default()
        }
    }
}

struct ShadeBwd {
    k: Kernel,
    routed: Routed,
}

impl Backward for ShadeBwd {
    fn backward(&self, _anchor: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let gys = std::mem::take(&mut *self.routed.lock().unwrap());
        let ctx = self.k.normals.ctx();
        let dims = self.k.normals.dims().to_vec();
        let dn = Tensor::empty(ctx, dims.clone(), DType::F32)?;
        let dp = Tensor::empty(ctx, dims, DType::F32)?;
        let mut a = Args::new();
        let mode = gys.iter().zip(OUTPUTS).filter(|(g, _)| g.is_some()).map(|(_, m)| m).sum();
        let push = ShadePush {
            d: a.read_opt(gys[0].as_ref()),
            s: a.read_opt(gys[1].as_ref()),
            h: a.read_opt(gys[2].as_ref()),
            gn: a.write(&dn),
            gp: a.write(&dp),
            mode,
            ..self.k.push(&mut a)
        };
        ctx.launch(Shader::PbrShadeBwd, &push, a.spec(&[WG]), grid_1d(self.k.npix as u64, WG))?;
        Ok(vec![needs[0].then_some(dn), needs[1].then_some(dp)])
    }
    fn name(&self) -> &'static str {
        OP
    }
}
