//! The texture-quality table (`eval::texture_quality`): for every mesh with a base-colour
//! texture under MESH_DIR (default ../shared/data/meshes), the GT re-meshed by its SDF and DMC,
//! coloured by (a) our atlas with a baked texture and (b) vertex colours, each from the GT
//! colour at the closest GT surface point, rendered from the 8 eval views (albedo) and scored
//! against the GT's renders. Writes OUT/texture_quality.csv and OUT/NAME_view0.png (GT | baked |
//! vertex), prints the table.
//!
//! `cargo bench --bench texture_quality -- OUT [MESH_DIR]` (or `tools/texture_quality.sh`);
//! `DIMER_TQ_GRID`, `DIMER_TQ_TEXTURE`, `DIMER_TQ_RES` override the grid (128), the texture
//! side (1024) and the view side (512); `DIMER_TQ_LPIPS=0` skips LPIPS (slow on lavapipe).

use dimer::eval::lpips::{Backbone, Lpips};
use dimer::eval::texture_quality::{measure, QualityOptions, Scores};
use dimer::io::image::{save_png, Image, PngDepth};
use dimer::mesh::Mesh;
use dimer::{Context, ContextOptions};
use std::path::{Path, PathBuf};

/// The first mesh file in `dir` (.glb, .gltf, .obj), by name.
fn mesh_file(dir: &Path) -> Option<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).ok()?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    files.sort();
    files.into_iter().find(|p| {
        let e = p.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
        matches!(e.as_str(), "glb" | "gltf" | "obj")
    })
}

fn env_u32(key: &str, default: u32) -> u32 {
    std::env::var(key).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn lpips_cell(s: &Scores) -> String {
    s.lpips.map_or("n/a".into(), |l| format!("{l:.4}"))
}

fn side_by_side(views: &[Image; 3]) -> Image {
    let (w, h) = (views[0].width, views[0].height);
    let mut data = vec![0f32; 3 * w * 3 * h];
    for (k, v) in views.iter().enumerate() {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    data[(y * 3 * w + k * w + x) * 3 + c] = v.data[(y * w + x) * 3 + c];
                }
            }
        }
    }
    Image::new(3 * w, h, 3, data).expect("sizes agree")
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let out = PathBuf::from(args.first().ok_or("usage: texture_quality OUT [MESH_DIR]")?);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let meshes = args.get(1).map(PathBuf::from).unwrap_or_else(|| root.join("../shared/data/meshes"));
    std::fs::create_dir_all(&out)?;
    let o = QualityOptions {
        grid: env_u32("DIMER_TQ_GRID", 128),
        texture_res: env_u32("DIMER_TQ_TEXTURE", 1024),
        render_res: env_u32("DIMER_TQ_RES", 512),
        ..Default::default()
    };
    let ctx = Context::with_options(ContextOptions::default())?;
    // LPIPS costs about 11 s per 256² view pair on lavapipe: DIMER_TQ_LPIPS=0 leaves it out.
    let lpips = match Lpips::load(&ctx, Backbone::Alex) {
        _ if std::env::var("DIMER_TQ_LPIPS").is_ok_and(|v| v == "0") => None,
        Ok(l) => Some(l),
        Err(e) => {
            eprintln!("LPIPS unavailable ({e}): its columns are n/a");
            None
        }
    };
    println!(
        "texture quality: {}³ DMC grid, {}² baked texture, 8 eval views at {}² (ss {}), albedo pass; {} on {}",
        o.grid,
        o.texture_res,
        o.render_res,
        o.ss,
        meshes.display(),
        ctx.info().name
    );
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&meshes)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    dirs.sort();
    let mut csv = String::from(
        "mesh,triangles,charts,baked_psnr,baked_ssim,baked_lpips,vertex_psnr,vertex_ssim,vertex_lpips,seconds\n",
    );
    let header = format!(
        "{:<20} {:>8} {:>7} | {:>7} {:>6} {:>6} | {:>7} {:>6} {:>6}",
        "mesh", "tris", "charts", "PSNR", "SSIM", "LPIPS", "PSNR", "SSIM", "LPIPS"
    );
    println!("{:<38} | {:^22} | {:^22}\n{header}", "", "baked texture", "vertex colours");
    for d in dirs.iter().filter(|d| d.is_dir()) {
        let name = d.file_name().unwrap_or_default().to_string_lossy().into_owned();
        let Some(file) = mesh_file(d) else { continue };
        let (mut gt, _) = match Mesh::load_with(&file, &Default::default()) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("{name}: skipped: {e}");
                continue;
            }
        };
        if !gt.materials.iter().any(|m| m.base_color_texture.is_some()) {
            continue;
        }
        gt.normalize();
        gt.to_triplane_frame();
        let t = std::time::Instant::now();
        let q = match measure(&ctx, &gt, &o, lpips.as_ref()) {
            Ok(q) => q,
            Err(e) => {
                eprintln!("{name}: failed: {e}");
                continue;
            }
        };
        let secs = t.elapsed().as_secs_f64();
        let steps: Vec<String> = q.seconds.iter().map(|(k, v)| format!("{k} {v:.1}")).collect();
        eprintln!("{name}: {secs:.1} s ({})", steps.join(", "));
        save_png(out.join(format!("{name}_view0.png")), &side_by_side(&q.first_views), PngDepth::Eight)?;
        let (b, v) = (&q.baked, &q.vertex);
        let (lb, lv) = (lpips_cell(b), lpips_cell(v));
        println!(
            "{name:<20} {:>8} {:>7} | {:>7.2} {:>6.4} {lb:>6} | {:>7.2} {:>6.4} {lv:>6}",
            q.triangles, q.charts, b.psnr, b.ssim, v.psnr, v.ssim
        );
        csv += &format!(
            "{name},{},{},{:.4},{:.5},{lb},{:.4},{:.5},{lv},{secs:.1}\n",
            q.triangles, q.charts, b.psnr, b.ssim, v.psnr, v.ssim
        );
        dimer::io::write_file(out.join("texture_quality.csv"), csv.as_bytes())?;
    }
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        return Err(format!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n")).into());
    }
    println!("wrote {}", out.join("texture_quality.csv").display());
    Ok(())
}
