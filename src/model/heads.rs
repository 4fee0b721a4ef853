//! The MLP heads of the synthesizer (§2.3, §2.4), fused with triplane sampling in
//! `glsl/triplane_mlp.comp`: no M×3C feature tensor is ever stored.
//!
//! * `net_sdf`: raw SDF (negative inside);
//! * `net_rgb`: sigmoid(x)·1.002 − 0.001;
//! * `net_material`: sigmoid → (metallic, roughness·(1 − 0.0016) + 0.0016).
//!
//! Differentiable in the planes, the packed parameters (and through `concat`, each weight of
//! [`Weights`]) and the query points: the backward recomputes the forward per chunk of points
//! (see `PackedHead::grads`), so the forward stores nothing extra.

use super::Weights;
use crate::autodiff::{record, Backward};
use crate::gpu::{codes, cpu_windows, grid_1d, push_block, Args, Shader, UNIFORM_SLOTS, WINDOW_FLOATS};
use crate::ops::axpy::add;
use crate::ops::gemm::{gemm, GemmOpts};
use crate::ops::layout::{concat, copy_strided, permute, reshape, slice, View};
use crate::ops::reduce::{sum_cols, sum_cols_at};
use crate::tensor::{DType, Tensor};
use crate::Context;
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
    /// W0–W2 in the sg passes' layout for the device's subgroup size (`sg_weights`; the
    /// fallback specialisation does not read it).
    wsg: Tensor,
    /// Which forward kernel `query` / `query_grid` run (default: the subgroup-tiled one).
    pub kernel: HeadKernel,
}

