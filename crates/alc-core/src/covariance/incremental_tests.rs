//! The extension of a held factorization against fresh ones: random
//! append sequences in 2D and 3D, and what the policy refactors.

use super::cache::{FactorCache, Factorization};
use super::factored::factored;
use super::incremental::*;
use super::marginals::RelativeSolver;
use super::reduction::{ClosureNoise, log_reduction_scaled};
use super::test_support::{planar, spatial};
use crate::cancel::Cancel;
use crate::graph::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
use nalgebra::{DMatrix, Matrix3, Matrix6};

/// A small linear congruential generator: the sequences are fixed.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        ((self.next() * n as f64) as usize).min(n - 1)
    }
}

fn keyframe(rng: &mut Rng, id: u64, spatial_pose: bool) -> Keyframe {
    let s = id as f64;
    let (x, y) = (3.0 * (0.3 * s).cos() + rng.next(), 3.0 * (0.3 * s).sin() + rng.next());
    if spatial_pose {
        spatial(id, [x, y, 0.3 * rng.next()], [0.2 * rng.next(), -0.1 * rng.next(), 0.3 * s + rng.next()])
    } else {
        planar(id, x, y, 0.3 * s + rng.next())
    }
}

/// An edge with a distinct positive definite information and a
/// measurement slightly off the estimate.
fn edge(rng: &mut Rng, graph: &[Keyframe], from: usize, to: usize, kind: EdgeKind) -> GraphEdge {
    let mut e = GraphEdge::new(from, to, kind);
    let w = 20.0 + 200.0 * rng.next();
    let (a, b) = (&graph[from].pose, &graph[to].pose);
    match (a, b) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let mut z = a.inverse() * b;
            z.translation.vector.x += 0.01 * rng.next();
            e.measurement = Some(Pose::Planar(z));
            e.information = Some(Information::Planar(Matrix3::new(w, 1.0, 0.2, 1.0, 2.0 * w, 0.5, 0.2, 0.5, 10.0 * w)));
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let mut z = a.inverse() * b;
            z.translation.vector.y += 0.01 * rng.next();
            e.measurement = Some(Pose::Spatial(z));
            let mut m = Matrix6::from_diagonal(&nalgebra::Vector6::new(w, 1.5 * w, 2.0 * w, 8.0 * w, 9.0 * w, 10.0 * w));
            m[(0, 1)] = 1.0;
            m[(1, 0)] = 1.0;
            e.information = Some(Information::Spatial(Box::new(m)));
        }
        _ => unreachable!(),
    }
    e
}

/// `log ΔU` (Eq. 6, 3.5 m of travel) and `2^-k Σ_-` for every keyframe
/// against a fresh factorization of `graph`.
fn fresh(graph: &PoseGraph) -> Vec<(DMatrix<f64>, f64)> {
    let n = graph.keyframes().len();
    let f = factored(graph, &vec![true; n], &Cancel::new()).unwrap();
    let mut s = RelativeSolver::new(graph, &f.lin, &f.factor);
    let noise = ClosureNoise::default().diagonal(f.lin.dim, 3.5);
    (0..n)
        .map(|v| {
            let m = s.relative_scaled(graph, &f.lin, &f.factor, v);
            let l = log_reduction_scaled(&m, f.lin.scale_exponent, &noise);
            (m, l)
        })
        .collect()
}

