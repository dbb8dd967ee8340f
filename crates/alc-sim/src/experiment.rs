//! The Fig. 5 experiment: every strategy for N seeds on each map, with the
//! service in the loop; a CSV of every run, a summary table per world, map
//! and strategy ([`summary`], [`summary_markdown`]), paired comparisons of
//! strategies ([`paired`], [`paired_text`], [`paired_markdown`]) and SVG
//! plots ([`write_plots`]: box plots of the time to 90 % coverage and the
//! ATE per strategy, of the paired differences per comparison, and the
//! final map of one run with its trajectories, as Fig. 3).
//!
//! Coverage speed is the time until 90 % of the reachable free area has
//! been seen from the true poses; a run that never gets there is censored,
//! reported as such and never given a speed. Explored area over duration
//! ([`RunResult::speed`]) counts the ghost cells of a bent map: it is in the
//! CSV only.

use super::explore::{Planner, RunResult, SimConfig, SimError, Simulation, Strategy};
use super::plots::{self, Marker, Series, Shape, Track, WallOverlay};
use super::robot::RobotKind;
use super::stats::{self, Claim, Verdict, Wilcoxon};
use super::world::World;
use alc_core::Point2;
use alc_core::grid::OccupancyGrid;
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// One run of the experiment.
#[derive(Clone, Debug)]
pub struct Row {
    /// The map's name (its file stem).
    pub map: String,
    /// The robot and SLAM the world copied.
    pub robot: RobotKind,
    /// The odometry's heading drift, rad/√m (its translation drift is in
    /// the Intel lab's ratio, [`crate::robot::Drift`]).
    pub drift: f64,
    /// What the run measured.
    pub result: RunResult,
}

/// Which runs to make.
#[derive(Clone, Copy, Debug)]
pub struct Runs<'a> {
    /// Every strategy...
    pub strategies: &'a [Strategy],
    /// ...for every seed...
    pub seeds: &'a [u64],
    /// ...up to this many at a time.
    pub jobs: usize,
}

/// Makes `runs` on `truth` (named `map`), each thread with a planner from
/// `planner()`; `progress` sees each row as it completes. Rows come back in
/// (seed, strategy) order whatever the scheduling.
pub fn run_all(
    map: &str,
    truth: &World,
    config: &SimConfig,
    runs: Runs,
    planner: &(dyn Fn() -> Box<dyn Planner + Send> + Sync),
    progress: &(dyn Fn(&Row) + Sync),
) -> Result<Vec<Row>, SimError> {
    let Runs { strategies, seeds, jobs } = runs;
    let work: Vec<(u64, Strategy)> = seeds.iter().flat_map(|&s| strategies.iter().map(move |&k| (s, k))).collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: std::sync::Mutex<Vec<Option<Result<Row, SimError>>>> = std::sync::Mutex::new(vec![None; work.len()]);
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1).min(work.len().max(1)) {
            scope.spawn(|| {
                let mut p = planner();
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&(seed, strategy)) = work.get(k) else { break };
                    let outcome = Simulation::new(truth, config.clone(), strategy, seed)
                        .and_then(|sim| sim.run(p.as_mut()))
                        .map(|result| Row::of(map, config, result));
                    if let Ok(row) = &outcome {
                        progress(row);
                    }
                    results.lock().expect("no panics while holding the lock")[k] = Some(outcome);
                }
            });
        }
    });
    results.into_inner().expect("no panics while holding the lock").into_iter().map(|r| r.expect("every run ran")).collect()
}

/// How [`Row::line`] writes a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LineStyle {
    /// A line of [`csv`], under its header.
    Csv,
    /// In words, as the `alc-sim` binary prints each run.
    Words,
}

impl Row {
    /// The row of `result`, a run on `map` with `config`.
    pub fn of(map: &str, config: &SimConfig, result: RunResult) -> Self {
        Row { map: map.to_string(), robot: config.robot, drift: config.odometry_sigma[2], result }
    }

    /// This run on one line (without the newline): the same measures in
    /// either style, the CSV with more digits.
    pub fn line(&self, style: LineStyle) -> String {
        let r = &self.result;
        let RunResult {
            seed,
            explored_area,
            coverage,
            reachable_area,
            duration,
            finished,
            ate,
            map_agreement,
            sealed_passages,
            triggers,
            going_back_seconds,
            time_at_cap,
            refused_at_cap,
            loop_closures,
            distance,
            keyframes,
            ..
        } = r;
        let (robot, drift) = (self.robot.name(), self.drift);
        let (map, strategy, speed, service_calls, service_seconds) = (&self.map, r.strategy.name(), r.speed(), r.service_latencies.len(), r.service_seconds());
        match style {
            LineStyle::Csv => {
                let t90 = r.time_to_90.map_or_else(String::new, |t| format!("{t:.1}"));
                format!(
                "{map},{robot},{drift},{strategy},{seed},{explored_area:.3},{coverage:.4},{reachable_area:.2},{t90},{duration:.1},{finished},{speed:.4},{ate:.4},\
                 {map_agreement:.4},{sealed_passages},{triggers},{going_back_seconds:.1},{time_at_cap:.1},{refused_at_cap},{loop_closures},{distance:.2},{keyframes},{service_calls},{service_seconds:.4}"
                )
            }
            LineStyle::Words => {
                let coverage_pct = coverage * 100.0;
                let end = if *finished { "no frontier left" } else { "time budget over" };
                let t90 = r.time_to_90.map_or_else(|| "never (censored)".to_string(), |t| format!("at {t:.0} s"));
                let cap = if *time_at_cap > 0.0 { format!(" ({time_at_cap:.0} s at the cap, {refused_at_cap} refused)") } else { String::new() };
                format!(
                    "{map} {strategy} seed {seed}: explored {explored_area:.0} m² in {duration:.0} s ({end}); \
                     coverage {coverage_pct:.1} % of {reachable_area:.0} m², 90 % {t90}; \
                     ATE {ate:.3} m; map agreement {map_agreement:.3}; sealed passages {sealed_passages}; \
                     {triggers} active loop closures{cap}, {loop_closures} loop closures; {distance:.0} m driven; \
                     {keyframes} keyframes; service {service_calls} calls, {service_seconds:.2} s"
                )
            }
        }
    }
}

/// The attempt log of `attempts` ([`RunResult::attempts`]) in the JSON
/// Lines format `alc calibrate` reads (`docs/design/calibration.md`): one
/// `{"members": [{"view_score": …, "l_minus": …}, …], "closed": …}` per
/// attempt. Numbers are written in Rust's shortest round-trip form.
pub fn attempt_log(attempts: &[alc_core::calibration::Attempt]) -> String {
    let mut out = String::new();
    for a in attempts {
        let members: Vec<String> = a.members.iter().map(|(s, l)| format!(r#"{{"view_score": {s:?}, "l_minus": {l:?}}}"#)).collect();
        out.push_str(&format!(r#"{{"members": [{}], "closed": {}}}"#, members.join(", "), a.closed));
        out.push('\n');
    }
    out
}

/// The CSV header and one line per row ([`Row::line`]). `time_to_90_s` is
/// empty for a run that never reached 90 % coverage (censored).
/// `explored_per_duration_m2_per_min` is [`RunResult::speed`], the known
/// area of the final grid over the duration: it counts the ghost cells of a
/// bent map, and is not a coverage speed.
pub fn csv(rows: &[Row]) -> String {
    let mut out = String::from(CSV_HEADER);
    for row in rows {
        out.push_str(&row.line(LineStyle::Csv));
        out.push('\n');
    }
    out
}

/// The header line of [`csv`], with its newline.
pub const CSV_HEADER: &str = "map,robot,drift,strategy,seed,explored_area_m2,coverage,reachable_area_m2,time_to_90_s,duration_s,finished,\
    explored_per_duration_m2_per_min,ate_m,map_agreement,sealed_passages,triggers,going_back_s,time_at_cap_s,refused_at_cap,loop_closures,\
    distance_m,keyframes,service_calls,service_seconds\n";

pub use super::stats::median;

fn of<'a>(rows: &'a [Row], map: &'a str, strategy: Strategy) -> impl Iterator<Item = &'a RunResult> + 'a {
    rows.iter().filter(move |r| r.map == map && r.result.strategy == strategy).map(|r| &r.result)
}

fn maps(rows: &[Row]) -> Vec<String> {
    let mut maps: Vec<String> = Vec::new();
    for r in rows {
        if !maps.contains(&r.map) {
            maps.push(r.map.clone());
        }
    }
    maps
}

fn strategies(rows: &[Row]) -> Vec<Strategy> {
    let mut s: Vec<Strategy> = rows.iter().map(|r| r.result.strategy).collect();
    s.sort();
    s.dedup();
    s
}

/// The world a run was made in: the robot and the odometry's heading
/// drift. Strategies are compared within one world only.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldKey {
    /// The robot and SLAM the world copied.
    pub robot: RobotKind,
    /// The odometry's heading drift, rad/√m ([`Row::drift`]).
    pub drift: f64,
}

impl WorldKey {
    /// The world of `row`.
    pub fn of(row: &Row) -> Self {
        WorldKey { robot: row.robot, drift: row.drift }
    }

    /// In words: `visual, drift 0.006 rad/√m`.
    pub fn name(self) -> String {
        format!("{}, drift {} rad/√m", self.robot.name(), self.drift)
    }

    /// For file names: `visual-0.006`.
    pub fn slug(self) -> String {
        format!("{}-{}", self.robot.name(), self.drift)
    }

    fn holds(self, row: &Row) -> bool {
        row.robot == self.robot && row.drift.to_bits() == self.drift.to_bits()
    }
}

/// The worlds of `rows`, in the order they first appear.
pub fn worlds(rows: &[Row]) -> Vec<WorldKey> {
    let mut worlds: Vec<WorldKey> = Vec::new();
    for r in rows {
        if !worlds.iter().any(|w| w.holds(r)) {
            worlds.push(WorldKey::of(r));
        }
    }
    worlds
}

/// The rows of `world`.
fn in_world(rows: &[Row], world: WorldKey) -> Vec<Row> {
    rows.iter().filter(|r| world.holds(r)).cloned().collect()
}

/// The worst run of `runs`: the lowest coverage, ties to the largest ATE.
pub fn worst<'a>(runs: &[&'a RunResult]) -> Option<&'a RunResult> {
    runs.iter().copied().min_by(|a, b| a.coverage.total_cmp(&b.coverage).then(b.ate.total_cmp(&a.ate)))
}

