//! glsl/binary.comp: broadcast add/sub/mul/div, scalar ops and sum_to_shape against f64 CPU
//! references that walk multi-indices directly (no strides shared with the library).
use crate::common::*;
use dimer::ops::binary::{add, add_scalar, div, mul, mul_scalar, sub, sum_to_shape};
use dimer::ops::layout::broadcast_to;
use dimer::{DType, Error, Shape, Tape, Tensor};

/// The element of a tensor of shape `dims` that broadcast index `out_idx` reads.
fn source_index(out_idx: &[usize], dims: &[usize]) -> usize {
    let lead = out_idx.len() - dims.len();
    let idx: Vec<usize> = dims.iter().enumerate().map(|(d, &n)| if n == 1 { 0 } else { out_idx[lead + d] }).collect();
    ravel(&idx, dims)
}

fn cpu_broadcast_shape(a: &[usize], b: &[usize]) -> Vec<usize> {
    let r = a.len().max(b.len());
    let pa: Vec<usize> = std::iter::repeat_n(1, r - a.len()).chain(a.iter().copied()).collect();
    let pb: Vec<usize> = std::iter::repeat_n(1, r - b.len()).chain(b.iter().copied()).collect();
    pa.iter().zip(&pb).map(|(&x, &y)| if x == 1 { y } else { x }).collect()
}

fn cpu_binary(a: &[f32], ad: &[usize], b: &[f32], bd: &[usize], f: impl Fn(f64, f64) -> f64) -> Vec<f64> {
    let od = cpu_broadcast_shape(ad, bd);
    let n: usize = od.iter().product();
    (0..n)
        .map(|i| {
            let idx = unravel(i, &od);
            f(a[source_index(&idx, ad)] as f64, b[source_index(&idx, bd)] as f64)
        })
        .collect()
}

/// Sum of x (shape xd) into shape sd, right-aligned.
fn cpu_sum_to(x: &[f32], xd: &[usize], sd: &[usize]) -> Vec<f64> {
    let m: usize = sd.iter().product();
    let mut out = vec![0.0f64; m];
    for (i, &v) in x.iter().enumerate() {
        let idx = unravel(i, xd);
        out[source_index(&idx, sd)] += v as f64;
    }
    out
}

const CASES: &[(&[usize], &[usize])] = &[
    (&[7, 1, 33], &[1, 5, 1]),
    (&[1, 5, 1], &[7, 1, 33]),
    (&[1], &[4, 3, 17]),
    (&[4, 3, 17], &[1]),
    (&[13], &[13]),
    (&[5, 1], &[5]),
    (&[3], &[2, 4, 3]),
    (&[2, 3, 1, 5, 1, 7], &[1, 3, 4, 1, 6, 1]),
    (&[2, 1, 4, 1, 6, 1], &[1, 3, 1, 5, 1, 7]),
    (&[3, 1, 5, 1, 7], &[2, 1, 4, 1, 6, 1]),
    (&[1, 1, 1, 1, 1, 1], &[3]),
    (&[6, 1, 1, 1, 1, 2], &[6, 5, 4, 3, 2, 2]),
    (&[0, 3], &[3]),
    (&[257, 1], &[1, 259]),
    // Same shape, a multiple of 4: the flat vec4 launch (1025 invocations: a partial last work group).
    (&[4, 3, 16], &[4, 3, 16]),
    (&[1, 4100], &[4100]),
];

#[test]
fn binary_broadcast_matches_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(21);
        for &(ad, bd) in CASES {
            let na: usize = ad.iter().product();
            let nb: usize = bd.iter().product();
            let a = rng.vec_uniform(na, -4.0, 4.0);
            // Keep b away from zero so division is well conditioned.
            let b: Vec<f32> =
                rng.vec_uniform(nb, 0.5, 3.0).into_iter().map(|v| if rng.uniform() < 0.5 { -v } else { v }).collect();
            let at = Tensor::from_f32(c, &a, ad).unwrap();
            let bt = Tensor::from_f32(c, &b, bd).unwrap();
            let od = cpu_broadcast_shape(ad, bd);
            type F = fn(f64, f64) -> f64;
            let ops: [(&str, dimer::Result<Tensor>, F); 4] = [
                ("add", add(&at, &bt), |x, y| x + y),
                ("sub", sub(&at, &bt), |x, y| x - y),
                ("mul", mul(&at, &bt), |x, y| x * y),
                ("div", div(&at, &bt), |x, y| x / y),
            ];
            for (name, got, f) in ops {
                let got = got.unwrap();
                assert_eq!(got.dims(), &od[..], "{name} {ad:?} {bd:?}: output shape");
                let want = cpu_binary(&a, ad, &b, bd, f);
                assert_close(&format!("{name} {ad:?} {bd:?}"), &got.to_vec_f32().unwrap(), &want, 1e-6, 1e-7);
            }
        }
    });
}

