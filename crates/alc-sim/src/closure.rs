//! Loop-closure detection as the real systems of [`crate::robot`] do it:
//! which older keyframe, if any, the SLAM closes a loop with when a new
//! keyframe arrives.
//!
//! The detector sees what the SLAM sees: each keyframe's estimated pose,
//! what its sensor saw, and the graph's edges. The true poses enter only
//! where the real system's test depends on what is physically there: the
//! visual features a view shares with an old one (visual), and whether the
//! scan matcher, searching its window around the estimate, finds the true
//! alignment and how well the two scans overlap there (laser).
//!
//! Cost per keyframe, `F` the features in view, `S` the keyframes that
//! saw them, `C` the keyframes within the search distance, `H` hits per
//! scan: visual `O(F·S)` through an inverted index from feature to
//! keyframes; laser `O(C + chain·H)` through a spatial hash of estimated
//! positions (rebuilt in `O(n)` after an optimization moved them).

use crate::robot::{ClosureModel, LaserClosure, VisualClosure};
use alc_core::Point2;
use nalgebra::Isometry2;
use std::collections::{HashMap, HashSet};

/// What the detector needs of a keyframe.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// The SLAM's estimate.
    pub estimate: &'a Isometry2<f64>,
    /// Where the keyframe really was.
    pub truth: &'a Isometry2<f64>,
    /// Ids of the visual features in view, sorted, distinct.
    pub features: &'a [u32],
    /// The scan's hit points in the sensor frame.
    pub hits: &'a [Point2],
}

/// A loop-closure detector for one run.
#[derive(Clone, Debug)]
pub enum Detector {
    /// ORB-SLAM2-style ([`VisualClosure`]).
    Visual(VisualDetector),
    /// slam_toolbox-style ([`LaserClosure`]).
    Laser(LaserDetector),
}

impl Detector {
    /// A detector for `model` with no keyframes yet.
    pub fn new(model: ClosureModel) -> Self {
        match model {
            ClosureModel::Visual(m) => Detector::Visual(VisualDetector::new(m)),
            ClosureModel::Laser(m) => Detector::Laser(LaserDetector::new(m)),
        }
    }

    /// Keyframe `k` was just added (with its odometry edge from `k − 1`,
    /// if any); `views(j)` is keyframe `j` for `j <= k`. Returns the older
    /// keyframe it closes a loop with, if the SLAM accepts one.
    pub fn observe<'v>(&mut self, k: usize, views: &dyn Fn(usize) -> View<'v>) -> Option<usize> {
        match self {
            Detector::Visual(d) => d.observe(k, views),
            Detector::Laser(d) => d.observe(k, views),
        }
    }

    /// A loop-closure edge `from`–`to` joined the graph.
    pub fn linked(&mut self, from: usize, to: usize) {
        if let Detector::Laser(d) = self {
            d.link(from, to);
        }
        if let Detector::Visual(d) = self {
            d.fused(to);
        }
    }

    /// An optimization moved the estimates of keyframes `0..n`.
    pub fn moved<'v>(&mut self, n: usize, views: &dyn Fn(usize) -> View<'v>) {
        if let Detector::Laser(d) = self {
            d.reindex(n, views);
        }
    }
}

/// See [`VisualClosure`].
#[derive(Clone, Debug)]
pub struct VisualDetector {
    model: VisualClosure,
    /// Feature → the keyframes that saw it, ascending.
    sightings: HashMap<u32, Vec<usize>>,
    /// Feature → the last keyframe that saw it before it came back into
    /// view after at least `revisit_gap` keyframes away, while it has stayed
    /// in view since (within `revisit_gap` keyframes each time).
    refound_from: HashMap<u32, usize>,
    /// The candidate of the previous keyframe's detection and how many
    /// consecutive keyframes have had consistent ones.
    streak: Option<(usize, usize)>,
    last_loop: Option<usize>,
}

impl VisualDetector {
    fn new(model: VisualClosure) -> Self {
        Self { model, sightings: HashMap::new(), refound_from: HashMap::new(), streak: None, last_loop: None }
    }

