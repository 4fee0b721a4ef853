use crate::common::*;
use dimer::ops::reduce::{max, max_with_argmax, mean, mean_all, mse, sum, sum_all};
use dimer::{DType, Error, Tape, Tensor};

fn row_sums(x: &[f32], cols: usize) -> Vec<f64> {
    x.chunks(cols).map(|r| r.iter().map(|&v| v as f64).sum()).collect()
}

/// Allowed error of an f32 sum: a few ulps of Σ|x| (what any summation order can lose).
fn sum_tol(x: &[f32]) -> f64 {
    4e-7 * x.iter().map(|&v| v.abs() as f64).sum::<f64>() + 1e-7
}

const SHAPES: [(usize, usize); 9] =
    [(1, 1), (7, 7), (33, 33), (1000, 1), (1, 3072), (7, 1000), (1000, 7), (33, 3072), (1000, 33)];

#[test]
fn sum_mean_max_last_dim_match_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(41);
        for &(rows, cols) in &SHAPES {
            let x = rng.vec_normal(rows * cols, 1.0);
            let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
            let what = format!("{rows}x{cols}");
            let want = row_sums(&x, cols);
            let tol = x.chunks(cols).map(sum_tol).fold(0.0, f64::max);
            let s = sum(&xt).unwrap();
            assert_eq!(s.dims(), &[rows]);
            assert_close(&format!("sum {what}"), &s.to_vec_f32().unwrap(), &want, 0.0, tol);
            let m = mean(&xt).unwrap().to_vec_f32().unwrap();
            let want_m: Vec<f64> = want.iter().map(|v| v / cols as f64).collect();
            assert_close(&format!("mean {what}"), &m, &want_m, 1e-6, tol / cols as f64);
            let (mx, idx) = max_with_argmax(&xt).unwrap();
            assert_eq!(idx.dtype(), DType::U32);
            let (mut want_mx, mut want_i) = (vec![0.0; rows], vec![0u32; rows]);
            for (r, row) in x.chunks(cols).enumerate() {
                let (i, v) =
                    row.iter().enumerate().fold((0, f32::NEG_INFINITY), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
                want_mx[r] = v as f64;
                want_i[r] = i as u32;
            }
            assert_close(&format!("max {what}"), &mx.to_vec_f32().unwrap(), &want_mx, 0.0, 0.0);
            assert_eq!(idx.to_vec_u32().unwrap(), want_i, "argmax {what}");
        }
    });
}

#[test]
fn reductions_keep_leading_dims() {
    gpu_test(|c| {
        let x: Vec<f32> = (0..24).map(|i| i as f32).collect();
        let xt = Tensor::from_f32(c, &x, [2, 3, 4]).unwrap();
        assert_eq!(sum(&xt).unwrap().dims(), &[2, 3]);
        assert_eq!(max(&xt).unwrap().dims(), &[2, 3]);
        assert_eq!(sum_all(&xt).unwrap().dims(), &[1]);
        let v = Tensor::from_f32(c, &x[..5], 5).unwrap();
        let s = sum(&v).unwrap();
        assert_eq!(s.dims(), &[] as &[usize]);
        assert_eq!(s.item().unwrap(), 10.0);
    });
}

#[test]
fn max_ties_pick_the_first_index_across_segments() {
    gpu_test(|c| {
        let mut rng = Rng::new(42);
        // Small integers: ties everywhere, including inside one row and across work groups.
        for &(rows, cols) in &[(1000usize, 7usize), (33, 1000), (3, 10_000)] {
            let x: Vec<f32> = (0..rows * cols).map(|_| (rng.next_u64() % 5) as f32).collect();
            let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
            let (_, idx) = max_with_argmax(&xt).unwrap();
            let want: Vec<u32> = x
                .chunks(cols)
                .map(|r| {
                    let m = r.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    r.iter().position(|&v| v == m).unwrap() as u32
                })
                .collect();
            assert_eq!(idx.to_vec_u32().unwrap(), want, "argmax with ties {rows}x{cols}");
        }
        // The row maximum appears only late, and several times past the 4096-element segments.
        let cols = 12_345;
        let mut x = vec![-1.0f32; cols];
        for &p in &[12_000usize, 9_000, 5_000, 4_097] {
            x[p] = 7.0;
        }
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, [1, cols]).unwrap());
        let (m, idx) = max_with_argmax(&xt).unwrap();
        assert_eq!((m.item().unwrap(), idx.to_vec_u32().unwrap()), (7.0, vec![4_097]));
        let g = tape.backward_with(&m, &Tensor::full(c, [1], 2.5).unwrap()).unwrap();
        let gx = g.get(&xt).unwrap().to_vec_f32().unwrap();
        let mut want = vec![0.0f64; cols];
        want[4_097] = 2.5;
        assert_close("max gradient goes to the first maximum only", &gx, &want, 0.0, 0.0);
    });
}

