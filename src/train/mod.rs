//! Training: parameters watched by name, AdamW with saveable state, the paper's losses composed
//! from taped ops, and the geometry branch's training step with checkpoint and resume.
//!
//! Landed so far: the geometry branch with the 3-D losses (L_sdf on the grid, L_eik at random
//! points, paper §3.2), the dataset builder and `dimer train`; the rendered losses' building
//! blocks (`render::losses::view_losses`, `losses::{image_loss, light_map_loss}`,
//! `render::diff::render_geometry`) and `dimer fit` (`fit`), which uses them without a network.
//! Wiring the rendered losses into the network's step and the texture branch follow (issue 11).

pub mod collective;
#[cfg(feature = "mpi")]
pub mod collective_mpi;
pub mod data;
pub mod fit;
pub mod fit_views;
pub mod geometry;
pub mod losses;
pub mod optim;
pub mod parallel;
pub mod plot;
pub mod procedural;
pub mod run;
pub mod sample;

use crate::autodiff::{Grads, Tape};
use crate::model::Weights;
use crate::tensor::Tensor;
use crate::Result;

/// The weights as leaves of `tape`: same names and data, new identities (gradients are keyed by
/// them). Build the forward pass from the returned copy.
pub fn watch(tape: &Tape, w: &Weights) -> Result<Weights> {
    let m = w.iter().map(|(n, t)| (n.to_string(), tape.watch(t))).collect();
    Weights::new(w.config.clone(), m, "<watched>")
}

/// (name, gradient) of every watched weight that received a gradient, in name order.
pub fn named_grads(grads: &Grads, watched: &Weights) -> Vec<(String, Tensor)> {
    watched.iter().filter_map(|(n, t)| grads.get(t).map(|g| (n.to_string(), g.clone()))).collect()
}
