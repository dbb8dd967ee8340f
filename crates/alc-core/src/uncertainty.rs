//! Uncertainty metrics: the predicted reduction `ΔU` of the relative
//! uncertainty between the robot and a candidate after a loop closure there.

use crate::cancel::Cancel;
use crate::candidates::Candidate;
use crate::covariance::{
    ClosureNoise, CovarianceError, ExtendedSolver, FactorCache, Factorization, RelativeSolver, ldexp, log_reduction_scaled,
};
use crate::path_bound::{LocalSubgraph, local_size, path_covariances_reusing};
use crate::graph::PoseGraph;

/// A predicted uncertainty reduction `ΔU(p_τ)` (Sec. IV).
///
/// Branch and bound relies on two properties, which every implementation
/// must keep: the value is >= 0, and it does not increase with `travel`
/// (the robot's odometry drifts on the way to the candidate).
///
/// The metric is chosen per request by [`MetricKind`].
pub trait UncertaintyMetric: Send + Sync {
    /// `ΔU` for a loop closure at `candidate` reached after `travel` metres.
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64;
}

/// The distance-based metric (Sec. IV-B, Eq. 8). Graph distance stands for
/// relative uncertainty (Eq. 7); a loop closure at `p_v` reached after
/// travelling `l_M` adds a path of that length between `p_r` and `p_v`, so
/// the new graph distance is `min(l_G, l_M)` and
/// `ΔU = l(p_r, p_v, G) - l(p_r, p_v, G') = max(0, l_G - l_M)`, metres.
/// Eq. 8 writes `l_G - l_M`; the `max` is the same formula read on `G'`,
/// where the shortest path cannot be longer than the old one.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DistanceMetric;

/// How Neighbor D-optimality reports `ΔU`.
///
/// The paper's `ΔU = det Σ_- / det Σ_+` (Eq. 6) is a ratio of
/// determinants: it multiplies over the `n` degrees of freedom of a pose
/// (3 in 2D, 6 in 3D), so it spans many orders of magnitude (1e18 on a 3D
/// graph with loose information is ordinary), and its scale depends on the
/// dimension. Its mean logarithm per degree of freedom,
/// `ln(det Σ_- / det Σ_+) / n = (1/n) Σ_k ln(1 + λ_k(Σ_- Σ_l⁻¹))`, is the
/// average over the relative pose's axes of how much the loop closure
/// shrinks the variance, in nats: 0 for no gain, `ln 2 ≈ 0.69` when the
/// relative uncertainty equals the loop closure's noise on every axis, the
/// same number in 2D and 3D. It is a monotone function of the ratio, so it
/// keeps the ratio's order over candidates at equal travel; in the reward
/// (Eq. 10) it is a different, better scaled utility.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DOptScale {
    /// `ln(det Σ_- / det Σ_+) / n`, nats per degree of freedom (the default).
    #[default]
    LogPerDof,
    /// The paper's ratio `det Σ_- / det Σ_+` (Eq. 6), `>= 1`.
    Ratio,
}

impl DOptScale {
    /// `ΔU` on this scale from `ln(det Σ_- / det Σ_+)` for a pose of `dim`
    /// degrees of freedom.
    pub fn from_log(self, log_ratio: f64, dim: usize) -> f64 {
        match self {
            // Eq. 6, from log space: `new` checked that ΔU at zero travel
            // is a double, so exp can only round past f64::MAX by an ulp.
            DOptScale::Ratio => log_ratio.exp().min(f64::MAX),
            DOptScale::LogPerDof => log_ratio / dim as f64,
        }
    }
}

/// Which uncertainty metric a request uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MetricKind {
    /// The distance-based metric (Eq. 8).
    #[default]
    Distance,
    /// Neighbor D-optimality (Eqs. 5-6).
    NeighborDOptimality,
}

impl UncertaintyMetric for DistanceMetric {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        // Eq. 8.
        (candidate.graph_distance - travel).max(0.0)
    }
}

