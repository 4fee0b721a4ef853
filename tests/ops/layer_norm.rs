use crate::common::*;
use dimer::ops::axpy::add;
use dimer::ops::layer_norm::{layer_norm, layer_norm_bwd_dx, layer_norm_bwd_wb, layer_norm_fwd};
use dimer::ops::modulate::modulate;
use dimer::{DType, Error, Tape, Tensor};

/// f64 reference forward: (y, mean, rstd) per the definition (biased variance).
fn ln_ref(x: &[f32], cols: usize, w: Option<&[f32]>, b: Option<&[f32]>, eps: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let rows = x.len() / cols;
    let (mut y, mut mean, mut rstd) = (vec![0.0; x.len()], vec![0.0; rows], vec![0.0; rows]);
    for r in 0..rows {
        let row = &x[r * cols..(r + 1) * cols];
        let mu = row.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
        let var = row.iter().map(|&v| (v as f64 - mu).powi(2)).sum::<f64>() / cols as f64;
        let rs = 1.0 / (var + eps).sqrt();
        for j in 0..cols {
            let mut v = (row[j] as f64 - mu) * rs;
            if let Some(w) = w {
                v *= w[j] as f64;
            }
            if let Some(b) = b {
                v += b[j] as f64;
            }
            y[r * cols + j] = v;
        }
        mean[r] = mu;
        rstd[r] = rs;
    }
    (y, mean, rstd)
}

/// f64 reference backward from the chain rule through mean and variance:
/// y = x̂·w + b, x̂ = (x − μ)·σ⁻¹, so dx = σ⁻¹(g − mean(g) − x̂·mean(g·x̂)) with g = dy·w;
/// dw = Σ_rows dy·x̂, db = Σ_rows dy.
fn ln_bwd_ref(x: &[f32], cols: usize, w: Option<&[f32]>, dy: &[f32], eps: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let rows = x.len() / cols;
    let (_, mean, rstd) = ln_ref(x, cols, None, None, eps);
    let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; cols], vec![0.0; cols]);
    for r in 0..rows {
        let xh: Vec<f64> = (0..cols).map(|j| (x[r * cols + j] as f64 - mean[r]) * rstd[r]).collect();
        let g: Vec<f64> = (0..cols).map(|j| dy[r * cols + j] as f64 * w.map_or(1.0, |w| w[j] as f64)).collect();
        let mg = g.iter().sum::<f64>() / cols as f64;
        let mgx = g.iter().zip(&xh).map(|(a, b)| a * b).sum::<f64>() / cols as f64;
        for j in 0..cols {
            dx[r * cols + j] = rstd[r] * (g[j] - mg - xh[j] * mgx);
            dw[j] += dy[r * cols + j] as f64 * xh[j];
            db[j] += dy[r * cols + j] as f64;
        }
    }
    (dx, dw, db)
}

/// (rows, cols) pairs covering every awkward row count and column count.
const SHAPES: [(usize, usize); 10] =
    [(1, 1), (7, 7), (33, 33), (1000, 1), (1, 3072), (7, 1000), (1000, 7), (33, 3072), (1000, 33), (300, 1000)];

#[test]
fn layer_norm_fwd_matches_f64_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(21);
        for (k, &(rows, cols)) in SHAPES.iter().enumerate() {
            let eps = [1e-12f32, 1e-5, 1e-6][k % 3];
            // An offset mean and a spread that varies per shape: two-pass statistics matter here.
            let offset = rng.range(-20.0, 20.0) as f32;
            let x: Vec<f32> = rng.vec_normal(rows * cols, 3.0).into_iter().map(|v| v + offset).collect();
            let w = rng.vec_normal(cols, 1.0);
            let b = rng.vec_normal(cols, 1.0);
            let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
            let wt = Tensor::from_f32(c, &w, cols).unwrap();
            let bt = Tensor::from_f32(c, &b, cols).unwrap();
            for (wo, bo) in [(None, None), (Some(&w), Some(&b)), (Some(&w), None), (None, Some(&b))] {
                let what = format!("layer_norm {rows}x{cols} eps={eps} w={} b={}", wo.is_some(), bo.is_some());
                let (y, mean, rstd) = layer_norm_fwd(&xt, wo.map(|_| &wt), bo.map(|_| &bt), eps).unwrap();
                assert_eq!(y.dims(), &[rows, cols]);
                let (wy, wm, wr) = ln_ref(&x, cols, wo.map(|v| &v[..]), bo.map(|v| &v[..]), eps as f64);
                if cols == 1 {
                    // Variance is exactly 0: y = b (or 0) for any eps.
                    assert_close(&format!("{what} y"), &y.to_vec_f32().unwrap(), &wy, 0.0, 0.0);
                } else {
                    assert_close(&format!("{what} y"), &y.to_vec_f32().unwrap(), &wy, 1e-4, 1e-4);
                    assert_close(&format!("{what} rstd"), &rstd.to_vec_f32().unwrap(), &wr, 1e-4, 0.0);
                }
                assert_close(&format!("{what} mean"), &mean.to_vec_f32().unwrap(), &wm, 1e-5, 1e-5);
            }
        }
    });
}

