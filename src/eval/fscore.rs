//! F-score at a distance threshold τ with the standard precision and recall:
//! precision = #{p : min_g ‖p−g‖ < τ} / |P|, recall = #{g : min_p ‖g−p‖ < τ} / |G|,
//! F1 = 2PR/(P+R) (0 when both are 0). Not kaolin's `f_score`, whose recall is tp/(tp+fn) with
//! tp counted on the prediction side (see docs/metrics.md §2.2).

use super::nn::Nearest;

/// The default threshold, in DiMeR-box units ([-1,1]³).
pub const DEFAULT_TAU: f64 = 0.1;

#[derive(Clone, Copy, Debug)]
pub struct FScore {
    pub tau: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

/// F1@τ from the pred→gt and gt→pred nearest-neighbour passes (squared distances).
pub fn fscore_from(p2g: &Nearest, g2p: &Nearest, tau: f64) -> FScore {
    let frac = |v: &[f32]| v.iter().filter(|&&d| (d as f64).sqrt() < tau).count() as f64 / v.len().max(1) as f64;
    let precision = frac(&p2g.dist2);
    let recall = frac(&g2p.dist2);
    let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
    FScore { tau, precision, recall, f1 }
}
