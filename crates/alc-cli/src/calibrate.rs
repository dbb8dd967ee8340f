//! `alc calibrate`: `P_LC`'s parameters fitted to a robot's attempt log
//! ([`alc_core::calibration`]), printed, and drawn as a reliability
//! diagram.
//!
//! # The attempt log
//!
//! JSON Lines: one active loop-closure attempt per line,
//!
//! ```json
//! {"members": [{"view_score": 0.8, "l_minus": 12.5}, {"view_score": 0.4, "l_minus": 14.0}], "closed": true}
//! ```
//!
//! `members` are the keyframes of the target the service proposed, each
//! with its view score (in [0, 1]) and `l_-` (metres, ≥ 0: the graph
//! distance to the keyframe plus the travel to the target, Sec. V-B);
//! `closed` is whether a loop closed there. Other fields (a time, a target
//! id, the robot's name) are ignored, so a robot may log more; blank lines
//! are skipped. Logs of robots of the same kind can be concatenated.
//!
//! Bounds: at most [`MAX_LOG_BYTES`] bytes, [`MAX_ATTEMPTS`] attempts and
//! [`MAX_MEMBERS`] members per attempt; a log over them is refused before
//! any fitting.

use alc_core::calibration::{Attempt, Calibration, CalibrationModel, Prior, ReliabilityBin, diagnostics};
use std::fmt::Write;

/// The largest attempt log read, bytes.
pub const MAX_LOG_BYTES: u64 = 256 << 20;
/// The most attempts in a log.
pub const MAX_ATTEMPTS: usize = 1_000_000;
/// The most members of one attempt.
pub const MAX_MEMBERS: usize = 4096;

/// The attempts of a log's `text`; errors name the line (from 1) and the
/// field.
pub fn parse_attempts(text: &str) -> Result<Vec<Attempt>, String> {
    let mut attempts = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        if attempts.len() == MAX_ATTEMPTS {
            return Err(format!("line {n}: more than {MAX_ATTEMPTS} attempts"));
        }
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("line {n}: not JSON: {e}"))?;
        let closed = v.get("closed").and_then(serde_json::Value::as_bool).ok_or_else(|| format!("line {n}: closed: must be true or false"))?;
        let list = v.get("members").and_then(serde_json::Value::as_array).ok_or_else(|| format!("line {n}: members: must be a list"))?;
        if list.is_empty() {
            return Err(format!("line {n}: members: must not be empty"));
        }
        if list.len() > MAX_MEMBERS {
            return Err(format!("line {n}: members: more than {MAX_MEMBERS}"));
        }
        let mut members = Vec::with_capacity(list.len());
        for (k, m) in list.iter().enumerate() {
            let number = |name: &str| m.get(name).and_then(serde_json::Value::as_f64).ok_or_else(|| format!("line {n}: members[{k}].{name}: must be a number"));
            let (s, l) = (number("view_score")?, number("l_minus")?);
            if !(0.0..=1.0).contains(&s) {
                return Err(format!("line {n}: members[{k}].view_score: must be in [0, 1], got {s}"));
            }
            if !(l.is_finite() && l >= 0.0) {
                return Err(format!("line {n}: members[{k}].l_minus: must be >= 0 metres, got {l}"));
            }
            members.push((s, l));
        }
        attempts.push(Attempt { members, closed });
    }
    Ok(attempts)
}

