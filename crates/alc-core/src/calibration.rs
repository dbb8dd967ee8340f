//! Calibrating `P_LC` from a robot's own loop-closure attempts: the
//! paper's first future work (Sec. VIII, "data-driven methods to model the
//! probability of getting loop closures").
//!
//! An **attempt** is one active loop-closure trip: the keyframes of the
//! target the service proposed, each with its view score `s_i` and its
//! `l_-,i` (metres, [`l_minus`](crate::probability::l_minus)), and whether
//! a loop closed when the robot got there. Eq. 9 with the model of
//! Sec. V-B predicts it:
//!
//! `P(c_v, c_l) = 1 − Π_i (1 − tanh(c_v s_i) · exp(−l_i² / c_l²))`.
//!
//! [`fit`] finds the maximum a posteriori `c_v`, `c_l` given the attempts
//! and a log-normal prior on each, centred on the parameters in use, so
//! that a handful of attempts cannot swing them far: in `θ = (ln c_v,
//! ln c_l)` the negative log posterior is
//!
//! `E(θ) = −Σ_k [y_k ln P_k + (1 − y_k) ln(1 − P_k)] + |θ − θ_0|² / (2 σ²)`.
//!
//! It is minimised by Newton's method with a backtracking line search on
//! the analytic gradient; the Hessian is the central difference of the
//! gradient. Standard errors come from the observed information (the
//! Hessian at the optimum): `se(ln c) = √(H⁻¹)_cc`, so a 95 % interval for
//! `c_v` is `c_v · exp(±1.96 se)`. The diagnostics are the log-likelihood,
//! the Brier score and a reliability table, all at the fitted parameters.
//!
//! **A still monotone alternative** ([`CalibrationModel::Recalibrated`]):
//! the paper claims monotonicity (Sec. V-B: increasing in the view score,
//! decreasing in the relative uncertainty), not the tanh·exp shape or the
//! independence of Eq. 9's members. [`fit_recalibration`] fits a logistic
//! map of Eq. 9's log-odds, `P' = σ(a + b · logit(P))` with `b > 0`
//! ([`Recalibration`]): it keeps every monotonicity of `P`, so the
//! planner's bounds stay valid. [`calibrate`] fits both and chooses the
//! recalibrated model only when its [`FOLDS`]-fold held-out log-loss is
//! lower.
//!
//! Cost: each evaluation of `E` and its gradient is one pass over every
//! member of every attempt, `O(M)` for `M` members in all; a fit makes at
//! most [`MAX_ITERATIONS`] Newton steps of at most 5 evaluations each plus
//! 4 for the Hessian, and checks its [`Cancel`] token before each. Memory:
//! the reliability table's 10 bins and the attempts it is given.

use crate::cancel::Cancel;
use crate::probability::{Recalibration, logit, sigmoid};

/// One active loop-closure attempt.
#[derive(Clone, Debug, PartialEq)]
pub struct Attempt {
    /// Per keyframe of the target: (view score in [0, 1], `l_-` in metres,
    /// ≥ 0).
    pub members: Vec<(f64, f64)>,
    /// Whether a loop closed.
    pub closed: bool,
}

/// The prior: log-normal on each parameter, centred on the parameters in
/// use.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    /// `c_v` at the prior's centre, > 0.
    pub view_score_gain: f64,
    /// `c_l` at the prior's centre, metres, > 0.
    pub length_scale: f64,
    /// Standard deviation of `ln c_v` and of `ln c_l`, > 0: 1 lets the
    /// data move a parameter by a factor of e with about as much evidence
    /// against the centre as one standard deviation of a Gaussian.
    pub log_sd: f64,
}

/// A bin of the reliability table: the attempts whose predicted
/// probability is in `[lower, upper)` (the last bin includes 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReliabilityBin {
    /// The bin's lowest predicted probability.
    pub lower: f64,
    /// Its end (excluded, except 1 in the last bin).
    pub upper: f64,
    /// Attempts in the bin.
    pub attempts: usize,
    /// Their mean predicted probability (0 when empty).
    pub mean_predicted: f64,
    /// The fraction of them that closed a loop (0 when empty).
    pub observed: f64,
}

/// The result of [`fit`].
#[derive(Clone, Debug, PartialEq)]
pub struct Fit {
    /// `c_v`, dimensionless.
    pub view_score_gain: f64,
    /// `c_l`, metres.
    pub length_scale: f64,
    /// Standard errors of `ln c_v` and `ln c_l` from the observed
    /// information of the posterior.
    pub log_standard_errors: [f64; 2],
    /// Their correlation.
    pub correlation: f64,
    /// `Σ_k [y_k ln P_k + (1 − y_k) ln(1 − P_k)]` at the fit (nats).
    pub log_likelihood: f64,
    /// `Σ_k (P_k − y_k)² / n` at the fit (0 with no attempts).
    pub brier: f64,
    /// Ten bins of width 0.1 of the predicted probability.
    pub reliability: Vec<ReliabilityBin>,
    /// Newton steps taken.
    pub iterations: usize,
    /// Whether the gradient fell below the tolerance before
    /// [`MAX_ITERATIONS`].
    pub converged: bool,
}