#[test]
fn sum_and_mean_all_over_millions_are_accurate_and_deterministic() {
    gpu_test(|c| {
        let mut rng = Rng::new(43);
        for n in [1usize, 7, 4097, 1_000_003, 3_000_017] {
            let x = rng.vec_normal(n, 1.0);
            let x: Vec<f32> = x.into_iter().map(|v| v + 0.25).collect();
            let xt = Tensor::from_f32(c, &x, n).unwrap();
            let want: f64 = x.iter().map(|&v| v as f64).sum();
            let s = sum_all(&xt).unwrap();
            assert_eq!(s.dims(), &[1]);
            let got = s.to_vec_f32().unwrap();
            assert_close(&format!("sum_all n={n}"), &got, &[want], 0.0, sum_tol(&x));
            let m = mean_all(&xt).unwrap().to_vec_f32().unwrap();
            assert_close(&format!("mean_all n={n}"), &m, &[want / n as f64], 1e-6, sum_tol(&x) / n as f64);
            if n > 1_000_000 {
                let again = sum_all(&xt).unwrap().to_vec_u32().unwrap();
                assert_eq!(s.to_vec_u32().unwrap(), again, "sum_all must be bit-identical across runs");
            }
        }
        // A few very long rows: the last-dim reduction also runs in several passes.
        let (rows, cols) = (3, 1_000_003);
        let x = rng.vec_uniform(rows * cols, -1.0, 2.0);
        let got = sum(&Tensor::from_f32(c, &x, [rows, cols]).unwrap()).unwrap().to_vec_f32().unwrap();
        assert_close("sum of 3 long rows", &got, &row_sums(&x, cols), 0.0, sum_tol(&x));
    });
}

#[test]
fn reduction_gradients_match_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(44);
        let (rows, cols) = (33, 1000);
        let x = rng.vec_normal(rows * cols, 1.0);
        let gy = rng.vec_normal(rows, 1.0);
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, [rows, cols]).unwrap());
        let gyt = Tensor::from_f32(c, &gy, rows).unwrap();
        let bcast = |k: f64| -> Vec<f64> { (0..rows * cols).map(|i| gy[i / cols] as f64 * k).collect() };
        let g = tape.backward_with(&sum(&xt).unwrap(), &gyt).unwrap();
        assert_close("d sum", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &bcast(1.0), 0.0, 0.0);
        let g = tape.backward_with(&mean(&xt).unwrap(), &gyt).unwrap();
        assert_close("d mean", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &bcast(1.0 / cols as f64), 1e-6, 0.0);
        let g = tape.backward_with(&max(&xt).unwrap(), &gyt).unwrap();
        let mut want = vec![0.0; rows * cols];
        for (r, row) in x.chunks(cols).enumerate() {
            let j = (0..cols).fold(0, |a, j| if row[j] > row[a] { j } else { a });
            want[r * cols + j] = gy[r] as f64;
        }
        assert_close("d max", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &want, 0.0, 0.0);
        let n = rows * cols;
        let g = tape.backward_with(&sum_all(&xt).unwrap(), &Tensor::full(c, [1], -1.5).unwrap()).unwrap();
        assert_close("d sum_all", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &vec![-1.5; n], 0.0, 0.0);
        let g = tape.backward(&mean_all(&xt).unwrap()).unwrap();
        assert_close("d mean_all", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &vec![1.0 / n as f64; n], 1e-6, 0.0);
    });
}

