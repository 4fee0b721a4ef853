//! Exact nearest neighbours on the GPU (`glsl/nn.comp`).
//!
//! The reference points are binned on the host into a uniform grid of cubic cells (a counting
//! sort, O(n)); the grid and the sorted points live on the device and can be queried many times
//! (ICP re-queries the same ground truth). Each query searches Chebyshev rings of cells outward
//! and stops once the best distance is provably below anything in the next ring, so the result
//! is the exact nearest neighbour (up to f32 rounding of the squared distances).

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

const WG: u32 = 64;
/// Cells along the longest side per cube root of the point count (tuned on lavapipe with
/// 32K-point surface samples, `cargo bench --bench eval`: 1.5–2.5 is a plateau, 3 is ~15%
/// slower; at most NN_CELL_FACTOR³·n cells in all).
const NN_CELL_FACTOR: f64 = 2.0;

push_block! {
    /// Mirrors `Push` in glsl/nn.comp (checked at launch).
    struct Push {
        pts: u64,
        cells: u64,
        queries: u64,
        out_d: u64,
        out_i: u64,
        lo: [f32; 3],
        h: f32,
        dims: [i32; 3],
        nq: u32,
    }
}

/// Host-side binning: cell geometry, per-cell offsets and the points in cell order.
struct Binned {
    lo: [f32; 3],
    h: f32,
    dims: [i32; 3],
    /// Offsets into `sorted`, one per cell plus the end.
    starts: Vec<u32>,
    /// xyz + original index (f32 bits) per point, in cell order.
    sorted: Vec<f32>,
}

/// The (clamped) cell of a point.
fn cell3(p: &[f32; 3], lo: [f32; 3], h: f32, dims: [i32; 3]) -> [i32; 3] {
    [0, 1, 2].map(|k| (((p[k] - lo[k]) / h).floor() as i32).clamp(0, dims[k] - 1))
}

/// Spreads the low 10 bits of `v` to every third bit (Morton interleave).
fn spread3(v: u32) -> u64 {
    let mut x = (v & 0x3ff) as u64;
    x = (x | (x << 16)) & 0x0300_00ff;
    x = (x | (x << 8)) & 0x0300_f00f;
    x = (x | (x << 4)) & 0x030c_30c3;
    x = (x | (x << 2)) & 0x0924_9249;
    x
}

/// xyz + original index (f32 bits) per point, ordered by the Morton code of its cell in the
/// grid (`lo`, `h`, `dims`): consecutive queries then lie in a few neighbouring cells, which
/// neighbouring invocations walk the same cells.
fn morton_packed(points: &[[f32; 3]], lo: [f32; 3], h: f32, dims: [i32; 3]) -> Vec<f32> {
    let mut keys: Vec<u64> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let c = cell3(p, lo, h, dims);
            let m = spread3(c[0] as u32) | (spread3(c[1] as u32) << 1) | (spread3(c[2] as u32) << 2);
            (m << 32) | i as u64
        })
        .collect();
    keys.sort_unstable();
    let mut out = vec![0f32; 4 * points.len()];
    for (o, &k) in out.chunks_exact_mut(4).zip(&keys) {
        let i = (k & 0xffff_ffff) as usize;
        o[..3].copy_from_slice(&points[i]);
        o[3] = f32::from_bits(i as u32);
    }
    out
}

fn bin(points: &[[f32; 3]]) -> Binned {
    let n = points.len();
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let ext: Vec<f32> = (0..3).map(|k| hi[k] - lo[k]).collect();
    let emax = ext.iter().cloned().fold(0.0f32, f32::max).max(1e-6);
    // NN_CELL_FACTOR·n^(1/3) cells along the longest side (at most 256): for surface samples
    // that leaves a few points per occupied cell.
    let g = ((NN_CELL_FACTOR * (n as f64).cbrt()).ceil() as i32).clamp(1, 256);
    let h = emax / g as f32 * (1.0 + 1e-5);
    let dims = [0, 1, 2].map(|k| ((ext[k] / h).floor() as i32 + 1).clamp(1, 256));
    let ncell = (dims[0] * dims[1] * dims[2]) as usize;
    let cells: Vec<usize> = points
        .iter()
        .map(|p| {
            let c = cell3(p, lo, h, dims);
            ((c[2] * dims[1] + c[1]) * dims[0] + c[0]) as usize
        })
        .collect();
    // Counting sort; each point's rank within its cell is taken while counting, so the scatter
    // needs no second per-cell cursor array.
    let mut starts = vec![0u32; ncell + 1];
    let rank: Vec<u32> = cells
        .iter()
        .map(|&c| {
            let r = starts[c + 1];
            starts[c + 1] += 1;
            r
        })
        .collect();
    for i in 0..ncell {
        starts[i + 1] += starts[i];
    }
    let mut sorted = vec![0f32; 4 * n];
    for (i, ((p, &c), &r)) in points.iter().zip(&cells).zip(&rank).enumerate() {
        let j = (starts[c] + r) as usize;
        sorted[4 * j..4 * j + 3].copy_from_slice(p);
        sorted[4 * j + 3] = f32::from_bits(i as u32);
    }
    Binned { lo, h, dims, starts, sorted }
}

