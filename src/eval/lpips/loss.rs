//! LPIPS as a differentiable loss: [`Lpips::loss`] records one tape op whose backward gives
//! d(LPIPS)/d(pred) through the frozen network (the weights and the target get no gradient).
//!
//! The forward keeps every activation of `pred`; the backward walks the plan in reverse with
//! the gather kernels of glsl/conv2d.comp: the layer heads (`lpips_head_bwd_f32`: the 1×1 lin
//! layer, the channel unit-normalisation and the spatial mean), max-pool (`maxpool2d_bwd_f32`:
//! to the first maximum of each window, row-major, as torch), conv2d through its fused ReLU
//! (`conv2d_bwd_f32`: the transposed convolution, masked where the forward output is 0) and the
//! input layer (`lpips_prep_bwd_f32`: [0,1] → [−1,1] → shift/scale). Each gradient element is
//! written by one invocation summing in a fixed order, so the gradient is bit-identical run to run.

use super::{image_dims, ConvLayer, ConvPush, Feature, Lpips, Step, WG};
use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, Args, Shader};
use crate::ops::axpy::add;
use crate::ops::reduce::mean_all;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

impl Lpips {
    /// The LPIPS distance of `pred` to `target` as a [1] tensor: the value [`Lpips::distance`]
    /// computes (the per-layer means are taken on the device, in f32), differentiable in `pred`.
    ///
    /// `pred`, `target`: [H, W, 3] f32 in [0, 1], on this LPIPS's context. `pred` may be tracked
    /// by a tape; `target` must not be (it is not differentiated: detach it).
    pub fn loss(&self, pred: &Tensor, target: &Tensor) -> Result<Tensor> {
        const OP: &str = "Lpips::loss";
        image_dims(OP, pred)?;
        target.expect_dtype(OP, DType::F32)?;
        target.expect_shape(OP, pred.dims())?;
        if target.is_tracked() {
            return Err(Error::invalid(OP, "the target is tracked by a tape but gets no gradient; detach it"));
        }
        let tp = self.trace(pred, pred.is_tracked())?;
        let tt = self.trace(target, false)?;
        let mut total: Option<Tensor> = None;
        for m in self.head_maps(&tp.taps, &tt.taps)? {
            let l = mean_all(&m)?;
            total = Some(match total {
                None => l,
                Some(t) => add(&t, &l)?,
            });
        }
        let total = total.ok_or_else(|| Error::invalid(OP, "the network has no feature taps"))?;
        Ok(record(&[pred], total, || {
            Box::new(LpipsBwd {
                ctx: self.ctx.clone(),
                plan: self.plan.clone(),
                convs: self.convs.clone(),
                lins: self.lins.clone(),
                acts: tp.acts,
                target_taps: tt.taps,
            })
        }))
    }
}

/// What the backward pass needs: the network and `pred`'s activations (`Trace::acts`).
struct LpipsBwd {
    ctx: Context,
    plan: Vec<Step>,
    convs: Vec<ConvLayer>,
    lins: Vec<Tensor>,
    acts: Vec<Feature>,
    target_taps: Vec<Feature>,
}

impl Backward for LpipsBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        if !needs[0] {
            return Ok(vec![None]);
        }
        let missing =
            || Error::invalid("Lpips::loss backward", "no gradient reaches a layer (plan without a final tap)");
        let mut cur = self.acts.len() - 1;
        let (mut ci, mut ti) = (self.convs.len(), self.lins.len());
        let mut g: Option<Tensor> = None;
        for s in self.plan.iter().rev() {
            g = Some(match *s {
                Step::Tap => {
                    ti -= 1;
                    head_bwd(&self.ctx, &self.acts[cur], &self.target_taps[ti], &self.lins[ti], g.as_ref())?
                }
                Step::Conv(..) => {
                    ci -= 1;
                    cur -= 1;
                    let dy = g.as_ref().ok_or_else(missing)?;
                    conv_bwd(&self.ctx, &self.convs[ci], &self.acts[cur], &self.acts[cur + 1], dy)?
                }
                Step::Pool(k, st) => {
                    cur -= 1;
                    let dy = g.as_ref().ok_or_else(missing)?;
                    pool_bwd(&self.ctx, &self.acts[cur], &self.acts[cur + 1], dy, k, st)?
                }
            });
        }
        let g = g.ok_or_else(missing)?;
        Ok(vec![Some(prep_bwd(&self.ctx, &self.acts[0], &g, gy)?)])
    }
    fn name(&self) -> &'static str {
        "lpips"
    }
}