    fn observe<'v>(&mut self, k: usize, views: &dyn Fn(usize) -> View<'v>) -> Option<usize> {
        let gap = self.model.revisit_gap.max(1);
        // Update the episodes: a feature back after `gap` keyframes away is
        // re-found from its last sighting; one that was away for `gap`
        // since its last sighting ends its episode.
        let current = views(k);
        for &f in current.features {
            let seen = self.sightings.entry(f).or_default();
            match seen.last() {
                Some(&last) if k - last >= gap => {
                    self.refound_from.insert(f, last);
                }
                Some(_) => {}
                None => {
                    self.refound_from.remove(&f);
                }
            }
            seen.push(k);
        }
        // Candidates: keyframes that saw re-found features in view now, up to
        // the sighting before the gap; each scored by how many it shares.
        let mut shared: HashMap<usize, usize> = HashMap::new();
        for &f in current.features {
            let Some(&until) = self.refound_from.get(&f) else { continue };
            for &j in &self.sightings[&f] {
                if j > until {
                    break;
                }
                *shared.entry(j).or_default() += 1;
            }
        }
        let best = shared.into_iter().filter(|&(_, n)| n >= self.model.min_shared).max_by_key(|&(j, n)| (n, j));
        let Some((j, _)) = best else {
            self.streak = None;
            return None;
        };
        // Consistent with the previous keyframe's candidate when the two
        // candidates saw a feature in common (they are covisible).
        let count = match self.streak {
            Some((prev, n)) if covisible(views(prev).features, views(j).features) => n + 1,
            _ => 1,
        };
        self.streak = Some((j, count));
        let rested = self.last_loop.is_none_or(|l| k >= l + self.model.min_keyframes_since_loop);
        if count >= self.model.consistency && rested {
            self.streak = None;
            self.last_loop = Some(k);
            return Some(j);
        }
        None
    }

    /// After a loop closure at keyframe `k` the matched features are fused
    /// with their old map points: they are tracked, not re-found.
    fn fused(&mut self, _k: usize) {
        self.refound_from.clear();
    }
}

/// Whether two sorted feature lists share an element.
fn covisible(a: &[u32], b: &[u32]) -> bool {
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => return true,
        }
    }
    false
}

/// See [`LaserClosure`].
#[derive(Clone, Debug)]
pub struct LaserDetector {
    model: LaserClosure,
    /// Cell of `search_distance` → keyframes whose estimate is in it.
    index: HashMap<(i64, i64), Vec<usize>>,
    /// The graph's edges, both ways.
    neighbours: Vec<Vec<usize>>,
}

impl LaserDetector {
    fn new(model: LaserClosure) -> Self {
        Self { model, index: HashMap::new(), neighbours: Vec::new() }
    }

    fn cell(&self, p: &Isometry2<f64>) -> (i64, i64) {
        let s = self.model.search_distance.max(1e-3);
        ((p.translation.x / s).floor() as i64, (p.translation.y / s).floor() as i64)
    }

    fn link(&mut self, a: usize, b: usize) {
        let n = a.max(b) + 1;
        if self.neighbours.len() < n {
            self.neighbours.resize(n, Vec::new());
        }
        self.neighbours[a].push(b);
        self.neighbours[b].push(a);
    }

