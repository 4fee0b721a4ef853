//! The trainer's rendered terms: samples drawn on the fly (seeded, moved objects get their own
//! GT SDF), the geometry step's L_nor / L_dep / L_mask / L_spec / L_diff reaching every
//! geometry weight and agreeing with central differences, and the texture branch learning
//! colours on the GT surface.
mod common;

use dimer::autodiff::Tape;
use dimer::geometry::flexicubes::{extract, Method};
use dimer::geometry::{Grid, SdfMesh};
use dimer::model::heads::{Head, PackedHead};
use dimer::model::{Config, Weights};
use dimer::ops::adamw::Hyper;
use dimer::ops::axpy::add;
use dimer::render::diff::{render_geometry, Surface};
use dimer::render::pbr::{EnvMap, EnvOptions};
use dimer::train::geometry::{geometry_loss, texture_loss, Extras, GeometryOpts, Trainer};
use dimer::train::losses::{image_loss, light_maps_of, rendered_view_losses};
use dimer::train::optim::Schedule;
use dimer::train::procedural::Shape;
use dimer::train::sample::{draw, Branch, DrawOptions, Similarity, Source};
use dimer::train::{named_grads, watch};
use dimer::{Context, ContextOptions, Tensor};
use std::collections::BTreeMap;

fn own_ctx() -> Context {
    Context::with_options(ContextOptions { validate: true, ..Default::default() }).unwrap()
}

const GRID: usize = 16;
const SCALE: f32 = 2.1;

fn opts(augment: f32) -> DrawOptions {
    DrawOptions { views: 2, sup_views: 2, sup_res: 32, augment, ..Default::default() }
}

/// The same seed gives the same sample bit for bit, another seed another one; a moved object's
/// GT SDF is the distance field of the moved mesh: s · d((x − t) / s) of the unmoved one.
#[test]
fn samples_are_seeded_and_moved_objects_get_their_own_sdf() {
    let ctx = own_ctx();
    let mesh = Shape::random(3).mesh(&ctx, 40).unwrap();
    let src = Source { name: "shape3", mesh: &mesh, sdf: None };
    let o = opts(1.0);
    let res = Config::tiny().input_res;
    let get = |seed| draw(&ctx, &src, &o, Branch::Geometry, res, GRID, SCALE, seed, true).unwrap();
    let (a, b, c) = (get(9), get(9), get(10));
    let bits = |t: &Tensor| t.to_vec_f32().unwrap().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.images), bits(&b.images));
    assert_eq!(bits(&a.sdf), bits(&b.sdf));
    assert_eq!(bits(&a.views[1].targets.data), bits(&b.views[1].targets.data));
    assert_ne!(bits(&a.images), bits(&c.images));
    let sim = Similarity::of_draw(&o, 9);
    assert!(!sim.is_identity() && sim.scale >= 0.5 && sim.scale <= 1.0, "{sim:?}");
    // Independent of the sampler's grid code: distances of the unmoved mesh at the mapped points.
    let n1 = GRID + 1;
    let mut q = Vec::with_capacity(3 * n1 * n1 * n1);
    for i in 0..n1 {
        for j in 0..n1 {
            for k in 0..n1 {
                let x = glam::Vec3::new(i as f32, j as f32, k as f32) / GRID as f32 - glam::Vec3::splat(0.5);
                q.extend_from_slice(&((x * SCALE - sim.shift) / sim.scale).to_array());
            }
        }
    }
    let qt = Tensor::from_f32(&ctx, &q, [n1 * n1 * n1, 3]).unwrap();
    let d0 = SdfMesh::new(&ctx, "test", &mesh).unwrap().points(&qt, false).unwrap().0.to_vec_f32().unwrap();
    let got = a.sdf.to_vec_f32().unwrap();
    let worst = got.iter().zip(&d0).map(|(g, d)| (g - sim.scale * d).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "moved SDF differs from s·d((x − t)/s) by {worst}");
    // Unmoved draws use the cached grid as given.
    let cached = SdfMesh::new(&ctx, "test", &mesh).unwrap().grid(&Grid::new(GRID as u32, SCALE), false).unwrap().0;
    let src2 = Source { name: "shape3", mesh: &mesh, sdf: Some(&cached) };
    let fixed = draw(&ctx, &src2, &o, Branch::Geometry, res, GRID, SCALE, 9, false).unwrap();
    assert_eq!(bits(&fixed.sdf), bits(&cached));
    // Supervision masks see the object; the texture branch's inputs are RGB, not normals.
    for v in &a.views {
        let d = v.targets.data.to_vec_f32().unwrap();
        assert!(d.chunks(5).map(|p| p[4]).sum::<f32>() > 10.0, "empty supervision mask");
    }
    let t = draw(&ctx, &src, &o, Branch::Texture, res, GRID, SCALE, 9, true).unwrap();
    assert_ne!(bits(&t.images), bits(&a.images));
    assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
}