#[test]
fn layer_norm_eps_changes_near_constant_rows() {
    // Rows with tiny variance: eps must enter as 1/sqrt(var + eps), not be ignored or squared.
    gpu_test(|c| {
        let mut rng = Rng::new(5);
        let (rows, cols) = (7, 64);
        let x: Vec<f32> = rng.vec_normal(rows * cols, 1e-3).into_iter().map(|v| v + 1.0).collect();
        let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
        for eps in [1e-12f32, 1e-6, 1e-5, 1e-2] {
            let y = layer_norm(&xt, None, None, eps).unwrap().to_vec_f32().unwrap();
            let (want, _, _) = ln_ref(&x, cols, None, None, eps as f64);
            assert_close(&format!("eps={eps}"), &y, &want, 2e-3, 2e-3);
        }
    });
}

#[test]
fn layer_norm_bwd_matches_f64_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(22);
        for (k, &(rows, cols)) in SHAPES.iter().enumerate() {
            let eps = [1e-5f32, 1e-6, 1e-12][k % 3];
            let x = rng.vec_normal(rows * cols, 2.0);
            let w = rng.vec_normal(cols, 1.0);
            let dy = rng.vec_normal(rows * cols, 1.0);
            let xt = Tensor::from_f32(c, &x, [rows, cols]).unwrap();
            let wt = Tensor::from_f32(c, &w, cols).unwrap();
            let dyt = Tensor::from_f32(c, &dy, [rows, cols]).unwrap();
            let (_, mean, rstd) = layer_norm_fwd(&xt, Some(&wt), None, eps).unwrap();
            let (dw, db) = layer_norm_bwd_wb(&xt, &mean, &rstd, &dyt).unwrap();
            let (_, want_dw, want_db) = ln_bwd_ref(&x, cols, Some(&w), &dy, eps as f64);
            let what = format!("layer_norm bwd {rows}x{cols}");
            let tol = 2e-5 * (rows as f64).sqrt();
            assert_close(&format!("{what} dw"), &dw.to_vec_f32().unwrap(), &want_dw, 1e-4, tol);
            assert_close(&format!("{what} db"), &db.to_vec_f32().unwrap(), &want_db, 1e-4, tol);
            for affine in [false, true] {
                let dx = layer_norm_bwd_dx(&xt, affine.then_some(&wt), &mean, &rstd, &dyt).unwrap();
                let (want_dx, _, _) = ln_bwd_ref(&x, cols, affine.then_some(&w[..]), &dy, eps as f64);
                assert_close(&format!("{what} affine={affine} dx"), &dx.to_vec_f32().unwrap(), &want_dx, 2e-4, 2e-4);
            }
        }
    });
}

#[test]
fn layer_norm_tape_gives_all_three_gradients() {
    gpu_test(|c| {
        let mut rng = Rng::new(23);
        let (rows, cols) = (33, 100);
        let x = rng.vec_normal(rows * cols, 1.0);
        let w = rng.vec_normal(cols, 1.0);
        let b = rng.vec_normal(cols, 1.0);
        let dy = rng.vec_normal(rows * cols, 1.0);
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, [rows, cols]).unwrap());
        let wt = tape.watch(&Tensor::from_f32(c, &w, cols).unwrap());
        let bt = tape.watch(&Tensor::from_f32(c, &b, cols).unwrap());
        let y = layer_norm(&xt, Some(&wt), Some(&bt), 1e-6).unwrap();
        let g = tape.backward_with(&y, &Tensor::from_f32(c, &dy, [rows, cols]).unwrap()).unwrap();
        let (dx, dw, db) = ln_bwd_ref(&x, cols, Some(&w), &dy, 1e-6);
        assert_close("dx", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &dx, 2e-4, 2e-4);
        assert_close("dw", &g.get(&wt).unwrap().to_vec_f32().unwrap(), &dw, 1e-4, 1e-4);
        assert_close("db", &g.get(&bt).unwrap().to_vec_f32().unwrap(), &db, 1e-4, 1e-4);
        // Bias only: the gradient list must line up with the recorded inputs (x, bias).
        let xt2 = tape.watch(&Tensor::from_f32(c, &x, [rows, cols]).unwrap());
        let y = layer_norm(&xt2, None, Some(&bt), 1e-6).unwrap();
        let g = tape.backward_with(&y, &Tensor::from_f32(c, &dy, [rows, cols]).unwrap()).unwrap();
        let (dx, _, db) = ln_bwd_ref(&x, cols, None, &dy, 1e-6);
        assert_close("dx (bias only)", &g.get(&xt2).unwrap().to_vec_f32().unwrap(), &dx, 2e-4, 2e-4);
        assert_close("db (bias only)", &g.get(&bt).unwrap().to_vec_f32().unwrap(), &db, 1e-4, 1e-4);
    });
}

