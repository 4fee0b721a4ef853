//! `glsl/gemm.comp` (+ `glsl/gemm_bias_bwd.comp`): matrix products, forward and backward.
//!
//! All matrices are row-major and contiguous. The kernel computes, per batch b,
//! `C[b] = act(alpha · op(A[b]) · op(B[b]) + bias)` with f32 accumulation, where op(X) is X or
//! Xᵀ. A batch stride of 0 broadcasts a 2-D operand over the batch.
//!
//! * f32 inputs → f32 output (`gemm_f32`), differentiable.
//! * f16 inputs (both A and B f16) → **f32** output (`gemm_f16`: f16 storage, f32 accumulate and
//!   store; bias stays f32). The f16 path is forward-only: calling it on tracked tensors is an
//!   `Error::Invalid`.
//!
//! Backward: dA = alpha·G·op(B)ᵀ and dB = alpha·op(A)ᵀ·G, written with the same kernel and
//! transpose flags; d(bias) = column sums of G; gradients of broadcast operands are summed over
//! the batch. A fused activation is differentiated exactly by splitting the op when anything is
//! tracked: the pre-activation comes from the kernel, the activation from `ops::unary`.

use super::cast::transpose_f16;
use super::layout::{concat, permute, reshape, slice, transpose};
use super::unary::{unary, Unary};
use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{codes, cpu_windows, grid_1d, push_block, Args, Shader, UNIFORM_SLOTS, WINDOW_FLOATS};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Error, Result};

/// Activation fused into the GEMM epilogue.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Act {
    #[default]
    None,
    Relu,
    /// erf form, as PyTorch's default `GELU()`.
    Gelu,
    Silu,
}

impl Act {
    /// `act` in glsl/gemm.comp (include/codes.glsl).
    fn code(self) -> u32 {
        match self {
            Act::None => codes::ACT_IDENTITY,
            Act::Relu => codes::ACT_RELU,
            Act::Gelu => codes::ACT_GELU,
            Act::Silu => codes::ACT_SILU,
        }
    }
    fn unary(self) -> Option<Unary> {
        match self {
            Act::None => None,
            Act::Relu => Some(Unary::Relu),
            Act::Gelu => Some(Unary::Gelu),
            Act::Silu => Some(Unary::Silu),
        }
    }
}

/// Options of [`gemm`]: C = act(alpha · op(A) · op(B) + bias).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GemmOpts {
    /// A is stored [K, M] (per batch) and used transposed.
    pub trans_a: bool,
    /// B is stored [N, K] (per batch) and used transposed.
    pub trans_b: bool,
    pub alpha: f32,
    pub act: Act,
}

impl Default for GemmOpts {
    fn default() -> Self {
        GemmOpts { trans_a: false, trans_b: false, alpha: 1.0, act: Act::None }
    }
}

push_block! {
    /// Mirrors `Push` in glsl/gemm.comp (72 bytes).
    struct Push {
        a: u64,
        b: u64,
        bias: u64,
        c: u64,
        m: u32,
        n: u32,
        k: u32,
        flags: u32,
        batch: u32,
        sa: u32,
        sb: u32,
        sc: u32,
        act: u32,
        alpha: f32,
    }
}

const TRANS_A: u32 = 1;
const TRANS_B: u32 = 2;
const VEC_A: u32 = 4;
const VEC_B: u32 = 8;
const PAIR_B: u32 = 16;

/// How a tensor is read as a stack of matrices: `batch` matrices stored [rows, cols] each
/// (batch 1 with a batched partner = broadcast), used transposed when `trans`.
#[derive(Clone, Copy, Debug)]
struct View {
    batch: usize,
    rows: usize,
    cols: usize,
    trans: bool,
}

impl View {
    fn op_rows(&self) -> usize {
        if self.trans {
            self.cols
        } else {
            self.rows
        }
    }
    fn op_cols(&self) -> usize {
        if self.trans {
            self.rows
        } else {
            self.cols
        }
    }
    fn t(self) -> View {
        View { trans: !self.trans, ..self }
    }
}

/// Tile configuration: the specialization constants of glsl/gemm.comp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Tile {
    wg: u32,
    bm: u32,
    bn: u32,
    tm: u32,
    tn: u32,
    lanes: u32,
}

impl Tile {
    /// `sg_rows` x `sg_cols` subgroups of `lanes`, each owning tm rows and lanes·tn columns.
    fn new(lanes: u32, sg_rows: u32, sg_cols: u32, tm: u32, tn: u32) -> Tile {
        Tile { wg: sg_rows * sg_cols * lanes, bm: sg_rows * tm, bn: sg_cols * lanes * tn, tm, tn, lanes }
    }
}

