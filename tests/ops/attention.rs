//! Flash attention against a naive f64 softmax(Q·Kᵀ·s)·V and its analytic gradients.
use crate::common::*;
use dimer::ops::attention::{attention, attention_bwd, attention_fwd, MAX_HEAD_DIM};
use dimer::{Context, Error, Tape, Tensor};

#[derive(Clone, Copy, Debug)]
struct Case {
    b: usize,
    h: usize,
    nq: usize,
    nk: usize,
    d: usize,
}

const fn case(b: usize, h: usize, nq: usize, nk: usize, d: usize) -> Case {
    Case { b, h, nq, nk, d }
}

struct Inputs {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    dout: Vec<f32>,
}

fn inputs(c: Case, rng: &mut Rng, std: f32) -> Inputs {
    let (nq, nk) = (c.b * c.h * c.nq * c.d, c.b * c.h * c.nk * c.d);
    Inputs {
        q: rng.vec_normal(nq, std),
        k: rng.vec_normal(nk, std),
        v: rng.vec_normal(nk, 1.0),
        dout: rng.vec_normal(nq, 1.0),
    }
}

/// Naive f64 reference for one head: probabilities P [nq, nk] (row-major), o, lse.
fn head_probs(q: &[f32], k: &[f32], nq: usize, nk: usize, d: usize, scale: f64) -> (Vec<f64>, Vec<f64>) {
    let mut p = vec![0.0; nq * nk];
    let mut lse = vec![0.0; nq];
    for i in 0..nq {
        let row = &mut p[i * nk..(i + 1) * nk];
        for j in 0..nk {
            row[j] = scale * (0..d).map(|e| q[i * d + e] as f64 * k[j * d + e] as f64).sum::<f64>();
        }
        let m = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = row.iter().map(|s| (s - m).exp()).sum();
        for s in row.iter_mut() {
            *s = (*s - m).exp() / sum;
        }
        lse[i] = m + sum.ln();
    }
    (p, lse)
}

struct Reference {
    o: Vec<f64>,
    lse: Vec<f64>,
    dq: Vec<f64>,
    dk: Vec<f64>,
    dv: Vec<f64>,
}

fn reference(c: Case, x: &Inputs, scale: f64, grads: bool) -> Reference {
    let (nq, nk, d) = (c.nq, c.nk, c.d);
    let mut r = Reference {
        o: vec![0.0; c.b * c.h * nq * d],
        lse: vec![0.0; c.b * c.h * nq],
        dq: vec![0.0; c.b * c.h * nq * d],
        dk: vec![0.0; c.b * c.h * nk * d],
        dv: vec![0.0; c.b * c.h * nk * d],
    };
    for hd in 0..c.b * c.h {
        let (qo, ko) = (hd * nq * d, hd * nk * d);
        let q = &x.q[qo..qo + nq * d];
        let k = &x.k[ko..ko + nk * d];
        let v = &x.v[ko..ko + nk * d];
        let g = &x.dout[qo..qo + nq * d];
        let (p, lse) = head_probs(q, k, nq, nk, d, scale);
        r.lse[hd * nq..(hd + 1) * nq].copy_from_slice(&lse);
        for i in 0..nq {
            for e in 0..d {
                r.o[qo + i * d + e] = (0..nk).map(|j| p[i * nk + j] * v[j * d + e] as f64).sum();
            }
        }
        if !grads {
            continue;
        }
        // dP = dO·Vᵀ, dS = P ∘ (dP - rowsum(P ∘ dP)), dQ = s·dS·K, dK = s·dSᵀ·Q, dV = Pᵀ·dO.
        let mut ds = vec![0.0; nq * nk];
        for i in 0..nq {
            let dp: Vec<f64> =
                (0..nk).map(|j| (0..d).map(|e| g[i * d + e] as f64 * v[j * d + e] as f64).sum()).collect();
            let dot: f64 = (0..nk).map(|j| p[i * nk + j] * dp[j]).sum();
            for j in 0..nk {
                ds[i * nk + j] = p[i * nk + j] * (dp[j] - dot);
            }
        }
        for i in 0..nq {
            for e in 0..d {
                r.dq[qo + i * d + e] = scale * (0..nk).map(|j| ds[i * nk + j] * k[j * d + e] as f64).sum::<f64>();
            }
        }
        for j in 0..nk {
            for e in 0..d {
                r.dk[ko + j * d + e] = scale * (0..nq).map(|i| ds[i * nk + j] * q[i * d + e] as f64).sum::<f64>();
                r.dv[ko + j * d + e] = (0..nq).map(|i| p[i * nk + j] * g[i * d + e] as f64).sum();
            }
        }
    }
    r
}

