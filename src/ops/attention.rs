//! `glsl/attention.comp`: flash-style multi-head scaled-dot-product attention, forward and
//! backward (FlashAttention-2 split: delta = rowsum(dO∘O), one pass over key blocks for dK/dV,
//! one over query blocks for dQ). Memory is linear in the sequence lengths: the score matrix is
//! never stored; the forward saves the per-row logsumexp for the backward.

use crate::autodiff::{record, Backward};
use crate::gpu::{cpu_windows, grid_1d, push_block, Args, Shader, WINDOW_FLOATS};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/attention.comp.
    struct Push {
        q: u64,
        k: u64,
        v: u64,
        o: u64,
        lse: u64,
        dout: u64,
        delta: u64,
        g0: u64,
        g1: u64,
        nq: u32,
        nk: u32,
        bh: u32,
        scale: f32,
        head0: u32,
        wk: u32,
    }
}

/// Largest supported head dimension.
pub const MAX_HEAD_DIM: usize = 128;
/// Invocations per work group (at least one subgroup); each owns `fwd_rows` query rows in the
/// forward, `bwd_rows` queries (dQ) or keys (dK/dV) in the backward.
const WG: u32 = 64;
/// Query rows per invocation of the forward (`RQ` in glsl/attention.comp) at head dim `d`:
/// each broadcast element of a streamed key or value row then feeds that many FMAs, which is
/// what binds the kernel on lavapipe. `cargo bench --bench attention` (4 heads × 1024 tokens,
/// D = 64): 1 / 2 / 4 / 8 rows ran at 2.2 / 3.3 / 7.0 / 10.3 GFLOP/s, our GEMM at 5.2–5.7 in
/// the same runs. The registers (2·RQ·D floats) and the unrolled code grow with RQ·D, and so
/// does compilation. The buffer-reference kernel (long sequences on CPU devices, every GPU)
/// keeps RQ·D ≤ 512: with `DIMER_DISABLE_UNIFORM=1` 8 rows ran 130–160 ms, 4 rows 138–195 ms.
fn fwd_rows(d: usize) -> usize {
    (512 / d.max(1)).clamp(1, 8)
}

/// [`fwd_rows`] of the windowed kernel (`attention_fwd_w`, CPU devices, what a first `dimer
/// reconstruct` compiles): RQ·D ≤ 256. At D = 64, 8 rows took 4.8–7.5 s to compile on
/// lavapipe, 4 rows 1.7–2.9 s, and loading it from Mesa's cache 330–450 vs 125–170 ms; in the
/// small reconstruct 4 rows also ran faster (1.20–1.22 vs 1.42–1.56 s warm, alternating; the
/// isolated bench above ~15% slower, best 76 vs 65 ms), and its first run fell from 12.0–14.5
/// s to 8.4–10.9 s.
fn fwd_rows_windowed(d: usize) -> usize {
    (256 / d.max(1)).clamp(1, 8)
}

/// [`fwd_rows`] of the texel kernel (`attention_fwd_t`, CPU devices with texel buffers): RQ·D ≤
/// 128. At D = 64, 2 rows compile in 0.63 s on lavapipe against 1.39 s for 4 (fresh caches), run
/// the small reconstruct's attention as fast (profiled 424 vs 414 ms) and the bench 7% slower
/// (46.6–46.8 vs 42.7–43.8 ms): the compile is on a first run's path, the 7% is not.
fn fwd_rows_texel(d: usize) -> usize {
    (128 / d.max(1)).clamp(1, 8)
}

/// Rows per invocation of the backward's dQ and dK/dV passes, which keep three and four
/// vectors per row in registers: RQ·D ≤ 256, at most 4.
fn bwd_rows(d: usize) -> usize {
    (256 / d.max(1)).clamp(1, 4)
}
/// Threads per group of the delta pass.
const WG_DELTA: u32 = 256;

