//! The Fig. 5 experiment: every strategy for N seeds on each map, with the
//! service in the loop; a CSV of every run, SVG plots (box plots of
//! exploration speed and ATE per strategy, and the final map of one run with
//! its trajectories, as Fig. 3), and a summary table.

use super::explore::{Planner, RunResult, SimConfig, SimError, Simulation, Strategy};
use super::plots::{self, Marker, Series, Shape, Track, WallOverlay};
use super::robot::RobotKind;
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
            loop_closures,
            distance,
            keyframes,
            ..
        } = r;
        let (map, strategy, speed, service_calls, service_seconds) = (&self.map, r.strategy.name(), r.speed(), r.service_latencies.len(), r.service_seconds());
        match style {
            LineStyle::Csv => {
                let t90 = r.time_to_90.map_or_else(String::new, |t| format!("{t:.1}"));
                format!(
                "{map},{strategy},{seed},{explored_area:.3},{coverage:.4},{reachable_area:.2},{t90},{duration:.1},{finished},{speed:.4},{ate:.4},{map_agreement:.4},\
                 {sealed_passages},{triggers},{going_back_seconds:.1},{loop_closures},{distance:.2},{keyframes},{service_calls},{service_seconds:.4}"
                )
            }
            LineStyle::Words => {
                let coverage_pct = coverage * 100.0;
                let end = if *finished { "no frontier left" } else { "time budget over" };
                format!(
                    "{map} {strategy} seed {seed}: explored {explored_area:.0} m² in {duration:.0} s ({end}) = {speed:.2} m²/min; \
                     coverage {coverage_pct:.1} % of {reachable_area:.0} m²; \
                     ATE {ate:.3} m; map agreement {map_agreement:.3}; sealed passages {sealed_passages}; \
                     {triggers} active loop closures, {loop_closures} loop closures; {distance:.0} m driven; \
                     {keyframes} keyframes; service {service_calls} calls, {service_seconds:.2} s"
                )
            }
        }
    }
}

/// The CSV header and one line per row ([`Row::line`]).
pub fn csv(rows: &[Row]) -> String {
    let mut out = String::from(
        "map,strategy,seed,explored_area_m2,coverage,reachable_area_m2,time_to_90_s,duration_s,finished,speed_m2_per_min,ate_m,map_agreement,sealed_passages,\
         triggers,going_back_s,loop_closures,distance_m,keyframes,service_calls,service_seconds\n",
    );
    for row in rows {
        out.push_str(&row.line(LineStyle::Csv));
        out.push('\n');
    }
    out
}

/// The median of `v` (NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 { s[n / 2] } else { (s[n / 2 - 1] + s[n / 2]) / 2.0 }
}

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

/// The worst run of `runs`: the lowest coverage, ties to the largest ATE.
pub fn worst<'a>(runs: &[&'a RunResult]) -> Option<&'a RunResult> {
    runs.iter().copied().min_by(|a, b| a.coverage.total_cmp(&b.coverage).then(b.ate.total_cmp(&a.ate)))
}

fn worst_words(r: &RunResult) -> String {
    format!("seed {} {:.1}% ATE {} trig {}", r.seed, r.coverage * 100.0, fmt3(r.ate), r.triggers)
}

fn fmt3(v: f64) -> String {
    if v.is_finite() { format!("{v:.3}") } else { "-".to_string() }
}

