//! `dimer batch` and its library: the input readers against our own GT renders tiled into
//! zero123++ / Kiss3DGen grids, manifests, shards, the end-to-end batch (formats, glTF
//! validation, reports, resume), `feedforward+fit` and its start grid, and the kill -9 test.

mod common;

use common::{dimer, tmp_dir};
use dimer::batch::inputs::{Background, MaskSource, NormalSpace};
use dimer::batch::jobs::check_id;
use dimer::batch::{discover, read_item, InputOptions, ItemSource, Shard};
use dimer::io::image::{load, load_exr, save_exr, save_png, Image, PngDepth};
use dimer::io::views::read_cameras;
use dimer::render::camera::{render_to_triplane, ViewSet};
use glam::Vec3;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// Renders of the shipped spot mesh at 64²: zero123pp and demo4 view sets (`--frame fit`, as the
/// generators show the whole object), rendered once per test binary.
struct Fixture {
    z123: PathBuf,
    demo4: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tmp_dir("batch-fixture");
        let mesh = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/spot/spot.obj");
        for (set, out) in [("zero123pp", "z123"), ("demo4", "demo4")] {
            let o = dimer()
                .args(["--validate", "render"])
                .arg(&mesh)
                .args(["--views", set, "--res", "64", "--frame", "fit", "--out"])
                .arg(dir.join(out))
                .output()
                .unwrap();
            assert!(o.status.success(), "dimer render: {}", String::from_utf8_lossy(&o.stderr));
        }
        Fixture { z123: dir.join("z123"), demo4: dir.join("demo4") }
    })
}

fn view_png(dir: &Path, i: usize, pass: &str) -> Image {
    load(dir.join(format!("view_{i:02}_{pass}.png"))).unwrap()
}

/// Tiles images (all t², same channels) into `cols` columns, row-major.
fn tile(images: &[Image], cols: usize) -> Image {
    let (t, c) = (images[0].width, images[0].channels);
    let rows = images.len().div_ceil(cols);
    let w = cols * t;
    let mut data = vec![0f32; w * rows * t * c];
    for (k, im) in images.iter().enumerate() {
        let (x0, y0) = ((k % cols) * t, (k / cols) * t);
        for y in 0..t {
            for x in 0..t {
                for ch in 0..c {
                    data[((y0 + y) * w + x0 + x) * c + ch] = im.data[(y * t + x) * c + ch];
                }
            }
        }
    }
    Image::new(w, rows * t, c, data).unwrap()
}

/// A white-background render moved onto background `bg` with its mask: c − (1 − m)(1 − bg).
fn on_background(img: &Image, mask: &Image, bg: f32) -> Image {
    let mut out = img.clone();
    for (i, px) in out.data.chunks_exact_mut(3).enumerate() {
        let m = mask.data[i * mask.channels];
        for v in px {
            *v -= (1.0 - m) * (1.0 - bg);
        }
    }
    out
}

/// RGBA with straight alpha = the mask: the colour un-composited from white.
fn with_alpha(img: &Image, mask: &Image) -> Image {
    let n = img.width * img.height;
    let mut data = Vec::with_capacity(n * 4);
    for i in 0..n {
        let m = mask.data[i * mask.channels];
        for c in 0..3 {
            let v = img.data[i * 3 + c];
            data.push(if m > 1e-3 { ((v - (1.0 - m)) / m).clamp(0.0, 1.0) } else { 0.0 });
        }
        data.push(m);
    }
    Image::new(img.width, img.height, 4, data).unwrap()
}

fn save(img: &Image, path: &Path) -> PathBuf {
    save_png(path, img, PngDepth::Eight).unwrap();
    path.to_path_buf()
}

/// The GT of a rendered view: triplane-frame normals and the mask (from its EXR).
fn gt(dir: &Path, i: usize) -> (Vec<Vec3>, Vec<f32>) {
    let (img, names) = load_exr(dir.join(format!("view_{i:02}.exr"))).unwrap();
    let ch = |n: &str| names.iter().position(|x| x == n).unwrap();
    let (m, x, y, z) = (ch("mask"), ch("normal_world.X"), ch("normal_world.Y"), ch("normal_world.Z"));
    let c = img.channels;
    let n = img.width * img.height;
    let px = |i: usize, k: usize| img.data[i * c + k];
    let normals =
        (0..n).map(|i| render_to_triplane(Vec3::new(px(i, x), px(i, y), px(i, z))).normalize_or_zero()).collect();
    (normals, (0..n).map(|i| px(i, m)).collect())
}

/// Checks a decoded item against the GT renders in `dir`: cameras as cameras.json says, mask
/// IoU, mean angular error of the normals on the interior.
fn check_against_gt(d: &dimer::batch::Decoded, dir: &Path, what: &str) {
    let cams = read_cameras(dir.join("cameras.json")).unwrap();
    assert_eq!(d.views.views.len(), cams.len(), "{what}");
    for (k, (v, c)) in d.views.views.iter().zip(&cams).enumerate() {
        let e = v.camera.embedding();
        let diff = e.iter().zip(&c.embedding).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "{what} view {k}: camera differs by {diff}");
        let (gn, gm) = gt(dir, k);
        let (mut inter, mut union) = (0f64, 0f64);
        let (mut err, mut count) = (0f64, 0);
        for i in 0..gm.len() {
            // Soft IoU: the GT mask is a coverage (multiples of 1/4 at ss 2), so is ours.
            inter += gm[i].min(v.mask[i]) as f64;
            union += gm[i].max(v.mask[i]) as f64;
            if gm[i] > 0.999 && v.mask[i] > 0.999 {
                let dot = gn[i].dot(Vec3::from_array(v.normals[i])).clamp(-1.0, 1.0);
                err += (dot as f64).acos().to_degrees();
                count += 1;
            }
        }
        let iou = inter / union;
        let mean = err / count as f64;
        eprintln!("{what} view {k}: mask IoU {iou:.4}, normal error {mean:.2}° over {count} px");
        assert!(iou > 0.98, "{what} view {k}: mask IoU {iou}");
        assert!(count > 300 && mean < 2.0, "{what} view {k}: mean normal error {mean}° over {count} px");
    }
}

fn z123_grids(dir: &Path, tag: &str, bg: f32, normal_pass: &str, alpha: bool) -> ItemSource {
    let f = fixture();
    let (mut rgb, mut nrm) = (Vec::new(), Vec::new());
    for i in 0..6 {
        let mask = view_png(&f.z123, i, "mask");
        let (r, n) = (view_png(&f.z123, i, "rgb"), view_png(&f.z123, i, normal_pass));
        if alpha {
            rgb.push(with_alpha(&r, &mask));
            nrm.push(with_alpha(&n, &mask));
        } else {
            rgb.push(on_background(&r, &mask, bg));
            nrm.push(on_background(&n, &mask, bg));
        }
    }
    let (g_rgb, g_n) = (tile(&rgb, 2), tile(&nrm, 2));
    assert_eq!((g_rgb.width, g_rgb.height), (128, 192));
    ItemSource::Zero123pp {
        normals: save(&g_n, &dir.join(format!("{tag}_normals.png"))),
        rgb: Some(save(&g_rgb, &dir.join(format!("{tag}_rgb.png")))),
    }
}

