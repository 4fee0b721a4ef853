use crate::common::*;
use dimer::ops::adamw::Hyper;
use dimer::train::optim::AdamW;
use dimer::Tensor;

/// torch.optim.AdamW's update, written out in f64.
fn reference(p: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64], t: i32, lr: f64, wd: f64) {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    for i in 0..p.len() {
        p[i] *= 1.0 - lr * wd;
        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
        let mh = m[i] / (1.0 - b1.powi(t));
        let vh = v[i] / (1.0 - b2.powi(t));
        p[i] -= lr * mh / (vh.sqrt() + eps);
    }
}

#[test]
fn adamw_matches_reference_over_steps() {
    gpu_test(|c| {
        let mut rng = Rng::new(5);
        for n in [1usize, 7, 1000] {
            let p0 = rng.vec_normal(n, 1.0);
            let param = Tensor::from_f32(c, &p0, n).unwrap();
            let mut opt = AdamW::new(Hyper { lr: 1e-2, ..Default::default() });
            let (mut p, mut m, mut v) = (to_f64(&p0), vec![0.0; n], vec![0.0; n]);
            for t in 1..=5 {
                let g = rng.vec_normal(n, 0.5);
                let gt = Tensor::from_f32(c, &g, n).unwrap();
                opt.step(&[("w.weight", &param, &gt)], 1e-2).unwrap();
                reference(&mut p, &mut m, &mut v, &to_f64(&g), t, 1e-2, 0.01);
            }
            assert_eq!(opt.steps(), 5);
            assert_close(&format!("adamw n={n}"), &param.to_vec_f32().unwrap(), &p, 1e-5, 1e-6);
        }
    });
}

#[test]
fn adamw_rejects_mismatched_gradient() {
    gpu_test(|c| {
        let p = Tensor::from_f32(c, &[1.0, 2.0], 2).unwrap();
        let g = Tensor::from_f32(c, &[1.0, 2.0, 3.0], 3).unwrap();
        assert!(AdamW::new(Hyper::default()).step(&[("w.weight", &p, &g)], 0.1).is_err());
    });
}