/// Random append sequences in 2D and 3D (keyframes with odometry,
/// loop closures to old keyframes and between old keyframes, the robot
/// at the newest keyframe or an old one): every `Σ_-` and `ΔU` of an
/// extension is the fresh factorization's within 1e-9 relative, the
/// sequences do extend (not refactor), and the policy refactors once
/// the appended blocks exceed [`MAX_EXTENSION_BLOCKS`].
#[test]
fn extensions_answer_what_a_fresh_factorization_answers() {
    let cancel = Cancel::new();
    let (mut extended, mut refactored, mut with_closures) = (0, 0, 0);
    let (mut worst, mut kappa) = (0.0f64, 0.0f64);
    for seed in 0..12u64 {
        let spatial_pose = seed % 2 == 1;
        let mut rng = Rng(seed * 7919 + 1);
        let mut kfs: Vec<Keyframe> = (0..12).map(|i| keyframe(&mut rng, 100 + i, spatial_pose)).collect();
        let mut edges: Vec<GraphEdge> = (0..11).map(|i| edge(&mut rng, &kfs, i, i + 1, EdgeKind::Odometry)).collect();
        edges.push(edge(&mut rng, &kfs, 11, 2, EdgeKind::LoopClosure));
        let mut graph = PoseGraph::new(kfs.clone(), edges.clone(), 11).unwrap();
        let mut cache = FactorCache::new(usize::MAX);
        cache.get_or_compute(&graph, &vec![true; kfs.len()], &cancel).unwrap();
        let steps = if seed < 2 { 60 } else { 8 };
        for step in 0..steps {
            let (base_kfs, base_edges) = (kfs.len(), edges.len());
            for _ in 0..1 + rng.below(2) {
                let i = kfs.len();
                kfs.push(keyframe(&mut rng, 100 + i as u64, spatial_pose));
                edges.push(edge(&mut rng, &kfs, i - 1, i, EdgeKind::Odometry));
            }
            let closures = match step % 4 {
                0 => 0,
                1 => 1,
                _ => rng.below(3),
            };
            for c in 0..closures {
                let to = rng.below(base_kfs);
                // A closure from the newest keyframe, or one between two
                // old keyframes.
                let from = if c == 0 { kfs.len() - 1 } else { rng.below(base_kfs) };
                if from != to {
                    edges.push(edge(&mut rng, &kfs, from, to, EdgeKind::LoopClosure));
                    with_closures += 1;
                }
            }
            let robot = if step % 3 == 2 { rng.below(kfs.len()) } else { kfs.len() - 1 };
            graph = PoseGraph::new(kfs.clone(), edges.clone(), robot).unwrap();
            let next = FactorCache::updated_from(usize::MAX, &cache, vec![false; base_kfs], base_edges);
            let got = next.get_or_compute(&graph, &vec![true; kfs.len()], &cancel).unwrap();
            let expected = fresh(&graph);
            let noise = ClosureNoise::default().diagonal(got.dim(), 3.5);
            match &got {
                Factorization::Extended(x) => {
                    extended += 1;
                    assert!(x.new_blocks() <= MAX_EXTENSION_BLOCKS);
                    let mut solver = ExtendedSolver::new(x.clone(), &graph);
                    let largest = expected.iter().map(|(m, _)| m.abs().max()).fold(0.0, f64::max);
                    for (v, (m, l)) in expected.iter().enumerate() {
                        let s = solver.relative_scaled(&graph, v);
                        // The robot's own Σ_- is 0 up to rounding, on the
                        // graph's scale.
                        let scale = if v == robot { largest * 1e-3 } else { m.abs().max() };
                        worst = worst.max((&s - m).abs().max() / scale);
                        kappa = kappa.max(x.capacitance());
                        assert!((&s - m).abs().max() <= 1e-9 * scale, "seed {seed} step {step} v {v}:\n{s}\n{m}");
                        let ls = log_reduction_scaled(&s, x.scale_exponent(), &noise);
                        // Relative in ΔU: |ΔU' / ΔU − 1| ≈ |log ΔU' − log ΔU|.
                        assert!((ls - l).abs() <= 1e-9, "seed {seed} step {step} v {v}: log ΔU {ls} vs {l}");
                    }
                }
                Factorization::Full(_) => refactored += 1,
            }
            cache = next;
        }
    }
    eprintln!("{extended} extended, {refactored} refactored, {with_closures} closures, worst {worst:e}, largest κ {kappa:e}");
    assert!(with_closures > 20, "{with_closures} closures");
    assert!(extended > 5 * refactored, "{extended} extended, {refactored} refactored");
    // The two long sequences append more than 64 blocks: each refactors
    // at least once.
    assert!(refactored >= 2, "{refactored} refactored");
}