/// Why a fit did not run.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// A field out of its range, named by its path.
    #[error("{field}: {message}")]
    Invalid {
        /// The field's path, as `attempts[3].members[0].view_score`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// The token was cancelled.
    #[error("cancelled")]
    Cancelled,
}

/// Newton steps at most.
pub const MAX_ITERATIONS: usize = 100;

/// Predicted probabilities are kept in `[EPS, 1 − EPS]` inside the
/// logarithms, so that an attempt the model calls impossible costs a
/// finite amount.
const EPS: f64 = 1e-12;

/// The gradient norm (nats per unit of `ln c`) at which a fit has
/// converged.
const TOLERANCE: f64 = 1e-8;

/// `P` of Eq. 9 for one attempt's members at `c_v`, `c_l` (the paper's
/// family), and its gradient in `(ln c_v, ln c_l)`.
///
/// With `q_i = tanh(c_v s_i) e_i`, `e_i = exp(−l_i²/c_l²)` and
/// `M = Π (1 − q_i) = 1 − P`: `∂P/∂θ = M Σ_i (∂q_i/∂θ) / (1 − q_i)`, where
/// `∂q_i/∂ln c_v = c_v s_i sech²(c_v s_i) e_i` and
/// `∂q_i/∂ln c_l = tanh(c_v s_i) e_i · 2 l_i² / c_l²`. A member with
/// `q_i = 1` makes `P = 1` with zero gradient.
pub fn attempt_probability(members: &[(f64, f64)], view_score_gain: f64, length_scale: f64) -> (f64, [f64; 2]) {
    let mut miss = 1.0;
    let mut sum = [0.0f64; 2];
    for &(s, l) in members {
        let t = (view_score_gain * s).tanh();
        let e = (-(l / length_scale).powi(2)).exp();
        let q = (t * e).clamp(0.0, 1.0);
        if q >= 1.0 {
            return (1.0, [0.0, 0.0]);
        }
        miss *= 1.0 - q;
        let sech2 = 1.0 - t * t;
        sum[0] += view_score_gain * s * sech2 * e / (1.0 - q);
        sum[1] += t * e * 2.0 * (l / length_scale).powi(2) / (1.0 - q);
    }
    (1.0 - miss, [miss * sum[0], miss * sum[1]])
}

/// Checks every field, naming it by its path (`attempts[3].members[0]
/// .view_score`, `prior.log_sd`).
pub fn validate(attempts: &[Attempt], prior: &Prior) -> Result<(), CalibrationError> {
    let invalid = |field: String, message: &str| Err(CalibrationError::Invalid { field, message: message.to_string() });
    for (name, v) in [("prior.view_score_gain", prior.view_score_gain), ("prior.length_scale", prior.length_scale), ("prior.log_sd", prior.log_sd)] {
        if !(v.is_finite() && v > 0.0) {
            return invalid(name.to_string(), "must be finite and > 0");
        }
    }
    for (k, a) in attempts.iter().enumerate() {
        if a.members.is_empty() {
            return invalid(format!("attempts[{k}].members"), "must not be empty");
        }
        for (i, &(s, l)) in a.members.iter().enumerate() {
            if !(s.is_finite() && (0.0..=1.0).contains(&s)) {
                return invalid(format!("attempts[{k}].members[{i}].view_score"), "must be in [0, 1]");
            }
            if !(l.is_finite() && l >= 0.0) {
                return invalid(format!("attempts[{k}].members[{i}].l_minus"), "must be finite and >= 0 (metres)");
            }
        }
    }
    Ok(())
}

/// The negative log posterior `E(θ)` and its gradient.
fn objective(attempts: &[Attempt], prior: &Prior, theta: [f64; 2]) -> (f64, [f64; 2]) {
    let (cv, cl) = (theta[0].exp(), theta[1].exp());
    let centre = [prior.view_score_gain.ln(), prior.length_scale.ln()];
    let var = prior.log_sd * prior.log_sd;
    let mut e = 0.0;
    let mut g = [0.0; 2];
    for c in 0..2 {
        e += (theta[c] - centre[c]).powi(2) / (2.0 * var);
        g[c] += (theta[c] - centre[c]) / var;
    }
    for a in attempts {
        let (p, dp) = attempt_probability(&a.members, cv, cl);
        let p = p.clamp(EPS, 1.0 - EPS);
        // d/dθ of −[y ln p + (1−y) ln(1−p)] = −dp (y/p − (1−y)/(1−p)).
        let w = if a.closed {
            e -= p.ln();
            -1.0 / p
        } else {
            e -= (1.0 - p).ln();
            1.0 / (1.0 - p)
        };
        for c in 0..2 {
            g[c] += w * dp[c];
        }
    }
    (e, g)
}

