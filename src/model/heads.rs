//! The MLP heads of the synthesizer (§2.3, §2.4), fused with triplane sampling in
//! `glsl/triplane_mlp.comp`: no M×3C feature tensor is ever stored.
//!
//! * `net_sdf`: raw SDF (negative inside);
//! * `net_rgb`: sigmoid(x)·1.002 − 0.001;
//! * `net_material`: sigmoid → (metallic, roughness·(1 − 0.0016) + 0.0016).

use super::Weights;
use crate::gpu::{codes, grid_1d, push_block, Args, Shader};
use crate::ops::layout::{concat, reshape};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

const OP: &str = "triplane_mlp";
const WG: u32 = 64;
/// Register budget of the fused shader.
pub const MAX_HIDDEN: usize = 64;
pub const MAX_CHANNELS: usize = 80;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    Sdf,
    Rgb,
    Material,
}

impl Head {
    pub fn key(self) -> &'static str {
        match self {
            Head::Sdf => "net_sdf",
            Head::Rgb => "net_rgb",
            Head::Material => "net_material",
        }
    }
    pub fn outputs(self) -> usize {
        match self {
            Head::Sdf => 1,
            Head::Rgb => 3,
            Head::Material => 2,
        }
    }
    fn transform(self) -> u32 {
        match self {
            Head::Sdf => codes::HEAD_RAW,
            Head::Rgb => codes::HEAD_RGB,
            Head::Material => codes::HEAD_MATERIAL,
        }
    }
}

/// One head's eight tensors packed into one buffer (W0, b0, W1, b1, W2, b2, W3, b3).
pub struct PackedHead {
    pub head: Head,
    pub channels: usize,
    pub hidden: usize,
    params: Tensor,
}

impl PackedHead {
    pub fn new(w: &Weights, head: Head) -> Result<PackedHead> {
        let c = &w.config;
        let (ch, h) = (c.triplane_dim, c.mlp_hidden);
        if h == 0 || h > MAX_HIDDEN || ch == 0 || ch > MAX_CHANNELS {
            return Err(Error::invalid(
                OP,
                format!("hidden {h} and channels {ch} must be in 1..={MAX_HIDDEN} and 1..={MAX_CHANNELS}"),
            ));
        }
        let p = format!("synthesizer.decoder.{}", head.key());
        let mut flat = Vec::new();
        for l in [0, 2, 4, 6] {
            for kind in ["weight", "bias"] {
                let t = w.get(&format!("{p}.{l}.{kind}"))?;
                flat.push(reshape(t, [t.numel()])?);
            }
        }
        let refs: Vec<&Tensor> = flat.iter().collect();
        Ok(PackedHead { head, channels: ch, hidden: h, params: concat(&refs, 0)? })
    }

    fn check_planes(&self, planes: &Tensor) -> Result<usize> {
        planes.expect_dtype(OP, DType::F32)?;
        let (three, c, r, r2) = planes.shape().dims4(OP)?;
        if three != 3 || c != self.channels || r != r2 || r == 0 {
            return Err(Error::Shape {
                op: OP,
                expected: format!("planes [3, {}, R, R]", self.channels),
                got: planes.dims().to_vec(),
            });
        }
        Ok(r)
    }

    fn run(&self, planes: &Tensor, points: Option<&Tensor>, m: usize, grid: (u32, f32)) -> Result<Tensor> {
        let r = self.check_planes(planes)?;
        let k = self.head.outputs();
        let ctx = planes.ctx();
        let out = Tensor::empty(ctx, [m, k], DType::F32)?;
        if m == 0 {
            return Ok(out);
        }
        if m > u32::MAX as usize / 4 {
            return Err(Error::invalid(OP, format!("{m} points exceed the 32-bit index range")));
        }
        let mut inputs = vec![planes, &self.params];
        inputs.extend(points);
        crate::autodiff::refuse_tracked(OP, &inputs)?;
        let mut a = Args::new();
        let push = Push {
            planes: a.read(planes),
            points: a.read_opt(points),
            params: a.read(&self.params),
            dst: a.write(&out),
            m: m as u32,
            res: r as u32,
            grid_n: grid.0,
            grid_scale: grid.1,
            transform: self.head.transform(),
            ..Default::default()
        };
        let f = 3 * self.channels;
        let h = self.hidden;
        let flops = m as u64 * (2 * (f * h + 2 * h * h + h * k) + 8 * f) as u64;
        let a = a.spec(&[WG, self.channels as u32, h as u32, k as u32]).flops(flops);
        ctx.launch(Shader::TriplaneMlp, &push, a, grid_1d(m as u64, WG))?;
        Ok(out)
    }

    /// The head at arbitrary points [M, 3] (triplane frame): → [M, k].
    pub fn query(&self, planes: &Tensor, points: &Tensor) -> Result<Tensor> {
        points.expect_dtype(OP, DType::F32)?;
        let (m, three) = points.shape().dims2(OP)?;
        if three != 3 {
            return Err(Error::Shape { op: OP, expected: "points [M, 3]".into(), got: points.dims().to_vec() });
        }
        self.run(planes, Some(points), m, (0, 0.0))
    }

    /// The head on every vertex of the (N+1)³ extraction grid ((i/N − 0.5)·scale, flat index
    /// ix·(N+1)² + iy·(N+1) + iz): → [(N+1)³, k].
    pub fn query_grid(&self, planes: &Tensor, n: usize, scale: f32) -> Result<Tensor> {
        if n == 0 || n > 1000 {
            return Err(Error::invalid(OP, format!("grid resolution {n} is outside 1..=1000")));
        }
        let n1 = n + 1;
        self.run(planes, None, n1 * n1 * n1, (n as u32, scale))
    }
}

push_block! {
    /// Mirrors `Push` in glsl/triplane_mlp.comp.
    struct Push {
        planes: u64,
        points: u64,
        params: u64,
        dst: u64,
        m: u32,
        res: u32,
        grid_n: u32,
        grid_scale: f32,
        transform: u32,
        _pad: u32,
    }
}