/// Neighbor D-optimality (Sec. IV-A, Eqs. 5-6): `ΔU = det Σ_- / det Σ_+`
/// with `Σ_+⁻¹ = Σ_-⁻¹ + Σ_{r,v}(l)⁻¹`, where `Σ_-` is the covariance of
/// the relative pose between the robot and the candidate, recovered from
/// the graph's own information ([`covariance`]), and `Σ_{r,v}(l)` the noise
/// of a loop closure reached after travelling `l` ([`ClosureNoise`]).
///
/// `ΔU >= 1` (a loop closure never adds uncertainty) and it falls as `l`
/// grows, because `Σ_{r,v}(l)` grows: `ΔU = det(I + Σ_- Σ_l⁻¹)`, and
/// `Σ_l⁻¹` shrinks in the positive semidefinite order. So `R_ub >= R` and
/// branch and bound stay exact with this metric.
///
/// **Exactness against full-graph D-optimality.** Adding the hypothetical
/// loop closure to the whole graph adds `ΔΛ = Jᵀ Σ_l⁻¹ J` to its
/// information `Λ`, with `J` the relative-pose Jacobian over `(δ_r, δ_v)`.
/// By the matrix determinant lemma,
/// `det(Λ + ΔΛ) / det Λ = det(I + Σ_l⁻¹ J Λ⁻¹ Jᵀ) = det(I + Σ_l⁻¹ Σ_-)`,
/// because `J Λ⁻¹ Jᵀ` is exactly the relative marginal `Σ_-` computed here.
/// That is `ΔU`. The full-graph D-optimality of Eq. 11,
/// `exp(mean log λ(Λ⁻¹))`, therefore falls by the factor `ΔU^{1/N}`
/// (`N` = dimension of the graph), a monotone function of `ΔU`: both
/// criteria rank candidates identically, so Neighbor D-optimality makes
/// exactly the full-graph decision (the paper's Sec. VIII, item 2). The
/// test `neighbor_d_opt_equals_full_graph_determinant_ratio` and the w100
/// experiment check it numerically.
///
/// **Range.** `Σ_-` is kept as solved from the scaled system
/// (`2^-k Σ_-`, see [`covariance`]) and `ΔU` computed from it in log
/// space, so information of any magnitude gives the exact `ΔU` when that is
/// a double. When it is not — `ΔU` at zero travel (its largest value) above
/// `f64::MAX`, or a `Σ_-` that is not finite because `Λ` is numerically
/// singular — [`NeighborDOptimality::new`] fails naming the robot and the
/// candidate, instead of answering a saturated or collapsed number.
///
/// [`covariance`]: crate::covariance
///
/// **Lazy marginals.** [`NeighborDOptimality::new_lazy`] factors `Λ` once
/// but recovers no `Σ_-`: it bounds every candidate's by the covariance
/// composed along one path of the graph ([`crate::path_bound`],
/// `Σ_- ≤ P_v` in the Loewner order), and the planner asks for the exact
/// `Σ_-` ([`NeighborDOptimality::refine`]) only of the candidates that bound
/// cannot refute, in bound order. Until a keyframe is refined, its
/// `reduction` is the bound's.
pub struct NeighborDOptimality<'g> {
    graph: &'g PoseGraph,
    factored: Factorization,
    /// Slot of each representative keyframe in `exact` and `bounds`.
    slot: std::collections::HashMap<usize, usize>,
    exact: Vec<std::sync::OnceLock<Relative>>,
    /// `P_v` and its `log ΔU` at zero travel, per slot; empty when every
    /// slot was refined up front.
    bounds: Vec<Bound>,
    solver: std::sync::Mutex<Option<Solver>>,
    refined: std::sync::atomic::AtomicUsize,
    /// The factored local subgraph (lazy marginals on large graphs).
    local: Option<LocalSubgraph>,
    tightened: std::sync::atomic::AtomicUsize,
    noise: ClosureNoise,
    dim: usize,
    scale_exponent: i32,
    scale: DOptScale,
}

impl std::fmt::Debug for NeighborDOptimality<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighborDOptimality")
            .field("representatives", &self.slot.len())
            .field("noise", &self.noise)
            .field("dim", &self.dim)
            .field("scale_exponent", &self.scale_exponent)
            .field("scale", &self.scale)
            .finish_non_exhaustive()
    }
}

/// The marginal solver of the factorization a metric holds.
enum Solver {
    Full(RelativeSolver),
    Extended(ExtendedSolver),
}

