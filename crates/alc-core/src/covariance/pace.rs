//! How long the uninterruptible steps of a sparse factorization take on
//! this machine, so that a step which would not end before the caller's
//! deadline is refused before it starts instead of holding its worker past
//! the deadline.
//!
//! The three steps of [`Linearization::factor_cancellable`](super::Linearization::factor_cancellable)
//! cannot check a cancel token while they run: the nested-dissection
//! ordering (METIS), the symbolic analysis and the numeric factorization
//! (faer). Each step's time is about proportional to a count known before
//! it starts ([`Step::units`]): the ordering's to `(b + a) log₂ b` for `b`
//! variable blocks with `a` adjacency entries, the analysis's to the
//! entries of `Λ`'s upper triangle, the numeric factorization's to its
//! multiply-adds when the factor is simplicial (column by column, no
//! dense kernels) and to its values when it is supernodal (dense kernels,
//! whose speed grows with the supernodes' size about as their
//! multiply-adds per value do) ([`FactorCost`]). A [`Pace`] keeps, per step, the time per unit this
//! process has seen: set by [`calibrate`] (which a server runs once at
//! start-up) and moved half-way (in logarithms) towards every step that
//! ran since. A step is
//! refused when its units times that pace, times [`HEADROOM`], exceed the
//! time left.

use super::cholesky::FactorCost;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// An uninterruptible step of a sparse factorization.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// The nested-dissection ordering by METIS.
    Ordering,
    /// faer's symbolic analysis (with its AMD ordering when there is no
    /// nested dissection).
    Analysis,
    /// faer's numeric factorization of a simplicial factor.
    Simplicial,
    /// faer's numeric factorization of a supernodal factor.
    Supernodal,
}

impl Step {
    const ALL: [Step; 4] = [Step::Ordering, Step::Analysis, Step::Simplicial, Step::Supernodal];

    fn index(self) -> usize {
        self as usize
    }

    /// Its name in a message: "the nested-dissection ordering", ….
    pub fn name(self) -> &'static str {
        match self {
            Step::Ordering => "the nested-dissection ordering",
            Step::Analysis => "the symbolic analysis",
            Step::Simplicial | Step::Supernodal => "the numeric factorization",
        }
    }

    /// The ordering's units for `blocks` variable blocks whose adjacency
    /// lists hold `adjacency` entries in all: `(blocks + adjacency) ·
    /// log₂ blocks`.
    pub fn ordering_units(blocks: usize, adjacency: usize) -> f64 {
        (blocks + adjacency) as f64 * (blocks.max(2) as f64).log2()
    }

    /// The analysis's units for an upper triangle with `entries` stored
    /// entries and `columns` columns: `entries + columns`.
    pub fn analysis_units(entries: usize, columns: usize) -> f64 {
        (entries + columns) as f64
    }

    /// The numeric factorization's step and units: a simplicial factor's
    /// multiply-adds, a supernodal factor's values.
    pub fn numeric(cost: &FactorCost) -> (Step, f64) {
        if cost.supernodal { (Step::Supernodal, cost.values as f64) } else { (Step::Simplicial, cost.flops) }
    }
}

/// A step is started only when its predicted time times this fits in the
/// time left. A step may run longer than predicted (the machine's load
/// changed, the pace came from other shapes), and one that ends just before
/// the deadline leaves the planning after it no time anyway: with half its
/// time to spare, a step that runs up to 1.5 times as long as predicted
/// still ends in time.
pub const HEADROOM: f64 = 1.5;

/// Steps shorter than this are not observed: their time is mostly the
/// clock's resolution and the cache's state, not the pace.
const SHORTEST_OBSERVED: Duration = Duration::from_millis(2);

/// Weight of a new observation in the pace (of its logarithm): one step
/// that ran twice as long as predicted (a machine that became loaded)
/// moves the pace by √2.
const NEW_WEIGHT: f64 = 0.5;

/// The time per unit of each [`Step`] this process has seen. Shared by
/// every factorization of the process ([`Pace::global`]); a value of its
/// own serves tests.
#[derive(Debug)]
pub struct Pace {
    /// Nanoseconds per unit, as `f64` bits; 0 until the step is observed.
    ns_per_unit: [AtomicU64; 4],
}

impl Default for Pace {
    fn default() -> Self {
        Self::new()
    }
}

static GLOBAL: Pace = Pace::new();

impl Pace {
    /// A pace that has observed nothing: it predicts nothing.
    pub const fn new() -> Self {
        Self { ns_per_unit: [AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0)] }
    }

    /// The process's pace, which [`Linearization::factor_cancellable`](super::Linearization::factor_cancellable)
    /// predicts with and teaches.
    pub fn global() -> &'static Pace {
        &GLOBAL
    }

    /// Nanoseconds per unit of `step`, `None` before its first
    /// observation.
    pub fn ns_per_unit(&self, step: Step) -> Option<f64> {
        let v = f64::from_bits(self.ns_per_unit[step.index()].load(Ordering::Relaxed));
        (v > 0.0).then_some(v)
    }

    /// Records that `step` did `units` of work in `elapsed`. The pace moves
    /// towards it geometrically (half of the way, in logarithms); the
    /// first observation sets it. Steps shorter than 2 ms are ignored.
    pub fn observe(&self, step: Step, units: f64, elapsed: Duration) {
        if elapsed < SHORTEST_OBSERVED || !(units >= 1.0) {
            return;
        }
        let seen = elapsed.as_nanos() as f64 / units;
        let cell = &self.ns_per_unit[step.index()];
        // A lost update between two concurrent observers only drops one
        // of them.
        let old = f64::from_bits(cell.load(Ordering::Relaxed));
        let new = if old > 0.0 { (old.ln() * (1.0 - NEW_WEIGHT) + seen.ln() * NEW_WEIGHT).exp() } else { seen };
        cell.store(new.to_bits(), Ordering::Relaxed);
    }

    /// How long `step` takes for `units`, `None` before it was observed.
    pub fn predict(&self, step: Step, units: f64) -> Option<Duration> {
        let ns = self.ns_per_unit(step)? * units;
        ns.is_finite().then(|| Duration::from_nanos(ns.min(u64::MAX as f64) as u64))
    }

    /// Whether each step has been observed.
    pub fn is_calibrated(&self) -> bool {
        Step::ALL.iter().all(|&s| self.ns_per_unit(s).is_some())
    }
}

