//! Mesh extraction from a dense SDF grid on the GPU: FlexiCubes with its weights fixed
//! (β = α = 1, γ = 0.5, no deformation), i.e. dual marching cubes, as DiMeR runs it; and classic
//! marching cubes (`Method::Mc`, see `marching_cubes.rs`). Kernels: glsl/flexicubes.comp,
//! glsl/scan.comp (`ops::scan`); tables: `flexicubes_tables.rs`.
//!
//! Grid (docs/architecture.md §2.5): `res` cubes per side, `(res+1)³` SDF
//! values, vertex `(i/res − 0.5)·scale`, flat index `ix·(res+1)² + iy·(res+1) + iz`; a corner is
//! occupied when its SDF is < 0, and faces point toward positive SDF.
//!
//! Pipeline, all on the GPU with one read-back of three counts at the end:
//! 1. `fc_occ`: the grid's inside bits, packed 32 per word along z (the only pass that reads
//!    every SDF value, once);
//! 2. `fc_classify`: per word of 32 cubes along z, the bits of the surface cubes (1–7 occupied
//!    corners) from four occupancy words, and their popcount;
//! 3. in-place exclusive scan (`ops::scan`) of the popcounts, total M; a cube's compact index is
//!    its word's offset plus the popcount of the lower bits (no n³ array);
//! 4. `fc_compact`: compact list of surface cubes;
//! 5. `fc_count`: per surface cube, its table entry (C16/C19 check against the neighbours), its
//!    number of vertices and of quads (DMC) or triangles (MC); both scanned;
//! 6. `fc_vertices`: each DMC dual vertex is the mean of its edge group's zero crossings
//!    `(x0·s1 − x1·s0)/(s1 − s0)`; MC stores one vertex per surface grid edge (shared-edge dedup:
//!    the lowest cube holding an edge owns its vertex);
//! 7. `fc_faces`: DMC quads for every surface edge shared by 4 cubes, split (0,1,3),(3,1,2)
//!    (inference) or into 4 triangles around the quad centre (training); MC fans over the loops.
//!
//! The number M of surface cubes is read back once after step 3; the later buffers are sized
//! from it by their per-cube bounds (`capacities`), and the final counts are read at the end.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Buffer, Shader};
use crate::mesh::Mesh;
use crate::ops::scan::scan;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use std::sync::Arc;

use super::flexicubes_tables::tables;

/// Which surface to extract.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Dual marching cubes, quads split (0,1,3),(3,1,2): FlexiCubes in eval mode.
    Dmc,
    /// Dual marching cubes, each quad split into 4 triangles around its centre (training mode).
    DmcTraining,
    /// Classic marching cubes with shared-edge vertex deduplication.
    Mc,
}

impl Method {
    fn mode(self) -> u32 {
        match self {
            Method::Dmc => 0,
            Method::DmcTraining => 1,
            Method::Mc => 2,
        }
    }
}

/// An extracted mesh, on the GPU. `vertices` is recorded on the tape of a tracked `sdf`, so
/// gradients flow back to the SDF values through the edge crossings and the group means.
pub struct Extracted {
    /// [V, 3] f32.
    pub vertices: Tensor,
    /// [F, 3] u32, counter-clockwise seen from the positive-SDF side.
    pub faces: Tensor,
    pub method: Method,
    state: Arc<State>,
}

impl Extracted {
    pub fn num_vertices(&self) -> usize {
        self.vertices.dims()[0]
    }
    pub fn num_faces(&self) -> usize {
        self.faces.dims()[0]
    }
    /// Number of surface cubes.
    pub fn num_surface_cubes(&self) -> usize {
        self.state.m as usize
    }

    /// Reads the mesh back.
    pub fn to_mesh(&self) -> Result<Mesh> {
        let v = if self.num_vertices() > 0 { self.vertices.to_vec_f32()? } else { Vec::new() };
        let f = if self.num_faces() > 0 { self.faces.to_vec_u32()? } else { Vec::new() };
        Ok(Mesh {
            positions: v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            triangles: f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            ..Default::default()
        })
    }

    /// d(loss)/d(sdf) from d(loss)/d(vertices) ([V, 3]), without a tape.
    pub fn backward(&self, d_vertices: &Tensor) -> Result<Tensor> {
        extract_bwd(&self.state, d_vertices)
    }
}

