//! Cooperative cancellation of a planning computation, and the working
//! memory it may take.
//!
//! The service sets the flag when a request's deadline expires or its
//! client goes away; the searches check it at every expansion (one relaxed
//! atomic load) and stop, so the worker is free for the next request. A
//! token may also carry the caller's memory budget: a phase whose size is
//! known only once it has started (a sparse factor, after its symbolic
//! analysis) reserves it there before allocating it. And it may carry the
//! caller's deadline, so that a step that cannot be interrupted (a sparse
//! factorization's) is refused up front when it would not end in time.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A shared cancellation flag. Clones share the flag.
///
/// ```
/// use alc_core::Cancel;
///
/// let cancel = Cancel::new();
/// let worker = cancel.clone();
/// assert!(!worker.is_cancelled());
/// cancel.cancel();
/// assert!(worker.is_cancelled(), "the clone sees it");
/// ```
///
/// A [`Planner`](crate::Planner) given a token stops with
/// [`PlanError::Cancelled`](crate::planner::PlanError::Cancelled) soon after
/// it is set.
#[derive(Clone, Default)]
pub struct Cancel(Arc<Inner>);

/// What reserves working memory: `Err` (a message for the client) when
/// the budget refuses.
type Reserve = dyn Fn(u64) -> Result<(), String> + Send + Sync;

#[derive(Default)]
struct Inner {
    flag: AtomicBool,
    reserve: Option<Box<Reserve>>,
    deadline: Option<Instant>,
}

impl std::fmt::Debug for Cancel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cancel")
            .field("cancelled", &self.is_cancelled())
            .field("budget", &self.0.reserve.is_some())
            .field("deadline", &self.0.deadline)
            .finish()
    }
}

impl Cancel {
    /// A flag that is not set, without a memory budget.
    pub fn new() -> Self {
        Self::default()
    }

    /// A flag that is not set, whose [`Cancel::reserve`] asks `reserve`.
    pub fn with_budget(reserve: impl Fn(u64) -> Result<(), String> + Send + Sync + 'static) -> Self {
        Self::with_budget_and_deadline(reserve, None)
    }

    /// [`Cancel::with_budget`] that also carries the caller's deadline
    /// ([`Cancel::time_left`]). The deadline does not set the flag: the
    /// caller still cancels when it expires.
    pub fn with_budget_and_deadline(
        reserve: impl Fn(u64) -> Result<(), String> + Send + Sync + 'static,
        deadline: Option<Instant>,
    ) -> Self {
        Self(Arc::new(Inner { flag: AtomicBool::new(false), reserve: Some(Box::new(reserve)), deadline }))
    }

    /// A flag that is not set, without a memory budget, with `deadline`.
    pub fn with_deadline(deadline: Instant) -> Self {
        Self(Arc::new(Inner { flag: AtomicBool::new(false), reserve: None, deadline: Some(deadline) }))
    }

    /// The time left before the caller's deadline (zero once it passed),
    /// `None` without one.
    pub fn time_left(&self) -> Option<Duration> {
        self.0.deadline.map(|d| d.saturating_duration_since(Instant::now()))
    }

    /// Asks every holder to stop.
    pub fn cancel(&self) {
        self.0.flag.store(true, Ordering::Relaxed);
    }

    /// Whether [`Cancel::cancel`] was called on any clone.
    #[inline]
    pub fn is_cancelled(&self) -> bool {
        self.0.flag.load(Ordering::Relaxed)
    }

    /// Reserves `bytes` more working memory from the caller's budget before
    /// they are allocated: `Err` with the budget's message when it refuses;
    /// always `Ok` without a budget.
    pub fn reserve(&self, bytes: u64) -> Result<(), String> {
        match &self.0.reserve {
            Some(r) => r(bytes),
            None => Ok(()),
        }
    }
}

/// Cancels its flag when dropped: held by the code waiting for the result,
/// so that dropping the wait (a deadline, a disconnect) stops the work.
#[derive(Debug)]
pub struct CancelOnDrop(pub Cancel);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_and_the_guard_sets_it() {
        let c = Cancel::new();
        let seen = c.clone();
        assert!(!seen.is_cancelled());
        drop(CancelOnDrop(c));
        assert!(seen.is_cancelled());
    }

    #[test]
    fn a_budget_is_asked_and_its_refusal_passed_on() {
        let asked = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let seen = asked.clone();
        let c = Cancel::with_budget(move |b| {
            let total = seen.fetch_add(b, Ordering::Relaxed) + b;
            if total > 100 { Err(format!("{total} bytes")) } else { Ok(()) }
        });
        let clone = c.clone();
        assert_eq!(clone.reserve(60), Ok(()));
        assert_eq!(c.reserve(60), Err("120 bytes".to_string()));
        assert_eq!(asked.load(Ordering::Relaxed), 120);
        assert_eq!(Cancel::new().reserve(u64::MAX), Ok(()));
    }

    #[test]
    fn a_deadline_gives_the_time_left_and_does_not_cancel() {
        assert_eq!(Cancel::new().time_left(), None);
        let c = Cancel::with_deadline(Instant::now() + Duration::from_secs(60));
        let left = c.clone().time_left().unwrap();
        assert!(left > Duration::from_secs(59) && left <= Duration::from_secs(60), "{left:?}");
        let past = Cancel::with_budget_and_deadline(|_| Ok(()), Some(Instant::now() - Duration::from_secs(1)));
        assert_eq!(past.time_left(), Some(Duration::ZERO));
        assert!(!past.is_cancelled(), "a deadline alone does not set the flag");
    }
}