fn fmt3(v: f64) -> String {
    if v.is_finite() { format!("{v:.3}") } else { "-".to_string() }
}

fn fmt1(v: f64) -> String {
    if v.is_finite() { format!("{v:.1}") } else { "-".to_string() }
}

/// A table, written as aligned plain text or as markdown.
struct Table {
    header: Vec<String>,
    /// Per column, whether it is left-aligned (`l` in [`Table::new`]'s
    /// spec) rather than right-aligned.
    left: Vec<bool>,
    rows: Vec<Vec<String>>,
}

impl Table {
    /// A table with `header`, aligned per column as `align` says (`l` left,
    /// anything else right; missing columns right).
    fn new(header: &[&str], align: &str) -> Self {
        let left = (0..header.len()).map(|k| align.as_bytes().get(k) == Some(&b'l')).collect();
        Table { header: header.iter().map(|h| h.to_string()).collect(), left, rows: Vec::new() }
    }

    fn text(&self) -> String {
        let mut widths: Vec<usize> = self.header.iter().map(|h| h.chars().count()).collect();
        for row in &self.rows {
            for (w, c) in widths.iter_mut().zip(row) {
                *w = (*w).max(c.chars().count());
            }
        }
        let mut out = String::new();
        for row in std::iter::once(&self.header).chain(&self.rows) {
            let cells: Vec<String> = row
                .iter()
                .zip(&widths)
                .enumerate()
                .map(|(k, (c, &w))| {
                    let pad = " ".repeat(w - c.chars().count());
                    if self.left[k] { format!("{c}{pad}") } else { format!("{pad}{c}") }
                })
                .collect();
            let _ = writeln!(out, "{}", cells.join("  ").trim_end());
        }
        out
    }

    fn markdown(&self) -> String {
        let esc = |c: &str| c.replace('|', "\\|");
        let mut out = String::new();
        let _ = writeln!(out, "| {} |", self.header.iter().map(|h| esc(h)).collect::<Vec<_>>().join(" | "));
        let rule: Vec<&str> = self.left.iter().map(|&l| if l { "---" } else { "---:" }).collect();
        let _ = writeln!(out, "|{}|", rule.join("|"));
        for row in &self.rows {
            let _ = writeln!(out, "| {} |", row.iter().map(|c| esc(c)).collect::<Vec<_>>().join(" | "));
        }
        out
    }
}

/// The coverage-speed cell of `runs`: the median time to 90 % coverage
/// over the runs that got there, s, with `(k censored)` when some did not;
/// `censored (k of n)` when more than half did not.
fn time_to_90_cell(runs: &[&RunResult]) -> String {
    let times: Vec<f64> = runs.iter().filter_map(|r| r.time_to_90).collect();
    let censored = runs.len() - times.len();
    if runs.is_empty() {
        "-".to_string()
    } else if 2 * censored > runs.len() {
        format!("censored ({censored} of {})", runs.len())
    } else if censored > 0 {
        format!("{:.0} ({censored} censored)", median(&times))
    } else {
        format!("{:.0}", median(&times))
    }
}

const SUMMARY_HEADER: [&str; 13] = [
    "world",
    "map",
    "strategy",
    "runs",
    "coverage % (min)",
    "time to 90 % s",
    "ATE m (max)",
    "agreement",
    "sealed med/total",
    "triggers",
    "going back s",
    "at cap s",
    "service ms",
];

fn summary_line(world: &str, map: &str, strategy: Strategy, runs: &[&RunResult]) -> Vec<String> {
    let m = |f: &dyn Fn(&RunResult) -> f64| median(&runs.iter().map(|r| f(r)).collect::<Vec<_>>());
    let max = |f: &dyn Fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).fold(f64::NEG_INFINITY, f64::max);
    let min = |f: &dyn Fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).fold(f64::INFINITY, f64::min);
    let sealed_total: usize = runs.iter().map(|r| r.sealed_passages).sum();
    let at_cap = runs.iter().filter(|r| r.time_at_cap > 0.0).count();
    let latencies: Vec<f64> = runs.iter().flat_map(|r| r.service_latencies.iter().copied()).collect();
    let service = if latencies.is_empty() { "-".to_string() } else { format!("{:.1}", median(&latencies) * 1e3) };
    let cap = if at_cap > 0 { format!("{} ({at_cap} at cap)", fmt1(m(&|r| r.time_at_cap))) } else { fmt1(m(&|r| r.time_at_cap)) };
    vec![
        world.to_string(),
        map.to_string(),
        strategy.name(),
        runs.len().to_string(),
        format!("{} ({})", fmt1(m(&|r| r.coverage) * 100.0), fmt1(min(&|r| r.coverage) * 100.0)),
        time_to_90_cell(runs),
        format!("{} ({})", fmt3(m(&|r| r.ate)), fmt3(max(&|r| r.ate))),
        fmt3(m(&|r| r.map_agreement)),
        format!("{} / {sealed_total}", m(&|r| r.sealed_passages as f64)),
        format!("{}", m(&|r| r.triggers as f64)),
        fmt1(m(&|r| r.going_back_seconds)),
        cap,
        service,
    ]
}

/// The table of item 1 of the measures: per world, map and strategy (then
/// per world and strategy over all its maps): runs; coverage (median and
/// lowest, % of the reachable free area); coverage speed as the median
/// time to 90 % coverage over the runs that reached it, with how many did
/// not (censored, never given a speed; "censored" in place of the median
/// when more than half did not); ATE (median and largest); map agreement
/// (median); sealed passages (median / total); triggers, time going back
/// and time at the going-back cap (medians), with how many runs reached
/// the cap (`time_at_cap > 0`); the median service time per call.
fn summary_table(rows: &[Row]) -> Table {
    let mut table = Table::new(&SUMMARY_HEADER, "lll");
    for world in worlds(rows) {
        let rows = in_world(rows, world);
        let name = world.name();
        let all_maps = maps(&rows);
        for map in &all_maps {
            for strategy in strategies(&rows) {
                let runs: Vec<&RunResult> = of(&rows, map, strategy).collect();
                if !runs.is_empty() {
                    table.rows.push(summary_line(&name, map, strategy, &runs));
                }
            }
        }
        if all_maps.len() > 1 {
            for strategy in strategies(&rows) {
                let runs: Vec<&RunResult> = rows.iter().filter(|r| r.result.strategy == strategy).map(|r| &r.result).collect();
                table.rows.push(summary_line(&name, &format!("all {} maps", all_maps.len()), strategy, &runs));
            }
        }
    }
    table
}