    fn reindex<'v>(&mut self, n: usize, views: &dyn Fn(usize) -> View<'v>) {
        self.index.clear();
        for k in 0..n {
            let c = self.cell(views(k).estimate);
            self.index.entry(c).or_default().push(k);
        }
    }

    fn observe<'v>(&mut self, k: usize, views: &dyn Fn(usize) -> View<'v>) -> Option<usize> {
        if k > 0 {
            self.link(k - 1, k);
        } else if self.neighbours.is_empty() {
            self.neighbours.push(Vec::new());
        }
        let current = views(k);
        let here = current.estimate;
        let c = self.cell(here);
        self.index.entry(c).or_default().push(k);
        let m = &self.model;
        let near = |v: View| (v.estimate.translation.vector - here.translation.vector).norm() <= m.search_distance;
        // FindNearLinkedScans, as FindPossibleLoopClosure calls it: through
        // the graph, the scans within the search distance of this one.
        let mut linked = HashSet::from([k]);
        let mut stack = vec![k];
        while let Some(a) = stack.pop() {
            for &b in &self.neighbours[a] {
                let close = (views(b).estimate.translation.vector - here.translation.vector).norm() <= m.search_distance;
                if close && linked.insert(b) {
                    stack.push(b);
                }
            }
        }
        let mut candidates: Vec<usize> = Vec::new();
        for di in -1..=1 {
            for dj in -1..=1 {
                if let Some(ks) = self.index.get(&(c.0 + di, c.1 + dj)) {
                    candidates.extend(ks.iter().copied().filter(|&j| j < k && !linked.contains(&j) && near(views(j))));
                }
            }
        }
        candidates.sort_unstable();
        candidates.dedup();
        // Chains of consecutive scans, oldest first; the first that matches
        // closes the loop (TryCloseLoop takes the first chain that passes).
        let mut start = 0;
        while start < candidates.len() {
            let mut end = start + 1;
            while end < candidates.len() && candidates[end] == candidates[end - 1] + 1 {
                end += 1;
            }
            let chain = &candidates[start..end];
            start = end;
            if chain.len() < m.min_chain {
                continue;
            }
            let reference = *chain
                .iter()
                .min_by(|&&a, &&b| {
                    let da = (views(a).estimate.translation.vector - here.translation.vector).norm();
                    let db = (views(b).estimate.translation.vector - here.translation.vector).norm();
                    da.total_cmp(&db)
                })
                .expect("a chain is not empty");
            if in_window(m, &views(reference), &current) && response(m, chain.iter().map(|&j| views(j)), &current) > m.min_response {
                return Some(reference);
            }
        }
        None
    }
}

/// Whether the scan matcher, searching `model`'s window around the
/// estimated pose of `current` relative to `reference`, can find the true
/// alignment: the pose that puts `current` where it truly is relative to
/// `reference` is within ±`window_half` in x and y and ±`window_angle` of
/// the estimate.
fn in_window(model: &LaserClosure, reference: &View, current: &View) -> bool {
    let aligned = reference.estimate * reference.truth.inv_mul(current.truth);
    let d = aligned.translation.vector - current.estimate.translation.vector;
    let turn = (aligned.rotation * current.estimate.rotation.inverse()).angle();
    d.x.abs() <= model.window_half && d.y.abs() <= model.window_half && turn.abs() <= model.window_angle
}