/// What `alc calibrate` prints: the fit with its 95 % intervals, the
/// recalibration, the held-out comparison of the two models and the one
/// chosen, the parameters to put into `PlannerParameters`, and the
/// diagnostics at the fit and at the prior's centre.
pub fn report(attempts: &[Attempt], prior: &Prior, calibration: &Calibration) -> String {
    let fit = &calibration.fit;
    let closed = attempts.iter().filter(|a| a.closed).count();
    let interval = |c: f64, se: f64| (c * (-1.96 * se).exp(), c * (1.96 * se).exp());
    let (v_lo, v_hi) = interval(fit.view_score_gain, fit.log_standard_errors[0]);
    let (l_lo, l_hi) = interval(fit.length_scale, fit.log_standard_errors[1]);
    let (ll0, brier0, _) = diagnostics(attempts, prior.view_score_gain, prior.length_scale);
    let mut out = String::new();
    let _ = writeln!(out, "{} attempts, {closed} closed a loop", attempts.len());
    let _ = writeln!(
        out,
        "prior: c_v = {}, c_l = {} m, sd {} in log units",
        prior.view_score_gain, prior.length_scale, prior.log_sd
    );
    let _ = writeln!(out, "c_v = {:.4}  (95 % interval {:.4} to {:.4})", fit.view_score_gain, v_lo, v_hi);
    let _ = writeln!(out, "c_l = {:.3} m  (95 % interval {:.3} to {:.3} m)", fit.length_scale, l_lo, l_hi);
    let _ = writeln!(out, "correlation of ln c_v and ln c_l: {:.3}", fit.correlation);
    let _ = writeln!(
        out,
        "{} after {} Newton steps",
        if fit.converged { "converged" } else { "NOT converged" },
        fit.iterations
    );
    let _ = writeln!(out, "log-likelihood {:.3} nats (prior's centre: {:.3}); Brier score {:.4} ({:.4})", fit.log_likelihood, ll0, fit.brier, brier0);
    let r = &calibration.recalibrated;
    let _ = writeln!(
        out,
        "recalibration P' = sigmoid(a + b logit P): a = {:.4} (se {:.4}), b = {:.4} (se of ln b {:.4}); log-likelihood {:.3} nats, Brier score {:.4}",
        r.recalibration.intercept, r.standard_errors[0], r.recalibration.slope, r.standard_errors[1], r.log_likelihood, r.brier
    );
    match &calibration.cross_validation {
        Some(cv) => {
            let _ = writeln!(
                out,
                "held out ({} folds): log-loss {:.4} nats per attempt (paper's family) vs {:.4} (recalibrated), difference {:+.4} ± {:.4} (se); Brier {:.4} vs {:.4}",
                cv.folds,
                cv.paper_log_loss,
                cv.recalibrated_log_loss,
                cv.paper_log_loss - cv.recalibrated_log_loss,
                cv.difference_standard_error,
                cv.paper_brier,
                cv.recalibrated_brier
            );
        }
        None => {
            let _ = writeln!(out, "held out: not scored (fewer than {} attempts)", alc_core::calibration::MIN_CROSS_VALIDATION);
        }
    }
    let recalibration = match calibration.model {
        CalibrationModel::Paper => {
            let _ = writeln!(out, "model: the paper's family (the recalibration does not predict better held out by 2 standard errors)");
            String::new()
        }
        CalibrationModel::Recalibrated => {
            let _ = writeln!(out, "model: recalibrated (it predicts better held out by more than 2 standard errors)");
            format!(", \"loopClosureRecalibration\": {{\"intercept\": {:.6}, \"slope\": {:.6}}}", r.recalibration.intercept, r.recalibration.slope)
        }
    };
    let _ = writeln!(
        out,
        "PlannerParameters: {{\"viewScoreGain\": {:.6}, \"loopClosureLengthScale\": {:.6}{recalibration}}}",
        fit.view_score_gain, fit.length_scale
    );
    let _ = writeln!(out, "reliability of the chosen model (predicted P_LC of the attempt, by tenths):");
    let _ = writeln!(out, "  bin        attempts  mean predicted  observed");
    let bins = match calibration.model {
        CalibrationModel::Paper => &fit.reliability,
        CalibrationModel::Recalibrated => &r.reliability,
    };
    for b in bins {
        if b.attempts > 0 {
            let _ = writeln!(out, "  [{:.1}, {:.1})  {:>8}  {:>14.3}  {:>8.3}", b.lower, b.upper, b.attempts, b.mean_predicted, b.observed);
        }
    }
    out
}