fn upload(c: &Context, data: &[f32], dims: [usize; 4]) -> Tensor {
    Tensor::from_f32(c, data, dims).unwrap()
}

/// Runs forward and backward on the device and compares everything with the f64 reference.
fn check_case(ctx: &Context, c: Case, rng: &mut Rng, std: f32, scale: Option<f32>, tol: f64) {
    let x = inputs(c, rng, std);
    let s = scale.map_or(1.0 / (c.d as f64).sqrt(), |s| s as f64);
    let want = reference(c, &x, s, true);
    let q = upload(ctx, &x.q, [c.b, c.h, c.nq, c.d]);
    let k = upload(ctx, &x.k, [c.b, c.h, c.nk, c.d]);
    let v = upload(ctx, &x.v, [c.b, c.h, c.nk, c.d]);
    let g = upload(ctx, &x.dout, [c.b, c.h, c.nq, c.d]);
    let (o, lse) = attention_fwd(&q, &k, &v, scale).unwrap();
    let what = format!("{c:?} std={std} scale={scale:?}");
    assert_eq!(lse.dims(), &[c.b, c.h, c.nq]);
    assert_close(&format!("o {what}"), &o.to_vec_f32().unwrap(), &want.o, tol, tol);
    assert_close(&format!("lse {what}"), &lse.to_vec_f32().unwrap(), &want.lse, tol, tol);
    let plain = attention(&q, &k, &v, scale).unwrap().to_vec_f32().unwrap();
    assert_eq!(plain, o.to_vec_f32().unwrap(), "attention and attention_fwd differ: {what}");
    let gr = attention_bwd(&q, &k, &v, &o, &lse, &g, scale, true, true).unwrap();
    // Gradients are sums over the whole other sequence: scale the tolerance by their size.
    let gtol = |w: &[f64]| tol * w.iter().fold(1.0f64, |m, x| m.max(x.abs()));
    assert_close(&format!("dq {what}"), &gr.dq.unwrap().to_vec_f32().unwrap(), &want.dq, tol, gtol(&want.dq));
    assert_close(&format!("dk {what}"), &gr.dk.unwrap().to_vec_f32().unwrap(), &want.dk, tol, gtol(&want.dk));
    assert_close(&format!("dv {what}"), &gr.dv.unwrap().to_vec_f32().unwrap(), &want.dv, tol, gtol(&want.dv));
}

/// On CPU devices with uniform windows and texel buffers, a second (validated, profiled) context
/// whose forward takes `attention_fwd_w` where `attention_fwd_t` would run
/// (`ContextOptions::window_attention`); `None` elsewhere.
fn window_attention_ctx(c: &Context) -> Option<Context> {
    (c.info().kind == "CPU" && c.caps().uniform_slots > 0).then(|| {
        Context::with_options(dimer::ContextOptions {
            validate: c.validation_enabled(),
            profile: true,
            window_attention: true,
            ..Default::default()
        })
        .unwrap()
    })
}

#[test]
fn attention_fwd_bwd_match_f64_reference() {
    gpu_test(|shared| {
        let window = window_attention_ctx(shared);
        let mut contexts = vec![shared.clone()];
        contexts.extend(window.clone());
        for ctx in &contexts {
            let mut rng = Rng::new(21);
            for c in [
                case(1, 1, 1, 1, 1),
                case(1, 2, 7, 33, 7),
                case(2, 3, 33, 100, 64),
                case(1, 1, 257, 130, 40),
                case(1, 2, 65, 9, 33),
                case(1, 1, 5, 70, 128),
                case(3, 1, 2, 129, 1),
                case(1, 1, 1, 300, 64),
                // On CPU devices the forward reads k and v from texel buffers (attention_fwd_t,
                // D % 4 == 0: all but D = 1, 7, 33 above) or, on the window context, from uniform
                // windows (attention_fwd_w): 3 windows per head, 2 heads per dispatch (4
                // dispatches); a partial last window, 3 + 2 heads; 7 windows per head, one head per
                // dispatch.
                case(2, 4, 37, 768, 64),
                case(1, 5, 20, 384, 64),
                case(1, 2, 9, 1700, 64),
            ] {
                check_case(ctx, c, &mut rng, 1.0, None, 2e-4);
            }
        }
        if let Some(w) = &window {
            let profiled = Context::with_options(dimer::ContextOptions {
                validate: shared.validation_enabled(),
                profile: true,
                ..Default::default()
            })
            .unwrap();
            for (ctx, kernel) in [(w, "attention_fwd_w"), (&profiled, "attention_fwd_t")] {
                let mut rng = Rng::new(24);
                check_case(ctx, case(1, 2, 40, 256, 64), &mut rng, 1.0, None, 2e-4);
                let report = ctx.profile_report().unwrap_or_default();
                assert!(report.contains(kernel), "{kernel} did not run:\n{report}");
                let msgs = ctx.validation_messages();
                assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
            }
        }
    });
}

