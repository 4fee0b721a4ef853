use crate::common::*;
use dimer::ops::softmax::{softmax, softmax_bwd};
use dimer::{DType, Error, Tape, Tensor};

/// f64 reference: y = exp(x − max) / Σ exp(x − max), row by row.
fn softmax_ref(x: &[f32], cols: usize) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (xr, yr) in x.chunks(cols).zip(y.chunks_mut(cols)) {
        let m = xr.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v as f64));
        let s: f64 = xr.iter().map(|&v| (v as f64 - m).exp()).sum();
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = (v as f64 - m).exp() / s;
        }
    }
    y
}

/// f64 reference VJP from the Jacobian diag(y) − y yᵀ: dx_j = Σ_i dy_i (δ_ij y_i − y_i y_j).
fn softmax_bwd_ref(y: &[f64], dy: &[f32], cols: usize) -> Vec<f64> {
    let mut dx = vec![0.0; y.len()];
    for r in 0..y.len() / cols {
        let yr = &y[r * cols..(r + 1) * cols];
        let dyr = &dy[r * cols..(r + 1) * cols];
        let dot: f64 = yr.iter().zip(dyr).map(|(a, &b)| a * b as f64).sum();
        for j in 0..cols {
            dx[r * cols + j] = dyr[j] as f64 * yr[j] - yr[j] * dot;
        }
    }
    dx
}

const SHAPES: [(usize, usize); 9] =
    [(1, 1), (7, 7), (33, 33), (1000, 1), (1, 3072), (7, 1000), (1000, 7), (33, 3072), (1000, 33)];

#[test]
fn softmax_fwd_bwd_match_f64_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(31);
        for &(rows, cols) in &SHAPES {
            for amp in [1.0f32, 80.0] {
                let x = rng.vec_uniform(rows * cols, -amp, amp);
                let dy = rng.vec_normal(rows * cols, 1.0);
                let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
                let y = softmax(&xt).unwrap();
                let want = softmax_ref(&x, cols);
                let what = format!("softmax {rows}x{cols} ±{amp}");
                let got = y.to_vec_f32().unwrap();
                // Tiny probabilities of wide rows are the ones with large relative error.
                assert_close(&format!("{what} fwd"), &got, &want, 1e-4, 1e-7);
                let dx = softmax_bwd(&y, &Tensor::from_f32(c, &dy, [rows, cols]).unwrap()).unwrap();
                let want_dx = softmax_bwd_ref(&want, &dy, cols);
                assert_close(&format!("{what} bwd"), &dx.to_vec_f32().unwrap(), &want_dx, 1e-4, 1e-6);
            }
        }
    });
}

#[test]
fn softmax_is_stable_for_huge_inputs() {
    // Without the max shift exp(±1000) is inf / 0 and the result NaN.
    gpu_test(|c| {
        let x = [1000.0f32, 999.0, -1000.0, 998.0, -3.0e38, 3.0e38, 3.0e38, 0.0, -88.0, -87.0, -89.0, -1.0e4];
        let xt = Tensor::from_f32(c, &x, [3, 4]).unwrap();
        let got = softmax(&xt).unwrap().to_vec_f32().unwrap();
        assert_close("huge inputs", &got, &softmax_ref(&x, 4), 1e-5, 1e-7);
        let rows: Vec<f32> = got.chunks(4).map(|r| r.iter().sum()).collect();
        assert_close("row sums", &rows, &[1.0, 1.0, 1.0], 1e-6, 0.0);
    });
}

#[test]
fn softmax_many_rows_and_tape() {
    gpu_test(|c| {
        let mut rng = Rng::new(32);
        let (rows, cols) = (66_000, 3); // past the 65535 work groups of grid x
        let x = rng.vec_uniform(rows * cols, -5.0, 5.0);
        let dy = rng.vec_normal(rows * cols, 1.0);
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, [2, rows / 2, cols]).unwrap());
        let y = softmax(&xt).unwrap();
        assert_eq!(y.dims(), &[2, rows / 2, cols]);
        let want = softmax_ref(&x, cols);
        assert_close("fwd", &y.to_vec_f32().unwrap(), &want, 1e-5, 1e-7);
        let g = tape.backward_with(&y, &Tensor::from_f32(c, &dy, [2, rows / 2, cols]).unwrap()).unwrap();
        assert_close(
            "tape dx",
            &g.get(&xt).unwrap().to_vec_f32().unwrap(),
            &softmax_bwd_ref(&want, &dy, cols),
            1e-4,
            1e-6,
        );
    });
}

#[test]
fn softmax_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(33);
        let x = rng.vec_uniform(4 * 11, -3.0, 3.0);
        gradcheck("softmax", &[(x, vec![4, 11])], |t| softmax(&t[0]), 1e-2, 2e-3, 44);
    });
}

#[test]
fn softmax_rejects_bad_inputs() {
    gpu_test(|c| {
        let xh = Tensor::zeros(c, [2, 3], DType::F16).unwrap();
        assert!(matches!(softmax(&xh), Err(Error::DType { op: "softmax", .. })));
        let y = Tensor::zeros(c, [2, 3], DType::F32).unwrap();
        let dy = Tensor::zeros(c, [3, 2], DType::F32).unwrap();
        assert!(matches!(softmax_bwd(&y, &dy), Err(Error::Shape { op: "softmax", .. })));
    });
}