/// The per-map table ([`summary_markdown`]'s, as aligned text), then the
/// floors ([`floors`]). Exploration speed (explored area over duration,
/// which counts the ghost cells of a bent map) is not in it: it is in the
/// CSV only.
pub fn summary(rows: &[Row]) -> String {
    let mut out = summary_table(rows).text();
    let _ = writeln!(out);
    out.push_str(&floors(rows));
    out
}

/// The per-map table as markdown, to paste into the docs: per world, map
/// and strategy, then per world and strategy over all its maps (when it
/// has more than one): runs; coverage (median and lowest, % of the
/// reachable free area); coverage speed as the median time to 90 %
/// coverage over the runs that reached it, with how many did not
/// (censored runs are never given a speed; "censored" in place of the
/// median when more than half are); ATE (median and largest); map
/// agreement (median); sealed passages (median / total); triggers, time
/// going back and time at the going-back cap (medians), with the number of
/// runs that reached the cap (`time_at_cap > 0`, "k at cap"); the median
/// service time per call.
pub fn summary_markdown(rows: &[Row]) -> String {
    summary_table(rows).markdown()
}

/// The median of `v` with `None` as +∞ (a run that never got there):
/// `None` when at least half are `None` or `v` is empty.
fn median_censored(v: &[Option<f64>]) -> Option<f64> {
    let mut s: Vec<f64> = v.iter().map(|x| x.unwrap_or(f64::INFINITY)).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let m = if n % 2 == 1 { s[n / 2] } else { (s[n / 2 - 1] + s[n / 2]) / 2.0 };
    m.is_finite().then_some(m)
}

/// The floors of the experiment, checked on `rows`: every run covers at
/// least 90 % of the reachable free area; on each map where no ALC's median
/// ATE exceeds 0.3 m, ALCv2 (either metric) has a lower median ATE; and
/// ALCv2-distance reaches 90 % coverage at least as soon as ALCv1 on a
/// majority of maps, by the median time to 90 % (a censored run counts as
/// never; a strategy with half or more censored runs has no median and
/// loses). One line each, with the counts. Pooled over worlds: the paired
/// comparisons ([`paired`]) are per world.
pub fn floors(rows: &[Row]) -> String {
    let mut out = String::new();
    let total = rows.len();
    let covered = rows.iter().filter(|r| r.result.coverage >= 0.9).count();
    let below: Vec<String> = rows
        .iter()
        .filter(|r| r.result.coverage < 0.9)
        .map(|r| format!("{} {} seed {} ({:.1}%)", r.map, r.result.strategy.name(), r.result.seed, r.result.coverage * 100.0))
        .collect();
    let _ = writeln!(
        out,
        "coverage >= 90 %: {covered} of {total} runs{}",
        if below.is_empty() { String::new() } else { format!("; below: {}", below.join(", ")) }
    );
    let med = |map: &str, strategy: Strategy, f: &dyn Fn(&RunResult) -> f64| median(&of(rows, map, strategy).map(f).collect::<Vec<_>>());
    let t90 = |map: &str, strategy: Strategy| -> Option<Option<f64>> {
        let v: Vec<Option<f64>> = of(rows, map, strategy).map(|r| r.time_to_90).collect();
        (!v.is_empty()).then(|| median_censored(&v))
    };
    let (mut drifting, mut better) = (Vec::new(), 0);
    let (mut compared, mut sooner) = (0, 0);
    for map in maps(rows) {
        let none = med(&map, Strategy::NoAlc, &|r| r.ate);
        if none > 0.3 {
            let alc = med(&map, Strategy::AlcV2Distance, &|r| r.ate).min(med(&map, Strategy::AlcV2NeighborDOpt, &|r| r.ate));
            drifting.push(format!("{map} ({} vs {})", fmt3(alc), fmt3(none)));
            better += usize::from(alc < none);
        }
        if let (Some(v2), Some(v1)) = (t90(&map, Strategy::AlcV2Distance), t90(&map, Strategy::ALCV1)) {
            compared += 1;
            sooner += usize::from(match (v2, v1) {
                (Some(a), Some(b)) => a <= b,
                (Some(_), None) => true,
                (None, _) => false,
            });
        }
    }
    let _ = writeln!(
        out,
        "ALCv2 median ATE below no ALC's where no ALC's exceeds 0.3 m: {better} of {} maps{}",
        drifting.len(),
        if drifting.is_empty() { String::new() } else { format!(" (best ALCv2 vs no ALC: {})", drifting.join(", ")) }
    );
    let _ = writeln!(out, "ALCv2-distance median time to 90 % coverage <= ALCv1's (censored as never): {sooner} of {compared} maps");
    out
}

/// A measure compared in pairs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Measure {
    /// Time to 90 % coverage ([`RunResult::time_to_90`]), s; lower is
    /// better; censored runs as [`paired`] says.
    TimeTo90,
    /// Absolute trajectory error, m; lower is better.
    Ate,
    /// Map agreement; higher is better.
    MapAgreement,
    /// Sealed passages; lower is better.
    SealedPassages,
}

impl Measure {
    /// Every measure, in the order the tables give them.
    pub const ALL: [Measure; 4] = [Measure::TimeTo90, Measure::Ate, Measure::MapAgreement, Measure::SealedPassages];

    /// In words, with its unit and its better direction.
    pub fn words(self) -> &'static str {
        match self {
            Measure::TimeTo90 => "time to 90 % coverage, s (lower is better)",
            Measure::Ate => "ATE, m (lower is better)",
            Measure::MapAgreement => "map agreement (higher is better)",
            Measure::SealedPassages => "sealed passages (lower is better)",
        }
    }

    fn value(self, r: &RunResult) -> f64 {
        match self {
            Measure::TimeTo90 => r.time_to_90.unwrap_or(f64::NAN),
            Measure::Ate => r.ate,
            Measure::MapAgreement => r.map_agreement,
            Measure::SealedPassages => r.sealed_passages as f64,
        }
    }
}

/// A paired comparison of strategy `a` against `b`: differences `a − b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Comparison {
    /// The strategy a claim would favour.
    pub a: Strategy,
    /// The one it is compared against.
    pub b: Strategy,
}

impl Comparison {
    /// `a − b` with the strategies' names.
    pub fn name(self) -> String {
        format!("{} − {}", self.a.name(), self.b.name())
    }

    /// The sign of `a − b` the paper's Fig. 5 ordering claims for
    /// `measure`: ALCv2 (any variant) reaches 90 % coverage sooner than
    /// ALCv1 (any period), and any ALC has a lower ATE than no ALC. No
    /// claim otherwise.
    pub fn claim(self, measure: Measure) -> Claim {
        let v2 = |s: Strategy| s.uses_service();
        let v1 = |s: Strategy| matches!(s, Strategy::AlcV1 { .. });
        match measure {
            Measure::TimeTo90 if v2(self.a) && v1(self.b) => Claim::Negative,
            Measure::Ate if self.a != Strategy::NoAlc && self.b == Strategy::NoAlc => Claim::Negative,
            _ => Claim::None,
        }
    }
}

/// The comparisons reported, of the strategies present in `rows`, in
/// this order: `alcv2-distance − no-alc`, `alcv2-neighbor − no-alc`, each
/// ALCv2 variant against each ALCv1 period, `alcv2-rule-distance −
/// alcv2-distance`, each ALCv1 period against no ALC.
pub fn comparisons(rows: &[Row]) -> Vec<Comparison> {
    let present = strategies(rows);
    let has = |s: &Strategy| present.contains(s);
    let v1: Vec<Strategy> = present.iter().copied().filter(|s| matches!(s, Strategy::AlcV1 { .. })).collect();
    let v2: Vec<Strategy> = present.iter().copied().filter(|s| s.uses_service()).collect();
    let mut out = Vec::new();
    for a in [Strategy::AlcV2Distance, Strategy::AlcV2NeighborDOpt] {
        out.push(Comparison { a, b: Strategy::NoAlc });
    }
    for &a in &v2 {
        for &b in &v1 {
            out.push(Comparison { a, b });
        }
    }
    out.push(Comparison { a: Strategy::AlcV2RuleDistance, b: Strategy::AlcV2Distance });
    for &a in &v1 {
        out.push(Comparison { a, b: Strategy::NoAlc });
    }
    out.retain(|c| has(&c.a) && has(&c.b));
    out
}