#[test]
fn attention_handles_peaked_softmax_and_custom_scale() {
    // Large logits (|s| in the hundreds): the online max must keep exp from overflowing, and a
    // later tile's larger max must rescale what earlier tiles accumulated.
    gpu_test(|ctx| {
        let mut rng = Rng::new(22);
        check_case(ctx, case(1, 2, 19, 150, 33), &mut rng, 3.0, Some(1.0), 2e-3);
        check_case(ctx, case(2, 1, 40, 77, 40), &mut rng, 1.0, Some(0.05), 2e-4);
    });
}

#[test]
fn attention_long_keys_fwd_bwd() {
    // The triplane decoder's shape class: ~4100 keys, D = 64, a block of queries.
    gpu_test(|ctx| {
        let mut rng = Rng::new(23);
        check_case(ctx, case(1, 1, 96, 4100, 64), &mut rng, 1.0, None, 2e-4);
    });
}

#[test]
fn attention_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(24);
        let c = case(1, 2, 3, 5, 7);
        let x = inputs(c, &mut rng, 1.0);
        let qs = vec![c.b, c.h, c.nq, c.d];
        let ks = vec![c.b, c.h, c.nk, c.d];
        gradcheck(
            "attention",
            &[(x.q, qs.clone()), (x.k, ks.clone()), (x.v, ks)],
            |t| attention(&t[0], &t[1], &t[2], None),
            1e-2,
            2e-3,
            40,
        );
    });
}

#[test]
fn attention_tape_only_computes_needed_gradients() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(25);
        let c = case(1, 1, 9, 12, 7);
        let x = inputs(c, &mut rng, 1.0);
        let want = reference(c, &x, 1.0 / (c.d as f64).sqrt(), true);
        let q = upload(ctx, &x.q, [1, 1, c.nq, c.d]);
        let k = upload(ctx, &x.k, [1, 1, c.nk, c.d]);
        let v = upload(ctx, &x.v, [1, 1, c.nk, c.d]);
        let seed = upload(ctx, &x.dout, [1, 1, c.nq, c.d]);
        // Only v is tracked.
        let tape = Tape::new();
        let vt = tape.watch(&v);
        let o = attention(&q, &k, &vt, None).unwrap();
        let g = tape.backward_with(&o, &seed).unwrap();
        assert_eq!(g.get(&q).map(|_| ()), None);
        assert_close("dv (only v tracked)", &g.get(&vt).unwrap().to_vec_f32().unwrap(), &want.dv, 2e-4, 2e-4);
        // Only q is tracked: the dK/dV pass is skipped, dq is right.
        let tape = Tape::new();
        let qt = tape.watch(&q);
        let o = attention(&qt, &k, &v, None).unwrap();
        let g = tape.backward_with(&o, &seed).unwrap();
        assert_eq!(g.len(), 2, "seed and dq only");
        assert_close("dq (only q tracked)", &g.get(&qt).unwrap().to_vec_f32().unwrap(), &want.dq, 2e-4, 2e-4);
        let (o, lse) = attention_fwd(&q, &k, &v, None).unwrap();
        let gr = attention_bwd(&q, &k, &v, &o, &lse, &seed, None, true, false).unwrap();
        assert!(gr.dq.is_some() && gr.dk.is_none() && gr.dv.is_none());
    });
}

