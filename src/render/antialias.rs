//! Analytic silhouette antialiasing with gradients to vertex positions (the role of
//! nvdiffrast's `antialias`; derived here from the geometry, `glsl/antialias.comp`).
//!
//! Without it a rendered mask is piecewise constant in the vertex positions and carries no
//! position gradient. For every pair of horizontally or vertically neighbouring pixels with
//! different triangle ids:
//! 1. the **front** triangle T is the nearer of the two pixels' triangles (the covered one when
//!    one pixel is empty); its pixel is `ref`, the other `q`;
//! 2. T's three vertices are projected to pixel coordinates relative to `ref`'s centre, in
//!    (along, across) pair coordinates; the edge through which the segment ref → q leaves T is
//!    the one with the largest crossing `t = s·(a_x b_y − a_y b_x)/(b_y − a_y)` among the edges
//!    that straddle the pair's axis (s = ±1 the direction of q); the pair counts only when
//!    0 ≤ t ≤ 1, the edge is at least 45° steep to the pair axis (flatter edges are the other
//!    axis's pairs), and the edge is a **silhouette**: open, or its neighbouring face's third
//!    vertex (the "wing", from an edge table built on the GPU) projects to the same side as
//!    T's own third vertex, i.e. the surface folds away behind the edge;
//! 3. **coverage**: with unit pixel boxes, T covers the segment up to t, so if t ≥ ½ it covers
//!    a fraction α = t − ½ of q's box and q is blended towards ref's colour:
//!    `out[q] += α·(c[ref] − c[q])`; otherwise ref's box is uncovered by α = ½ − t and
//!    `out[ref] += α·(c[q] − c[ref])`. α ∈ [0, ½], continuous at t = ½.
//!
//! Passes: `aa_pairs` analyses each pixel's (right, down) pairs once into signed blend weights,
//! with their front triangle and exit edge, `aa_fwd` gathers them per pixel; the backward
//! reuses them (no second analysis).
//!
//! Backward: colours get the blend weights' transpose (gathered per pixel, no atomics); the
//! positions get `dL/dt = ±Σ_c gy[target]·(c[src] − c[target])` carried through the crossing
//! formula and the perspective projection to the two vertices of the silhouette edge
//! (scatter-added by `ops::scatter`, deterministic by default). The triangle ids are held
//! fixed, as in the rasterizer's backward.
//!
//! Conventions and limits (as nvdiffrast's): apply it to final colours (or the mask), not to
//! attributes that are shaded later; a triangle smaller than a pixel that hides a silhouette
//! loses it (render at a higher resolution and box-downsample); vertices must be shared
//! between faces (a triangle soup makes every edge a silhouette); intersections between
//! surfaces are not silhouettes and get no gradient. Needs 64-bit atomics for the edge table.

use super::raster::{Raster, NEAR};
use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Buffer, Shader};
use crate::ops::scatter::ScatterAcc;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/antialias.comp (checked at launch).
    struct Push {
        pos: u64, tris: u64, ids: u64, bary: u64, color: u64, dst: u64, gy: u64, acc: u64, keys: u64, cam: u64, pairs: u64,
        cap_mask: u32, ntri: u32, res: u32, channels: u32,
    }
}

/// The edge → opposite-vertices table of a triangle list (open addressing, at most half full):
/// `cap` u64 keys, then `cap` pairs of u32 opposite vertices + 1, in one buffer.
pub struct EdgeTable {
    keys: Buffer,
    cap: u32,
    triangles: Tensor,
}

impl EdgeTable {
    /// Builds the table of `triangles` [T, 3] u32 on the GPU (one pass).
    pub fn build(ctx: &Context, triangles: &Tensor) -> Result<EdgeTable> {
        const OP: &str = "antialias";
        if !ctx.caps().int64_atomics {
            return Err(Error::invalid(OP, "this device has no 64-bit buffer atomics (shaderBufferInt64Atomics)"));
        }
        triangles.expect_dtype(OP, DType::U32)?;
        let nt = triangles.numel() / 3;
        let cap = (2 * 3 * nt).max(64).next_power_of_two();
        if cap > (1 << 30) {
            return Err(Error::invalid(OP, format!("{nt} triangles is too many for the edge table")));
        }
        let keys = ctx.alloc(16 * cap as u64, "antialias edge table")?;
        ctx.fill(&keys, 0)?;
        if nt > 0 {
            let mut a = Args::new();
            let p = Push {
                tris: a.read(triangles),
                keys: a.write(&keys),
                cap_mask: cap as u32 - 1,
                ntri: nt as u32,
                ..Default::default()
            };
            ctx.launch(Shader::AaEdges, &p, a.spec(&[64]), grid_1d(nt as u64, 64))?;
        }
        Ok(EdgeTable { keys, cap: cap as u32, triangles: triangles.clone() })
    }
}

