//! The calibration experiment: robots that learn `P_LC` from their own
//! attempts ([`Learning`]) against the same robots with the service's
//! defaults, paired by map and seed.
//!
//! On each map a fleet of one robot kind explores seed after seed. The
//! *learning* arm starts from the defaults; each run starts from the pool
//! of the attempts its earlier runs on that map logged and the model last
//! fitted on it, refits every [`REFIT_EVERY`] attempts of its own, and
//! replays each trip [`Learning::truth_replays`] times to estimate the
//! world's probability that it closes a loop. The *defaults* arm runs the
//! same seeds with nothing learned.
//!
//! Scores ([`BrierScores`]) are on the learning arm's attempts whose model
//! was fitted on at least [`SCORED_AFTER`] attempts: each attempt is
//! predicted before its outcome is known (the model was fitted on earlier
//! attempts only), so every score is held out.

use crate::experiment::Row;
use crate::explore::{AttemptRecord, Learning, Planner, SimConfig, Simulation, Strategy};
use crate::world::World;
use crate::explore::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use crate::explore::REFIT_EVERY;

/// Attempts the model in use must have been fitted on for an attempt to be
/// scored.
pub const SCORED_AFTER: usize = 30;

/// The two arms of one seed on one map.
#[derive(Debug)]
pub struct Pair {
    /// The robot with the service's defaults.
    pub defaults: Row,
    /// The robot that learns.
    pub learning: Row,
}

/// Runs `seeds` in order on `truth` (named `map`), both arms, the learning
/// arm pooling its attempts from seed to seed; `progress` sees each row.
pub fn fleet(
    map: &str,
    truth: &World,
    config: &SimConfig,
    strategy: Strategy,
    seeds: &[u64],
    truth_replays: usize,
    planner: &mut dyn Planner,
    progress: &(dyn Fn(&Row) + Sync),
) -> Result<Vec<Pair>, SimError> {
    let mut pool = Vec::new();
    let mut start = None;
    let mut pairs = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let defaults = Row::of(map, config, Simulation::new(truth, config.clone(), strategy, seed)?.run(planner)?);
        progress(&defaults);
        let learning = Learning { every: REFIT_EVERY, pool: pool.clone(), start, truth_replays };
        let result = Simulation::new(truth, config.clone(), strategy, seed)?.with_learning(learning).run(planner)?;
        pool.extend(result.attempts.iter().cloned());
        start = result.learned.or(start);
        let learning = Row::of(map, config, result);
        progress(&learning);
        pairs.push(Pair { defaults, learning });
    }
    Ok(pairs)
}

/// Brier scores of the scored attempts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BrierScores {
    /// Attempts scored.
    pub attempts: usize,
    /// Of the service's defaults.
    pub defaults: f64,
    /// Of the model the robot had learned.
    pub learned: f64,
    /// Of the world's probability, estimated from the replays, less the
    /// replays' own sampling variance (`p̂(1 − p̂)/(K − 1)` per attempt),
    /// so that it estimates the Brier score of the true probability.
    pub truth: f64,
    /// 95 % bootstrap interval of `1 − learned / defaults` (attempts
    /// resampled).
    pub improvement_ci: Option<(f64, f64)>,
}

/// One scored attempt: (predicted by the defaults, by the learned model,
/// replays closed, replays, closed).
fn scored<'a>(pairs: impl IntoIterator<Item = &'a Pair>) -> Vec<(f64, f64, f64, f64)> {
    pairs
        .into_iter()
        .flat_map(|p| p.learning.result.attempts.iter().zip(&p.learning.result.attempt_records))
        .filter(|(_, r)| r.fitted_on >= SCORED_AFTER && r.replays >= 2)
        .map(|(a, r): (_, &AttemptRecord)| {
            let y = if a.closed { 1.0 } else { 0.0 };
            let k = r.replays as f64;
            let p = r.replays_closed as f64 / k;
            let truth = (p - y).powi(2) - p * (1.0 - p) / (k - 1.0);
            ((r.predicted_defaults - y).powi(2), (r.predicted - y).powi(2), truth, y)
        })
        .collect()
}

