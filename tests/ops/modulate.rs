use crate::common::*;
use dimer::ops::modulate::{modulate, modulate_bwd};
use dimer::{DType, Error, Tape, Tensor};

/// f64 reference: y[b,n,c] = x·(1 + scale[b,c]) + shift[b,c]; dx = dy·(1 + scale);
/// dscale[b,c] = Σ_n dy·x; dshift[b,c] = Σ_n dy.
#[allow(clippy::type_complexity)]
fn reference(
    x: &[f32],
    s: &[f32],
    sh: &[f32],
    dy: &[f32],
    (b, n, c): (usize, usize, usize),
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut y, mut dx, mut ds, mut dsh) =
        (vec![0.0; b * n * c], vec![0.0; b * n * c], vec![0.0; b * c], vec![0.0; b * c]);
    for bi in 0..b {
        for ni in 0..n {
            for ci in 0..c {
                let i = (bi * n + ni) * c + ci;
                let k = bi * c + ci;
                y[i] = x[i] as f64 * (1.0 + s[k] as f64) + sh[k] as f64;
                dx[i] = dy[i] as f64 * (1.0 + s[k] as f64);
                ds[k] += dy[i] as f64 * x[i] as f64;
                dsh[k] += dy[i] as f64;
            }
        }
    }
    (y, dx, ds, dsh)
}

#[test]
fn modulate_fwd_bwd_match_f64_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(51);
        for &(b, n, cdim) in &[
            (1usize, 1usize, 1usize),
            (2, 7, 33),
            (3, 33, 7),
            (2, 1000, 33),
            (1, 300, 1000),
            (2, 70_000, 3),
            (1, 7, 3072),
        ] {
            let x = rng.vec_normal(b * n * cdim, 1.0);
            let s = rng.vec_normal(b * cdim, 0.5);
            let sh = rng.vec_normal(b * cdim, 0.5);
            let dy = rng.vec_normal(b * n * cdim, 1.0);
            let xt = Tensor::from_f32(c, &x, [b, n, cdim]).unwrap();
            let st = Tensor::from_f32(c, &s, [b, cdim]).unwrap();
            let sht = Tensor::from_f32(c, &sh, [b, cdim]).unwrap();
            let dyt = Tensor::from_f32(c, &dy, [b, n, cdim]).unwrap();
            let (wy, wdx, wds, wdsh) = reference(&x, &s, &sh, &dy, (b, n, cdim));
            let what = format!("modulate [{b}, {n}, {cdim}]");
            let y = modulate(&xt, &st, &sht).unwrap();
            assert_eq!(y.dims(), &[b, n, cdim]);
            assert_close(&format!("{what} y"), &y.to_vec_f32().unwrap(), &wy, 1e-6, 1e-6);
            let (dx, ds, dsh) = modulate_bwd(&xt, &st, &dyt).unwrap();
            assert_eq!((ds.dims(), dsh.dims()), (&[b, cdim][..], &[b, cdim][..]));
            let tol = 1e-6 * n as f64 + 1e-6;
            assert_close(&format!("{what} dx"), &dx.to_vec_f32().unwrap(), &wdx, 1e-6, 1e-6);
            assert_close(&format!("{what} dscale"), &ds.to_vec_f32().unwrap(), &wds, 1e-5, tol);
            assert_close(&format!("{what} dshift"), &dsh.to_vec_f32().unwrap(), &wdsh, 1e-5, tol);
            if n > 10_000 {
                let (_, ds2, _) = modulate_bwd(&xt, &st, &dyt).unwrap();
                assert_eq!(
                    ds.to_vec_u32().unwrap(),
                    ds2.to_vec_u32().unwrap(),
                    "dscale must be bit-identical across runs"
                );
            }
        }
    });
}

#[test]
fn modulate_tape_gradients() {
    gpu_test(|c| {
        let mut rng = Rng::new(52);
        let (b, n, cdim) = (3, 17, 40);
        let x = rng.vec_normal(b * n * cdim, 1.0);
        let s = rng.vec_normal(b * cdim, 0.5);
        let sh = rng.vec_normal(b * cdim, 0.5);
        let dy = rng.vec_normal(b * n * cdim, 1.0);
        let (_, wdx, wds, wdsh) = reference(&x, &s, &sh, &dy, (b, n, cdim));
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, [b, n, cdim]).unwrap());
        let st = tape.watch(&Tensor::from_f32(c, &s, [b, cdim]).unwrap());
        let sht = tape.watch(&Tensor::from_f32(c, &sh, [b, cdim]).unwrap());
        let y = modulate(&xt, &st, &sht).unwrap();
        let g = tape.backward_with(&y, &Tensor::from_f32(c, &dy, [b, n, cdim]).unwrap()).unwrap();
        assert_close("dx", &g.get(&xt).unwrap().to_vec_f32().unwrap(), &wdx, 1e-6, 1e-6);
        assert_close("dscale", &g.get(&st).unwrap().to_vec_f32().unwrap(), &wds, 1e-5, 1e-5);
        assert_close("dshift", &g.get(&sht).unwrap().to_vec_f32().unwrap(), &wdsh, 1e-5, 1e-5);
        // Only the conditioning tracked (frozen input): x gets nothing, scale and shift do.
        let xu = Tensor::from_f32(c, &x, [b, n, cdim]).unwrap();
        let y = modulate(&xu, &st, &sht).unwrap();
        let g = tape.backward_with(&y, &Tensor::from_f32(c, &dy, [b, n, cdim]).unwrap()).unwrap();
        assert!(g.get(&xu).is_none());
        assert_close("dscale (x untracked)", &g.get(&st).unwrap().to_vec_f32().unwrap(), &wds, 1e-5, 1e-5);
    });
}

#[test]
fn modulate_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(53);
        let (b, n, cdim) = (2, 5, 6);
        let ins = [
            (rng.vec_normal(b * n * cdim, 1.0), vec![b, n, cdim]),
            (rng.vec_normal(b * cdim, 0.5), vec![b, cdim]),
            (rng.vec_normal(b * cdim, 0.5), vec![b, cdim]),
        ];
        // The same scale tensor used as scale and, through a second modulate, again: accumulation.
        gradcheck(
            "modulate(modulate(x, s, h), s, h)",
            &ins,
            |t| modulate(&modulate(&t[0], &t[1], &t[2])?, &t[1], &t[2]),
            1e-2,
            2e-3,
            60,
        );
    });
}

#[test]
fn modulate_rejects_bad_inputs() {
    gpu_test(|c| {
        let x = Tensor::zeros(c, [2, 3, 4], DType::F32).unwrap();
        let s = Tensor::zeros(c, [2, 4], DType::F32).unwrap();
        let bad = Tensor::zeros(c, [3, 4], DType::F32).unwrap();
        assert!(matches!(modulate(&x, &bad, &s), Err(Error::Shape { op: "modulate", .. })));
        assert!(matches!(modulate(&x, &s, &bad), Err(Error::Shape { op: "modulate", .. })));
        let x2 = Tensor::zeros(c, [6, 4], DType::F32).unwrap();
        assert!(matches!(modulate(&x2, &s, &s), Err(Error::Shape { op: "modulate", .. })));
        let sh = Tensor::zeros(c, [2, 4], DType::F16).unwrap();
        assert!(matches!(modulate(&x, &s, &sh), Err(Error::DType { op: "modulate", .. })));
        let dy = Tensor::zeros(c, [2, 3, 5], DType::F32).unwrap();
        assert!(matches!(modulate_bwd(&x, &s, &dy), Err(Error::Shape { op: "modulate", .. })));
    });
}