/// What is kept per representative keyframe once refined.
struct Relative {
    /// `2^-k Σ_-`, as solved.
    scaled: nalgebra::DMatrix<f64>,
    /// `Σ_-` (`2^k` times `scaled`; may hold infinities when `Σ_-` is
    /// beyond the double range although `ΔU` is not).
    sigma_minus: nalgebra::DMatrix<f64>,
    /// `log ΔU` at zero travel, the largest it can be.
    log_at_zero: f64,
}

/// The cheap bounds of one representative keyframe: the path covariance
/// and, near the robot, the local subgraph's (recovered on demand).
struct Bound {
    /// `2^-k P_v`; `None` when no path gave a finite one.
    scaled: Option<nalgebra::DMatrix<f64>>,
    /// `log ΔU` of `P_v` at zero travel; infinite when unbounded.
    log_at_zero: f64,
    /// `2^-k J Λ_N⁺ Jᵀ` and its `log ΔU` at zero travel, once asked for;
    /// `None` when `v` is not in the local subgraph `N`.
    local: std::sync::OnceLock<Option<(nalgebra::DMatrix<f64>, f64)>>,
}

/// `ln f64::MAX`: the largest `log ΔU` whose `ΔU` is a double.
pub const MAX_LOG_REDUCTION: f64 = 709.782712893384;

impl<'g> NeighborDOptimality<'g> {
    /// Recovers `Σ_-` for each representative keyframe. `in_component[i]`
    /// says whether keyframe `i` is connected to the robot; only those are
    /// linearized.
    ///
    /// Fails with [`CovarianceError::Unrepresentable`] naming the robot and `v`
    /// when `ΔU` for `v` is not representable: `Σ_-` not finite, or
    /// `ΔU(0) > f64::MAX` (the graph's information along the relative pose
    /// is negligible next to the loop closure's, by more than the double
    /// range).
    pub fn new(
        graph: &'g PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
    ) -> Result<Self, CovarianceError> {
        Self::new_cancellable(graph, in_component, representatives, noise, &Cancel::new())
    }

    /// [`NeighborDOptimality::new`] that stops with
    /// [`CovarianceError::Cancelled`] soon after `cancel` is set: checked
    /// after the linearization, after the factorization (faer's sparse
    /// Cholesky, which cannot be interrupted), and before each solve.
    pub fn new_cancellable(
        graph: &'g PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
        cancel: &Cancel,
    ) -> Result<Self, CovarianceError> {
        Self::new_cached(graph, in_component, representatives, noise, cancel, None)
    }

    /// [`NeighborDOptimality::new_cancellable`] that takes the
    /// linearization and factorization from `cache` when it holds them for
    /// this graph and component (and keeps them there otherwise). `cache`
    /// must have been made for `graph`. Every representative is refined.
    pub fn new_cached(
        graph: &'g PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
        cancel: &Cancel,
        cache: Option<&FactorCache>,
    ) -> Result<Self, CovarianceError> {
        let metric = Self::unrefined(graph, in_component, representatives, noise, cancel, cache)?;
        for &v in &metric.reps() {
            metric.refine(v, cancel)?;
        }
        Ok(metric)
    }

    /// [`NeighborDOptimality::new_cached`] without any `Σ_-`: the
    /// factorization (or the cache's), the path bound `P_v ≥ Σ_-` of every
    /// representative ([`crate::path_bound`]), `O(E log K + E d³)`, and on
    /// large graphs the factored local subgraph
    /// ([`crate::path_bound::LocalSubgraph`], at most
    /// [`crate::path_bound::LOCAL_KEYFRAMES`] keyframes), whose bound a
    /// keyframe gets on demand ([`NeighborDOptimality::tight_log_reduction`]).
    /// [`NeighborDOptimality::refine`] then recovers the exact `Σ_-` of one
    /// keyframe at a time.
    pub fn new_lazy(
        graph: &'g PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
        cancel: &Cancel,
        cache: Option<&FactorCache>,
    ) -> Result<Self, CovarianceError> {
        let mut metric = Self::unrefined(graph, in_component, representatives, noise, cancel, cache)?;
        let reps = metric.reps();
        let k = metric.scale_exponent;
        // In the factorization's own system (its dimension and scale).
        let (lin, lin_edges) = metric.factored.linearization();
        let paths = path_covariances_reusing(graph, lin, lin_edges, in_component, &reps, cancel).ok_or(CovarianceError::Cancelled)?;
        let graph_distance = graph.distances_from_robot_cancellable(cancel).ok_or(CovarianceError::Cancelled)?;
        let component = in_component.iter().filter(|&&c| c).count();
        metric.local = LocalSubgraph::new(graph, &graph_distance, local_size(component), cancel).ok_or(CovarianceError::Cancelled)?;
        let zero = noise.diagonal(metric.dim, 0.0);
        metric.bounds = paths
            .into_iter()
            .map(|p| {
                let scaled = p.map(widen);
                Bound { log_at_zero: bound_log_at_zero(&scaled, k, &zero), scaled, local: std::sync::OnceLock::new() }
            })
            .collect();
        Ok(metric)
    }

