//! Recovery of `P_LC`'s parameters by `alc_core::calibration::fit`.
//!
//! Attempts are drawn from the paper's family (Sec. V-B, Eq. 9) with known
//! `c_v`, `c_l`: each attempt has 1 to 5 member keyframes, view scores
//! uniform in [0, 1] and `l_-` uniform in [0, 40] m, and closes a loop with
//! the family's probability. For each truth and each number of attempts it
//! fits 200 independent draws, starting from the service's defaults as the
//! prior's centre (`c_v` = 2, `c_l` = 30 m, `σ` = 1 in log units), and
//! prints the median relative error of each parameter, the fraction of
//! draws whose nominal 95 % interval (`c · exp(±1.96 se)`) covers the
//! truth, and the median time of a fit.
//!
//! Then the model choice of `alc_core::calibration::calibrate`: how often
//! it chooses the recalibrated model, on attempts from the paper's family
//! (where it should not: the rule allows about 2.5 %) and on attempts from
//! the family whose log-odds are recalibrated by `a = 1, b = 0.5` (where it
//! should), with the median time of a calibration (12 fits).
//!
//! `cargo bench --bench calibration`. `ALC_DRAWS` changes the number of
//! draws (default 200).

use alc_core::Cancel;
use alc_core::calibration::{Attempt, CalibrationModel, Prior, attempt_probability, calibrate, fit};
use alc_core::probability::Recalibration;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn synthetic(rng: &mut ChaCha8Rng, n: usize, cv: f64, cl: f64) -> Vec<Attempt> {
    synthetic_recalibrated(rng, n, cv, cl, Recalibration::IDENTITY)
}

fn synthetic_recalibrated(rng: &mut ChaCha8Rng, n: usize, cv: f64, cl: f64, truth: Recalibration) -> Vec<Attempt> {
    (0..n)
        .map(|_| {
            let members: Vec<(f64, f64)> = (0..rng.random_range(1..=5)).map(|_| (rng.random::<f64>(), 40.0 * rng.random::<f64>())).collect();
            let p = truth.apply(attempt_probability(&members, cv, cl).0);
            Attempt { closed: rng.random::<f64>() < p, members }
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn main() {
    let draws: usize = std::env::var("ALC_DRAWS").ok().and_then(|v| v.parse().ok()).unwrap_or(200);
    let prior = Prior { view_score_gain: 2.0, length_scale: 30.0, log_sd: 1.0 };
    println!("{draws} draws per row; prior centred on c_v = 2, c_l = 30 m, sd 1 in log units");
    println!(
        "{:>6} {:>6} {:>9} | {:>12} {:>12} | {:>11} {:>11} | {:>9} {:>10}",
        "c_v", "c_l m", "attempts", "med |Δc_v|", "med |Δc_l|", "95% c_v", "95% c_l", "converged", "fit ms"
    );
    for (cv, cl) in [(0.8, 12.0), (2.0, 30.0), (4.0, 20.0)] {
        for n in [30, 100, 500] {
            let mut rng = ChaCha8Rng::seed_from_u64(n as u64 * 1_000 + (cv * 10.0) as u64);
            let (mut err_v, mut err_l, mut ms) = (Vec::new(), Vec::new(), Vec::new());
            let (mut cover_v, mut cover_l, mut converged) = (0, 0, 0);
            for _ in 0..draws {
                let attempts = synthetic(&mut rng, n, cv, cl);
                let t = Instant::now();
                let f = fit(&attempts, &prior, &Cancel::new()).expect("valid attempts");
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                err_v.push((f.view_score_gain / cv - 1.0).abs());
                err_l.push((f.length_scale / cl - 1.0).abs());
                let covers = |est: f64, se: f64, truth: f64| (est.ln() - truth.ln()).abs() <= 1.96 * se;
                cover_v += usize::from(covers(f.view_score_gain, f.log_standard_errors[0], cv));
                cover_l += usize::from(covers(f.length_scale, f.log_standard_errors[1], cl));
                converged += usize::from(f.converged);
            }
            println!(
                "{:>6.1} {:>6.0} {:>9} | {:>11.1}% {:>11.1}% | {:>10.1}% {:>10.1}% | {:>9} {:>10.3}",
                cv,
                cl,
                n,
                100.0 * median(err_v),
                100.0 * median(err_l),
                100.0 * cover_v as f64 / draws as f64,
                100.0 * cover_l as f64 / draws as f64,
                converged,
                median(ms)
            );
        }
    }
    println!();
    println!("model choice: {draws} draws per row, c_v = 0.8, c_l = 12 m");
    println!("{:>26} {:>9} | {:>13} {:>12}", "truth", "attempts", "recalibrated", "calibrate ms");
    for (name, truth) in [("paper's family", Recalibration::IDENTITY), ("recalibrated a=1, b=0.5", Recalibration { intercept: 1.0, slope: 0.5 })] {
        for n in [30, 100, 500] {
            let mut rng = ChaCha8Rng::seed_from_u64(7_000 + n as u64);
            let (mut chosen, mut ms) = (0, Vec::new());
            for _ in 0..draws {
                let attempts = synthetic_recalibrated(&mut rng, n, 0.8, 12.0, truth);
                let t = Instant::now();
                let c = calibrate(&attempts, &prior, &Cancel::new()).expect("valid attempts");
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                chosen += usize::from(c.model == CalibrationModel::Recalibrated);
            }
            println!("{:>26} {:>9} | {:>12.1}% {:>12.3}", name, n, 100.0 * chosen as f64 / draws as f64, median(ms));
        }
    }
}