#[test]
fn scalar_ops_match_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(22);
        for dims in [vec![1usize], vec![5, 7, 3], vec![70001], vec![4, 17, 4], vec![70000]] {
            let n: usize = dims.iter().product();
            let x = rng.vec_normal(n, 3.0);
            let xt = Tensor::from_f32(c, &x, dims.clone()).unwrap();
            let y = add_scalar(&xt, 1.25).unwrap();
            assert_eq!(y.dims(), &dims[..]);
            let want: Vec<f64> = x.iter().map(|&v| v as f64 + 1.25).collect();
            assert_close("add_scalar", &y.to_vec_f32().unwrap(), &want, 1e-6, 1e-7);
            let y = mul_scalar(&xt, -0.75).unwrap();
            let want: Vec<f64> = x.iter().map(|&v| v as f64 * -0.75).collect();
            assert_close("mul_scalar", &y.to_vec_f32().unwrap(), &want, 1e-6, 0.0);
        }
    });
}

#[test]
fn sum_to_shape_matches_reference_and_is_deterministic() {
    let cases: &[(&[usize], &[usize])] = &[
        (&[7, 5, 33], &[5, 1]),
        (&[7, 5, 33], &[1]),
        (&[7, 5, 33], &[7, 1, 33]),
        (&[7, 5, 33], &[1, 5, 1]),
        (&[7, 5, 33], &[33]),
        (&[7, 5, 33], &[]),
        (&[2, 3, 4, 5, 6, 7], &[3, 1, 5, 1, 7]),
        (&[2, 3, 4, 5, 6, 7], &[2, 1, 4, 1, 6, 1]),
        (&[2, 3, 4, 5, 6, 7], &[1, 1, 1, 1, 1, 1]),
        (&[2, 3, 2, 3, 2, 3, 2], &[3, 1, 3, 1, 3, 1]), // rank 7: four separate reduced dims
        (&[200_003], &[1]),                            // chunked twice
        (&[3, 100_001], &[3, 1]),                      // chunked, contiguous rows
        (&[100_001, 3], &[1, 3]),                      // chunked, strided columns
        (&[0, 4], &[1, 4]),                            // empty reduction: zeros
        (&[1, 3], &[3]),                               // only a size-1 leading dim goes
        (&[1, 1], &[]),
    ];
    gpu_test(|c| {
        let mut rng = Rng::new(23);
        for &(xd, sd) in cases {
            let n: usize = xd.iter().product();
            let x = rng.vec_normal(n, 1.0);
            let xt = Tensor::from_f32(c, &x, xd).unwrap();
            let got = sum_to_shape(&xt, &Shape::new(sd.to_vec())).unwrap();
            assert_eq!(got.dims(), sd, "sum_to_shape {xd:?} -> {sd:?}: shape");
            let got = got.to_vec_f32().unwrap();
            let want = cpu_sum_to(&x, xd, sd);
            // Error bound of f32 summation: proportional to the sum of |x| over each output.
            let abs: Vec<f32> = x.iter().map(|v| v.abs()).collect();
            let mag = cpu_sum_to(&abs, xd, sd);
            for (i, ((&g, &w), &m)) in got.iter().zip(&want).zip(&mag).enumerate() {
                assert!(
                    (g as f64 - w).abs() <= 1e-6 * m + 1e-7,
                    "sum_to_shape {xd:?} -> {sd:?}[{i}]: got {g}, want {w}"
                );
            }
            let again = sum_to_shape(&xt, &Shape::new(sd.to_vec())).unwrap().to_vec_f32().unwrap();
            assert!(
                got.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits()),
                "sum_to_shape {xd:?} -> {sd:?} differs between runs"
            );
        }
    });
}

#[test]
fn large_broadcast_spills_into_grid_y() {
    // 4097² = 16_785_409 > 65535 · 256 elements: the grid spills into y.
    const R: usize = 4097;
    gpu_test(|c| {
        let a: Vec<f32> = (0..R * R).map(|i| ((i * 7) % 1013) as f32).collect();
        let b: Vec<f32> = (0..R).map(|i| (i % 89) as f32 * 1024.0).collect();
        let at = Tensor::from_f32(c, &a, [R, R]).unwrap();
        let bt = Tensor::from_f32(c, &b, [R, 1]).unwrap();
        let y = add(&at, &bt).unwrap();
        let got = y.to_vec_f32().unwrap();
        for (i, &g) in got.iter().enumerate() {
            let want = a[i] + b[i / R]; // small integers: exact in f32
            assert!(g == want, "add [{R},{R}]+[{R},1] element {i}: got {g}, want {want}");
        }
    });
}