    fn unrefined(
        graph: &'g PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
        cancel: &Cancel,
        cache: Option<&FactorCache>,
    ) -> Result<Self, CovarianceError> {
        let factored = match cache {
            Some(c) => c.get_or_compute(graph, in_component, cancel)?,
            None => Factorization::Full(std::sync::Arc::new(crate::covariance::factored(graph, in_component, cancel)?)),
        };
        if cancel.is_cancelled() {
            return Err(CovarianceError::Cancelled);
        }
        let mut reps: Vec<usize> = representatives.to_vec();
        reps.sort_unstable();
        reps.dedup();
        let slot = reps.iter().enumerate().map(|(i, &v)| (v, i)).collect();
        let (dim, scale_exponent) = (factored.dim(), factored.scale_exponent());
        Ok(Self {
            graph,
            factored,
            slot,
            exact: (0..reps.len()).map(|_| std::sync::OnceLock::new()).collect(),
            bounds: Vec::new(),
            solver: std::sync::Mutex::new(None),
            refined: std::sync::atomic::AtomicUsize::new(0),
            local: None,
            tightened: std::sync::atomic::AtomicUsize::new(0),
            noise,
            dim,
            scale_exponent,
            scale: DOptScale::default(),
        })
    }

    /// The representative keyframes, ascending.
    fn reps(&self) -> Vec<usize> {
        let mut reps: Vec<usize> = self.slot.keys().copied().collect();
        reps.sort_unstable();
        reps
    }