/// Per map and strategy: runs, coverage (median and lowest, percent of the
/// reachable free area), median exploration speed, ATE (median and
/// largest), median map agreement, sealed passages (total and runs with
/// any), triggers (median and largest), median service time per call, and
/// the worst run ([`worst`]). Then one line per strategy over every map,
/// and the floors checked on these runs.
pub fn summary(rows: &[Row]) -> String {
    let mut out = String::new();
    let header = |out: &mut String, first: &str| {
        let _ = writeln!(
            out,
            "{:<18} {:<15} {:>4} {:>13} {:>7} {:>7} {:>15} {:>6} {:>10} {:>9} {:>8} {:>30}",
            first, "strategy", "runs", "coverage %", "speed", "cov spd", "ATE m (max)", "agr.", "sealed", "triggers", "serv ms", "worst run"
        );
    };
    header(&mut out, "map");
    let line = |out: &mut String, first: &str, strategy: Strategy, runs: &[&RunResult]| {
        let m = |f: &dyn Fn(&RunResult) -> f64| median(&runs.iter().map(|r| f(r)).collect::<Vec<_>>());
        let max = |f: &dyn Fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).fold(f64::NEG_INFINITY, f64::max);
        let min = |f: &dyn Fn(&RunResult) -> f64| runs.iter().map(|r| f(r)).fold(f64::INFINITY, f64::min);
        let sealed_total: usize = runs.iter().map(|r| r.sealed_passages).sum();
        let sealed_runs = runs.iter().filter(|r| r.sealed_passages > 0).count();
        let latencies: Vec<f64> = runs.iter().flat_map(|r| r.service_latencies.iter().copied()).collect();
        let service = if latencies.is_empty() { "-".to_string() } else { format!("{:.1}", median(&latencies) * 1e3) };
        let _ = writeln!(
            out,
            "{:<18} {:<15} {:>4} {:>13} {:>7.2} {:>7.2} {:>15} {:>6.3} {:>10} {:>9} {:>8} {:>30}",
            first,
            strategy.name(),
            runs.len(),
            format!("{:.1} ({:.1})", m(&|r| r.coverage) * 100.0, min(&|r| r.coverage) * 100.0),
            m(&|r| r.speed()),
            m(&|r| r.coverage_speed()),
            format!("{} ({})", fmt3(m(&|r| r.ate)), fmt3(max(&|r| r.ate))),
            m(&|r| r.map_agreement),
            format!("{sealed_total} ({sealed_runs})"),
            format!("{} ({})", m(&|r| r.triggers as f64), max(&|r| r.triggers as f64)),
            service,
            worst(runs).map_or_else(String::new, worst_words),
        );
    };
    let all_maps = maps(rows);
    for map in &all_maps {
        for strategy in strategies(rows) {
            let runs: Vec<&RunResult> = of(rows, map, strategy).collect();
            if !runs.is_empty() {
                line(&mut out, map, strategy, &runs);
            }
        }
    }
    let _ = writeln!(out);
    header(&mut out, "all maps");
    for strategy in strategies(rows) {
        let runs: Vec<&RunResult> = rows.iter().filter(|r| r.result.strategy == strategy).map(|r| &r.result).collect();
        line(&mut out, &format!("{} maps", all_maps.len()), strategy, &runs);
    }
    let _ = writeln!(out);
    out.push_str(&floors(rows));
    out
}

/// The floors of the experiment, checked on `rows`: every run covers at
/// least 90 % of the reachable free area; on each map where no ALC's median
/// ATE exceeds 0.3 m, ALCv2 (either metric) has a lower median ATE; and
/// ALCv2-distance explores at least as fast as ALCv1 on a majority of maps,
/// by median exploration speed and by median coverage speed
/// ([`RunResult::coverage_speed`]). One line each, with the counts.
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
    let (mut drifting, mut better) = (Vec::new(), 0);
    let (mut compared, mut faster, mut faster_coverage) = (0, 0, 0);
    for map in maps(rows) {
        let none = med(&map, Strategy::NoAlc, &|r| r.ate);
        if none > 0.3 {
            let alc = med(&map, Strategy::AlcV2Distance, &|r| r.ate).min(med(&map, Strategy::AlcV2NeighborDOpt, &|r| r.ate));
            drifting.push(format!("{map} ({} vs {})", fmt3(alc), fmt3(none)));
            better += usize::from(alc < none);
        }
        let (v2, v1) = (med(&map, Strategy::AlcV2Distance, &|r| r.speed()), med(&map, Strategy::ALCV1, &|r| r.speed()));
        if v2.is_finite() && v1.is_finite() {
            compared += 1;
            faster += usize::from(v2 >= v1);
            let (c2, c1) = (med(&map, Strategy::AlcV2Distance, &|r| r.coverage_speed()), med(&map, Strategy::ALCV1, &|r| r.coverage_speed()));
            faster_coverage += usize::from(c2 >= c1);
        }
    }
    let _ = writeln!(
        out,
        "ALCv2 median ATE below no ALC's where no ALC's exceeds 0.3 m: {better} of {} maps{}",
        drifting.len(),
        if drifting.is_empty() { String::new() } else { format!(" (best ALCv2 vs no ALC: {})", drifting.join(", ")) }
    );
    let _ = writeln!(out, "ALCv2-distance median speed >= ALCv1's: {faster} of {compared} maps; median coverage speed: {faster_coverage} of {compared}");
    out
}