fn kiss3d_bundle(path: &Path) -> ItemSource {
    let f = fixture();
    let mut tiles: Vec<Image> = (0..4).map(|i| view_png(&f.demo4, i, "rgb")).collect();
    tiles.extend((0..4).map(|i| view_png(&f.demo4, i, "normal_local")));
    let b = tile(&tiles, 4);
    assert_eq!((b.width, b.height), (256, 128));
    ItemSource::Kiss3d { bundle: save(&b, path) }
}

#[test]
fn zero123pp_grids_decode_to_the_gt_cameras_normals_and_masks() {
    let f = fixture();
    let dir = tmp_dir("batch-z123");
    // Camera-space (Lotus) normals on white, on grey (detected and given), with alpha; world normals.
    let cases = [
        ("white", 1.0, "normal_local", false, InputOptions::default()),
        ("grey", 0.5, "normal_local", false, InputOptions::default()),
        ("grey-given", 0.5, "normal_local", false, InputOptions { background: Background::Grey, ..Default::default() }),
        ("alpha", 1.0, "normal_local", true, InputOptions { mask: MaskSource::Alpha, ..Default::default() }),
        (
            "world",
            1.0,
            "normal_world",
            false,
            InputOptions { normal_space: Some(NormalSpace::World), ..Default::default() },
        ),
    ];
    for (tag, bg, pass, alpha, opts) in cases {
        let src = z123_grids(&dir, tag, bg, pass, alpha);
        let d = read_item(&src, &opts).unwrap_or_else(|e| panic!("{tag}: {e}"));
        check_against_gt(&d, &f.z123, tag);
        assert!(d.warnings.iter().any(|w| w.contains("64² tiles")), "{tag}: {:?}", d.warnings);
        // RGB comes back over white, whatever the grid's background.
        let rgb = d.rgb.as_ref().unwrap();
        let want = view_png(&f.z123, 0, "rgb");
        let e = rgb[0].data.iter().zip(&want.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(e < 0.02, "{tag}: RGB over white differs by {e}");
    }
    // Reading camera-space normals as world normals is caught by the GT comparison: the check can fail.
    let src = z123_grids(&dir, "wrong", 1.0, "normal_local", false);
    let wrong =
        read_item(&src, &InputOptions { normal_space: Some(NormalSpace::World), ..Default::default() }).unwrap();
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check_against_gt(&wrong, &f.z123, "wrong")));
    assert!(r.is_err(), "camera-space normals read as world normals passed the GT check");
}

#[test]
fn kiss3d_bundles_decode_to_the_demo_cameras() {
    let f = fixture();
    let dir = tmp_dir("batch-kiss3d");
    let src = kiss3d_bundle(&dir.join("bundle.png"));
    let d = read_item(&src, &InputOptions::default()).unwrap();
    check_against_gt(&d, &f.demo4, "kiss3d");
    let want: Vec<[f32; 16]> = ViewSet::Demo4.cameras().iter().map(|c| c.embedding()).collect();
    assert_eq!(d.views.views.iter().map(|v| v.camera.embedding()).collect::<Vec<_>>(), want);
    assert_eq!(d.rgb.as_ref().unwrap().len(), 4);
}