    /// Recovers the exact `Σ_-` of representative `v` if it is not known
    /// yet: one forward solve on the kept factor along `v`'s
    /// elimination-tree path ([`RelativeSolver`]). Fails like
    /// [`NeighborDOptimality::new`] when `ΔU` for `v` is not representable,
    /// and with [`CovarianceError::Cancelled`] when `cancel` is set first.
    /// A keyframe that is not a representative is left alone.
    pub fn refine(&self, v: usize, cancel: &Cancel) -> Result<(), CovarianceError> {
        let Some(&slot) = self.slot.get(&v) else { return Ok(()) };
        if self.exact[slot].get().is_some() {
            return Ok(());
        }
        if cancel.is_cancelled() {
            return Err(CovarianceError::Cancelled);
        }
        let scaled = {
            let mut solver = self.solver.lock().unwrap_or_else(|e| e.into_inner());
            let solver = solver.get_or_insert_with(|| match &self.factored {
                Factorization::Full(f) => Solver::Full(RelativeSolver::with_tree(self.graph, &f.lin, &f.factor, f.elimination_tree())),
                Factorization::Extended(x) => Solver::Extended(ExtendedSolver::new(x.clone(), self.graph)),
            });
            match (solver, &self.factored) {
                (Solver::Full(s), Factorization::Full(f)) => s.relative_scaled_kept(self.graph, f, v),
                (Solver::Extended(s), _) => s.relative_scaled(self.graph, v),
                (Solver::Full(_), Factorization::Extended(_)) => unreachable!("the solver is made for the factorization"),
            }
        };
        let k = self.scale_exponent;
        let log_at_zero = log_reduction_scaled(&scaled, k, &self.noise.diagonal(self.dim, 0.0));
        if log_at_zero.is_nan() || log_at_zero > MAX_LOG_REDUCTION {
            let robot = self.graph.robot();
            let keyframes = if v == robot { vec![v] } else { vec![robot, v] };
            return Err(CovarianceError::Unrepresentable { keyframes });
        }
        let sigma_minus = scaled.map(|x| ldexp(x, k));
        if self.exact[slot].set(Relative { scaled, sigma_minus, log_at_zero }).is_ok() {
            self.refined.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        Ok(())
    }

    /// Whether `v`'s exact `Σ_-` is known.
    pub fn is_refined(&self, v: usize) -> bool {
        self.slot.get(&v).is_some_and(|&s| self.exact[s].get().is_some())
    }

    /// How many representatives have their exact `Σ_-`.
    pub fn refined_count(&self) -> usize {
        self.refined.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The same metric reporting `ΔU` on `scale`.
    pub fn with_scale(mut self, scale: DOptScale) -> Self {
        self.scale = scale;
        self
    }

    /// Degrees of freedom of a pose: 3 (SE(2)) or 6 (SE(3)).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// `Σ_-` between the robot and keyframe `v`, if it was recovered.
    pub fn relative_covariance(&self, v: usize) -> Option<&nalgebra::DMatrix<f64>> {
        self.slot.get(&v).and_then(|&s| self.exact[s].get()).map(|r| &r.sigma_minus)
    }

    /// The path bound `P_v ≥ Σ_-` of keyframe `v`, when one was computed
    /// ([`NeighborDOptimality::new_lazy`]) and is finite.
    pub fn path_bound(&self, v: usize) -> Option<nalgebra::DMatrix<f64>> {
        let b = self.bounds.get(*self.slot.get(&v)?)?;
        b.scaled.as_ref().map(|s| s.map(|x| ldexp(x, self.scale_exponent)))
    }

    /// `log ΔU` for keyframe `v` after travelling `travel` metres (Eq. 6 in
    /// log space), at most [`MAX_LOG_REDUCTION`]: exact once `v` is refined,
    /// else the path bound's ([`NeighborDOptimality::bound_log_reduction`]).
    pub fn log_reduction(&self, v: usize, travel: f64) -> f64 {
        let Some(&slot) = self.slot.get(&v) else { return 0.0 };
        match self.exact[slot].get() {
            // ΔU falls with travel, so its value at zero travel (checked
            // representable in `refine`) bounds it: the `min` only removes
            // rounding above that bound.
            Some(r) => log_reduction_scaled(&r.scaled, self.scale_exponent, &self.noise.diagonal(self.dim, travel))
                .min(r.log_at_zero),
            None => self.bound_log_reduction(v, travel),
        }
    }

    /// An upper bound on `log ΔU` for keyframe `v` after `travel` metres
    /// from its path bound `P_v ≥ Σ_-` (`det(I + Σ Σ_l⁻¹)` is monotone in
    /// `Σ`): `+∞` when there is none or it is beyond the double range.
    /// Without path bounds (every keyframe refined up front), the exact
    /// value.
    pub fn bound_log_reduction(&self, v: usize, travel: f64) -> f64 {
        let Some(&slot) = self.slot.get(&v) else { return 0.0 };
        let Some(b) = self.bounds.get(slot) else { return self.log_reduction(v, travel) };
        match &b.scaled {
            Some(p) if b.log_at_zero.is_finite() => {
                let l = log_reduction_scaled(p, self.scale_exponent, &self.noise.diagonal(self.dim, travel));
                if l.is_nan() { f64::INFINITY } else { l.min(b.log_at_zero) }
            }
            _ => f64::INFINITY,
        }
    }

    /// The metric that answers the path bound of `ΔU` for every candidate,
    /// refined or not (`R_ub` before any marginal).
    pub fn bounding(&self) -> PathBoundMetric<'_, 'g> {
        PathBoundMetric(self, false)
    }

    /// The metric that answers the tighter of the path bound and the local
    /// subgraph's ([`crate::path_bound::LocalSubgraph`], recovered the first
    /// time a keyframe is asked for: one solve on the small factor).
    pub fn tight_bounding(&self) -> PathBoundMetric<'_, 'g> {
        PathBoundMetric(self, true)
    }

    /// How many representatives had their local-subgraph bound recovered.
    pub fn tightened_count(&self) -> usize {
        self.tightened.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// [`NeighborDOptimality::bound_log_reduction`], or smaller with the
    /// local subgraph's bound when `v` lies in it.
    pub fn tight_log_reduction(&self, v: usize, travel: f64) -> f64 {
        let path = self.bound_log_reduction(v, travel);
        let (Some(&slot), Some(local)) = (self.slot.get(&v), &self.local) else { return path };
        let Some(b) = self.bounds.get(slot) else { return path };
        let entry = b.local.get_or_init(|| {
            let m = local.covariance(v, self.scale_exponent).map(widen)?;
            self.tightened.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let at_zero = bound_log_at_zero(&Some(m.clone()), self.scale_exponent, &self.noise.diagonal(self.dim, 0.0));
            Some((m, at_zero))
        });
        match entry {
            Some((m, at_zero)) if at_zero.is_finite() => {
                let l = log_reduction_scaled(m, self.scale_exponent, &self.noise.diagonal(self.dim, travel));
                if l.is_nan() { path } else { path.min(l.min(*at_zero)) }
            }
            _ => path,
        }
    }
}

/// Widened by 2^-20 (≈ 1e-6, relative): the exact Σ_- and a bound are
/// different computations, and on ill-conditioned graphs their rounding
/// differs where the bound is tight (a tree); the widening keeps the bound
/// above the exact value there, with room to spare.
fn widen(p: nalgebra::DMatrix<f64>) -> nalgebra::DMatrix<f64> {
    p * (1.0 + f64::powi(2.0, -20))
}

/// `log ΔU` at zero travel of a bound, `+∞` when there is none.
fn bound_log_at_zero(p: &Option<nalgebra::DMatrix<f64>>, k: i32, zero: &[f64]) -> f64 {
    let l = p.as_ref().map_or(f64::INFINITY, |p| log_reduction_scaled(p, k, zero));
    if l.is_nan() { f64::INFINITY } else { l }
}

/// [`NeighborDOptimality`]'s path bound as a metric: `ΔU` on the metric's
/// scale from [`NeighborDOptimality::bound_log_reduction`], at most
/// `f64::MAX` (so that `P_LC ΔU` stays finite, and `0 · ΔU` is 0, when
/// there is no finite bound).
/// With `true`, the tighter bound of
/// [`NeighborDOptimality::tight_log_reduction`].
pub struct PathBoundMetric<'a, 'g>(&'a NeighborDOptimality<'g>, bool);

impl std::fmt::Debug for PathBoundMetric<'_, '_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("PathBoundMetric").field(&self.0).field(&self.1).finish()
    }
}

impl UncertaintyMetric for PathBoundMetric<'_, '_> {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        let m = self.0;
        let v = candidate.representative;
        let log = if self.1 { m.tight_log_reduction(v, travel) } else { m.bound_log_reduction(v, travel) };
        m.scale.from_log(log, m.dim).min(f64::MAX)
    }
}