/// The Hessian of `f` at `theta` by central differences of its gradient
/// (symmetrised): 4 evaluations.
fn hessian(f: &dyn Fn([f64; 2]) -> (f64, [f64; 2]), theta: [f64; 2]) -> [[f64; 2]; 2] {
    let h = 1e-5;
    let mut m = [[0.0; 2]; 2];
    for c in 0..2 {
        let (mut up, mut down) = (theta, theta);
        up[c] += h;
        down[c] -= h;
        let (gu, gd) = (f(up).1, f(down).1);
        for r in 0..2 {
            m[r][c] = (gu[r] - gd[r]) / (2.0 * h);
        }
    }
    let off = 0.5 * (m[0][1] + m[1][0]);
    [[m[0][0], off], [off, m[1][1]]]
}

fn inverse(m: [[f64; 2]; 2]) -> Option<[[f64; 2]; 2]> {
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    (det.is_finite() && det > 0.0 && m[0][0] > 0.0).then(|| [[m[1][1] / det, -m[0][1] / det], [-m[1][0] / det, m[0][0] / det]])
}

/// Where Newton's method stopped.
struct Minimum {
    theta: [f64; 2],
    /// Standard errors of the two coordinates and their correlation, from
    /// the inverse Hessian at `theta`.
    standard_errors: [f64; 2],
    correlation: f64,
    iterations: usize,
    converged: bool,
}

/// Minimises `f` (value and gradient) from `start` by Newton's method with
/// a backtracking line search: at most [`MAX_ITERATIONS`] steps of at most
/// 5 evaluations plus 4 for the Hessian, the cancel token checked before
/// each step. Where the Hessian is not positive definite the step is the
/// steepest descent scaled by `prior_var` (the prior's curvature).
fn minimise(f: &dyn Fn([f64; 2]) -> (f64, [f64; 2]), start: [f64; 2], prior_var: f64, cancel: &Cancel) -> Result<Minimum, CalibrationError> {
    let mut theta = start;
    let (mut e, mut g) = f(theta);
    let mut iterations = 0;
    let mut converged = false;
    while iterations < MAX_ITERATIONS {
        if cancel.is_cancelled() {
            return Err(CalibrationError::Cancelled);
        }
        if g[0].hypot(g[1]) < TOLERANCE {
            converged = true;
            break;
        }
        iterations += 1;
        let step = match inverse(hessian(f, theta)) {
            Some(inv) => [-(inv[0][0] * g[0] + inv[0][1] * g[1]), -(inv[1][0] * g[0] + inv[1][1] * g[1])],
            None => [-prior_var * g[0], -prior_var * g[1]],
        };
        // Backtracking: halve until E falls (at most 5 tries), and keep
        // each step within one unit per coordinate.
        let scale = 1.0f64.min(1.0 / step[0].abs().max(step[1].abs()).max(1e-300));
        let mut t = scale;
        let mut moved = false;
        for _ in 0..5 {
            let next = [theta[0] + t * step[0], theta[1] + t * step[1]];
            let (en, gn) = f(next);
            if en.is_finite() && en <= e {
                theta = next;
                e = en;
                g = gn;
                moved = true;
                break;
            }
            t *= 0.5;
        }
        if !moved {
            // No descent along the step: the optimum to within rounding.
            converged = g[0].hypot(g[1]) < 1e-4;
            break;
        }
    }
    if cancel.is_cancelled() {
        return Err(CalibrationError::Cancelled);
    }
    let cov = inverse(hessian(f, theta)).unwrap_or([[f64::INFINITY, 0.0], [0.0, f64::INFINITY]]);
    let standard_errors = [cov[0][0].sqrt(), cov[1][1].sqrt()];
    let correlation = if standard_errors.iter().all(|s| s.is_finite()) { cov[0][1] / (standard_errors[0] * standard_errors[1]) } else { 0.0 };
    Ok(Minimum { theta, standard_errors, correlation, iterations, converged })
}

/// The maximum a posteriori `c_v`, `c_l` of the paper's family given
/// `attempts` and `prior` (see the module documentation), with its
/// standard errors and diagnostics. With no attempts it returns the
/// prior's centre with standard errors `prior.log_sd`.
///
/// ```
/// use alc_core::Cancel;
/// use alc_core::calibration::{Attempt, Prior, fit};
///
/// let prior = Prior { view_score_gain: 2.0, length_scale: 30.0, log_sd: 1.0 };
/// // Loops close at nearby, well-seen places and not at far ones.
/// let attempts: Vec<Attempt> = (0..40)
///     .map(|k| Attempt { members: vec![(0.8, if k % 2 == 0 { 2.0 } else { 60.0 })], closed: k % 2 == 0 })
///     .collect();
/// let f = fit(&attempts, &prior, &Cancel::new()).unwrap();
/// assert!(f.converged);
/// // 60 m of uncertainty closes nothing, so c_l falls below the prior's 30 m.
/// assert!(f.length_scale < 30.0);
/// ```
pub fn fit(attempts: &[Attempt], prior: &Prior, cancel: &Cancel) -> Result<Fit, CalibrationError> {
    validate(attempts, prior)?;
    let f = |theta: [f64; 2]| objective(attempts, prior, theta);
    let m = minimise(&f, [prior.view_score_gain.ln(), prior.length_scale.ln()], prior.log_sd * prior.log_sd, cancel)?;
    let (cv, cl) = (m.theta[0].exp(), m.theta[1].exp());
    let (log_likelihood, brier, reliability) = diagnostics(attempts, cv, cl);
    Ok(Fit {
        view_score_gain: cv,
        length_scale: cl,
        log_standard_errors: m.standard_errors,
        correlation: m.correlation,
        log_likelihood,
        brier,
        reliability,
        iterations: m.iterations,
        converged: m.converged,
    })
}