#[test]
fn attention_backward_is_deterministic() {
    gpu_test(|ctx| {
        let mut rng = Rng::new(26);
        let c = case(1, 2, 70, 90, 40);
        let x = inputs(c, &mut rng, 1.0);
        let q = upload(ctx, &x.q, [c.b, c.h, c.nq, c.d]);
        let k = upload(ctx, &x.k, [c.b, c.h, c.nk, c.d]);
        let v = upload(ctx, &x.v, [c.b, c.h, c.nk, c.d]);
        let g = upload(ctx, &x.dout, [c.b, c.h, c.nq, c.d]);
        let (o, lse) = attention_fwd(&q, &k, &v, None).unwrap();
        let run = || {
            let r = attention_bwd(&q, &k, &v, &o, &lse, &g, None, true, true).unwrap();
            [r.dq, r.dk, r.dv].map(|t| t.unwrap().to_vec_f32().unwrap())
        };
        let a = run();
        let b = run();
        for (x, y) in a.iter().zip(&b) {
            assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "backward differs between runs");
        }
    });
}

#[test]
fn attention_memory_is_linear_in_sequence_length() {
    gpu_test(|shared| {
        // A context of its own: the peak it measures must not see the allocations of the tests
        // that run beside it on the shared one.
        let own = dimer::Context::with_options(dimer::ContextOptions {
            validate: shared.validation_enabled(),
            ..Default::default()
        })
        .unwrap();
        let ctx = &own;
        let (n, d) = (4096usize, 64usize);
        let mut rng = Rng::new(27);
        let c = case(1, 1, n, n, d);
        let x = Inputs {
            q: rng.vec_normal(n * d, 1.0),
            k: rng.vec_normal(n * d, 1.0),
            v: rng.vec_normal(n * d, 1.0),
            dout: vec![],
        };
        let q = upload(ctx, &x.q, [1, 1, n, d]);
        let k = upload(ctx, &x.k, [1, 1, n, d]);
        let v = upload(ctx, &x.v, [1, 1, n, d]);
        ctx.sync().unwrap();
        ctx.reset_peak_memory();
        let before = ctx.memory_stats().live;
        let (o, lse) = attention_fwd(&q, &k, &v, None).unwrap();
        let got = o.to_vec_f32().unwrap();
        let grown = ctx.memory_stats().peak - before;
        let outputs = ((n * d + n) * 4) as u64;
        let scores = (n * n * 4) as u64;
        assert!(
            grown <= outputs + (1 << 20),
            "peak grew by {grown} bytes; o + lse are {outputs}, scores would be {scores}"
        );
        assert!(grown < scores / 16);
        // And the result is right: check a few rows against the reference.
        let lse = lse.to_vec_f32().unwrap();
        let rows = [0usize, 1777, n - 1];
        let sub_q: Vec<f32> = rows.iter().flat_map(|&i| x.q[i * d..(i + 1) * d].to_vec()).collect();
        let sub = Inputs { q: sub_q, k: x.k.clone(), v: x.v.clone(), dout: vec![0.0; rows.len() * d] };
        let want = reference(Case { nq: rows.len(), ..c }, &sub, 1.0 / (d as f64).sqrt(), false);
        for (r, &i) in rows.iter().enumerate() {
            assert_close(&format!("o row {i}"), &got[i * d..(i + 1) * d], &want.o[r * d..(r + 1) * d], 2e-4, 2e-4);
            assert_close(&format!("lse row {i}"), &lse[i..i + 1], &want.lse[r..r + 1], 2e-4, 2e-4);
        }
        let msgs = own.validation_messages();
        assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
    });
}