impl UncertaintyMetric for NeighborDOptimality<'_> {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        // Eq. 6 on the requested scale.
        self.scale.from_log(self.log_reduction(candidate.representative, travel), self.dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::candidates::tests::candidate;

    #[test]
    fn eq6_scales_by_hand() {
        // det Σ_- / det Σ_+ = 8 in 2D (3 degrees of freedom): ln 8 / 3 =
        // ln 2 = 0.6931471805599453 nats per degree of freedom; the ratio
        // scale gives 8 back.
        let log = 8f64.ln();
        assert!((DOptScale::LogPerDof.from_log(log, 3) - std::f64::consts::LN_2).abs() < 1e-15);
        assert!((DOptScale::Ratio.from_log(log, 3) - 8.0).abs() < 1e-13);
        // The same per-axis gain in 3D: ratio 64 = 2^6, again ln 2 per
        // degree of freedom, where the ratio has squared.
        assert!((DOptScale::LogPerDof.from_log(64f64.ln(), 6) - std::f64::consts::LN_2).abs() < 1e-15);
        // No gain is 0 on the log scale, 1 as a ratio.
        assert_eq!(DOptScale::LogPerDof.from_log(0.0, 6), 0.0);
        assert_eq!(DOptScale::Ratio.from_log(0.0, 6), 1.0);
    }

    #[test]
    fn eq8_by_hand() {
        // l_G = 12.5 m, l_M = 4.25 m: ΔU = 8.25 m.
        let c = candidate(12.5, 3.0, &[(1.0, 12.5)]);
        assert_eq!(DistanceMetric.reduction(&c, 4.25), 8.25);
        // A path longer than the graph distance removes nothing.
        assert_eq!(DistanceMetric.reduction(&c, 20.0), 0.0);
    }
}