/// `ln(1 + e^x)` without overflow.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The negative log posterior of a [`Recalibration`] in `θ = (a, ln b)`
/// on the log-odds `z_k = logit(P_k)` of Eq. 9 and the outcomes, with the
/// prior `a ~ N(0, σ²)`, `ln b ~ N(0, σ²)` centred on the identity:
/// `E = Σ_k [softplus(u_k) − y_k u_k] + (a² + (ln b)²) / (2σ²)`,
/// `u_k = a + b z_k`; `∂E/∂a = Σ (p_k − y_k) + a/σ²`,
/// `∂E/∂ln b = Σ (p_k − y_k) b z_k + ln b / σ²`, `p_k = σ(u_k)`.
fn recalibration_objective(points: &[(f64, bool)], log_sd: f64, theta: [f64; 2]) -> (f64, [f64; 2]) {
    let (a, b) = (theta[0], theta[1].exp());
    let var = log_sd * log_sd;
    let mut e = (theta[0] * theta[0] + theta[1] * theta[1]) / (2.0 * var);
    let mut g = [theta[0] / var, theta[1] / var];
    for &(z, closed) in points {
        let u = a + b * z;
        let y = if closed { 1.0 } else { 0.0 };
        e += softplus(u) - y * u;
        let r = sigmoid(u) - y;
        g[0] += r;
        g[1] += r * b * z;
    }
    (e, g)
}

/// The result of [`fit_recalibration`].
#[derive(Clone, Debug, PartialEq)]
pub struct RecalibrationFit {
    /// The maximum a posteriori `a`, `b`.
    pub recalibration: Recalibration,
    /// Standard errors of `a` and of `ln b`.
    pub standard_errors: [f64; 2],
    /// Log-likelihood of the attempts under the recalibrated model (nats).
    pub log_likelihood: f64,
    /// Its Brier score.
    pub brier: f64,
    /// Its reliability table.
    pub reliability: Vec<ReliabilityBin>,
    /// Newton steps taken.
    pub iterations: usize,
    /// Whether the gradient fell below the tolerance.
    pub converged: bool,
}

/// The maximum a posteriori [`Recalibration`] of the paper's family at
/// `c_v`, `c_l` on `attempts` (prior: `a`, `ln b` each normal around the
/// identity with standard deviation `log_sd`). Cost: one pass over the
/// members, then `O(n)` per evaluation for `n` attempts.
pub fn fit_recalibration(attempts: &[Attempt], view_score_gain: f64, length_scale: f64, log_sd: f64, cancel: &Cancel) -> Result<RecalibrationFit, CalibrationError> {
    let points: Vec<(f64, bool)> = attempts.iter().map(|a| (logit(attempt_probability(&a.members, view_score_gain, length_scale).0), a.closed)).collect();
    let f = |theta: [f64; 2]| recalibration_objective(&points, log_sd, theta);
    let m = minimise(&f, [0.0, 0.0], log_sd * log_sd, cancel)?;
    let recalibration = Recalibration { intercept: m.theta[0], slope: m.theta[1].exp() };
    let (log_likelihood, brier, reliability) = score(points.iter().map(|&(z, y)| (recalibration.apply(sigmoid(z)), y)));
    Ok(RecalibrationFit { recalibration, standard_errors: m.standard_errors, log_likelihood, brier, reliability, iterations: m.iterations, converged: m.converged })
}

/// The model a calibration chose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CalibrationModel {
    /// The paper's family at the fitted `c_v`, `c_l`.
    Paper,
    /// The paper's family followed by the fitted [`Recalibration`].
    Recalibrated,
}

/// Held-out scores of both models.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CrossValidation {
    /// Folds: attempt `k` is held out in fold `k mod folds`.
    pub folds: usize,
    /// Mean held-out log-loss per attempt of the paper's family, nats.
    pub paper_log_loss: f64,
    /// The same for the recalibrated family.
    pub recalibrated_log_loss: f64,
    /// Mean held-out Brier score of the paper's family.
    pub paper_brier: f64,
    /// The same for the recalibrated family.
    pub recalibrated_brier: f64,
    /// The standard error of `paper_log_loss − recalibrated_log_loss`,
    /// from the spread of the per-attempt differences.
    pub difference_standard_error: f64,
}

impl CrossValidation {
    /// Whether the recalibrated model predicts better held out: its mean
    /// log-loss is lower by more than [`SIGNIFICANT`] standard errors of
    /// the paired per-attempt difference.
    pub fn recalibration_wins(&self) -> bool {
        self.paper_log_loss - self.recalibrated_log_loss > SIGNIFICANT * self.difference_standard_error
    }
}