/// GEMMs below this many multiply-adds (and off the `linear` path) do not get the 32 × 8
/// register tile: its fully unrolled loop costs ~300 ms to create per process even from Mesa's
/// disk cache (seconds to compile cold), more than such a GEMM runs.
const BIG_TILE_MIN_MACS: usize = 1 << 28;

/// Picks the tile for an M x N output (`macs` = batch·M·N·K; `linear`: A and B both read as
/// vec4 along K, the transformer's projections). `over` (the context's `Tuning::gemm_tile`,
/// from `DIMER_GEMM_TILE=sg_rows,sg_cols,tm,tn`) overrides the large-matrix choice.
fn pick_tile(subgroup: u32, over: Option<[u32; 4]>, m: usize, n: usize, macs: usize, linear: bool) -> Tile {
    // Lanes follow the subgroup so that A loads are subgroup-uniform (see the shader).
    let lanes = if subgroup.is_power_of_two() && (1..=128).contains(&subgroup) { subgroup } else { 32 };
    let lanes_n = lanes as usize;
    if m >= 16 && n >= 2 * lanes_n {
        if let Some([r, c, tm, tn]) = over {
            if r * c * lanes <= 1024 {
                return Tile::new(lanes, r, c, tm, tn);
            }
        }
    }
    let sgs = (256 / lanes).max(1); // subgroups per work group for the bigger tiles
    if m >= 32 && n >= 16 * lanes_n && (linear || macs >= BIG_TILE_MIN_MACS) {
        // Register-blocked: 32 rows x 8 columns per lane (measured best on lavapipe, where
        // loads cost far more than the accumulators spilled to the stack).
        Tile::new(lanes, 1, 2, 32, 8)
    } else if m >= 64 && n >= 4 * lanes_n {
        Tile::new(lanes, (sgs / 2).max(1), 2.min(sgs), 8, 4)
    } else if m >= 16 && n >= 2 * lanes_n {
        Tile::new(lanes, (sgs / 2).max(1), 2.min(sgs), 4, 2)
    } else if m < 16 {
        // Short and wide (M = 1 GEMV-like): one row group, columns spread over the work group.
        // Few distinct configurations (each is a pipeline to JIT): tm 1 or 4, sg_cols 1 or 8.
        let tm = if m == 1 { 1 } else { 4 };
        let sg_cols = if n > 2 * lanes_n { 8.min(sgs) } else { 1 };
        Tile::new(lanes, 1, sg_cols, tm, 1)
    } else {
        // Tall and skinny (small N): columns fit in one or two subgroup widths, rows spread.
        Tile::new(lanes, sgs, 1, 4, 1)
    }
}

fn shader_for(op: &'static str, a: &Tensor, b: &Tensor) -> Result<Shader> {
    match a.dtype() {
        DType::F32 => {
            b.expect_dtype(op, DType::F32)?;
            Ok(Shader::GemmF32)
        }
        DType::F16 => {
            b.expect_dtype(op, DType::F16)?;
            Ok(Shader::GemmF16)
        }
        got => Err(Error::DType { op, expected: DType::F32, got }),
    }
}

fn fits_u32(op: &'static str, t: &Tensor) -> Result<()> {
    if t.numel() > u32::MAX as usize {
        return Err(Error::invalid(
            op,
            format!("tensor of {} elements exceeds the 2^32-element index range", t.numel()),
        ));
    }
    Ok(())
}

