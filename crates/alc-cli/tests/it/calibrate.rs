//! `alc calibrate` end to end: an attempt log in, the fit, the diagnostics
//! and the reliability diagram out; a bad log refused with its line.

use std::process::Output;
use tempfile::TempDir;

fn alc(args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_alc")).args(args).output().unwrap()
}

/// A log of 300 attempts from the paper's family at c_v = 0.8, c_l = 12 m
/// (a fixed pseudo-random sequence), with a field the fit ignores.
fn log() -> String {
    let mut state = 12_345u64;
    let mut next = move || {
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut out = String::new();
    for k in 0..300 {
        let members: Vec<(f64, f64)> = (0..1 + (next() * 4.0) as usize).map(|_| (next(), 40.0 * next())).collect();
        let miss: f64 = members.iter().map(|&(s, l)| 1.0 - (0.8 * s).tanh() * (-(l / 12.0f64).powi(2)).exp()).product();
        let closed = next() < 1.0 - miss;
        let list: Vec<String> = members.iter().map(|(s, l)| format!("{{\"view_score\": {s}, \"l_minus\": {l}}}")).collect();
        out.push_str(&format!("{{\"members\": [{}], \"closed\": {closed}, \"time\": {k}}}\n", list.join(", ")));
    }
    out
}

#[test]
fn calibrate_fits_a_log_and_draws_its_reliability() {
    let dir = TempDir::new().unwrap();
    let path = dir.path().join("attempts.jsonl");
    std::fs::write(&path, log()).unwrap();
    let plot = dir.path().join("reliability.svg");
    let o = alc(&["calibrate", path.to_str().unwrap(), "--plot", plot.to_str().unwrap()]);
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(out.starts_with("300 attempts, "), "{out}");
    // The fit moves from the prior's centre (2, 30 m) toward the truth.
    let value = |prefix: &str| -> f64 {
        let line = out.lines().find(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("no {prefix} in {out}"));
        line[prefix.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    let (cv, cl) = (value("c_v = "), value("c_l = "));
    assert!((0.5..1.2).contains(&cv) && (9.0..16.0).contains(&cl), "c_v {cv}, c_l {cl}");
    assert!(out.contains("converged after"));
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<circle"));
    // A bad line is refused with its number and field, before any fit.
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, format!("{}{{\"members\": [{{\"view_score\": 2, \"l_minus\": 1}}], \"closed\": true}}\n", log())).unwrap();
    let o = alc(&["calibrate", bad.to_str().unwrap()]);
    assert!(!o.status.success() && o.stdout.is_empty());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("line 301: members[0].view_score: must be in [0, 1]"), "{err}");
}
