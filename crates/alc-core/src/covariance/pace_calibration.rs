//! The start-up calibration of a [`Pace`]: each uninterruptible step of a
//! factorization timed once on a generated exploration graph.

use super::pace::{Pace, Step};
use super::{CholeskyAnalysis, Linearization, SparseCholesky, metis};
use crate::graph::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
use nalgebra::{Isometry2, Matrix3, Vector2};
use std::sync::Arc;
use std::time::Instant;

/// Keyframes of the calibration graph whose factor is simplicial, with a
/// loop closure every 10th keyframe: each step takes tens of milliseconds
/// (the pace of long steps, which are the ones refused).
pub const SIMPLICIAL_KEYFRAMES: usize = 20_000;

/// Keyframes of the calibration graph whose factor is supernodal, with a
/// loop closure every 2nd keyframe: the time per value of a supernodal
/// factor varies little with its size, so a smaller graph does.
pub const SUPERNODAL_KEYFRAMES: usize = 5_000;

/// A planar lawnmower exploration of `n` keyframes 0.2 m apart in lanes
/// 40 m long, with odometry and a loop closure from every `every`-th
/// keyframe to the one beside it in the previous lane, all with the same
/// information (0.05 m, 0.02 rad standard deviations). With `every` 10 it
/// is the shape of the adversarial Neighbor D-optimality request, whose
/// factor faer computes column by column; with 2, faer computes it by
/// supernodes.
pub fn lawnmower(n: usize, every: usize) -> PoseGraph {
    let (side, spacing) = (40.0, 0.2);
    let per_lane = (side / spacing) as usize + 1;
    let keyframes = (0..n)
        .map(|k| {
            let (lane, step) = (k / per_lane, k % per_lane);
            let along = step as f64 * spacing;
            let x = if lane % 2 == 0 { along } else { side - along };
            let pose = Pose::Planar(Isometry2::new(Vector2::new(x, lane as f64 * 0.5), 0.0));
            Keyframe { id: k as u64 + 1, pose, view_score: 0.8 }
        })
        .collect();
    let information = Information::Planar(Matrix3::from_diagonal(&nalgebra::Vector3::new(400.0, 400.0, 2500.0)));
    let edge = |from, to, kind| GraphEdge { information: Some(information.clone()), ..GraphEdge::new(from, to, kind) };
    let mut edges: Vec<GraphEdge> = (1..n).map(|k| edge(k - 1, k, EdgeKind::Odometry)).collect();
    for k in (per_lane..n).step_by(every.max(1)) {
        let (lane, step) = (k / per_lane, k % per_lane);
        edges.push(edge((lane - 1) * per_lane + (per_lane - 1 - step), k, EdgeKind::LoopClosure));
    }
    PoseGraph::new(keyframes, edges, n.saturating_sub(1)).expect("indices in range")
}

/// Times each step once and records it in `pace`: the ordering (METIS,
/// whatever the size), the analysis with it and the simplicial numeric
/// factorization on [`lawnmower`]`(`[`SIMPLICIAL_KEYFRAMES`]`, 10)`; the
/// analysis and the supernodal numeric factorization on
/// [`lawnmower`]`(`[`SUPERNODAL_KEYFRAMES`]`, 2)`. A fraction of a second
/// of one core.
pub fn calibrate(pace: &Pace) {
    calibrate_on(pace, SIMPLICIAL_KEYFRAMES, 10, true);
    calibrate_on(pace, SUPERNODAL_KEYFRAMES, 2, false);
}

