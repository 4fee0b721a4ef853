//! Evaluation metrics (docs/metrics.md §2, docs/architecture.md §8):
//! seeded area-weighted surface sampling, exact GPU nearest neighbours, Chamfer distance in both
//! published forms, F1@τ, alignment (none / rescale / ICP), PSNR, SSIM, LPIPS and normal-map
//! metrics, and the report `dimer eval` writes.
//!
//! Cross-checked against tools/eval_ref.py (numpy / scipy cKDTree / scikit-image) and
//! tools/lpips_ref.py (numpy LPIPS) in tests/eval.rs.

pub mod baselines;
pub mod chamfer;
pub mod fscore;
pub mod image;
pub mod lpips;
pub mod nn;
pub mod normals;
pub mod report;
pub mod sample;
pub mod sheet;
pub mod texture_quality;

pub use chamfer::{score_points, Align, GeometryScores};
pub use fscore::FScore;
pub use image::{psnr, ssim};
pub use nn::{NnBackend, PointGrid};
pub use sample::{sample_surface, Samples};
