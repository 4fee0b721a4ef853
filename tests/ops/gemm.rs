//! GEMM family: forward against an f64 CPU reference at awkward sizes, the f16 path, backward
//! through the tape against finite differences, casts, and error handling.
use crate::common::*;
use dimer::ops::cast::{to_f16, to_f32};
use dimer::ops::gemm::{gemm, linear, linear_act, matmul, Act, GemmOpts};
use dimer::{Context, DType, Error, Tape, Tensor};

fn act64(act: Act, x: f64) -> f64 {
    match act {
        Act::None => x,
        Act::Relu => x.max(0.0),
        Act::Gelu => x * 0.5 * (1.0 + erf64(x / 2f64.sqrt())),
        Act::Silu => x / (1.0 + (-x).exp()),
    }
}

/// f64 reference of gemm on host data. a stored [ba, M, K] (or [ba, K, M] when ta), b stored
/// [bb, K, N] (or [bb, N, K]); ba/bb is 1 (broadcast) or the batch.
#[allow(clippy::too_many_arguments)]
fn reference(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    batch: usize,
    ba: usize,
    bb: usize,
    m: usize,
    n: usize,
    k: usize,
    o: &GemmOpts,
) -> Vec<f64> {
    let mut c = vec![0.0f64; batch * m * n];
    for z in 0..batch {
        let ao = if ba == 1 { 0 } else { z * m * k };
        let bo = if bb == 1 { 0 } else { z * k * n };
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f64;
                for p in 0..k {
                    let av = if o.trans_a { a[ao + p * m + i] } else { a[ao + i * k + p] } as f64;
                    let bv = if o.trans_b { b[bo + j * k + p] } else { b[bo + p * n + j] } as f64;
                    s += av * bv;
                }
                let v = o.alpha as f64 * s + bias.map_or(0.0, |t| t[j] as f64);
                c[z * m * n + i * n + j] = act64(o.act, v);
            }
        }
    }
    c
}

fn dims(batch: Option<usize>, r: usize, c: usize) -> Vec<usize> {
    match batch {
        Some(b) => vec![b, r, c],
        None => vec![r, c],
    }
}

/// On CPU devices with uniform windows and texel buffers, a second (validated, profiled)
/// context that takes the window GEMM wherever the texel GEMM would run
/// (`ContextOptions::window_gemm`), so that both kernels see the same cases; `None` elsewhere.
fn window_gemm_ctx(c: &Context) -> Option<Context> {
    (c.info().kind == "CPU" && c.caps().uniform_slots > 0).then(|| {
        Context::with_options(dimer::ContextOptions {
            validate: c.validation_enabled(),
            profile: true,
            window_gemm: true,
            ..Default::default()
        })
        .unwrap()
    })
}

/// Runs one gemm case on `c` and checks it against the reference.
#[allow(clippy::too_many_arguments)]
fn check(
    c: &Context,
    rng: &mut Rng,
    ba: Option<usize>,
    bb: Option<usize>,
    m: usize,
    n: usize,
    k: usize,
    with_bias: bool,
    o: GemmOpts,
) {
    let c = c.clone();
    let batch = ba.unwrap_or(1).max(bb.unwrap_or(1));
    let a = rng.vec_uniform(ba.unwrap_or(1) * m * k, -1.0, 1.0);
    let b = rng.vec_uniform(bb.unwrap_or(1) * k * n, -1.0, 1.0);
    let bias = rng.vec_uniform(n, -1.0, 1.0);
    let ad = if o.trans_a { dims(ba, k, m) } else { dims(ba, m, k) };
    let bd = if o.trans_b { dims(bb, n, k) } else { dims(bb, k, n) };
    let at = Tensor::from_f32(&c, &a, ad).unwrap();
    let bt = Tensor::from_f32(&c, &b, bd).unwrap();
    let biast = Tensor::from_f32(&c, &bias, n).unwrap();
    let y = gemm(&at, &bt, with_bias.then_some(&biast), &o).unwrap();
    let want_dims = if ba.is_some() || bb.is_some() { vec![batch, m, n] } else { vec![m, n] };
    assert_eq!(y.dims(), &want_dims[..]);
    let want = reference(&a, &b, with_bias.then_some(&bias[..]), batch, ba.unwrap_or(1), bb.unwrap_or(1), m, n, k, &o);
    let tol = 2e-6 * (k as f64).sqrt() + 1e-6 * k as f64 / 16.0;
    assert_close(
        &format!("gemm ba={ba:?} bb={bb:?} m={m} n={n} k={k} bias={with_bias} {o:?}"),
        &y.to_vec_f32().unwrap(),
        &want,
        tol,
        tol,
    );
}

