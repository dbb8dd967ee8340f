//! `CalibrateLoopClosure`: a robot's loop-closure attempts in, the fitted
//! `P_LC` ([`alc_core::calibration`]) out. Validation names every field by
//! its path; the fit runs as an admitted job, like planning.

use crate::api::error::{Checked, FieldError, finite, num};
use crate::proto;
use alc_core::calibration::{Attempt, Calibration, CalibrationModel, Prior, ReliabilityBin};

/// Largest `l_-` an attempt may carry, metres: beyond any building, and
/// small enough that `l_-²` stays finite.
pub const MAX_L_MINUS: f64 = 1e15;

/// Largest prior centre of `c_v`: `tanh(c_v s)` is 1 to rounding far below.
pub const MAX_PRIOR_VIEW_SCORE_GAIN: f64 = 1e6;

/// The prior's standard deviation: in this range.
pub const PRIOR_LOG_SD: std::ops::RangeInclusive<f64> = 0.01..=10.0;

/// Bytes of working memory a request of `attempts` attempts holding
/// `members` members in all needs: the decoded attempts (a vector each, 16
/// bytes per member), a training copy for the cross-validation, and the
/// per-attempt log-odds.
pub fn memory_of(attempts: usize, members: usize) -> u64 {
    const BASE: u64 = 64 << 10;
    BASE + 2 * (48 * attempts as u64 + 16 * members as u64) + 16 * attempts as u64
}

/// The attempts and the prior of a request, every field checked.
pub fn attempts_and_prior(r: &proto::CalibrateLoopClosureRequest) -> Checked<(Vec<Attempt>, Prior)> {
    let defaults = alc_core::PlannerParams::default();
    let positive = |field: &str, v: Option<f64>, default: f64, max: f64| -> Checked<f64> {
        let v = finite(field, v.unwrap_or(default))?;
        if !(v > 0.0 && v <= max) {
            return Err(FieldError::new(field, format!("must be in (0, {}], got {}", num(max), num(v))));
        }
        Ok(v)
    };
    let view_score_gain = positive("prior_view_score_gain", r.prior_view_score_gain, defaults.view_score_gain, MAX_PRIOR_VIEW_SCORE_GAIN)?;
    let length_scale = positive("prior_loop_closure_length_scale", r.prior_loop_closure_length_scale, defaults.loop_closure_length_scale, MAX_L_MINUS)?;
    let log_sd = finite("prior_log_sd", r.prior_log_sd.unwrap_or(1.0))?;
    if !PRIOR_LOG_SD.contains(&log_sd) {
        return Err(FieldError::new(
            "prior_log_sd",
            format!("must be in [{}, {}], got {}", PRIOR_LOG_SD.start(), PRIOR_LOG_SD.end(), num(log_sd)),
        ));
    }
    let mut attempts = Vec::with_capacity(r.attempts.len());
    for (k, a) in r.attempts.iter().enumerate() {
        if a.members.is_empty() {
            return Err(FieldError::new(format!("attempts[{k}].members"), "must hold at least one member"));
        }
        let mut members = Vec::with_capacity(a.members.len());
        for (i, m) in a.members.iter().enumerate() {
            if !(m.view_score.is_finite() && (0.0..=1.0).contains(&m.view_score)) {
                return Err(FieldError::new(format!("attempts[{k}].members[{i}].view_score"), format!("must be in [0, 1], got {}", num(m.view_score))));
            }
            if !(m.l_minus.is_finite() && (0.0..=MAX_L_MINUS).contains(&m.l_minus)) {
                return Err(FieldError::new(
                    format!("attempts[{k}].members[{i}].l_minus"),
                    format!("must be in [0, {}] metres, got {}", num(MAX_L_MINUS), num(m.l_minus)),
                ));
            }
            members.push((m.view_score, m.l_minus));
        }
        attempts.push(Attempt { members, closed: a.closed });
    }
    Ok((attempts, Prior { view_score_gain, length_scale, log_sd }))
}

fn bins(bins: &[ReliabilityBin]) -> Vec<proto::ReliabilityBin> {
    bins.iter()
        .map(|b| proto::ReliabilityBin {
            lower: b.lower,
            upper: b.upper,
            attempts: u32::try_from(b.attempts).unwrap_or(u32::MAX),
            mean_predicted: b.mean_predicted,
            observed: b.observed,
        })
        .collect()
}

/// One model's diagnostics.
fn diagnostics(log_likelihood: f64, brier: f64, reliability: &[ReliabilityBin], iterations: usize, converged: bool) -> proto::CalibrationDiagnostics {
    proto::CalibrationDiagnostics { log_likelihood, brier, reliability: bins(reliability), iterations: u32::try_from(iterations).unwrap_or(u32::MAX), converged }
}

/// The response of a calibration.
pub fn response(c: &Calibration) -> proto::CalibrateLoopClosureResponse {
    let recalibration = |r: alc_core::probability::Recalibration| proto::LoopClosureRecalibration { intercept: r.intercept, slope: r.slope };
    let f = &c.fit;
    let r = &c.recalibrated;
    proto::CalibrateLoopClosureResponse {
        parameters: Some(proto::PlannerParameters {
            view_score_gain: Some(f.view_score_gain),
            loop_closure_length_scale: Some(f.length_scale),
            loop_closure_recalibration: c.recalibration().map(recalibration),
            ..Default::default()
        }),
        model: match c.model {
            CalibrationModel::Paper => proto::CalibrationModel::Paper,
            CalibrationModel::Recalibrated => proto::CalibrationModel::Recalibrated,
        }
        .into(),
        view_score_gain_log_standard_error: f.log_standard_errors[0],
        loop_closure_length_scale_log_standard_error: f.log_standard_errors[1],
        correlation: f.correlation,
        paper: Some(diagnostics(f.log_likelihood, f.brier, &f.reliability, f.iterations, f.converged)),
        recalibration: Some(recalibration(r.recalibration)),
        recalibration_intercept_standard_error: r.standard_errors[0],
        recalibration_log_slope_standard_error: r.standard_errors[1],
        recalibrated: Some(diagnostics(r.log_likelihood, r.brier, &r.reliability, r.iterations, r.converged)),
        cross_validation: c.cross_validation.map(|v| proto::CrossValidation {
            folds: v.folds as u32,
            paper_log_loss: v.paper_log_loss,
            recalibrated_log_loss: v.recalibrated_log_loss,
            paper_brier: v.paper_brier,
            recalibrated_brier: v.recalibrated_brier,
            difference_standard_error: v.difference_standard_error,
        }),
    }
}