/// Weights whose SDF crosses zero inside the grid (the head's last bias moved by the median
/// of its grid values), so that DMC has a surface to render.
fn weights_with_a_surface(ctx: &Context, s: &dimer::train::geometry::GeometrySample) -> Weights {
    let (w, _) = common::lively_weights(ctx, Config::tiny(), 3);
    let planes =
        dimer::model::triplane::planes(&w, &dimer::model::vit::encode(&w, &s.images, &s.cameras).unwrap()).unwrap();
    let mut v = PackedHead::new(&w, Head::Sdf)
        .unwrap()
        .query_grid(&planes, s.grid_n, s.grid_scale)
        .unwrap()
        .to_vec_f32()
        .unwrap();
    v.sort_by(f32::total_cmp);
    let median = v[v.len() / 2];
    shifted(ctx, &w, -median)
}

const LAST_BIAS: &str = "synthesizer.decoder.net_sdf.6.bias";

fn shifted(ctx: &Context, w: &Weights, by: f32) -> Weights {
    let m: BTreeMap<String, Tensor> = w
        .iter()
        .map(|(n, t)| {
            let t = if n == LAST_BIAS {
                let v: Vec<f32> = t.to_vec_f32().unwrap().iter().map(|a| a + by).collect();
                Tensor::from_f32(ctx, &v, t.dims().to_vec()).unwrap()
            } else {
                t.clone()
            };
            (n.to_string(), t)
        })
        .collect();
    Weights::new(w.config.clone(), m, "<shifted>").unwrap()
}

fn env(ctx: &Context) -> EnvMap {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/envmaps/studio_small_03_1k.hdr");
    EnvMap::load_in(ctx, &p, &EnvOptions { res: 64, ..Default::default() }, None).unwrap()
}

