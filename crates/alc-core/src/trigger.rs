//! When to go for a loop closure (Sec. VI-A): trigger when `ΔU(τ*)` beats a
//! threshold that falls monotonically with the time since the last active
//! loop closure.

/// The shape of the decline.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ThresholdShape {
    /// `θ(t) = floor + (initial - floor) exp(-t / T)`.
    #[default]
    Exponential,
    /// `θ(t) = max(floor, initial - (initial - floor) t / T)`.
    Linear,
}

/// The threshold schedule `θ(t)`, in units of `ΔU`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ThresholdSchedule {
    /// Shape of the decline.
    pub shape: ThresholdShape,
    /// `θ(0)`.
    pub initial: f64,
    /// `lim θ(t)` as `t` grows; `0 <= floor <= initial`.
    pub floor: f64,
    /// `T`, seconds, > 0.
    pub time_constant: f64,
}

impl Default for ThresholdSchedule {
    fn default() -> Self {
        Self { shape: ThresholdShape::Exponential, initial: 10.0, floor: 2.0, time_constant: 120.0 }
    }
}

impl ThresholdSchedule {
    /// `θ(t)` for `t` seconds since the last active loop closure
    /// (negative `t` counts as 0). Non-increasing in `t`.
    ///
    /// ```
    /// use alc_core::{ThresholdSchedule, ThresholdShape};
    ///
    /// // The default: from 10 down to 2, exponentially with T = 120 s.
    /// let schedule = ThresholdSchedule::default();
    /// assert_eq!(schedule.threshold(0.0), 10.0);
    /// assert!((schedule.threshold(120.0) - (2.0 + 8.0 / std::f64::consts::E)).abs() < 1e-12);
    /// assert!(schedule.threshold(600.0) < schedule.threshold(120.0));
    ///
    /// // Linear: 10 − 8 t / T until the floor.
    /// let linear = ThresholdSchedule { shape: ThresholdShape::Linear, ..schedule };
    /// assert_eq!(linear.threshold(60.0), 6.0);
    /// assert_eq!(linear.threshold(1e6), 2.0);
    /// ```
    pub fn threshold(&self, seconds: f64) -> f64 {
        let t = seconds.max(0.0);
        let span = self.initial - self.floor;
        match self.shape {
            ThresholdShape::Exponential => self.floor + span * (-t / self.time_constant).exp(),
            ThresholdShape::Linear => (self.initial - span * t / self.time_constant).max(self.floor),
        }
    }
}

/// Sec. VI-A: the planner is activated when the uncertainty reduction at τ*
/// surpasses the threshold in force.
pub fn should_trigger(reduction: f64, threshold: f64) -> bool {
    reduction > threshold
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exponential_schedule_by_hand() {
        // initial 10, floor 2, T = 60 s. At t = 60: 2 + 8/e = 4.943035529371538.
        let s = ThresholdSchedule { shape: ThresholdShape::Exponential, initial: 10.0, floor: 2.0, time_constant: 60.0 };
        assert_eq!(s.threshold(0.0), 10.0);
        assert!((s.threshold(60.0) - 4.943035529371538).abs() < 1e-12);
        assert!((s.threshold(1e9) - 2.0).abs() < 1e-12);
        assert_eq!(s.threshold(-5.0), 10.0);
    }

    #[test]
    fn linear_schedule_by_hand() {
        // initial 10, floor 2, T = 80 s: slope 0.1 per second.
        let s = ThresholdSchedule { shape: ThresholdShape::Linear, initial: 10.0, floor: 2.0, time_constant: 80.0 };
        assert!((s.threshold(20.0) - 8.0).abs() < 1e-12);
        assert_eq!(s.threshold(80.0), 2.0);
        assert_eq!(s.threshold(500.0), 2.0);
    }

    #[test]
    fn schedules_never_rise() {
        for shape in [ThresholdShape::Exponential, ThresholdShape::Linear] {
            let s = ThresholdSchedule { shape, ..Default::default() };
            let mut last = f64::INFINITY;
            for k in 0..1000 {
                let th = s.threshold(k as f64 * 0.7);
                assert!(th <= last && th >= s.floor);
                last = th;
            }
        }
    }

    #[test]
    fn trigger_needs_strictly_more_than_the_threshold() {
        assert!(should_trigger(5.1, 5.0));
        assert!(!should_trigger(5.0, 5.0));
    }
}
