//! The exploration simulator with the service in the loop: short seeded
//! runs on the depot map (30 m × 15 m) against a live server on loopback.
//! ALCv2 (Neighbor D-optimality) goes back to close loops when the server
//! says so, and ends with a lower absolute trajectory error than the same
//! seed without active loop closure.

#[path = "../../../tests/common/mod.rs"]
mod common;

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
    let config = SimConfig { time_budget: 400.0, ..SimConfig::default() };
    Simulation::new(truth, config, strategy, seed).unwrap().run(planner).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alcv2_against_a_live_server_reduces_ate_versus_no_alc() {
    let server = common::TestServer::start().await;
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
    for (none, alc) in &results {
        let seed = none.seed;
        assert!(none.keyframes > 200 && alc.keyframes > 200, "seed {seed}: runs too short");
        assert!(!alc.service_latencies.is_empty() && alc.triggers > 0, "seed {seed}: ALCv2 never asked or never went back");
        assert!(alc.loop_closures > none.loop_closures, "seed {seed}: going back closed no extra loop");
        assert!(
            alc.ate < none.ate,
            "seed {seed}: ATE with ALCv2 {:.3} m is not below no ALC {:.3} m",
            alc.ate,
            none.ate
        );
        // Both explored a real part of the map.
        assert!(none.explored_area > 100.0 && alc.explored_area > 100.0, "seed {seed}: explored too little");
    }
    server.stop().await;
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let truth = depot();
    let config = SimConfig { time_budget: 120.0, ..SimConfig::default() };
    let a = Simulation::new(&truth, config.clone(), Strategy::AlcV1, 7).unwrap().run(&mut Never).unwrap();
    let b = Simulation::new(&truth, config, Strategy::AlcV1, 7).unwrap().run(&mut Never).unwrap();
    assert_eq!(a.true_path, b.true_path);
    assert_eq!(a.estimated_path, b.estimated_path);
    assert_eq!((a.ate, a.explored_area, a.loop_closures), (b.ate, b.explored_area, b.loop_closures));
}
