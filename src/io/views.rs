//! The views file (`cameras.json`): the cameras of a rendered view set, written by
//! `render::gt::write_views` and read by `dimer reconstruct` (and by tools/*.py through the same
//! keys), plus reading the per-view images it names.
//!
//! Only `views[*].embedding` (16 numbers: the c2w rows 0-2 flattened, then fx, fy, cx, cy as
//! DiMeR's camera embedding) is required when reading; everything else is provenance for people
//! and tools. A view's file stem is its `name`, else `view_NN` from its `index` or position.

use super::image::{self, Image};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The whole file. Field order is the on-disk key order.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ViewsFile {
    /// The mesh that was rendered, as given on the command line.
    #[serde(default)]
    pub mesh: String,
    /// The transform from the mesh file's frame to the triplane frame, in words.
    #[serde(default)]
    pub transform: String,
    /// DiMeR's normalisation, p ← (p − center)·scale; `null` when the file was kept as is.
    #[serde(default)]
    pub normalize_center: Option<[f32; 3]>,
    #[serde(default)]
    pub normalize_scale: Option<f32>,
    /// `dimer render --frame fit`: the prepared mesh was then scaled about the origin by this
    /// factor (≤ 1); divide a reconstruction by it to return to the normalised frame. Absent (old
    /// files, `--frame box`): 1, see [`ViewsFile::frame_scale`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_scale: Option<f32>,
    /// Output side in pixels and supersampling factor of the renders.
    #[serde(default)]
    pub resolution: Option<u32>,
    #[serde(default)]
    pub supersampling: Option<u32>,
    /// Conventions of the renders, in words (`ViewsFile::new` fills in dimer's).
    #[serde(default)]
    pub world_frame: String,
    #[serde(default)]
    pub normal_world_frame: String,
    #[serde(default)]
    pub normal_local: String,
    #[serde(default)]
    pub depth: String,
    #[serde(default)]
    pub matrices: String,
    pub views: Vec<View>,
}

/// One view. Matrices are row-major 4×4.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct View {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub azimuth_deg: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elevation_deg: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fov_deg: Option<f32>,
    /// DiMeR's 16-d camera embedding.
    pub embedding: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c2w: Option<[[f32; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w2c: Option<[[f32; 4]; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub projection: Option<[[f32; 4]; 4]>,
    /// Metres per step of the 16-bit `_depth.png` / `_zdepth.png`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_png_scale: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zdepth_png_scale: Option<f32>,
}

/// A view as a consumer needs it: its file stem and its validated embedding.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewEntry {
    pub name: String,
    pub embedding: [f32; 16],
}

impl ViewsFile {
    /// A file with dimer's conventions spelled out and no views yet.
    pub fn new(mesh: String, transform: String) -> ViewsFile {
        ViewsFile {
            mesh,
            transform,
            world_frame: "triplane (Z-up); cameras are OpenGL (x right, y up, z backward)".into(),
            normal_world_frame: "render frame (y_t, z_t, x_t), encoded (n+1)/2, white background".into(),
            normal_local: "n_l = diag(-1,1,1) R_w2c n, encoded (n_l+1)/2".into(),
            depth: "depth = Euclidean distance to the camera centre, zdepth = camera-space depth; PNG value * scale, 0 = background".into(),
            matrices: "row-major 4x4; projection is OpenGL (near 0.1, far 1000)".into(),
            ..Default::default()
        }
    }

    /// The framing factor of the renders: `frame_scale`, or 1 when the file has none.
    pub fn frame_scale(&self) -> f32 {
        self.frame_scale.unwrap_or(1.0)
    }

    /// Reads and validates a views file: valid JSON with a non-empty `views` array whose every
    /// `embedding` has 16 finite numbers. Errors name the file and the view.
    pub fn read(path: impl AsRef<Path>) -> Result<ViewsFile> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file: ViewsFile = serde_json::from_str(&text).map_err(|e| {
            use serde_json::error::Category;
            match e.classify() {
                Category::Data => Error::format(path, format!("not a views file: {e}")),
                _ => Error::format(path, format!("not valid JSON: {e}")),
            }
        })?;
        file.entries(path)?;
        Ok(file)
    }

    /// Each view's stem and embedding, checked; `path` names the file in errors.
    pub fn entries(&self, path: &Path) -> Result<Vec<ViewEntry>> {
        if self.views.is_empty() {
            return Err(Error::format(path, "`views` is empty"));
        }
        self.views
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let e = &v.embedding;
                let embedding: [f32; 16] = e.as_slice().try_into().map_err(|_| {
                    Error::format(path, format!("view {i}: `embedding` has {} values, expected 16", e.len()))
                })?;
                if let Some(k) = embedding.iter().position(|x| !x.is_finite()) {
                    return Err(Error::format(path, format!("view {i}: embedding[{k}] is not finite")));
                }
                let name = v.name.clone().unwrap_or_else(|| format!("view_{:02}", v.index.unwrap_or(i)));
                Ok(ViewEntry { name, embedding })
            })
            .collect()
    }

    /// Writes the file atomically, pretty-printed.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut json = serde_json::to_vec_pretty(self).map_err(|e| Error::format(path, format!("JSON: {e}")))?;
        json.push(b'\n');
        super::fs::write_file(path, &json)
    }
}