/// The paired differences of one comparison and measure.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Differences {
    /// `a − b` per pair used, on the measure's scale (for time to 90 %,
    /// a censored run's time is the budget, see [`paired`]).
    pub values: Vec<f64>,
    /// `a − b` as ranked by the Wilcoxon test: as `values`, except that a
    /// pair with exactly one censored run is `±∞` (the censored one
    /// slower).
    pub ranked: Vec<f64>,
    /// Pairs with exactly one run censored (time to 90 % only).
    pub one_censored: usize,
    /// Pairs dropped: both runs censored (time to 90 %), or a non-finite
    /// value.
    pub dropped: usize,
}

impl Differences {
    fn extend(&mut self, other: Differences) {
        self.values.extend(other.values);
        self.ranked.extend(other.ranked);
        self.one_censored += other.one_censored;
        self.dropped += other.dropped;
    }
}

/// The paired differences of `c` on `measure` in `rows` (one world, one
/// map): runs paired by seed.
fn differences(rows: &[Row], map: &str, c: Comparison, measure: Measure) -> Differences {
    let budget = rows.iter().filter(|r| r.map == map).map(|r| r.result.duration).fold(0.0, f64::max);
    let mut d = Differences::default();
    for a in of(rows, map, c.a) {
        let Some(b) = of(rows, map, c.b).find(|b| b.seed == a.seed) else { continue };
        match measure {
            Measure::TimeTo90 => match (a.time_to_90, b.time_to_90) {
                (Some(ta), Some(tb)) => {
                    d.values.push(ta - tb);
                    d.ranked.push(ta - tb);
                }
                (None, Some(tb)) => {
                    d.values.push(budget.max(tb) - tb);
                    d.ranked.push(f64::INFINITY);
                    d.one_censored += 1;
                }
                (Some(ta), None) => {
                    d.values.push(ta - budget.max(ta));
                    d.ranked.push(f64::NEG_INFINITY);
                    d.one_censored += 1;
                }
                (None, None) => d.dropped += 1,
            },
            _ => {
                let x = measure.value(a) - measure.value(b);
                if x.is_finite() {
                    d.values.push(x);
                    d.ranked.push(x);
                } else {
                    d.dropped += 1;
                }
            }
        }
    }
    d
}

/// One line of the paired comparisons.
#[derive(Clone, Debug, PartialEq)]
pub struct Paired {
    /// The world.
    pub world: WorldKey,
    /// The map, or `None` for all pairs of all maps of the world.
    pub map: Option<String>,
    /// What is compared.
    pub comparison: Comparison,
    /// On which measure.
    pub measure: Measure,
    /// The differences.
    pub differences: Differences,
    /// Median of `differences.values` (NaN when none).
    pub median: f64,
    /// Percentile bootstrap 95 % interval of that median
    /// ([`stats::median_ci95`]).
    pub ci: Option<(f64, f64)>,
    /// The Wilcoxon signed-rank test of `differences.ranked`.
    pub wilcoxon: Option<Wilcoxon>,
    /// The claimed sign ([`Comparison::claim`]).
    pub claim: Claim,
    /// What the interval shows against the claim ([`Verdict::of`]).
    pub verdict: Verdict,
}

/// The paired comparisons of `rows`: per world (robot, drift), for each
/// comparison of [`comparisons`] and each [`Measure`], per map and then
/// pooled over the world's maps (all pairs of all maps). A pair is the
/// two strategies' runs with the same world, map and seed; the difference
/// is `a − b`. Reported: the number of pairs, the median paired difference
/// with its percentile bootstrap 95 % interval (10,000 resamples, a fixed
/// seed), the two-sided Wilcoxon signed-rank p-value (zero differences
/// dropped), and a verdict.
///
/// # Censored runs (time to 90 % coverage)
///
/// A run that never reached 90 % coverage is censored. Fixed before any
/// run:
/// * both reached 90 %: the difference of their times;
/// * exactly one is censored: the censored one is the slower. For the
///   Wilcoxon test the difference is `+∞` (a censored) or `−∞` (b
///   censored): its sign is known, its size is not, so it takes the
///   largest rank (tied with the other infinite ones). For the median and
///   its interval the censored run's time is the budget: the longest
///   duration of any run of that world and map (runs that use up their
///   time all end at the budget), at least the other run's time;
/// * both are censored: the pair is dropped, and counted.
///
/// # Verdict
///
/// "holds" when the 95 % interval excludes zero on the side the paper's
/// Fig. 5 ordering claims ([`Comparison::claim`]: ALCv2 reaches 90 %
/// sooner than ALCv1; ALC has a lower ATE than no ALC), "reversed" when it
/// excludes zero on the other side, "no difference shown" when it contains
/// zero. Where no claim is made, "lower" or "higher" says which side of
/// zero the interval excludes. Fewer than [`stats::MIN_PAIRS`] (6) pairs:
/// "too few pairs", whatever the interval.
pub fn paired(rows: &[Row]) -> Vec<Paired> {
    let mut out = Vec::new();
    for world in worlds(rows) {
        let rows = in_world(rows, world);
        let all_maps = maps(&rows);
        for comparison in comparisons(&rows) {
            for measure in Measure::ALL {
                let mut pooled = Differences::default();
                let mut line = |map: Option<String>, differences: Differences| {
                    let median = median(&differences.values);
                    let ci = stats::median_ci95(&differences.values);
                    let wilcoxon = stats::wilcoxon(&differences.ranked);
                    let claim = comparison.claim(measure);
                    let verdict = Verdict::of(differences.values.len(), ci, claim);
                    out.push(Paired { world, map, comparison, measure, differences, median, ci, wilcoxon, claim, verdict });
                };
                for map in &all_maps {
                    let d = differences(&rows, map, comparison, measure);
                    pooled.extend(d.clone());
                    line(Some(map.clone()), d);
                }
                if all_maps.len() > 1 {
                    line(None, pooled);
                }
            }
        }
    }
    out
}

/// A number of a paired comparison: four significant digits at most, as
/// its measure's scale needs.
fn num(v: f64, measure: Measure) -> String {
    if !v.is_finite() {
        return "-".to_string();
    }
    match measure {
        Measure::TimeTo90 => format!("{v:.1}"),
        Measure::Ate | Measure::MapAgreement => format!("{v:.3}"),
        Measure::SealedPassages => format!("{v}"),
    }
}

fn p_value(w: Option<Wilcoxon>) -> String {
    match w {
        None => "-".to_string(),
        Some(w) if w.p < 1e-4 => "< 0.0001".to_string(),
        Some(w) => format!("{:.4}{}", w.p, if w.exact { "" } else { " (normal)" }),
    }
}

/// Per world and measure, a table of the paired comparisons.
fn paired_tables(rows: &[Row]) -> Vec<(String, Table)> {
    let results = paired(rows);
    let mut out = Vec::new();
    for world in worlds(rows) {
        for measure in Measure::ALL {
            let mut table = Table::new(&["comparison", "map", "pairs", "median a − b", "95 % CI", "Wilcoxon p", "verdict", "claim"], "llrrrrll");
            for p in results.iter().filter(|p| p.world == world && p.measure == measure) {
                let d = &p.differences;
                let mut pairs = d.values.len().to_string();
                let mut notes = Vec::new();
                if d.one_censored > 0 {
                    notes.push(format!("{} one censored", d.one_censored));
                }
                if d.dropped > 0 {
                    notes.push(format!("{} dropped", d.dropped));
                }
                if !notes.is_empty() {
                    pairs = format!("{pairs} ({})", notes.join(", "));
                }
                table.rows.push(vec![
                    p.comparison.name(),
                    p.map.clone().unwrap_or_else(|| "all maps".to_string()),
                    pairs,
                    num(p.median, measure),
                    p.ci.map_or_else(|| "-".to_string(), |(lo, hi)| format!("[{}, {}]", num(lo, measure), num(hi, measure))),
                    p_value(p.wilcoxon),
                    p.verdict.words().to_string(),
                    match p.claim {
                        Claim::Negative => "a lower",
                        Claim::Positive => "a higher",
                        Claim::None => "-",
                    }
                    .to_string(),
                ]);
            }
            if !table.rows.is_empty() {
                out.push((format!("{}: {}", world.name(), measure.words()), table));
            }
        }
    }
    out
}