#[test]
fn mse_forward_and_both_gradients() {
    gpu_test(|c| {
        let mut rng = Rng::new(45);
        for n in [1usize, 33, 5000, 300_007] {
            let a = rng.vec_normal(n, 1.0);
            let b = rng.vec_normal(n, 2.0);
            let tape = Tape::new();
            let at = tape.watch(&Tensor::from_f32(c, &a, n).unwrap());
            let bt = tape.watch(&Tensor::from_f32(c, &b, n).unwrap());
            let l = mse(&at, &bt).unwrap();
            assert_eq!(l.dims(), &[1]);
            let sq: Vec<f64> = a.iter().zip(&b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).collect();
            let want = sq.iter().sum::<f64>() / n as f64;
            assert_close(&format!("mse n={n}"), &[l.item().unwrap()], &[want], 2e-6, 0.0);
            let g = tape.backward(&l).unwrap();
            let da: Vec<f64> = a.iter().zip(&b).map(|(&x, &y)| 2.0 * (x as f64 - y as f64) / n as f64).collect();
            let db: Vec<f64> = da.iter().map(|v| -v).collect();
            assert_close(&format!("dmse/da n={n}"), &g.get(&at).unwrap().to_vec_f32().unwrap(), &da, 1e-5, 1e-12);
            assert_close(&format!("dmse/db n={n}"), &g.get(&bt).unwrap().to_vec_f32().unwrap(), &db, 1e-5, 1e-12);
        }
        // Only the prediction tracked: the target gets no gradient.
        let tape = Tape::new();
        let at = tape.watch(&Tensor::from_f32(c, &[1.0, 2.0, 4.0], 3).unwrap());
        let bt = Tensor::from_f32(c, &[0.0, 2.0, 1.0], 3).unwrap();
        let g = tape.backward(&mse(&at, &bt).unwrap()).unwrap();
        assert!(g.get(&bt).is_none());
        assert_close("dmse/da", &g.get(&at).unwrap().to_vec_f32().unwrap(), &[2.0 / 3.0, 0.0, 2.0], 1e-6, 0.0);
    });
}

#[test]
fn reduce_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(46);
        let x = rng.vec_normal(6 * 7, 1.0);
        let y = rng.vec_normal(6 * 7, 1.0);
        gradcheck("mean", &[(x.clone(), vec![6, 7])], |t| mean(&t[0]), 1e-2, 2e-3, 42);
        gradcheck("max", &[(x.clone(), vec![6, 7])], |t| max(&t[0]), 1e-3, 2e-3, 42);
        gradcheck("mse", &[(x.clone(), vec![6, 7]), (y, vec![6, 7])], |t| mse(&t[0], &t[1]), 1e-2, 2e-3, 42);
        gradcheck("mean_all(sum)", &[(x, vec![6, 7])], |t| mean_all(&sum(&t[0])?), 1e-2, 2e-3, 42);
    });
}

#[test]
fn reductions_reject_bad_inputs() {
    gpu_test(|c| {
        let xh = Tensor::zeros(c, [2, 3], DType::F16).unwrap();
        assert!(matches!(sum(&xh), Err(Error::DType { op: "sum", .. })));
        assert!(matches!(max(&xh), Err(Error::DType { op: "max", .. })));
        assert!(matches!(mean_all(&xh), Err(Error::DType { op: "mean_all", .. })));
        let e = Tensor::zeros(c, [2, 0], DType::F32).unwrap();
        assert!(matches!(mean(&e), Err(Error::Shape { op: "mean", .. })));
        assert!(matches!(sum_all(&e), Err(Error::Shape { op: "sum_all", .. })));
        let a = Tensor::zeros(c, [2, 3], DType::F32).unwrap();
        let b = Tensor::zeros(c, [3, 2], DType::F32).unwrap();
        assert!(matches!(mse(&a, &b), Err(Error::Shape { op: "mse", .. })));
        let u = Tensor::zeros(c, [2, 3], DType::U32).unwrap();
        assert!(matches!(mse(&a, &u), Err(Error::DType { op: "mse", .. })));
    });
}
