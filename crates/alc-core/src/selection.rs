//! Target selection over the candidates: branch and bound (Alg. 2), the
//! exhaustive reference, and a Dijkstra sweep. All choose the candidate with
//! the largest reward, ties going to the lowest candidate index, so they
//! always agree.

/// How the best candidate is found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SelectionStrategy {
    /// Alg. 2: A* only for candidates whose `R_ub` can still beat the best
    /// reward found.
    BranchAndBound,
    /// A* to every candidate.
    Exhaustive,
    /// One Dijkstra sweep from the robot that settles candidates in order of
    /// map distance and stops once no unsettled candidate's reward bound at
    /// the sweep radius can beat the best reward found ([`select_by_sweep`]).
    DijkstraSweep,
    /// Alg. 2 made cheaper, same target: every A* grows one search tree
    /// from the robot (a cell settled for one candidate stays settled for
    /// the next), each candidate is first bounded with the octile distance
    /// instead of the straight line, and an A* stops as soon as its open
    /// list proves the candidate cannot beat τ* ([`select_refining`]).
    /// The default: never more A* calls than Alg. 2, and far fewer
    /// expansions where walls make `R_ub` loose.
    #[default]
    IncrementalBranchAndBound,
}

/// What selection did with one candidate.
#[derive(Clone, Debug, PartialEq)]
pub enum CandidateOutcome<T> {
    /// The map distance was computed; `T` is the evaluation summary.
    Evaluated(T),
    /// The map search found no path.
    Unreachable,
    /// Branch and bound skipped it (`R_ub < R(τ*)`), or the sweep stopped
    /// before reaching it (its bound at the sweep radius `< R(τ*)`).
    Pruned,
    /// It lies in an area the request excludes
    /// ([`crate::planner::ExcludedArea`]): not evaluated, never chosen.
    /// Selection itself never gives this outcome.
    Excluded,
}

/// One evaluation: the reward, a summary kept for every candidate, and a
/// payload (the path) kept only for the best so far.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation<T, P> {
    /// `R(τ)`.
    pub reward: f64,
    /// Kept in the candidate's outcome.
    pub summary: T,
    /// Kept only while the candidate is the best.
    pub payload: P,
}

/// The result of selection.
#[derive(Clone, Debug, PartialEq)]
pub struct Selection<T, P> {
    /// One outcome per candidate, in candidate order.
    pub outcomes: Vec<CandidateOutcome<T>>,
    /// The chosen candidate τ* with its payload; `None` when no candidate
    /// was reachable.
    pub best: Option<(usize, P)>,
}

/// Is `reward` at `i` better than the best so far? Alg. 2 line 14: a
/// strictly larger reward replaces τ*; an equal one replaces it only from a
/// lower index, which makes the choice independent of the visiting order.
fn improves<P>(best: &Option<(usize, f64, P)>, i: usize, reward: f64) -> bool {
    match best {
        None => true,
        Some((b, r, _)) => reward > *r || (reward == *r && i < *b),
    }
}