#[test]
fn binary_invalid_inputs_are_errors_naming_the_op() {
    gpu_test(|c| {
        let a = Tensor::zeros(c, [3, 4], DType::F32).unwrap();
        let b = Tensor::zeros(c, [5], DType::F32).unwrap();
        assert!(matches!(add(&a, &b), Err(Error::Shape { op: "add", .. })));
        assert!(matches!(sub(&a, &b), Err(Error::Shape { op: "sub", .. })));
        assert!(matches!(mul(&b, &a), Err(Error::Shape { op: "mul", .. })));
        assert!(matches!(
            div(&a, &Tensor::zeros(c, [2, 1, 3], DType::F32).unwrap()),
            Err(Error::Shape { op: "div", .. })
        ));
        let u = Tensor::from_u32(c, &[1, 2, 3, 4], [1, 4]).unwrap();
        assert!(matches!(add(&a, &u), Err(Error::DType { op: "add", .. })));
        assert!(matches!(mul_scalar(&u, 2.0), Err(Error::DType { op: "mul_scalar", .. })));
        // Rank 7 with no mergeable dims exceeds the kernel's six.
        let p = Tensor::zeros(c, [2, 1, 2, 1, 2, 1, 2], DType::F32).unwrap();
        let q = Tensor::zeros(c, [1, 2, 1, 2, 1, 2, 1], DType::F32).unwrap();
        assert!(matches!(mul(&p, &q), Err(Error::Invalid { op: "mul", .. })));
        // Rank 7 that merges to fewer dims is fine.
        let r = Tensor::full(c, [2, 2, 2, 2, 2, 2, 2], 3.0).unwrap();
        assert_eq!(mul(&r, &r).unwrap().to_vec_f32().unwrap(), vec![9.0; 128]);
        assert!(matches!(sum_to_shape(&a, &Shape::new([5])), Err(Error::Shape { op: "sum_to_shape", .. })));
        assert!(matches!(sum_to_shape(&a, &Shape::new([1, 3, 4])), Err(Error::Shape { op: "sum_to_shape", .. })));
        assert!(matches!(sum_to_shape(&a, &Shape::new([3, 2])), Err(Error::Shape { op: "sum_to_shape", .. })));
    });
}

#[test]
fn binary_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(24);
        let shapes: &[(&[usize], &[usize])] =
            &[(&[3, 1, 4], &[1, 5, 1]), (&[2, 3], &[3]), (&[1], &[2, 2]), (&[4, 5], &[4, 5])];
        for &(ad, bd) in shapes {
            let na: usize = ad.iter().product();
            let nb: usize = bd.iter().product();
            let a = rng.vec_uniform(na, -2.0, 2.0);
            let b: Vec<f32> = rng.vec_uniform(nb, 0.8, 2.0);
            let ins = [(a.clone(), ad.to_vec()), (b.clone(), bd.to_vec())];
            gradcheck(&format!("add {ad:?} {bd:?}"), &ins, |t| add(&t[0], &t[1]), 1e-2, 2e-3, 64);
            gradcheck(&format!("sub {ad:?} {bd:?}"), &ins, |t| sub(&t[0], &t[1]), 1e-2, 2e-3, 64);
            gradcheck(&format!("mul {ad:?} {bd:?}"), &ins, |t| mul(&t[0], &t[1]), 1e-2, 2e-3, 64);
            gradcheck(&format!("div {ad:?} {bd:?}"), &ins, |t| div(&t[0], &t[1]), 1e-2, 3e-3, 64);
        }
        let x = rng.vec_uniform(11, -2.0, 2.0);
        gradcheck("mul(x, x)", &[(x.clone(), vec![11])], |t| mul(&t[0], &t[0]), 1e-2, 2e-3, 11);
        gradcheck(
            "div(x, x*x+1)",
            &[(x.clone(), vec![11])],
            |t| div(&t[0], &add_scalar(&mul(&t[0], &t[0])?, 1.0)?),
            1e-2,
            3e-3,
            11,
        );
        gradcheck("mul_scalar", &[(x.clone(), vec![11])], |t| mul_scalar(&t[0], -2.5), 1e-2, 2e-3, 11);
        let y = rng.vec_normal(3 * 4 * 5, 1.0);
        gradcheck(
            "sum_to_shape",
            &[(y.clone(), vec![3, 4, 5])],
            |t| sum_to_shape(&t[0], &Shape::new([4, 1])),
            1e-2,
            2e-3,
            60,
        );
        gradcheck("broadcast_to", &[(x.clone(), vec![11, 1])], |t| broadcast_to(&t[0], [3, 11, 4]), 1e-2, 2e-3, 11);
    });
}

#[test]
fn broadcast_gradients_have_input_shapes() {
    gpu_test(|c| {
        let tape = Tape::new();
        let a = tape.watch(&Tensor::full(c, [7, 1, 33], 2.0).unwrap());
        let b = tape.watch(&Tensor::full(c, [1, 5, 1], 3.0).unwrap());
        let y = mul(&a, &b).unwrap();
        let g = tape.backward_with(&y, &Tensor::full(c, [7, 5, 33], 1.0).unwrap()).unwrap();
        let ga = g.get(&a).unwrap();
        let gb = g.get(&b).unwrap();
        assert_eq!(ga.dims(), &[7, 1, 33]);
        assert_eq!(gb.dims(), &[1, 5, 1]);
        // d/da Σ a·b = Σ_j b = 5·3; d/db = Σ_{i,k} a = 7·33·2.
        assert_eq!(ga.to_vec_f32().unwrap(), vec![15.0; 7 * 33]);
        assert_eq!(gb.to_vec_f32().unwrap(), vec![462.0; 5]);
    });
}
