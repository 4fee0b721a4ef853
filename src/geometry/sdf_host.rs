//! The ground-truth SDF of `glsl/sdf.comp` in host threads, for devices of type CPU
//! ([`SdfBackend::Host`]). The roofline says why (README, "Performance"): lavapipe runs every
//! global load as a per-lane loop, scattered ones at ≈ 0.1 G/s, and a BVH traversal is nothing
//! but scattered loads, so on a CPU device native threads walk the same BVH far faster.
//!
//! The arithmetic is the kernel's, routine for routine (`tri_dist2`, `box_dist2`,
//! `tri_winding`, the far-field dipole, the same traversal orders and pruning tests, f32
//! throughout), so the two backends agree to rounding (`tests/geometry.rs` compares them).
//! One thing is added: each traversal starts with an upper bound, the distance to the
//! triangle nearest to the previous query of the same thread (the previous vertex of a grid
//! row). That bound is a distance to an actual triangle by the same routine, so pruning with it
//! only skips nodes that cannot hold a nearer triangle and the minimum is unchanged; it makes
//! most of a near-field traversal's early descent unnecessary.

use super::bvh::{Bvh, GpuNode};
use super::sdf_grid::Grid;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Depth-first stacks need at most depth + 1 entries and `bvh.rs` caps the depth at 30.
const STACK: usize = 64;
const INV_4PI: f32 = 0.079_577_47;

type V3 = [f32; 3];

#[inline(always)]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline(always)]
fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline(always)]
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline(always)]
fn axpy(a: V3, s: f32, b: V3) -> V3 {
    [a[0] - s * b[0], a[1] - s * b[1], a[2] - s * b[2]]
}

/// Squared distance from `q` to triangle (a, b, c): the kernel's `tri_dist2` (Ericson 5.1.5).
#[inline(always)]
fn tri_dist2(q: V3, a: V3, b: V3, c: V3) -> f32 {
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(q, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return dot(ap, ap);
    }
    let bp = sub(q, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return dot(bp, bp);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let e = axpy(ap, d1 / (d1 - d3), ab);
        return dot(e, e);
    }
    let cp = sub(q, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return dot(cp, cp);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let e = axpy(ap, d2 / (d2 - d6), ac);
        return dot(e, e);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let e = axpy(bp, (d4 - d3) / ((d4 - d3) + (d5 - d6)), sub(c, b));
        return dot(e, e);
    }
    let nrm = cross(ab, ac);
    let nn = dot(nrm, nrm);
    if nn <= 0.0 {
        return dot(ap, ap);
    }
    let t = dot(ap, nrm);
    t * t / nn
}

#[inline(always)]
fn box_dist2(q: V3, n: &GpuNode) -> f32 {
    let d = [0, 1, 2].map(|k| (n.lo[k] - q[k]).max(q[k] - n.hi[k]).max(0.0));
    dot(d, d)
}

/// Signed solid angle of (a, b, c) seen from q, over 4π: the kernel's `tri_winding`.
#[inline(always)]
fn tri_winding(q: V3, a: V3, b: V3, c: V3) -> f32 {
    let (x, y, z) = (sub(a, q), sub(b, q), sub(c, q));
    let (lx, ly, lz) = (dot(x, x).sqrt(), dot(y, y).sqrt(), dot(z, z).sqrt());
    let det = dot(x, cross(y, z));
    let den = lx * ly * lz + dot(x, y) * lz + dot(x, z) * ly + dot(y, z) * lx;
    if det == 0.0 && den == 0.0 {
        return 0.0;
    }
    2.0 * det.atan2(den) * INV_4PI
}

/// A BVH and the far-field acceptance ratio: what the host queries read.
pub(super) struct HostSdf<'a> {
    nodes: &'a [GpuNode],
    /// [a.xyz, 0, b.xyz, 0, c.xyz, 0] per triangle, in leaf order (`Bvh::tris`).
    tris: &'a [[f32; 12]],
    beta: f32,
}

/// Per-thread traversal state: the stacks and the triangle nearest to the previous query.
struct Walker {
    node: [u32; STACK],
    dist: [f32; STACK],
    last: u32,
}

impl<'a> HostSdf<'a> {
    pub(super) fn new(bvh: &'a Bvh, beta: f32) -> HostSdf<'a> {
        HostSdf { nodes: &bvh.nodes, tris: &bvh.tris, beta }
    }

    /// The corners of triangle `t` (leaf order).
    #[inline(always)]
    fn corners(&self, t: u32) -> [V3; 3] {
        let v = &self.tris[t as usize];
        [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]]
    }

    /// The kernel's `unsigned_dist2`, seeded with the distance to `w.last`.
    fn unsigned_dist2(&self, w: &mut Walker, q: V3) -> f32 {
        let [a, b, c] = self.corners(w.last);
        let mut best = tri_dist2(q, a, b, c);
        let mut sp = 1;
        w.node[0] = 0;
        w.dist[0] = box_dist2(q, &self.nodes[0]);
        while sp > 0 {
            sp -= 1;
            if w.dist[sp] >= best {
                continue;
            }
            let i = w.node[sp] as usize;
            let n = &self.nodes[i];
            if n.count > 0 {
                for t in n.first..n.first + n.count {
                    let [a, b, c] = self.corners(t);
                    let d = tri_dist2(q, a, b, c);
                    if d < best {
                        best = d;
                        w.last = t;
                    }
                }
            } else {
                let (l, r) = (i + 1, n.first as usize);
                let (dl, dr) = (box_dist2(q, &self.nodes[l]), box_dist2(q, &self.nodes[r]));
                let (nf, nn) = if dl <= dr { (r, l) } else { (l, r) };
                let (df, dn) = (dl.max(dr), dl.min(dr));
                if df < best && sp < STACK {
                    (w.node[sp], w.dist[sp]) = (nf as u32, df);
                    sp += 1;
                }
                if dn < best && sp < STACK {
                    (w.node[sp], w.dist[sp]) = (nn as u32, dn);
                    sp += 1;
                }
            }
        }
        best
    }