push_block! {
    /// Mirrors `Push` in glsl/flexicubes.comp (checked at launch). Every pass shares the block
    /// and binds only the buffers it touches; the other addresses stay 0.
    struct Push {
        sdf: u64,
        tab: u64,
        occ: u64,
        smask: u64,
        cnt: u64,
        counts: u64,
        list: u64,
        cfg: u64,
        voff: u64,
        qoff: u64,
        verts: u64,
        faces: u64,
        aux: u64,
        n: u32,
        scale: f32,
        cap_m: u32,
        cap_v: u32,
        cap_f: u32,
        which: u32,
    }
}

const WG: u32 = 256;

/// What the backward pass needs from the forward one.
struct State {
    ctx: Context,
    sdf: Tensor,
    tab: Tensor,
    occ: Buffer,
    smask: Buffer,
    cnt: Buffer,
    counts: Buffer,
    list: Buffer,
    cfg: Buffer,
    voff: Buffer,
    qoff: Buffer,
    res: u32,
    scale: f32,
    method: Method,
    cap_m: u32,
    m: u32,
    /// Dual (or MC) vertices, before any training centres.
    nv: u32,
    nq: u32,
}

impl State {
    /// `base` with the forward's tables that both gradient passes read bound read-only.
    fn tables<'a>(&'a self, a: &mut Args<'a>, base: Push) -> Push {
        Push {
            counts: a.read(&self.counts),
            tab: a.read(&self.tab),
            smask: a.read(&self.smask),
            cnt: a.read(&self.cnt),
            cfg: a.read(&self.cfg),
            voff: a.read(&self.voff),
            ..base
        }
    }

    /// The backward's passes (the capacities of vertices and faces play no part there).
    fn passes(&self) -> Passes<'_> {
        Passes {
            ctx: &self.ctx,
            counts: &self.counts,
            mode: self.method.mode(),
            sizes: Push { n: self.res, scale: self.scale, cap_m: self.cap_m, ..Default::default() },
        }
    }
}

fn table_tensor(ctx: &Context) -> Result<Tensor> {
    let t = tables();
    Tensor::from_u32(ctx, &t.words, [t.words.len()])
}

/// 32-bit words per grid column of `bits` bits, padded to an even count (glsl/flexicubes.comp
/// reads word pairs as one 64-bit load).
fn even_words(bits: u64) -> u64 {
    (bits.div_ceil(32) + 1) & !1
}

/// Buffer sizes for `m` surface cubes (at least 1 each): per cube DMC has at most 4 dual
/// vertices and 3 quads (2 triangles each, or 4 around a centre vertex in training); MC at most
/// 12 owned edge vertices and 10 triangles (its loops hold at most 12 edges, 3 or more each).
fn capacities(method: Method, m: u64) -> (u64, u64, u64) {
    let m = m.max(1);
    match method {
        Method::Dmc => (m, 4 * m, 6 * m),
        Method::DmcTraining => (m, 7 * m, 12 * m),
        Method::Mc => (m, 12 * m, 10 * m),
    }
}

/// Vertex and face counts for `nv` base vertices and `nq` quads (DMC) or triangles (MC).
fn totals(method: Method, nv: u64, nq: u64) -> (u64, u64) {
    match method {
        Method::Dmc => (nv, 2 * nq),
        Method::DmcTraining => (nv + nq, 4 * nq),
        Method::Mc => (nv, nq),
    }
}

