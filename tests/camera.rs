//! DiMeR's camera model: the embedding vectors of the demo cameras (§4.1) and normal conversions.

use dimer::render::camera::*;
use glam::Vec3;

const DEMO: [[f32; 16]; 4] = [
    [
        0.0, -0.087156, 0.996195, 3.486681, 1.0, 0.0, 0.0, 0.0, 0.0, 0.996195, 0.087156, 0.305045, 1.866025, 1.866025,
        0.5, 0.5,
    ],
    [
        -1.0, 0.0, 0.0, 0.0, 0.0, -0.087156, 0.996195, 3.486681, 0.0, 0.996195, 0.087156, 0.305045, 1.866025, 1.866025,
        0.5, 0.5,
    ],
    [
        0.0, 0.087156, -0.996195, -3.486681, -1.0, 0.0, 0.0, 0.0, 0.0, 0.996195, 0.087156, 0.305045, 1.866025,
        1.866025, 0.5, 0.5,
    ],
    [
        1.0, 0.0, 0.0, 0.0, 0.0, 0.087156, -0.996195, -3.486681, 0.0, 0.996195, 0.087156, 0.305045, 1.866025, 1.866025,
        0.5, 0.5,
    ],
];

#[test]
fn demo_embeddings_match_the_official_vectors() {
    let cams = ViewSet::Demo4.cameras();
    assert_eq!(cams.len(), 4);
    for (cam, want) in cams.iter().zip(DEMO) {
        let got = cam.embedding();
        for k in 0..16 {
            assert!((got[k] - want[k]).abs() < 2e-6, "az {}: element {k}: {} vs {}", cam.azimuth_deg, got[k], want[k]);
        }
    }
}

#[test]
fn view_sets_have_the_documented_layout() {
    let z = ViewSet::Zero123pp.cameras();
    let want = [(30.0, 20.0), (90.0, -10.0), (150.0, 20.0), (210.0, -10.0), (270.0, 20.0), (330.0, -10.0)];
    for (c, (az, el)) in z.iter().zip(want) {
        let p = c.position();
        assert!((p.length() - 4.0).abs() < 1e-5);
        assert!(((p.z / 4.0).asin().to_degrees() - el).abs() < 1e-3);
        let a = p.y.atan2(p.x).to_degrees().rem_euclid(360.0);
        assert!((a - az).abs() < 1e-3, "{a} vs {az}");
    }
    assert_eq!(ViewSet::Eval8.cameras().len(), 8);
    let r = ViewSet::parse("random:5:3").unwrap().cameras();
    assert_eq!(r.len(), 5);
    assert_eq!(r, ViewSet::parse("random:5:3").unwrap().cameras(), "seeded");
    assert!(r.iter().all(|c| c.elevation_deg.abs() <= 60.0));
    assert!(ViewSet::parse("random:0").is_none() && ViewSet::parse("bogus").is_none());
}

#[test]
fn cameras_look_at_the_origin_and_rays_agree_with_projection() {
    for cam in ViewSet::parse("random:20:9").unwrap().cameras() {
        let (o, d) = cam.ray(255.5, 255.5, 512); // near the image centre
        let to_origin = (-o).normalize();
        assert!(d.dot(to_origin) > 0.99999, "centre ray points at the origin");
        let p = o + d * 2.7;
        let (u, v, depth) = project(&cam, p, 512).unwrap();
        assert!((u - 256.0).abs() < 1e-2 && (v - 256.0).abs() < 1e-2, "{u} {v}");
        assert!(depth > 0.0);
        let (o2, d2) = cam.ray(10.0, 400.0, 512);
        let (u2, v2, _) = project(&cam, o2 + d2 * 3.0, 512).unwrap();
        assert!((u2 - 10.5).abs() < 1e-2 && (v2 - 400.5).abs() < 1e-2, "{u2} {v2}");
    }
}

#[test]
fn local_and_world_normals_convert_both_ways() {
    let cam = ViewSet::Demo4.cameras()[0];
    // A surface facing the az-0 camera has world normal ≈ camera direction; locally it faces +z.
    let n = cam.position().normalize();
    let l = world_to_local_normal(&cam, n);
    assert!((l - Vec3::Z).length() < 1e-5, "{l}");
    for cam in ViewSet::Zero123pp.cameras() {
        let n = Vec3::new(0.3, -0.5, 0.81).normalize();
        let back = local_to_world_normal(&cam, world_to_local_normal(&cam, n));
        assert!((back - n).length() < 1e-5);
    }
    let v = Vec3::new(1.0, 2.0, 3.0);
    assert_eq!(triplane_to_render(v), Vec3::new(2.0, 3.0, 1.0));
    assert_eq!(render_to_triplane(triplane_to_render(v)), v);
}