/// How many standard errors a held-out improvement must exceed for
/// [`calibrate`] to choose the recalibrated model: about a one-sided 2.5 %
/// chance of choosing it when it does not predict better.
pub const SIGNIFICANT: f64 = 2.0;

/// The result of [`calibrate`].
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// The paper's family on every attempt.
    pub fit: Fit,
    /// Its recalibration on every attempt.
    pub recalibrated: RecalibrationFit,
    /// Held-out scores; none with fewer than [`MIN_CROSS_VALIDATION`]
    /// attempts.
    pub cross_validation: Option<CrossValidation>,
    /// [`CalibrationModel::Recalibrated`] only when its held-out log-loss
    /// is lower than the paper's family's
    /// ([`CrossValidation::recalibration_wins`]).
    pub model: CalibrationModel,
}

impl Calibration {
    /// The recalibration to use, if the chosen model has one.
    pub fn recalibration(&self) -> Option<Recalibration> {
        (self.model == CalibrationModel::Recalibrated).then_some(self.recalibrated.recalibration)
    }

    /// The chosen model's probability for an attempt's members.
    pub fn probability(&self, members: &[(f64, f64)]) -> f64 {
        let p = attempt_probability(members, self.fit.view_score_gain, self.fit.length_scale).0;
        self.recalibration().map_or(p, |r| r.apply(p))
    }
}

/// Folds of the cross-validation.
pub const FOLDS: usize = 5;

/// Attempts at least, for a cross-validation (two per fold).
pub const MIN_CROSS_VALIDATION: usize = 2 * FOLDS;

/// Fits the paper's family ([`fit`]) and its recalibration
/// ([`fit_recalibration`]) on `attempts`, scores both by
/// [`FOLDS`]-fold cross-validation (each fold fits both on the other
/// folds and scores the held-out attempts) and chooses the recalibrated
/// model only when its held-out log-loss is lower by more than
/// [`SIGNIFICANT`] standard errors. Cost: `2 (FOLDS + 1)`
/// fits, each bounded as [`fit`] is.
pub fn calibrate(attempts: &[Attempt], prior: &Prior, cancel: &Cancel) -> Result<Calibration, CalibrationError> {
    let full = fit(attempts, prior, cancel)?;
    let recalibrated = fit_recalibration(attempts, full.view_score_gain, full.length_scale, prior.log_sd, cancel)?;
    let cross_validation = if attempts.len() >= MIN_CROSS_VALIDATION { Some(cross_validate(attempts, prior, cancel)?) } else { None };
    let model = match cross_validation {
        Some(cv) if cv.recalibration_wins() => CalibrationModel::Recalibrated,
        _ => CalibrationModel::Paper,
    };
    Ok(Calibration { fit: full, recalibrated, cross_validation, model })
}

fn cross_validate(attempts: &[Attempt], prior: &Prior, cancel: &Cancel) -> Result<CrossValidation, CalibrationError> {
    let mut loss = [0.0f64; 2];
    let mut brier = [0.0f64; 2];
    // Σ d and Σ d² of the per-attempt differences d = loss_paper − loss_recalibrated.
    let (mut sum_d, mut sum_d2) = (0.0f64, 0.0f64);
    for fold in 0..FOLDS {
        let (train, test): (Vec<(usize, &Attempt)>, Vec<(usize, &Attempt)>) = attempts.iter().enumerate().partition(|(k, _)| k % FOLDS != fold);
        let train: Vec<Attempt> = train.into_iter().map(|(_, a)| a.clone()).collect();
        let f = fit(&train, prior, cancel)?;
        let r = fit_recalibration(&train, f.view_score_gain, f.length_scale, prior.log_sd, cancel)?.recalibration;
        for (_, a) in test {
            let p = attempt_probability(&a.members, f.view_score_gain, f.length_scale).0;
            let y = if a.closed { 1.0 } else { 0.0 };
            let mut each = [0.0f64; 2];
            for (m, q) in [p, r.apply(p)].into_iter().enumerate() {
                let qc = q.clamp(EPS, 1.0 - EPS);
                each[m] = -if a.closed { qc.ln() } else { (1.0 - qc).ln() };
                loss[m] += each[m];
                brier[m] += (q - y) * (q - y);
            }
            sum_d += each[0] - each[1];
            sum_d2 += (each[0] - each[1]).powi(2);
        }
    }
    let n = attempts.len() as f64;
    let mean_d = sum_d / n;
    let var_d = ((sum_d2 - n * mean_d * mean_d) / (n - 1.0)).max(0.0);
    Ok(CrossValidation {
        folds: FOLDS,
        paper_log_loss: loss[0] / n,
        recalibrated_log_loss: loss[1] / n,
        paper_brier: brier[0] / n,
        recalibrated_brier: brier[1] / n,
        difference_standard_error: (var_d / n).sqrt(),
    })
}

/// The log-likelihood, the Brier score and the reliability table of
/// `attempts` under the paper's family at `c_v`, `c_l`.
pub fn diagnostics(attempts: &[Attempt], view_score_gain: f64, length_scale: f64) -> (f64, f64, Vec<ReliabilityBin>) {
    score(attempts.iter().map(|a| (attempt_probability(&a.members, view_score_gain, length_scale).0, a.closed)))
}

