//! Covariance recovery at scale, against GTSAM.
//!
//! By default on `data/graphs/intel.g2o` (2D, 1,728 keyframes) and
//! `data/graphs/sphere2500.g2o` (3D, 2,500), with the robot at the last
//! keyframe and 50 candidates evenly spaced over the other keyframes that
//! carry a variable (the oldest one is anchored to fix the gauge: these
//! files have no prior), it times producing all 50 relative covariances
//! `Σ_-` (Sec. IV-A) the way the planner does, from the validated core
//! graph: `Linearization::new` + `factor` + `relative_covariances`, and
//! reports the split and linearization's share of the total.
//!
//! In the same run it writes the *same linear system* — the whitened
//! factors `lin.factors` (zero right-hand side), the robot's and the
//! candidates' variable blocks, and per candidate the relative Jacobian `J`
//! and our `Σ_-` — to a temporary file, and runs
//! `scripts/gtsam_marginals.py`, which builds a `gtsam.GaussianFactorGraph`
//! of `JacobianFactor`s, computes `gtsam.Marginals` and the 50
//! `jointMarginalCovariance([r, v])`, forms `Σ_-` with the same `J`, and
//! reports its time (Marginals construction + the 50 joint marginals only)
//! and the largest relative difference `‖ΔΣ‖_max / ‖Σ‖_max` over the
//! candidates. Both sides run on one core (faer `Par::Seq`; the Python
//! process pins itself to one CPU).
//!
//! Run everything, installing gtsam into `target/gtsam-venv` if missing:
//! `scripts/bench-marginals.sh`. Or by hand:
//! `ALC_PYTHON=/path/to/python cargo bench --bench marginals`.
//!
//! Environment:
//! * `ALC_PYTHON` — the interpreter with `gtsam` (default:
//!   `target/gtsam-venv/bin/python` if present, else `python3`);
//! * `ALC_BENCH_SKIP_GTSAM=1` — skip the comparison;
//! * `ALC_BENCH_RUNS=N` — timed runs of our side, median reported (default
//!   11); `ALC_GTSAM_REPEATS=N` — of GTSAM's (default 3);
//! * `ALC_BENCH_GRAPHS=a,b,…` — the graphs, comma-separated: a file name in
//!   `data/graphs/` or a path to any `.g2o` file (default
//!   `intel.g2o,sphere2500.g2o`). A graph given by path is read at run time
//!   only; nothing outside `data/graphs/` is part of the repository.
//!
//! Without a usable gtsam the bench still runs our side and says why the
//! comparison was skipped. Nothing is asserted about time; the bench fails
//! if the two sides' `Σ_-` differ by more than 1e-6 (relative).

use alc_core::PoseGraph;
use alc_core::covariance::{Linearization, relative_covariances, relative_jacobian};
use nalgebra::DMatrix;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const CANDIDATES: usize = 50;

const DEFAULT_GRAPHS: &str = "intel.g2o,sphere2500.g2o";

/// A graph named by `ALC_BENCH_GRAPHS`: a path if it names an existing file
/// or contains a separator, else a file in `data/graphs/`.
fn graph_path(name: &str) -> PathBuf {
    let given = Path::new(name);
    if given.is_file() || name.contains(std::path::MAIN_SEPARATOR) {
        given.to_path_buf()
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("data/graphs").join(name)
    }
}

fn load(path: &Path) -> PoseGraph {
    let file = alc_formats::read_graph(path).unwrap_or_else(|e| panic!("{e}"));
    let last = file.vertices.last().expect("vertices").id;
    alc::api::convert::pose_graph_from_proto(file.to_proto_graph(last, |_| 1.0)).expect("valid graph")
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default).max(1)
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).map(|v| !v.is_empty() && v != "0").unwrap_or(false)
}

