//! `glsl/adamw.comp`: the AdamW optimizer, updating parameters in place on the device.

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};
use std::collections::HashMap;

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

/// AdamW with PyTorch's defaults (β = (0.9, 0.999), eps 1e-8, weight decay 0.01).
/// Moments are kept per parameter tensor (by identity), created on first use.
pub struct AdamW {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    step: u32,
    state: HashMap<u64, (Tensor, Tensor)>,
}

impl AdamW {
    pub fn new(lr: f32) -> Self {
        AdamW { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, step: 0, state: HashMap::new() }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// One step over `(parameter, gradient)` pairs; parameters are updated in place.
    pub fn step(&mut self, params: &[(&Tensor, &Tensor)]) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let c1 = 1.0 - (self.beta1 as f64).powi(t);
        let c2 = 1.0 - (self.beta2 as f64).powi(t);
        for (p, g) in params {
            p.expect_dtype("adamw", DType::F32)?;
            g.expect_dtype("adamw", DType::F32)?;
            g.expect_shape("adamw", p.dims())?;
            if p.is_tracked() {
                return Err(Error::invalid("adamw", "pass the parameter itself, not its tape-watched copy"));
            }
            let (m, v) = match self.state.get(&p.id()) {
                Some(s) => s.clone(),
                None => {
                    let m = Tensor::zeros(p.ctx(), p.shape().clone(), DType::F32)?;
                    let v = Tensor::zeros(p.ctx(), p.shape().clone(), DType::F32)?;
                    self.state.insert(p.id(), (m.clone(), v.clone()));
                    (m, v)
                }
            };
            let n = p.numel() as u32;
            let mut a = Args::new();
            let push = Push {
                param: a.write(*p),
                grad: a.read(*g),
                m: a.write(&m),
                v: a.write(&v),
                n,
                lr: self.lr,
                beta1: self.beta1,
                beta2: self.beta2,
                eps: self.eps,
                weight_decay: self.weight_decay,
                c1: c1 as f32,
                c2: c2 as f32,
            };
            p.ctx().launch(Shader::Adamw, &push, a.spec(&[WG]).flops(16 * n as u64), grid_1d(n as u64, WG))?;
        }
        Ok(())
    }
}