/// The kernel, unrecorded: C (dims `out_dims`, f32) = act(alpha·op(A)·op(B) + bias).
#[allow(clippy::too_many_arguments)]
fn raw(
    op: &'static str,
    a: &Tensor,
    va: View,
    b: &Tensor,
    vb: View,
    bias: Option<&Tensor>,
    alpha: f32,
    act: Act,
    out_dims: Vec<usize>,
) -> Result<Tensor> {
    let shader = shader_for(op, a, b)?;
    fits_u32(op, a)?;
    fits_u32(op, b)?;
    let (m, k, n) = (va.op_rows(), va.op_cols(), vb.op_cols());
    debug_assert_eq!(k, vb.op_rows());
    let batch = va.batch.max(vb.batch);
    debug_assert_eq!(out_dims.iter().product::<usize>(), batch * m * n);
    let ctx = a.ctx();
    let out = Tensor::empty(ctx, Shape::new(out_dims), DType::F32)?;
    fits_u32(op, &out)?;
    if out.numel() == 0 {
        return Ok(out);
    }
    let esz = a.dtype().size() as u64;
    let align = 4 * esz;
    let mut flags = 0;
    if va.trans {
        flags |= TRANS_A;
    } else if k % 4 == 0 && a.addr() % align == 0 {
        flags |= VEC_A;
    }
    if vb.trans {
        flags |= TRANS_B;
        if k % 4 == 0 && b.addr() % align == 0 {
            flags |= VEC_B;
        }
    }
    let linear = flags & (VEC_A | VEC_B) == VEC_A | VEC_B;
    // The window GEMM: f32, or f16 with K even (read as words of two k's; a plain-layout B is
    // transposed to the `linear` layout first, see `windowed`).
    let f16_words = shader == Shader::GemmF16 && k % 2 == 0;
    let job = Job {
        a,
        b,
        trans_a: va.trans,
        trans_b: vb.trans,
        bias,
        out: &out,
        m,
        n,
        k,
        alpha,
        act,
        batch,
        ba: va.batch,
        bb: vb.batch,
    };
    if job.texeled()? {
        return Ok(out);
    }
    if batch == 1 && !va.trans && (f16_words || shader == Shader::GemmF32) && job.windowed()? {
        return Ok(out);
    }
    let tile = pick_tile(ctx.caps().subgroup_size, ctx.tuning().gemm_tile, m, n, batch * m * n * k, linear);
    // 64-bit loads of B rows: 2 (f32) or 4 (f16) adjacent columns per load.
    let vw = 8 / esz as usize;
    if !vb.trans && n % vw == 0 && b.addr() % 8 == 0 && tile.tn as usize % vw == 0 {
        flags |= PAIR_B;
    }
    // The inner loop, a specialization constant (see PATH in the shader).
    let sg = tile.lanes == ctx.caps().subgroup_size;
    let path = match (flags & VEC_A != 0, sg, flags & VEC_B != 0, flags & PAIR_B != 0) {
        (false, ..) => 0,
        (true, true, true, _) => 5,
        (true, true, false, true) => 4,
        (true, true, false, false) => 3,
        (true, false, true, _) => 1,
        (true, false, false, _) => 2,
    };
    let mut g = Args::new();
    let push = Push {
        a: g.read(a),
        b: g.read(b),
        bias: g.read_opt(bias),
        c: g.write(&out),
        m: m as u32,
        n: n as u32,
        k: k as u32,
        flags,
        batch: batch as u32,
        sa: if va.batch == 1 { 0 } else { (va.rows * va.cols) as u32 },
        sb: if vb.batch == 1 { 0 } else { (vb.rows * vb.cols) as u32 },
        sc: (m * n) as u32,
        act: act.code(),
        alpha,
    };
    let tiles = (m.div_ceil(tile.bm as usize) * n.div_ceil(tile.bn as usize)) as u64;
    let mut groups = grid_1d(tiles, 1);
    if batch > 65535 {
        return Err(Error::invalid(op, format!("batch {batch} exceeds 65535")));
    }
    groups[2] = batch as u32;
    let g = g.spec(&[tile.wg, tile.bm, tile.bn, tile.tm, tile.tn, tile.lanes, path]);
    ctx.launch(shader, &push, g.flops(2 * (batch * m * n * k) as u64), groups)?;
    Ok(out)
}

push_block! {
    /// Mirrors `Push` in glsl/gemm_window.comp.
    struct WindowPush {
        bias: u64,
        c: u64,
        n: u32,
        k: u32,
        r0: u32,
        c0: u32,
        rows: u32,
        panels: u32,
        ra: u32,
        na: u32,
        act: u32,
        alpha: f32,
        mode: u32,
        _pad: u32,
    }
}

/// The window GEMM's shape (glsl/gemm_window.comp): a subgroup owns `WIN_TM` rows of one
/// panel of `WIN_PANEL` columns; a work group is one subgroup (the most work groups per
/// dispatch for lavapipe's threads to share).
const WIN_TM: usize = 16;
const WIN_PANEL: usize = 64;
/// The longest K one window pass takes (16 rows of A per window); longer ones go in chunks.
const WIN_MAX_K: usize = WINDOW_FLOATS / WIN_TM;

/// Whether the texel GEMM may run on this context: a CPU device with uniform windows (and so the
/// texel binding), unless `ContextOptions::window_gemm` asks for the window GEMM.
fn texel_gemm(ctx: &crate::Context) -> bool {
    cpu_windows(ctx) && !ctx.tuning().window_gemm
}