/// The views of a views file as consumers need them (`ViewsFile::read`, then `entries`).
pub fn read_cameras(path: impl AsRef<Path>) -> Result<Vec<ViewEntry>> {
    let path = path.as_ref();
    ViewsFile::read(path)?.entries(path)
}

/// Reads one image per view from `dir` (`NAME_SUFFIX.png`) as RGB (alpha composited over
/// white): all must exist, be square and have the same size. Errors name the file.
pub fn read_images(dir: &Path, views: &[ViewEntry], suffix: &str) -> Result<Vec<Image>> {
    if !dir.is_dir() {
        return Err(Error::format(dir, "not a folder"));
    }
    let mut out: Vec<Image> = Vec::new();
    for v in views {
        let p = dir.join(format!("{}_{suffix}.png", v.name));
        if !p.is_file() {
            return Err(Error::format(&p, "missing view image"));
        }
        let img = image::load(&p)?.to_rgb();
        if let Some(first) = out.first() {
            if (img.width, img.height) != (first.width, first.height) {
                return Err(Error::format(
                    &p,
                    format!(
                        "{}×{} but {} is {}×{}: all views must have the same size",
                        img.width, img.height, views[0].name, first.width, first.height
                    ),
                ));
            }
        }
        if img.width != img.height {
            return Err(Error::format(&p, format!("{}×{} is not square", img.width, img.height)));
        }
        out.push(img);
    }
    Ok(out)
}

/// Reads the foreground mask of each view (`NAME_mask.png` in `dir`, grey; colour is reduced to
/// luma) as [H·W] values in [0, 1]; each must match the size of its view's image in `like`.
pub fn read_masks(dir: &Path, views: &[ViewEntry], like: &[Image]) -> Result<Vec<Vec<f32>>> {
    views
        .iter()
        .zip(like)
        .map(|(v, img)| {
            let p = dir.join(format!("{}_mask.png", v.name));
            if !p.is_file() {
                return Err(Error::format(&p, "missing mask"));
            }
            let m = image::load(&p)?.to_gray();
            if (m.width, m.height) != (img.width, img.height) {
                return Err(Error::format(
                    &p,
                    format!("mask is {}×{}, the view's image {}×{}", m.width, m.height, img.width, img.height),
                ));
            }
            Ok(m.data)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_minimal_file_reads_and_names_default_to_the_index() {
        let d = std::env::temp_dir().join(format!("dimer-io-views-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("cameras.json");
        let emb: Vec<String> = (0..16).map(|k| format!("{k}.5")).collect();
        let e = emb.join(", ");
        std::fs::write(&p, format!(r#"{{"views": [{{"embedding": [{e}]}}, {{"index": 7, "embedding": [{e}]}}]}}"#))
            .unwrap();
        let f = ViewsFile::read(&p).unwrap();
        assert_eq!(f.frame_scale(), 1.0, "absent frame_scale reads as 1");
        let v = f.entries(&p).unwrap();
        assert_eq!(v[0].name, "view_00");
        assert_eq!(v[1].name, "view_07");
        assert_eq!(v[1].embedding[3], 3.5);
        // Written and read back: the same content.
        let q = d.join("again.json");
        f.write(&q).unwrap();
        assert_eq!(ViewsFile::read(&q).unwrap(), f);
        assert!(!std::fs::read_to_string(&q).unwrap().contains("frame_scale"), "None is not written");
        let fit = ViewsFile { frame_scale: Some(0.75), ..f.clone() };
        fit.write(&q).unwrap();
        assert_eq!(ViewsFile::read(&q).unwrap().frame_scale(), 0.75);
        for (text, want) in [
            ("{ nope".to_string(), "not valid JSON"),
            (r#"{"views": []}"#.into(), "`views` is empty"),
            (r#"{"cameras": []}"#.into(), "missing field `views`"),
            (format!(r#"{{"views": [{{"embedding": [{e}]}}, {{"embedding": [1, 2]}}]}}"#), "view 1: `embedding` has 2"),
            (
                format!(r#"{{"views": [{{"embedding": [{}, 1e39]}}]}}"#, emb[..15].join(", ")),
                "embedding[15] is not finite",
            ),
        ] {
            std::fs::write(&p, &text).unwrap();
            let err = ViewsFile::read(&p).unwrap_err().to_string();
            assert!(err.contains("cameras.json") && err.contains(want), "{text}: {err}");
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}
