//! DiMeR's camera model (docs/architecture.md §4).
//!
//! World = the triplane frame: **Z-up**. A camera is an OpenGL camera (x right, y up, z pointing
//! *backward*, i.e. from the target to the camera) placed on a sphere around the origin and looking
//! at it (`center_looking_at_camera_pose`). Its 16-d embedding is `c2w[:3,:4]` row-major followed
//! by the normalised intrinsics `[fx, fy, cx, cy] = [0.5/tan(fov/2), same, 0.5, 0.5]`.
//!
//! The render frame of the official code (nvdiffrast, Y-up) is `(y_t, z_t, x_t)` of the triplane
//! frame; world-space normal maps are stored in that frame, as DiMeR's `gb_normal`.

use glam::{Mat3, Mat4, Vec3, Vec4};

/// A pinhole camera looking at the origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Camera-to-world, OpenGL convention, triplane (Z-up) frame.
    pub c2w: Mat4,
    /// Vertical = horizontal field of view (square images), degrees.
    pub fov_deg: f32,
    pub azimuth_deg: f32,
    pub elevation_deg: f32,
    pub radius: f32,
}

impl Camera {
    /// `spherical_camera_pose` + `center_looking_at_camera_pose`: position
    /// (r·cosε·cosφ, r·cosε·sinφ, r·sinε), looking at the origin, world up +Z.
    pub fn orbit(azimuth_deg: f32, elevation_deg: f32, radius: f32, fov_deg: f32) -> Camera {
        let (az, el) = ((azimuth_deg as f64).to_radians(), (elevation_deg as f64).to_radians());
        let r = radius as f64;
        let pos = glam::DVec3::new(r * el.cos() * az.cos(), r * el.cos() * az.sin(), r * el.sin());
        let z = pos.normalize();
        let x = glam::DVec3::Z.cross(z).normalize();
        let y = z.cross(x).normalize();
        let c2w = glam::DMat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), pos.extend(1.0)).as_mat4();
        Camera { c2w, fov_deg, azimuth_deg, elevation_deg, radius }
    }

    /// The camera an `embedding` describes: c2w rows 0-2 as given, fov from fx = 0.5/tan(fov/2),
    /// and azimuth, elevation and radius recomputed from the position (Z-up).
    pub fn from_embedding(e: &[f32; 16]) -> Camera {
        let col = |j: usize| Vec4::new(e[j], e[4 + j], e[8 + j], if j == 3 { 1.0 } else { 0.0 });
        let c2w = Mat4::from_cols(col(0), col(1), col(2), col(3));
        let pos = c2w.w_axis.truncate();
        let fov = (2.0 * (0.5 / e[12] as f64).atan()).to_degrees() as f32;
        let r = pos.length();
        let el = (pos.z / r.max(1e-12)).clamp(-1.0, 1.0).asin().to_degrees();
        let az = pos.y.atan2(pos.x).to_degrees();
        Camera { c2w, fov_deg: fov, azimuth_deg: az, elevation_deg: el, radius: r }
    }

    pub fn position(&self) -> Vec3 {
        self.c2w.w_axis.truncate()
    }

    /// World-to-camera.
    pub fn w2c(&self) -> Mat4 {
        self.c2w.inverse()
    }

    /// Normalised focal length 0.5/tan(fov/2) (image width = 1).
    pub fn focal(&self) -> f32 {
        (0.5 / ((self.fov_deg as f64).to_radians() * 0.5).tan()) as f32
    }

    /// The 16 numbers the encoder's camera adaLN consumes.
    pub fn embedding(&self) -> [f32; 16] {
        let m = self.c2w;
        let mut e = [0.0; 16];
        for row in 0..3 {
            for col in 0..4 {
                e[row * 4 + col] = m.col(col)[row];
            }
        }
        let f = self.focal();
        e[12..].copy_from_slice(&[f, f, 0.5, 0.5]);
        e
    }

    /// OpenGL projection (near 0.1, far 1000, square aspect), camera space → clip space.
    pub fn projection(&self) -> Mat4 {
        Mat4::perspective_rh_gl((self.fov_deg as f64).to_radians() as f32, 1.0, 0.1, 1000.0)
    }

    /// The radius of the largest sphere about the world origin that lies inside this camera's
    /// view frustum with its half-angle shrunk by the fraction `margin` (0.05: 5 %); 0 when the
    /// origin is not in front of the camera. With the origin at (x, y, −d) in camera space and
    /// half-angle θ, that is min over the four side planes of the distance d·sinθ − |x or y|·cosθ.
    pub fn inscribed_radius(&self, margin: f32) -> f32 {
        let o = self.w2c() * Vec4::W;
        let half = (self.fov_deg as f64).to_radians() * 0.5 * (1.0 - margin as f64);
        let lateral = o.x.abs().max(o.y.abs()) as f64;
        ((-o.z as f64) * half.sin() - lateral * half.cos()).max(0.0) as f32
    }

    /// World → clip space.
    pub fn view_proj(&self) -> Mat4 {
        self.projection() * self.w2c()
    }

    /// The world-space ray through pixel (px, py) of a `res`×`res` image (pixel centres at +0.5,
    /// row 0 at the top): (origin, unit direction).
    pub fn ray(&self, px: f32, py: f32, res: u32) -> (Vec3, Vec3) {
        let f = self.focal();
        let u = (px + 0.5) / res as f32 - 0.5;
        let v = 0.5 - (py + 0.5) / res as f32;
        let d_cam = Vec3::new(u / f, v / f, -1.0).normalize();
        let d = (self.c2w * d_cam.extend(0.0)).truncate().normalize();
        (self.position(), d)
    }
}