    /// The kernel's `winding`: Barill et al.'s fast winding number through the same BVH.
    fn winding(&self, w: &mut Walker, q: V3) -> f32 {
        let b2 = self.beta * self.beta;
        let mut sum = 0.0f32;
        let mut sp = 1;
        w.node[0] = 0;
        while sp > 0 {
            sp -= 1;
            let i = w.node[sp] as usize;
            let n = &self.nodes[i];
            let dc = sub(n.centre, q);
            let d2 = dot(dc, dc);
            if d2 > b2 * n.radius * n.radius {
                sum += dot(n.normal_sum, dc) * INV_4PI / (d2 * d2.sqrt());
                continue;
            }
            if n.count > 0 {
                for t in n.first..n.first + n.count {
                    let [a, b, c] = self.corners(t);
                    sum += tri_winding(q, a, b, c);
                }
            } else if sp + 2 <= STACK {
                w.node[sp] = n.first;
                w.node[sp + 1] = i as u32 + 1;
                sp += 2;
            }
        }
        sum
    }

    /// Signed distance (negative where |w| > 0.5) and the winding number at `q`.
    fn signed(&self, w: &mut Walker, q: V3) -> (f32, f32) {
        let d = self.unsigned_dist2(w, q).sqrt();
        let wn = self.winding(w, q);
        (if wn.abs() > 0.5 { -d } else { d }, wn)
    }

    /// Signed distances (and winding numbers) at `points`, split over the machine's cores.
    pub(super) fn points(&self, points: &[V3], with_winding: bool) -> (Vec<f32>, Option<Vec<f32>>) {
        let mut sdf = vec![0f32; points.len()];
        let mut wn = vec![0f32; if with_winding { points.len() } else { 0 }];
        const RUN: usize = 1024;
        let jobs = Mutex::new(points.chunks(RUN).zip(sdf.chunks_mut(RUN)).zip(optional_chunks(&mut wn, RUN)));
        parallel(
            jobs,
            |((pts, out), mut w)| {
                let mut walker = Walker::new();
                for (i, &q) in pts.iter().enumerate() {
                    let (s, wi) = self.signed(&mut walker, q);
                    out[i] = s;
                    if let Some(w) = w.as_deref_mut() {
                        w[i] = wi;
                    }
                }
            },
            &mut || {},
        );
        (sdf, with_winding.then_some(wn))
    }

    /// Signed distances (and winding numbers) at the (N+1)³ vertices of `grid`, flat index
    /// i·(N+1)² + j·(N+1) + k, a task being a few rows of fixed (i, j); `progress(done, total)`
    /// counts vertices and is called from the calling thread.
    pub(super) fn grid(
        &self,
        grid: &Grid,
        with_winding: bool,
        progress: &mut dyn FnMut(u64, u64),
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let s = grid.side();
        let total = grid.num_vertices();
        let mut sdf = vec![0f32; total];
        let mut wn = vec![0f32; if with_winding { total } else { 0 }];
        // Rows per task: enough work to amortise the queue, small enough to balance.
        let rows = (4096 / s).max(1);
        let task = rows * s;
        let jobs = Mutex::new(sdf.chunks_mut(task).zip(optional_chunks(&mut wn, task)).enumerate());
        let done = AtomicUsize::new(0);
        let work = |(t, (out, mut w)): (usize, (&mut [f32], Option<&mut [f32]>))| {
            let mut walker = Walker::new();
            for (r, row) in out.chunks_mut(s).enumerate() {
                let ij = t * rows + r;
                let (i, j) = (ij / s, ij % s);
                for (k, o) in row.iter_mut().enumerate() {
                    let (v, wi) = self.signed(&mut walker, grid.position(i, j, k));
                    *o = v;
                    if let Some(w) = w.as_deref_mut() {
                        w[r * s + k] = wi;
                    }
                }
            }
            done.fetch_add(out.len(), Ordering::Relaxed);
        };
        parallel(jobs, work, &mut || progress(done.load(Ordering::Relaxed) as u64, total as u64));
        progress(total as u64, total as u64);
        (sdf, with_winding.then_some(wn))
    }
}

impl Walker {
    fn new() -> Walker {
        Walker { node: [0; STACK], dist: [0.0; STACK], last: 0 }
    }
}

/// `v.chunks_mut(n)` as options, then `None`s: an unused (empty) output gives only `None`s.
fn optional_chunks(v: &mut [f32], n: usize) -> impl Iterator<Item = Option<&mut [f32]>> {
    v.chunks_mut(n).map(Some).chain(std::iter::repeat_with(|| None))
}

/// Cores to use (one worker thread each, the calling thread included).
fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(64)
}

/// Runs `work` on every job of the shared queue on all cores, calling `tick` on the calling
/// thread after each job it ran.
fn parallel<J: Send, I: Iterator<Item = J> + Send>(jobs: Mutex<I>, work: impl Fn(J) + Sync, tick: &mut dyn FnMut()) {
    let jobs = &jobs;
    let next = || jobs.lock().unwrap_or_else(|e| e.into_inner()).next();
    std::thread::scope(|sc| {
        let (work, next) = (&work, &next);
        for _ in 1..threads() {
            sc.spawn(move || {
                while let Some(j) = next() {
                    work(j);
                }
            });
        }
        while let Some(j) = next() {
            work(j);
            tick();
        }
    });
}