#[test]
fn layer_norm_many_rows_spill_into_grid_y_and_is_deterministic() {
    gpu_test(|c| {
        let mut rng = Rng::new(24);
        let (rows, cols) = (70_007, 3); // [7, 10_001, 3]: more than 65535 rows
        let x = rng.vec_normal(rows * cols, 1.0);
        let dy = rng.vec_normal(rows * cols, 1.0);
        let b = rng.vec_normal(cols, 1.0);
        let xt = Tensor::from_f32(c, &x, [7, 10_001, cols]).unwrap();
        let bt = Tensor::from_f32(c, &b, cols).unwrap();
        let (y, mean, rstd) = layer_norm_fwd(&xt, None, Some(&bt), 1e-5).unwrap();
        assert_eq!(y.dims(), &[7, 10_001, cols]);
        let (wy, _, _) = ln_ref(&x, cols, None, Some(&b), 1e-5);
        assert_close("y", &y.to_vec_f32().unwrap(), &wy, 1e-4, 1e-4);
        let dyt = Tensor::from_f32(c, &dy, [7, 10_001, cols]).unwrap();
        let (dw, db) = layer_norm_bwd_wb(&xt, &mean, &rstd, &dyt).unwrap();
        let (_, want_dw, want_db) = ln_bwd_ref(&x, cols, None, &dy, 1e-5);
        assert_close("dw", &dw.to_vec_f32().unwrap(), &want_dw, 1e-4, 2e-3);
        assert_close("db", &db.to_vec_f32().unwrap(), &want_db, 1e-4, 2e-3);
        let (dw2, db2) = layer_norm_bwd_wb(&xt, &mean, &rstd, &dyt).unwrap();
        assert_eq!(dw.to_vec_u32().unwrap(), dw2.to_vec_u32().unwrap(), "dw must be bit-identical across runs");
        assert_eq!(db.to_vec_u32().unwrap(), db2.to_vec_u32().unwrap(), "db must be bit-identical across runs");
    });
}

#[test]
fn layer_norm_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(25);
        let x = rng.vec_normal(5 * 9, 1.0);
        let w = rng.vec_normal(9, 1.0);
        let b = rng.vec_normal(9, 1.0);
        let ins = [(x.clone(), vec![5, 9]), (w, vec![9]), (b, vec![9])];
        gradcheck("layer_norm affine", &ins, |t| layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5), 1e-2, 3e-3, 45);
        gradcheck("layer_norm plain", &[(x, vec![5, 9])], |t| layer_norm(&t[0], None, None, 1e-6), 1e-2, 3e-3, 45);
    });
}

#[test]
fn layer_norm_then_modulate_accumulates_through_the_tape() {
    // x feeds layer_norm and, through a residual, the output directly: its gradient is a sum.
    gpu_test(|_| {
        let mut rng = Rng::new(26);
        let (b, n, cdim) = (2, 3, 8);
        let ins = [
            (rng.vec_normal(b * n * cdim, 1.0), vec![b, n, cdim]),
            (rng.vec_normal(cdim, 1.0), vec![cdim]),
            (rng.vec_normal(cdim, 1.0), vec![cdim]),
            (rng.vec_normal(b * cdim, 0.5), vec![b, cdim]),
            (rng.vec_normal(b * cdim, 0.5), vec![b, cdim]),
        ];
        gradcheck(
            "x + modulate(layer_norm(x, w, b), scale, shift)",
            &ins,
            |t| add(&t[0], &modulate(&layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)?, &t[3], &t[4])?),
            1e-2,
            3e-3,
            48,
        );
    });
}

#[test]
fn layer_norm_rejects_bad_inputs() {
    gpu_test(|c| {
        let x = Tensor::zeros(c, [4, 6], DType::F32).unwrap();
        let w5 = Tensor::zeros(c, [5], DType::F32).unwrap();
        assert!(matches!(layer_norm(&x, Some(&w5), None, 1e-5), Err(Error::Shape { op: "layer_norm", .. })));
        assert!(matches!(layer_norm(&x, None, Some(&w5), 1e-5), Err(Error::Shape { op: "layer_norm", .. })));
        let xh = Tensor::zeros(c, [4, 6], DType::F16).unwrap();
        assert!(matches!(layer_norm(&xh, None, None, 1e-5), Err(Error::DType { op: "layer_norm", .. })));
        let wu = Tensor::zeros(c, [6], DType::U32).unwrap();
        assert!(matches!(layer_norm(&x, Some(&wu), None, 1e-5), Err(Error::DType { op: "layer_norm", .. })));
        let e = Tensor::zeros(c, [4, 0], DType::F32).unwrap();
        assert!(matches!(layer_norm(&e, None, None, 1e-5), Err(Error::Shape { op: "layer_norm", .. })));
        assert!(layer_norm(&x, None, None, -1.0).is_err());
        let (_, mean, rstd) = layer_norm_fwd(&x, None, None, 1e-5).unwrap();
        let dy = Tensor::zeros(c, [4, 5], DType::F32).unwrap();
        assert!(matches!(layer_norm_bwd_dx(&x, None, &mean, &rstd, &dy), Err(Error::Shape { op: "layer_norm", .. })));
    });
}