/// Extracts the iso-surface sdf = 0 of a grid of `res` cubes per side spanning
/// `[-scale/2, scale/2]³`. `sdf`: [(res+1)³] (or [res+1, res+1, res+1]) f32. An SDF without a
/// sign change gives an empty mesh.
pub fn extract(sdf: &Tensor, res: usize, scale: f32, method: Method) -> Result<Extracted> {
    const OP: &str = "extract";
    sdf.expect_dtype(OP, DType::F32)?;
    if res == 0 || res > 1000 {
        return Err(Error::invalid(OP, format!("grid resolution {res} is outside 1..=1000")));
    }
    if !(scale.is_finite() && scale > 0.0) {
        return Err(Error::invalid(OP, format!("grid scale {scale} must be finite and positive")));
    }
    let r = res + 1;
    if sdf.numel() != r * r * r {
        return Err(Error::Shape {
            op: OP,
            expected: format!("[{}] ({r}³ values)", r * r * r),
            got: sdf.dims().to_vec(),
        });
    }
    let ctx = sdf.ctx().clone();
    let tab = table_tensor(&ctx)?;
    let n3 = (res * res * res) as u64;
    // Bit-packed occupancy (see glsl/flexicubes.comp): W words per vertex column, CW per cube
    // column.
    let (rw, cw) = (even_words(r as u64), even_words(res as u64));
    let occ_words = (r * r) as u64 * rw;
    let cube_words = (res * res) as u64 * cw;
    let occ = ctx.alloc(occ_words * 4, "extract occupancy")?;
    let smask = ctx.alloc(cube_words * 4, "extract surface mask")?;
    let cnt = ctx.alloc(cube_words * 4, "extract surface offsets")?;
    // [0] surface cubes, [1] vertices, [2] quads / triangles, [3] touched vertices (backward);
    // [4..7) and [8..11) indirect dispatch arguments over the surface cubes and over the quads
    // (fc_args); [7] non-finite SDF values (fc_occ).
    let counts = ctx.alloc(48, "extract counts")?;
    ctx.fill(&counts, 0)?;
    let sizes = Push { n: res as u32, scale, ..Default::default() };
    // fc_occ also counts non-finite SDF values into counts[7] (an atomic add).
    let mut a = Args::new();
    let p = Push { sdf: a.read(sdf), occ: a.write(&occ), counts: a.write(&counts), ..sizes };
    ctx.launch(Shader::FcOcc, &p, a.spec(&[WG]), grid_1d(occ_words, WG))?;
    let mut a = Args::new();
    let p = Push { occ: a.read(&occ), smask: a.write(&smask), cnt: a.write(&cnt), ..sizes };
    ctx.launch(Shader::FcClassify, &p, a.spec(&[WG]), grid_1d(cube_words / 2, WG))?;
    scan(&ctx, &cnt, cube_words, &counts, 0, None)?;

    // One read-back: the number M of surface cubes sizes every later buffer by its per-cube
    // bound, so nothing is over-allocated (fresh memory costs page faults on lavapipe) and no
    // pass is ever repeated.
    let mut m0 = [0u32; 8];
    ctx.download(&counts, bytemuck::cast_slice_mut(&mut m0))?;
    if m0[7] != 0 {
        return Err(Error::invalid(
            OP,
            format!("the SDF grid holds {} NaN or infinite value(s); extraction needs finite values", m0[7]),
        ));
    }
    let (cap_m, cap_v, cap_f) = capacities(method, (m0[0] as u64).min(n3));
    let list = ctx.alloc(cap_m * 4, "extract list")?;
    let cfg = ctx.alloc(cap_m * 4, "extract cfg")?;
    let voff = ctx.alloc(cap_m * 4, "extract voff")?;
    let qoff = ctx.alloc(cap_m * 4, "extract qoff")?;
    let verts = ctx.alloc(cap_v * 12, "extract vertices")?;
    let faces = ctx.alloc(cap_f * 12, "extract faces")?;
    let quads = if method == Method::Mc { None } else { Some(ctx.alloc(3 * cap_m * 4, "extract quad list")?) };
    let passes = Passes {
        ctx: &ctx,
        counts: &counts,
        mode: method.mode(),
        sizes: Push { cap_m: cap_m as u32, cap_v: cap_v as u32, cap_f: cap_f as u32, ..sizes },
    };
    let sizes = passes.sizes;
    // The passes over surface cubes (or quads) are sized on the GPU from the counts.
    let cube_args = passes.write_args(Count::SurfaceCubes)?;
    let mut a = Args::new();
    let p = Push { smask: a.read(&smask), cnt: a.read(&cnt), list: a.write(&list), ..sizes };
    ctx.launch(Shader::FcCompact, &p, a.spec(&[WG, 0]), grid_1d(cube_words, WG))?;
    let mut a = Args::new();
    let p = Push {
        counts: a.read(&counts),
        occ: a.read(&occ),
        tab: a.read(&tab),
        list: a.read(&list),
        cfg: a.write(&cfg),
        voff: a.write(&voff),
        qoff: a.write(&qoff),
        ..sizes
    };
    passes.indirect(Shader::FcCount, &p, a, cube_args)?;
    // Only the M surface cubes take part (M stays on the GPU in counts[0]).
    scan(&ctx, &voff, cap_m, &counts, 1, Some(0))?;
    scan(&ctx, &qoff, cap_m, &counts, 2, Some(0))?;
    let mut a = Args::new();
    let p = Push {
        counts: a.read(&counts),
        sdf: a.read(sdf),
        tab: a.read(&tab),
        list: a.read(&list),
        cfg: a.read(&cfg),
        voff: a.read(&voff),
        verts: a.write(&verts),
        ..sizes
    };
    passes.indirect(Shader::FcVertices, &p, a, cube_args)?;
    let face_args = if let Some(q) = &quads {
        let mut a = Args::new();
        let p = Push { counts: a.read(&counts), cfg: a.read(&cfg), qoff: a.read(&qoff), aux: a.write(q), ..sizes };
        passes.indirect(Shader::FcQuads, &p, a, cube_args)?;
        passes.write_args(Count::Quads)?
    } else {
        cube_args
    };
    // DMC faces read the quad list; the training split also writes the quad centres to `verts`.
    let mut a = Args::new();
    let p = Push {
        counts: a.read(&counts),
        smask: a.read(&smask),
        cnt: a.read(&cnt),
        tab: a.read(&tab),
        list: a.read(&list),
        cfg: a.read(&cfg),
        voff: a.read(&voff),
        qoff: a.read(&qoff),
        aux: a.read_opt(quads.as_ref()),
        verts: a.write(&verts),
        faces: a.write(&faces),
        ..sizes
    };
    passes.indirect(Shader::FcFaces, &p, a, face_args)?;
    let mut c = [0u32; 3];
    ctx.download(&counts, bytemuck::cast_slice_mut(&mut c))?;
    let (m, nv, nq) = (c[0] as u64, c[1] as u64, c[2] as u64);
    let (tv, tf) = totals(method, nv, nq);
    if m > cap_m || tv > cap_v || tf > cap_f {
        return Err(Error::invalid(
            OP,
            format!("internal: {m} cubes, {tv} vertices, {tf} faces exceed the bounds {cap_m}, {cap_v}, {cap_f}"),
        ));
    }
    let vertices = Tensor::empty(&ctx, [tv as usize, 3], DType::F32)?;
    let faces_t = Tensor::empty(&ctx, [tf as usize, 3], DType::U32)?;
    if tv > 0 {
        ctx.copy(&verts, 0, vertices.buffer(), 0, tv * 12)?;
    }
    if tf > 0 {
        ctx.copy(&faces, 0, faces_t.buffer(), 0, tf * 12)?;
    }
    let state = Arc::new(State {
        ctx: ctx.clone(),
        sdf: sdf.detach(),
        tab,
        occ,
        smask,
        cnt,
        counts,
        list,
        cfg,
        voff,
        qoff,
        res: res as u32,
        scale,
        method,
        cap_m: cap_m as u32,
        m: m as u32,
        nv: nv as u32,
        nq: nq as u32,
    });
    let st = state.clone();
    let vertices = record(&[sdf], vertices, move || Box::new(ExtractBwd { state: st }));
    Ok(Extracted { vertices, faces: faces_t, method, state })
}