#[test]
fn gemm_awkward_sizes_match_f64_reference() {
    gpu_test(|_| {
        let mut rng = Rng::new(1);
        let sizes = [1usize, 7, 33, 100];
        for &m in &sizes {
            for &n in &sizes {
                for &k in &[1usize, 7, 33, 100] {
                    let o = GemmOpts { trans_a: (m + k) % 2 == 0, trans_b: (n + k) % 3 == 0, ..Default::default() };
                    check(&ctx(), &mut rng, None, None, m, n, k, (m * n) % 2 == 1, o);
                }
            }
        }
        // Larger tiles with partial edges on every side, all transpose combinations.
        for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
            check(
                &ctx(),
                &mut rng,
                None,
                None,
                257,
                100,
                257,
                true,
                GemmOpts { trans_a: ta, trans_b: tb, ..Default::default() },
            );
        }
        check(&ctx(), &mut rng, None, None, 130, 257, 64, false, GemmOpts::default());
        // The large tile (32 x 8 per lane) with 64-bit B loads, for matmul and linear layouts;
        // off the linear layout it needs 2^28 multiply-adds (BIG_TILE_MIN_MACS), below that the
        // 8 x 4 tile runs (the first case).
        check(&ctx(), &mut rng, None, None, 100, 258, 72, true, GemmOpts::default());
        check(&ctx(), &mut rng, None, None, 257, 1030, 1020, true, GemmOpts::default());
        check(&ctx(), &mut rng, None, None, 257, 1030, 1020, false, GemmOpts { trans_a: true, ..Default::default() });
        check(&ctx(), &mut rng, None, None, 70, 300, 36, true, GemmOpts { trans_b: true, ..Default::default() });
        check(&ctx(), &mut rng, Some(2), Some(2), 33, 130, 40, false, GemmOpts { trans_b: true, ..Default::default() });
    });
}