/// Chooses τ* with [`SelectionStrategy::BranchAndBound`] or
/// [`SelectionStrategy::Exhaustive`]. The other strategies need more than
/// one evaluation per candidate and go through [`select_by_sweep`] and
/// [`select_refining`] (passing them here runs the exhaustive search). `upper_bounds[i]` is `R_ub(τ_i)`; `evaluate(i)` runs the map
/// search for candidate `i` and returns its evaluation, or `None` when it is
/// unreachable. `evaluate` is called at most once per candidate.
pub fn select<T, P>(
    strategy: SelectionStrategy,
    upper_bounds: &[f64],
    mut evaluate: impl FnMut(usize) -> Option<Evaluation<T, P>>,
) -> Selection<T, P> {
    let n = upper_bounds.len();
    let mut outcomes: Vec<CandidateOutcome<T>> = (0..n).map(|_| CandidateOutcome::Pruned).collect();
    let mut best: Option<(usize, f64, P)> = None;
    let mut visit = |i: usize, outcomes: &mut Vec<CandidateOutcome<T>>, best: &mut Option<(usize, f64, P)>| {
        match evaluate(i) {
            None => outcomes[i] = CandidateOutcome::Unreachable,
            Some(e) => {
                outcomes[i] = CandidateOutcome::Evaluated(e.summary);
                if improves(best, i, e.reward) {
                    *best = Some((i, e.reward, e.payload));
                }
            }
        }
    };
    match strategy {
        SelectionStrategy::Exhaustive | SelectionStrategy::DijkstraSweep | SelectionStrategy::IncrementalBranchAndBound => {
            for i in 0..n {
                visit(i, &mut outcomes, &mut best);
            }
        }
        SelectionStrategy::BranchAndBound => {
            // Alg. 2 with the candidates sorted once by R_ub, largest first:
            // visiting in that order is "arg max R_ub over what is left"
            // (lines 1 and 12), and once the next bound falls below R(τ*),
            // every later one does too, so all of them are removed at once
            // (lines 4-8) and the loop ends (lines 9-10).
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&a, &b| upper_bounds[b].total_cmp(&upper_bounds[a]).then(a.cmp(&b)));
            for i in order {
                if let Some((_, r, _)) = &best {
                    // Line 5: prune only when the bound is strictly below, so
                    // a candidate that could tie is still evaluated.
                    if upper_bounds[i] < *r {
                        break;
                    }
                }
                visit(i, &mut outcomes, &mut best);
            }
        }
    }
    Selection { outcomes, best: best.map(|(i, _, p)| (i, p)) }
}

/// Whether a reward bound is certainly below the best reward: below by a
/// relative 10⁻⁹, so that rounding in a metric's arithmetic (which can make
/// a computed `R` exceed its computed bound by an ulp) can never rule out
/// the true best, or a candidate tying it from a lower index.
fn beaten(bound: f64, best: f64) -> bool {
    bound + 1e-9 * best.abs().max(1.0) < best
}

/// What probing one candidate found ([`select_refining`]).
#[derive(Clone, Debug, PartialEq)]
pub enum Probe<T, P> {
    /// The map distance is exact.
    Evaluated(Evaluation<T, P>),
    /// No path.
    Unreachable,
    /// A tighter bound than `R_ub` showed it cannot beat the best reward
    /// passed to the probe.
    Refuted,
}

/// Alg. 2 with probes that may refute a candidate before its map distance
/// is known: candidates in order of `R_ub`, largest first, stopping once
/// `R_ub < R(τ*)` as branch and bound does; `probe(i, best)` is told the
/// best reward so far and may answer [`Probe::Refuted`] when some lower
/// bound on `l_M` (the octile distance, an A* open list) puts `R(τ_i)`
/// below it — see [`refutes`] for the margin it must keep. Refuted
/// candidates are reported as pruned.
pub fn select_refining<T, P>(
    upper_bounds: &[f64],
    mut probe: impl FnMut(usize, Option<f64>) -> Probe<T, P>,
) -> Selection<T, P> {
    let n = upper_bounds.len();
    let mut outcomes: Vec<CandidateOutcome<T>> = (0..n).map(|_| CandidateOutcome::Pruned).collect();
    let mut best: Option<(usize, f64, P)> = None;
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| upper_bounds[b].total_cmp(&upper_bounds[a]).then(a.cmp(&b)));
    for i in order {
        if best.as_ref().is_some_and(|(_, r, _)| upper_bounds[i] < *r) {
            break;
        }
        match probe(i, best.as_ref().map(|(_, r, _)| *r)) {
            Probe::Evaluated(e) => {
                if improves(&best, i, e.reward) {
                    best = Some((i, e.reward, e.payload));
                }
                outcomes[i] = CandidateOutcome::Evaluated(e.summary);
            }
            Probe::Unreachable => outcomes[i] = CandidateOutcome::Unreachable,
            Probe::Refuted => {}
        }
    }
    Selection { outcomes, best: best.map(|(i, _, p)| (i, p)) }
}