fn calibrate_on(pace: &Pace, keyframes: usize, every: usize, ordering: bool) {
    if keyframes < 2 {
        return;
    }
    let graph = lawnmower(keyframes, every);
    let Ok(lin) = Linearization::new(&graph, &vec![true; keyframes]) else { return };
    let neighbours = lin.block_neighbours();
    let ordering_units = Step::ordering_units(lin.blocks, neighbours.iter().map(Vec::len).sum());
    let start = Instant::now();
    let Some((forward, inverse)) = metis::nested_dissection(lin.blocks, lin.dim, neighbours) else { return };
    if ordering {
        pace.observe(Step::Ordering, ordering_units, start.elapsed());
    }
    let analysis_units = Step::analysis_units(lin.upper.compute_nnz(), lin.upper.ncols());
    let start = Instant::now();
    let Ok(analysis) = CholeskyAnalysis::with_ordering(&lin.upper, &forward, &inverse) else { return };
    pace.observe(Step::Analysis, analysis_units, start.elapsed());
    let (numeric, numeric_units) = Step::numeric(&analysis.cost());
    let start = Instant::now();
    if SparseCholesky::factor_with(&lin.upper, Arc::new(analysis)).is_ok() {
        pace.observe(numeric, numeric_units, start.elapsed());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Cancel;
    use crate::covariance::CovarianceError;
    use std::time::Duration;

    #[test]
    fn the_cost_of_a_dense_three_by_three_factor() {
        // Two keyframes, the first anchored: one dense 3 × 3 block. Its L
        // has 6 values; its columns hold 3, 2 and 1 of them: 3² + 2² + 1²
        // = 14 multiply-adds when simplicial, or one supernode of w = 3, r
        // = 0: 3³/3 = 9.
        let graph = lawnmower(2, 10);
        let lin = Linearization::new(&graph, &[true, true]).unwrap();
        assert_eq!(lin.blocks, 1, "the first keyframe is the anchor");
        let analysis = CholeskyAnalysis::new(&lin.upper).unwrap();
        let cost = analysis.cost();
        assert_eq!(cost.values, 6);
        assert!(cost.flops == 9.0 + 4.0 + 1.0 || (cost.supernodes == 1 && (cost.flops - 9.0).abs() < 1e-12), "{cost:?}");
    }

    #[test]
    fn a_factorization_that_would_end_after_the_deadline_is_not_started() {
        let graph = lawnmower(3_000, 10);
        let lin = Linearization::new(&graph, &vec![true; 3_000]).unwrap();
        let cancel = Cancel::with_deadline(Instant::now() + Duration::from_secs(60));
        // A pace that knows nothing refuses nothing, and learns the steps
        // that took 2 ms or more.
        let pace = Pace::new();
        assert!(lin.factor_paced(None, &cancel, &pace).is_ok());
        // Taught that a numeric unit takes a millisecond: the factor's
        // hundreds of thousands of units would take minutes.
        let slow = Pace::new();
        let (numeric, _) = Step::numeric(&CholeskyAnalysis::new(&lin.upper).unwrap().cost());
        slow.observe(numeric, 2.0, Duration::from_millis(2));
        let before = Instant::now();
        match lin.factor_paced(None, &cancel, &slow) {
            Err(CovarianceError::WouldOverrun { step, predicted, left, variables }) if step == numeric => {
                assert!(predicted > Duration::from_secs(60), "{predicted:?}");
                assert!(left <= Duration::from_secs(60) && left > Duration::from_secs(50), "{left:?}");
                assert_eq!(variables, 3 * lin.blocks);
            }
            other => panic!("{other:?}"),
        }
        assert!(before.elapsed() < Duration::from_secs(60));
        // Without a deadline it factors.
        assert!(lin.factor_paced(None, &Cancel::new(), &slow).is_ok());
        // A set flag still wins over the pace.
        let cancelled = Cancel::with_deadline(Instant::now() + Duration::from_secs(60));
        cancelled.cancel();
        assert_eq!(lin.factor_paced(None, &cancelled, &slow).unwrap_err(), CovarianceError::Cancelled);
    }

    #[test]
    fn calibration_observes_every_step() {
        let pace = Pace::new();
        calibrate(&pace);
        assert!(pace.is_calibrated(), "{pace:?}");
        calibrate_on(&pace, 1, 10, true);
    }
}