/// d/d(input) of conv + ReLU: `x` the forward input (for its size), `y` the forward output
/// (the ReLU mask), `dy` the gradient at `y`. → [IC][IH][IW].
fn conv_bwd(ctx: &Context, l: &ConvLayer, x: &Feature, y: &Feature, dy: &Tensor) -> Result<Tensor> {
    let dx = Tensor::empty(ctx, l.ic * x.h * x.w, DType::F32)?;
    let mut a = Args::new();
    let push = ConvPush {
        wt: a.read(&l.w),
        y: a.read(&y.t),
        dy: a.read(dy),
        dx: a.write(&dx),
        ic: l.ic as u32,
        ih: x.h as u32,
        iw: x.w as u32,
        oc: l.oc as u32,
        oh: y.h as u32,
        ow: y.w as u32,
        k: l.k as u32,
        stride: l.stride as u32,
        pad: l.pad as u32,
        relu: 1,
        ..Default::default()
    };
    let threads = l.ic.div_ceil(4) * x.h * x.w;
    let flops = (2 * l.oc * y.h * y.w * l.ic * l.k * l.k) as u64;
    ctx.launch(Shader::Conv2dBwdF32, &push, a.spec(&[WG]).flops(flops), grid_1d(threads as u64, WG))?;
    Ok(dx)
}

/// d/d(input) of a k×k / stride `s` max-pool from its input `x`, output `y` and `dy`.
fn pool_bwd(ctx: &Context, x: &Feature, y: &Feature, dy: &Tensor, k: usize, s: usize) -> Result<Tensor> {
    let n = x.c * x.h * x.w;
    let dx = Tensor::empty(ctx, n, DType::F32)?;
    let mut a = Args::new();
    let push = ConvPush {
        x: a.read(&x.t),
        y: a.read(&y.t),
        dy: a.read(dy),
        dx: a.write(&dx),
        ic: x.c as u32,
        ih: x.h as u32,
        iw: x.w as u32,
        oh: y.h as u32,
        ow: y.w as u32,
        k: k as u32,
        stride: s as u32,
        ..Default::default()
    };
    ctx.launch(Shader::Maxpool2dBwdF32, &push, a.spec(&[WG]), grid_1d(n as u64, WG))?;
    Ok(dx)
}

/// d/d(a) of one layer's term mean_pixels Σ_c w_c (â_c − b̂_c)², plus `deeper` (the gradient
/// reaching `a` from the layers after it), when given.
fn head_bwd(ctx: &Context, a: &Feature, b: &Feature, lin: &Tensor, deeper: Option<&Tensor>) -> Result<Tensor> {
    let npix = a.h * a.w;
    let dx = Tensor::empty(ctx, a.c * npix, DType::F32)?;
    let mut args = Args::new();
    let push = ConvPush {
        x: args.read(&a.t),
        wt: args.read(&b.t),
        bias: args.read(lin),
        dy: args.read_opt(deeper),
        dx: args.write(&dx),
        ic: a.c as u32,
        ih: a.h as u32,
        iw: a.w as u32,
        scale: (1.0 / npix as f64) as f32,
        ..Default::default()
    };
    ctx.launch(Shader::LpipsHeadBwdF32, &push, args.spec(&[WG]), grid_1d(npix as u64, WG))?;
    Ok(dx)
}

/// d/d(image) [H, W, 3] from the gradient `g` at the input layer's output `x0` [3][H][W], times
/// the loss's upstream gradient `gy` [1].
fn prep_bwd(ctx: &Context, x0: &Feature, g: &Tensor, gy: &Tensor) -> Result<Tensor> {
    let n = 3 * x0.h * x0.w;
    let dx = Tensor::empty(ctx, [x0.h, x0.w, 3], DType::F32)?;
    let mut a = Args::new();
    let push = ConvPush {
        x: a.read(gy),
        dy: a.read(g),
        dx: a.write(&dx),
        ih: x0.h as u32,
        iw: x0.w as u32,
        ..Default::default()
    };
    ctx.launch(Shader::LpipsPrepBwdF32, &push, a.spec(&[WG]), grid_1d(n as u64, WG))?;
    Ok(dx)
}