/// Shapes the window and texel GEMMs take on CPU devices (N a multiple of 64; the window GEMM
/// K ≤ 1024 per pass, glsl/gemm_window.comp; the texel GEMM K a multiple of 4,
/// glsl/gemm_texel.comp), `linear` and plain layouts: one row, K not a multiple of 4 (the
/// window GEMM either way), several blocks of rows and of panels, K = 1024, bias, alpha and
/// activations; K above 1024 (the window GEMM in chunks: K = 1028 is two of 514; the texel GEMM
/// in one pass). Every case runs on the shared context (the texel GEMM where it applies) and, on
/// a device with both, on one that takes the window GEMM instead; profiled contexts show that
/// each kernel ran.
#[test]
fn linear_window_and_texel_gemm_match_f64_reference() {
    gpu_test(|c| {
        let window = window_gemm_ctx(c);
        let mut contexts = vec![c.clone()];
        contexts.extend(window.clone());
        for cc in &contexts {
            let mut rng = Rng::new(7);
            let lin = GemmOpts { trans_b: true, ..Default::default() };
            for &(m, n, k, bias) in &[
                (1, 64, 4, false),
                (37, 192, 132, true),
                (300, 640, 256, true),
                (70, 128, 1024, false),
                (129, 64, 1028, true),
                (33, 1024, 20, false),
                (17, 64, 6, true),
            ] {
                check(cc, &mut rng, None, None, m, n, k, bias, lin);
            }
            for act in [Act::Relu, Act::Gelu] {
                check(cc, &mut rng, None, None, 45, 256, 1020, true, GemmOpts { alpha: -0.75, act, ..lin });
            }
            // The plain layout (B stored [K, N]) through the same kernels.
            for &(m, n, k) in &[(1, 64, 3), (37, 192, 130), (300, 640, 256), (20, 128, 1024), (16, 64, 8)] {
                check(cc, &mut rng, None, None, m, n, k, true, GemmOpts::default());
            }
            // A stored transposed (the backward's dW = Gᵀ·X): transposed once onto the texel
            // GEMM (f32, N % 64 == 0), both layouts of B, K odd too; the tile kernel elsewhere.
            for &(m, n, k, tb) in
                &[(37, 192, 132, false), (1, 64, 3, true), (70, 128, 1027, false), (16, 256, 20, true)]
            {
                let o = GemmOpts { trans_a: true, trans_b: tb, alpha: 0.5, ..Default::default() };
                check(cc, &mut rng, None, None, m, n, k, true, o);
            }
            // N a multiple of 8 but not of 64 (a last, partial panel), and batches (z groups;
            // A or B shared across them), both layouts, A transposed too: the texel GEMM on CPU
            // devices (batches need K % 4 == 0), the tile kernel otherwise.
            check(cc, &mut rng, None, None, 37, 72, 132, true, lin);
            check(cc, &mut rng, None, None, 5, 8, 4, false, GemmOpts::default());
            check(cc, &mut rng, Some(3), Some(3), 33, 96, 64, true, GemmOpts::default());
            check(cc, &mut rng, Some(4), None, 20, 32, 40, false, lin);
            check(cc, &mut rng, None, Some(3), 7, 48, 16, true, lin);
            check(cc, &mut rng, Some(2), Some(2), 32, 32, 400, false, GemmOpts { trans_a: true, ..Default::default() });
            check(cc, &mut rng, Some(3), Some(3), 17, 40, 30, true, GemmOpts { trans_a: true, ..lin });
            // Long K: chunks accumulated in C for the window GEMM (two equal, three with a
            // shorter last one), both layouts.
            check(cc, &mut rng, None, None, 40, 128, 2048, true, lin);
            check(cc, &mut rng, None, None, 33, 64, 1500, true, GemmOpts { act: Act::Silu, ..Default::default() });
            check(cc, &mut rng, None, None, 17, 192, 2100, true, GemmOpts { alpha: 0.5, act: Act::Relu, ..lin });
        }
        if let Some(w) = &window {
            for (cc, kernel) in [(w, "gemm_window"), (&profiled(c), "gemm_texel")] {
                let mut rng = Rng::new(8);
                let x = Tensor::from_f32(cc, &rng.vec_uniform(40 * 96, -1.0, 1.0), [40, 96]).unwrap();
                let wt = Tensor::from_f32(cc, &rng.vec_uniform(128 * 96, -1.0, 1.0), [128, 96]).unwrap();
                linear(&x, &wt, None).unwrap().to_vec_f32().unwrap();
                let report = cc.profile_report().unwrap_or_default();
                assert!(report.contains(kernel), "{kernel} did not run:\n{report}");
                let msgs = cc.validation_messages();
                assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
            }
        }
    });
}

/// A validated (as `c` is), profiled context with the default GEMM choice.
fn profiled(c: &Context) -> Context {
    Context::with_options(dimer::ContextOptions {
        validate: c.validation_enabled(),
        profile: true,
        ..Default::default()
    })
    .unwrap()
}