/// A point set uploaded with its grid, ready to answer nearest-neighbour queries.
pub struct PointGrid {
    ctx: Context,
    n: usize,
    lo: [f32; 3],
    h: f32,
    dims: [i32; 3],
    pts: Tensor,
    cells: Tensor,
    /// The points themselves in Morton order of their cells (spatially coherent queries).
    morton_host: Vec<f32>,
}

/// Nearest neighbour of every query: squared distance and index into the reference set.
#[derive(Clone, Debug)]
pub struct Nearest {
    pub dist2: Vec<f32>,
    pub index: Vec<u32>,
}

fn check(op: &'static str, points: &[[f32; 3]]) -> Result<()> {
    if points.len() >= (1 << 31) {
        return Err(Error::invalid(op, format!("{} points exceed the 2^31 limit", points.len())));
    }
    if let Some((i, p)) = points.iter().enumerate().find(|(_, p)| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::invalid(op, format!("point {i} is not finite: {p:?}")));
    }
    Ok(())
}

impl PointGrid {
    /// Bins and uploads `points` (at least one, all finite).
    pub fn new(ctx: &Context, points: &[[f32; 3]]) -> Result<PointGrid> {
        check("nn::PointGrid", points)?;
        if points.is_empty() {
            return Err(Error::invalid("nn::PointGrid", "the reference point set is empty"));
        }
        let b = bin(points);
        let pts = Tensor::from_f32(ctx, &b.sorted, b.sorted.len())?;
        let cells = Tensor::from_u32(ctx, &b.starts, b.starts.len())?;
        let morton_host = morton_packed(points, b.lo, b.h, b.dims);
        Ok(PointGrid { ctx: ctx.clone(), n: points.len(), lo: b.lo, h: b.h, dims: b.dims, pts, cells, morton_host })
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Grid cells per axis (for diagnostics).
    pub fn dims(&self) -> [i32; 3] {
        self.dims
    }

    /// Nearest reference point of every query (exact).
    pub fn query(&self, queries: &[[f32; 3]]) -> Result<Nearest> {
        check("nn::query", queries)?;
        // Spatially sorted queries make neighbouring invocations walk the same cells.
        let packed = morton_packed(queries, self.lo, self.h, self.dims);
        self.query_packed(&packed, queries.len())
    }

    /// The grid's own points as queries against `other` (both directions of a Chamfer distance
    /// reuse the binning done for the grids). Results are in the original order of `self`.
    pub fn query_self_against(&self, other: &PointGrid) -> Result<Nearest> {
        other.query_packed(&self.morton_host, self.n)
    }

    fn query_packed(&self, packed: &[f32], nq: usize) -> Result<Nearest> {
        if nq == 0 {
            return Ok(Nearest { dist2: vec![], index: vec![] });
        }
        let q = Tensor::from_f32(&self.ctx, packed, packed.len())?;
        let out_d = Tensor::empty(&self.ctx, nq, DType::F32)?;
        let out_i = Tensor::empty(&self.ctx, nq, DType::U32)?;
        let mut a = Args::new();
        let push = Push {
            pts: a.read(&self.pts),
            cells: a.read(&self.cells),
            queries: a.read(&q),
            out_d: a.write(&out_d),
            out_i: a.write(&out_i),
            lo: self.lo,
            h: self.h,
            dims: self.dims,
            nq: nq as u32,
        };
        // Whole subgroups: the shader shares candidates across a subgroup (WG a multiple of SG).
        let sg = self.ctx.caps().subgroup_size.max(1);
        let wg = WG.max(sg);
        self.ctx.launch(Shader::Nn, &push, a.spec(&[wg, sg]), grid_1d(nq as u64, wg))?;
        Ok(Nearest { dist2: out_d.to_vec_f32()?, index: out_i.to_vec_u32()? })
    }
}

/// Brute-force nearest neighbours on the host in f64 (for tests and tiny sets).
pub fn brute_force(reference: &[[f32; 3]], queries: &[[f32; 3]]) -> Nearest {
    let mut dist2 = Vec::with_capacity(queries.len());
    let mut index = Vec::with_capacity(queries.len());
    for q in queries {
        let mut best = (f64::INFINITY, u32::MAX);
        for (j, r) in reference.iter().enumerate() {
            let d: f64 = (0..3).map(|k| (q[k] as f64 - r[k] as f64).powi(2)).sum();
            if d < best.0 {
                best = (d, j as u32);
            }
        }
        dist2.push(best.0 as f32);
        index.push(best.1);
    }
    Nearest { dist2, index }
}