/// The forward kernels of glsl/triplane_mlp.comp.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HeadKernel {
    /// `Texel` where it applies (see [`PackedHead::texel_applies`]), else `Subgroup`.
    #[default]
    Auto,
    /// `triplane_mlp_t`: TP points per invocation, every weight fetched from a uniform texel
    /// buffer at the same texel in every lane (CPU devices; C and H multiples of 4, K ≤ 4). An
    /// error where it does not apply.
    Texel,
    /// `triplane_mlp_sg`: TM points per subgroup, hidden units spread over the lanes, inputs
    /// shared by subgroup broadcasts (falls back to one point per invocation in-shader when
    /// the pipeline's subgroup size is not the device's reported one).
    Subgroup,
    /// `triplane_mlp`: one point per invocation (the reference layout; its save pass and the
    /// buffer-reference bwd pass serve the backward except where the texel passes apply).
    Point,
    /// `triplane_mlp_sg` specialised for a subgroup size the device does not have, so that it
    /// takes its one-point-per-invocation fallback (tests that path).
    SubgroupFallback,
    /// `triplane_mlp_sg` reading every input through buffer references, never uniform windows:
    /// what `Subgroup` runs on devices without them (for tests and same-run comparisons).
    SubgroupBuffers,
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
        let params = concat(&refs, 0)?;
        let wsg = sg_weights(&params, ch, h, params.ctx().caps().subgroup_size)?;
        Ok(PackedHead { head, channels: ch, hidden: h, params, wsg, kernel: HeadKernel::default() })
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
        let f = 3 * self.channels;
        let h = self.hidden;
        // The texel kernel's grid rows are a texel buffer too.
        let rows_fit = (3 * (grid.0 as u64 + 1).pow(2) * h as u64).div_ceil(4) <= ctx.caps().max_texels;
        let texel = self.texel_applies(planes) && (grid.0 == 0 || rows_fit);
        let kernel = match self.kernel {
            HeadKernel::Auto if texel => HeadKernel::Texel,
            HeadKernel::Auto => HeadKernel::Subgroup,
            HeadKernel::Texel if !texel => {
                return Err(Error::invalid(
                    OP,
                    format!(
                        "the texel kernel needs a CPU device with texel buffers, channels ({}) and hidden ({h}) multiples of 4, at most 4 outputs and planes (and grid rows) within maxTexelBufferElements",
                        self.channels
                    ),
                ))
            }
            k => k,
        };
        // Grid mode in the sg kernel: layer 0 factored by plane (the proj pass), so a grid
        // vertex costs three row reads instead of 3C bilinear samples and a 3C × H product.
        let layer0 = if grid.0 > 0 && kernel != HeadKernel::Point { 3 * h } else { f * h + 4 * f };
        let flops = m as u64 * (2 * (layer0 + 2 * h * h + h * k)) as u64;
        if kernel == HeadKernel::Texel {
            self.texel_forward(planes, r, points, m, grid, &out, flops)?;
            return Ok(self.recorded(planes, points, m, grid, out));
        }
        let rows = match kernel {
            HeadKernel::Subgroup | HeadKernel::SubgroupBuffers if grid.0 > 0 => {
                Some(self.plane_rows(planes, r, grid, self.lanes(ctx))?)
            }
            _ => None,
        };
        let wsg = (kernel != HeadKernel::Point).then_some(&self.wsg);
        let mut a = Args::new();
        let push = Push {
            dst: a.write(&out),
            acts: a.read_opt(rows.as_ref()),
            wsg: a.read_opt(wsg),
            ..self.inputs(&mut a, planes, points, self.push(m, 0, r, grid))
        };
        match kernel {
            HeadKernel::Point => {
                ctx.launch(Shader::TriplaneMlp, &push, a.spec(&self.spec()).flops(flops), grid_1d(m as u64, WG))?
            }
            _ => {
                let lanes = self.lanes(ctx);
                let (spec, per_group) = self.sg_spec(lanes);
                let groups = grid_1d(m.div_ceil(per_group) as u64, 1);
                match self.sg_windows(ctx, planes, r, lanes) {
                    Some(plane_windows) => {
                        let tensors: &[&Tensor] =
                            if plane_windows { &[&self.wsg, &self.params, planes] } else { &[&self.wsg, &self.params] };
                        for t in tensors {
                            a.uniform_range(*t, 0, (t.numel() * 4) as u64);
                        }
                        let mut spec = spec.to_vec();
                        spec.extend([plane_windows as u32, rows.is_some() as u32]);
                        ctx.launch(Shader::TriplaneMlpSgw, &push, a.spec(&spec).flops(flops), groups)?
                    }
                    None => ctx.launch(Shader::TriplaneMlpSg, &push, a.spec(&spec).flops(flops), groups)?,
                }
            }
        }
        Ok(self.recorded(planes, points, m, grid, out))
    }

    /// `out` with the tape's record of the query (inputs: planes, packed params[, points]).
    fn recorded(&self, planes: &Tensor, points: Option<&Tensor>, m: usize, grid: (u32, f32), out: Tensor) -> Tensor {
        let mut inputs = vec![planes, &self.params];
        inputs.extend(points);
        record(&inputs, out, || {
            Box::new(HeadBwd {
                head: self.detached(),
                planes: planes.detach(),
                points: points.map(|t| t.detach()),
                m,
                grid,
            })
        })
    }

    /// The texel forward into `out`: texel slot 0 the packed params, slot 1 the planes
    /// channel-last [3, R, R, C] (one permute) or, in grid mode, the rows of the texel proj pass
    /// (`triplane_mlp_t_proj`, plain layout) made from them.
    #[allow(clippy::too_many_arguments)]
    fn texel_forward(
        &self,
        planes: &Tensor,
        r: usize,
        points: Option<&Tensor>,
        m: usize,
        grid: (u32, f32),
        out: &Tensor,
        flops: u64,
    ) -> Result<()> {
        let ctx = planes.ctx();
        let (c, h) = (self.channels, self.hidden);
        let tp = texel_points(h);
        let cl = permute(&planes.detach(), &[0, 2, 3, 1])?;
        let rows = match grid.0 {
            0 => None,
            n => {
                let nn = (n as usize + 1).pow(2);
                let rows = Tensor::empty(ctx, [3, nn, h], DType::F32)?;
                let mut a = self.texel_args(Some(&cl))?;
                let push = Push { dst: a.write(&rows), ..self.push(3 * nn, 0, r, grid) };
                // The proj pass has no FACTORED constant.
                let spec = &self.texel_spec(false)[..5];
                let flops = (3 * nn * (2 * c * h + 8 * c)) as u64;
                let invocations = 3 * nn.div_ceil(tp);
                ctx.launch(
                    Shader::TriplaneMlpTProj,
                    &push,
                    a.spec(spec).flops(flops),
                    grid_1d(invocations as u64, WG),
                )?;
                Some(rows)
            }
        };
        let mut a = self.texel_args(Some(rows.as_ref().unwrap_or(&cl)))?;
        let push = Push { dst: a.write(out), points: a.read_opt(points), ..self.push(m, 0, r, grid) };
        let spec = self.texel_spec(rows.is_some());
        ctx.launch(Shader::TriplaneMlpT, &push, a.spec(&spec).flops(flops), grid_1d(m.div_ceil(tp) as u64, WG))?;
        Ok(())
    }

    /// Arguments of a texel pass: the packed params bound as texel slot 0 and `slot1` (the
    /// channel-last planes or the proj rows) as slot 1; no texels without `slot1` (the other
    /// backward passes).
    fn texel_args<'a>(&'a self, slot1: Option<&'a Tensor>) -> Result<Args<'a>> {
        let mut a = Args::new();
        if let Some(t) = slot1 {
            a.texel(&self.params)?;
            a.texel(t)?;
        }
        Ok(a)
    }

    /// The texel passes' specialisation: WG, C, H, K, TP and FACTORED.
    fn texel_spec(&self, factored: bool) -> [u32; 6] {
        let [wg, c, h, k] = self.spec();
        [wg, c, h, k, texel_points(self.hidden) as u32, factored as u32]
    }

    /// Whether the texel forward (`triplane_mlp_t`) applies: a CPU device with texel buffers, C
    /// and H multiples of 4 (rows and biases start on texels), K ≤ 4 (b3 is one texel) and the
    /// planes within `maxTexelBufferElements`.
    pub fn texel_applies(&self, planes: &Tensor) -> bool {
        let ctx = planes.ctx();
        cpu_windows(ctx)
            && !ctx.tuning().window_heads
            && self.channels % 4 == 0
            && self.hidden % 4 == 0
            && self.head.outputs() <= 4
            && (planes.numel() as u64).div_ceil(4) <= ctx.caps().max_texels
    }

    fn detached(&self) -> PackedHead {
        PackedHead { params: self.params.detach(), wsg: self.wsg.clone(), ..*self }
    }

    /// The proj pass: P [3, (N+1)², H], plane pl's share of layer 0 at each pair of grid
    /// coordinates (see glsl/triplane_mlp.comp).
    /// `lanes`: the sg pass's subgroup size (rows lane-major when it divides H), or 1 (plain).
    fn plane_rows(&self, planes: &Tensor, res: usize, grid: (u32, f32), lanes: u32) -> Result<Tensor> {
        let n1 = grid.0 as usize + 1;
        let count = 3 * n1 * n1;
        let rows = Tensor::empty(planes.ctx(), [3, n1 * n1, self.hidden], DType::F32)?;
        let mut a = Args::new();
        let push = Push { dst: a.write(&rows), ..self.inputs(&mut a, planes, None, self.push(count, 0, res, grid)) };
        let flops = (count * (2 * self.channels * self.hidden + 8 * self.channels)) as u64;
        // LANES (spec constant 4) picks the rows' layout (lane-major when it divides H; see the
        // shader).
        let [wg, c, h, k] = self.spec();
        let spec = [wg, c, h, k, lanes];
        planes.ctx().launch(Shader::TriplaneMlpProj, &push, a.spec(&spec).flops(flops), grid_1d(count as u64, WG))?;
        Ok(rows)
    }

    /// The subgroup size the sg passes are specialised for: the device's, or half of it for
    /// `SubgroupFallback` (so the shader takes its one-point-per-invocation path).
    fn lanes(&self, ctx: &crate::Context) -> u32 {
        let lanes = ctx.caps().subgroup_size;
        if self.kernel == HeadKernel::SubgroupFallback {
            lanes.max(2) / 2
        } else {
            lanes
        }
    }

    /// The sg forward's specialisation (WG, C, H, K, LANES, TM) and its points per work group:
    /// TM points per subgroup, so that a lane's accumulators (TM × ⌈H / LANES⌉) stay near 32.
    fn sg_spec(&self, lanes: u32) -> ([u32; 6], usize) {
        let lanes = lanes.clamp(1, WG);
        let tn = (self.hidden as u32).div_ceil(lanes);
        let tm = (32 / tn).clamp(1, 8);
        let spec = [WG, self.channels as u32, self.hidden as u32, self.head.outputs() as u32, lanes, tm];
        (spec, ((WG / lanes) * tm) as usize)
    }

    /// Whether the sg forward runs as `triplane_mlp_sgw` (uniform windows, see
    /// glsl/include/window.glsl): `None` without windows on this device, for the fallback
    /// kernel, or when wsg or the parameters exceed a window; `Some(true)` when the planes fit
    /// the windows left too and every aligned group of `lanes` channels lies in one window
    /// (`lanes`·R² divides a window; the small config's 3 × 32 × 32² planes fill six).
    fn sg_windows(&self, ctx: &Context, planes: &Tensor, res: usize, lanes: u32) -> Option<bool> {
        let floats = WINDOW_FLOATS;
        let ok = self.kernel == HeadKernel::Subgroup
            && ctx.caps().uniform_slots >= UNIFORM_SLOTS
            && self.wsg.numel() <= floats
            && self.params.numel() <= floats;
        let group = lanes as usize * res * res;
        let planes_fit = planes.numel() <= (UNIFORM_SLOTS as usize - 2) * floats && floats % group == 0;
        ok.then_some(planes_fit)
    }

    fn spec(&self) -> [u32; 4] {
        [WG, self.channels as u32, self.hidden as u32, self.head.outputs() as u32]
    }

    /// `base` with the planes, the points (if any) and the parameters bound read-only.
    fn inputs<'a>(&'a self, a: &mut Args<'a>, planes: &'a Tensor, points: Option<&'a Tensor>, base: Push) -> Push {
        Push { planes: a.read(planes), points: a.read_opt(points), params: a.read(&self.params), ..base }
    }

    /// The push block's sizes for `m` points from `first` (addresses 0, filled through `Args`).
    fn push(&self, m: usize, first: usize, res: usize, grid: (u32, f32)) -> Push {
        Push {
            m: m as u32,
            first: first as u32,
            res: res as u32,
            grid_n: grid.0,
            grid_scale: grid.1,
            transform: self.head.transform(),
            ..Default::default()
        }
    }

    /// Gradients of the head's output with respect to the planes, the packed parameters and the
    /// points, for upstream gradient `gy` [M, K]; each only where `needs` says so.
    ///
    /// Per chunk of points: the `save` pass stores features, activations and
    /// D3 = gy·transform', the `bwd` pass back-propagates to D2, D1, D0, scatters d(features)
    /// into d(planes) and writes d(points); the weight gradients are then GEMMs
    /// (dWₗ = Dₗᵀ·Aₗ₋₁ per block of SPLIT_K points, fixed order; `weight_grad`) and the bias
    /// gradients column sums. The scatter sums in
    /// 64-bit fixed point (`Context::deterministic_scatter`: bit-identical from run to run, each
    /// contribution rounded to 2^-32) or, on devices without 64-bit atomics or with
    /// `cas_atomics`, with float compare-and-swap (order-dependent last bits).
    fn grads(
        &self,
        planes: &Tensor,
        points: Option<&Tensor>,
        m: usize,
        grid: (u32, f32),
        gy: &Tensor,
        needs: Needs,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let r = self.check_planes(planes)?;
        let (f, h, k) = (3 * self.channels, self.hidden, self.head.outputs());
        gy.expect_dtype(OP, DType::F32)?;
        gy.expect_shape(OP, &[m, k])?;
        let ctx = planes.ctx();
        // d planes: summed in 64-bit fixed point where the device can (deterministic), else with
        // float compare-and-swap straight into the f32 gradient.
        let fixed = ctx.deterministic_scatter();
        let acc = match needs.planes && fixed {
            true => {
                let b = ctx.alloc(8 * planes.numel() as u64, "triplane_mlp d planes (fixed point)")?;
                ctx.fill(&b, 0)?;
                Some(b)
            }
            false => None,
        };
        let mut dplanes = match needs.planes && !fixed {
            true => Some(Tensor::zeros(ctx, planes.shape().clone(), DType::F32)?),
            false => None,
        };
        let dpoints = match (needs.points, points) {
            (true, Some(p)) => Some(Tensor::empty(ctx, p.shape().clone(), DType::F32)?),
            _ => None,
        };
        let mut dparams: Option<Tensor> = None;
        let per_point = 4 * (f + 6 * h + k);
        let chunk = (ctx.tuning().scratch_bytes / per_point).clamp(1, m.max(1));
        let chunk = if chunk > SPLIT_K { chunk / SPLIT_K * SPLIT_K } else { chunk };
        // The texel save and bwd passes where the texel forward would run (with the fixed-point
        // scatter); they read the planes channel-last. The bwd pass adds as TriplaneMlpBwd does.
        let texel_bwd =
            fixed && matches!(self.kernel, HeadKernel::Auto | HeadKernel::Texel) && self.texel_applies(planes);
        let cl = if texel_bwd { Some(permute(&planes.detach(), &[0, 2, 3, 1])?) } else { None };
        let bwd = match (texel_bwd, fixed) {
            (true, _) => Shader::TriplaneMlpBwdT,
            (false, true) => Shader::TriplaneMlpBwd,
            (false, false) => Shader::TriplaneMlpBwdCas,
        };
        let mut first = 0;
        let wsg = (self.kernel != HeadKernel::Point).then_some(&self.wsg);
        while first < m {
            let mc = chunk.min(m - first);
            let acts = Tensor::empty(ctx, mc * (f + 3 * h), DType::F32)?;
            let grads = Tensor::empty(ctx, mc * (3 * h + k), DType::F32)?;
            let groups = grid_1d(mc as u64, WG);
            let mut a = self.texel_args(cl.as_ref())?;
            let push = Push {
                acts: a.write(&acts),
                grads: a.write(&grads),
                gy: a.read(gy),
                wsg: a.read_opt(wsg),
                ..self.inputs(&mut a, planes, points, self.push(mc, first, r, grid))
            };
            if cl.is_some() {
                // The texel save pass (sampled features also in grid mode: no proj rows).
                let groups = grid_1d(mc.div_ceil(texel_points(h)) as u64, WG);
                ctx.launch(Shader::TriplaneMlpTSave, &push, a.spec(&self.texel_spec(false)), groups)?;
            } else if self.kernel == HeadKernel::Point {
                ctx.launch(Shader::TriplaneMlpSave, &push, a.spec(&self.spec()), groups)?;
            } else {
                let (spec, per_group) = self.sg_spec(self.lanes(ctx));
                ctx.launch(Shader::TriplaneMlpSgSave, &push, a.spec(&spec), grid_1d(mc.div_ceil(per_group) as u64, 1))?;
            }
            let mut a = self.texel_args(cl.as_ref())?;
            let push = Push {
                acts: a.read(&acts),
                grads: a.write(&grads),
                dplanes: if fixed { a.write_opt(acc.as_ref()) } else { a.write_opt(dplanes.as_ref()) },
                dpoints: a.write_opt(dpoints.as_ref()),
                ..self.inputs(&mut a, planes, points, self.push(mc, first, r, grid))
            };
            ctx.launch(bwd, &push, a.spec(&self.spec()), groups)?;
            if needs.params {
                // Layer l's D (in `grads`) and its input X (in `acts`): (first column, width) of
                // each planar [mc, ·] block.
                let layers =
                    [((0, h), (0, f)), ((h, h), (f, h)), ((2 * h, h), (f + h, h)), ((3 * h, k), (f + 2 * h, h))];
                let mut parts = Vec::with_capacity(8);
                for ((dc, p), (xc, q)) in layers {
                    let (dw, db) = weight_grad(
                        Block { t: &grads, off: dc * mc, cols: p },
                        Block { t: &acts, off: xc * mc, cols: q },
                        mc,
                    )?;
                    parts.push(dw);
                    parts.push(db);
                }
                let refs: Vec<&Tensor> = parts.iter().collect();
                let packed = concat(&refs, 0)?;
                dparams = Some(match dparams {
                    None => packed,
                    Some(acc) => add(&acc, &packed)?,
                });
            }
            first += mc;
        }
        if let Some(acc) = &acc {
            let out = Tensor::empty(ctx, planes.shape().clone(), DType::F32)?;
            let n = planes.numel();
            let mut a = Args::new();
            let push = Push { dplanes: a.read(acc), dst: a.write(&out), m: n as u32, ..Default::default() };
            ctx.launch(Shader::TriplaneMlpFixed, &push, a.spec(&self.spec()), grid_1d(n as u64, WG))?;
            dplanes = Some(out);
        }
        Ok((dplanes, dparams, dpoints))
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

/// W0, W1 and W2 of packed head parameters in the sg passes' layout: per layer [input][lane][t]
/// holding W[lane + lanes·t, input] (zero for units ≥ H), so that a lane's weights of one input
/// are adjacent (glsl/triplane_mlp.comp `load_units`). Built once per `PackedHead` on the device
/// from the detached parameters (a few thousand values).
fn sg_weights(params: &Tensor, channels: usize, h: usize, lanes: u32) -> Result<Tensor> {
    let f = 3 * channels;
    let lanes = lanes.clamp(1, WG) as usize;
    let tn = h.div_ceil(lanes);
    let params = params.detach();
    let mut parts = Vec::new();
    for (off, nin) in [(0, f), (h * f + h, h), (h * f + h + h * h + h, h)] {
        let w = reshape(&slice(&params, 0, off, h * nin)?, [h, nin])?;
        let w = if tn * lanes > h {
            let pad = Tensor::zeros(params.ctx(), [tn * lanes - h, nin], DType::F32)?;
            concat(&[&w, &pad], 0)?
        } else {
            w
        };
        let w = permute(&reshape(&w, [tn, lanes, nin])?, &[2, 1, 0])?;
        parts.push(reshape(&w, [nin * lanes * tn])?);
    }
    concat(&parts.iter().collect::<Vec<_>>(), 0)
}

/// Points per invocation of the texel forward: TP · H accumulators near 64. Each weight texel
/// serves TP points, but lavapipe's compile time grows faster than TP (small config, H = 32: TP 1 /
/// 2 / 4 / 8 compile in 0.35 / 0.6–0.7 / 1.6–1.8 / 5.2–5.5 s per kernel; TP 4 ran the grid ~25%
/// faster than TP 2 and cost a cold reconstruct 6.1–7.6 s against 5.2 s).
fn texel_points(hidden: usize) -> usize {
    (64 / hidden).clamp(1, 8)
}

/// Rows per block of a weight gradient's sum over query points (see [`weight_grad`]); the
/// backward's chunks of points are multiples of it.
const SPLIT_K: usize = 4096;

/// A planar block of the backward's scratch: rows of `cols` floats from element `off` of `t`.
#[derive(Clone, Copy)]
struct Block<'a> {
    t: &'a Tensor,
    off: usize,
    cols: usize,
}

