//! The exploration simulator with the service in the loop: short seeded
//! runs on the depot map (30 m × 15 m) against a live server on loopback.
//! ALCv2 (Neighbor D-optimality) asks the server and goes back when it says
//! so. Whether that lowers the trajectory error is the experiment's
//! question, answered with paired intervals over many seeds
//! (docs/results/simulation.md), not a test's.

use alc_test_support as support;

use alc_client::{Client, ClientConfig};
use alc_sim::GrpcPlanner;
use alc_sim::explore::{Planner, RunResult, SimConfig, Simulation, Strategy};
use alc_sim::world::World;

/// The depot's world for the default robot.
fn depot() -> World {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/depot.yaml");
    let map = alc_formats::ros_map::read_ros_map(std::path::Path::new(path)).unwrap();
    World::new(&map, SimConfig::default().planning_radius(), &Default::default()).unwrap()
}

/// A planner for strategies that must never ask.
struct Never;

impl Planner for Never {
    fn should_trigger(&mut self, _: alc_wire::ShouldTriggerRequest) -> Result<alc_wire::ShouldTriggerResponse, String> {
        panic!("no-alc asked the service")
    }
}

fn run(truth: &World, strategy: Strategy, seed: u64, planner: &mut dyn Planner) -> RunResult {
    let config = SimConfig { time_budget: 400.0, time_per_area: 0.0, ..SimConfig::default() };
    Simulation::new(truth, config, strategy, seed).unwrap().run(planner).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alcv2_against_a_live_server_asks_and_goes_back() {
    let server = support::TestServer::start().await;
    let client = Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap();
    let handle = tokio::runtime::Handle::current();
    let results = tokio::task::spawn_blocking(move || {
        let truth = depot();
        let mut planner = GrpcPlanner::new(handle, client);
        (1..=3)
            .map(|seed| (run(&truth, Strategy::NoAlc, seed, &mut Never), run(&truth, Strategy::AlcV2NeighborDOpt, seed, &mut planner)))
            .collect::<Vec<_>>()
    })
    .await
    .unwrap();
    // Over the seeds, the server told the robot to go back at least once
    // and it went.
    assert!(results.iter().map(|(_, a)| a.triggers).sum::<usize>() > 0, "ALCv2 never went back");
    for (none, alc) in &results {
        let seed = none.seed;
        eprintln!(
            "seed {seed}: no ALC ATE {:.3} m, {} loop closures; ALCv2 ATE {:.3} m, {} loop closures, {} triggers",
            none.ate, none.loop_closures, alc.ate, alc.loop_closures, alc.triggers
        );
        assert!(none.keyframes > 200 && alc.keyframes > 200, "seed {seed}: runs too short");
        assert!(!alc.service_latencies.is_empty(), "seed {seed}: ALCv2 never asked");
        assert_eq!(alc.answers.len(), alc.service_latencies.len(), "seed {seed}: an answer per call");
        // Every trip was the server's answer to go back.
        assert!(alc.triggers <= alc.answers.iter().filter(|a| a.trigger).count(), "seed {seed}: went back untold");
        // Both explored a real part of the map.
        assert!(none.explored_area > 100.0 && alc.explored_area > 100.0, "seed {seed}: explored too little");
        // Each trip that ended is an attempt in the log, with valid fields.
        assert!(alc.attempts.len() <= alc.triggers && alc.attempts.len() + 1 >= alc.triggers, "seed {seed}: {} attempts, {} trips", alc.attempts.len(), alc.triggers);
        let prior = alc_core::calibration::Prior { view_score_gain: 2.0, length_scale: 30.0, log_sd: 1.0 };
        alc_core::calibration::validate(&alc.attempts, &prior).unwrap();
    }
    server.stop().await;
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let truth = depot();
    let config = SimConfig { time_budget: 120.0, time_per_area: 0.0, ..SimConfig::default() };
    let a = Simulation::new(&truth, config.clone(), Strategy::ALCV1, 7).unwrap().run(&mut Never).unwrap();
    let b = Simulation::new(&truth, config, Strategy::ALCV1, 7).unwrap().run(&mut Never).unwrap();
    assert_eq!(a.true_path, b.true_path);
    assert_eq!(a.estimated_path, b.estimated_path);
    assert_eq!((a.ate, a.explored_area, a.loop_closures), (b.ate, b.explored_area, b.loop_closures));
}

/// A service that always says go back, to the robot's first keyframe,
/// along the way it came (the reversed keyframe trajectory, so the path is
/// drivable): the worst a strategy can be told.
struct AlwaysBack;

impl Planner for AlwaysBack {
    fn should_trigger(&mut self, request: alc_wire::ShouldTriggerRequest) -> Result<alc_wire::ShouldTriggerResponse, String> {
        let graph = request.graph.unwrap_or_default();
        let planar = |k: &alc_wire::Keyframe| match k.pose {
            Some(alc_wire::keyframe::Pose::Planar(p)) => Some(p),
            _ => None,
        };
        let path: Vec<alc_wire::Point2D> = graph.keyframes.iter().rev().filter_map(planar).map(|p| alc_wire::Point2D { x: p.x, y: p.y }).collect();
        let first = graph.keyframes.first().and_then(planar);
        let target = alc_wire::Candidate { representative_keyframe_id: 0, representative_pose: first, ..Default::default() };
        Ok(alc_wire::ShouldTriggerResponse {
            trigger: true,
            threshold: 0.0,
            uncertainty_reduction: Some(1e9),
            plan: Some(alc_wire::ComputeTargetResponse {
                outcome: Some(alc_wire::compute_target_response::Outcome::Target(target)),
                path,
                ..Default::default()
            }),
        })
    }
}

/// No livelock: told to go back on every call, a robot without the
/// going-back budget spends nearly all its time going back and covers
/// little; with it (the default, a third of the time), it goes back at
/// most that share (plus the one trip under way) and still covers the map.
#[test]
fn the_going_back_budget_ends_the_livelock_of_a_service_that_always_says_go_back() {
    let world = depot();
    let base = SimConfig { time_budget: 900.0, time_per_area: 0.0, ..SimConfig::default() };
    let unbounded = SimConfig { going_back_share: 1.0, ..base.clone() };
    let stuck = Simulation::new(&world, unbounded, Strategy::AlcV2Distance, 3).unwrap().run(&mut AlwaysBack).unwrap();
    let bounded = Simulation::new(&world, base.clone(), Strategy::AlcV2Distance, 3).unwrap().run(&mut AlwaysBack).unwrap();
    let share = |r: &RunResult| r.going_back_seconds / r.duration;
    eprintln!(
        "unbounded: share {:.3}, {} trips, coverage {:.3}; bounded: share {:.3}, {} trips, coverage {:.3}",
        share(&stuck),
        stuck.triggers,
        stuck.coverage,
        share(&bounded),
        bounded.triggers,
        bounded.coverage
    );
    assert!(share(&stuck) > 0.5, "unbounded: {:.2} of the time going back, {} trips", share(&stuck), stuck.triggers);
    assert!(share(&bounded) <= base.going_back_share + 0.1, "bounded: {:.2} of the time going back", share(&bounded));
    assert!(
        bounded.coverage > stuck.coverage + 0.2,
        "coverage with the budget {:.2} vs without {:.2}",
        bounded.coverage,
        stuck.coverage
    );
}

/// The world's grid of a map in the repository.
fn world_of(path: &str) -> World {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/maps").join(path);
    let map = alc_formats::ros_map::read_ros_map(&path).unwrap();
    World::new(&map, SimConfig::default().planning_radius(), &Default::default()).unwrap()
}

/// Coverage on SLAM-style maps (walls as unknown borders, speckle, door
/// leaks), for the strategies that need no service, seeds 1–3 each: the
/// median run covers at least 90 % of the reachable free area within the
/// default budget, and no run less than 75 %. (A run is chaotic: a change
/// in the last bit of a parameter gives another run, so single seeds are
/// not the measure; the experiment's 10 seeds per map are, and there a
/// few runs in a hundred stop short of 90 %: see the README.)
#[test]
fn slam_style_maps_are_covered() {
    for name in ["slam/bookstore_slam.yaml", "slam/small_house_slam.yaml"] {
        let world = world_of(name);
        for strategy in [Strategy::NoAlc, Strategy::ALCV1] {
            let mut coverage: Vec<f64> = (1..=3)
                .map(|seed| Simulation::new(&world, SimConfig::default(), strategy, seed).unwrap().run(&mut Never).unwrap().coverage)
                .collect();
            coverage.sort_by(f64::total_cmp);
            eprintln!("{name} {}: coverage {coverage:.3?} of {:.0} m²", strategy.name(), world.reachable_area());
            assert!(coverage[1] >= 0.9 && coverage[0] >= 0.75, "{name} {}: coverage {coverage:.3?}", strategy.name());
        }
    }
}

/// `alc-sim experiment` reads every map before its first run: a map whose
/// image cannot be read, or two maps with the same name, fail at once
/// with a message naming the problem, before any run or output.
#[test]
fn the_experiment_refuses_bad_maps_before_running() {
    let dir = std::env::temp_dir().join(format!("alc-sim-bad-maps-{}", std::process::id()));
    let maps = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/maps");
    std::fs::create_dir_all(dir.join("b")).unwrap();
    // An empty image, as a Git LFS checkout without its objects leaves.
    std::fs::write(dir.join("empty.pgm"), b"").unwrap();
    std::fs::write(dir.join("empty.yaml"), "image: empty.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").unwrap();
    let depot = std::fs::read_to_string(maps.join("depot.yaml")).unwrap().replace("image: depot.pgm", &format!("image: {}", maps.join("depot.pgm").display()));
    std::fs::write(dir.join("b/depot.yaml"), depot).unwrap();
    let experiment = |list: String| {
        let out = dir.join("out");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_alc-sim"))
            .args(["experiment", "--seeds", "1", "--strategies", "no-alc", "--maps", &list, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(o.stdout.is_empty(), "no run started: {}", String::from_utf8_lossy(&o.stdout));
        assert!(!out.join("results.csv").exists());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    // The bad map is the last: it is found before the depot is run.
    let err = experiment(format!("{},{}", maps.join("depot.yaml").display(), dir.join("empty.yaml").display()));
    assert!(err.contains("empty.pgm"), "{err}");
    let err = experiment(format!("{},{}", maps.join("depot.yaml").display(), dir.join("b/depot.yaml").display()));
    assert!(err.contains("two maps are called \"depot\""), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learning_robot_sends_its_fit_and_replays_leave_the_run_alone() {
    use alc_sim::explore::Learning;
    let server = support::TestServer::start().await;
    let client = Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap();
    let handle = tokio::runtime::Handle::current();
    let (plain, replayed, learning, pooled) = tokio::task::spawn_blocking(move || {
        let truth = depot();
        let mut planner = GrpcPlanner::new(handle, client);
        let config = SimConfig { time_budget: 400.0, time_per_area: 0.0, ..SimConfig::default() };
        let go = |learning: Learning, planner: &mut GrpcPlanner| {
            Simulation::new(&truth, config.clone(), Strategy::AlcV2Distance, 2).unwrap().with_learning(learning).run(planner).unwrap()
        };
        let plain = go(Learning::default(), &mut planner);
        let replayed = go(Learning { truth_replays: 2, ..Learning::default() }, &mut planner);
        let learning = go(Learning { every: 2, truth_replays: 1, ..Learning::default() }, &mut planner);
        // The next run of the fleet starts from a fit of the pool.
        let pooled = go(Learning { every: 2, pool: learning.attempts.clone(), ..Learning::default() }, &mut planner);
        (plain, replayed, learning, pooled)
    })
    .await
    .unwrap();
    assert!(plain.attempts.len() >= 3, "too few attempts to test: {}", plain.attempts.len());
    // Replays drive copies: the run is the run without them.
    assert_eq!(plain.true_path, replayed.true_path);
    assert_eq!(plain.attempts, replayed.attempts);
    assert_eq!(replayed.attempt_records.len(), replayed.attempts.len());
    for r in &replayed.attempt_records {
        assert!(r.replays == 2 && r.replays_closed <= 2, "{r:?}");
        // The service's P_LC for the target is Eq. 9 over the members it
        // listed, at the defaults the robot sent.
        assert!((r.service_predicted - r.predicted_defaults).abs() < 1e-9 && r.predicted == r.predicted_defaults, "{r:?}");
    }
    // The learning robot refits every 2 attempts and sends the fit: the
    // service's P_LC is then the learned model's.
    assert!(learning.learned.is_some());
    let fitted: Vec<_> = learning.attempt_records.iter().filter(|r| r.fitted_on > 0).collect();
    assert!(!fitted.is_empty(), "{:?}", learning.attempt_records);
    for r in &learning.attempt_records {
        assert!((r.service_predicted - r.predicted).abs() < 1e-9, "{r:?}");
        assert!(r.fitted_on % 2 == 0 && r.replays == 1);
    }
    let first = pooled.attempt_records.first().expect("the pooled run goes back");
    assert_eq!(first.fitted_on, learning.attempts.len(), "the first trip is predicted by the pool's fit");
    assert!((first.service_predicted - first.predicted).abs() < 1e-9 && first.predicted != first.predicted_defaults, "{first:?}");
    server.stop().await;
}
