//! The GPU runtime itself: transfers, big tensors, barriers, memory accounting, errors.
use crate::common::*;
use dimer::ops::axpy::{add, scale};
use dimer::ops::unary::relu;
use dimer::{DType, Tensor};

#[test]
fn upload_download_round_trip() {
    gpu_test(|c| {
        let mut rng = Rng::new(1);
        for n in [1usize, 3, 1000, 65537] {
            let x = rng.vec_normal(n, 10.0);
            assert_eq!(Tensor::from_f32(c, &x, n).unwrap().to_vec_f32().unwrap(), x);
        }
        let z = Tensor::zeros(c, [3, 5], DType::F32).unwrap().to_vec_f32().unwrap();
        assert_eq!(z, vec![0.0; 15]);
        let h: Vec<half::f16> = (0..9).map(|i| half::f16::from_f32(i as f32 * 0.5)).collect();
        let t = Tensor::from_f16(c, &h, 9).unwrap();
        assert_eq!(t.to_vec_f32().unwrap(), (0..9).map(|i| i as f32 * 0.5).collect::<Vec<_>>());
    });
}

#[test]
fn tensor_larger_than_max_storage_buffer_range() {
    gpu_test(|c| {
        let range = c.caps().max_storage_buffer_range as usize;
        let n = range / 4 + 4_000_003; // past the binding limit, odd size
        let x: Vec<f32> = (0..n).map(|i| (i % 1999) as f32 - 999.0).collect();
        let t = Tensor::from_f32(c, &x, n).unwrap();
        let y = relu(&t).unwrap().to_vec_f32().unwrap();
        for i in [0, 1, range / 4 - 1, range / 4, range / 4 + 1, n - 2, n - 1] {
            assert_eq!(y[i], x[i].max(0.0), "element {i} of a {n}-element tensor");
        }
        assert!(y.iter().zip(&x).all(|(a, b)| *a == b.max(0.0)));
    });
}

#[test]
fn dependent_dispatches_get_barriers_independent_ones_do_not() {
    // A private context: other tests' submits on the shared one would reset the hazard state.
    let own = dimer::Context::with_options(dimer::ContextOptions { validate: true, ..Default::default() }).unwrap();
    {
        let c = &own;
        let a = Tensor::from_f32(c, &[1.0; 1000], 1000).unwrap();
        let b = Tensor::from_f32(c, &[2.0; 1000], 1000).unwrap();
        c.sync().unwrap();
        let before = c.barrier_count();
        // Two independent ops: no barrier between them.
        let x = scale(&a, 2.0).unwrap();
        let y = scale(&b, 3.0).unwrap();
        let mid = c.barrier_count();
        // A chain: each reads what the previous wrote.
        let z = add(&x, &y).unwrap();
        let w = scale(&z, 0.5).unwrap();
        let out = w.to_vec_f32().unwrap();
        assert_eq!(out, vec![4.0; 1000]);
        assert_eq!(mid - before, 0, "independent dispatches must not be separated by barriers");
        assert!(c.barrier_count() - mid >= 2, "each dependent dispatch needs a barrier");
    }
    assert!(own.validation_messages().is_empty(), "{:?}", own.validation_messages());
}

#[test]
fn memory_is_accounted_and_freed() {
    // A private context: other tests allocate and free on the shared one concurrently.
    let own = dimer::Context::with_options(dimer::ContextOptions { validate: true, ..Default::default() }).unwrap();
    {
        let c = &own;
        c.sync().unwrap();
        let before = c.memory_stats().live;
        let t = Tensor::zeros(c, 1 << 20, DType::F32).unwrap();
        let during = c.memory_stats();
        assert!(during.live >= before + (4 << 20));
        assert!(during.peak >= during.live);
        assert!(during.budget > 0);
        drop(t);
        c.sync().unwrap(); // the recorder released its reference
        let after = c.memory_stats().live;
        assert!(after < during.live, "freed tensor memory must leave the live count");
        assert_eq!(after, before);
    }
    assert!(own.validation_messages().is_empty(), "{:?}", own.validation_messages());
}

#[test]
fn out_of_memory_is_a_clear_error() {
    gpu_test(|c| {
        let budget = c.memory_stats().budget;
        let n = (budget / 4 + 1024) as usize;
        let e = Tensor::empty(c, n, DType::F32).unwrap_err().to_string();
        assert!(e.contains("bytes"), "error should name the request: {e}");
    });
}

/// A chain of element-wise ops whose temporaries are dropped as it goes, recorded without a
/// sync: the recorder holds them until a submit, so the chain needs more than the budget
/// unless an allocation out of budget submits the work first (and it must then still compute
/// the right values). A capped budget (`ContextOptions::memory_budget`) keeps it small.
#[test]
fn out_of_budget_allocations_finish_recorded_work_and_retry() {
    let budget = 24u64 << 20;
    let opts = dimer::ContextOptions { validate: true, memory_budget: Some(budget), ..Default::default() };
    let own = dimer::Context::with_options(opts).unwrap();
    assert_eq!(own.memory_stats().budget, budget);
    let n = 1 << 20; // 4 MiB a tensor: 6 fit, the chain makes 16
    let x0: Vec<f32> = (0..n).map(|i| (i % 7) as f32 - 3.0).collect();
    let mut x = Tensor::from_f32(&own, &x0, n).unwrap();
    for _ in 0..8 {
        x = scale(&relu(&x).unwrap(), 0.5).unwrap();
    }
    let got = x.to_vec_f32().unwrap();
    for (i, (&g, &a)) in got.iter().zip(&x0).enumerate().step_by(997) {
        assert_eq!(g, a.max(0.0) / 256.0, "element {i}");
    }
    assert!(own.memory_stats().peak <= budget);
    // Beyond the budget with nothing to release: still the clear error.
    let e = Tensor::empty(&own, (budget / 4) as usize + 1024, DType::F32).unwrap_err().to_string();
    assert!(e.contains("bytes"), "{e}");
    assert!(own.validation_messages().is_empty(), "{:?}", own.validation_messages());
}

#[test]
fn shape_mismatch_is_an_error_not_a_panic() {
    gpu_test(|c| {
        let a = Tensor::from_f32(c, &[1.0, 2.0], 2).unwrap();
        let b = Tensor::from_f32(c, &[1.0, 2.0, 3.0], 3).unwrap();
        let e = add(&a, &b).unwrap_err().to_string();
        assert!(e.contains("axpby") && e.contains("[3]"), "{e}");
        assert!(Tensor::from_f32(c, &[1.0, 2.0], 3).is_err());
    });
}

#[test]
fn profiler_reports_each_kernel() {
    let own =
        dimer::Context::with_options(dimer::ContextOptions { validate: true, profile: true, ..Default::default() })
            .unwrap();
    let x = Tensor::from_f32(&own, &vec![1.0; 5000], 5000).unwrap();
    let y = relu(&scale(&x, 2.0).unwrap()).unwrap();
    let _ = y.to_vec_f32().unwrap();
    let report = own.profile_report().expect("profiling was requested");
    assert!(report.contains("unary_fwd_f32") && report.contains("axpy"), "{report}");
    assert!(report.contains("total ms"), "{report}");
    assert!(own.validation_messages().is_empty(), "{:?}", own.validation_messages());
}