/// A step that would not end before the deadline: what it would have
/// taken and the time that was left.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overrun {
    /// The step refused.
    pub step: Step,
    /// Its predicted time.
    pub predicted: Duration,
    /// The time that was left before the deadline.
    pub left: Duration,
}

impl Pace {
    /// `Err` when `step` with `units`, predicted to take `t`, would not
    /// leave `t / 2` of `left` to spare ([`HEADROOM`]); `Ok` when it fits,
    /// when there is no deadline, and before the step was first observed.
    pub fn admit(&self, step: Step, units: f64, left: Option<Duration>) -> Result<(), Overrun> {
        let (Some(left), Some(predicted)) = (left, self.predict(step, units)) else { return Ok(()) };
        if predicted.mul_f64(HEADROOM) > left { Err(Overrun { step, predicted, left }) } else { Ok(()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn the_first_observation_sets_the_pace_and_later_ones_move_it_half_way_in_logarithms() {
        let pace = Pace::new();
        assert_eq!(pace.predict(Step::Simplicial, 1e6), None, "nothing observed: no prediction");
        // 10⁵ units in 10 ms: 100 ns per unit.
        pace.observe(Step::Simplicial, 1e5, 10 * MS);
        assert_eq!(pace.ns_per_unit(Step::Simplicial), Some(100.0));
        assert_eq!(pace.predict(Step::Simplicial, 3e5), Some(30 * MS));
        // 10⁴ units in 4 ms: 400 ns per unit. exp(½ ln 100 + ½ ln 400)
        // = √(100 · 400) = 200.
        pace.observe(Step::Simplicial, 1e4, 4 * MS);
        let v = pace.ns_per_unit(Step::Simplicial).unwrap();
        assert!((v - 200.0).abs() < 1e-9, "{v}");
        // A step under 2 ms, or without units, teaches nothing.
        pace.observe(Step::Simplicial, 1.0, Duration::from_micros(1999));
        pace.observe(Step::Simplicial, 0.0, 100 * MS);
        assert!((pace.ns_per_unit(Step::Simplicial).unwrap() - 200.0).abs() < 1e-9);
        // Steps are kept apart.
        assert_eq!(pace.ns_per_unit(Step::Ordering), None);
        assert!(!pace.is_calibrated());
        pace.observe(Step::Ordering, 1e3, 2 * MS);
        pace.observe(Step::Analysis, 1e3, 2 * MS);
        assert!(!pace.is_calibrated());
        pace.observe(Step::Supernodal, 1e3, 2 * MS);
        assert!(pace.is_calibrated());
    }

    #[test]
    fn a_step_is_refused_when_its_prediction_leaves_less_than_half_of_it_to_spare() {
        let pace = Pace::new();
        assert_eq!(pace.admit(Step::Analysis, 1e9, Some(MS)), Ok(()), "unobserved: admitted");
        pace.observe(Step::Analysis, 1e6, 50 * MS); // 50 ns per unit
        // 10⁶ units: 50 ms, started with 75 ms left (50 · 1.5), not with
        // 74 ms.
        assert_eq!(pace.admit(Step::Analysis, 1e6, Some(75 * MS)), Ok(()), "half its time to spare fits");
        assert_eq!(pace.admit(Step::Analysis, 1e6, Some(74 * MS)), Err(Overrun { step: Step::Analysis, predicted: 50 * MS, left: 74 * MS }));
        assert_eq!(pace.admit(Step::Analysis, 1e9, None), Ok(()), "no deadline");
        assert_eq!(
            pace.admit(Step::Analysis, 2e6, Some(60 * MS)),
            Err(Overrun { step: Step::Analysis, predicted: 100 * MS, left: 60 * MS })
        );
    }

    #[test]
    fn units_of_each_step() {
        // (4 blocks + 12 adjacency entries) · log₂ 4 = 32.
        assert_eq!(Step::ordering_units(4, 12), 32.0);
        // One block: log₂ of 2, not of 1 (0).
        assert_eq!(Step::ordering_units(1, 0), 1.0);
        assert_eq!(Step::analysis_units(10, 4), 14.0);
        assert_eq!(Step::numeric(&FactorCost { values: 10, flops: 640.0, supernodes: 3, supernodal: true }), (Step::Supernodal, 10.0));
        assert_eq!(Step::numeric(&FactorCost { values: 10, flops: 640.0, supernodes: 3, supernodal: false }), (Step::Simplicial, 640.0));
    }
}