/// One product C = act(alpha · A · op(B) + bias) for the CPU-device kernels: A stored [M, K], one
/// batch, C `out` (f32 [M, N]); B stored [N, K] when `trans_b` (the `linear` layout), else [K, N].
#[derive(Clone, Copy)]
struct Job<'a> {
    a: &'a Tensor,
    b: &'a Tensor,
    /// A stored [K, M] (the texel GEMM transposes it first; the window GEMM does not take it).
    trans_a: bool,
    trans_b: bool,
    bias: Option<&'a Tensor>,
    out: &'a Tensor,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    act: Act,
    /// Products (C [batch, M, N]); A and B hold `ba` and `bb` of them, each 1 (shared) or `batch`.
    batch: usize,
    ba: usize,
    bb: usize,
}

impl Job<'_> {
    /// C (f32 [M, N], A stored [M, K], one batch) through the window GEMM when it applies
    /// (`WindowPlan::new`); K beyond `WIN_MAX_K` in equal chunks accumulated in C. `Ok(false)`:
    /// not taken, nothing written. f16 operands (the `linear` layout, K even) are planned and
    /// packed as u32 words of two k's each (`gemm_window_f16`), so K counts words below.
    fn windowed(&self) -> Result<bool> {
        let Job { a, b, trans_b, bias, out, m, n, k, alpha, act, .. } = *self;
        if out.addr() % 16 != 0 {
            return Ok(false); // the kernel stores vec4s
        }
        let f16 = a.dtype() == DType::F16;
        if f16 && !trans_b {
            if WindowPlan::new(a.ctx(), m, n, chunk_len(k / 2).1).is_none() {
                return Ok(false);
            }
            // Words of two k's need B's k-pairs adjacent: the `linear` layout.
            let bt = to_linear(b, 1, k, n)?;
            return Job { b: &bt, trans_b: true, ..*self }.windowed();
        }
        let (a, b, k) = if f16 { (a.as_words("gemm")?, b.as_words("gemm")?, k / 2) } else { (a.clone(), b.clone(), k) };
        let (a, b) = (&a, &b);
        let (chunks, kc) = chunk_len(k);
        let Some(plan) = WindowPlan::new(a.ctx(), m, n, kc) else { return Ok(false) };
        if chunks == 1 {
            plan.run(a, b, trans_b, bias, out, alpha, act, codes::GEMM_WRITE, f16)?;
            return Ok(true);
        }
        let a = reshape(&a.detach(), [m, k])?;
        let b = reshape(&b.detach(), if trans_b { [n, k] } else { [k, n] })?;
        for c in 0..chunks {
            let (k0, len) = (c * kc, kc.min(k - c * kc));
            // Only the last chunk can be shorter; it gets its own plan (more A rows per window).
            let plan = if len == kc {
                plan
            } else {
                WindowPlan::new(a.ctx(), m, n, len)
                    .ok_or_else(|| Error::invalid("gemm", format!("no window plan for a chunk of {len} of K = {k}")))?
            };
            let ac = slice(&a, 1, k0, len)?;
            let bc = if trans_b { slice(&b, 1, k0, len)? } else { slice(&b, 0, k0, len)? };
            let mode = match c {
                0 => codes::GEMM_FIRST,
                c if c + 1 == chunks => codes::GEMM_LAST,
                _ => codes::GEMM_ADD,
            };
            plan.run(&ac, &bc, trans_b, bias, out, alpha, act, mode, f16)?;
        }
        Ok(true)
    }

    /// C (f32 [M, N], A stored [M, K], one batch) through the texel GEMM (glsl/gemm_texel.comp)
    /// when it applies: a CPU device with texel buffers, f32 (K padded to a multiple of 4 with zeros
    /// where it is not) or f16 with K a multiple of 8, N a multiple of 64, C 16-byte aligned, A and W within
    /// `maxTexelBufferElements`. One dispatch for all of C: no windows to plan, no chunks of K, no
    /// panels to pack: the kernel reads W [N, K] as it is (a plain-layout B [K, N] is transposed
    /// first). `Ok(false)`: not taken, nothing written.
    fn texeled(&self) -> Result<bool> {
        let Job { a, b, trans_a, trans_b, bias, out, m, n, k, alpha, act, batch, ba, bb } = *self;
        let ctx = a.ctx();
        let caps = ctx.caps();
        let lanes = caps.subgroup_size as usize;
        let f16 = a.dtype() == DType::F16;
        let per_texel = if f16 { 8 } else { 4 };
        if !texel_gemm(ctx)
            || !(2..=WIN_PANEL).contains(&lanes)
            || WIN_PANEL % lanes != 0
            || ((f16 || batch > 1) && k % per_texel != 0)
            || (f16 && trans_a)
            || batch > 65535
            || n % (WIN_PANEL / lanes) != 0
            || out.addr() % 16 != 0
            || a.buffer().size() / 16 > caps.max_texels
            || b.buffer().size() / 16 > caps.max_texels
            || k / per_texel > caps.max_loop_iterations.unwrap_or(u32::MAX) as usize
        {
            return Ok(false);
        }
        if trans_a {
            // A stored [K, M] (e.g. the backward's dW = Gᵀ·X): one transpose to [M, K] (M·K
            // moves against M·N·K multiply-adds; the tile kernel's per-lane loads ran these at
            // 0.6 GFLOP/s in a mini train step). f32 only: f16 would go through f32 twice.
            let at = transpose(&reshape(&a.detach(), [ba, k, m])?, 1, 2)?;
            return Job { a: &at, trans_a: false, ..*self }.texeled();
        }
        if k % per_texel != 0 {
            // f32 with K % 4 != 0 (e.g. the position-embedding resize, K = 197): A's rows and B
            // padded with zeros to K4 = K rounded up to 4, so that rows start on texels. The extra
            // products are 0 · 0 added to sums that start at +0: the same results, bit for bit.
            let k4 = k.next_multiple_of(per_texel);
            let ap = concat(&[&reshape(&a.detach(), [m, k])?, &Tensor::zeros(ctx, [m, k4 - k], a.dtype())?], 1)?;
            let bp = if trans_b {
                concat(&[&reshape(&b.detach(), [n, k])?, &Tensor::zeros(ctx, [n, k4 - k], b.dtype())?], 1)?
            } else {
                concat(&[&reshape(&b.detach(), [k, n])?, &Tensor::zeros(ctx, [k4 - k, n], b.dtype())?], 0)?
            };
            return Job { a: &ap, b: &bp, k: k4, ..*self }.texeled();
        }
        if !trans_b {
            // The kernel reads W = Bᵀ [N, K] (a texel is KPT k's of one column): B [K, N] is
            // transposed first, one pass (f16 through f32, as the layout kernels move 32-bit words).
            let bt = to_linear(b, bb, k, n)?;
            return Job { b: &bt, trans_b: true, ..*self }.texeled();
        }
        let mut g = Args::new();
        g.texel(a)?;
        g.texel(b)?;
        let panels = n.div_ceil(WIN_PANEL);
        // Texels per batch (k is a multiple of the texel's k's, so these are whole).
        let texels = |rows: usize, of: usize| if of == 1 { 0 } else { (rows * k / per_texel) as u32 };
        let push = TexelPush {
            bias: g.read_opt(bias),
            c: g.write(out),
            n: n as u32,
            k: k as u32,
            m: m as u32,
            panels: panels as u32,
            sa: texels(m, ba),
            sw: texels(n, bb),
            act: act.code(),
            alpha,
        };
        let tiles = m.div_ceil(WIN_TM) * panels;
        let spec = [lanes as u32, WIN_TM as u32, lanes as u32];
        let shader = if f16 { Shader::GemmTexelF16 } else { Shader::GemmTexel };
        let mut groups = grid_1d(tiles as u64, 1);
        groups[2] = batch as u32;
        let flops = 2 * (batch * m * n * k) as u64;
        ctx.launch(shader, &push, g.spec(&spec).flops(flops), groups)?;
        Ok(true)
    }
}