#[test]
fn a_views_folder_reads_and_bad_inputs_name_the_file() {
    let f = fixture();
    let dir = tmp_dir("batch-bad");
    let d = read_item(&ItemSource::Views { dir: f.z123.clone() }, &InputOptions::default()).unwrap();
    assert_eq!((d.views.views.len(), d.views.res), (6, 64));
    assert!(d.views.has_depth() && d.rgb.is_some());
    let err = |src: &ItemSource| read_item(src, &InputOptions::default()).err().expect("must fail").to_string();
    // Mis-sized grids.
    let sq = save(&Image::new(100, 100, 3, vec![1.0; 30000]).unwrap(), &dir.join("square.png"));
    let e = err(&ItemSource::Zero123pp { normals: sq.clone(), rgb: None });
    assert!(e.contains("square.png") && e.contains("not a grid of 2×3"), "{e}");
    let e = err(&ItemSource::Kiss3d { bundle: sq });
    assert!(e.contains("square.png") && e.contains("4×2"), "{e}");
    // RGB and normal grids of different sizes.
    let good = z123_grids(&dir, "good", 1.0, "normal_local", false);
    let ItemSource::Zero123pp { normals, .. } = &good else { unreachable!() };
    let small = save(&Image::new(64, 96, 3, vec![1.0; 64 * 96 * 3]).unwrap(), &dir.join("small_rgb.png"));
    let e = err(&ItemSource::Zero123pp { normals: normals.clone(), rgb: Some(small) });
    assert!(e.contains("small_rgb.png") && e.contains("64×96"), "{e}");
    // Truncated and corrupt files.
    let bytes = std::fs::read(normals).unwrap();
    let cut = dir.join("truncated.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&ItemSource::Zero123pp { normals: cut, rgb: None });
    assert!(e.contains("truncated.png") && e.contains("cannot decode"), "{e}");
    let junk = dir.join("junk.png");
    std::fs::write(&junk, b"\x89PNG\r\n\x1a\n garbage").unwrap();
    assert!(err(&ItemSource::Kiss3d { bundle: junk }).contains("junk.png"));
    // A background that is neither white nor grey, and an empty image.
    let black = save(&Image::new(128, 192, 3, vec![0.0; 128 * 192 * 3]).unwrap(), &dir.join("black.png"));
    let e = err(&ItemSource::Zero123pp { normals: black.clone(), rgb: None });
    assert!(e.contains("black.png") && e.contains("neither white nor grey"), "{e}");
    let white = save(&Image::new(128, 192, 3, vec![1.0; 128 * 192 * 3]).unwrap(), &dir.join("white.png"));
    let e = err(&ItemSource::Zero123pp { normals: white, rgb: None });
    assert!(e.contains("white.png") && e.contains("mask is empty"), "{e}");
    // A NaN in a views folder's EXR.
    let v = nan_views(&dir.join("nan"));
    let e = err(&ItemSource::Views { dir: v });
    assert!(e.contains("view_02.exr") && e.contains("non-finite"), "{e}");
    let e = err(&ItemSource::Views { dir: dir.join("absent") });
    assert!(e.contains("absent") && e.contains("not a folder"), "{e}");
}

/// A copy of the zero123pp views folder whose view_02.exr has a NaN in the mask.
fn nan_views(to: &Path) -> PathBuf {
    let f = fixture();
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(&f.z123).unwrap().flatten() {
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
    let p = to.join("view_02.exr");
    let (mut img, names) = load_exr(&p).unwrap();
    let m = names.iter().position(|n| n == "mask").unwrap();
    let c = img.channels;
    img.data[(32 * 64 + 32) * c + m] = f32::NAN;
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    save_exr(&p, &img, &refs).unwrap();
    to.to_path_buf()
}

#[test]
fn manifests_and_folders_list_items_and_errors_name_the_line() {
    let f = fixture();
    let dir = tmp_dir("batch-manifest");
    std::fs::create_dir_all(dir.join("z/normals-only")).unwrap();
    std::fs::write(dir.join("z/normals-only/normals.png"), b"x").unwrap();
    let jsonl = dir.join("m.jsonl");
    let views = f.z123.display().to_string();
    std::fs::write(
        &jsonl,
        format!(
            "# a comment\n\
             {{\"id\": \"v1\", \"inputs\": \"{views}\"}}\n\n\
             {{\"id\": \"z1\", \"kind\": \"zero123++\", \"inputs\": {{\"rgb\": \"a.png\", \"normals\": \"b.png\"}}, \"overrides\": {{\"normal_space\": \"world\", \"background\": \"grey\"}}}}\n\
             {{\"id\": \"k1\", \"kind\": \"kiss3d\", \"inputs\": \"k.png\"}}\n\
             {{\"id\": \"z2\", \"inputs\": \"z/normals-only\"}}\n"
        ),
    )
    .unwrap();
    let items = discover(&jsonl).unwrap();
    assert_eq!(items.iter().map(|i| i.id.as_str()).collect::<Vec<_>>(), ["v1", "z1", "k1", "z2"]);
    assert_eq!(items[0].source, ItemSource::Views { dir: f.z123.clone() });
    assert_eq!(items[1].source, ItemSource::Zero123pp { normals: dir.join("b.png"), rgb: Some(dir.join("a.png")) });
    assert_eq!(items[1].options.normal_space, Some(NormalSpace::World));
    assert_eq!(items[1].options.background, Background::Grey);
    assert_eq!(items[2].source, ItemSource::Kiss3d { bundle: dir.join("k.png") });
    assert_eq!(items[3].source, ItemSource::Zero123pp { normals: dir.join("z/normals-only/normals.png"), rgb: None });
    let csv = dir.join("m.csv");
    std::fs::write(
        &csv,
        format!("id,kind,inputs,overrides\nv1,,{views},\nz1,zero123pp,rgb=a.png;normals=b.png,normal_space=world;mask=alpha\nk1,kiss3d,k.png,\n"),
    )
    .unwrap();
    let c = discover(&csv).unwrap();
    assert_eq!(c.len(), 3);
    assert_eq!(
        c[..2].iter().map(|i| &i.source).collect::<Vec<_>>(),
        items[..2].iter().map(|i| &i.source).collect::<Vec<_>>()
    );
    assert_eq!(c[1].options.mask, MaskSource::Alpha);
    // A folder of items: sub-folders by name, hidden ones skipped.
    let folder = dir.join("folder");
    std::fs::create_dir_all(folder.join(".hidden")).unwrap();
    std::fs::create_dir_all(folder.join("b-kiss")).unwrap();
    std::fs::write(folder.join("b-kiss/bundle.png"), b"x").unwrap();
    std::fs::create_dir_all(folder.join("a-views")).unwrap();
    std::fs::copy(f.z123.join("cameras.json"), folder.join("a-views/cameras.json")).unwrap();
    let fo = discover(&folder).unwrap();
    assert_eq!(fo.iter().map(|i| i.id.as_str()).collect::<Vec<_>>(), ["a-views", "b-kiss"]);
    assert!(matches!(fo[1].source, ItemSource::Kiss3d { .. }));
    // Errors: file and line.
    for (text, want) in [
        ("{\"id\": \"a\", \"inputs\": \"x\"}\n{\"id\": \"a\", \"kind\": \"kiss3d\", \"inputs\": \"x\"}\n", "line 1: "),
        ("{\"id\": \"a\", \"kind\": \"kiss3d\", \"inputs\": \"x\"}\n{\"id\": \"a\", \"kind\": \"kiss3d\", \"inputs\": \"y\"}\n", "used by items 1 and 2"),
        ("{\"id\": \"../up\", \"kind\": \"kiss3d\", \"inputs\": \"x\"}\n", "line 1: id `../up`"),
        ("\n{\"id\": \"a\", \"kind\": \"nerf\", \"inputs\": \"x\"}\n", "line 2: kind `nerf`"),
        ("{\"id\": \"a\", \"kind\": \"kiss3d\", \"inputs\": \"x\", \"overrides\": {\"colour\": 1}}\n", "line 1: unknown field `colour`"),
        ("{\"id\": \"a\", \"inputs\": {\"rgb\": \"x\"}}\n", "line 1: inputs need"),
        ("{nope\n", "line 1: "),
    ] {
        std::fs::write(&jsonl, text).unwrap();
        let e = discover(&jsonl).expect_err(text).to_string();
        assert!(e.contains("m.jsonl") && e.contains(want), "{text}: {e}");
    }
    std::fs::write(&csv, "id,path\na,b\n").unwrap();
    assert!(discover(&csv).unwrap_err().to_string().contains("needs `id` and `inputs`"));
    std::fs::write(&csv, "id,inputs,kind\na,b\n").unwrap();
    assert!(discover(&csv).unwrap_err().to_string().contains("line 2: 2 fields"));
    assert!(discover(&dir.join("m.txt")).is_err());
    assert!(
        check_id("ok-1.x_y").is_ok() && check_id(".x").is_err() && check_id("a/b").is_err() && check_id("").is_err()
    );
}

#[test]
fn shards_partition_the_items_deterministically_and_default_from_the_scheduler() {
    let ids: Vec<String> = (0..200).map(|i| format!("item-{i}")).collect();
    for n in [1u32, 2, 3, 7] {
        let mut owner = vec![None; ids.len()];
        for i in 0..n {
            let s = Shard::parse(&format!("{i}/{n}")).unwrap();
            for (k, id) in ids.iter().enumerate() {
                if s.contains(id) {
                    assert!(owner[k].is_none(), "{id} in two shards of {n}");
                    owner[k] = Some(i);
                }
            }
        }
        assert!(owner.iter().all(Option::is_some), "every item in some shard of {n}");
        for i in 0..n {
            let c = owner.iter().filter(|o| **o == Some(i)).count();
            assert!(c as f64 > 0.5 * 200.0 / n as f64, "shard {i}/{n} has only {c} of 200");
        }
    }
    // Membership depends on the id only (not on the other items or their order).
    assert_eq!(Shard::parse("1/3").unwrap().contains("item-5"), Shard { index: 1, count: 3 }.contains("item-5"));
    for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
        assert!(Shard::parse(bad).is_err(), "{bad}");
    }
    fn env<'a>(pairs: &'a [(&'static str, &'static str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k: &str| pairs.iter().find(|(a, _)| *a == k).map(|(_, v)| v.to_string())
    }
    assert_eq!(Shard::from_env(env(&[])).unwrap(), None);
    let slurm = [("SLURM_ARRAY_TASK_ID", "2"), ("SLURM_ARRAY_TASK_COUNT", "4")];
    assert_eq!(Shard::from_env(env(&slurm)).unwrap(), Some(Shard { index: 2, count: 4 }));
    let slurm1 = [("SLURM_ARRAY_TASK_ID", "4"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_MIN", "1")];
    assert_eq!(Shard::from_env(env(&slurm1)).unwrap(), Some(Shard { index: 3, count: 4 }));
    let k8s = [("JOB_COMPLETION_INDEX", "0"), ("DIMER_SHARD_COUNT", "5")];
    assert_eq!(Shard::from_env(env(&k8s)).unwrap(), Some(Shard { index: 0, count: 5 }));
    assert!(Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "0")])).unwrap_err().contains("DIMER_SHARD_COUNT"));
    assert!(Shard::from_env(env(&[("SLURM_ARRAY_TASK_ID", "5"), ("SLURM_ARRAY_TASK_COUNT", "4")])).is_err());
    assert!(Shard::from_env(env(&[("SLURM_ARRAY_TASK_ID", "x"), ("SLURM_ARRAY_TASK_COUNT", "4")])).is_err());
}