/// The reliability diagram as SVG: observed against predicted frequency
/// per bin (a dot per non-empty bin, its area by its attempts) of each
/// `(label, bins)` series in its own colour, with the diagonal of a
/// calibrated model, under a bold `title` and a `subtitle`.
pub fn reliability_svg(series: &[(&str, &[ReliabilityBin])], title: &str, subtitle: &str) -> String {
    let (left, top, side) = (70.0, 64.0, 400.0);
    let px = |p: f64, q: f64| (left + p * side, top + (1.0 - q) * side);
    let most = series.iter().flat_map(|(_, bins)| bins.iter()).map(|b| b.attempts).max().unwrap_or(0).max(1) as f64;
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, sans-serif" font-size="13">
<rect width="100%" height="100%" fill="white"/>
<text x="{left}" y="24" font-size="15" font-weight="bold">{title}</text>
<text x="{left}" y="44">{subtitle}</text>
<rect x="{left}" y="{top}" width="{side}" height="{side}" fill="none" stroke="#888"/>
"##,
        w = left + side + 30.0,
        h = top + side + 60.0,
        title = alc_svg::Esc(title),
        subtitle = alc_svg::Esc(subtitle),
    );
    for k in 0..=10 {
        let t = k as f64 / 10.0;
        let (x, _) = px(t, 0.0);
        let (_, y) = px(0.0, t);
        let _ = writeln!(s, r##"<line x1="{x}" y1="{top}" x2="{x}" y2="{}" stroke="#eee"/><line x1="{left}" y1="{y}" x2="{}" y2="{y}" stroke="#eee"/>"##, top + side, left + side);
        if k % 2 == 0 {
            let _ = writeln!(s, r##"<text x="{x}" y="{}" text-anchor="middle">{t:.1}</text><text x="{}" y="{}" text-anchor="end">{t:.1}</text>"##, top + side + 18.0, left - 8.0, y + 4.0);
        }
    }
    let ((x0, y0), (x1, y1)) = (px(0.0, 0.0), px(1.0, 1.0));
    let _ = writeln!(s, r##"<line x1="{x0}" y1="{y0}" x2="{x1}" y2="{y1}" stroke="#444" stroke-dasharray="5 4"/>"##);
    const COLOURS: [&str; 3] = ["#1f77b4", "#d95f02", "#1b9e77"];
    for (k, (label, bins)) in series.iter().enumerate() {
        let colour = COLOURS[k % COLOURS.len()];
        let points: Vec<(f64, f64, f64)> = bins.iter().filter(|b| b.attempts > 0).map(|b| (b.mean_predicted, b.observed, b.attempts as f64)).collect();
        if points.len() > 1 {
            let d: Vec<String> = points
                .iter()
                .map(|&(p, q, _)| {
                    let (x, y) = px(p, q);
                    format!("{x:.1},{y:.1}")
                })
                .collect();
            let _ = writeln!(s, r##"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"##, d.join(" "));
        }
        for &(p, q, n) in &points {
            let (x, y) = px(p, q);
            let r = 3.0 + 9.0 * (n / most).sqrt();
            let _ = writeln!(s, r##"<circle cx="{x:.1}" cy="{y:.1}" r="{r:.1}" fill="{colour}" fill-opacity="0.6" stroke="{colour}"/>"##);
        }
        let _ = writeln!(s, r##"<text x="{}" y="{}" fill="{colour}">{}</text>"##, left + 10.0, top + 40.0 + 18.0 * k as f64, alc_svg::Esc(label));
    }
    let _ = write!(
        s,
        r##"<text x="{}" y="{}" text-anchor="middle">predicted P_LC (per tenth)</text>
<text transform="translate(18 {}) rotate(-90)" text-anchor="middle">observed frequency of a loop closure</text>
<text x="{}" y="{}" fill="#444">dashed: calibrated</text>
</svg>
"##,
        left + side / 2.0,
        top + side + 42.0,
        top + side / 2.0,
        left + 10.0,
        top + 20.0
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use alc_core::Cancel;

    #[test]
    fn a_log_parses_and_errors_name_the_line_and_field() {
        let text = "{\"members\": [{\"view_score\": 0.8, \"l_minus\": 12.5}], \"closed\": true, \"time\": 31.5}\n\n{\"members\": [{\"view_score\": 0, \"l_minus\": 0}, {\"view_score\": 1, \"l_minus\": 40}], \"closed\": false}\n";
        let a = parse_attempts(text).unwrap();
        assert_eq!(a, vec![Attempt { members: vec![(0.8, 12.5)], closed: true }, Attempt { members: vec![(0.0, 0.0), (1.0, 40.0)], closed: false }]);
        let err = |t: &str| parse_attempts(t).unwrap_err();
        assert_eq!(err("{\"members\": [{\"view_score\": 0.8, \"l_minus\": 1}]}"), "line 1: closed: must be true or false");
        assert!(err("\n{\"members\": [], \"closed\": true}").starts_with("line 2: members: must not be empty"));
        assert!(err("{\"members\": [{\"view_score\": 1.5, \"l_minus\": 1}], \"closed\": true}").starts_with("line 1: members[0].view_score: must be in [0, 1]"));
        assert!(err("{\"members\": [{\"view_score\": 0.5, \"l_minus\": -1}], \"closed\": true}").starts_with("line 1: members[0].l_minus"));
        assert!(err("{\"members\": [{\"view_score\": 0.5}], \"closed\": true}").starts_with("line 1: members[0].l_minus: must be a number"));
        assert!(err("{\"members\": 3").starts_with("line 1: not JSON"));
    }

    #[test]
    fn the_report_and_the_diagram_show_the_fit() {
        let attempts: Vec<Attempt> = (0..60).map(|k| Attempt { members: vec![(0.2 + 0.013 * k as f64, (k % 7) as f64 * 6.0)], closed: k % 3 != 0 }).collect();
        let prior = Prior { view_score_gain: 2.0, length_scale: 30.0, log_sd: 1.0 };
        let calibration = alc_core::calibration::calibrate(&attempts, &prior, &Cancel::new()).unwrap();
        let fit = &calibration.fit;
        let text = report(&attempts, &prior, &calibration);
        assert!(text.starts_with("60 attempts, 40 closed a loop\n"), "{text}");
        assert!(text.contains(&format!("c_v = {:.4}", fit.view_score_gain)));
        assert!(text.contains("\"loopClosureLengthScale\""));
        assert!(text.contains("held out (5 folds)") && text.contains("model: "), "{text}");
        assert_eq!(text.contains("loopClosureRecalibration"), calibration.model == CalibrationModel::Recalibrated);
        let svg = reliability_svg(&[("fit", &fit.reliability)], "test <log>", "a & b");
        assert!(svg.contains("test &lt;log&gt;") && svg.contains("a &amp; b"));
        // The diagonal, and a dot per non-empty bin.
        assert!(svg.contains("stroke-dasharray"));
        assert_eq!(svg.matches("<circle").count(), fit.reliability.iter().filter(|b| b.attempts > 0).count());
    }
}