fn median(mut xs: Vec<Duration>) -> Duration {
    xs.sort_unstable();
    xs[xs.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// `CANDIDATES` keyframe indices evenly spaced over those with a variable
/// block, the robot excluded.
fn candidates(graph: &PoseGraph, lin: &Linearization) -> Vec<usize> {
    let eligible: Vec<usize> =
        (0..graph.keyframes().len()).filter(|&i| i != graph.robot() && lin.variable[i].is_some()).collect();
    let last = eligible.len() - 1;
    (0..CANDIDATES).map(|k| eligible[(k * last + (CANDIDATES - 1) / 2) / (CANDIDATES - 1)]).collect()
}

struct Ours {
    total: Duration,
    linearize: Duration,
    factor: Duration,
    solve: Duration,
    sigmas: Vec<DMatrix<f64>>,
    lin: Linearization,
}

fn time_ours(graph: &PoseGraph, in_component: &[bool], targets: &[usize], runs: usize) -> Ours {
    let mut totals = Vec::new();
    let (mut lins, mut factors, mut solves) = (Vec::new(), Vec::new(), Vec::new());
    let mut last = None;
    // One warm-up run, then `runs` timed ones.
    for run in 0..=runs {
        let t0 = Instant::now();
        let lin = Linearization::new(graph, in_component).expect("linearize");
        let t1 = Instant::now();
        let factor = lin.factor().expect("factor");
        let t2 = Instant::now();
        let sigmas = relative_covariances(graph, &lin, &factor, targets);
        let t3 = Instant::now();
        if run > 0 {
            totals.push(t3 - t0);
            lins.push(t1 - t0);
            factors.push(t2 - t1);
            solves.push(t3 - t2);
        }
        last = Some((lin, sigmas));
    }
    let (lin, sigmas) = last.expect("runs");
    Ours { total: median(totals), linearize: median(lins), factor: median(factors), solve: median(solves), sigmas, lin }
}

/// The linear system and our answers, in `scripts/gtsam_marginals.py`'s
/// format.
fn export(graph: &PoseGraph, lin: &Linearization, targets: &[usize], sigmas: &[DMatrix<f64>]) -> String {
    let d = lin.dim;
    let mut s = String::new();
    let _ = writeln!(s, "alc-linear-system 1\ndim {d}\nvariables {}\nfactors {}", lin.blocks, lin.factors.len());
    let push_matrix = |s: &mut String, m: &DMatrix<f64>| {
        for r in 0..m.nrows() {
            for c in 0..m.ncols() {
                // `{:?}` of an f64 is its shortest exact round-trip form.
                let _ = write!(s, " {:?}", m[(r, c)]);
            }
        }
    };
    for f in &lin.factors {
        let m = f.blocks[0].1.nrows();
        let _ = write!(s, "{m} {}", f.blocks.len());
        for (b, _) in &f.blocks {
            let _ = write!(s, " {b}");
        }
        for (_, a) in &f.blocks {
            push_matrix(&mut s, a);
        }
        s.push('\n');
    }
    let r = graph.robot();
    let kfs = graph.keyframes();
    let _ = writeln!(s, "robot {}\ncandidates {}", lin.variable[r].expect("robot variable"), targets.len());
    for (&v, sigma) in targets.iter().zip(sigmas) {
        let _ = write!(s, "{}", lin.variable[v].expect("candidate variable"));
        push_matrix(&mut s, &relative_jacobian(&kfs[r].pose, &kfs[v].pose));
        push_matrix(&mut s, sigma);
        s.push('\n');
    }
    s
}

struct Gtsam {
    version: String,
    marginals: Duration,
    construct: Duration,
    joint: Duration,
    max_rel_diff: f64,
    repeats: usize,
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("ALC_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/gtsam-venv/bin/python");
    if venv.exists() { venv } else { "python3".into() }
}

/// Runs the GTSAM side on `system`; `Err` says why there is no comparison.
fn run_gtsam(name: &str, system: &str) -> Result<Gtsam, String> {
    let path = std::env::temp_dir().join(format!("alc-marginals-{}-{name}.txt", std::process::id()));
    std::fs::write(&path, system).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/gtsam_marginals.py");
    let py = python();
    let repeats = env_usize("ALC_GTSAM_REPEATS", 3);
    let out = Command::new(&py).arg(&script).arg(&path).arg("--repeats").arg(repeats.to_string()).output();
    let _ = std::fs::remove_file(&path);
    let out = out.map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!(
            "{} {} failed ({}): {}",
            py.display(),
            script.display(),
            out.status,
            err.trim().lines().last().unwrap_or("")
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let get = |key: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(' ')))
            .map(str::to_owned)
            .ok_or_else(|| format!("GTSAM script printed no {key}:\n{text}"))
    };
    let secs = |key: &str| -> Result<Duration, String> {
        get(key)?.parse::<f64>().map(Duration::from_secs_f64).map_err(|e| format!("{key}: {e}"))
    };
    Ok(Gtsam {
        version: get("gtsam_version")?,
        marginals: secs("marginals_seconds")?,
        construct: secs("construct_seconds")?,
        joint: secs("joint_seconds")?,
        max_rel_diff: get("max_rel_diff")?.parse().map_err(|e| format!("max_rel_diff: {e}"))?,
        repeats: get("repeats")?.parse().map_err(|e| format!("repeats: {e}"))?,
    })
}