#[test]
fn gemm_batched_broadcast_alpha_and_activations() {
    gpu_test(|_| {
        let mut rng = Rng::new(2);
        let all = |ta, tb| GemmOpts { trans_a: ta, trans_b: tb, ..Default::default() };
        check(&ctx(), &mut rng, Some(3), Some(3), 33, 7, 100, false, all(false, false));
        check(&ctx(), &mut rng, Some(3), Some(3), 65, 70, 33, true, all(true, true));
        check(&ctx(), &mut rng, Some(4), None, 33, 40, 20, true, all(false, false)); // b broadcast (flattened)
        check(&ctx(), &mut rng, Some(2), None, 33, 40, 20, false, all(true, false)); // b broadcast, strided a
        check(&ctx(), &mut rng, None, Some(3), 7, 100, 33, false, all(false, true)); // a broadcast
        for act in [Act::Relu, Act::Gelu, Act::Silu] {
            let o = GemmOpts { alpha: -0.75, act, ..Default::default() };
            check(&ctx(), &mut rng, None, None, 70, 65, 33, true, o);
            check(&ctx(), &mut rng, Some(2), Some(2), 1, 7, 100, true, GemmOpts { trans_b: true, ..o });
        }
    });
}

#[test]
fn matmul_and_linear_shapes() {
    gpu_test(|c| {
        let mut rng = Rng::new(3);
        // linear on [2, 3, 33] with w [7, 33], b [7]: the reference is x·Wᵀ + b per row.
        let (rows, k, n) = (6usize, 33usize, 7usize);
        let x = rng.vec_normal(rows * k, 1.0);
        let w = rng.vec_normal(n * k, 0.2);
        let b = rng.vec_normal(n, 1.0);
        let xt = Tensor::from_f32(c, &x, [2, 3, k]).unwrap();
        let wt = Tensor::from_f32(c, &w, [n, k]).unwrap();
        let bt = Tensor::from_f32(c, &b, n).unwrap();
        for act in [Act::None, Act::Gelu] {
            let y = linear_act(&xt, &wt, Some(&bt), act).unwrap();
            assert_eq!(y.dims(), &[2, 3, n]);
            let o = GemmOpts { trans_b: true, act, ..Default::default() };
            let want = reference(&x, &w, Some(&b), 1, 1, 1, rows, n, k, &o);
            assert_close("linear", &y.to_vec_f32().unwrap(), &want, 1e-5, 1e-5);
        }
        // matmul 2-D and batched with a 2-D b.
        let a = rng.vec_normal(2 * 5 * k, 1.0);
        let bm = rng.vec_normal(k * n, 1.0);
        let at = Tensor::from_f32(c, &a, [2, 5, k]).unwrap();
        let bmt = Tensor::from_f32(c, &bm, [k, n]).unwrap();
        let y = matmul(&at, &bmt).unwrap();
        assert_eq!(y.dims(), &[2, 5, n]);
        let want = reference(&a, &bm, None, 2, 2, 1, 5, n, k, &GemmOpts::default());
        assert_close("matmul batched x 2-D", &y.to_vec_f32().unwrap(), &want, 1e-5, 1e-5);
        // Errors, not panics.
        let bad = Tensor::from_f32(c, &bm[..k * n - n], [k - 1, n]).unwrap();
        assert!(matches!(matmul(&at, &bad), Err(Error::Shape { op: "gemm", .. })));
        assert!(matches!(linear(&xt, &bmt, None), Err(Error::Shape { op: "linear", .. })));
        assert!(matches!(linear(&xt, &wt, Some(&wt)), Err(Error::Shape { op: "linear", .. })));
        let v = Tensor::from_f32(c, &x[..k], k).unwrap();
        assert!(matches!(matmul(&v, &bmt), Err(Error::Shape { op: "gemm", .. })));
        let u = Tensor::from_u32(c, &vec![1; k * n], [k, n]).unwrap();
        assert!(matches!(matmul(&at, &u), Err(Error::DType { op: "gemm", .. })));
        let b3 = Tensor::from_f32(c, &vec![0.0; 3 * k * n], [3, k, n]).unwrap();
        assert!(matches!(matmul(&at, &b3), Err(Error::Shape { op: "gemm", .. })));
    });
}

