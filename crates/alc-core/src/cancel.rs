//! Cooperative cancellation of a planning computation.
//!
//! The service sets the flag when a request's deadline expires or its
//! client goes away; the searches check it at every expansion (one relaxed
//! atomic load) and stop, so the worker is free for the next request.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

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
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every holder to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether [`Cancel::cancel`] was called on any clone.
    #[inline]
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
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
}