/// The raster's coverage as a [res, res, 1] f32 mask (1 where a triangle covers the pixel
/// centre), the usual input of `antialias` for a silhouette mask: the interpolation of a
/// constant 1 (u + v + (1 − u − v) = 1), so it stays on the GPU.
/// Not on the tape: its derivative with respect to the barycentrics is zero.
pub fn coverage(raster: &Raster) -> Result<Tensor> {
    let ones = Tensor::full(raster.ids.ctx(), vec![raster.positions.dims()[0], 1], 1.0)?;
    let untracked = Raster {
        res: raster.res,
        ids: raster.ids.clone(),
        bary: raster.bary.detach(),
        positions: raster.positions.clone(),
        triangles: raster.triangles.clone(),
        camera: raster.camera,
    };
    super::interpolate::interpolate_raster(&untracked, &ones)
}

/// Antialiases `color` [res, res, C] rendered with `raster` (see the module doc); `edges` is the
/// table of the raster's triangles. Differentiable with respect to `color` and, through the
/// silhouette crossings, the raster's positions (`positions`, the tracked tensor the raster
/// was made from: its gradient is recorded against it).
pub fn antialias(color: &Tensor, raster: &Raster, positions: &Tensor, edges: &EdgeTable) -> Result<Tensor> {
    const OP: &str = "antialias";
    color.expect_dtype(OP, DType::F32)?;
    let r = raster.res as usize;
    let d = color.dims();
    if d.len() != 3 || d[0] != r || d[1] != r || d[2] == 0 {
        return Err(Error::Shape { op: OP, expected: format!("[{r}, {r}, C]"), got: d.to_vec() });
    }
    positions.expect_shape(OP, raster.positions.dims())?;
    if edges.triangles.id() != raster.triangles.id() {
        return Err(Error::invalid(OP, "the edge table was built for other triangles"));
    }
    let ctx = color.ctx();
    let out = Tensor::empty(ctx, color.shape().clone(), DType::F32)?;
    let mut cam: Vec<f32> = super::raster::w2c_rows(&raster.camera).to_vec();
    cam.extend([raster.camera.focal(), NEAR]);
    let bwd = AaBwd {
        color: color.detach(),
        positions: raster.positions.clone(),
        triangles: raster.triangles.clone(),
        ids: raster.ids.clone(),
        bary: raster.bary.detach(),
        keys: edges.keys.clone(),
        cap: edges.cap,
        cam: Tensor::from_f32(ctx, &cam, cam.len())?,
        pairs: Tensor::empty(ctx, vec![r * r, 4], DType::F32)?,
        res: raster.res,
    };
    let groups = grid_1d((r * r) as u64, 256);
    let mut a = Args::new();
    let p = Push { pairs: a.write(&bwd.pairs), ..bwd.push(&mut a) };
    ctx.launch(Shader::AaPairs, &p, a.spec(&[256]), groups)?;
    let mut a = Args::new();
    let p = Push { color: a.read(color), dst: a.write(&out), pairs: a.read(&bwd.pairs), ..bwd.push(&mut a) };
    ctx.launch(Shader::AaFwd, &p, a.spec(&[256]), groups)?;
    Ok(record(&[color, positions], out, || Box::new(bwd)))
}

struct AaBwd {
    color: Tensor,
    positions: Tensor,
    triangles: Tensor,
    ids: Tensor,
    bary: Tensor,
    keys: Buffer,
    cap: u32,
    cam: Tensor,
    /// [P, 4] signed blend weight and edge code of each pixel's (right, down) pairs, from the
    /// forward.
    pairs: Tensor,
    res: u32,
}

impl AaBwd {
    fn push<'a>(&'a self, a: &mut Args<'a>) -> Push {
        Push {
            pos: a.read(&self.positions),
            tris: a.read(&self.triangles),
            ids: a.read(&self.ids),
            bary: a.read(&self.bary),
            color: a.read(&self.color),
            keys: a.read(&self.keys),
            cam: a.read(&self.cam),
            cap_mask: self.cap - 1,
            ntri: (self.triangles.numel() / 3) as u32,
            res: self.res,
            channels: *self.color.dims().last().unwrap_or(&1) as u32,
            ..Default::default()
        }
    }
}

impl Backward for AaBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        gy.expect_shape("antialias_bwd", self.color.dims())?;
        let ctx = gy.ctx();
        let r = self.res as usize;
        let gcolor = Tensor::empty(ctx, self.color.shape().clone(), DType::F32)?;
        let nv = self.positions.dims()[0];
        let acc = if needs[1] { Some(ScatterAcc::new(ctx, 3 * nv, "antialias d positions")?) } else { None };
        let shader = match &acc {
            Some(acc) => acc.pick(Shader::AaBwd, Shader::AaBwdNative, Shader::AaBwdCas),
            None => Shader::AaBwd,
        };
        let mut a = Args::new();
        let p = Push {
            gy: a.read(gy),
            dst: a.write(&gcolor),
            acc: a.write_opt(acc.as_ref()),
            pairs: a.read(&self.pairs),
            ..self.push(&mut a)
        };
        ctx.launch(shader, &p, a.spec(&[256]), grid_1d((r * r) as u64, 256))?;
        let dpos = grad_if(needs[1], || acc.expect("allocated when needed").finish([nv, 3]))?;
        Ok(vec![needs[0].then_some(gcolor), dpos])
    }
    fn name(&self) -> &'static str {
        "antialias"
    }
}
