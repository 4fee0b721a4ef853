//! `dimer info`: devices, the chosen one, and the capabilities that matter to dimer.

use crate::gpu::{list_devices, Context, ContextOptions};
use crate::roofline;

#[derive(clap::Args)]
pub struct Args {
    /// Also measure this device's roofline (FMA throughput, bandwidth by load width, access
    /// rates, dispatch overhead; seconds on lavapipe) and cache it for the DIMER_PROFILE table.
    #[arg(long)]
    bench: bool,
}

pub fn run(opts: ContextOptions, args: Args) -> anyhow::Result<()> {
    let devices = list_devices()?;
    println!("Vulkan devices:");
    for d in &devices {
        println!("  [{}] {} ({}, Vulkan {})", d.index, d.name, d.kind, d.api_version);
    }
    let ctx = Context::with_options(opts)?;
    let i = ctx.info();
    let c = ctx.caps();
    println!("chosen: [{}] {} ({})", i.index, i.name, i.kind);
    println!("  driver:                  {}", c.driver);
    println!("  subgroup size:           {}", c.subgroup_size);
    println!("  shared memory:           {} bytes", c.max_shared_memory);
    println!("  work-group invocations:  {}", c.max_workgroup_invocations);
    println!(
        "  max storage range:       {} bytes (dimer binds by device address: not a tensor limit)",
        c.max_storage_buffer_range
    );
    println!("  max allocation:          {} bytes", c.max_allocation_size);
    println!("  push constants:          {} bytes", c.max_push_constants);
    println!("  f16 arithmetic+storage:  {}", yes(c.shader_float16 && c.storage_16bit));
    println!("  f32 atomic add:          {}", yes(c.atomic_float_add));
    println!("  i64 atomics:             {}", yes(c.int64_atomics));
    println!("  cooperative matrix:      {}", yes(c.cooperative_matrix));
    println!("  unified memory:          {}", yes(c.unified_memory));
    if c.uniform_slots > 0 {
        println!("  uniform windows:         {} of {} bytes (push descriptors)", c.uniform_slots, c.max_uniform_range);
    } else {
        println!("  uniform windows:         no (VK_KHR_push_descriptor or 15 uniform buffers per stage missing, or DIMER_DISABLE_UNIFORM)");
    }
    println!("  timestamps:              {} ({} ns/tick)", yes(c.timestamps), c.timestamp_period_ns);
    for (k, (size, local)) in c.heaps.iter().enumerate() {
        println!(
            "  heap {k}:                  {:.2} GiB{}",
            *size as f64 / (1u64 << 30) as f64,
            if *local { " device-local" } else { "" }
        );
    }
    smoke(&ctx)?;
    if args.bench {
        let bar = indicatif::ProgressBar::new_spinner();
        let r = roofline::measure(&ctx, |pass| bar.set_message(format!("roofline: {pass}")))?;
        bar.finish_and_clear();
        print!("{}", r.report());
        if let Some(path) = r.save()? {
            println!("  cached in {} (the DIMER_PROFILE=1 table reads it)", path.display());
        }
    }
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        anyhow::bail!("{} validation message(s) during the smoke test", msgs.len());
    }
    Ok(())
}

/// Runs one kernel and checks it on the CPU, so `info` also proves the device executes work.
fn smoke(ctx: &Context) -> anyhow::Result<()> {
    let x: Vec<f32> = (0..4099).map(|i| (i as f32 - 2049.0) * 0.25).collect();
    let t = crate::Tensor::from_f32(ctx, &x, x.len())?;
    let y = crate::ops::unary::relu(&t)?.to_vec_f32()?;
    let bad = x.iter().zip(&y).filter(|(a, b)| a.max(0.0) != **b).count();
    if bad > 0 {
        anyhow::bail!("smoke test: relu on {} elements gave {bad} wrong values", x.len());
    }
    println!("  smoke test:              ok (relu on {} elements matches the CPU)", x.len());
    Ok(())
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}