/// Writes, per map, `<map>_speed.svg` and `<map>_ate.svg` (box plots per
/// strategy, as Fig. 5) and `<map>_<strategy>_seed<seed>_map.svg` (the final
/// grid of the first seed's run with its trajectories, as Fig. 3, see
/// [`map_picture`]) for every strategy. `truths` gives each map's true grid
/// by name; a map of `rows` without one is an `InvalidInput` error. Returns
/// the files written.
pub fn write_plots(rows: &[Row], truths: &[(&str, &OccupancyGrid)], dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut write = |name: String, svg: String| -> std::io::Result<()> {
        let path = dir.join(name);
        std::fs::write(&path, svg)?;
        written.push(path);
        Ok(())
    };
    for map in maps(rows) {
        let Some(&(_, truth)) = truths.iter().find(|(name, _)| *name == map) else {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("no true map for {map}")));
        };
        let strategies = strategies(rows);
        let values = |f: &dyn Fn(&RunResult) -> f64| -> Vec<Vec<f64>> {
            strategies.iter().map(|&s| of(rows, &map, s).map(f).collect()).collect()
        };
        let speed = values(&|r| r.speed());
        let ate = values(&|r| r.ate);
        let series = |v: &'_ [Vec<f64>]| -> Vec<(String, Vec<f64>)> {
            strategies.iter().zip(v).map(|(s, v)| (s.name().to_string(), v.clone())).collect()
        };
        for (name, title, label, data) in [
            ("speed", "exploration speed", "explored area / duration, m²/min", series(&speed)),
            ("ate", "absolute trajectory error", "ATE (RMSE of keyframe positions), m", series(&ate)),
        ] {
            let s: Vec<Series> = data.iter().map(|(l, v)| Series { label: l, values: v }).collect();
            write(format!("{map}_{name}.svg"), plots::box_plot_svg(&format!("{map}: {title}"), label, &s))?;
        }
        for &strategy in &strategies {
            let Some(run) = of(rows, &map, strategy).min_by_key(|r| r.seed) else { continue };
            write(format!("{map}_{}_seed{}_map.svg", strategy.name(), run.seed), map_picture(&map, run, truth))?;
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
mod tests {
    use super::*;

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
    fn median_of_odd_and_even_samples() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
        assert_eq!(median(&[f64::NAN, 5.0]), 5.0);
    }

    /// A run with every measure set, the values chosen to show each one's rounding.
    fn sample(finished: bool) -> Row {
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
            "map,strategy,seed,explored_area_m2,coverage,reachable_area_m2,time_to_90_s,duration_s,finished,speed_m2_per_min,ate_m,map_agreement,sealed_passages,\
             triggers,going_back_s,loop_closures,distance_m,keyframes,service_calls,service_seconds\n\
             depot,alcv2-distance,7,1234.568,0.9123,1300.25,,321.2,true,230.5808,0.1235,0.9877,2,3,12.5,11,456.79,42,3,0.2662\n\
             depot,alcv2-distance,7,1234.568,0.9123,1300.25,,321.2,false,230.5808,0.1235,0.9877,2,3,12.5,11,456.79,42,3,0.2662\n"
        );
        let words = |end: &str| {
            format!(
                "depot alcv2-distance seed 7: explored 1235 m² in 321 s ({end}) = 230.58 m²/min; coverage 91.2 % of 1300 m²; \
                 ATE 0.123 m; map agreement 0.988; \
                 sealed passages 2; 3 active loop closures, 11 loop closures; 457 m driven; 42 keyframes; service 3 calls, 0.27 s"
            )
        };
        assert_eq!(rows[0].line(LineStyle::Words), words("no frontier left"));
        assert_eq!(rows[1].line(LineStyle::Words), words("time budget over"));
    }

    #[test]
    fn the_floors_count_what_they_say() {
        let run = |map: &str, strategy: Strategy, seed: u64, coverage: f64, ate: f64, speed: f64| {
            let mut row = sample(true);
            row.map = map.to_string();
            let r = &mut row.result;
            (r.strategy, r.seed, r.coverage, r.ate) = (strategy, seed, coverage, ate);
            r.duration = 60.0;
            r.explored_area = speed;
            row
        };
        let rows = [
            // a: no ALC drifts (0.5 m), ALCv2-neighbor is better; v2-distance faster than v1.
            run("a", Strategy::NoAlc, 1, 0.95, 0.5, 30.0),
            run("a", Strategy::ALCV1, 1, 0.95, 0.2, 20.0),
            run("a", Strategy::AlcV2Distance, 1, 0.95, 0.6, 25.0),
            run("a", Strategy::AlcV2NeighborDOpt, 1, 0.85, 0.1, 10.0),
            // b: no ALC does not drift; v2-distance slower than v1.
            run("b", Strategy::NoAlc, 1, 0.99, 0.1, 30.0),
            run("b", Strategy::ALCV1, 1, 0.99, 0.1, 20.0),
            run("b", Strategy::AlcV2Distance, 1, 0.99, 0.1, 19.0),
            run("b", Strategy::AlcV2NeighborDOpt, 1, 0.99, 0.1, 10.0),
        ];
        let text = floors(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "coverage >= 90 %: 7 of 8 runs; below: a alcv2-neighbor seed 1 (85.0%)");
        assert_eq!(lines[1], "ALCv2 median ATE below no ALC's where no ALC's exceeds 0.3 m: 1 of 1 maps (best ALCv2 vs no ALC: a (0.100 vs 0.500))");
        assert_eq!(lines[2], "ALCv2-distance median speed >= ALCv1's: 1 of 2 maps; median coverage speed: 2 of 2");
        let all: Vec<&RunResult> = rows.iter().map(|r| &r.result).collect();
        assert_eq!(worst(&all).map(|r| (r.strategy, r.coverage)), Some((Strategy::AlcV2NeighborDOpt, 0.85)));
        // The summary has a line per map and strategy, one per strategy
        // over all maps, and the floors.
        let summary = summary(&rows);
        assert_eq!(summary.lines().filter(|l| l.starts_with("a ") || l.starts_with("b ")).count(), 8);
        assert_eq!(summary.lines().filter(|l| l.starts_with("2 maps")).count(), 4);
        assert!(summary.ends_with(&text));
    }
}