/// A named set of cameras: what a reconstruction's inputs or an evaluation's renders use.
#[derive(Clone, Debug, PartialEq)]
pub enum ViewSet {
    /// The DiMeR demo: azimuth 0/90/180/270, elevation 5°, radius 3.5, fov 30°.
    Demo4,
    /// zero123++ v1.2 outputs: azimuth 30…330 step 60, elevation 20/−10 alternating, radius 4.0, fov 30°.
    Zero123pp,
    /// The 8 evaluation views: azimuth 0…315 step 45, elevation 20/−10 alternating, radius 4.0,
    /// fov 30° (our protocol; the paper does not specify its 8 views).
    Eval8,
    /// N views with azimuth U(0,360), elevation U(−60,60), radius 4.0, fov 30°, from a seed.
    Random { n: usize, seed: u64 },
}

impl ViewSet {
    pub fn cameras(&self) -> Vec<Camera> {
        match self {
            ViewSet::Demo4 => [0.0, 90.0, 180.0, 270.0].iter().map(|&a| Camera::orbit(a, 5.0, 3.5, 30.0)).collect(),
            ViewSet::Zero123pp => (0..6)
                .map(|i| Camera::orbit(30.0 + 60.0 * i as f32, if i % 2 == 0 { 20.0 } else { -10.0 }, 4.0, 30.0))
                .collect(),
            ViewSet::Eval8 => (0..8)
                .map(|i| Camera::orbit(45.0 * i as f32, if i % 2 == 0 { 20.0 } else { -10.0 }, 4.0, 30.0))
                .collect(),
            ViewSet::Random { n, seed } => {
                let mut rng = crate::seeded::SplitMix64::new(*seed ^ 0x5DEECE66D);
                let mut next = || rng.uniform();
                (0..*n)
                    .map(|_| {
                        let az = 360.0 * next();
                        let el = -60.0 + 120.0 * next();
                        Camera::orbit(az as f32, el as f32, 4.0, 30.0)
                    })
                    .collect()
            }
        }
    }

    /// Parses `demo4`, `zero123pp`, `eval8` or `random:N[:SEED]`.
    pub fn parse(s: &str) -> Option<ViewSet> {
        match s {
            "demo4" => Some(ViewSet::Demo4),
            "zero123pp" => Some(ViewSet::Zero123pp),
            "eval8" => Some(ViewSet::Eval8),
            _ => {
                let rest = s.strip_prefix("random:")?;
                let mut it = rest.split(':');
                let n = it.next()?.parse().ok()?;
                let seed = it.next().map(|x| x.parse().ok()).unwrap_or(Some(0))?;
                (n > 0).then_some(ViewSet::Random { n, seed })
            }
        }
    }
}

/// Triplane-frame vector → the official render frame (Y-up): (x, y, z) ↦ (y, z, x).
pub fn triplane_to_render(v: Vec3) -> Vec3 {
    Vec3::new(v.y, v.z, v.x)
}

/// Render frame → triplane frame: (a, b, c) ↦ (c, a, b).
pub fn render_to_triplane(v: Vec3) -> Vec3 {
    Vec3::new(v.z, v.x, v.y)
}

/// A world (triplane-frame) normal → the "local" camera-space normal of the Lotus / Kiss3DGen
/// convention: n_l = diag(−1, 1, 1) · R_w2c · n. Encoded images store (n_l + 1)/2.
pub fn world_to_local_normal(cam: &Camera, n_world: Vec3) -> Vec3 {
    let r = Mat3::from_mat4(cam.w2c());
    let c = r * n_world;
    Vec3::new(-c.x, c.y, c.z)
}

/// Inverse of `world_to_local_normal`.
pub fn local_to_world_normal(cam: &Camera, n_local: Vec3) -> Vec3 {
    let r = Mat3::from_mat4(cam.c2w);
    r * Vec3::new(-n_local.x, n_local.y, n_local.z)
}

/// Projects a world point to pixel coordinates (x right, y down) of a `res`² image, with the
/// camera-space depth (distance along −z). `None` behind the camera.
pub fn project(cam: &Camera, p: Vec3, res: u32) -> Option<(f32, f32, f32)> {
    let c = cam.w2c() * Vec4::new(p.x, p.y, p.z, 1.0);
    if c.z >= 0.0 {
        return None;
    }
    let f = cam.focal();
    let u = f * c.x / -c.z + 0.5;
    let v = 0.5 - f * c.y / -c.z;
    Some((u * res as f32, v * res as f32, -c.z))
}