/// (dW, db) = (Dᵀ·X [p·q] flat, Σ_rows D [p]) for D [m, p] and X [m, q] read in place from
/// their planar blocks: dW summed per block of SPLIT_K rows (one batched GEMM) and then over the
/// blocks by a tree reduction (a single f32 accumulator over every query point, 1.2M at the
/// paper's 200K eikonal points, drifts by percents from the f64 sum: tests/train_jax.rs,
/// docs/training-checks.md); db by `sum_cols` over the block where it lies. One strided copy each
/// puts D and X in the `linear` layout the GEMM reads (Dᵀ [p, rows], Xᵀ [q, rows] per block):
/// no slices of the scratch, no further transposes, the same sums as before in the same order.
fn weight_grad(d: Block, x: Block, m: usize) -> Result<(Tensor, Tensor)> {
    let ctx = d.t.ctx();
    let (p, q) = (d.cols, x.cols);
    let blocks = m / SPLIT_K;
    let body = blocks * SPLIT_K;
    let mut dw: Option<Tensor> = None;
    for (r0, rows, nb) in [(0, SPLIT_K, blocks), (body, m - body, usize::from(body < m))] {
        if nb == 0 {
            continue;
        }
        let dt = Tensor::empty(ctx, [nb, p, rows], DType::F32)?;
        let src = View { offset: d.off + r0 * p, strides: &[rows * p, 1, p] };
        copy_strided(d.t, src, &dt, View { offset: 0, strides: &[p * rows, rows, 1] }, &[nb, p, rows], false)?;
        let xt = Tensor::empty(ctx, [nb, q, rows], DType::F32)?;
        let src = View { offset: x.off + r0 * q, strides: &[rows * q, 1, q] };
        copy_strided(x.t, src, &xt, View { offset: 0, strides: &[q * rows, rows, 1] }, &[nb, q, rows], false)?;
        let g = gemm(&dt, &xt, None, &GemmOpts { trans_b: true, ..Default::default() })?;
        let s = if nb > 1 { sum_cols(OP, &g, None, 1, nb, p * q)? } else { reshape(&g, [p * q])? };
        dw = Some(match dw {
            None => s,
            Some(a) => add(&a, &s)?,
        });
    }
    let dw = dw.ok_or_else(|| Error::invalid(OP, "no points"))?;
    Ok((dw, sum_cols_at(OP, d.t, d.off, None, 1, m, p)?))
}