/// Byte offsets in `counts` of the indirect dispatch arguments that `fc_args` writes: over the
/// surface cubes, and over the quads (forward) or the touched vertices (backward).
const CUBE_ARGS: u64 = 16;
const QUAD_ARGS: u64 = 32;

/// The count that `fc_args` turns into dispatch arguments (`which` in glsl/flexicubes.comp).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Count {
    /// counts[0], into CUBE_ARGS.
    SurfaceCubes = 0,
    /// counts[2] (DMC quads), into QUAD_ARGS.
    Quads = 1,
    /// counts[3] (backward), into QUAD_ARGS.
    TouchedVertices = 2,
}

/// The passes of one extraction or its backward: what every pass shares.
struct Passes<'a> {
    ctx: &'a Context,
    /// The global counters, and the indirect dispatch arguments at CUBE_ARGS and QUAD_ARGS.
    counts: &'a Buffer,
    /// `Method::mode`, specialisation constant 1 of the mode-dependent passes.
    mode: u32,
    /// The push block's sizes (n, scale, capacities), without addresses.
    sizes: Push,
}

impl Passes<'_> {
    /// A mode-specialised pass over `groups` work groups.
    fn launch(&self, shader: Shader, push: &Push, args: Args<'_>, groups: [u32; 3]) -> Result<()> {
        Ok(self.ctx.launch(shader, push, args.spec(&[WG, self.mode]), groups)?)
    }

    /// A mode-specialised pass sized by the arguments at byte `at` of `counts` (tracked as a
    /// read by `launch_indirect`).
    fn indirect(&self, shader: Shader, push: &Push, args: Args<'_>, at: u64) -> Result<()> {
        Ok(self.ctx.launch_indirect(shader, push, args.spec(&[WG, self.mode]), self.counts, at)?)
    }

    /// `fc_args`: dispatch arguments in `counts` for count `which`. Returns their offset.
    fn write_args(&self, which: Count) -> Result<u64> {
        let mut a = Args::new();
        let p = Push { counts: a.write(self.counts), which: which as u32, ..self.sizes };
        self.ctx.launch(Shader::FcArgs, &p, a.spec(&[WG, 0]), [1, 1, 1])?;
        Ok(if which == Count::SurfaceCubes { CUBE_ARGS } else { QUAD_ARGS })
    }
}