/// What the policy refactors: a new prior, a new anchor, a loop closure
/// whose correction is ill-conditioned, and a moved keyframe of the
/// root's component.
#[test]
fn priors_anchors_conditioning_and_moves_refactor() {
    let cancel = Cancel::new();
    let mut rng = Rng(5);
    let kfs: Vec<Keyframe> = (0..6).map(|i| keyframe(&mut rng, 10 + i, false)).collect();
    let edges: Vec<GraphEdge> = (0..5).map(|i| edge(&mut rng, &kfs, i, i + 1, EdgeKind::Odometry)).collect();
    let graph = PoseGraph::new(kfs.clone(), edges.clone(), 5).unwrap();
    let root = match FactorCache::new(usize::MAX).get_or_compute(&graph, &[true; 6], &cancel).unwrap() {
        Factorization::Full(f) => f,
        Factorization::Extended(_) => unreachable!(),
    };
    let mut more = kfs.clone();
    more.push(keyframe(&mut rng, 16, false));
    let mut appended = edges.clone();
    appended.push(edge(&mut rng, &more, 5, 6, EdgeKind::Odometry));
    let g = PoseGraph::new(more.clone(), appended.clone(), 6).unwrap();
    assert!(Extended::new(&root, 6, 5, &g, &[true; 7], &cancel).is_ok());
    // A prior on the new keyframe changes the gauge.
    let mut prior = appended.clone();
    let mut p = GraphEdge::new(6, 6, EdgeKind::Prior);
    p.information = Some(Information::Planar(Matrix3::identity()));
    prior.push(p);
    let g = PoseGraph::new(more.clone(), prior, 6).unwrap();
    assert_eq!(Extended::new(&root, 6, 5, &g, &[true; 7], &cancel).err(), Some(Ok(Refactor::Gauge)));
    // A new keyframe with a smaller id than the anchor becomes the anchor.
    let mut older = more.clone();
    older[6].id = 1;
    let g = PoseGraph::new(older, appended.clone(), 6).unwrap();
    assert_eq!(Extended::new(&root, 6, 5, &g, &[true; 7], &cancel).err(), Some(Ok(Refactor::Gauge)));
    // A loop closure between two base keyframes, 1e8 times stronger
    // than the odometry it closes, would cancel most digits of Z: κ
    // above the bound. (Through an appended keyframe, it would be
    // throttled by that keyframe's odometry.)
    let mut strong = appended.clone();
    let mut lc = edge(&mut rng, &more, 5, 1, EdgeKind::LoopClosure);
    if let Some(Information::Planar(m)) = &mut lc.information {
        *m *= 1e8;
    }
    strong.push(lc);
    let g = PoseGraph::new(more.clone(), strong, 6).unwrap();
    assert_eq!(Extended::new(&root, 6, 5, &g, &[true; 7], &cancel).err(), Some(Ok(Refactor::Conditioning)));
    // Through the cache, a moved base keyframe refactors.
    let base = FactorCache::new(usize::MAX);
    base.get_or_compute(&graph, &[true; 6], &cancel).unwrap();
    let mut moved = vec![false; 6];
    moved[2] = true;
    let next = FactorCache::updated_from(usize::MAX, &base, moved, 5);
    assert!(matches!(next.get_or_compute(&PoseGraph::new(more, appended, 6).unwrap(), &[true; 7], &cancel).unwrap(), Factorization::Full(_)));
}

/// An update dense in appended edges (60 keyframes, 6,000 edges among them
/// and to 15 base keyframes besides the one it continues from) extends within the documented bounds: the
/// extension holds O((|T| d + new · d)²) besides its root, whatever the
/// number of appended edges, and still answers the fresh factorization's
/// `Σ_-`.
#[test]
fn an_update_dense_in_edges_stays_within_the_extension_bounds() {
    let cancel = Cancel::new();
    let mut rng = Rng(77);
    let mut kfs: Vec<Keyframe> = (0..40).map(|i| keyframe(&mut rng, 10 + i, true)).collect();
    let mut edges: Vec<GraphEdge> = (0..39).map(|i| edge(&mut rng, &kfs, i, i + 1, EdgeKind::Odometry)).collect();
    let graph = PoseGraph::new(kfs.clone(), edges.clone(), 39).unwrap();
    let root = match FactorCache::new(usize::MAX).get_or_compute(&graph, &[true; 40], &cancel).unwrap() {
        Factorization::Full(f) => f,
        Factorization::Extended(_) => unreachable!(),
    };
    for i in 40..100 {
        kfs.push(keyframe(&mut rng, 10 + i as u64, true));
        edges.push(edge(&mut rng, &kfs, i - 1, i, EdgeKind::Odometry));
    }
    for k in 0..6000 {
        let from = 40 + rng.below(60);
        let to = if k % 3 == 0 { 20 + rng.below(15) } else { 40 + rng.below(60) };
        if from != to {
            edges.push(edge(&mut rng, &kfs, from, to, EdgeKind::LoopClosure));
        }
    }
    let g = PoseGraph::new(kfs, edges, 99).unwrap();
    let x = std::sync::Arc::new(Extended::new(&root, 40, 39, &g, &[true; 100], &cancel).expect("within the bounds"));
    // Dense blocks of at most (16·6 + 60·6)² doubles, a few times over.
    let own = x.bytes() - root.bytes();
    assert!(own < 8 * 6 * (456 * 456), "{own} bytes besides the root");
    let expected = fresh(&g);
    let mut solver = ExtendedSolver::new(x, &g);
    for v in [0, 25, 50, 98] {
        let s = solver.relative_scaled(&g, v);
        let m = &expected[v].0;
        assert!((&s - m).abs().max() <= 1e-9 * m.abs().max(), "v {v}:\n{s}\n{m}");
    }
}