// ---------------------------------------------------------------------------------------------
// End to end

const FAST: [&str; 6] = ["--stages", "16:5:32", "--eik-points", "2000", "--preview-tile", "32"];

fn batch(args: &[&str], manifest: &Path, out: &Path) -> (String, String) {
    let o = dimer().args(["--validate", "batch"]).arg(manifest).arg("--out").arg(out).args(args).output().unwrap();
    let (so, se) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(o.status.success(), "dimer batch failed:\n{so}\n{se}");
    assert!(!se.contains("[vulkan"), "validation messages:\n{se}");
    (so, se)
}

/// (computed, finished earlier, failed) from the last line of a batch run.
fn counts(stdout: &str) -> (usize, usize, usize) {
    let line = stdout.lines().find(|l| l.contains(" computed, ")).unwrap_or_else(|| panic!("{stdout}"));
    let num = |key: &str| -> usize {
        let i = line.find(key).unwrap_or_else(|| panic!("{line}"));
        line[..i].trim_end().rsplit([' ', ',']).next().unwrap().parse().unwrap()
    };
    (num(" computed"), num(" finished earlier"), num(" failed"))
}

fn report(out: &Path, id: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("items").join(id).join("report.json")).unwrap()).unwrap()
}

fn validate_glbs(files: &[PathBuf]) {
    if Command::new("node").arg("--version").output().is_err() {
        eprintln!("skipping glTF validation: node is absent (tools/setup.sh)");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(
        root.join("tools/node/node_modules/gltf-validator").is_dir(),
        "gltf-validator is not installed: run tools/setup.sh"
    );
    let o = Command::new("node").arg(root.join("tools/validate_gltf.mjs")).args(files).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let reports: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(reports.len(), files.len(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    for (f, r) in files.iter().zip(&reports) {
        let i = &r["issues"];
        assert_eq!(i["numErrors"].as_u64(), Some(0), "{}: {}", f.display(), i["messages"]);
        assert_eq!(i["numWarnings"].as_u64(), Some(0), "{}: {}", f.display(), i["messages"]);
    }
}

#[test]
fn a_batch_of_three_kinds_writes_valid_assets_and_a_rerun_skips_them() {
    let f = fixture();
    let dir = tmp_dir("batch-e2e");
    z123_grids(&dir, "g", 0.5, "normal_local", false);
    kiss3d_bundle(&dir.join("k.png"));
    let manifest = dir.join("m.jsonl");
    let write_manifest = |bg: &str| {
        std::fs::write(
            &manifest,
            format!(
                "{{\"id\": \"views\", \"inputs\": \"{}\"}}\n\
                 {{\"id\": \"grid\", \"inputs\": {{\"rgb\": \"g_rgb.png\", \"normals\": \"g_normals.png\"}}, \"overrides\": {{\"background\": \"{bg}\"}}}}\n\
                 {{\"id\": \"bundle\", \"kind\": \"kiss3d\", \"inputs\": \"k.png\"}}\n",
                f.z123.display()
            ),
        )
        .unwrap()
    };
    write_manifest("grey");
    let out = dir.join("out");
    let mut args = FAST.to_vec();
    args.extend(["--format", "glb,obj,ply"]);
    let (so, _) = batch(&args, &manifest, &out);
    assert_eq!(counts(&so), (3, 0, 0), "{so}");
    let mut glbs = Vec::new();
    for id in ["views", "grid", "bundle"] {
        let d = out.join("items").join(id);
        let r = report(&out, id);
        assert_eq!(r["status"], "ok", "{id}: {r}");
        for f in ["mesh.glb", "mesh.obj", "mesh.mtl", "mesh.ply", "preview.png", "thumb.png", "report.json"] {
            assert!(d.join(f).is_file(), "{id}: no {f}");
            assert!(r["outputs"].as_array().unwrap().iter().any(|o| o == f), "{id}: {f} not listed");
        }
        for stage in ["decode", "fit", "floaters", "preview", "write"] {
            assert!(r["seconds"][stage].as_f64().is_some(), "{id}: no time for {stage}: {r}");
        }
        let m = dimer::mesh::Mesh::load(d.join("mesh.glb")).unwrap();
        assert_eq!(m.triangles.len() as u64, r["triangles"].as_u64().unwrap());
        assert_eq!(dimer::mesh::Mesh::load(d.join("mesh.ply")).unwrap().triangles.len(), m.triangles.len());
        // Y-up: spot stands on its legs, taller than deep along Y; the object fits ±1.05.
        let (lo, hi) = m.bounds().unwrap();
        assert!(lo.iter().chain(&hi).all(|v| v.abs() <= 1.06), "{id}: bounds {lo:?} {hi:?}");
        let p = load(d.join("preview.png")).unwrap();
        assert!(p.width > 3 * 32 && p.height > 3 * 32);
        glbs.push(d.join("mesh.glb"));
    }
    validate_glbs(&glbs);
    let summary = std::fs::read_to_string(out.join("summary.jsonl")).unwrap();
    assert_eq!(summary.lines().count(), 3);
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert!(csv.starts_with("id,status,kind,") && csv.lines().count() == 4, "{csv}");
    assert!(out.join("contact_sheet.png").is_file());
    // A rerun skips everything (reports unchanged); --resume says the same.
    let before: Vec<String> = ["views", "grid", "bundle"].iter().map(|id| report(&out, id).to_string()).collect();
    let (so, _) = batch(&args, &manifest, &out);
    assert_eq!(counts(&so), (0, 3, 0), "{so}");
    let mut resume = args.clone();
    resume.push("--resume");
    assert_eq!(counts(&batch(&resume, &manifest, &out).0), (0, 3, 0));
    let after: Vec<String> = ["views", "grid", "bundle"].iter().map(|id| report(&out, id).to_string()).collect();
    assert_eq!(before, after);
    // Changing one item's overrides redoes that item only; other options redo all of them.
    write_manifest("auto");
    assert_eq!(counts(&batch(&args, &manifest, &out).0), (1, 2, 0));
    let mut other = args.clone();
    other.extend(["--min-component", "0.1"]);
    assert_eq!(counts(&batch(&other, &manifest, &out).0), (3, 0, 0));
    let o =
        dimer().args(["batch"]).arg(&manifest).arg("--out").arg(dir.join("fresh")).arg("--resume").output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("no earlier batch"));
}

/// A one-item manifest (the fixture's zero123++ grid as `spot`) in `dir`.
fn spot_manifest(dir: &Path, f: &Fixture) -> PathBuf {
    let manifest = dir.join("m.csv");
    std::fs::write(&manifest, format!("id,inputs\nspot,{}\n", f.z123.display())).unwrap();
    manifest
}

/// `dimer batch MANIFEST --mode MODE` without --weights: the shipped model (or `DIMER_MODEL`).
fn without_weights(manifest: &Path, out: &Path, mode: &str, model: Option<&Path>) -> std::process::Output {
    let mut c = dimer();
    c.args(["--validate", "batch"]).arg(manifest).arg("--out").arg(out).args(["--mode", mode]);
    c.args(["--preview-tile", "32", "--stages", "16:5:32", "--eik-points", "2000"]);
    if let Some(m) = model {
        c.env("DIMER_MODEL", m);
    }
    c.output().unwrap()
}

#[test]
fn feedforward_defaults_to_the_shipped_model_and_names_a_missing_one() {
    let f = fixture();
    let dir = tmp_dir("batch-shipped");
    let manifest = spot_manifest(&dir, f);
    let out = dir.join("out");
    let o = without_weights(&manifest, &out, "feedforward", None);
    let (so, se) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{so}\n{se}");
    assert!(se.contains("using the shipped geometry model") && !se.contains("[vulkan"), "{se}");
    assert_eq!(counts(&so), (1, 0, 0), "{so}");
    let r = report(&out, "spot");
    assert!(r["weights"].as_str().unwrap().ends_with("assets/models/dimer-mini-geometry-v0.safetensors"), "{r}");
    assert!(r["triangles"].as_u64().unwrap() > 100, "{r}");
    // DIMER_MODEL overrides it, and a missing file is named.
    let missing = dir.join("no-such-model.safetensors");
    let o = without_weights(&manifest, &dir.join("o2"), "feedforward+fit", Some(&missing));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("DIMER_MODEL") && e.contains("no-such-model.safetensors"), "{e}");
}

/// Several devices split the items (here lavapipe twice, two GPU threads): every item is made
/// once, by one of them, and the assets are byte for byte those of a one-device run.
#[test]
fn two_devices_split_the_items_and_make_the_same_assets() {
    let f = fixture();
    let dir = tmp_dir("batch-devices");
    let manifest = dir.join("m.csv");
    let ids = ["a", "b", "c", "d", "e"];
    let lines: String = ids.iter().map(|id| format!("{id},{}\n", f.z123.display())).collect();
    std::fs::write(&manifest, format!("id,inputs\n{lines}")).unwrap();
    let args = ["--mode", "feedforward", "--weights", "random:tiny", "--preview-tile", "32", "--format", "glb,ply"];
    let one = dir.join("one");
    assert_eq!(counts(&batch(&args, &manifest, &one).0), (5, 0, 0));
    let two = dir.join("two");
    let mut a2 = args.to_vec();
    a2.extend(["--devices", "0,0"]);
    let (so, se) = batch(&a2, &manifest, &two);
    assert_eq!(counts(&so), (5, 0, 0), "{so}");
    assert!(se.contains("splitting the items over 2 devices"), "{se}");
    let mut used = std::collections::BTreeSet::new();
    for id in ids {
        let r = report(&two, id);
        let d = r["device"].as_str().unwrap().to_string();
        assert!(d.starts_with("0: ") || d.starts_with("1: "), "{id}: device {d}");
        used.insert(d);
        assert_eq!(report(&one, id)["device"].as_str().unwrap().split(':').next(), Some("0"));
        for m in ["mesh.glb", "mesh.ply"] {
            let (p, q) = (one.join("items").join(id).join(m), two.join("items").join(id).join(m));
            assert!(std::fs::read(&p).unwrap() == std::fs::read(&q).unwrap(), "{id}/{m} differs between runs");
        }
    }
    eprintln!("devices used: {used:?}");
    let csv = std::fs::read_to_string(two.join("summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), 6, "{csv}");
    // A device that does not exist is named.
    let o = dimer()
        .args(["batch"])
        .arg(&manifest)
        .arg("--out")
        .arg(dir.join("bad"))
        .args(args)
        .args(["--devices", "0,no-such-gpu"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("no-such-gpu"), "{e}");
}

#[test]
fn feedforward_bakes_or_vertex_colours_the_texture_model() {
    let f = fixture();
    let dir = tmp_dir("batch-ff");
    let manifest = spot_manifest(&dir, f);
    let out = dir.join("out");
    let args = [
        "--mode",
        "feedforward",
        "--weights",
        "random:tiny",
        "--texture-weights",
        "random:tiny:1",
        "--preview-tile",
        "32",
        // Random weights leave a noisy surface of ~2000 charts: 64² cannot hold their gutters.
        "--texture-res",
        "512",
    ];
    let (so, _) = batch(&args, &manifest, &out);
    assert_eq!(counts(&so), (1, 0, 0), "{so}");
    let r = report(&out, "spot");
    assert!(r["seconds"]["network"].as_f64().is_some() && r["seconds"]["colours"].as_f64().is_some(), "{r}");
    // Random weights leave SDF noise all over the grid: the floater pass removes pieces.
    assert!(r["floaters"]["removed_components"].as_u64().unwrap() > 0, "{r}");
    // The default: a baked texture in a UV atlas, no vertex colours.
    let glb = out.join("items/spot/mesh.glb");
    let m = dimer::mesh::Mesh::load(&glb).unwrap();
    assert!(m.colors.is_none() && m.uvs.is_some(), "a textured mesh");
    let tex = m.materials[0].base_color_texture.as_ref().expect("a base-colour texture");
    assert_eq!((tex.width, tex.height), (512, 512));
    assert!(tex.rgba8.chunks_exact(4).any(|t| t[..3] != tex.rgba8[..3]), "a constant texture");
    // Metallic and roughness from the material head, as a texture in the same atlas.
    let mr = m.materials[0].metallic_roughness_texture.as_ref().expect("a metallic-roughness texture");
    assert_eq!((mr.width, mr.height), (512, 512));
    // Random weights leave the material head near its midpoint: roughness ≈ 0.5, not a default.
    assert!(mr.rgba8.chunks_exact(4).all(|t| t[1] > 64 && t[1] < 192), "roughness not from the material head");
    assert_eq!((m.materials[0].metallic, m.materials[0].roughness), (1.0, 1.0), "factors 1 with a texture");
    // --colors vertex: COLOR_0 instead.
    let mut vargs = args.to_vec();
    vargs.extend(["--colors", "vertex"]);
    let vout = dir.join("vout");
    assert_eq!(counts(&batch(&vargs, &manifest, &vout).0), (1, 0, 0));
    let vglb = vout.join("items/spot/mesh.glb");
    let vm = dimer::mesh::Mesh::load(&vglb).unwrap();
    assert!(vm.colors.is_some() && vm.uvs.is_none(), "vertex colours from the texture model");
    validate_glbs(&[glb, vglb]);
}

#[test]
fn feedforward_fit_refines_the_network_grid_and_writes_valid_assets() {
    let f = fixture();
    let dir = tmp_dir("batch-fffit");
    let manifest = spot_manifest(&dir, f);
    let out = dir.join("out");
    let mut args = FAST.to_vec();
    args.extend(["--mode", "feedforward+fit", "--weights", "random:tiny", "--format", "glb,obj"]);
    let (so, _) = batch(&args, &manifest, &out);
    assert_eq!(counts(&so), (1, 0, 0), "{so}");
    let r = report(&out, "spot");
    assert_eq!(r["mode"], "feedforward+fit", "{r}");
    assert!(r["seconds"]["network"].as_f64().is_some() && r["seconds"]["fit"].as_f64().is_some(), "{r}");
    assert!(r["triangles"].as_u64().unwrap() > 0, "{r}");
    let glb = out.join("items/spot/mesh.glb");
    validate_glbs(&[glb]);
    // The fit's checkpoints went with the commit; a rerun skips the item.
    assert!(!out.join(".work").exists());
    assert_eq!(counts(&batch(&args, &manifest, &out).0), (0, 1, 0));
}

/// The start grid of `feedforward+fit` is the network's field in the views' frame: with the
/// network's extent it is the network's own grid resampled; with another extent the head is
/// queried at the fit's vertices, and where those vertices coincide with the network's (twice
/// the extent and twice the cubes: fit vertex i + N/2 is network vertex i) the values agree.
#[test]
fn the_feedforward_fit_start_is_the_network_field_on_the_fit_grid() {
    use dimer::model::infer::{reconstruct_geometry, CameraInput, ReconstructOptions};
    use dimer::train::fit::{FitOptions, Stage};
    common::gpu_test(|ctx| {
        let f = fixture();
        let d = read_item(&ItemSource::Views { dir: f.z123.clone() }, &InputOptions::default()).unwrap();
        let w = dimer::model::load_weights(ctx, "random:tiny", None).unwrap();
        let cams: Vec<CameraInput> = d.views.views.iter().map(|v| CameraInput::Camera(v.camera)).collect();
        let normals = dimer::batch::inputs::clean_normal_images(&d.views);
        let geo = reconstruct_geometry(ctx, &w, &normals, &cams, &ReconstructOptions::default()).unwrap();
        let (n, s) = (geo.grid_res, w.config.grid_scale);
        let net = geo.sdf.to_vec_f32().unwrap();
        let stage = |grid| vec![Stage { grid, iterations: 1, res: 32 }];
        // Same extent and grid: the network's values themselves.
        let same = FitOptions { stages: stage(n as u32), scale: s, ..Default::default() };
        assert_eq!(dimer::batch::network_init(&w, &geo, &same).unwrap().to_vec_f32().unwrap(), net);
        // Same extent, twice the cubes: every other vertex is a network vertex.
        let fine = FitOptions { stages: stage(2 * n as u32), scale: s, ..Default::default() };
        let v = dimer::batch::network_init(&w, &geo, &fine).unwrap().to_vec_f32().unwrap();
        let (a, b) = (n + 1, 2 * n + 1);
        for (i, j, k) in [(0, 0, 0), (3, 7, 11), (n, n / 2, 1), (n / 2, n / 2, n / 2)] {
            assert_eq!(v[(2 * i * b + 2 * j) * b + 2 * k], net[(i * a + j) * a + k], "vertex {i},{j},{k}");
        }
        // Twice the extent: the head is queried there.
        let wide = FitOptions { stages: stage(2 * n as u32), scale: 2.0 * s, ..Default::default() };
        let v = dimer::batch::network_init(&w, &geo, &wide).unwrap().to_vec_f32().unwrap();
        let h = n / 2;
        let mut worst = 0f32;
        for i in 0..a {
            for j in 0..a {
                for k in 0..a {
                    let q = v[((i + h) * b + j + h) * b + k + h];
                    let p = net[(i * a + j) * a + k];
                    worst = worst.max((q - p).abs() / (1e-3 + p.abs()));
                }
            }
        }
        assert!(worst < 1e-3, "queried and grid values differ by {worst} (relative)");
    });
}

#[test]
fn a_killed_batch_resumes_without_redoing_or_leaving_half_written_items() {
    let f = fixture();
    let dir = tmp_dir("batch-kill");
    z123_grids(&dir, "g", 1.0, "normal_local", false);
    kiss3d_bundle(&dir.join("k.png"));
    nan_views(&dir.join("nan"));
    let bytes = std::fs::read(dir.join("g_normals.png")).unwrap();
    std::fs::write(dir.join("cut.png"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    save(&Image::new(200, 100, 3, vec![1.0; 60000]).unwrap(), &dir.join("odd.png"));
    let mut lines = Vec::new();
    let bad = [(4, "cut"), (9, "odd"), (15, "nan")];
    for i in 0..20 {
        let id = format!("item-{i:02}");
        let line = match bad.iter().find(|b| b.0 == i).map(|b| b.1) {
            Some("cut") => format!("{{\"id\": \"{id}\", \"inputs\": {{\"normals\": \"cut.png\"}}}}"),
            Some("odd") => format!("{{\"id\": \"{id}\", \"kind\": \"kiss3d\", \"inputs\": \"odd.png\"}}"),
            Some(_) => format!("{{\"id\": \"{id}\", \"inputs\": \"nan\"}}"),
            None => match i % 3 {
                0 => format!("{{\"id\": \"{id}\", \"inputs\": \"{}\"}}", f.demo4.display()),
                1 => format!(
                    "{{\"id\": \"{id}\", \"inputs\": {{\"rgb\": \"g_rgb.png\", \"normals\": \"g_normals.png\"}}}}"
                ),
                _ => format!("{{\"id\": \"{id}\", \"kind\": \"kiss3d\", \"inputs\": \"k.png\"}}"),
            },
        };
        lines.push(line);
    }
    let manifest = dir.join("m.jsonl");
    std::fs::write(&manifest, lines.join("\n") + "\n").unwrap();
    let out = dir.join("out");
    let items = out.join("items");
    let ok_reports = || -> Vec<(String, String)> {
        let mut v = Vec::new();
        for e in std::fs::read_dir(&items).into_iter().flatten().flatten() {
            let id = e.file_name().to_string_lossy().into_owned();
            if let Ok(t) = std::fs::read_to_string(e.path().join("report.json")) {
                if t.contains("\"status\": \"ok\"") {
                    v.push((id, t));
                }
            }
        }
        v.sort();
        v
    };
    // Run 1, killed with SIGKILL once a few items are done.
    let mut child = dimer()
        .args(["--validate", "batch"])
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .args(FAST)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while ok_reports().len() < 4 {
        assert!(child.try_wait().unwrap().is_none(), "the batch ended before it could be killed");
        assert!(t0.elapsed().as_secs() < 300, "no progress");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let done1 = ok_reports();
    assert!(done1.len() < 17, "all items finished before the kill ({})", done1.len());
    // Nothing half-written: every item folder is complete, no temporary file under items/.
    for e in std::fs::read_dir(&items).unwrap().flatten() {
        let d = e.path();
        assert!(d.join("report.json").is_file(), "{}: an item folder without its report", d.display());
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("report.json")).unwrap()).unwrap();
        for o in r["outputs"].as_array().unwrap() {
            assert!(d.join(o.as_str().unwrap()).is_file(), "{}: {o} missing", d.display());
        }
        for f in std::fs::read_dir(&d).unwrap().flatten() {
            assert!(!f.file_name().to_string_lossy().ends_with(".tmp"), "{}: temporary file left", d.display());
        }
    }
    // Run 2 finishes the rest; what run 1 finished is not redone.
    let (so, _) = batch(&FAST, &manifest, &out);
    let (computed, reused, failed) = counts(&so);
    assert_eq!((computed, reused, failed), (17 - done1.len(), done1.len(), 3), "{so}");
    let done2 = ok_reports();
    assert_eq!(done2.len(), 17);
    for (id, text) in &done1 {
        let now = &done2.iter().find(|(i, _)| i == id).unwrap().1;
        assert_eq!(text, now, "{id} was redone");
    }
    for (i, why) in bad {
        let r = report(&out, &format!("item-{i:02}"));
        assert_eq!(r["status"], "failed");
        let reason = r["reason"].as_str().unwrap();
        let want = match why {
            "cut" => "cut.png",
            "odd" => "odd.png",
            _ => "non-finite",
        };
        assert!(reason.contains(want), "item {i}: {reason}");
        assert!(so.contains(&format!("FAILED item-{i:02}")), "{so}");
    }
    let summary = std::fs::read_to_string(out.join("summary.jsonl")).unwrap();
    assert_eq!(summary.lines().count(), 20);
    assert_eq!(summary.lines().filter(|l| l.contains("\"status\":\"failed\"")).count(), 3);
    // Run 3: nothing left to do but the failures.
    assert_eq!(counts(&batch(&FAST, &manifest, &out).0), (0, 17, 3));
    let staging = out.join(".staging");
    let left: Vec<_> = walk(&staging);
    assert!(left.is_empty(), "staging not cleaned: {left:?}");
}

fn walk(d: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else {
            v.push(p);
        }
    }
    v
}

/// Edges with their triangle counts (undirected), for the watertight and manifold checks.
fn edge_uses(m: &dimer::mesh::Mesh) -> std::collections::HashMap<(u32, u32), usize> {
    let mut edges = std::collections::HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    edges
}

/// A dense icosphere (81 920 triangles) decimated to 2 000: within the budget, still closed and
/// manifold with the sphere's Euler characteristic 2, outward (positive volume), and its
/// surface within a small Chamfer distance of the original's; colours and UVs are carried; a
/// budget above the mesh's size changes nothing.
#[test]
fn decimation_meets_the_budget_and_keeps_a_sphere_closed_and_close() {
    use dimer::eval::chamfer::{score_points, Align};
    use dimer::eval::sample::sample_surface;
    use dimer::mesh::decimate::decimate;
    common::gpu_test(|ctx| {
        let mut m = dimer::mesh::Mesh::icosphere(6, 1.0, [0.0; 3]);
        m.colors = Some(m.positions.iter().map(|p| [0.5 + 0.5 * p[0], 0.5, 0.5, 1.0]).collect());
        m.uvs = Some(m.positions.iter().map(|p| [0.5 + 0.5 * p[0], 0.5 + 0.5 * p[1]]).collect());
        assert!(edge_uses(&m).values().all(|&c| c == 2));
        let (d, r) = decimate(&m, 2000).unwrap();
        assert!(d.triangles.len() <= 2000 && d.triangles.len() > 1500, "{r:?}");
        assert_eq!((r.triangles_before, r.triangles_after), (81_920, d.triangles.len()));
        assert!(!r.sloppy, "{r:?}");
        let edges = edge_uses(&d);
        assert!(edges.values().all(|&c| c == 2), "an open or non-manifold edge after decimation");
        let euler = d.positions.len() as i64 - edges.len() as i64 + d.triangles.len() as i64;
        assert_eq!(euler, 2, "genus changed");
        assert!(d.volume() > 0.95 * m.volume(), "volume {} vs {}", d.volume(), m.volume());
        // Kept vertices keep their attributes: the colour is still 0.5 + 0.5·x.
        let (c, uv) = (d.colors.as_ref().unwrap(), d.uvs.as_ref().unwrap());
        for (i, p) in d.positions.iter().enumerate() {
            assert!((c[i][0] - (0.5 + 0.5 * p[0])).abs() < 1e-6 && (uv[i][1] - (0.5 + 0.5 * p[1])).abs() < 1e-6);
        }
        let a = sample_surface(&m, 20_000, 1, false, "dense").unwrap().points;
        let b = sample_surface(&d, 20_000, 2, false, "decimated").unwrap().points;
        let s = score_points(ctx, &b, &a, Align::None, 0.01).unwrap();
        // Point spacing alone gives ≈ 0.005 at 20 000 points on a unit sphere.
        assert!(s.cd_l2_mean < 0.02, "Chamfer {} after decimation", s.cd_l2_mean);
        let (same, r) = decimate(&m, 100_000).unwrap();
        assert_eq!(same, m);
        assert_eq!((r.triangles_before, r.triangles_after), (81_920, 81_920));
    });
}

/// `dimer batch --max-triangles` decimates before export and records it in report.json; the
/// option is part of the item hash (a different budget redoes the item).
#[test]
fn a_batch_with_a_triangle_budget_decimates_and_reports_it() {
    let f = fixture();
    let dir = tmp_dir("batch-decimate");
    let manifest = spot_manifest(&dir, f);
    let out = dir.join("out");
    let mut args = FAST.to_vec();
    args.extend(["--max-triangles", "300"]);
    assert_eq!(counts(&batch(&args, &manifest, &out).0), (1, 0, 0));
    let r = report(&out, "spot");
    let d = &r["decimation"];
    assert_eq!(d["max_triangles"], 300, "{r}");
    assert!(d["triangles_before"].as_u64().unwrap() > 300, "{r}");
    assert!(d["triangles_after"].as_u64().unwrap() <= 300, "{r}");
    assert_eq!(r["triangles"], d["triangles_after"]);
    assert!(r["seconds"]["decimate"].as_f64().is_some(), "{r}");
    let m = dimer::mesh::Mesh::load(out.join("items/spot/mesh.glb")).unwrap();
    assert_eq!(m.triangles.len() as u64, d["triangles_after"].as_u64().unwrap());
    args.pop();
    args.push("400");
    assert_eq!(counts(&batch(&args, &manifest, &out).0), (1, 0, 0), "a new budget redoes the item");
}

/// The baked metallic-roughness texture holds the material head's values: at every covered
/// texel, G and B are the head's roughness and metallic at that texel's surface point (within
/// 8-bit rounding), R and A are 255 and the factors 1. The GLB embeds it beside the base colour
/// and passes the validator; GLB and OBJ (`map_Pm` / `map_Pr` grey maps) read back the same map.
#[test]
fn the_metallic_roughness_texture_holds_the_material_head_at_its_texels() {
    use dimer::model::infer::{texture_fields, CameraInput};
    common::gpu_test(|ctx| {
        let f = fixture();
        let d = read_item(&ItemSource::Views { dir: f.z123.clone() }, &InputOptions::default()).unwrap();
        let rgb = d.rgb.as_ref().expect("the fixture has RGB views");
        let cams: Vec<CameraInput> = d.views.views.iter().map(|v| CameraInput::Camera(v.camera)).collect();
        // Weights whose signals propagate, so the material head varies over the surface.
        let (w, _) = common::lively_weights(ctx, dimer::model::Config::tiny(), 5);
        let mesh = dimer::mesh::Mesh::icosphere(3, 0.6, [0.0; 3]);
        let res = 128;
        let (m, _) = dimer::batch::bake(ctx, &w, rgb, &cams, &mesh, d.views.frame_scale, res).unwrap();
        let mat = &m.materials[0];
        assert_eq!((mat.metallic, mat.roughness), (1.0, 1.0));
        assert!(mat.base_color_texture.is_some());
        let mr = mat.metallic_roughness_texture.clone().expect("a metallic-roughness texture");
        // The last triangle covering a texel wrote it.
        let last: std::collections::BTreeMap<u32, [f32; 3]> =
            dimer::mesh::atlas::texel_points(&m, res).unwrap().into_iter().collect();
        let q: Vec<[f32; 3]> = last.values().map(|p| p.map(|x| x * d.views.frame_scale)).collect();
        let (_, head) = texture_fields(ctx, &w, rgb, &cams, &q, &mut Vec::new()).unwrap();
        let (mut lo, mut hi) = (1f32, 0f32);
        for (&i, h) in last.keys().zip(&head) {
            let t = &mr.rgba8[4 * i as usize..4 * i as usize + 4];
            let (r, g) = (t[2] as f32 / 255.0, t[1] as f32 / 255.0);
            assert!((r - h[0]).abs() <= 0.5 / 255.0 + 1e-5, "texel {i}: metallic {r} vs the head's {}", h[0]);
            assert!((g - h[1]).abs() <= 0.5 / 255.0 + 1e-5, "texel {i}: roughness {g} vs the head's {}", h[1]);
            assert_eq!((t[0], t[3]), (255, 255));
            lo = lo.min(h[1]);
            hi = hi.max(h[1]);
        }
        assert!(hi - lo > 4.0 / 255.0, "the head's roughness barely varies ({lo}..{hi}): the check would be weak");
        // Every texel is filled (dilation), and the mesh samples the map through its UVs.
        assert!(last.len() < (res * res) as usize && mr.rgba8.chunks_exact(4).all(|t| t[0] == 255));
        let [mm, rr] = m.metallic_roughness_at(0, [1.0 / 3.0; 3]);
        assert!((0.0..=1.0).contains(&mm) && (0.0..=1.0).contains(&rr));
        let dir = tmp_dir("batch-mr");
        let mut out = m.clone();
        out.from_triplane_frame();
        let (glb, obj) = (dir.join("m.glb"), dir.join("m.obj"));
        out.save(&glb).unwrap();
        out.save(&obj).unwrap();
        let mtl = std::fs::read_to_string(dir.join("m.mtl")).unwrap();
        assert!(mtl.contains("map_Pm m_baked_metallic.png") && mtl.contains("map_Pr m_baked_roughness.png"), "{mtl}");
        for p in [&glb, &obj] {
            let back = dimer::mesh::Mesh::load(p).unwrap();
            let bm = &back.materials[0];
            assert_eq!(bm.metallic_roughness_texture.as_ref(), Some(&mr), "{}", p.display());
            assert_eq!((bm.metallic, bm.roughness), (1.0, 1.0), "{}", p.display());
        }
        validate_glbs(&[glb]);
    });
}

/// A cube of half-size `h` with each face mapped onto the whole of `tex` (24 vertices, split
/// per face), in one textured material.
fn textured_cube(h: f32, tex: dimer::mesh::Texture) -> dimer::mesh::Mesh {
    let mut m = dimer::mesh::Mesh::default();
    // Per face: the axis, its sign, and the two in-plane axes (right-handed, outward winding).
    for (axis, sign) in [(0, 1.0f32), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0)] {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        let base = m.positions.len() as u32;
        for (a, b) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let mut p = [0f32; 3];
            p[axis] = sign * h;
            p[u] = a * h * sign;
            p[v] = b * h;
            m.positions.push(p);
            m.uvs.get_or_insert_with(Vec::new).push([0.5 + 0.5 * a, 0.5 + 0.5 * b]);
        }
        m.triangles.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]]);
    }
    m.materials = vec![dimer::mesh::Material { base_color_texture: Some(tex), ..Default::default() }];
    m
}