/// K's chunks in the window GEMM: (count, length of all but the last), equal chunks of at most
/// `WIN_MAX_K`.
fn chunk_len(k: usize) -> (usize, usize) {
    let chunks = k.div_ceil(WIN_MAX_K).max(1);
    (chunks, k.div_ceil(chunks))
}

/// How the window GEMM covers an M × N × K `linear` product: blocks of `na` windows of `ra` A
/// rows by `panels` panels of W (packed, see the shader), one dispatch per block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct WindowPlan {
    m: usize,
    n: usize,
    k: usize,
    na: usize,
    ra: usize,
    panels: usize,
    lanes: u32,
}

impl WindowPlan {
    /// `None` off CPU devices (elsewhere uniform windows are not what binds a GEMM), without
    /// windows, unless N is a multiple of 64 and K ≤ 1024 (a window holds ≥ 16 rows of A), or
    /// when a window's start would break the device's uniform-offset alignment. The caller
    /// checks the rest: f32, one batch, A stored [M, K].
    fn new(ctx: &crate::Context, m: usize, n: usize, k: usize) -> Option<WindowPlan> {
        let caps = ctx.caps();
        let lanes = caps.subgroup_size as usize;
        if !cpu_windows(ctx)
            || !(2..=WIN_PANEL).contains(&lanes)
            || WIN_PANEL % lanes != 0
            || k == 0
            || n % WIN_PANEL != 0
        {
            return None;
        }
        let floats = WINDOW_FLOATS;
        let ra = floats / k / WIN_TM * WIN_TM;
        let align = caps.uniform_align as usize;
        if ra == 0 || (ra * k * 4) % align != 0 || (floats * 4) % align != 0 {
            return None;
        }
        // Panels per block: the W windows must hold `panels` panels of K rows of 64 floats.
        let slots = UNIFORM_SLOTS as usize;
        let total = n / WIN_PANEL;
        let (na, panels) = (1..slots)
            .filter_map(|na| {
                let panels = ((slots - na) * floats / (k * WIN_PANEL)).min(total);
                (panels > 0).then_some((na, panels))
            })
            .min_by_key(|&(na, panels)| m.div_ceil(na * ra) * total.div_ceil(panels))?;
        Some(WindowPlan { m, n, k, na, ra, panels, lanes: lanes as u32 })
    }