/// Karto's correlation response at the true alignment: the chain's hits
/// rasterized at `resolution` with a Gaussian smear of `smear`, read at the
/// current scan's hits, averaged (1 when every hit lands in a cell the
/// chain hit, 0 when none is near one).
fn response<'v>(model: &LaserClosure, chain: impl Iterator<Item = View<'v>>, current: &View) -> f64 {
    let r = model.resolution.max(1e-6);
    let key = |p: Point2| ((p.x / r).floor() as i64, (p.y / r).floor() as i64);
    let mut cells = HashSet::new();
    for v in chain {
        for h in v.hits {
            cells.insert(key(v.truth * h));
        }
    }
    if current.hits.is_empty() {
        return 0.0;
    }
    let reach = (2.0 * model.smear / r).ceil() as i64;
    let kernel = |di: i64, dj: i64| (-((di * di + dj * dj) as f64) * r * r / (2.0 * model.smear * model.smear)).exp();
    let mut total = 0.0;
    for h in current.hits {
        let (i, j) = key(current.truth * h);
        let mut best = 0.0f64;
        for dj in -reach..=reach {
            for di in -reach..=reach {
                if cells.contains(&(i + di, j + dj)) {
                    best = best.max(kernel(di, dj));
                }
            }
        }
        total += best;
    }
    total / current.hits.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    fn pose(x: f64, y: f64, yaw: f64) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(x, y), yaw)
    }

    struct Frames {
        estimates: Vec<Isometry2<f64>>,
        truths: Vec<Isometry2<f64>>,
        features: Vec<Vec<u32>>,
        hits: Vec<Vec<Point2>>,
    }

    impl Frames {
        fn view(&self, k: usize) -> View<'_> {
            View { estimate: &self.estimates[k], truth: &self.truths[k], features: &self.features[k], hits: &self.hits[k] }
        }
    }

    /// A robot that sees features {1, 2, 3} for 3 keyframes, then features
    /// of its own for `away` keyframes, then {1, 2, 3} again.
    fn revisit(away: usize, again: usize) -> Frames {
        let mut features = vec![vec![1, 2, 3]; 3];
        features.extend((0..away).map(|i| vec![100 + i as u32]));
        features.extend(std::iter::repeat_n(vec![1, 2, 3], again));
        let n = features.len();
        Frames {
            estimates: (0..n).map(|k| pose(k as f64, 0.0, 0.0)).collect(),
            truths: (0..n).map(|k| pose(k as f64, 0.0, 0.0)).collect(),
            features,
            hits: vec![Vec::new(); n],
        }
    }

    fn run(d: &mut Detector, f: &Frames) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for k in 0..f.features.len() {
            if let Some(j) = d.observe(k, &|i| f.view(i)) {
                out.push((k, j));
                d.linked(j, k);
            }
        }
        out
    }

    #[test]
    fn visual_closes_on_the_third_consistent_keyframe_after_a_real_absence() {
        let m = VisualClosure::ORB_SLAM2;
        // Away 12 keyframes (≥ the gap of 10), back for 3: the third
        // keyframe back (index 3 + 12 + 2 = 17) closes with the last old
        // keyframe that saw the features (2).
        let mut d = Detector::new(ClosureModel::Visual(m));
        assert_eq!(run(&mut d, &revisit(12, 3)), vec![(17, 2)]);
        // Back for only 2 keyframes: not consistent enough.
        let mut d = Detector::new(ClosureModel::Visual(m));
        assert_eq!(run(&mut d, &revisit(12, 2)), vec![]);
        // Away only 5 keyframes: still tracked, no loop.
        let mut d = Detector::new(ClosureModel::Visual(m));
        assert_eq!(run(&mut d, &revisit(5, 6)), vec![]);
        // Two shared features are not a verified match.
        let mut f = revisit(12, 3);
        for v in f.features.iter_mut().skip(15) {
            v.pop();
        }
        let mut d = Detector::new(ClosureModel::Visual(m));
        assert_eq!(run(&mut d, &f), vec![]);
    }

    #[test]
    fn visual_ignores_the_estimate_entirely() {
        let mut f = revisit(12, 3);
        for (k, e) in f.estimates.iter_mut().enumerate() {
            *e = pose(1e3 * k as f64, -5e2, k as f64);
        }
        let mut d = Detector::new(ClosureModel::Visual(VisualClosure::ORB_SLAM2));
        assert_eq!(run(&mut d, &f), vec![(17, 2)]);
    }

    #[test]
    fn visual_waits_ten_keyframes_between_loops() {
        let m = VisualClosure::ORB_SLAM2;
        let mut d = Detector::new(ClosureModel::Visual(m));
        // Back for 20 keyframes: one closure at 17; after it the features
        // are fused and nothing else is re-found.
        assert_eq!(run(&mut d, &revisit(12, 20)), vec![(17, 2)]);
    }

    /// A wall of hits along y = 2 m from x = 0 to 6 m, seen from a robot
    /// driving along y = 0 out and back: keyframes every 0.5 m.
    fn corridor(est_offset: Isometry2<f64>) -> Frames {
        let mut truths: Vec<Isometry2<f64>> = (0..13).map(|k| pose(0.5 * k as f64, 0.0, 0.0)).collect();
        // A detour of 5 keyframes far away, so that the way back's first
        // keyframes do not continue the way out's chain.
        truths.extend((0..5).map(|k| pose(100.0 + 0.5 * k as f64, 0.0, 0.0)));
        truths.extend((0..13).map(|k| pose(6.0 - 0.5 * k as f64, 0.0, std::f64::consts::PI)));
        let n = truths.len();
        // Out exactly, back with the estimate shifted by `est_offset`.
        let estimates = truths.iter().enumerate().map(|(k, t)| if k < 18 { *t } else { est_offset * t }).collect();
        let wall: Vec<Point2> = (0..=120).map(|i| Point2::new(0.05 * i as f64, 2.0)).collect();
        let hits = truths.iter().map(|t| wall.iter().map(|w| t.inverse_transform_point(w)).filter(|p| p.coords.norm() < 3.5).collect()).collect();
        Frames { estimates, truths, features: vec![Vec::new(); n], hits }
    }

    #[test]
    fn laser_closes_inside_the_window_and_not_outside() {
        let m = LaserClosure::SLAM_TOOLBOX;
        // Drift of 1 m: within ±4 m, the match finds the truth.
        let mut d = Detector::new(ClosureModel::Laser(m));
        let found = run(&mut d, &corridor(pose(1.0, 0.5, 0.1)));
        assert!(!found.is_empty(), "no closure within the window");
        let (k, j) = found[0];
        assert!(k >= 18 && j < 13, "{found:?}");
        // Heading drift of 0.4 rad about the start: outside ±0.349 rad.
        let mut d = Detector::new(ClosureModel::Laser(m));
        assert_eq!(run(&mut d, &corridor(pose(0.0, 0.0, 0.4))), vec![]);
        // Estimated 3.5 m away: no candidate within 3 m.
        let mut d = Detector::new(ClosureModel::Laser(m));
        assert_eq!(run(&mut d, &corridor(pose(0.0, 8.0, 0.0))), vec![]);
    }

    #[test]
    fn laser_skips_scans_linked_within_the_search_distance() {
        let m = LaserClosure::SLAM_TOOLBOX;
        let f = corridor(Isometry2::identity());
        // Keyframe 24 is back at x = 3 m, where the 13 keyframes of the way
        // out (x = 0 to 6 m) make a chain within 3 m.
        let at_24 = |link: bool| {
            let mut d = Detector::new(ClosureModel::Laser(m));
            for k in 0..24 {
                d.observe(k, &|i| f.view(i));
            }
            if link {
                // A loop edge from keyframe 20 (x = 5 m, 2 m from 24) to
                // the way out's keyframe 10 (x = 5 m).
                d.linked(10, 20);
            }
            d.observe(24, &|i| f.view(i))
        };
        assert!(at_24(false).is_some(), "unlinked, the chain closes a loop");
        // Linked through 23, 22, 21, 20 and 10, all within 3 m: the whole
        // way out is near-linked (FindNearLinkedScans at
        // loop_search_maximum_distance), so nothing is left to close with.
        assert_eq!(at_24(true), None);
    }

    #[test]
    fn laser_needs_overlapping_structure() {
        let m = LaserClosure::SLAM_TOOLBOX;
        let mut f = corridor(Isometry2::identity());
        // On the way back the wall is gone: another wall at y = -2 m.
        let other: Vec<Point2> = (0..=120).map(|i| Point2::new(0.05 * i as f64, -2.0)).collect();
        for k in 18..f.truths.len() {
            let t = f.truths[k];
            f.hits[k] = other.iter().map(|w| t.inverse_transform_point(w)).filter(|p| p.coords.norm() < 3.5).collect();
        }
        let mut d = Detector::new(ClosureModel::Laser(m));
        assert_eq!(run(&mut d, &f), vec![]);
    }

    #[test]
    fn the_response_is_karto_s_smeared_overlap() {
        let m = LaserClosure::SLAM_TOOLBOX;
        let id = Isometry2::identity();
        let hits = [Point2::new(1.0125, 0.0125)];
        let old = View { estimate: &id, truth: &id, features: &[], hits: &hits };
        // The same cell: 1. One cell over (5 cm): exp(−0.05²/(2·0.03²)) = 0.2494.
        let same = [Point2::new(1.02, 0.02)];
        let next = [Point2::new(1.0625, 0.0125)];
        let far = [Point2::new(2.0, 0.0)];
        let r = |h: &[Point2]| response(&m, [old].into_iter(), &View { estimate: &id, truth: &id, features: &[], hits: h });
        assert!((r(&same) - 1.0).abs() < 1e-12);
        assert!((r(&next) - (-0.0025f64 / 0.0018).exp()).abs() < 1e-12, "{}", r(&next));
        assert_eq!(r(&far), 0.0);
    }
}