/// The Brier scores of `pairs`' scored attempts; none without any.
pub fn brier<'a>(pairs: impl IntoIterator<Item = &'a Pair>) -> Option<BrierScores> {
    let s = scored(pairs);
    if s.is_empty() {
        return None;
    }
    let n = s.len() as f64;
    let mean = |f: &dyn Fn(&(f64, f64, f64, f64)) -> f64| s.iter().map(f).sum::<f64>() / n;
    let (defaults, learned, truth) = (mean(&|x| x.0), mean(&|x| x.1), mean(&|x| x.2));
    let mut rng = ChaCha8Rng::seed_from_u64(crate::stats::BOOTSTRAP_SEED);
    let mut ratios = Vec::with_capacity(crate::stats::BOOTSTRAP_RESAMPLES);
    for _ in 0..crate::stats::BOOTSTRAP_RESAMPLES {
        let (mut d, mut l) = (0.0, 0.0);
        for _ in 0..s.len() {
            let x = s[rng.random_range(0..s.len())];
            d += x.0;
            l += x.1;
        }
        if d > 0.0 {
            ratios.push(1.0 - l / d);
        }
    }
    ratios.sort_by(f64::total_cmp);
    let at = |q: f64| ratios[((ratios.len() - 1) as f64 * q).round() as usize];
    let improvement_ci = (!ratios.is_empty()).then(|| (at(0.025), at(0.975)));
    Some(BrierScores { attempts: s.len(), defaults, learned, truth, improvement_ci })
}

/// The attempts of the learning arm as CSV: map, seed, the attempt's index
/// in its run, the attempts its model was fitted on, the three predictions,
/// the replays and the outcome.
pub fn attempts_csv(pairs: &[Pair]) -> String {
    let mut out = String::from("map,seed,attempt,fitted_on,predicted_defaults,predicted,service_predicted,replays_closed,replays,closed\n");
    for p in pairs {
        let r = &p.learning.result;
        for (k, (a, rec)) in r.attempts.iter().zip(&r.attempt_records).enumerate() {
            out.push_str(&format!(
                "{},{},{k},{},{:.6},{:.6},{:.6},{},{},{}\n",
                p.learning.map,
                r.seed,
                rec.fitted_on,
                rec.predicted_defaults,
                rec.predicted,
                rec.service_predicted,
                rec.replays_closed,
                rec.replays,
                u8::from(a.closed)
            ));
        }
    }
    out
}

/// The paired differences learning − defaults of time to 90 % (s; runs
/// that never got there left out) and ATE (m).
pub fn differences(pairs: &[&Pair]) -> (Vec<f64>, Vec<f64>) {
    let time = pairs
        .iter()
        .filter_map(|p| Some(p.learning.result.time_to_90? - p.defaults.result.time_to_90?))
        .collect();
    let ate = pairs.iter().map(|p| p.learning.result.ate - p.defaults.result.ate).collect();
    (time, ate)
}