fn main() {
    let runs = env_usize("ALC_BENCH_RUNS", 11);
    let skip_gtsam = env_flag("ALC_BENCH_SKIP_GTSAM");
    let mut rows = Vec::new();
    let mut notes = Vec::new();
    let mut failures = Vec::new();
    let mut verdicts = Vec::new();
    let graphs = std::env::var("ALC_BENCH_GRAPHS").ok().filter(|s| !s.trim().is_empty());
    let graphs = graphs.as_deref().unwrap_or(DEFAULT_GRAPHS);
    for spec in graphs.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let path = graph_path(spec);
        let name = path.file_name().map_or_else(|| spec.to_owned(), |f| f.to_string_lossy().into_owned());
        let name = name.as_str();
        let graph = load(&path);
        let in_component: Vec<bool> = graph.distances_from_robot().iter().map(|d| d.is_finite()).collect();
        let probe = Linearization::new(&graph, &in_component).expect("linearize");
        let targets = candidates(&graph, &probe);
        drop(probe);
        let ours = time_ours(&graph, &in_component, &targets, runs);
        let n = ours.lin.blocks * ours.lin.dim;
        let gtsam = if skip_gtsam {
            Err("skipped (ALC_BENCH_SKIP_GTSAM)".to_owned())
        } else {
            eprintln!("marginals: {name}: running GTSAM …");
            run_gtsam(name, &export(&graph, &ours.lin, &targets, &ours.sigmas))
        };
        let (g_time, ratio, diff) = match &gtsam {
            Ok(g) => {
                if g.max_rel_diff > 1e-6 {
                    failures.push(format!("{name}: Σ_- differs from GTSAM's by {:.2e} (relative)", g.max_rel_diff));
                }
                (
                    format!("{:.2} ms ({:.2} + {:.2})", ms(g.marginals), ms(g.construct), ms(g.joint)),
                    format!("{:.1}×", g.marginals.as_secs_f64() / ours.total.as_secs_f64()),
                    format!("{:.1e}", g.max_rel_diff),
                )
            }
            Err(why) => {
                notes.push(format!("{name}: no GTSAM comparison: {why}"));
                ("—".into(), "—".into(), "—".into())
            }
        };
        let share = ours.linearize.as_secs_f64() / ours.total.as_secs_f64();
        if let Ok(g) = &gtsam {
            let ratio = g.marginals.as_secs_f64() / ours.total.as_secs_f64();
            // In 3D the floor also bounds linearization's share of our time.
            let share_ok = ours.lin.dim != 6 || share <= 0.25;
            verdicts.push(format!(
                "{name}: {}",
                if ratio >= 10.0 && g.max_rel_diff <= 1e-6 && share_ok { "met" } else { "NOT met" }
            ));
            notes.push(format!(
                "{name}: GTSAM {} (Python), median of {} runs of Marginals(GaussianFactorGraph, VectorValues) + {} jointMarginalCovariance([r, v])",
                g.version, g.repeats, CANDIDATES
            ));
        }
        rows.push(format!(
            "| {name} | {} | {} | {} | {:.2} ms | {:.2} / {:.2} / {:.2} ms | {:.0} % | {g_time} | {ratio} | {diff} |",
            graph.keyframes().len(),
            ours.lin.factors.len(),
            n,
            ms(ours.total),
            ms(ours.linearize),
            ms(ours.factor),
            ms(ours.solve),
            100.0 * share,
        ));
    }
    println!();
    println!("Σ_- for the robot (last keyframe) and {CANDIDATES} candidates, single core; ours: median of {runs} runs");
    println!();
    println!(
        "| graph | keyframes | factors | unknowns | ours: all {CANDIDATES} Σ_- | linearize / factor / solve | linearize share | GTSAM: Marginals + {CANDIDATES} joint | GTSAM / ours | max ‖ΔΣ‖_max/‖Σ‖_max |"
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        println!("{r}");
    }
    println!();
    for n in &notes {
        println!("{n}");
    }
    println!(
        "team floor: ≥ 10× faster than GTSAM on every graph, agreement to 1e-6, on 3D graphs linearize ≤ 25 % of ours: {}",
        if verdicts.is_empty() { "not checked (no GTSAM)".to_owned() } else { verdicts.join(", ") }
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
