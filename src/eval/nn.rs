//! Exact nearest neighbours: on the GPU (`glsl/nn.comp`) or, on a CPU device, in native host
//! threads running the same search ([`NnBackend`]).
//!
//! The reference points are binned on the host into a uniform grid of cubic cells (a counting
//! sort, O(n)); the grid and the sorted points live on the device (or stay on the host) and can
//! be queried many times (ICP re-queries the same ground truth). Each query searches Chebyshev
//! rings of cells outward and stops once the best distance is provably below anything in the
//! next ring, so the result is the exact nearest neighbour (up to f32 rounding of the squared
//! distances).
//!
//! Why a host path: the search is a chain of scattered loads, and on lavapipe those run at
//! ≈ 0.1 G loads/s (`dimer info --bench`, "scattered"), an order of magnitude below what the
//! same CPU's caches give native code; every query also pays an upload and a read-back. So on
//! a device whose type is CPU the host threads are the faster way to the same exact answer
//! (`cargo bench --bench eval` times both); on a GPU the kernel is.

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

const WG: u32 = 64;
/// Cells along the longest side per cube root of the point count, for the device kernel (tuned
/// on lavapipe with 32K-point surface samples, `cargo bench --bench eval`: 1.5–2.5 is a
/// plateau, 3 is ~15% slower; at most NN_CELL_FACTOR³·n cells in all).
const NN_CELL_FACTOR: f64 = 2.0;
/// The same for the host search, where a cell costs a cache line of offsets and the dense
/// offsets array is built per grid (32K points, both directions: factor 1.0 / 1.5 / 2.0 / 3.0
/// took 16.9 / 13.7 / 16.6 / 22.8 ms to query and 2.8 / 2.2 / 4.1 / 8.6 ms to build).
const NN_CELL_FACTOR_HOST: f64 = 1.5;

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

/// Cell geometry (origin, side, cells per axis) over the box `lo`..`hi` for `n` points:
/// factor·n^(1/3) cells along the longest side (at most 256), which for surface samples leaves
/// a few points per occupied cell.
fn geometry(lo: [f32; 3], hi: [f32; 3], n: usize, factor: f64) -> ([f32; 3], f32, [i32; 3]) {
    let ext: Vec<f32> = (0..3).map(|k| hi[k] - lo[k]).collect();
    let emax = ext.iter().cloned().fold(0.0f32, f32::max).max(1e-6);
    let g = ((factor * (n as f64).cbrt()).ceil() as i32).clamp(1, 256);
    let h = emax / g as f32 * (1.0 + 1e-5);
    let dims = [0, 1, 2].map(|k| ((ext[k] / h).floor() as i32 + 1).clamp(1, 256));
    (lo, h, dims)
}

