//! Mesh extraction from a dense SDF grid on the GPU: FlexiCubes with its weights fixed
//! (β = α = 1, γ = 0.5, no deformation), i.e. dual marching cubes, as DiMeR runs it; and classic
//! marching cubes (`Method::Mc`, see `marching_cubes.rs`). Kernels: glsl/flexicubes.comp,
//! glsl/geo_scan.comp; tables: `flexicubes_tables.rs`.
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
//! 3. in-place exclusive scan (`geo_scan`) of the popcounts, total M; a cube's compact index is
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
use crate::gpu::{grid_1d, Buffer, Kernel, Shader};
use crate::mesh::Mesh;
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

/// Mirrors `Push` in glsl/flexicubes.comp.
#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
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
    pad: u32,
}

/// Mirrors `Push` in glsl/geo_scan.comp.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScanPush {
    data: u64,
    sums: u64,
    total: u64,
    n: u32,
    slot: u32,
    write_total: u32,
    len_slot: u32,
}

const WG: u32 = 256;
const SCAN_BLOCK: u64 = WG as u64 * 16;

/// In-place exclusive prefix sum of `n` u32 in `data`; the total goes to `total[slot]`. With
/// `len_slot = Some(k)` only the first min(n, total[k]) elements take part (k ≠ slot).
pub(crate) fn scan(
    ctx: &Context,
    data: &Buffer,
    n: u64,
    total: &Buffer,
    slot: u32,
    len_slot: Option<u32>,
) -> Result<()> {
    let blocks = n.div_ceil(SCAN_BLOCK).max(1);
    let sums = ctx.alloc(blocks * 4, "scan sums")?;
    let push = ScanPush {
        data: data.address(),
        sums: sums.address(),
        total: total.address(),
        n: n as u32,
        slot,
        write_total: (blocks == 1) as u32,
        len_slot: len_slot.map_or(0, |k| k + 1),
    };
    ctx.dispatch(&Kernel {
        shader: Shader::GeoScanBlock,
        spec: &[WG],
        push: bytemuck::bytes_of(&push),
        groups: grid_1d(blocks * WG as u64, WG),
        reads: &[data, total],
        writes: &[data, &sums, total],
        flops: 0,
    })?;
    if blocks > 1 {
        scan(ctx, &sums, blocks, total, slot, None)?;
        ctx.dispatch(&Kernel {
            shader: Shader::GeoScanAdd,
            spec: &[WG],
            push: bytemuck::bytes_of(&push),
            groups: grid_1d(blocks * WG as u64, WG),
            reads: &[data, &sums, total],
            writes: &[data],
            flops: 0,
        })?;
    }
    Ok(())
}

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
    fn push(&self) -> Push {
        Push {
            sdf: self.sdf.addr(),
            tab: self.tab.addr(),
            occ: self.occ.address(),
            smask: self.smask.address(),
            cnt: self.cnt.address(),
            counts: self.counts.address(),
            list: self.list.address(),
            cfg: self.cfg.address(),
            voff: self.voff.address(),
            qoff: self.qoff.address(),
            n: self.res,
            scale: self.scale,
            cap_m: self.cap_m,
            ..Default::default()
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
    let base = Push {
        sdf: sdf.addr(),
        tab: tab.addr(),
        occ: occ.address(),
        smask: smask.address(),
        cnt: cnt.address(),
        counts: counts.address(),
        n: res as u32,
        scale,
        ..Default::default()
    };
    ctx.dispatch(&Kernel {
        shader: Shader::FcOcc,
        spec: &[WG],
        push: bytemuck::bytes_of(&base),
        groups: grid_1d(occ_words, WG),
        reads: &[sdf.buffer()],
        writes: &[&occ],
        flops: 0,
    })?;
    ctx.dispatch(&Kernel {
        shader: Shader::FcClassify,
        spec: &[WG],
        push: bytemuck::bytes_of(&base),
        groups: grid_1d(cube_words / 2, WG),
        reads: &[&occ],
        writes: &[&smask, &cnt],
        flops: 0,
    })?;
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
    let p = Push {
        aux: quads.as_ref().map_or(0, |q| q.address()),
        list: list.address(),
        cfg: cfg.address(),
        voff: voff.address(),
        qoff: qoff.address(),
        verts: verts.address(),
        faces: faces.address(),
        cap_m: cap_m as u32,
        cap_v: cap_v as u32,
        cap_f: cap_f as u32,
        ..base
    };
    let pb = bytemuck::bytes_of(&p);
    let mode = method.mode();
    // The passes over surface cubes (or quads) are sized on the GPU from the counts.
    write_args(&ctx, &p, &counts, 0)?;
    ctx.dispatch(&Kernel {
        shader: Shader::FcCompact,
        spec: &[WG, 0],
        push: pb,
        groups: grid_1d(cube_words, WG),
        reads: &[&smask, &cnt],
        writes: &[&list],
        flops: 0,
    })?;
    indirect(&ctx, Shader::FcCount, mode, pb, &counts, CUBE_ARGS, &[&occ, tab.buffer(), &list], &[&cfg, &voff, &qoff])?;
    // Only the M surface cubes take part (M stays on the GPU in counts[0]).
    scan(&ctx, &voff, cap_m, &counts, 1, Some(0))?;
    scan(&ctx, &qoff, cap_m, &counts, 2, Some(0))?;
    indirect(
        &ctx,
        Shader::FcVertices,
        mode,
        pb,
        &counts,
        CUBE_ARGS,
        &[sdf.buffer(), &occ, tab.buffer(), &list, &cfg, &voff],
        &[&verts],
    )?;
    let face_args = if let Some(q) = &quads {
        indirect(&ctx, Shader::FcQuads, mode, pb, &counts, CUBE_ARGS, &[&cfg, &qoff], &[q])?;
        write_args(&ctx, &p, &counts, 1)?
    } else {
        CUBE_ARGS
    };
    let mut face_reads: Vec<&Buffer> = vec![&occ, &smask, &cnt, tab.buffer(), &list, &cfg, &voff, &qoff, &verts];
    face_reads.extend(quads.as_ref());
    indirect(&ctx, Shader::FcFaces, mode, pb, &counts, face_args, &face_reads, &[&faces, &verts])?;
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

/// `fc_args`: dispatch arguments in `counts` for count `which` (0 surface cubes → CUBE_ARGS,
/// 1 quads or 2 touched vertices → QUAD_ARGS). Returns the arguments' offset.
fn write_args(ctx: &Context, p: &Push, counts: &Buffer, which: u32) -> Result<u64> {
    let pa = Push { pad: which, ..*p };
    ctx.dispatch(&Kernel {
        shader: Shader::FcArgs,
        spec: &[WG, 0],
        push: bytemuck::bytes_of(&pa),
        groups: [1, 1, 1],
        reads: &[counts],
        writes: &[counts],
        flops: 0,
    })?;
    Ok(if which == 0 { CUBE_ARGS } else { QUAD_ARGS })
}

/// A pass of glsl/flexicubes.comp sized by the arguments at byte `args` of `counts` (tracked as
/// a read by `dispatch_indirect`, which covers the kernels' own reads of the counts).
#[allow(clippy::too_many_arguments)]
fn indirect(
    ctx: &Context,
    shader: Shader,
    mode: u32,
    push: &[u8],
    counts: &Buffer,
    args: u64,
    reads: &[&Buffer],
    writes: &[&Buffer],
) -> Result<()> {
    ctx.dispatch_indirect(
        &Kernel { shader, spec: &[WG, mode], push, groups: [0; 3], reads, writes, flops: 0 },
        counts,
        args,
    )?;
    Ok(())
}

fn extract_bwd(st: &State, gy: &Tensor) -> Result<Tensor> {
    const OP: &str = "extract_bwd";
    gy.expect_dtype(OP, DType::F32)?;
    let (tv, _) = totals(st.method, st.nv as u64, st.nq as u64);
    gy.expect_shape(OP, &[tv as usize, 3])?;
    let ctx = &st.ctx;
    let r = st.res as u64 + 1;
    let out = Tensor::empty(ctx, st.sdf.shape().clone(), DType::F32)?;
    let sg = grid_1d(st.m as u64, WG);
    let geff = if st.method == Method::DmcTraining {
        let geff = Tensor::empty(ctx, [st.nv as usize, 3], DType::F32)?;
        let p = Push { verts: gy.addr(), aux: geff.addr(), ..st.push() };
        ctx.dispatch(&Kernel {
            shader: Shader::FcBwdCentre,
            spec: &[WG, st.method.mode()],
            push: bytemuck::bytes_of(&p),
            groups: sg,
            reads: &[
                &st.occ,
                &st.smask,
                &st.cnt,
                st.tab.buffer(),
                &st.counts,
                &st.list,
                &st.cfg,
                &st.voff,
                &st.qoff,
                gy.buffer(),
            ],
            writes: &[geff.buffer()],
            flops: 0,
        })?;
        geff
    } else {
        gy.clone()
    };
    // The grid vertices that end a surface edge (at most 8 per surface cube) are listed on the
    // GPU; only they get a gradient, the rest of `out` is zero-filled.
    let occ_words = r * r * even_words(r);
    let cap_t = (8 * st.m as u64).min(r * r * r);
    let scratch = ctx.alloc((occ_words + cap_t + 1) * 4, "extract_bwd touched vertices")?;
    let p = Push { verts: geff.addr(), aux: out.addr(), faces: scratch.address(), ..st.push() };
    let pb = bytemuck::bytes_of(&p);
    let mode = st.method.mode();
    ctx.dispatch(&Kernel {
        shader: Shader::FcBwdMark,
        spec: &[WG, mode],
        push: pb,
        groups: grid_1d(occ_words, WG),
        reads: &[&st.occ],
        writes: &[&scratch],
        flops: 0,
    })?;
    scan(ctx, &scratch, occ_words, &st.counts, 3, None)?;
    ctx.dispatch(&Kernel {
        shader: Shader::FcBwdList,
        spec: &[WG, mode],
        push: pb,
        groups: grid_1d(occ_words, WG),
        reads: &[&st.occ, &scratch],
        writes: &[&scratch],
        flops: 0,
    })?;
    let args = write_args(ctx, &p, &st.counts, 2)?;
    ctx.fill(out.buffer(), 0)?;
    let reads =
        [st.sdf.buffer(), &st.occ, &st.smask, &st.cnt, st.tab.buffer(), &st.cfg, &st.voff, geff.buffer(), &scratch];
    indirect(ctx, Shader::FcBwdSdf, mode, pb, &st.counts, args, &reads, &[out.buffer()])?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ContextOptions;

    /// The GPU exclusive scan against a CPU prefix sum, at sizes around its 4096-element blocks
    /// and odd tails (the 64-bit pair path), with the length given on the host and on the GPU.
    #[test]
    fn scan_matches_cpu_prefix_sum() {
        let ctx = Context::with_options(ContextOptions { validate: true, ..Default::default() }).unwrap();
        let mut rng = crate::seeded::SplitMix64::new(7);
        let mut next = || (rng.next_u64() % 7) as u32;
        for &n in &[1usize, 2, 7, 4095, 4096, 4097, 8193, 70_001, 1_048_579] {
            for gpu_len in [None, Some(n - n / 3), Some(0)] {
                let data: Vec<u32> = (0..n).map(|_| next()).collect();
                let buf = Tensor::from_u32(&ctx, &data, [n]).unwrap();
                let len = gpu_len.unwrap_or(n);
                let total = Tensor::from_u32(&ctx, &[len as u32, 0xDEAD, 0, 0], [4]).unwrap();
                scan(&ctx, buf.buffer(), n as u64, total.buffer(), 1, gpu_len.map(|_| 0)).unwrap();
                let got = buf.to_vec_u32().unwrap();
                let mut acc = 0u32;
                for i in 0..n {
                    let want = if i < len { acc } else { data[i] };
                    assert_eq!(got[i], want, "n {n}, length {len}: element {i}");
                    if i < len {
                        acc += data[i];
                    }
                }
                assert_eq!(total.to_vec_u32().unwrap()[1], acc, "n {n}, length {len}: total");
            }
        }
        assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
    }
}