fn f16_round(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

/// f16 gemm cases (m, n, k, trans_a, trans_b).
const F16_CASES: &[(usize, usize, usize, bool, bool)] = &[
    (1, 7, 33, false, false),
    (100, 33, 64, false, true),
    (70, 130, 36, true, false),
    (33, 65, 100, false, false),
    (96, 64, 40, false, false),
    (40, 132, 36, false, true),
    (64, 200, 20, false, false),
    // `linear` with N % 64 == 0 and K even: the window GEMM on CPU devices (words of two
    // k's; one row; several blocks; K in two chunks of 1026 halves), or the texel GEMM
    // where K % 8 == 0 (one pass, also at K = 2048); K odd falls back.
    (1, 64, 2, false, true),
    (37, 192, 132, false, true),
    (300, 640, 256, false, true),
    (40, 128, 2052, false, true),
    (40, 128, 2048, false, true),
    (37, 192, 136, false, true),
    (20, 64, 33, false, true),
    // Plain-layout B [K, N] f16 takes the window or texel GEMM too, transposed to the
    // `linear` layout first (one row, several blocks, chunked K); (96, 64, 40) above too.
    (1, 128, 8, false, false),
    (37, 192, 132, false, false),
    (40, 128, 2052, false, false),
    (37, 192, 136, false, false),
];

#[test]
fn gemm_f16_storage_matches_reference_of_rounded_inputs() {
    gpu_test(|c| {
        if !c.caps().storage_16bit {
            eprintln!("skipping gemm_f16: device `{}` lacks 16-bit storage / shaderFloat16", c.info().name);
            return;
        }
        let window = window_gemm_ctx(c);
        let mut contexts = vec![c.clone()];
        contexts.extend(window.clone());
        for (cc, &(m, n, k, ta, tb)) in contexts.iter().flat_map(|cc| F16_CASES.iter().map(move |case| (cc, case))) {
            let c = cc;
            let mut rng = Rng::new(4 + (m * 31 + n * 7 + k) as u64);
            let a = f16_round(&rng.vec_uniform(m * k, -1.0, 1.0));
            let b = f16_round(&rng.vec_uniform(k * n, -1.0, 1.0));
            let bias = rng.vec_uniform(n, -1.0, 1.0);
            let ah: Vec<half::f16> = a.iter().map(|&x| half::f16::from_f32(x)).collect();
            let bh: Vec<half::f16> = b.iter().map(|&x| half::f16::from_f32(x)).collect();
            let at = Tensor::from_f16(c, &ah, if ta { [k, m] } else { [m, k] }).unwrap();
            let bt = Tensor::from_f16(c, &bh, if tb { [n, k] } else { [k, n] }).unwrap();
            let biast = Tensor::from_f32(c, &bias, n).unwrap();
            let o = GemmOpts { trans_a: ta, trans_b: tb, act: Act::Silu, ..Default::default() };
            let y = gemm(&at, &bt, Some(&biast), &o).unwrap();
            assert_eq!(y.dtype(), DType::F32);
            let want = reference(&a, &b, Some(&bias), 1, 1, 1, m, n, k, &o);
            // 1e-5; the K = 2052 case (f32 accumulation over 2052 terms) gets the f32 cases'
            // K-dependent tolerance.
            let tol = if k > 1024 { 2e-6 * (k as f64).sqrt() + 1e-6 * k as f64 / 16.0 } else { 1e-5 };
            assert_close(&format!("gemm_f16 {m}x{n}x{k} ta={ta} tb={tb}"), &y.to_vec_f32().unwrap(), &want, tol, tol);
        }
        if let Some(w) = &window {
            let msgs = w.validation_messages();
            assert!(msgs.is_empty(), "Vulkan validation messages:\n{}", msgs.join("\n"));
        }
        let mut rng = Rng::new(4);
        // f16 via the cast ops into linear; mixing dtypes is an error; tracked f16 is refused.
        let x = rng.vec_uniform(5 * 12, -1.0, 1.0);
        let w = rng.vec_uniform(9 * 12, -1.0, 1.0);
        let xt = Tensor::from_f32(c, &x, [5, 12]).unwrap();
        let wt = Tensor::from_f32(c, &w, [9, 12]).unwrap();
        let y = linear(&to_f16(&xt).unwrap(), &to_f16(&wt).unwrap(), None).unwrap();
        let want = reference(
            &f16_round(&x),
            &f16_round(&w),
            None,
            1,
            1,
            1,
            5,
            9,
            12,
            &GemmOpts { trans_b: true, ..Default::default() },
        );
        assert_close("linear f16", &y.to_vec_f32().unwrap(), &want, 1e-5, 1e-5);
        assert!(matches!(linear(&to_f16(&xt).unwrap(), &wt, None), Err(Error::DType { op: "linear", .. })));
        let tape = Tape::new();
        let xh = tape.watch(&to_f16(&xt).unwrap());
        assert!(matches!(linear(&xh, &to_f16(&wt).unwrap(), None), Err(Error::Invalid { op: "linear", .. })));
    });
}

#[test]
fn cast_round_trip() {
    gpu_test(|c| {
        if !c.caps().storage_16bit {
            eprintln!("skipping cast: device `{}` lacks 16-bit storage", c.info().name);
            return;
        }
        let mut rng = Rng::new(5);
        let mut x = rng.vec_normal(1001, 100.0);
        x.extend([0.0, -0.0, 65504.0, 1e6, -1e6, 6e-8, 1.0 / 3.0]);
        let xt = Tensor::from_f32(c, &x, x.len()).unwrap();
        let h = to_f16(&xt).unwrap();
        assert_eq!(h.dtype(), DType::F16);
        let want: Vec<f32> = f16_round(&x);
        let got = h.to_vec_f32().unwrap();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(g.to_bits() == w.to_bits(), "to_f16[{i}] of {}: got {g}, want {w}", x[i]);
        }
        let back = to_f32(&h).unwrap();
        assert_eq!(back.dtype(), DType::F32);
        assert_eq!(back.to_vec_f32().unwrap(), got);
        assert!(matches!(to_f32(&xt), Err(Error::DType { op: "to_f32", .. })));
    });
}