fn bounds(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

fn bin(points: &[[f32; 3]], factor: f64) -> Binned {
    let (lo, hi) = bounds(points);
    bin_in(points, geometry(lo, hi, points.len(), factor))
}

/// Counting sort of `points` into the cells of `geom` (points outside go to the nearest cell).
fn bin_in(points: &[[f32; 3]], geom: ([f32; 3], f32, [i32; 3])) -> Binned {
    let (lo, h, dims) = geom;
    let n = points.len();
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

/// Where [`PointGrid`] queries run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NnBackend {
    /// `glsl/nn.comp` on the context's device.
    Device,
    /// The same search in native threads on the host (one per core).
    Host,
}

impl NnBackend {
    /// `Host` on a device of type CPU (lavapipe, SwiftShader), `Device` otherwise;
    /// `DIMER_NN=host|device` overrides.
    pub fn auto(ctx: &Context) -> NnBackend {
        if crate::gpu::prefer_host(ctx, "DIMER_NN") {
            NnBackend::Host
        } else {
            NnBackend::Device
        }
    }

    /// Cells along the longest side per cube root of the point count for this backend.
    fn cell_factor(self) -> f64 {
        match self {
            NnBackend::Device => NN_CELL_FACTOR,
            NnBackend::Host => NN_CELL_FACTOR_HOST,
        }
    }
}

/// The binned reference points, where the queries read them: on the device, or on the host,
/// where the points in cell order are [`PointGrid::self_queries`] and `starts` their cells.
enum Storage {
    Device { pts: Tensor, cells: Tensor },
    Host { starts: Vec<u32> },
}

/// A point set binned into its grid (and uploaded, for [`NnBackend::Device`]), ready to answer
/// nearest-neighbour queries.
pub struct PointGrid {
    ctx: Context,
    n: usize,
    lo: [f32; 3],
    h: f32,
    dims: [i32; 3],
    storage: Storage,
    /// The grid's own points as packed queries (xyz + original index bits) in a spatially
    /// coherent order: Morton order of their cells for the device (neighbouring invocations walk
    /// the same cells), cell order for the host (the binned points themselves, no sort).
    self_queries: Vec<f32>,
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

/// [`check`] for a set a grid is built from, which must also be non-empty.
fn check_reference(op: &'static str, what: &str, points: &[[f32; 3]]) -> Result<()> {
    check(op, points)?;
    if points.is_empty() {
        return Err(Error::invalid(op, format!("the {what} point set is empty")));
    }
    Ok(())
}

impl PointGrid {
    /// Bins `points` (at least one, all finite) for the backend [`NnBackend::auto`] picks.
    pub fn new(ctx: &Context, points: &[[f32; 3]]) -> Result<PointGrid> {
        Self::with_backend(ctx, points, NnBackend::auto(ctx))
    }

    /// Bins `points` and, for [`NnBackend::Device`], uploads them.
    pub fn with_backend(ctx: &Context, points: &[[f32; 3]], backend: NnBackend) -> Result<PointGrid> {
        check_reference("nn::PointGrid", "reference", points)?;
        let b = bin(points, backend.cell_factor());
        Self::from_binned(ctx, points, b, backend)
    }

    fn from_binned(ctx: &Context, points: &[[f32; 3]], b: Binned, backend: NnBackend) -> Result<PointGrid> {
        let (storage, self_queries) = match backend {
            NnBackend::Device => (
                Storage::Device {
                    pts: Tensor::from_f32(ctx, &b.sorted, b.sorted.len())?,
                    cells: Tensor::from_u32(ctx, &b.starts, b.starts.len())?,
                },
                morton_packed(points, b.lo, b.h, b.dims),
            ),
            // The binned points are both what the search reads and the self-queries.
            NnBackend::Host => (Storage::Host { starts: b.starts }, b.sorted),
        };
        Ok(PointGrid { ctx: ctx.clone(), n: points.len(), lo: b.lo, h: b.h, dims: b.dims, storage, self_queries })
    }

    /// Both sets of a Chamfer distance binned into one cell geometry (over both sets' bounds),
    /// each as [`PointGrid::with_backend`] would. On the host, `a.query_self_against(&b)` then
    /// walks the shared cells: the candidates of a cell's 3³ neighbourhood are gathered once
    /// for all queries in that cell.
    pub fn pair(ctx: &Context, a: &[[f32; 3]], b: &[[f32; 3]]) -> Result<(PointGrid, PointGrid)> {
        let backend = NnBackend::auto(ctx);
        check_reference("nn::PointGrid::pair", "first", a)?;
        check_reference("nn::PointGrid::pair", "second", b)?;
        let ((la, ha), (lb, hb)) = (bounds(a), bounds(b));
        let lo = [0, 1, 2].map(|k| la[k].min(lb[k]));
        let hi = [0, 1, 2].map(|k| ha[k].max(hb[k]));
        let geom = geometry(lo, hi, a.len().max(b.len()), backend.cell_factor());
        Ok((Self::from_binned(ctx, a, bin_in(a, geom), backend)?, Self::from_binned(ctx, b, bin_in(b, geom), backend)?))
    }

    pub fn backend(&self) -> NnBackend {
        match self.storage {
            Storage::Device { .. } => NnBackend::Device,
            Storage::Host { .. } => NnBackend::Host,
        }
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
        if let (Some(me), Some(them)) = (self.host_cells(), other.host_cells()) {
            if (me.lo, me.h, me.dims) == (them.lo, them.h, them.dims) {
                return Ok(them.query_cells(&me));
            }
        }
        other.query_packed(&self.self_queries, self.n)
    }

    fn host_cells(&self) -> Option<HostCells<'_>> {
        match &self.storage {
            Storage::Host { starts } => {
                Some(HostCells { lo: self.lo, h: self.h, dims: self.dims, starts, pts: &self.self_queries })
            }
            Storage::Device { .. } => None,
        }
    }

    fn query_packed(&self, packed: &[f32], nq: usize) -> Result<Nearest> {
        if nq == 0 {
            return Ok(Nearest { dist2: vec![], index: vec![] });
        }
        let (pts, cells) = match &self.storage {
            Storage::Device { pts, cells } => (pts, cells),
            Storage::Host { .. } => {
                return Ok(self.host_cells().expect("host storage").query(packed));
            }
        };
        let q = Tensor::from_f32(&self.ctx, packed, packed.len())?;
        let out_d = Tensor::empty(&self.ctx, nq, DType::F32)?;
        let out_i = Tensor::empty(&self.ctx, nq, DType::U32)?;
        let mut a = Args::new();
        let push = Push {
            pts: a.read(pts),
            cells: a.read(cells),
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

/// The binned points as the host search reads them (the layout of the device buffers).
struct HostCells<'a> {
    lo: [f32; 3],
    h: f32,
    dims: [i32; 3],
    /// Offsets into `pts` (in points), one per cell plus the end; cell (z·ny + y)·nx + x.
    starts: &'a [u32],
    /// xyz + original index bits per point, in cell order.
    pts: &'a [f32],
}

/// Squared distance from `v` to the slab [lo + i·h, lo + (i+1)·h) along one axis.
fn slab2(v: f32, lo: f32, h: f32, i: i32) -> f32 {
    let a = lo + i as f32 * h;
    let d = (a - v).max(v - (a + h)).max(0.0);
    d * d
}

/// Threads for `nq` host queries: one per core, at least 256 queries each.
fn host_threads(nq: usize) -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(nq.div_ceil(256)).max(1)
}

/// Runs `work` on each part in its own thread and scatters the (original query index, d²,
/// index) triples it returns into a [`Nearest`] of `nq` queries.
fn gather_parallel<P: Sync>(nq: usize, parts: &[P], work: impl Fn(&P) -> Vec<(u32, f32, u32)> + Sync) -> Nearest {
    let done: Vec<Vec<(u32, f32, u32)>> = std::thread::scope(|s| {
        let handles: Vec<_> = parts.iter().map(|p| s.spawn(|| work(p))).collect();
        handles.into_iter().map(|h| h.join().expect("nn host thread")).collect()
    });
    let mut out = Nearest { dist2: vec![0.0; nq], index: vec![0; nq] };
    for (idx, d2, i) in done.into_iter().flatten() {
        out.dist2[idx as usize] = d2;
        out.index[idx as usize] = i;
    }
    out
}

impl HostCells<'_> {
    /// Nearest neighbours of `packed` (xyz + original index bits, spatially ordered), split into
    /// one contiguous run of queries per core; results in the queries' original order.
    fn query(&self, packed: &[f32]) -> Nearest {
        let nq = packed.len() / 4;
        let per = nq.div_ceil(host_threads(nq));
        let runs: Vec<&[f32]> = packed.chunks(4 * per).collect();
        gather_parallel(nq, &runs, |run| self.query_run(run))
    }

    /// Nearest neighbours of the points of `queries`, binned in this grid's own cells: per
    /// query cell, the points of the 3³ neighbouring cells are gathered once and scanned for
    /// each of its queries; a query whose best is not provably final after that (farther than
    /// h + its distance to its cell's faces) goes on with the ring search. Query cells are
    /// split into one contiguous range per core, balanced by query count.
    fn query_cells(&self, queries: &HostCells) -> Nearest {
        let nq = queries.pts.len() / 4;
        let ncell = queries.starts.len() - 1;
        let threads = host_threads(nq);
        // Cell ranges with about nq / threads queries each.
        let mut cuts = vec![0usize];
        for t in 1..threads {
            let target = (t * nq / threads) as u32;
            cuts.push(queries.starts.partition_point(|&s| s < target).min(ncell).max(*cuts.last().unwrap()));
        }
        cuts.push(ncell);
        let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1])).collect();
        gather_parallel(nq, &ranges, |&(a, b)| self.cells_run(queries, a, b))
    }

    fn cells_run(&self, queries: &HostCells, c0: usize, c1: usize) -> Vec<(u32, f32, u32)> {
        let (lo, h, dims) = (self.lo, self.h, self.dims);
        let mut out = Vec::new();
        let mut cand: Vec<f32> = Vec::new();
        for c in c0..c1 {
            let (qa, qb) = (queries.starts[c] as usize, queries.starts[c + 1] as usize);
            if qa == qb {
                continue;
            }
            let (x, y, z) = (c as i32 % dims[0], (c as i32 / dims[0]) % dims[1], c as i32 / (dims[0] * dims[1]));
            cand.clear();
            let (x0, x1) = ((x - 1).max(0), (x + 1).min(dims[0] - 1));
            for zz in (z - 1).max(0)..=(z + 1).min(dims[2] - 1) {
                for yy in (y - 1).max(0)..=(y + 1).min(dims[1] - 1) {
                    let (a, b) = (self.starts[self.cell(x0, yy, zz)], self.starts[self.cell(x1, yy, zz) + 1]);
                    cand.extend_from_slice(&self.pts[4 * a as usize..4 * b as usize]);
                }
            }
            // The cell's box, for each query's distance to its faces.
            let cell_lo = [lo[0] + x as f32 * h, lo[1] + y as f32 * h, lo[2] + z as f32 * h];
            for q4 in queries.pts[4 * qa..4 * qb].chunks_exact(4) {
                let q = [q4[0], q4[1], q4[2]];
                let mut best = (f32::INFINITY, u32::MAX, [0f32; 3]);
                scan_points(&cand, q, &mut best);
                let m = (0..3)
                    .map(|k| (q[k] - cell_lo[k]).min(cell_lo[k] + h - q[k]))
                    .fold(f32::INFINITY, f32::min)
                    .max(0.0);
                let bound = h + m;
                if best.0 > bound * bound {
                    self.search(q, &mut best);
                }
                out.push((q4[3].to_bits(), best.0, best.1));
            }
        }
        out
    }

    /// (original query index, best d², best point's original index) for a run of queries.
    /// Each search starts from the previous query's answer (a real point, so a valid bound:
    /// consecutive queries are neighbours in Morton order), then visits the rings as
    /// `glsl/nn.comp` does.
    fn query_run(&self, run: &[f32]) -> Vec<(u32, f32, u32)> {
        let mut out = Vec::with_capacity(run.len() / 4);
        let mut seed: Option<([f32; 3], u32)> = None;
        for q4 in run.chunks_exact(4) {
            let q = [q4[0], q4[1], q4[2]];
            let mut best = (f32::INFINITY, u32::MAX, [0f32; 3]);
            if let Some((p, i)) = seed {
                best = (dist2(p, q), i, p);
            }
            self.search(q, &mut best);
            seed = Some((best.2, best.1));
            out.push((q4[3].to_bits(), best.0, best.1));
        }
        out
    }

    fn scan(&self, a: u32, b: u32, q: [f32; 3], best: &mut (f32, u32, [f32; 3])) {
        scan_points(&self.pts[4 * a as usize..4 * b as usize], q, best);
    }

    fn cell(&self, x: i32, y: i32, z: i32) -> usize {
        ((z * self.dims[1] + y) * self.dims[0] + x) as usize
    }

    fn search(&self, q: [f32; 3], best: &mut (f32, u32, [f32; 3])) {
        let (lo, h, dims) = (self.lo, self.h, self.dims);
        let rel = [0, 1, 2].map(|k| (q[k] - lo[k]) / h);
        let c = [0, 1, 2].map(|k| (rel[k].floor() as i32).clamp(0, dims[k] - 1));
        let f = [0, 1, 2].map(|k| rel[k] - c[k] as f32);
        let m = f.iter().map(|&v| v.min(1.0 - v)).fold(f32::INFINITY, f32::min).max(0.0) * h;
        let own = self.cell(c[0], c[1], c[2]);
        self.scan(self.starts[own], self.starts[own + 1], q, best);
        let maxr = dims[0].max(dims[1]).max(dims[2]);
        for r in 1..=maxr {
            let lb0 = (r - 1) as f32 * h + m;
            if best.0 <= lb0 * lb0 {
                break;
            }
            let (z0, z1) = ((c[2] - r).max(0), (c[2] + r).min(dims[2] - 1));
            let (y0, y1) = ((c[1] - r).max(0), (c[1] + r).min(dims[1] - 1));
            let (x0, x1) = ((c[0] - r).max(0), (c[0] + r).min(dims[0] - 1));
            for z in z0..=z1 {
                let zface = (z - c[2]).abs() == r;
                let dz2 = slab2(q[2], lo[2], h, z);
                if dz2 > best.0 {
                    continue;
                }
                for y in y0..=y1 {
                    let dyz2 = dz2 + slab2(q[1], lo[1], h, y);
                    if dyz2 > best.0 {
                        continue;
                    }
                    if zface || (y - c[1]).abs() == r {
                        let (mut a, mut b) = (x0, x1);
                        if best.0 < f32::INFINITY {
                            let s = (best.0 - dyz2).sqrt();
                            a = a.max(((q[0] - s - lo[0]) / h).floor() as i32);
                            b = b.min(((q[0] + s - lo[0]) / h).floor() as i32);
                        }
                        if a <= b {
                            self.scan(self.starts[self.cell(a, y, z)], self.starts[self.cell(b, y, z) + 1], q, best);
                        }
                    } else {
                        for x in [c[0] - r, c[0] + r] {
                            if (0..dims[0]).contains(&x) && dyz2 + slab2(q[0], lo[0], h, x) <= best.0 {
                                let k = self.cell(x, y, z);
                                self.scan(self.starts[k], self.starts[k + 1], q, best);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Updates `best` (d², original index, point) with the nearer of `pts` (packed xyz + index bits).
fn scan_points(pts: &[f32], q: [f32; 3], best: &mut (f32, u32, [f32; 3])) {
    for r in pts.chunks_exact(4) {
        let p = [r[0], r[1], r[2]];
        let d2 = dist2(p, q);
        if d2 < best.0 {
            *best = (d2, r[3].to_bits(), p);
        }
    }
}

fn dist2(p: [f32; 3], q: [f32; 3]) -> f32 {
    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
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
