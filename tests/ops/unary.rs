use crate::common::*;
use dimer::ops::unary::{unary, unary_bwd, Unary};
use dimer::Tensor;

fn reference(f: Unary, x: f64) -> (f64, f64) {
    let s = 1.0 / (1.0 + (-x).exp());
    match f {
        Unary::Relu => (x.max(0.0), if x > 0.0 { 1.0 } else { 0.0 }),
        Unary::Gelu => {
            let cdf = 0.5 * (1.0 + erf64(x / 2f64.sqrt()));
            let pdf = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
            (x * cdf, cdf + x * pdf)
        }
        Unary::Silu => (x * s, s * (1.0 + x * (1.0 - s))),
        Unary::Sigmoid => (s, s * (1.0 - s)),
        Unary::Tanh => (x.tanh(), 1.0 - x.tanh().powi(2)),
        Unary::Affine(a, b) => (a as f64 * x + b as f64, a as f64),
        Unary::Square => (x * x, 2.0 * x),
        Unary::Sqrt => (x.sqrt(), 0.5 / x.sqrt()),
    }
}

const ALL: [Unary; 8] = [
    Unary::Relu,
    Unary::Gelu,
    Unary::Silu,
    Unary::Sigmoid,
    Unary::Tanh,
    Unary::Affine(-1.5, 0.25),
    Unary::Square,
    Unary::Sqrt,
];

#[test]
fn unary_fwd_bwd_match_f64_reference() {
    gpu_test(|c| {
        let mut rng = Rng::new(7);
        for f in ALL {
            for n in [1usize, 7, 33, 1000, 70001] {
                let (lo, hi) = if f == Unary::Sqrt { (0.01, 9.0) } else { (-6.0, 6.0) };
                let x = rng.vec_uniform(n, lo, hi);
                let dy = rng.vec_normal(n, 1.0);
                let xt = Tensor::from_f32(c, &x, n).unwrap();
                let dyt = Tensor::from_f32(c, &dy, n).unwrap();
                let y = unary(f, &xt).unwrap().to_vec_f32().unwrap();
                let dx = unary_bwd(f, &xt, &dyt).unwrap().to_vec_f32().unwrap();
                let want_y: Vec<f64> = x.iter().map(|&v| reference(f, v as f64).0).collect();
                let want_dx: Vec<f64> = x.iter().zip(&dy).map(|(&v, &g)| reference(f, v as f64).1 * g as f64).collect();
                assert_close(&format!("{f:?} fwd n={n}"), &y, &want_y, 2e-6, 2e-6);
                assert_close(&format!("{f:?} bwd n={n}"), &dx, &want_dx, 2e-5, 2e-6);
            }
        }
    });
}

#[test]
fn unary_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(11);
        for f in [Unary::Gelu, Unary::Silu, Unary::Sigmoid, Unary::Tanh] {
            let x = rng.vec_uniform(37, -3.0, 3.0);
            gradcheck(&format!("{f:?}"), &[(x, vec![37])], |t| unary(f, &t[0]), 1e-2, 2e-3, 37);
        }
    });
}
