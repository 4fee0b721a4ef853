//! 3-D supervision of the SDF (kernels: glsl/geo_losses.comp), each with its `Backward`.
//!
//! * [`eikonal_loss`]: E[(‖∇f(x)‖ − 1)²] over M points uniform in [−1, 1]³ (200K by default in
//!   DiMeR's recipe) of the trilinear interpolant f of a dense grid. ∇f is taken by central
//!   finite differences, (f(x + h·e_k) − f(x − h·e_k)) / 2h, with h one grid cell by default.
//!   Why that is acceptable: the function being trained later is triplane + MLP, where an exact
//!   ∇ₓf inside the loss needs a double backward through the MLP; finite differences need only
//!   forward evaluations and an ordinary backward, and for an SDF (smooth away from the medial
//!   axis, sampled at about the grid resolution) a one-cell step changes ∇f by O(h²). On the
//!   trilinear grid the analytic ∇f is piecewise (it jumps across cell faces), so the differenced
//!   one is also the smoother estimate here. The loss is exactly differentiable in the grid
//!   values as written, so its gradient is exact for the discretised loss.
//! * [`sdf_l2_loss`]: mean over the grid vertices of (s − s_gt)².
//!
//! Both return a one-element tensor, recorded on the tape of the tracked grid.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::scatter::ScatterAcc;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/geo_losses.comp (checked at launch).
    struct Push {
        a: u64,
        b: u64,
        res_out: u64,
        gy: u64,
        n: u32,
        res: u32,
        scale: f32,
        h: f32,
        seed: u32,
        mode: u32,
        factor: f32,
        _pad: u32,
    }
}

const WG: u32 = 256;

/// Eikonal-loss settings. `h = None` means one grid cell, `scale / res`.
#[derive(Clone, Copy, Debug)]
pub struct Eikonal {
    pub points: usize,
    pub seed: u32,
    pub h: Option<f32>,
}

impl Default for Eikonal {
    fn default() -> Self {
        Eikonal { points: 200_000, seed: 0, h: None }
    }
}

/// factor · Σ values (mode 0) or factor · Σ (a − b)² (mode 1), as a [1] tensor, in two passes.
fn reduce(a: &Tensor, b: Option<&Tensor>, n: usize, factor: f32) -> Result<Tensor> {
    let ctx = a.ctx();
    let groups = (n as u64).div_ceil(WG as u64).clamp(1, 256) as u32;
    let partial = Tensor::empty(ctx, [groups as usize], DType::F32)?;
    let out = Tensor::empty(ctx, [1], DType::F32)?;
    let mut args = Args::new();
    let p1 = Push {
        a: args.read(a),
        b: args.read_opt(b),
        res_out: args.write(&partial),
        n: n as u32,
        mode: b.is_some() as u32,
        factor: 1.0,
        ..Default::default()
    };
    ctx.launch(Shader::GeoReduce, &p1, args.spec(&[WG]), [groups, 1, 1])?;
    let mut args = Args::new();
    let p2 =
        Push { a: args.read(&partial), res_out: args.write(&out), n: groups, mode: 0, factor, ..Default::default() };
    ctx.launch(Shader::GeoReduce, &p2, args.spec(&[WG]), [1, 1, 1])?;
    Ok(out)
}

fn check_grid(op: &'static str, grid: &Tensor, res: usize, scale: f32) -> Result<()> {
    grid.expect_dtype(op, DType::F32)?;
    if res == 0 || res > 1000 {
        return Err(Error::invalid(op, format!("grid resolution {res} is outside 1..=1000")));
    }
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::invalid(op, format!("grid scale {scale} must be finite and positive")));
    }
    let r = res + 1;
    if grid.numel() != r * r * r {
        return Err(Error::Shape {
            op, expected: format!("[{}] ({r}³ values)", r * r * r), got: grid.dims().to_vec()
        });
    }
    Ok(())
}