/// The results in Markdown: per map and pooled, the Brier scores and the
/// paired exploration differences with their 95 % bootstrap intervals.
/// "learned vs defaults" is `1 − learned / defaults` (positive: better)
/// and "learned vs truth" `learned / truth − 1`, each as the difference of
/// the scores instead where the reference is below 0.005.
pub fn markdown(pairs: &[Pair]) -> String {
    let mut maps: Vec<&str> = Vec::new();
    for p in pairs {
        if !maps.contains(&p.learning.map.as_str()) {
            maps.push(&p.learning.map);
        }
    }
    let fmt_ci = |ci: Option<(f64, f64)>, scale: f64, digits: usize| {
        ci.map_or("–".to_string(), |(a, b)| format!("[{:+.*}, {:+.*}]", digits, a * scale, digits, b * scale))
    };
    let mut out = String::from(
        "| map | attempts (all / scored) | refits | Brier defaults | Brier learned | Brier truth | learned vs defaults | learned vs truth | Δ time to 90 % (s) | Δ ATE (cm) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut line = |name: &str, group: Vec<&Pair>| {
        let all: usize = group.iter().map(|p| p.learning.result.attempts.len()).sum();
        let refits: usize = group.iter().map(|p| p.learning.result.attempts.len() / REFIT_EVERY).sum();
        let (time, ate) = differences(&group);
        let t = format!("{:+.0} {}", crate::stats::median(&time), fmt_ci(crate::stats::median_ci95(&time), 1.0, 0));
        let e = format!("{:+.1} {}", crate::stats::median(&ate) * 100.0, fmt_ci(crate::stats::median_ci95(&ate), 100.0, 1));
        let b = brier(group.iter().copied());
        let (scored, bd, bl, bt, vs_d, vs_t) = match b {
            Some(b) => (
                b.attempts.to_string(),
                format!("{:.3}", b.defaults),
                format!("{:.3}", b.learned),
                format!("{:.3}", b.truth),
                // A ratio to a score of about 0 says nothing: the
                // difference instead.
                if b.defaults > 0.005 {
                    format!("{:+.0} % {}", (1.0 - b.learned / b.defaults) * 100.0, fmt_ci(b.improvement_ci, 100.0, 0).replace(", ", " %, ").replace(']', " %]"))
                } else {
                    format!("{:+.3}", b.defaults - b.learned)
                },
                if b.truth > 0.005 { format!("{:+.0} %", (b.learned / b.truth - 1.0) * 100.0) } else { format!("{:+.3}", b.learned - b.truth) },
            ),
            None => ("0".into(), "–".into(), "–".into(), "–".into(), "–".into(), "–".into()),
        };
        out.push_str(&format!("| {name} | {all} / {scored} | {refits} | {bd} | {bl} | {bt} | {vs_d} | {vs_t} | {t} | {e} |\n"));
    };
    for m in &maps {
        line(m, pairs.iter().filter(|p| p.learning.map == *m).collect());
    }
    line("**pooled**", pairs.iter().collect());
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::explore::RunResult;

    fn row(map: &str, seed: u64, t90: Option<f64>, ate: f64, attempts: Vec<(bool, AttemptRecord)>) -> Row {
        let (attempts, attempt_records) = attempts
            .into_iter()
            .map(|(closed, r)| (alc_core::calibration::Attempt { members: vec![(0.5, 1.0)], closed }, r))
            .unzip();
        Row {
            map: map.to_string(),
            robot: crate::robot::RobotKind::Visual,
            drift: 0.006,
            result: RunResult { seed, time_to_90: t90, ate, attempts, attempt_records, ..crate::experiment::tests::sample(true).result },
        }
    }

    fn record(fitted_on: usize, defaults: f64, learned: f64, closed_of_4: usize) -> AttemptRecord {
        AttemptRecord { predicted_defaults: defaults, predicted: learned, service_predicted: learned, fitted_on, replays_closed: closed_of_4, replays: 4 }
    }

    #[test]
    fn brier_scores_by_hand() {
        // Two scored attempts (fitted on ≥ 30) and one not (fitted on 20):
        //   closed, defaults 0.5, learned 0.8, replays 3 of 4 → p̂ = 0.75;
        //   open,   defaults 0.9, learned 0.4, replays 1 of 4 → p̂ = 0.25.
        // Defaults: ((0.5 − 1)² + 0.9²) / 2 = (0.25 + 0.81) / 2 = 0.53.
        // Learned: ((0.8 − 1)² + 0.4²) / 2 = (0.04 + 0.16) / 2 = 0.10.
        // Truth: (0.25² − 0.75·0.25/3 + 0.25² − 0.25·0.75/3) / 2
        //      = (0.0625 − 0.0625 + 0.0625 − 0.0625) / 2 = 0.
        let learning = row("m", 1, Some(100.0), 0.1, vec![(true, record(30, 0.5, 0.8, 3)), (false, record(40, 0.9, 0.4, 1)), (true, record(20, 0.0, 0.0, 0))]);
        let pair = Pair { defaults: row("m", 1, Some(90.0), 0.12, vec![]), learning };
        let b = brier([&pair]).unwrap();
        assert_eq!(b.attempts, 2);
        assert!((b.defaults - 0.53).abs() < 1e-12 && (b.learned - 0.10).abs() < 1e-12 && b.truth.abs() < 1e-12, "{b:?}");
        let (lo, hi) = b.improvement_ci.unwrap();
        assert!(lo <= 1.0 - 0.10 / 0.53 + 1e-12 && hi >= lo);
        // Paired: +10 s to 90 %, −2 cm of ATE.
        let (time, ate) = differences(&[&pair]);
        assert_eq!(time, vec![10.0]);
        assert!((ate[0] + 0.02).abs() < 1e-12);
        // Nothing scored: no scores.
        let early = Pair { defaults: row("m", 1, None, 0.1, vec![]), learning: row("m", 1, None, 0.1, vec![(true, record(10, 0.5, 0.5, 2))]) };
        assert_eq!(brier([&early]), None);
        let table = markdown(&[pair, early]);
        assert!(table.contains("| m | 4 / 2 |") && table.contains("**pooled**"), "{table}");
        assert!(attempts_csv(&[]).starts_with("map,seed,attempt,fitted_on"));
    }
}