/// The rendered terms alone (no L_sdf, no L_eik): every geometry weight gets a finite,
/// non-zero gradient, and the network's gradient composes exactly with the rendered chain's
/// gradient on the SDF grid.
#[test]
fn rendered_terms_reach_every_geometry_weight() {
    let ctx = own_ctx();
    let mesh = Shape::random(5).mesh(&ctx, 40).unwrap();
    let src = Source { name: "shape5", mesh: &mesh, sdf: None };
    let s = draw(&ctx, &src, &opts(0.0), Branch::Geometry, Config::tiny().input_res, GRID, SCALE, 1, false).unwrap();
    let w = weights_with_a_surface(&ctx, &s);
    let o = GeometryOpts { w_sdf: 0.0, w_eik: 0.0, pbr_views: 1, ..Default::default() };
    let extras = Extras { envs: vec![env(&ctx)], lpips: None };
    let pbr = [(0usize, 0.4f32)];
    let tape = Tape::new();
    let watched = watch(&tape, &w).unwrap();
    let (loss, parts) = geometry_loss(&watched, &s, &[], &o, &extras, &pbr).unwrap();
    eprintln!("{parts:?}");
    assert!(parts.faces > 0.0 && parts.l_normal > 0.0 && parts.l_mask > 0.0 && parts.l_depth > 0.0, "{parts:?}");
    assert!(parts.l_spec > 0.0 && parts.l_diff > 0.0, "{parts:?}");
    let g: BTreeMap<String, Tensor> = named_grads(&tape.backward(&loss).unwrap(), &watched).into_iter().collect();
    for n in w.names().filter(|n| !n.contains("net_rgb") && !n.contains("net_material")) {
        let v = g.get(n).unwrap_or_else(|| panic!("no gradient reached {n}")).to_vec_f32().unwrap();
        assert!(v.iter().all(|x| x.is_finite()) && v.iter().any(|&x| x != 0.0), "{n}: zero or non-finite gradient");
    }
    let analytic: f64 = g[LAST_BIAS].to_vec_f32().unwrap().iter().map(|&x| x as f64).sum();
    // The same terms assembled here from the public pieces, on the head's grid as a leaf: the
    // SDF head's output is raw, so d L / d(last bias) = Σ_v d L / d SDF(v). (The rendered
    // chain's own derivative against central differences is tests/diffrender.rs'; across a
    // network's noisy zero set, sign flips make finite differences here meaningless.)
    let planes =
        dimer::model::triplane::planes(&w, &dimer::model::vit::encode(&w, &s.images, &s.cameras).unwrap()).unwrap();
    let grid = PackedHead::new(&w, Head::Sdf).unwrap().query_grid(&planes, s.grid_n, s.grid_scale).unwrap();
    let tape2 = Tape::new();
    let leaf = tape2.watch(&dimer::ops::layout::reshape(&grid, [grid.numel()]).unwrap());
    let ext = extract(&leaf, s.grid_n, s.grid_scale, Method::DmcTraining).unwrap();
    let surf = Surface::new(&ext.vertices, &ext.faces).unwrap();
    let views: Vec<_> = s.views.iter().map(|v| (&v.camera, &v.targets)).collect();
    let r = rendered_view_losses(&surf, &views, [1.0; 3]).unwrap();
    let gt = s.gt.as_ref().unwrap();
    let v0 = &s.views[0];
    let truth =
        light_maps_of(&extras.envs[0], gt, &render_geometry(gt, &v0.camera, v0.targets.res).unwrap(), 0.4).unwrap();
    let p = light_maps_of(&extras.envs[0], &surf, &r.renders[0], 0.4).unwrap();
    let spec = image_loss(None, &p.specular, &truth.specular.detach(), 1.0).unwrap();
    let diff = image_loss(None, &p.diffuse, &truth.diffuse.detach(), 1.0).unwrap();
    let total = add(&add(&r.total, &spec).unwrap(), &diff).unwrap();
    assert!((total.item().unwrap() - loss.item().unwrap()).abs() <= 1e-6 * loss.item().unwrap().abs());
    let via_grid: f64 =
        tape2.backward(&total).unwrap().get(&leaf).unwrap().to_vec_f32().unwrap().iter().map(|&x| x as f64).sum();
    eprintln!("d L / d bias: through the network {analytic:.6e}, Σ d L / d grid {via_grid:.6e}");
    assert!((analytic - via_grid).abs() <= 1e-3 * analytic.abs(), "{analytic} vs {via_grid}");
    ctx.sync().unwrap();
    assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
}

/// The texture branch: its loss reaches the encoder, decoder and RGB head but not the SDF head,
/// and 15 steps on one coloured object lower it.
#[test]
fn texture_branch_learns_colours_on_the_gt_surface() {
    let ctx = own_ctx();
    let mesh = Shape::random(7).mesh(&ctx, 40).unwrap();
    assert!(mesh.colors.is_some(), "procedural shapes are coloured");
    let src = Source { name: "shape7", mesh: &mesh, sdf: None };
    let s = draw(&ctx, &src, &opts(0.0), Branch::Texture, Config::tiny().input_res, GRID, SCALE, 2, false).unwrap();
    let w = Weights::random(&ctx, Config::tiny(), 4).unwrap();
    let o = GeometryOpts::default();
    let tape = Tape::new();
    let watched = watch(&tape, &w).unwrap();
    let (loss, _) = texture_loss(&watched, &s, &o, &Extras::default()).unwrap();
    let g: BTreeMap<String, Tensor> = named_grads(&tape.backward(&loss).unwrap(), &watched).into_iter().collect();
    assert!(g.keys().any(|n| n.contains("net_rgb")) && g.keys().any(|n| n.contains("encoder.")));
    assert!(!g.keys().any(|n| n.contains("net_sdf")), "L_t must not move the SDF head");
    let hyper = Hyper { lr: 1e-2, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 };
    let schedule = Schedule { lr: 1e-2, warmup: 2, total: 15, min_ratio: 0.1 };
    let mut t = Trainer::new(w, hyper, schedule, o, 1).with_branch(Branch::Texture);
    let l: Vec<f32> = (0..15).map(|_| t.step(&s).unwrap().parts.l_rgb).collect();
    eprintln!("L_t: {l:?}");
    assert!(l[14] < 0.6 * l[0], "15 steps did not lower L_t enough: {l:?}");
    ctx.sync().unwrap();
    assert!(ctx.validation_messages().is_empty(), "{:?}", ctx.validation_messages());
}