/// The log-likelihood, the Brier score and the reliability table of
/// predicted probabilities and outcomes.
pub fn score(predictions: impl IntoIterator<Item = (f64, bool)>) -> (f64, f64, Vec<ReliabilityBin>) {
    let mut ll = 0.0;
    let mut brier = 0.0;
    let mut n = 0usize;
    let mut bins: Vec<(usize, f64, usize)> = vec![(0, 0.0, 0); 10];
    for (p, closed) in predictions {
        let y = if closed { 1.0 } else { 0.0 };
        let pc = p.clamp(EPS, 1.0 - EPS);
        ll += if closed { pc.ln() } else { (1.0 - pc).ln() };
        brier += (p - y) * (p - y);
        let b = ((p * 10.0).floor() as usize).min(9);
        bins[b].0 += 1;
        bins[b].1 += p;
        bins[b].2 += usize::from(closed);
        n += 1;
    }
    let reliability = bins
        .into_iter()
        .enumerate()
        .map(|(b, (count, sum, closed))| ReliabilityBin {
            lower: b as f64 / 10.0,
            upper: (b + 1) as f64 / 10.0,
            attempts: count,
            mean_predicted: if count > 0 { sum / count as f64 } else { 0.0 },
            observed: if count > 0 { closed as f64 / count as f64 } else { 0.0 },
        })
        .collect();
    (ll, if n > 0 { brier / n as f64 } else { 0.0 }, reliability)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const PRIOR: Prior = Prior { view_score_gain: 2.0, length_scale: 30.0, log_sd: 1.0 };

    #[test]
    fn eq9_attempt_probability_by_hand() {
        // Members (s, l) = (0.5, 10) and (1.0, 30) at c_v = 2, c_l = 30:
        // q_1 = tanh(1) · exp(−1/9) = 0.7615941559557649 · 0.8948393168143698
        //     = 0.6815044...; q_2 = tanh(2) · exp(−1) = 0.9640275800758169 ·
        //     0.36787944117144233 = 0.3546459...
        // Eq. 9: P = 1 − (1 − q_1)(1 − q_2).
        let (p, _) = attempt_probability(&[(0.5, 10.0), (1.0, 30.0)], 2.0, 30.0);
        let q1 = 1f64.tanh() * (-1.0f64 / 9.0).exp();
        let q2 = 2f64.tanh() * (-1.0f64).exp();
        assert!((q1 - 0.681_504_4).abs() < 1e-6 && (q2 - 0.354_645_9).abs() < 1e-6);
        assert!((p - (1.0 - (1.0 - q1) * (1.0 - q2))).abs() < 1e-15);
        assert!((p - 0.794_457_6).abs() < 1e-6, "{p}");
    }

    #[test]
    fn the_gradient_is_the_derivative() {
        let members = [(0.3, 4.0), (0.9, 22.0), (0.6, 0.0)];
        for (cv, cl) in [(2.0, 30.0), (0.7, 8.0), (5.0, 100.0)] {
            let (_, g) = attempt_probability(&members, cv, cl);
            let h = 1e-6;
            let num_v = (attempt_probability(&members, (cv.ln() + h).exp(), cl).0 - attempt_probability(&members, (cv.ln() - h).exp(), cl).0) / (2.0 * h);
            let num_l = (attempt_probability(&members, cv, (cl.ln() + h).exp()).0 - attempt_probability(&members, cv, (cl.ln() - h).exp()).0) / (2.0 * h);
            assert!((g[0] - num_v).abs() < 1e-7, "{} vs {num_v}", g[0]);
            assert!((g[1] - num_l).abs() < 1e-7, "{} vs {num_l}", g[1]);
        }
        // And of the whole objective, prior included.
        let attempts = vec![
            Attempt { members: vec![(0.5, 3.0)], closed: true },
            Attempt { members: vec![(0.2, 40.0), (0.9, 12.0)], closed: false },
        ];
        let theta = [1.1f64.ln(), 14.0f64.ln()];
        let (_, g) = objective(&attempts, &PRIOR, theta);
        for c in 0..2 {
            let (mut up, mut down) = (theta, theta);
            up[c] += 1e-6;
            down[c] -= 1e-6;
            let num = (objective(&attempts, &PRIOR, up).0 - objective(&attempts, &PRIOR, down).0) / 2e-6;
            assert!((g[c] - num).abs() < 1e-6, "{c}: {} vs {num}", g[c]);
        }
    }

    #[test]
    fn log_likelihood_and_brier_by_hand() {
        // One member each at c_v = 2, c_l = 10: (1, 0) gives
        // tanh(2) = 0.9640275800758169, closed; (0.5, 10) gives
        // tanh(1)·exp(−1) = 0.2801708..., not closed.
        // ln L = ln 0.96403 + ln(1 − 0.28017) = −0.036635 − 0.328747.
        // Brier = ((1 − 0.96403)² + 0.28017²) / 2 = (0.001294 + 0.078496) / 2.
        let attempts = vec![Attempt { members: vec![(1.0, 0.0)], closed: true }, Attempt { members: vec![(0.5, 10.0)], closed: false }];
        let (ll, brier, bins) = diagnostics(&attempts, 2.0, 10.0);
        let (p1, p2) = (2f64.tanh(), 1f64.tanh() * (-1.0f64).exp());
        assert!((ll - (p1.ln() + (1.0 - p2).ln())).abs() < 1e-12);
        assert!((ll - (-0.365_382)).abs() < 1e-5, "{ll}");
        assert!((brier - ((1.0 - p1).powi(2) + p2 * p2) / 2.0).abs() < 1e-15);
        assert!((brier - 0.039_895).abs() < 1e-5, "{brier}");
        // 0.964 in the last bin (closed), 0.280 in the third (not).
        assert_eq!((bins[9].attempts, bins[9].observed), (1, 1.0));
        assert_eq!((bins[2].attempts, bins[2].observed), (1, 0.0));
        assert!((bins[2].mean_predicted - p2).abs() < 1e-15);
        assert_eq!(bins.iter().map(|b| b.attempts).sum::<usize>(), 2);
    }

    #[test]
    fn softplus_by_hand() {
        // ln(1 + e^0) = ln 2; ln(1 + e^2) = 2.1269280110429727;
        // ln(1 + e^−3) = 0.04858735157374206; no overflow at ±800.
        assert!((softplus(0.0) - 2f64.ln()).abs() < 1e-15);
        assert!((softplus(2.0) - 2.126_928_011_042_972_7).abs() < 1e-14);
        assert!((softplus(-3.0) - 0.048_587_351_573_742_06).abs() < 1e-15);
        assert_eq!(softplus(800.0), 800.0);
        assert_eq!(softplus(-800.0), 0.0);
    }

    #[test]
    fn the_recalibration_gradient_is_the_derivative() {
        let points = [(-2.0, false), (0.3, true), (4.0, true), (1.0, false)];
        for theta in [[0.0, 0.0], [0.7, -0.4], [-1.5, 0.9]] {
            let (_, g) = recalibration_objective(&points, 1.0, theta);
            for c in 0..2 {
                let (mut up, mut down) = (theta, theta);
                up[c] += 1e-6;
                down[c] -= 1e-6;
                let num = (recalibration_objective(&points, 1.0, up).0 - recalibration_objective(&points, 1.0, down).0) / 2e-6;
                assert!((g[c] - num).abs() < 1e-6, "{c}: {} vs {num}", g[c]);
            }
        }
        // By hand at the identity, one point z = 0, closed: u = 0, p = ½:
        // E = ln 2 − 0 + 0; ∂E/∂a = ½ − 1 = −½; ∂E/∂ln b = −½ · 1 · 0 = 0.
        let (e, g) = recalibration_objective(&[(0.0, true)], 1.0, [0.0, 0.0]);
        assert!((e - 2f64.ln()).abs() < 1e-15 && (g[0] + 0.5).abs() < 1e-15 && g[1] == 0.0);
    }

    /// Attempts whose truth is the paper's family at `cv`, `cl`
    /// recalibrated by `truth`.
    fn synthetic_recalibrated(n: usize, cv: f64, cl: f64, truth: Recalibration, seed: u64) -> Vec<Attempt> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let members: Vec<(f64, f64)> = (0..rng.random_range(1..=5)).map(|_| (rng.random::<f64>(), 40.0 * rng.random::<f64>())).collect();
                let p = truth.apply(attempt_probability(&members, cv, cl).0);
                Attempt { closed: rng.random::<f64>() < p, members }
            })
            .collect()
    }

    #[test]
    fn a_miscalibrated_family_chooses_the_recalibration() {
        // Truth: the family at (0.8, 12 m) with its log-odds halved and
        // shifted by +1 (loops close more often than Eq. 9 says where it
        // is pessimistic, less where it is sure).
        let truth = Recalibration { intercept: 1.0, slope: 0.5 };
        let attempts = synthetic_recalibrated(600, 0.8, 12.0, truth, 3);
        let c = calibrate(&attempts, &PRIOR, &Cancel::new()).unwrap();
        let cv = c.cross_validation.unwrap();
        assert_eq!(c.model, CalibrationModel::Recalibrated, "{cv:?}");
        assert!(cv.recalibration_wins() && cv.recalibrated_brier < cv.paper_brier, "{cv:?}");
        assert!(c.recalibrated.log_likelihood > c.fit.log_likelihood);
        assert!(c.recalibrated.converged && c.recalibrated.recalibration.slope < 1.0, "{:?}", c.recalibrated);
        // The chosen model's probability is the recalibrated one.
        let members = [(0.5, 10.0)];
        let p = attempt_probability(&members, c.fit.view_score_gain, c.fit.length_scale).0;
        assert_eq!(c.probability(&members), c.recalibrated.recalibration.apply(p));
    }

    #[test]
    fn the_paper_s_family_keeps_itself() {
        // Data from the family: the recalibration stays near the identity
        // and does not predict better held out.
        let attempts = synthetic(600, 0.8, 12.0, 11);
        let c = calibrate(&attempts, &PRIOR, &Cancel::new()).unwrap();
        let cv = c.cross_validation.unwrap();
        assert_eq!(c.model, CalibrationModel::Paper, "{cv:?}");
        assert!(!cv.recalibration_wins() && cv.difference_standard_error > 0.0);
        assert_eq!(c.recalibration(), None);
        let r = c.recalibrated.recalibration;
        assert!(r.intercept.abs() < 0.3 && r.slope.ln().abs() < 0.3, "{r:?}");
        // Too few attempts: no cross-validation, the paper's family.
        let few = calibrate(&attempts[..MIN_CROSS_VALIDATION - 1], &PRIOR, &Cancel::new()).unwrap();
        assert_eq!((few.cross_validation, few.model), (None, CalibrationModel::Paper));
        assert!(calibrate(&attempts[..MIN_CROSS_VALIDATION], &PRIOR, &Cancel::new()).unwrap().cross_validation.is_some());
        let cancel = Cancel::new();
        cancel.cancel();
        assert_eq!(calibrate(&attempts, &PRIOR, &cancel), Err(CalibrationError::Cancelled));
    }

    #[test]
    fn no_attempts_give_the_prior() {
        let f = fit(&[], &PRIOR, &Cancel::new()).unwrap();
        assert!((f.view_score_gain - 2.0).abs() < 1e-12 && (f.length_scale - 30.0).abs() < 1e-12);
        // The posterior is the prior: se(ln c) = σ = 1, uncorrelated.
        assert!((f.log_standard_errors[0] - 1.0).abs() < 1e-4 && (f.log_standard_errors[1] - 1.0).abs() < 1e-4, "{:?}", f.log_standard_errors);
        assert!(f.correlation.abs() < 1e-6);
        assert!(f.converged);
    }

    /// Attempts from the paper's family at `cv`, `cl`: 1–5 members each,
    /// view scores uniform in [0, 1], `l_-` uniform in [0, 40] m.
    fn synthetic(n: usize, cv: f64, cl: f64, seed: u64) -> Vec<Attempt> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let members: Vec<(f64, f64)> = (0..rng.random_range(1..=5)).map(|_| (rng.random::<f64>(), 40.0 * rng.random::<f64>())).collect();
                let p = attempt_probability(&members, cv, cl).0;
                Attempt { closed: rng.random::<f64>() < p, members }
            })
            .collect()
    }

    #[test]
    fn the_fit_recovers_known_parameters() {
        // 500 attempts from c_v = 0.8, c_l = 12 m, starting from the
        // defaults (2, 30 m): both within 15 % (one draw; the recovery
        // statistics over many draws are the calibration bench's).
        let attempts = synthetic(500, 0.8, 12.0, 7);
        let f = fit(&attempts, &PRIOR, &Cancel::new()).unwrap();
        assert!(f.converged, "{f:?}");
        assert!((f.view_score_gain / 0.8 - 1.0).abs() < 0.15, "c_v {}", f.view_score_gain);
        assert!((f.length_scale / 12.0 - 1.0).abs() < 0.15, "c_l {}", f.length_scale);
        // The fitted model explains the attempts better than the prior's.
        let (ll_prior, brier_prior, _) = diagnostics(&attempts, 2.0, 30.0);
        assert!(f.log_likelihood > ll_prior && f.brier < brier_prior);
        // Standard errors shrink with the data.
        assert!(f.log_standard_errors.iter().all(|&s| s > 0.0 && s < 0.3), "{:?}", f.log_standard_errors);
    }

    #[test]
    fn bad_fields_are_named_and_cancel_stops() {
        let ok = Attempt { members: vec![(0.5, 1.0)], closed: true };
        let bad = |attempts: Vec<Attempt>, prior: Prior| match fit(&attempts, &prior, &Cancel::new()) {
            Err(CalibrationError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(bad(vec![ok.clone(), Attempt { members: vec![], closed: false }], PRIOR), "attempts[1].members");
        assert_eq!(bad(vec![Attempt { members: vec![(0.5, 1.0), (1.5, 1.0)], closed: false }], PRIOR), "attempts[0].members[1].view_score");
        assert_eq!(bad(vec![Attempt { members: vec![(0.5, f64::NAN)], closed: false }], PRIOR), "attempts[0].members[0].l_minus");
        assert_eq!(bad(vec![ok.clone()], Prior { log_sd: 0.0, ..PRIOR }), "prior.log_sd");
        let cancel = Cancel::new();
        cancel.cancel();
        assert_eq!(fit(&[ok], &PRIOR, &cancel), Err(CalibrationError::Cancelled));
    }

    #[test]
    fn attempts_the_model_calls_impossible_cost_a_finite_amount() {
        // A loop that closed at a view score of 0 (P = 0 for any c_v): the
        // fit stays finite and the prior keeps the parameters bounded.
        let attempts = vec![Attempt { members: vec![(0.0, 5.0)], closed: true }; 3];
        let f = fit(&attempts, &PRIOR, &Cancel::new()).unwrap();
        assert!(f.view_score_gain.is_finite() && f.length_scale.is_finite() && f.log_likelihood.is_finite());
    }
}