/// Sizes of one attention problem.
#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    h: usize,
    nq: usize,
    nk: usize,
    d: usize,
    /// Subgroup size (rows stream through subgroup broadcasts) and rows per group.
    sg: u32,
    wg: u32,
    /// D % 4 == 0 and q, k, v (and, in the backward, dO) 16-byte aligned: the row passes move
    /// whole rows as vec4s (spec constant VEC4; their outputs are fresh, aligned buffers).
    vec4: bool,
}

impl Dims {
    fn bh(&self) -> usize {
        self.b * self.h
    }
    /// The push block's sizes and scale, addresses 0 (filled in through `Args`).
    fn push(&self, scale: f32) -> Push {
        Push { nq: self.nq as u32, nk: self.nk as u32, bh: self.bh() as u32, scale, ..Default::default() }
    }
    /// Specialisation constants of the row passes: WG, HD, SG and `rq` rows per invocation.
    fn spec(&self, rq: usize) -> [u32; 5] {
        [self.wg, self.d as u32, self.sg, rq as u32, self.vec4 as u32]
    }
    /// Groups for `rows` rows per head: x = row blocks, y + 65535·z = head.
    fn groups(&self, rows: usize) -> [u32; 3] {
        let bh = self.bh() as u32;
        let (y, z) = if bh <= 65535 { (bh, 1) } else { (65535, bh.div_ceil(65535)) };
        [(rows as u32).div_ceil(self.wg), y, z]
    }
}

/// Heads per dispatch of a windowed row pass (`attention_*_w`) streaming rows of `n` × D per
/// head, `None` where it does not apply: off CPU devices (elsewhere windows are not what binds
/// attention), without uniform windows, when a row could straddle two windows (D must divide a
/// window), when a head's rows do not start at the device's uniform-offset alignment, or when
/// the two streamed matrices of one head need more than the slots (n·D > 7 windows).
fn window_heads(ctx: &crate::Context, dm: &Dims, n: usize) -> Option<usize> {
    let aligned = (n * dm.d * 4) as u64 % ctx.caps().uniform_align == 0;
    if !cpu_windows(ctx) || WINDOW_FLOATS % dm.d != 0 || !aligned {
        return None;
    }
    let slots = ctx.caps().uniform_slots as usize;
    let wk = (n * dm.d).div_ceil(WINDOW_FLOATS);
    let heads = slots / (2 * wk);
    (heads > 0).then_some(heads)
}

/// One row pass of attention (fwd, dK/dV or dQ) in its three kernels: the texel variant where
/// it applies, else the windowed one, else the buffer-reference one.
struct RowPass<'a> {
    /// The `_t`, `_w` and buffer-reference shaders.
    shaders: [Shader; 3],
    /// The two matrices the pass streams (fwd, dQ: k and v; dK/dV: q and dO), [BH, n, D] each.
    streams: [&'a Tensor; 2],
    /// Rows each of them has per head.
    n: usize,
    /// Rows the pass owns per head (queries or keys), `rq[i]` per invocation of shader i.
    owned: usize,
    rq: [usize; 3],
    flops_per_head: u64,
}

