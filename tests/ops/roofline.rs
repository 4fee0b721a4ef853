use crate::common::*;
use dimer::roofline::{check, check_size, dispatch_seconds, supported, time, Pass, Size};

#[test]
fn every_roofline_pass_computes_what_the_cpu_does() {
    // Each pass's output against the same computation on the CPU (exact for the integer sums,
    // a relative 1e-5 for the f32 FMA chains, 2e-2 for f16), at the check size and at an
    // awkward one (work groups that do not fill a power of two of invocations).
    gpu_test(|c| {
        for pass in Pass::ALL {
            if !supported(c, pass) {
                eprintln!("{pass:?}: skipped, the device lacks what it measures (f16 arithmetic, uniform windows)");
                continue;
            }
            check(c, pass, check_size(pass)).unwrap_or_else(|e| panic!("{pass:?}: {e}"));
            check(c, pass, Size { total: 64 * 7, iters: 3 }).unwrap_or_else(|e| panic!("{pass:?} at 448 x 3: {e}"));
        }
    });
}

#[test]
fn roofline_timings_are_positive_and_dispatches_run() {
    gpu_test(|c| {
        let s = time(c, Pass::Read4, Size { total: 256, iters: 8 }, 0.001).unwrap();
        assert!(s > 0.0 && s.is_finite(), "{s}");
        let d = dispatch_seconds(c, false, 8).unwrap();
        let b = dispatch_seconds(c, true, 8).unwrap();
        assert!(d > 0.0 && b > 0.0, "{d} {b}");
    });
}