    /// Packs op(B) into panels (B stored [N, K] when `trans_b`, the `linear` layout, else
    /// [K, N]), then one dispatch per block of C with its rows of A and its panels bound as
    /// windows (A slots past the matrix repeat the block's first one, so the panels always
    /// start at slot `na`).
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        a: &Tensor,
        b: &Tensor,
        trans_b: bool,
        bias: Option<&Tensor>,
        out: &Tensor,
        alpha: f32,
        act: Act,
        mode: u32,
        f16: bool,
    ) -> Result<()> {
        let WindowPlan { m, n, k, na, ra, panels, lanes } = *self;
        let wp = pack_panels(b, trans_b, n, k)?;
        let (row_bytes, panel_bytes) = ((k * 4) as u64, (k * WIN_PANEL * 4) as u64);
        for r0 in (0..m).step_by(na * ra) {
            for c0 in (0..n).step_by(panels * WIN_PANEL) {
                let rows = (na * ra).min(m - r0);
                let block_panels = panels.min((n - c0) / WIN_PANEL);
                let mut g = Args::new();
                for s in 0..na {
                    let start = if r0 + s * ra < m { r0 + s * ra } else { r0 };
                    g.uniform(a, start as u64 * row_bytes, ra.min(m - start) as u64 * row_bytes);
                }
                g.uniform_range(&wp, (c0 / WIN_PANEL) as u64 * panel_bytes, block_panels as u64 * panel_bytes);
                let push = WindowPush {
                    bias: g.read_opt(bias),
                    c: g.write(out),
                    n: n as u32,
                    k: k as u32,
                    r0: r0 as u32,
                    c0: c0 as u32,
                    rows: rows as u32,
                    panels: block_panels as u32,
                    ra: ra as u32,
                    na: na as u32,
                    act: act.code(),
                    alpha,
                    mode,
                    _pad: 0,
                };
                let tiles = rows.div_ceil(WIN_TM) * block_panels;
                let groups = grid_1d(tiles as u64, 1);
                let spec = [lanes, WIN_TM as u32, lanes];
                let (shader, per_word) = if f16 { (Shader::GemmWindowF16, 4) } else { (Shader::GemmWindow, 2) };
                let flops = per_word * (rows * block_panels * WIN_PANEL * k) as u64;
                a.ctx().launch(shader, &push, g.spec(&spec).flops(flops), groups)?;
            }
        }
        Ok(())
    }
}

/// B stored [bb, K, N] as Bᵀ [bb, N, K] (the `linear` layout the window and texel GEMMs read);
/// f16 in one pass of 16-bit moves (`cast::transpose_f16`; the layout kernels move 32-bit words).
fn to_linear(b: &Tensor, bb: usize, k: usize, n: usize) -> Result<Tensor> {
    let b = b.detach();
    if b.dtype() == DType::F16 {
        transpose_f16(&b, bb, k, n)
    } else {
        transpose(&reshape(&b, [bb, k, n])?, 1, 2)
    }
}

/// op(B) packed in panels of `WIN_PANEL` columns, Wp [N / 64, K, 64] (B stored [N, K] when
/// `trans_b`, the `linear` layout, else [K, N]): what the window and texel GEMMs read.
fn pack_panels(b: &Tensor, trans_b: bool, n: usize, k: usize) -> Result<Tensor> {
    let b = b.detach();
    if trans_b {
        permute(&reshape(&b, [n / WIN_PANEL, WIN_PANEL, k])?, &[0, 2, 1])
    } else {
        permute(&reshape(&b, [k, n / WIN_PANEL, WIN_PANEL])?, &[1, 0, 2])
    }
}

push_block! {
    /// Mirrors `Push` in glsl/gemm_texel.comp.
    struct TexelPush {
        bias: u64,
        c: u64,
        n: u32,
        k: u32,
        m: u32,
        panels: u32,
        sa: u32,
        sw: u32,
        act: u32,
        alpha: f32,
    }
}

