use crate::common::*;
use dimer::ops::axpy::{add, axpby, scale};
use dimer::ops::unary::gelu;
use dimer::{Tape, Tensor};

#[test]
fn axpby_matches_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(3);
        for n in [1usize, 7, 33, 1000] {
            let x = rng.vec_normal(n, 1.0);
            let y = rng.vec_normal(n, 1.0);
            let got = axpby(0.5, &Tensor::from_f32(c, &x, n).unwrap(), -2.0, &Tensor::from_f32(c, &y, n).unwrap())
                .unwrap()
                .to_vec_f32()
                .unwrap();
            let want: Vec<f64> = x.iter().zip(&y).map(|(&a, &b)| 0.5 * a as f64 - 2.0 * b as f64).collect();
            assert_close("axpby", &got, &want, 1e-6, 1e-6);
        }
    });
}

#[test]
fn tape_accumulates_a_tensor_used_twice() {
    // f(x) = gelu(x) + 3x  →  f'(x) = gelu'(x) + 3; x feeds two ops, so its gradient is a sum.
    gpu_test(|c| {
        let x = vec![-1.0f32, 0.0, 0.5, 2.0];
        let tape = Tape::new();
        let xt = tape.watch(&Tensor::from_f32(c, &x, 4).unwrap());
        let y = add(&gelu(&xt).unwrap(), &scale(&xt, 3.0).unwrap()).unwrap();
        assert_eq!(tape.len(), 3);
        let seed = Tensor::full(c, 4, 1.0).unwrap();
        let g = tape.backward_with(&y, &seed).unwrap();
        let gx = g.get(&xt).unwrap().to_vec_f32().unwrap();
        let h = 1e-3f64;
        let gelu64 = |v: f64| {
            // finite difference of an f64 gelu through its erf definition
            let cdf = |z: f64| 0.5 * (1.0 + erf64(z / 2f64.sqrt()));
            v * cdf(v)
        };
        let want: Vec<f64> =
            x.iter().map(|&v| (gelu64(v as f64 + h) - gelu64(v as f64 - h)) / (2.0 * h) + 3.0).collect();
        assert_close("d/dx (gelu(x) + 3x)", &gx, &want, 1e-4, 1e-4);
        assert!(tape.is_empty(), "backward consumes the records");
    });
}

#[test]
fn untracked_ops_record_nothing() {
    gpu_test(|c| {
        let tape = Tape::new();
        let w = tape.watch(&Tensor::from_f32(c, &[1.0, 2.0], 2).unwrap());
        let k = Tensor::from_f32(c, &[3.0, 4.0], 2).unwrap();
        let _untracked = gelu(&k).unwrap();
        assert_eq!(tape.len(), 0, "an op on untracked tensors must not be recorded");
        let y = add(&w, &gelu(&k).unwrap()).unwrap();
        assert_eq!(tape.len(), 1);
        let g = tape.backward_with(&y, &Tensor::full(c, 2, 1.0).unwrap()).unwrap();
        assert!(g.get(&k).is_none());
        assert_eq!(g.get(&w).unwrap().to_vec_f32().unwrap(), vec![1.0, 1.0]);
    });
}
