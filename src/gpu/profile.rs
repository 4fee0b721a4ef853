//! Per-kernel timestamp totals behind `DIMER_PROFILE=1`.

use super::Shader;
use std::collections::BTreeMap;

#[derive(Default)]
pub(crate) struct Profiler {
    rows: BTreeMap<Shader, (u64, u64, u64)>, // calls, total ns, flops
}

impl Profiler {
    pub(crate) fn add(&mut self, s: Shader, ns: u64, flops: u64) {
        let e = self.rows.entry(s).or_default();
        e.0 += 1;
        e.1 += ns;
        e.2 += flops;
    }

    pub(crate) fn clear(&mut self) {
        self.rows.clear();
    }

    pub(crate) fn has_rows(&self) -> bool {
        !self.rows.is_empty()
    }

    pub(crate) fn report(&self) -> String {
        let mut rows: Vec<_> = self.rows.iter().collect();
        rows.sort_by_key(|r| std::cmp::Reverse(r.1 .1));
        let total: u64 = rows.iter().map(|r| r.1 .1).sum();
        let mut s = format!("{:<28} {:>8} {:>12} {:>7} {:>10}\n", "kernel", "calls", "total ms", "%", "GFLOP/s");
        for (k, (calls, ns, flops)) in rows {
            let gf = if *flops > 0 && *ns > 0 { format!("{:.2}", *flops as f64 / *ns as f64) } else { "-".into() };
            s += &format!(
                "{:<28} {:>8} {:>12.3} {:>6.1}% {:>10}\n",
                k.name(),
                calls,
                *ns as f64 / 1e6,
                100.0 * *ns as f64 / total.max(1) as f64,
                gf
            );
        }
        s += &format!("{:<28} {:>8} {:>12.3}\n", "total", "", total as f64 / 1e6);
        s
    }
}