/// What the paired tables' notes say, once.
const PAIRED_NOTE: &str = "Pairs: same world, map and seed; differences a − b. CI: percentile bootstrap of the median \
    (10,000 resamples, fixed seed). Wilcoxon: two-sided signed-rank, exact up to 25 non-zero differences. \
    Time to 90 %: a pair with one censored run counts the censored one as slower (±∞ for the test, the budget for the median); \
    pairs with both censored are dropped. Verdict: \"holds\" when the CI excludes zero on the claimed side; none below 6 pairs.";

/// The paired comparisons ([`paired`]) as markdown, to paste into the
/// docs: per world and measure a heading and a table (comparison, map or
/// "all maps", pairs with the censored and dropped ones, median
/// difference, 95 % interval, Wilcoxon p, verdict, claim), after a note
/// of the rules.
pub fn paired_markdown(rows: &[Row]) -> String {
    let mut out = format!("{PAIRED_NOTE}\n");
    for (heading, table) in paired_tables(rows) {
        let _ = write!(out, "\n#### {heading}\n\n{}", table.markdown());
    }
    out
}

/// The paired comparisons as aligned plain text, for the terminal (as
/// [`paired_markdown`]).
pub fn paired_text(rows: &[Row]) -> String {
    let mut out = format!("{PAIRED_NOTE}\n");
    for (heading, table) in paired_tables(rows) {
        let _ = write!(out, "\n{heading}\n{}", table.text());
    }
    out
}

/// Writes, per world and map:
/// * `<prefix>_time90.svg` and `<prefix>_ate.svg`: box plots per strategy
///   of the time to 90 % coverage (of the runs that reached it; the
///   label says how many did not) and of the ATE;
/// * `<prefix>_paired_time90.svg` and `<prefix>_paired_ate.svg`: box plots
///   of the paired differences ([`paired`]; censored runs at the budget),
///   one box per comparison, with a zero line;
/// * `<prefix>_<strategy>_seed<seed>_map.svg`: the final grid of the first
///   seed's run with its trajectories, as Fig. 3 ([`map_picture`]), for
///   every strategy.
///
/// `<prefix>` is the map's name, followed by `_<robot>-<drift>`
/// ([`WorldKey::slug`]) when `rows` hold more than one world. `truths`
/// gives each map's true grid by name; a map of `rows` without one is an
/// `InvalidInput` error. Returns the files written.
pub fn write_plots(rows: &[Row], truths: &[(&str, &OccupancyGrid)], dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut write = |name: String, svg: String| -> std::io::Result<()> {
        let path = dir.join(name);
        std::fs::write(&path, svg)?;
        written.push(path);
        Ok(())
    };
    let all_worlds = worlds(rows);
    for &world in &all_worlds {
        let rows = in_world(rows, world);
        let comparisons = comparisons(&rows);
        for map in maps(&rows) {
            let Some(&(_, truth)) = truths.iter().find(|(name, _)| *name == map) else {
                return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("no true map for {map}")));
            };
            let (prefix, title) = if all_worlds.len() > 1 { (format!("{map}_{}", world.slug()), format!("{map} ({})", world.name())) } else { (map.clone(), map.clone()) };
            let strategies = strategies(&rows);
            let times: Vec<(String, Vec<f64>)> = strategies
                .iter()
                .map(|&s| {
                    let runs: Vec<&RunResult> = of(&rows, &map, s).collect();
                    let t: Vec<f64> = runs.iter().filter_map(|r| r.time_to_90).collect();
                    let censored = runs.len() - t.len();
                    (if censored > 0 { format!("{} ({censored} censored)", s.name()) } else { s.name() }, t)
                })
                .collect();
            let ate: Vec<(String, Vec<f64>)> = strategies.iter().map(|&s| (s.name(), of(&rows, &map, s).map(|r| r.ate).collect())).collect();
            for (name, what, label, data) in [
                ("time90", "time to 90 % coverage", "time to 90 % of the reachable area, s", &times),
                ("ate", "absolute trajectory error", "ATE (RMSE of keyframe positions), m", &ate),
            ] {
                let s: Vec<Series> = data.iter().map(|(l, v)| Series { label: l, values: v }).collect();
                write(format!("{prefix}_{name}.svg"), plots::box_plot_svg(&format!("{title}: {what}"), label, &s))?;
            }
            for (name, measure, what, label) in [
                ("paired_time90", Measure::TimeTo90, "paired differences of the time to 90 % coverage", "a − b, s (below 0: a sooner)"),
                ("paired_ate", Measure::Ate, "paired differences of the ATE", "a − b, m (below 0: a lower)"),
            ] {
                let data: Vec<(String, Vec<f64>)> =
                    comparisons.iter().map(|&c| (c.name(), differences(&rows, &map, c, measure).values)).collect();
                let s: Vec<Series> = data.iter().map(|(l, v)| Series { label: l, values: v }).collect();
                write(format!("{prefix}_{name}.svg"), plots::difference_box_plot_svg(&format!("{title}: {what}"), label, &s))?;
            }
            for &strategy in &strategies {
                let Some(run) = of(&rows, &map, strategy).min_by_key(|r| r.seed) else { continue };
                write(format!("{prefix}_{}_seed{}_map.svg", strategy.name(), run.seed), map_picture(&map, run, truth))?;
            }
        }
    }
    Ok(written)
}

/// Colour of the sealed-passage markers: a magenta apart from the tracks'
/// blue and red and the triggers' orange.
const SEALED_COLOUR: &str = "#d4007f";

/// The final grid of `run` with the walls of `truth` (the run's true map)
/// and the true trajectory brought into the estimate's frame (by the
/// inverse of `run.to_truth`), the estimated trajectory, where active loop
/// closures began and the sealed passages (`run.sealed_points`). A drifted
/// map shows doubled walls against the true ones.
pub fn map_picture(map: &str, run: &RunResult, truth: &OccupancyGrid) -> String {
    let from_truth = run.to_truth.inverse();
    let truth_in_estimate: Vec<_> = run.true_path.iter().map(|p| from_truth * p).collect();
    let tracks = [
        Track { label: "estimated trajectory", points: &run.estimated_path, colour: "#1f77b4", dashed: false },
        Track { label: "true trajectory (aligned)", points: &truth_in_estimate, colour: "#d62728", dashed: true },
    ];
    // Only the markers the run has, so the legend lists only what is drawn.
    let markers: Vec<Marker> = [
        Marker { label: "active loop closure started", points: &run.trigger_points, colour: "#ff7f0e", shape: None },
        Marker { label: "sealed passage", points: &run.sealed_points, colour: SEALED_COLOUR, shape: Some(Shape::CrossedRing) },
    ]
    .into_iter()
    .filter(|m| !m.points.is_empty())
    .collect();
    let overlay = WallOverlay { label: "true walls (aligned)", grid: truth, to_map: from_truth, colour: "" };
    let title = format!(
        "{map}, {}, seed {}: ATE {:.2} m, {} sealed passage{}, {:.0} m² in {:.0} s",
        run.strategy.name(),
        run.seed,
        run.ate,
        run.sealed_passages,
        if run.sealed_passages == 1 { "" } else { "s" },
        run.explored_area,
        run.duration
    );
    let grid = crop_to_known(&run.final_grid, &run.estimated_path, PICTURE_MARGIN);
    plots::map_svg(&title, &grid, Some(&overlay), &tracks, &markers, 1000)
}

/// Metres of unknown kept around what a map picture shows.
const PICTURE_MARGIN: f64 = 1.0;