#[test]
fn gemm_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(6);
        // matmul, batched, both transposes, alpha and bias.
        for (ta, tb) in [(false, false), (true, true), (true, false), (false, true)] {
            let (m, n, k) = (5usize, 7usize, 9usize);
            let a = rng.vec_normal(2 * m * k, 1.0);
            let b = rng.vec_normal(2 * k * n, 1.0);
            let bias = rng.vec_normal(n, 1.0);
            let ad = if ta { vec![2, k, m] } else { vec![2, m, k] };
            let bd = if tb { vec![2, n, k] } else { vec![2, k, n] };
            let o = GemmOpts { trans_a: ta, trans_b: tb, alpha: 0.5, act: Act::None };
            gradcheck(
                &format!("gemm ta={ta} tb={tb}"),
                &[(a, ad), (b, bd), (bias, vec![n])],
                |t| gemm(&t[0], &t[1], Some(&t[2]), &o),
                1e-2,
                2e-3,
                40,
            );
        }
        // Broadcast operands: b 2-D under a batched a (flattened and strided), a 2-D under b.
        let a = rng.vec_normal(3 * 4 * 6, 1.0);
        let b = rng.vec_normal(6 * 5, 1.0);
        gradcheck(
            "matmul b broadcast",
            &[(a.clone(), vec![3, 4, 6]), (b.clone(), vec![6, 5])],
            |t| matmul(&t[0], &t[1]),
            1e-2,
            2e-3,
            40,
        );
        let o = GemmOpts { trans_a: true, ..Default::default() };
        gradcheck(
            "gemm ta, b broadcast",
            &[(a.clone(), vec![3, 6, 4]), (b.clone(), vec![6, 5])],
            |t| gemm(&t[0], &t[1], None, &o),
            1e-2,
            2e-3,
            40,
        );
        let a2 = rng.vec_normal(4 * 6, 1.0);
        let b3 = rng.vec_normal(3 * 6 * 5, 1.0);
        gradcheck(
            "matmul a broadcast",
            &[(a2, vec![4, 6]), (b3, vec![3, 6, 5])],
            |t| matmul(&t[0], &t[1]),
            1e-2,
            2e-3,
            40,
        );
        // linear with bias and each activation, 3-D x.
        let x = rng.vec_normal(2 * 3 * 8, 1.0);
        let w = rng.vec_normal(5 * 8, 0.5);
        let bb = rng.vec_normal(5, 0.5);
        // For relu, biases of ±3 and small weights keep every pre-activation away from the kink
        // (so finite differences are valid) while both sides of it are exercised.
        let w_small: Vec<f32> = w.iter().map(|v| v * 0.1).collect();
        let b_far: Vec<f32> = (0..5).map(|i| if i % 2 == 0 { 3.0 } else { -3.0 }).collect();
        for act in [Act::None, Act::Relu, Act::Gelu, Act::Silu] {
            let (w, bb) = if act == Act::Relu { (&w_small, &b_far) } else { (&w, &bb) };
            gradcheck(
                &format!("linear {act:?}"),
                &[(x.clone(), vec![2, 3, 8]), (w.clone(), vec![5, 8]), (bb.clone(), vec![5])],
                |t| linear_act(&t[0], &t[1], Some(&t[2]), act),
                1e-2,
                3e-3,
                48,
            );
        }
        // A tensor used twice: x·xᵀ and linear(x, x).
        let s = rng.vec_normal(6 * 6, 1.0);
        gradcheck(
            "x·xᵀ",
            &[(s.clone(), vec![6, 6])],
            |t| gemm(&t[0], &t[0], None, &GemmOpts { trans_b: true, ..Default::default() }),
            1e-2,
            2e-3,
            36,
        );
        gradcheck(
            "linear(x, x)·x",
            &[(s, vec![6, 6])],
            |t| matmul(&linear(&t[0], &t[0], None)?, &t[0]),
            1e-2,
            3e-3,
            36,
        );
    });
}

#[test]
fn linear_untracked_fused_activation_equals_split() {
    gpu_test(|c| {
        let mut rng = Rng::new(7);
        let x = rng.vec_normal(40 * 33, 1.0);
        let w = rng.vec_normal(70 * 33, 0.3);
        let b = rng.vec_normal(70, 1.0);
        let xt = Tensor::from_f32(c, &x, [40, 33]).unwrap();
        let wt = Tensor::from_f32(c, &w, [70, 33]).unwrap();
        let bt = Tensor::from_f32(c, &b, 70).unwrap();
        for (act, u) in [
            (Act::Relu, dimer::ops::unary::Unary::Relu),
            (Act::Gelu, dimer::ops::unary::Unary::Gelu),
            (Act::Silu, dimer::ops::unary::Unary::Silu),
        ] {
            let fused = linear_act(&xt, &wt, Some(&bt), act).unwrap().to_vec_f32().unwrap();
            let split =
                dimer::ops::unary::unary(u, &linear(&xt, &wt, Some(&bt)).unwrap()).unwrap().to_vec_f32().unwrap();
            assert_close(&format!("{act:?} fused vs split"), &fused, &to_f64(&split), 1e-6, 1e-6);
        }
    });
}