/// Column sums of `x` read as a row-major [rows, cols] f32 matrix, as a tensor of `out_dims`
/// (reduce's fixed-order column sum).
fn col_sums(x: &Tensor, rows: usize, cols: usize, out_dims: &[usize]) -> Result<Tensor> {
    Ok(super::reduce::sum_cols("gemm bias gradient", x, None, 1, rows, cols)?.with_shape(Shape::new(out_dims.to_vec())))
}

/// Reads a 2-D or 3-D tensor as a stack of matrices.
fn view_of(op: &'static str, t: &Tensor, trans: bool, what: &str) -> Result<View> {
    match *t.dims() {
        [r, c] => Ok(View { batch: 1, rows: r, cols: c, trans }),
        [b, r, c] => Ok(View { batch: b, rows: r, cols: c, trans }),
        _ => Err(Error::Shape {
            op,
            expected: format!("{what} as a 2-D or 3-D (batched) matrix"),
            got: t.dims().to_vec(),
        }),
    }
}

fn check_bias(op: &'static str, bias: Option<&Tensor>, n: usize) -> Result<()> {
    if let Some(t) = bias {
        t.expect_dtype(op, DType::F32)?;
        t.expect_shape(op, &[n])?;
    }
    Ok(())
}

/// General matrix product: `act(alpha · op(a) · op(b) + bias)`.
///
/// Shapes (op(a) is [M, K], op(b) is [K, N]):
/// * a: [M, K] (or [K, M] with `trans_a`), or batched [B, M, K] / [B, K, M];
/// * b: [K, N] (or [N, K] with `trans_b`), or batched [B, K, N] / [B, N, K];
///   when only one of them is batched the other is broadcast over the batch;
/// * bias: [N] f32, added to every row;
/// * result: [M, N], or [B, M, N] when either input is batched; always f32.
///
/// a and b must both be f32 (differentiable) or both f16 (forward only, f32 result).
pub fn gemm(a: &Tensor, b: &Tensor, bias: Option<&Tensor>, opts: &GemmOpts) -> Result<Tensor> {
    const OP: &str = "gemm";
    let mut va = view_of(OP, a, opts.trans_a, "a")?;
    let vb = view_of(OP, b, opts.trans_b, "b")?;
    if va.op_cols() != vb.op_rows() {
        return Err(Error::Shape {
            op: OP,
            expected: format!(
                "b with {} rows after op() to match a's inner dimension (a {:?})",
                va.op_cols(),
                a.dims()
            ),
            got: b.dims().to_vec(),
        });
    }
    if va.batch != vb.batch && va.batch != 1 && vb.batch != 1 {
        return Err(Error::Shape {
            op: OP,
            expected: format!("b with batch {} or 1 (a {:?})", va.batch, a.dims()),
            got: b.dims().to_vec(),
        });
    }
    let (m, n) = (va.op_rows(), vb.op_cols());
    check_bias(OP, bias, n)?;
    let batched = a.dims().len() == 3 || b.dims().len() == 3;
    let batch = va.batch.max(vb.batch);
    let out_dims = if batched { vec![batch, m, n] } else { vec![m, n] };
    // A batched, untransposed A times one shared B is a single taller product.
    if vb.batch == 1 && va.batch > 1 && !va.trans {
        va = View { batch: 1, rows: va.batch * va.rows, cols: va.cols, trans: false };
    }
    product(OP, a, va, b, vb, bias, opts.alpha, opts.act, out_dims)
}

/// Records (or, when an activation meets a tracked input, splits) one product.
#[allow(clippy::too_many_arguments)]
fn product(
    op: &'static str,
    a: &Tensor,
    va: View,
    b: &Tensor,
    vb: View,
    bias: Option<&Tensor>,
    alpha: f32,
    act: Act,
    out_dims: Vec<usize>,
) -> Result<Tensor> {
    let tracked = a.is_tracked() || b.is_tracked() || bias.is_some_and(|t| t.is_tracked());
    if tracked && a.dtype() != DType::F32 {
        return Err(Error::invalid(
            op,
            "the f16 GEMM path is forward-only; cast to f32 (ops::cast::to_f32) to differentiate",
        ));
    }
    if tracked {
        if let Some(u) = act.unary() {
            let pre = product(op, a, va, b, vb, bias, alpha, Act::None, out_dims)?;
            return unary(u, &pre);
        }
    }
    let y = raw(op, a, va, b, vb, bias, alpha, act, out_dims)?;
    let mut inputs = vec![a, b];
    if let Some(t) = bias {
        inputs.push(t);
    }
    Ok(record(&inputs, y, || {
        Box::new(GemmBwd { a: a.detach(), va, b: b.detach(), vb, has_bias: bias.is_some(), alpha })
    }))
}

