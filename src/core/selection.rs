//! Target selection over the candidates: branch and bound (Alg. 2) and the
//! exhaustive reference. Both choose the candidate with the largest reward,
//! ties going to the lowest candidate index, so they always agree.

/// How the best candidate is found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SelectionStrategy {
    /// Alg. 2: A* only for candidates whose `R_ub` can still beat the best
    /// reward found.
    #[default]
    BranchAndBound,
    /// A* to every candidate.
    Exhaustive,
}

/// What selection did with one candidate.
#[derive(Clone, Debug, PartialEq)]
pub enum CandidateOutcome<T> {
    /// The map distance was computed; `T` is the evaluation summary.
    Evaluated(T),
    /// The map search found no path.
    Unreachable,
    /// Branch and bound skipped it: `R_ub < R(τ*)`.
    Pruned,
}

/// One evaluation: the reward, a summary kept for every candidate, and a
/// payload (the path) kept only for the best so far.
pub struct Evaluation<T, P> {
    /// `R(τ)`.
    pub reward: f64,
    /// Kept in the candidate's outcome.
    pub summary: T,
    /// Kept only while the candidate is the best.
    pub payload: P,
}

/// The result of selection.
pub struct Selection<T, P> {
    /// One outcome per candidate, in candidate order.
    pub outcomes: Vec<CandidateOutcome<T>>,
    /// The chosen candidate τ* with its payload; `None` when no candidate
    /// was reachable.
    pub best: Option<(usize, P)>,
}

/// Chooses τ*. `upper_bounds[i]` is `R_ub(τ_i)`; `evaluate(i)` runs the map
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
                // Alg. 2 line 14: a strictly larger reward replaces τ*; an
                // equal one replaces it only from a lower index, which makes
                // the choice independent of the visiting order.
                let better = match best {
                    None => true,
                    Some((b, r, _)) => e.reward > *r || (e.reward == *r && i < *b),
                };
                if better {
                    *best = Some((i, e.reward, e.payload));
                }
            }
        }
    };
    match strategy {
        SelectionStrategy::Exhaustive => {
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
}