impl<'a> RowPass<'a> {
    /// Launches the pass for all heads; `push` fills the addresses (the windowed variant sets
    /// head0 and wk).
    fn launch(&self, dm: &Dims, push: impl Fn(&mut Args<'a>) -> Push) -> Result<()> {
        if self.texels(dm, &push)? || self.windows(dm, &push)? {
            return Ok(());
        }
        let rq = self.rq[2];
        let mut a = Args::new();
        let p = push(&mut a);
        let a = a.spec(&dm.spec(rq)).flops(self.flops_per_head * dm.bh() as u64);
        self.streams[0].ctx().launch(self.shaders[2], &p, a, dm.groups(self.owned.div_ceil(rq)))?;
        Ok(())
    }

    /// The texel variant, with the streamed matrices bound as uniform texel buffers 0 and 1,
    /// where that applies: CPU devices with the texel binding, D % 4 == 0 (a texel is 4 elements
    /// of a row, so every head's rows start on a texel), both buffers within
    /// `maxTexelBufferElements`, and not `ContextOptions::window_attention`. `Ok(false)`:
    /// nothing launched.
    fn texels(&self, dm: &Dims, push: &impl Fn(&mut Args<'a>) -> Push) -> Result<bool> {
        let ctx = self.streams[0].ctx();
        let fits = self.streams.iter().all(|t| t.buffer().size() / 16 <= ctx.caps().max_texels);
        if !cpu_windows(ctx) || ctx.tuning().window_attention || dm.d % 4 != 0 || !fits {
            return Ok(false);
        }
        let rq = self.rq[0];
        let mut a = Args::new();
        for t in self.streams {
            a.texel(t)?;
        }
        let p = push(&mut a);
        let a = a.spec(&dm.spec(rq)).flops(self.flops_per_head * dm.bh() as u64);
        ctx.launch(self.shaders[0], &p, a, dm.groups(self.owned.div_ceil(rq)))?;
        Ok(true)
    }

    /// The windowed variant over groups of heads, the streamed matrices in uniform windows:
    /// slots [0, G·wk) the first one's rows of the group's G heads, wk windows per head, then the
    /// second's. `Ok(false)`: `window_heads` says no, nothing launched.
    fn windows(&self, dm: &Dims, push: &impl Fn(&mut Args<'a>) -> Push) -> Result<bool> {
        let ctx = self.streams[0].ctx();
        let Some(heads) = window_heads(ctx, dm, self.n) else { return Ok(false) };
        let rq = self.rq[1];
        let head_floats = self.n * dm.d;
        let wk = head_floats.div_ceil(WINDOW_FLOATS);
        for h0 in (0..dm.bh()).step_by(heads) {
            let g = heads.min(dm.bh() - h0);
            let mut a = Args::new();
            for t in self.streams {
                for h in h0..h0 + g {
                    a.uniform_range(t, (h * head_floats * 4) as u64, (head_floats * 4) as u64);
                }
            }
            let p = Push { head0: h0 as u32, wk: wk as u32, ..push(&mut a) };
            let a = a.spec(&dm.spec(rq)).flops(self.flops_per_head * g as u64);
            ctx.launch(self.shaders[1], &p, a, [(self.owned.div_ceil(rq) as u32).div_ceil(dm.wg), g as u32, 1])?;
        }
        Ok(true)
    }
}

fn shape_err(expected: String, got: &Tensor) -> Error {
    Error::Shape { op: "attention", expected, got: got.dims().to_vec() }
}

/// Validates q [B,H,Nq,D], k and v [B,H,Nk,D] (f32) and returns the sizes.
fn check(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Dims> {
    for t in [q, k, v] {
        t.expect_dtype("attention", DType::F32)?;
    }
    let &[b, h, nq, d] = q.dims() else {
        return Err(shape_err("q as [B, H, Nq, D]".into(), q));
    };
    let &[kb, kh, nk, kd] = k.dims() else {
        return Err(shape_err(format!("k as [{b}, {h}, Nk, {d}]"), k));
    };
    if (kb, kh, kd) != (b, h, d) {
        return Err(shape_err(format!("k as [{b}, {h}, Nk, {d}]"), k));
    }
    v.expect_shape("attention", k.dims())?;
    if b == 0 || h == 0 || nq == 0 || nk == 0 || d == 0 {
        return Err(shape_err("non-empty [B, H, Nq, D] and [B, H, Nk, D]".into(), q));
    }
    if d > MAX_HEAD_DIM {
        return Err(shape_err(format!("head dim D <= {MAX_HEAD_DIM}"), q));
    }
    let sg = q.ctx().caps().subgroup_size.max(1);
    let vec4 = d % 4 == 0 && [q, k, v].iter().all(|t| t.addr() % 16 == 0);
    let dims = Dims { b, h, nq, nk, d, sg, wg: WG.max(sg), vec4 };
    // Kernels index within one head in 32 bits (heads are reached by 64-bit pointer offsets).
    let n = nq.max(nk);
    let too_big = dims.bh().checked_mul(n).is_none_or(|x| x > u32::MAX as usize)
        || (n + 64) * d > i32::MAX as usize
        || n.div_ceil(dims.wg as usize) > 65535;
    if too_big {
        return Err(shape_err(format!("B·H·N < 2^32, N·D < 2^31 and N <= {}", 65535 * dims.wg as usize), q));
    }
    Ok(dims)
}

/// Loop iterations the kernels spend besides one per streamed row.
const LOOP_OVERHEAD: usize = 535;

/// On drivers that stop every loop of an invocation after a fixed total of iterations
/// (`Caps::max_loop_iterations`, lavapipe's 65,535), the kernels, which loop once per streamed
/// row plus a few, cap the streamed length there rather than return silently wrong results.
fn check_stream(q: &Tensor, what: &str, n: usize) -> Result<()> {
    if let Some(cap) = q.ctx().caps().max_loop_iterations {
        let max = (cap as usize).saturating_sub(LOOP_OVERHEAD);
        if n > max {
            return Err(Error::invalid(
                "attention",
                format!("{what} = {n} exceeds {max}, this driver's loop-iteration cap for one invocation ({cap})"),
            ));
        }
    }
    Ok(())
}

fn resolve_scale(scale: Option<f32>, d: usize) -> f32 {
    scale.unwrap_or(1.0 / (d as f32).sqrt())
}

/// Forward pass returning the output o [B,H,Nq,D] and the per-row logsumexp of the scaled
/// scores, lse [B,H,Nq] (natural log), which the backward needs. Records nothing on a tape.
pub fn attention_fwd(q: &Tensor, k: &Tensor, v: &Tensor, scale: Option<f32>) -> Result<(Tensor, Tensor)> {
    let dm = check(q, k, v)?;
    check_stream(q, "Nk", dm.nk)?;
    let scale = resolve_scale(scale, dm.d);
    let ctx = q.ctx();
    let o = Tensor::empty(ctx, q.shape().clone(), DType::F32)?;
    let lse = Tensor::empty(ctx, [dm.b, dm.h, dm.nq], DType::F32)?;
    let pass = RowPass {
        shaders: [Shader::AttentionFwdT, Shader::AttentionFwdW, Shader::AttentionFwd],
        streams: [k, v],
        n: dm.nk,
        owned: dm.nq,
        rq: [fwd_rows_texel(dm.d), fwd_rows_windowed(dm.d), fwd_rows(dm.d)],
        flops_per_head: (4 * dm.nq * dm.nk * dm.d) as u64,
    };
    pass.launch(&dm, |a| Push {
        q: a.read(q),
        k: a.read(k),
        v: a.read(v),
        o: a.write(&o),
        lse: a.write(&lse),
        ..dm.push(scale)
    })?;
    Ok((o, lse))
}

/// softmax(q·kᵀ·scale)·v per batch and head. q: [B,H,Nq,D], k, v: [B,H,Nk,D] f32, D ≤ 128;
/// `scale` defaults to 1/√D. Differentiable in q, k and v.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: Option<f32>) -> Result<Tensor> {
    let (o, lse) = attention_fwd(q, k, v, scale)?;
    let saved = o.detach();
    Ok(record(&[q, k, v], o, || {
        Box::new(AttentionBwd { q: q.detach(), k: k.detach(), v: v.detach(), o: saved, lse, scale })
    }))
}

/// Gradients of attention for one upstream gradient; `None` where not requested.
pub struct AttentionGrads {
    pub dq: Option<Tensor>,
    pub dk: Option<Tensor>,
    pub dv: Option<Tensor>,
}

/// The backward kernels on their own: given the forward's inputs, its output `o` and `lse`
/// (from [`attention_fwd`]) and d(loss)/d(o), returns dq, dk, dv. `need_q` / `need_kv` skip
/// the dQ pass or the dK/dV pass (dK and dV come from one pass).
#[allow(clippy::too_many_arguments)]
pub fn attention_bwd(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
    scale: Option<f32>,
    need_q: bool,
    need_kv: bool,
) -> Result<AttentionGrads> {
    let mut dm = check(q, k, v)?;
    dm.vec4 &= dout.addr() % 16 == 0;
    check_stream(q, "Nk", dm.nk)?;
    check_stream(q, "Nq", dm.nq)?;
    let scale = resolve_scale(scale, dm.d);
    for t in [o, lse, dout] {
        t.expect_dtype("attention", DType::F32)?;
    }
    o.expect_shape("attention", q.dims())?;
    dout.expect_shape("attention", q.dims())?;
    lse.expect_shape("attention", &[dm.b, dm.h, dm.nq])?;
    let ctx = q.ctx();
    let mut grads = AttentionGrads { dq: None, dk: None, dv: None };
    if !need_q && !need_kv {
        return Ok(grads);
    }
    let delta = Tensor::empty(ctx, [dm.b, dm.h, dm.nq], DType::F32)?;
    let rows = (dm.bh() * dm.nq) as u64;
    let mut a = Args::new();
    let push = Push { o: a.read(o), dout: a.read(dout), delta: a.write(&delta), ..dm.push(scale) };
    let a = a.spec(&[WG_DELTA, dm.d as u32, dm.sg]).flops(2 * rows * dm.d as u64);
    ctx.launch(Shader::AttentionBwdDelta, &push, a, grid_1d(rows, WG_DELTA))?;
    // The dK/dV and dQ passes read the same inputs (not o).
    fn inputs<'a>(a: &mut Args<'a>, [q, k, v, lse, dout, delta]: [&'a Tensor; 6], base: Push) -> Push {
        Push {
            q: a.read(q),
            k: a.read(k),
            v: a.read(v),
            lse: a.read(lse),
            dout: a.read(dout),
            delta: a.read(delta),
            ..base
        }
    }
    let saved = [q, k, v, lse, dout, &delta];
    let pairs = (dm.bh() * dm.nq * dm.nk * dm.d) as u64;
    let rq = bwd_rows(dm.d);
    if need_kv {
        let dk = Tensor::empty(ctx, k.shape().clone(), DType::F32)?;
        let dv = Tensor::empty(ctx, k.shape().clone(), DType::F32)?;
        let pass = RowPass {
            shaders: [Shader::AttentionBwdDkdvT, Shader::AttentionBwdDkdvW, Shader::AttentionBwdDkdv],
            streams: [q, dout],
            n: dm.nq,
            owned: dm.nk,
            rq: [rq; 3],
            flops_per_head: 8 * pairs / dm.bh() as u64,
        };
        pass.launch(&dm, |a| Push { g0: a.write(&dk), g1: a.write(&dv), ..inputs(a, saved, dm.push(scale)) })?;
        grads.dk = Some(dk);
        grads.dv = Some(dv);
    }
    if need_q {
        let dq = Tensor::empty(ctx, q.shape().clone(), DType::F32)?;
        let pass = RowPass {
            shaders: [Shader::AttentionBwdDqT, Shader::AttentionBwdDqW, Shader::AttentionBwdDq],
            streams: [k, v],
            n: dm.nk,
            owned: dm.nq,
            rq: [rq; 3],
            flops_per_head: 6 * pairs / dm.bh() as u64,
        };
        pass.launch(&dm, |a| Push { g0: a.write(&dq), ..inputs(a, saved, dm.push(scale)) })?;
        grads.dq = Some(dq);
    }
    Ok(grads)
}

struct AttentionBwd {
    q: Tensor,
    k: Tensor,
    v: Tensor,
    o: Tensor,
    lse: Tensor,
    scale: Option<f32>,
}

impl Backward for AttentionBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let g = attention_bwd(
            &self.q,
            &self.k,
            &self.v,
            &self.o,
            &self.lse,
            gy,
            self.scale,
            needs[0],
            needs[1] || needs[2],
        )?;
        let dk = if needs[1] { g.dk } else { None };
        let dv = if needs[2] { g.dv } else { None };
        Ok(vec![g.dq, dk, dv])
    }
    fn name(&self) -> &'static str {
        "attention"
    }
}