/// Whether a candidate whose reward is at most `bound` can be refuted
/// against the best reward `best`: [`select_refining`]'s probes must use
/// this test (or a stricter one) to stay exact.
pub fn refutes(bound: f64, best: Option<f64>) -> bool {
    best.is_some_and(|b| beaten(bound, b))
}

/// What a Dijkstra sweep from the robot reports, in order of map distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SweepEvent {
    /// Every cell closer than this has been settled: any candidate not yet
    /// reached is at least this far along the grid (in the caller's units;
    /// `bound` turns it into a reward bound).
    Radius(u64),
    /// The sweep settled candidate `i`'s goal cell at grid cost `cost`: its
    /// map distance is now exact.
    Reached {
        /// Candidate index.
        candidate: usize,
        /// Grid cost of the goal cell.
        cost: u64,
    },
}

/// Chooses τ* from one sweep of map distances in increasing order.
///
/// `R` falls monotonically as `l_M` grows, so while the sweep is at radius
/// `r`, every candidate it has not reached has `R <= bound(i, r, R(τ*))`,
/// the reward evaluated at the shortest length a path beyond `r` can have
/// (told the best reward, a bound may answer anything below it once it
/// knows the candidate cannot beat it). `events` reports radii and reached
/// candidates in non-decreasing cost; `evaluate(i, cost, best)` scores a
/// reached candidate, or answers `None` when a bound at `cost` shows it
/// cannot beat or tie `best` (see [`refutes`]); it is then reported pruned. The sweep is dropped —
/// the search stops — as soon as no unreached candidate can beat or tie τ*.
///
/// Candidates are checked in the order of `upper_bounds` (`R_ub`, largest
/// first) with a cursor that only moves forward: a candidate whose bound at
/// some radius is below `R(τ*)` stays below, because the bound only falls
/// as the radius grows and `R(τ*)` only rises. So the stopping test costs
/// O(1) amortised per radius. `unreachable[i]` marks candidates that cannot
/// be reached at all (no goal cell); those never block stopping.
///
/// A candidate's bound must be *below* `R(τ*)` by a relative 10⁻⁹ before it
/// stops blocking (see [`refutes`]). A candidate left unreached when the
/// sweep runs out of cells is unreachable.
pub fn select_by_sweep<T, P>(
    upper_bounds: &[f64],
    unreachable: &[bool],
    events: impl IntoIterator<Item = SweepEvent>,
    bound: impl Fn(usize, u64, f64) -> f64,
    mut evaluate: impl FnMut(usize, u64, Option<f64>) -> Option<Evaluation<T, P>>,
) -> Selection<T, P> {
    let n = upper_bounds.len();
    let mut outcomes: Vec<CandidateOutcome<T>> = (0..n).map(|_| CandidateOutcome::Pruned).collect();
    let mut done: Vec<bool> = unreachable.to_vec();
    for (i, _) in unreachable.iter().enumerate().filter(|(_, u)| **u) {
        outcomes[i] = CandidateOutcome::Unreachable;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| upper_bounds[b].total_cmp(&upper_bounds[a]).then(a.cmp(&b)));
    let mut cursor = 0;
    let mut best: Option<(usize, f64, P)> = None;
    let mut remaining = done.iter().filter(|d| !**d).count();
    let mut exhausted = true;
    for event in events {
        if remaining == 0 {
            exhausted = false;
            break;
        }
        match event {
            SweepEvent::Reached { candidate: i, cost } => {
                if done[i] {
                    continue;
                }
                done[i] = true;
                remaining -= 1;
                // `None`: a bound at `cost` already refutes it (it stays
                // pruned).
                if let Some(e) = evaluate(i, cost, best.as_ref().map(|(_, r, _)| *r)) {
                    if improves(&best, i, e.reward) {
                        best = Some((i, e.reward, e.payload));
                    }
                    outcomes[i] = CandidateOutcome::Evaluated(e.summary);
                }
            }
            SweepEvent::Radius(r) => {
                let Some((_, r_best, _)) = &best else { continue };
                let beaten = |x: f64| beaten(x, *r_best);
                let mut stop = true;
                while cursor < n {
                    let c = order[cursor];
                    if done[c] {
                        cursor += 1;
                    } else if beaten(upper_bounds[c]) {
                        // Every later candidate's R_ub is no larger.
                        break;
                    } else if beaten(bound(c, r, *r_best)) {
                        cursor += 1;
                    } else {
                        stop = false;
                        break;
                    }
                }
                if stop {
                    exhausted = false;
                    break;
                }
            }
        }
    }
    if exhausted {
        for i in 0..n {
            if !done[i] {
                outcomes[i] = CandidateOutcome::Unreachable;
            }
        }
    }
    Selection { outcomes, best: best.map(|(i, _, p)| (i, p)) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(strategy: SelectionStrategy, ub: &[f64], r: &[Option<f64>]) -> (Option<usize>, usize, Vec<CandidateOutcome<f64>>) {
        let mut calls = 0;
        let s = select(strategy, ub, |i| {
            calls += 1;
            r[i].map(|reward| Evaluation { reward, summary: reward, payload: i })
        });
        if let Some((i, p)) = &s.best {
            assert_eq!(i, p, "the payload belongs to the chosen candidate");
        }
        (s.best.map(|(i, _)| i), calls, s.outcomes)
    }

    #[test]
    fn branch_and_bound_prunes_by_hand() {
        // Bounds 5, 9, 7, 2; rewards 4, 6, 6.5, 1.
        // Visit 1 (ub 9): R* = 6. Visit 2 (ub 7 >= 6): R* = 6.5.
        // Next 0 (ub 5 < 6.5): prune 0 and 3. Two A* calls instead of four.
        let ub = [5.0, 9.0, 7.0, 2.0];
        let r = [Some(4.0), Some(6.0), Some(6.5), Some(1.0)];
        let (best, calls, out) = run(SelectionStrategy::BranchAndBound, &ub, &r);
        assert_eq!((best, calls), (Some(2), 2));
        assert_eq!(out[0], CandidateOutcome::Pruned);
        assert_eq!(out[3], CandidateOutcome::Pruned);
        let (best_ex, calls_ex, _) = run(SelectionStrategy::Exhaustive, &ub, &r);
        assert_eq!((best_ex, calls_ex), (Some(2), 4));
    }

    #[test]
    fn unreachable_candidates_are_never_chosen() {
        let ub = [9.0, 3.0];
        let r = [None, Some(-1.0)];
        for s in [SelectionStrategy::BranchAndBound, SelectionStrategy::Exhaustive] {
            let (best, calls, out) = run(s, &ub, &r);
            assert_eq!((best, calls), (Some(1), 2));
            assert_eq!(out[0], CandidateOutcome::Unreachable);
        }
        let (best, _, _) = run(SelectionStrategy::BranchAndBound, &[1.0], &[None]);
        assert_eq!(best, None);
        let (best, calls, _) = run(SelectionStrategy::BranchAndBound, &[], &[]);
        assert_eq!((best, calls), (None, 0));
    }

    #[test]
    fn ties_go_to_the_lowest_index_in_both_strategies() {
        // Candidate 2 has the larger bound and is visited first; 0 ties it.
        let ub = [3.0, 1.0, 4.0];
        let r = [Some(3.0), Some(0.0), Some(3.0)];
        assert_eq!(run(SelectionStrategy::BranchAndBound, &ub, &r).0, Some(0));
        assert_eq!(run(SelectionStrategy::Exhaustive, &ub, &r).0, Some(0));
    }

    /// Runs the sweep on hand-made events where candidate `i` sits at grid
    /// cost `costs[i]` and its reward at length `l` is `ub[i] - l`.
    fn sweep(ub: &[f64], costs: &[Option<u64>], radii: u64) -> (Option<usize>, Vec<CandidateOutcome<f64>>, u64) {
        let mut events = Vec::new();
        for r in 0..=radii {
            events.push(SweepEvent::Radius(r));
            for (i, c) in costs.iter().enumerate() {
                if *c == Some(r) {
                    events.push(SweepEvent::Reached { candidate: i, cost: r });
                }
            }
        }
        let seen = std::cell::Cell::new(0);
        let unreachable = vec![false; ub.len()];
        let s = select_by_sweep(
            ub,
            &unreachable,
            events.into_iter().inspect(|e| {
                if let SweepEvent::Radius(r) = e {
                    seen.set(*r)
                }
            }),
            |i, r, _| ub[i] - r as f64,
            |i, cost, _| {
                let reward = ub[i] - cost as f64;
                Some(Evaluation { reward, summary: reward, payload: i })
            },
        );
        (s.best.map(|(i, _)| i), s.outcomes, seen.get())
    }

    #[test]
    fn sweep_stops_once_no_bound_at_the_radius_beats_the_best() {
        // R = ub - l. Candidate 2 (ub 7) at cost 1: R = 6. Candidate 0 (ub
        // 5) at cost 3: R = 2. Candidate 1 (ub 9) at cost 8 would give 1.
        // At radius 2 candidate 1's bound is 9 - 2 = 7 >= 6, at 3 it ties
        // 6 (still blocking: a tie could win from a lower index), at 4 it
        // is 5 < 6: the sweep stops there, never reaching candidate 1.
        let (best, out, last_radius) = sweep(&[5.0, 9.0, 7.0], &[Some(3), Some(8), Some(1)], 10);
        assert_eq!(best, Some(2));
        assert_eq!(last_radius, 4);
        assert_eq!(out[0], CandidateOutcome::Evaluated(2.0));
        assert_eq!(out[1], CandidateOutcome::Pruned);
        assert_eq!(out[2], CandidateOutcome::Evaluated(6.0));
    }

    #[test]
    fn sweep_breaks_ties_by_lowest_index_and_marks_the_unreached_unreachable() {
        // Candidates 0 and 1 both end at R = 4 (ub 6 at cost 2, ub 5 at
        // cost 1); 1 is reached first, 0 still ties and wins. Candidate 2
        // is never reached before the cells run out: unreachable.
        let (best, out, _) = sweep(&[6.0, 5.0, 3.0], &[Some(2), Some(1), None], 2);
        assert_eq!(best, Some(0));
        assert_eq!(out[2], CandidateOutcome::Unreachable);
        let (best, out, _) = sweep(&[1.0], &[None], 3);
        assert_eq!((best, out), (None, vec![CandidateOutcome::Unreachable]));
    }

    #[test]
    fn sweep_agrees_with_exhaustive_search_on_many_random_cases() {
        // A small deterministic generator (no crate needed): 2,000 cases of
        // up to 8 candidates with integer bounds and costs, many ties.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = |m: u64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state % m
        };
        for _ in 0..2000 {
            let n = 1 + next(8) as usize;
            let ub: Vec<f64> = (0..n).map(|_| next(10) as f64).collect();
            let costs: Vec<Option<u64>> = (0..n).map(|_| (next(5) > 0).then(|| next(6))).collect();
            let rewards: Vec<Option<f64>> = (0..n).map(|i| costs[i].map(|c| ub[i] - c as f64)).collect();
            let (expected, _, _) = run(SelectionStrategy::Exhaustive, &ub, &rewards);
            let (got, out, _) = sweep(&ub, &costs, 6);
            assert_eq!(got, expected, "ub {ub:?} costs {costs:?}");
            for i in 0..n {
                if costs[i].is_none() {
                    assert!(!matches!(out[i], CandidateOutcome::Evaluated(_)), "{i} was never reached");
                }
            }
        }
    }
}