fn extract_bwd(st: &State, gy: &Tensor) -> Result<Tensor> {
    const OP: &str = "extract_bwd";
    gy.expect_dtype(OP, DType::F32)?;
    let (tv, _) = totals(st.method, st.nv as u64, st.nq as u64);
    gy.expect_shape(OP, &[tv as usize, 3])?;
    let ctx = &st.ctx;
    let passes = st.passes();
    let sizes = passes.sizes;
    let r = st.res as u64 + 1;
    let out = Tensor::empty(ctx, st.sdf.shape().clone(), DType::F32)?;
    let geff = if st.method == Method::DmcTraining {
        // Each dual vertex gathers a quarter of the gradient of every quad centre around it.
        let geff = Tensor::empty(ctx, [st.nv as usize, 3], DType::F32)?;
        let mut a = Args::new();
        let p = Push {
            list: a.read(&st.list),
            qoff: a.read(&st.qoff),
            verts: a.read(gy),
            aux: a.write(&geff),
            ..st.tables(&mut a, sizes)
        };
        passes.launch(Shader::FcBwdCentre, &p, a, grid_1d(st.m as u64, WG))?;
        geff
    } else {
        gy.clone()
    };
    // The grid vertices that end a surface edge (at most 8 per surface cube) are listed on the
    // GPU; only they get a gradient, the rest of `out` is zero-filled. The list and its per-word
    // counts live in `scratch`, bound in the `faces` slot (unused by the backward).
    let occ_words = r * r * even_words(r);
    let cap_t = (8 * st.m as u64).min(r * r * r);
    let scratch = ctx.alloc((occ_words + cap_t + 1) * 4, "extract_bwd touched vertices")?;
    let mut a = Args::new();
    let p = Push { occ: a.read(&st.occ), faces: a.write(&scratch), ..sizes };
    passes.launch(Shader::FcBwdMark, &p, a, grid_1d(occ_words, WG))?;
    scan(ctx, &scratch, occ_words, &st.counts, 3, None)?;
    let mut a = Args::new();
    let p = Push { occ: a.read(&st.occ), faces: a.write(&scratch), ..sizes };
    passes.launch(Shader::FcBwdList, &p, a, grid_1d(occ_words, WG))?;
    let at = passes.write_args(Count::TouchedVertices)?;
    ctx.fill(out.buffer(), 0)?;
    let mut a = Args::new();
    let p = Push {
        sdf: a.read(&st.sdf),
        verts: a.read(&geff),
        faces: a.read(&scratch),
        aux: a.write(&out),
        ..st.tables(&mut a, sizes)
    };
    passes.indirect(Shader::FcBwdSdf, &p, a, at)?;
    Ok(out)
}

struct ExtractBwd {
    state: Arc<State>,
}

impl Backward for ExtractBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(extract_bwd(&self.state, gy)?)])
    }
    fn name(&self) -> &'static str {
        "extract"
    }
}