push_block! {
    /// Mirrors `Push` in glsl/triplane_mlp.comp (one block for the fwd, save and bwd passes).
    struct Push {
        planes: u64,
        points: u64,
        params: u64,
        dst: u64,
        acts: u64,
        grads: u64,
        gy: u64,
        dplanes: u64,
        dpoints: u64,
        wsg: u64,
        m: u32,
        first: u32,
        res: u32,
        grid_n: u32,
        grid_scale: f32,
        transform: u32,
    }
}

/// Which input gradients a backward computes.
#[derive(Clone, Copy)]
struct Needs {
    planes: bool,
    params: bool,
    points: bool,
}

/// The tape's record of one head query: inputs (planes, packed params[, points]).
struct HeadBwd {
    head: PackedHead,
    planes: Tensor,
    points: Option<Tensor>,
    m: usize,
    grid: (u32, f32),
}

impl Backward for HeadBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let want = Needs { planes: needs[0], params: needs[1], points: needs.get(2).copied().unwrap_or(false) };
        let (dplanes, dparams, dpoints) =
            self.head.grads(&self.planes, self.points.as_ref(), self.m, self.grid, gy, want)?;
        let mut out = vec![dplanes, dparams];
        if self.points.is_some() {
            out.push(dpoints);
        }
        Ok(out)
    }
    fn name(&self) -> &'static str {
        OP
    }
}