/// The part of `grid` that holds its known cells and `path`, with `margin`
/// metres around them (as far as the grid reaches): the robot's grid
/// reaches well beyond the map to leave drift room, and that border of
/// unknown would only shrink the picture.
fn crop_to_known(grid: &OccupancyGrid, path: &[Point2], margin: f64) -> OccupancyGrid {
    let (mut i0, mut j0, mut i1, mut j1) = (usize::MAX, usize::MAX, 0, 0);
    let mut take = |i: usize, j: usize| {
        i0 = i0.min(i);
        j0 = j0.min(j);
        i1 = i1.max(i);
        j1 = j1.max(j);
    };
    for (c, &v) in grid.cells.iter().enumerate() {
        if v != alc_core::grid::UNKNOWN {
            take(c % grid.width, c / grid.width);
        }
    }
    for p in path {
        let (gx, gy) = grid.to_grid(*p);
        if gx >= 0.0 && gy >= 0.0 && (gx as usize) < grid.width && (gy as usize) < grid.height {
            take(gx as usize, gy as usize);
        }
    }
    if i0 > i1 {
        return grid.clone();
    }
    let m = (margin / grid.resolution).ceil() as usize;
    let (i0, j0) = (i0.saturating_sub(m), j0.saturating_sub(m));
    let (i1, j1) = ((i1 + m).min(grid.width - 1), (j1 + m).min(grid.height - 1));
    let (width, height) = (i1 - i0 + 1, j1 - j0 + 1);
    let origin = grid.to_world(i0 as f64, j0 as f64);
    let mut cells = Vec::with_capacity(width * height);
    for j in j0..=j1 {
        cells.extend_from_slice(&grid.cells[j * grid.width + i0..=j * grid.width + i1]);
    }
    OccupancyGrid { resolution: grid.resolution, origin_x: origin.x, origin_y: origin.y, origin_yaw: grid.origin_yaw, width, height, cells }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn the_attempt_log_is_the_documented_json_lines() {
        use alc_core::calibration::Attempt;
        let log = attempt_log(&[Attempt { members: vec![(0.5, 12.25), (1.0, 3.0)], closed: true }, Attempt { members: vec![(0.0, 1e-7)], closed: false }]);
        assert_eq!(
            log,
            "{\"members\": [{\"view_score\": 0.5, \"l_minus\": 12.25}, {\"view_score\": 1.0, \"l_minus\": 3.0}], \"closed\": true}\n\
             {\"members\": [{\"view_score\": 0.0, \"l_minus\": 1e-7}], \"closed\": false}\n"
        );
    }

    #[test]
    fn map_pictures_are_cropped_to_what_is_known_and_the_path() {
        // 10 × 8 cells of 0.5 m, known cells at (3, 2) and (5, 4), a path
        // point in cell (8, 1); a margin of 1 m is 2 cells: columns 1..=9,
        // rows 0..=6 (the grid has 8 rows, the margin reaches row -1 and 6).
        let mut grid = OccupancyGrid { resolution: 0.5, origin_x: 10.0, origin_y: 20.0, origin_yaw: 0.0, width: 10, height: 8, cells: vec![alc_core::grid::UNKNOWN; 80] };
        grid.cells[2 * 10 + 3] = 0;
        grid.cells[4 * 10 + 5] = 100;
        let path = [Point2::new(14.25, 20.75)];
        let crop = crop_to_known(&grid, &path, 1.0);
        assert_eq!((crop.width, crop.height), (9, 7));
        assert_eq!((crop.origin_x, crop.origin_y), (10.5, 20.0));
        assert_eq!(crop.cells[2 * 9 + 2], 0);
        assert_eq!(crop.cells[4 * 9 + 4], 100);
        assert_eq!(crop.cells.iter().filter(|&&c| c != alc_core::grid::UNKNOWN).count(), 2);
        // The same world point is the same cell in both.
        let p = grid.cell_centre(4 * 10 + 5);
        let (gx, gy) = crop.to_grid(p);
        assert_eq!((gx.floor(), gy.floor()), (4.0, 4.0));
        // Nothing known: the grid as it is.
        let empty = OccupancyGrid { cells: vec![alc_core::grid::UNKNOWN; 80], ..grid.clone() };
        let same = crop_to_known(&empty, &[], 1.0);
        assert_eq!((same.width, same.height, same.origin_x, same.origin_y), (10, 8, 10.0, 20.0));
    }
    use crate::explore::Strategy;
    use crate::robot::RobotKind;

    #[test]
    fn median_is_the_stats_one() {
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median_censored(&[Some(1.0), None, Some(3.0)]), Some(3.0));
        assert_eq!(median_censored(&[Some(1.0), None]), None);
        assert_eq!(median_censored(&[Some(1.0), Some(2.0), None, Some(4.0)]), Some(3.0));
        assert_eq!(median_censored(&[]), None);
    }

    /// A run with every measure set, the values chosen to show each one's rounding.
    pub(crate) fn sample(finished: bool) -> Row {
        let grid = OccupancyGrid { resolution: 0.05, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 0, height: 0, cells: Vec::new() };
        Row {
            map: "depot".to_string(),
            robot: RobotKind::Visual,
            drift: 0.006,
            result: RunResult {
                strategy: Strategy::AlcV2Distance,
                seed: 7,
                explored_area: 1234.5678,
                coverage: 0.91234,
                reachable_area: 1300.25,
                time_to_90: None,
                duration: 321.25,
                finished,
                ate: 0.123456,
                map_agreement: 0.987654,
                sealed_passages: 2,
                sealed_points: Vec::new(),
                triggers: 3,
                time_at_cap: 12.5,
                refused_at_cap: 2,
                going_back_seconds: 12.5,
                loop_closures: 11,
                distance: 456.789,
                service_latencies: vec![0.0125, 0.25, 0.00375],
                traffic: Vec::new(),
                answers: Vec::new(),
                attempts: Vec::new(),
                attempt_records: Vec::new(),
                learned: None,
                keyframes: 42,
                estimated_path: Vec::new(),
                true_path: Vec::new(),
                trigger_points: Vec::new(),
                final_grid: grid,
                to_truth: nalgebra::Isometry2::identity(),
            },
        }
    }

    #[test]
    fn map_picture_marks_sealed_passages_and_the_true_walls() {
        use alc_core::Point2;
        // A 10 × 4 true map at 0.5 m: a free corridor (rows 1 and 2)
        // between walls; the estimate is the same grid, the truth 1 m to
        // the right of it (to_truth moves the estimate by +1 m in x).
        let mut cells = vec![100; 40];
        cells[10..30].fill(0);
        let truth = OccupancyGrid { resolution: 0.5, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 10, height: 4, cells };
        let mut row = sample(true);
        let r = &mut row.result;
        r.final_grid = truth.clone();
        r.to_truth = nalgebra::Isometry2::translation(1.0, 0.0);
        r.estimated_path = vec![Point2::new(0.5, 1.0), Point2::new(4.5, 1.0)];
        r.true_path = r.estimated_path.iter().map(|p| Point2::new(p.x + 1.0, p.y)).collect();
        r.sealed_points = vec![Point2::new(2.25, 1.0), Point2::new(3.75, 1.25)];
        let svg = map_picture("depot", &row.result, &truth);
        let d = roxmltree::Document::parse(&svg).unwrap();
        let by_id = |id: &str| d.descendants().find(|n| n.attribute("id") == Some(id)).unwrap();
        let legend = by_id("legend");
        for label in ["true walls (aligned)", "sealed passage", "estimated trajectory", "true trajectory (aligned)"] {
            assert!(legend.descendants().any(|n| n.text() == Some(label)), "{label} not in the legend");
        }
        // The run started no active loop closure: the legend does not list
        // the marker.
        assert!(!legend.descendants().any(|n| n.text() == Some("active loop closure started")));
        let sealed = by_id("markers").children().find(|n| n.attribute("data-label") == Some("sealed passage")).unwrap();
        let rings = sealed.descendants().filter(|n| n.attribute("class") == Some("crossed-ring")).count();
        assert_eq!(rings, 2);
        // The true walls are drawn 1 m to the left of the estimate's.
        let matrix = |n: roxmltree::Node| -> Vec<f64> {
            let t = n.attribute("transform").unwrap();
            t.trim_start_matches("matrix(").trim_end_matches(')').split_whitespace().map(|x| x.parse().unwrap()).collect()
        };
        let own = matrix(by_id("map"));
        let overlay = matrix(by_id("overlay").children().find(|n| n.has_tag_name("g")).unwrap());
        let px_per_m = own[0] / 0.5;
        assert!((overlay[4] - (own[4] - px_per_m)).abs() < 1e-9 && (overlay[5] - own[5]).abs() < 1e-9, "{own:?} {overlay:?}");
        assert_eq!(&overlay[..4], &own[..4]);
        assert!(svg.contains("<title>depot, alcv2-distance, seed 7: ATE 0.12 m, 2 sealed passages"));
    }

    #[test]
    fn csv_and_words_give_each_run_exactly() {
        let rows = [sample(true), sample(false)];
        assert_eq!(
            csv(&rows),
            "map,robot,drift,strategy,seed,explored_area_m2,coverage,reachable_area_m2,time_to_90_s,duration_s,finished,\
             explored_per_duration_m2_per_min,ate_m,map_agreement,sealed_passages,triggers,going_back_s,time_at_cap_s,refused_at_cap,loop_closures,\
             distance_m,keyframes,service_calls,service_seconds\n\
             depot,visual,0.006,alcv2-distance,7,1234.568,0.9123,1300.25,,321.2,true,230.5808,0.1235,0.9877,2,3,12.5,12.5,2,11,456.79,42,3,0.2662\n\
             depot,visual,0.006,alcv2-distance,7,1234.568,0.9123,1300.25,,321.2,false,230.5808,0.1235,0.9877,2,3,12.5,12.5,2,11,456.79,42,3,0.2662\n"
        );
        let mut reached = sample(true);
        reached.result.time_to_90 = Some(200.04);
        assert!(reached.line(LineStyle::Csv).contains(",1300.25,200.0,321.2,"));
        assert!(reached.line(LineStyle::Words).contains("coverage 91.2 % of 1300 m², 90 % at 200 s;"));
        let words = |end: &str| {
            format!(
                "depot alcv2-distance seed 7: explored 1235 m² in 321 s ({end}); coverage 91.2 % of 1300 m², 90 % never (censored); \
                 ATE 0.123 m; map agreement 0.988; sealed passages 2; 3 active loop closures (12 s at the cap, 2 refused), \
                 11 loop closures; 457 m driven; 42 keyframes; service 3 calls, 0.27 s"
            )
        };
        assert_eq!(rows[0].line(LineStyle::Words), words("no frontier left"));
        assert_eq!(rows[1].line(LineStyle::Words), words("time budget over"));
    }

    #[test]
    fn the_floors_count_what_they_say() {
        // `t90` 0 for a censored run.
        let run = |map: &str, strategy: Strategy, seed: u64, coverage: f64, ate: f64, t90: f64| {
            let mut row = sample(true);
            row.map = map.to_string();
            let r = &mut row.result;
            (r.strategy, r.seed, r.coverage, r.ate) = (strategy, seed, coverage, ate);
            r.duration = 600.0;
            r.time_to_90 = (t90 > 0.0).then_some(t90);
            row
        };
        let rows = [
            // a: no ALC drifts (0.5 m), ALCv2-neighbor is better; v2-distance sooner than v1.
            run("a", Strategy::NoAlc, 1, 0.95, 0.5, 300.0),
            run("a", Strategy::ALCV1, 1, 0.95, 0.2, 400.0),
            run("a", Strategy::AlcV2Distance, 1, 0.95, 0.6, 350.0),
            run("a", Strategy::AlcV2NeighborDOpt, 1, 0.85, 0.1, 0.0),
            // b: no ALC does not drift; v2-distance censored, v1 not.
            run("b", Strategy::NoAlc, 1, 0.99, 0.1, 300.0),
            run("b", Strategy::ALCV1, 1, 0.99, 0.1, 400.0),
            run("b", Strategy::AlcV2Distance, 1, 0.99, 0.1, 0.0),
            run("b", Strategy::AlcV2NeighborDOpt, 1, 0.99, 0.1, 500.0),
        ];
        let text = floors(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "coverage >= 90 %: 7 of 8 runs; below: a alcv2-neighbor seed 1 (85.0%)");
        assert_eq!(lines[1], "ALCv2 median ATE below no ALC's where no ALC's exceeds 0.3 m: 1 of 1 maps (best ALCv2 vs no ALC: a (0.100 vs 0.500))");
        assert_eq!(lines[2], "ALCv2-distance median time to 90 % coverage <= ALCv1's (censored as never): 1 of 2 maps");
        let all: Vec<&RunResult> = rows.iter().map(|r| &r.result).collect();
        assert_eq!(worst(&all).map(|r| (r.strategy, r.coverage)), Some((Strategy::AlcV2NeighborDOpt, 0.85)));
        // The summary has a header, a line per map and strategy, one per
        // strategy over all maps, and the floors.
        let summary = summary(&rows);
        let world = "visual, drift 0.006 rad/√m  ";
        assert!(summary.lines().next().unwrap().starts_with("world"));
        assert_eq!(summary.lines().filter(|l| l.starts_with(&format!("{world}a "))).count(), 4);
        assert_eq!(summary.lines().filter(|l| l.starts_with(&format!("{world}b "))).count(), 4);
        assert_eq!(summary.lines().filter(|l| l.starts_with(&format!("{world}all 2 maps"))).count(), 4);
        assert!(summary.ends_with(&text));
    }

    /// A run of `strategy` with `seed` on `map`: time to 90 % `t90` (0:
    /// censored), ATE, duration 400 s.
    fn timed(map: &str, strategy: Strategy, seed: u64, t90: f64, ate: f64) -> Row {
        let mut row = sample(true);
        row.map = map.to_string();
        let r = &mut row.result;
        (r.strategy, r.seed, r.ate, r.duration) = (strategy, seed, ate, 400.0);
        r.time_to_90 = (t90 > 0.0).then_some(t90);
        (r.time_at_cap, r.refused_at_cap) = (0.0, 0);
        row
    }

    #[test]
    fn the_summary_reports_censored_runs_and_runs_at_the_cap() {
        let mut rows = Vec::new();
        // no-alc: 1 of 4 censored, median of 100, 200, 300; two at the cap.
        for (seed, t90, cap) in [(1, 100.0, 0.0), (2, 200.0, 5.0), (3, 0.0, 10.0), (4, 300.0, 0.0)] {
            let mut row = timed("m", Strategy::NoAlc, seed, t90, 0.2);
            row.result.time_at_cap = cap;
            row.result.sealed_passages = seed as usize % 2;
            rows.push(row);
        }
        // alcv1: 3 of 4 censored.
        for (seed, t90) in [(1, 100.0), (2, 0.0), (3, 0.0), (4, 0.0)] {
            rows.push(timed("m", Strategy::ALCV1, seed, t90, 0.2));
        }
        let md = summary_markdown(&rows);
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines.len(), 4, "{md}");
        assert!(lines[0].starts_with("| world | map | strategy | runs | coverage % (min) | time to 90 % s |"));
        assert!(lines[1].starts_with("|---|---|---|---:|"));
        let cells = |l: &str| l.trim_matches('|').split(" | ").map(str::trim).map(String::from).collect::<Vec<_>>();
        let none = cells(lines[2]);
        assert_eq!(&none[..6], ["visual, drift 0.006 rad/√m", "m", "no-alc", "4", "91.2 (91.2)", "200 (1 censored)"]);
        // Sealed passages 1, 0, 1, 0: median 0.5 of 2; at the cap 0, 5, 10, 0.
        assert_eq!(&none[8..12], ["0.5 / 2", "3", "12.5", "2.5 (2 at cap)"]);
        let v1 = cells(lines[3]);
        assert_eq!((v1[2].as_str(), v1[5].as_str(), v1[11].as_str()), ("alcv1", "censored (3 of 4)", "0.0"));
        // The text table has the same cells, aligned.
        let text = summary(&rows);
        assert!(text.contains("200 (1 censored)") && text.contains("censored (3 of 4)") && text.contains("2.5 (2 at cap)"));
        assert!(!text.contains("speed"));
    }

    /// Two maps, 8 seeds each: ALCv2-distance 50 s sooner than ALCv1 but
    /// on seed 7 (both censored) and 8 (ALCv1 censored); ALCv2's ATE 0.1 m,
    /// no ALC's 0.5 m + 0.01 m × seed, ALCv1's 0.8 m.
    fn paired_rows() -> Vec<Row> {
        let mut rows = Vec::new();
        for map in ["m", "n"] {
            for seed in 1..=8u64 {
                let s = seed as f64;
                let (v2, v1) = match seed {
                    7 => (0.0, 0.0),
                    8 => (100.0 + s, 0.0),
                    _ => (100.0 + s, 150.0 + s),
                };
                rows.push(timed(map, Strategy::NoAlc, seed, 90.0 + s, 0.5 + 0.01 * s));
                rows.push(timed(map, Strategy::ALCV1, seed, v1, 0.8));
                rows.push(timed(map, Strategy::AlcV2Distance, seed, v2, 0.1));
            }
        }
        rows
    }

    #[test]
    fn paired_comparisons_follow_the_censoring_rule() {
        let rows = paired_rows();
        let cs = comparisons(&rows);
        let names: Vec<String> = cs.iter().map(|c| c.name()).collect();
        assert_eq!(names, ["alcv2-distance − no-alc", "alcv2-distance − alcv1", "alcv1 − no-alc"]);
        let all = paired(&rows);
        // 3 comparisons × 4 measures × (2 maps + pooled).
        assert_eq!(all.len(), 36);
        let find = |c: &str, m: Measure, map: Option<&str>| {
            all.iter().find(|p| p.comparison.name() == c && p.measure == m && p.map.as_deref() == map).unwrap()
        };
        let t = find("alcv2-distance − alcv1", Measure::TimeTo90, Some("m"));
        // Seeds 1–6: −50 s; seed 7 dropped; seed 8: 108 − 400 (the budget)
        // for the median, −∞ for the test.
        assert_eq!(t.differences.values, [-50.0, -50.0, -50.0, -50.0, -50.0, -50.0, -292.0]);
        assert_eq!(t.differences.ranked[6], f64::NEG_INFINITY);
        assert_eq!((t.differences.one_censored, t.differences.dropped), (1, 1));
        assert_eq!(t.median, -50.0);
        assert_eq!(t.ci, Some((-50.0, -50.0)));
        // All 7 negative: W+ = 0, reached by 1 of 128 sign patterns, p = 2/128.
        let w = t.wilcoxon.unwrap();
        assert_eq!((w.n, w.w_plus, w.w_minus), (7, 0.0, 28.0));
        assert!((w.p - 2.0 / 128.0).abs() < 1e-15);
        assert_eq!((t.claim, t.verdict), (Claim::Negative, Verdict::Holds));
        // Pooled over both maps: 14 pairs, 2 dropped.
        let pooled = find("alcv2-distance − alcv1", Measure::TimeTo90, None);
        assert_eq!((pooled.differences.values.len(), pooled.differences.dropped), (14, 2));
        assert!(pooled.wilcoxon.unwrap().p < 0.001);
        // No claim on time against no ALC: ALCv2 is slower (+10 s).
        let slower = find("alcv2-distance − no-alc", Measure::TimeTo90, Some("n"));
        assert_eq!((slower.claim, slower.verdict), (Claim::None, Verdict::Positive));
        assert_eq!((slower.differences.one_censored, slower.differences.dropped), (1, 0));
        // ATE: ALCv2 below no ALC (holds), ALCv1 above it (reversed).
        let ate = find("alcv2-distance − no-alc", Measure::Ate, None);
        assert_eq!((ate.claim, ate.verdict, ate.differences.values.len()), (Claim::Negative, Verdict::Holds, 16));
        assert!((ate.median - (-0.445)).abs() < 1e-12, "{}", ate.median);
        let v1 = find("alcv1 − no-alc", Measure::Ate, Some("m"));
        assert_eq!(v1.verdict, Verdict::Reversed);
        // Equal sealed passages everywhere: no difference shown, no test.
        let sealed = find("alcv1 − no-alc", Measure::SealedPassages, Some("m"));
        assert_eq!((sealed.verdict, sealed.wilcoxon), (Verdict::NoDifference, None));
    }

    #[test]
    fn paired_tables_in_markdown_and_text() {
        let rows = paired_rows();
        let md = paired_markdown(&rows);
        assert!(md.starts_with("Pairs: same world, map and seed"));
        assert!(md.contains("\n#### visual, drift 0.006 rad/√m: time to 90 % coverage, s (lower is better)\n\n| comparison | map | pairs |"));
        assert!(md.contains("| alcv2-distance − alcv1 | m | 7 (1 one censored, 1 dropped) | -50.0 | [-50.0, -50.0] | 0.0156 | holds | a lower |"), "{md}");
        assert!(md.contains("| alcv2-distance − alcv1 | all maps | 14 (2 one censored, 2 dropped) |"));
        assert_eq!(md.matches("\n#### ").count(), 4);
        let text = paired_text(&rows);
        let line = text.lines().find(|l| l.starts_with("alcv2-distance − alcv1   m ")).unwrap();
        let words: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(&words[4..], ["7", "(1", "one", "censored,", "1", "dropped)", "-50.0", "[-50.0,", "-50.0]", "0.0156", "holds", "a", "lower"]);
        // The same numbers twice (the bootstrap is seeded).
        assert_eq!(paired_markdown(&rows), md);
        // One strategy: nothing to compare.
        let one: Vec<Row> = rows.iter().filter(|r| r.result.strategy == Strategy::NoAlc).cloned().collect();
        assert_eq!(paired(&one), []);
    }

    #[test]
    fn plots_per_map_and_of_the_paired_differences() {
        let rows = paired_rows();
        let grid = OccupancyGrid { resolution: 0.5, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 4, height: 4, cells: vec![0; 16] };
        let dir = std::env::temp_dir().join(format!("alc-sim-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let written = write_plots(&rows, &[("m", &grid), ("n", &grid)], &dir).unwrap();
        let names: Vec<String> = written.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
        for f in ["m_time90.svg", "m_ate.svg", "m_paired_time90.svg", "m_paired_ate.svg", "n_paired_ate.svg", "m_alcv1_seed1_map.svg"] {
            assert!(names.iter().any(|n| n == f), "{f} not in {names:?}");
        }
        let svg = std::fs::read_to_string(dir.join("m_paired_time90.svg")).unwrap();
        let d = roxmltree::Document::parse(&svg).unwrap();
        assert!(d.descendants().any(|n| n.attribute("id") == Some("zero-line")));
        let boxes: Vec<_> = d.descendants().filter(|n| n.attribute("class") == Some("box")).collect();
        let labels: Vec<&str> = boxes.iter().map(|n| n.attribute("data-label").unwrap()).collect();
        assert_eq!(labels, ["alcv2-distance − no-alc", "alcv2-distance − alcv1", "alcv1 − no-alc"]);
        assert_eq!(boxes[1].attribute("data-n"), Some("7"));
        assert_eq!(boxes[1].attribute("data-median"), Some("-50"));
        let times = std::fs::read_to_string(dir.join("m_time90.svg")).unwrap();
        assert!(times.contains(r#"data-label="alcv1 (2 censored)""#));
        // Two worlds: the world in the names.
        let mut laser = rows.clone();
        for r in &mut laser {
            r.robot = RobotKind::Laser;
        }
        laser.extend(rows);
        let written = write_plots(&laser, &[("m", &grid), ("n", &grid)], &dir).unwrap();
        assert!(written.iter().any(|p| p.ends_with("m_laser-0.006_paired_ate.svg")));
        assert!(written.iter().any(|p| p.ends_with("n_visual-0.006_time90.svg")));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Writes the experiment's figures for made-up runs of every strategy
    /// to the temp directory (run with `--ignored` and look at them;
    /// `rsvg-convert` makes PNGs).
    #[test]
    #[ignore]
    fn write_example_figures() {
        let mut rows = Vec::new();
        for (k, strategy) in Strategy::ALL.into_iter().chain([Strategy::AlcV1 { period_s: 30 }, Strategy::AlcV1 { period_s: 120 }]).enumerate() {
            for seed in 1..=20u64 {
                let wobble = ((seed as f64 * 0.618 + k as f64 * 0.37) % 1.0 - 0.5) * 2.0;
                let t90 = if seed % (7 + k as u64) == 0 { 0.0 } else { 600.0 + 40.0 * k as f64 + 60.0 * wobble };
                let ate = if strategy == Strategy::NoAlc { 0.9 + 0.4 * wobble } else { 0.3 + 0.16 * wobble.abs() };
                rows.push(timed("depot", strategy, seed, t90, ate));
            }
        }
        for r in &mut rows {
            r.result.duration = 1500.0;
        }
        let grid = OccupancyGrid { resolution: 0.5, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 4, height: 4, cells: vec![0; 16] };
        let dir = std::env::temp_dir().join("alc-sim-example-figures");
        std::fs::create_dir_all(&dir).unwrap();
        write_plots(&rows, &[("depot", &grid)], &dir).unwrap();
        std::fs::write(dir.join("paired.md"), paired_markdown(&rows)).unwrap();
        std::fs::write(dir.join("summary.md"), summary_markdown(&rows)).unwrap();
        std::fs::write(dir.join("paired.txt"), paired_text(&rows)).unwrap();
        std::fs::write(dir.join("summary.txt"), summary(&rows)).unwrap();
    }
}