/// The texture-quality measurement on a cube with an 8×8 checkerboard per face (cells of 0.15,
/// about two vertex spacings of the 32-cube re-meshing): the baked atlas keeps the pattern,
/// vertex colours blur it, so the baked export scores clearly higher against the GT renders.
#[test]
fn a_baked_texture_keeps_a_checkerboard_that_vertex_colours_blur() {
    use dimer::eval::texture_quality::{measure, QualityOptions};
    common::gpu_test(|ctx| {
        let n = 64u32;
        let rgba8 = (0..n * n)
            .flat_map(|i| if ((i % n) / 8 + (i / n) / 8) % 2 == 0 { [230, 40, 30, 255] } else { [30, 200, 230, 255] })
            .collect();
        let mut gt = textured_cube(0.6, dimer::mesh::Texture { width: n, height: n, rgba8 });
        gt.validate(Path::new("cube")).unwrap();
        assert!(edge_uses(&gt).values().all(|&c| c <= 2));
        gt.to_triplane_frame();
        let o = QualityOptions { grid: 32, texture_res: 256, render_res: 128, ss: 1 };
        let q = measure(ctx, &gt, &o, None).unwrap();
        eprintln!("baked {:?}, vertex {:?}, {} triangles, {} charts", q.baked, q.vertex, q.triangles, q.charts);
        assert!(q.baked.psnr > q.vertex.psnr + 3.0, "baked {:?} vs vertex {:?}", q.baked, q.vertex);
        assert!(q.baked.ssim > q.vertex.ssim, "baked {:?} vs vertex {:?}", q.baked, q.vertex);
        assert!(q.baked.psnr > 18.0, "the baked checkerboard is far from the GT: {:?}", q.baked);
        assert!(q.baked.lpips.is_none());
    });
}
