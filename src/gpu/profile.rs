//! Per-kernel timestamp totals behind `DIMER_PROFILE=1`, with each kernel's achieved GFLOP/s and
//! GB/s as a fraction of the device's measured roofline (`crate::roofline`) when one is known.

use super::Shader;
use std::collections::BTreeMap;

/// A device's peaks, from `crate::roofline`: f32 GFLOP/s and streaming GB/s.
#[derive(Clone, Copy, Debug)]
pub struct Peaks {
    pub gflops: f64,
    pub gbps: f64,
}

#[derive(Default)]
pub(crate) struct Profiler {
    rows: BTreeMap<Shader, (u64, u64, u64, u64)>, // calls, total ns, flops, bytes
    /// Nothing was added since the table was last handed out (so the exit print can skip it).
    reported: bool,
}

impl Profiler {
    pub(crate) fn add(&mut self, s: Shader, ns: u64, flops: u64, bytes: u64) {
        let e = self.rows.entry(s).or_default();
        e.0 += 1;
        e.1 += ns;
        e.2 += flops;
        e.3 += bytes;
        self.reported = false;
    }

    /// The table for a caller, marking it as shown.
    pub(crate) fn take_report(&mut self, peaks: Option<Peaks>) -> String {
        self.reported = true;
        self.report(peaks)
    }

    /// Whether rows were added since the last `take_report`.
    pub(crate) fn unreported(&self) -> bool {
        self.has_rows() && !self.reported
    }

    pub(crate) fn clear(&mut self) {
        self.rows.clear();
    }

    pub(crate) fn has_rows(&self) -> bool {
        !self.rows.is_empty()
    }

    /// The table, slowest kernel first. GB/s counts the bytes a kernel declares (by default its
    /// buffers' sizes: a lower bound of its traffic when it reads each once, an upper bound when
    /// it touches a part). With `peaks`, "roof" is the larger of GFLOP/s ÷ peak GFLOP/s and
    /// GB/s ÷ peak GB/s: how close the kernel runs to whichever limit binds it.
    pub(crate) fn report(&self, peaks: Option<Peaks>) -> String {
        let mut rows: Vec<_> = self.rows.iter().collect();
        rows.sort_by_key(|r| std::cmp::Reverse(r.1 .1));
        let total: u64 = rows.iter().map(|r| r.1 .1).sum();
        let mut s = format!(
            "{:<28} {:>8} {:>12} {:>7} {:>10} {:>9} {:>7}\n",
            "kernel", "calls", "total ms", "%", "GFLOP/s", "GB/s", "roof"
        );
        for (k, (calls, ns, flops, bytes)) in rows {
            let rate = |x: u64| (x > 0 && *ns > 0).then(|| x as f64 / *ns as f64);
            let (gf, gb) = (rate(*flops), rate(*bytes));
            let show = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
            let roof = peaks.and_then(|p| {
                let f = gf.map(|g| g / p.gflops.max(1e-9)).unwrap_or(0.0);
                let b = gb.map(|g| g / p.gbps.max(1e-9)).unwrap_or(0.0);
                (f > 0.0 || b > 0.0).then(|| format!("{:.1}%", 100.0 * f.max(b)))
            });
            s += &format!(
                "{:<28} {:>8} {:>12.3} {:>6.1}% {:>10} {:>9} {:>7}\n",
                k.name(),
                calls,
                *ns as f64 / 1e6,
                100.0 * *ns as f64 / total.max(1) as f64,
                show(gf),
                show(gb),
                roof.unwrap_or_else(|| "-".into())
            );
        }
        s += &format!("{:<28} {:>8} {:>12.3}\n", "total", "", total as f64 / 1e6);
        match peaks {
            Some(p) => s += &format!("roof: of {:.2} GFLOP/s and {:.2} GB/s (the cached roofline)\n", p.gflops, p.gbps),
            None => s += "roof: no cached roofline for this device (run `dimer info --bench` once)\n",
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exit_print_skips_a_table_already_shown_and_reports_the_roof() {
        let mut p = Profiler::default();
        assert!(!p.unreported(), "empty");
        p.add(Shader::Axpy, 2_000_000, 4_000_000, 1_000_000);
        assert!(p.unreported());
        let t = p.take_report(Some(Peaks { gflops: 4.0, gbps: 1.0 }));
        assert!(!p.unreported(), "shown");
        // 4e6 flop in 2 ms = 2 GFLOP/s of 4 (50%), 1e6 bytes = 0.5 GB/s of 1 (50%).
        assert!(t.contains("2.00") && t.contains("0.50") && t.contains("50.0%"), "{t}");
        p.add(Shader::Axpy, 1, 0, 0);
        assert!(p.unreported(), "a new row after the table");
        assert!(p.report(None).contains("no cached roofline"));
    }
}
