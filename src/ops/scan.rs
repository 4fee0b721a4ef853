//! `glsl/scan.comp`: in-place exclusive prefix sum of u32 on the GPU, with the total (and
//! optionally the length) kept on the device, so a count that sizes later work never has to be
//! read back. Extraction's compaction uses it; so will the rasterizer's binning and the trainer's
//! compaction.

use crate::gpu::{grid_1d, push_block, Args, Buffer, Shader};
use crate::{Context, Result};

const WG: u32 = 256;

push_block! {
    /// Mirrors `Push` in glsl/scan.comp (checked at launch).
    struct ScanPush { data: u64, sums: u64, total: u64, n: u32, slot: u32, write_total: u32, len_slot: u32 }
}

const SCAN_BLOCK: u64 = WG as u64 * 16;

/// In-place exclusive prefix sum of `n` u32 in `data`; the total goes to `total[slot]`. With
/// `len_slot = Some(k)` only the first min(n, total[k]) elements take part (k ≠ slot).
pub fn scan(ctx: &Context, data: &Buffer, n: u64, total: &Buffer, slot: u32, len_slot: Option<u32>) -> Result<()> {
    let blocks = n.div_ceil(SCAN_BLOCK).max(1);
    let sums = ctx.alloc(blocks * 4, "scan sums")?;
    let sizes = ScanPush {
        n: n as u32,
        slot,
        write_total: (blocks == 1) as u32,
        len_slot: len_slot.map_or(0, |k| k + 1),
        ..Default::default()
    };
    let groups = grid_1d(blocks * WG as u64, WG);
    let mut a = Args::new();
    let p = ScanPush { data: a.write(data), sums: a.write(&sums), total: a.write(total), ..sizes };
    ctx.launch(Shader::ScanBlock, &p, a.spec(&[WG]), groups)?;
    if blocks > 1 {
        scan(ctx, &sums, blocks, total, slot, None)?;
        let mut a = Args::new();
        let p = ScanPush { data: a.write(data), sums: a.read(&sums), total: a.read(total), ..sizes };
        ctx.launch(Shader::ScanAdd, &p, a.spec(&[WG]), groups)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ContextOptions, Tensor};

    /// The GPU exclusive scan against a CPU prefix sum, at sizes around its 4096-element blocks
    /// and odd tails (the 64-bit pair path), with the length given on the host and on the GPU.
    #[test]
    fn scan_matches_cpu_prefix_sum() {
        let ctx = Context::with_options(ContextOptions { validate: true, ..Default::default() }).unwrap();
        let mut rng = crate::seeded::SplitMix64::new(7);
        let mut next = || (rng.next_u64() % 7) as u32;
        for &n in &[1usize, 2, 7, 4095, 4096, 4097, 8193, 70_001, 1_048_579] {
            for gpu_len in [None, Some(n - n / 3), Some(0)] {
                let data: Vec<u32> = (0..n).map(|_| next()).collect();
                let buf = Tensor::from_u32(&ctx, &data, [n]).unwrap();
                let len = gpu_len.unwrap_or(n);
                let total = Tensor::from_u32(&ctx, &[len as u32, 0xDEAD, 0, 0], [4]).unwrap();
                scan(&ctx, buf.buffer(), n as u64, total.buffer(), 1, gpu_len.map(|_| 0)).unwrap();
                let got = buf.to_vec_u32().unwrap();
                let mut acc = 0u32;
                for i in 0..n {
                    let want = if i < len { acc } else { data[i] };
                    assert_eq!(got[i], want, "n {n}, length {len}: element {i}");
                    if i < len {
                        acc += data[i];
                    }
                }
                assert_eq!(total.to_vec_u32().unwrap()[1], acc, "n {n}, length {len}: total");
            }
        }
        assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
    }
}