struct GemmBwd {
    a: Tensor,
    va: View,
    b: Tensor,
    vb: View,
    has_bias: bool,
    alpha: f32,
}

impl GemmBwd {
    /// A gradient computed per batch ([batch, rows, cols]) for an operand viewed as `v`:
    /// summed over the batch when the operand was broadcast, then given the operand's dims.
    fn fit(&self, g: Tensor, batch: usize, v: View, dims: &[usize]) -> Result<Tensor> {
        let per = v.rows * v.cols;
        if v.batch == 1 && batch > 1 {
            col_sums(&g, batch, per, dims)
        } else {
            Ok(g.with_shape(Shape::new(dims.to_vec())))
        }
    }
}

impl Backward for GemmBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        const OP: &str = "gemm backward";
        let (va, vb) = (self.va, self.vb);
        let (m, k, n) = (va.op_rows(), va.op_cols(), vb.op_cols());
        let batch = va.batch.max(vb.batch);
        let vg = View { batch, rows: m, cols: n, trans: false };
        let (a, b, g) = (&self.a, &self.b, gy);
        let da = if needs[0] {
            // d op(A) = G·op(B)ᵀ; stored transposed: dA = op(B)·Gᵀ.
            let d = if !va.trans {
                raw(OP, g, vg, b, vb.t(), None, self.alpha, Act::None, vec![batch, m, k])?
            } else {
                raw(OP, b, vb, g, vg.t(), None, self.alpha, Act::None, vec![batch, k, m])?
            };
            Some(self.fit(d, batch, va, a.dims())?)
        } else {
            None
        };
        let db = if needs[1] {
            // d op(B) = op(A)ᵀ·G; stored transposed: dB = Gᵀ·op(A).
            let d = if !vb.trans {
                raw(OP, a, va.t(), g, vg, None, self.alpha, Act::None, vec![batch, k, n])?
            } else {
                raw(OP, g, vg.t(), a, va, None, self.alpha, Act::None, vec![batch, n, k])?
            };
            Some(self.fit(d, batch, vb, b.dims())?)
        } else {
            None
        };
        let mut out = vec![da, db];
        if self.has_bias {
            out.push(grad_if(needs[2], || col_sums(g, batch * m, n, &[n]))?);
        }
        Ok(out)
    }
    fn name(&self) -> &'static str {
        "gemm"
    }
}

/// Matrix product a·b: [M, K]·[K, N] → [M, N], or batched [B, M, K]·[B, K, N] → [B, M, N];
/// a 2-D b ([K, N]) is broadcast over a's batch (and a 2-D a over b's).
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    gemm(a, b, None, &GemmOpts::default())
}

/// PyTorch's `nn.Linear`: y = x·Wᵀ + b. x: [.., K] (any number of leading dims, flattened),
/// w: [N, K], b: [N] → y: [.., N]. f32 (differentiable) or f16 x and w (forward only, f32 y).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    linear_act(x, w, b, Act::None)
}

/// `act(linear(x, w, b))` with the activation fused into the GEMM epilogue (split into two
/// recorded ops when an input is tracked, so the gradient is exact).
pub fn linear_act(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Act) -> Result<Tensor> {
    const OP: &str = "linear";
    let xd = x.dims();
    let Some((&kx, lead)) = xd.split_last() else {
        return Err(Error::Shape { op: OP, expected: "x with at least one dim [.., K]".into(), got: xd.to_vec() });
    };
    let [n, k] = *w.dims() else {
        return Err(Error::Shape { op: OP, expected: format!("w as [N, {kx}]"), got: w.dims().to_vec() });
    };
    if k != kx {
        return Err(Error::Shape {
            op: OP,
            expected: format!("w as [N, {kx}] to match x {xd:?}"),
            got: w.dims().to_vec(),
        });
    }
    check_bias(OP, b, n)?;
    if w.dtype() == DType::F16 && x.dtype() == DType::F32 {
        // Mixed precision for f16 weights: activations are rounded to f16 on the way in, the
        // product accumulates in f32 and comes out f32 (the f16 fast path; forward only).
        return linear_act(&super::cast::to_f16(x)?, w, b, act);
    }
    let rows: usize = lead.iter().product();
    let va = View { batch: 1, rows, cols: k, trans: false };
    let vb = View { batch: 1, rows: n, cols: k, trans: true };
    let mut out_dims = lead.to_vec();
    out_dims.push(n);
    product(OP, x, va, w, vb, b, 1.0, act, out_dims)
}