/// The eikonal loss of the trilinear interpolant of `grid` ([(res+1)³] f32 on the grid of `res`
/// cubes spanning [−scale/2, scale/2]³); a [1] tensor.
pub fn eikonal_loss(grid: &Tensor, res: usize, scale: f32, opts: Eikonal) -> Result<Tensor> {
    const OP: &str = "eikonal_loss";
    check_grid(OP, grid, res, scale)?;
    if opts.points == 0 || opts.points > u32::MAX as usize / 3 {
        return Err(Error::invalid(OP, format!("{} points: need 1..={}", opts.points, u32::MAX / 3)));
    }
    let h = opts.h.unwrap_or(scale / res as f32);
    // Samples x ± h beyond the grid are extrapolated linearly from its border cells.
    if !(h.is_finite() && h > 0.0 && h <= scale / 2.0) {
        return Err(Error::invalid(OP, format!("step h = {h} must be in (0, scale/2]")));
    }
    let ctx = grid.ctx();
    let terms = Tensor::empty(ctx, [opts.points], DType::F32)?;
    // The sampling settings, shared with the backward (which binds its own buffers).
    let settings = Push { n: opts.points as u32, res: res as u32, scale, h, seed: opts.seed, ..Default::default() };
    let mut args = Args::new();
    let p = Push { a: args.read(grid), res_out: args.write(&terms), ..settings };
    ctx.launch(Shader::GeoEikFwd, &p, args.spec(&[WG]), grid_1d(opts.points as u64, WG))?;
    let loss = reduce(&terms, None, opts.points, 1.0 / opts.points as f32)?;
    Ok(record(&[grid], loss, || Box::new(EikonalBwd { grid: grid.detach(), settings })))
}

struct EikonalBwd {
    grid: Tensor,
    /// The forward's push block without its addresses.
    settings: Push,
}

impl Backward for EikonalBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let ctx = self.grid.ctx();
        let acc = ScatterAcc::new(ctx, self.grid.numel(), "eikonal d grid")?;
        let mut args = Args::new();
        let p = Push { a: args.read(&self.grid), res_out: args.write(&acc), gy: args.read(gy), ..self.settings };
        let shader = acc.pick(Shader::GeoEikBwdFixed, Shader::GeoEikBwd, Shader::GeoEikBwdCas);
        ctx.launch(shader, &p, args.spec(&[WG]), grid_1d(p.n as u64, WG))?;
        Ok(vec![Some(acc.finish(self.grid.shape().clone())?)])
    }
    fn name(&self) -> &'static str {
        "eikonal_loss"
    }
}

/// mean((sdf − gt)²) over all grid values; a [1] tensor. Gradients flow to `sdf` (and to `gt`
/// when it is tracked too).
pub fn sdf_l2_loss(sdf: &Tensor, gt: &Tensor) -> Result<Tensor> {
    const OP: &str = "sdf_l2_loss";
    sdf.expect_dtype(OP, DType::F32)?;
    gt.expect_dtype(OP, DType::F32)?;
    gt.expect_shape(OP, sdf.dims())?;
    let n = sdf.numel();
    if n == 0 || n > u32::MAX as usize {
        return Err(Error::invalid(OP, format!("{n} values: need 1..={}", u32::MAX)));
    }
    let loss = reduce(sdf, Some(gt), n, 1.0 / n as f32)?;
    Ok(record(&[sdf, gt], loss, || Box::new(L2Bwd { sdf: sdf.detach(), gt: gt.detach() })))
}

struct L2Bwd {
    sdf: Tensor,
    gt: Tensor,
}

impl L2Bwd {
    fn grad(&self, a: &Tensor, b: &Tensor, gy: &Tensor) -> Result<Tensor> {
        let ctx = a.ctx();
        let g = Tensor::empty(ctx, a.shape().clone(), DType::F32)?;
        let mut args = Args::new();
        let p = Push {
            a: args.read(a),
            b: args.read(b),
            res_out: args.write(&g),
            gy: args.read(gy),
            n: a.numel() as u32,
            ..Default::default()
        };
        ctx.launch(Shader::GeoL2Bwd, &p, args.spec(&[WG]), grid_1d(a.numel() as u64, WG))?;
        Ok(g)
    }
}

impl Backward for L2Bwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let ds = if needs.first().copied().unwrap_or(true) { Some(self.grad(&self.sdf, &self.gt, gy)?) } else { None };
        let dg = if needs.get(1).copied().unwrap_or(false) { Some(self.grad(&self.gt, &self.sdf, gy)?) } else { None };
        Ok(vec![ds, dg])
    }
    fn name(&self) -> &'static str {
        "sdf_l2_loss"
    }
}
