//! End to end: a small MLP trained with AdamW through the tape reaches a low loss.
use crate::common::*;
use dimer::ops::adamw::Hyper;
use dimer::ops::gemm::{linear, linear_act, Act};
use dimer::ops::reduce::mse;
use dimer::train::optim::AdamW;
use dimer::{Tape, Tensor};

#[test]
fn mlp_learns_a_smooth_regression_with_adamw() {
    gpu_test(|c| {
        // y = sin(2x0)·cos(x1) + 0.5·x2 on 256 points in [-1,1]³; MLP 3 → 64 → 64 → 1, GELU.
        let mut rng = Rng::new(2024);
        let n = 256;
        let x = rng.vec_uniform(n * 3, -1.0, 1.0);
        let y: Vec<f32> = (0..n).map(|i| (2.0 * x[3 * i]).sin() * x[3 * i + 1].cos() + 0.5 * x[3 * i + 2]).collect();
        let xt = Tensor::from_f32(c, &x, [n, 3]).unwrap();
        let yt = Tensor::from_f32(c, &y, [n, 1]).unwrap();
        let init = |rng: &mut Rng, fan_in: usize, len: usize| {
            let b = 1.0 / (fan_in as f32).sqrt(); // PyTorch's default Linear init bound
            rng.vec_uniform(len, -b, b)
        };
        let shapes = [(64usize, 3usize), (64, 64), (1, 64)];
        let mut params: Vec<(Tensor, Tensor)> = shapes
            .iter()
            .map(|&(o, i)| {
                (
                    Tensor::from_f32(c, &init(&mut rng, i, o * i), [o, i]).unwrap(),
                    Tensor::from_f32(c, &init(&mut rng, i, o), [o]).unwrap(),
                )
            })
            .collect();
        let mut opt = AdamW::new(Hyper { lr: 1e-2, weight_decay: 0.0, ..Default::default() });
        let mut first = None;
        let mut last = 0.0;
        for _step in 0..150 {
            let tape = Tape::new();
            let w: Vec<(Tensor, Tensor)> = params.iter().map(|(a, b)| (tape.watch(a), tape.watch(b))).collect();
            let h = linear_act(&xt, &w[0].0, Some(&w[0].1), Act::Gelu).unwrap();
            let h = linear_act(&h, &w[1].0, Some(&w[1].1), Act::Gelu).unwrap();
            let out = linear(&h, &w[2].0, Some(&w[2].1)).unwrap();
            let loss = mse(&out, &yt).unwrap();
            let grads = tape.backward(&loss).unwrap();
            let names: Vec<(String, String)> =
                (0..params.len()).map(|i| (format!("l{i}.weight"), format!("l{i}.bias"))).collect();
            let mut refs: Vec<(&str, &Tensor, &Tensor)> = Vec::new();
            for (((p, q), (wp, wq)), (np, nq)) in params.iter().zip(&w).zip(&names) {
                refs.push((np, p, grads.get(wp).unwrap()));
                refs.push((nq, q, grads.get(wq).unwrap()));
            }
            opt.step(&refs, 1e-2).unwrap();
            last = loss.item().unwrap();
            first.get_or_insert(last);
        }
        let first = first.unwrap();
        let var: f64 = {
            let m = y.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
            y.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n as f64
        };
        eprintln!("MLP: loss {first:.4} → {last:.5} (target variance {var:.4})");
        assert!((last as f64) < 0.02 * var, "loss {last} did not fall below 2% of the target variance {var}");
        assert!(last < first / 20.0);
        params.clear();
    });
}
