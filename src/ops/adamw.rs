//! `glsl/adamw.comp`: one AdamW update of a parameter tensor in place on the device. The
//! optimizer's state (moments by parameter name, step count, schedules, clipping, saving) lives in
//! `train::optim`; this is only the kernel.

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/adamw.comp.
    struct Push {
        param: u64,
        grad: u64,
        m: u64,
        v: u64,
        n: u32,
        lr: f32,
        beta1: f32,
        beta2: f32,
        eps: f32,
        weight_decay: f32,
        c1: f32,
        c2: f32,
    }
}

const WG: u32 = 256;

/// AdamW's constants for one update (PyTorch's `torch.optim.AdamW` semantics: decoupled weight
/// decay p ← p·(1 − lr·wd), then the bias-corrected Adam step).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Hyper {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

impl Default for Hyper {
    /// PyTorch's defaults: lr 1e-3, β = (0.9, 0.999), eps 1e-8, weight decay 0.01.
    fn default() -> Self {
        Hyper { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// Updates `param` in place from `grad` and the moments `m`, `v` (updated too) for step `t` ≥ 1
/// (the bias corrections use it). All four are f32 of one shape; `param` must not be tape-watched.
pub fn adamw_update(param: &Tensor, grad: &Tensor, m: &Tensor, v: &Tensor, h: &Hyper, t: u32) -> Result<()> {
    const OP: &str = "adamw";
    for x in [param, grad, m, v] {
        x.expect_dtype(OP, DType::F32)?;
        x.expect_shape(OP, param.dims())?;
    }
    if param.is_tracked() {
        return Err(Error::invalid(OP, "pass the parameter itself, not its tape-watched copy"));
    }
    if t == 0 {
        return Err(Error::invalid(OP, "steps count from 1"));
    }
    let c1 = 1.0 - (h.beta1 as f64).powi(t as i32);
    let c2 = 1.0 - (h.beta2 as f64).powi(t as i32);
    let n = param.numel() as u32;
    let mut a = Args::new();
    let push = Push {
        param: a.write(param),
        grad: a.read(grad),
        m: a.write(m),
        v: a.write(v),
        n,
        lr: h.lr,
        beta1: h.beta1,
        beta2: h.beta2,
        eps: h.eps,
        weight_decay: h.weight_decay,
        c1: c1 as f32,
        c2: c2 as f32,
    };
    param.ctx().launch(Shader::Adamw, &push, a.spec(&[WG]).flops(16 * n as u64), grid_1d(n as u64, WG))?;
    Ok(())
}