#[test]
fn attention_rejects_bad_shapes() {
    gpu_test(|ctx| {
        let t = |dims: &[usize]| Tensor::zeros(ctx, dims, dimer::DType::F32).unwrap();
        let shape_err = |r: dimer::Result<Tensor>| match r {
            Err(Error::Shape { op, .. }) => assert_eq!(op, "attention"),
            other => panic!("expected an attention shape error, got {other:?}"),
        };
        shape_err(attention(&t(&[2, 8, 4]), &t(&[2, 8, 4]), &t(&[2, 8, 4]), None));
        shape_err(attention(&t(&[1, 2, 8, 4]), &t(&[1, 2, 9, 5]), &t(&[1, 2, 9, 5]), None));
        shape_err(attention(&t(&[1, 2, 8, 4]), &t(&[1, 3, 9, 4]), &t(&[1, 3, 9, 4]), None));
        shape_err(attention(&t(&[1, 2, 8, 4]), &t(&[1, 2, 9, 4]), &t(&[1, 2, 10, 4]), None));
        shape_err(attention(&t(&[1, 1, 8, 4]), &t(&[1, 1, 0, 4]), &t(&[1, 1, 0, 4]), None));
        let big = MAX_HEAD_DIM + 1;
        shape_err(attention(&t(&[1, 1, 2, big]), &t(&[1, 1, 2, big]), &t(&[1, 1, 2, big]), None));
        let (q, k, v) = (t(&[1, 1, 3, 4]), t(&[1, 1, 5, 4]), t(&[1, 1, 5, 4]));
        let (o, lse) = attention_fwd(&q, &k, &v, None).unwrap();
        let bad = attention_bwd(&q, &k, &v, &o, &lse, &t(&[1, 1, 3, 5]), None, true, true);
        assert!(matches!(bad, Err(Error::Shape { op: "attention", .. })), "{:?}", bad.err());
        let bad = attention_bwd(&q, &k, &v, &o, &t(&[1, 1, 4]), &t(&[1, 1, 3, 4]), None, true, true);
        assert!(matches!(bad, Err(Error::Shape { op: "attention", .. })), "{:?}", bad.err());
    });
}

/// B=1, H=16, Nq=3072, Nk=4100, D=64 (the triplane decoder's cross attention), timed.
/// `cargo test --release --test ops attention_benchmark -- --ignored --nocapture`
#[test]
#[ignore]
fn attention_benchmark() {
    gpu_test(|ctx| {
        let (b, h, nq, nk, d) = (1usize, 16usize, 3072usize, 4100usize, 64usize);
        let mut rng = Rng::new(28);
        let q = upload(ctx, &rng.vec_normal(b * h * nq * d, 1.0), [b, h, nq, d]);
        let k = upload(ctx, &rng.vec_normal(b * h * nk * d, 1.0), [b, h, nk, d]);
        let v = upload(ctx, &rng.vec_normal(b * h * nk * d, 1.0), [b, h, nk, d]);
        let g = upload(ctx, &rng.vec_normal(b * h * nq * d, 1.0), [b, h, nq, d]);
        // Warm up: pipelines for D = 64 get compiled here.
        {
            let s = |n: usize| upload(ctx, &vec![0.5; n * d], [1, 1, n, d]);
            let (o, lse) = attention_fwd(&s(8), &s(8), &s(8), None).unwrap();
            attention_bwd(&s(8), &s(8), &s(8), &o, &lse, &s(8), None, true, true).unwrap();
            ctx.sync().unwrap();
        }
        let flops = 4.0 * (b * h * nq * nk * d) as f64;
        let (t, c0) = (std::time::Instant::now(), cpu_seconds());
        let (o, lse) = attention_fwd(&q, &k, &v, None).unwrap();
        ctx.sync().unwrap();
        let (fwd, c1) = (t.elapsed().as_secs_f64(), cpu_seconds());
        let t = std::time::Instant::now();
        let gr = attention_bwd(&q, &k, &v, &o, &lse, &g, None, true, true).unwrap();
        ctx.sync().unwrap();
        let (bwd, c2) = (t.elapsed().as_secs_f64(), cpu_seconds());
        assert!(gr.dq.is_some());
        eprintln!(
            "process CPU time: forward {:.2} s ({:.2} GFLOP per CPU-second), backward {:.2} s ({:.2} per CPU-second, 2.5x forward flops)",
            c1 - c0,
            flops / (c1 - c0) / 1e9,
            c2 - c1,
            2.5 * flops / (c2 - c1) / 1e9
        );
        eprintln!(
            "attention B={b} H={h} Nq={nq} Nk={nk} D={d} on {}: forward {:.3} s ({:.2} GFLOP/s of {:.1} GFLOP), \
             backward {:.3} s ({:.2} GFLOP/s counting 2.5x forward = {:.1} GFLOP; kernels do 3.5x)",
            ctx.info().name,
            fwd,
            flops / fwd / 1e9,
            flops / 1e9,
            bwd,
            2.5 * flops / bwd / 1e9,
            2.5 * flops / 1e9
        );
    });
}

/// User + system CPU time of this process (lavapipe's worker threads included), from /proc.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let tick = |i: usize| fields.get(i).and_then(|f| f.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}
