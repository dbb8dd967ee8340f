//! The same exploration whether the robot sends its map and pose graph in
//! full or by reference: one seeded run on the warehouse map against a
//! live server on loopback, once through a session that always sends in
//! full and once through one that sends updates of the state the server
//! last answered on. The robot must be told the same things (every
//! `ShouldTrigger` answer, digests included), so it explores the same way,
//! and the references must cost a small fraction of the full bytes.

use alc_test_support as support;

use alc_client::{Client, ClientConfig};
use alc_sim::explore::{RunResult, SimConfig, Simulation, Strategy};
use alc_sim::{SessionPlanner, Traffic};

/// One run of `strategy` on the warehouse map through a session.
fn explore(client: Client, handle: tokio::runtime::Handle, references: bool, strategy: Strategy) -> (RunResult, alc_client::SessionStats) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/warehouse.yaml");
    let map = alc_formats::ros_map::read_ros_map(std::path::Path::new(path)).unwrap();
    let truth = alc_sim::world::World::new(&map, SimConfig::default().planning_radius(), &Default::default()).unwrap();
    let mut planner = SessionPlanner::new(handle, client, references);
    let config = SimConfig { time_budget: 900.0, time_per_area: 0.0, ..SimConfig::default() };
    let result = Simulation::new(&truth, config, strategy, 1).unwrap().run(&mut planner).unwrap();
    (result, planner.stats())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn references_give_the_same_exploration_for_a_small_part_of_the_bytes() {
    let server = support::TestServer::start().await;
    let client = Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap();
    let handle = tokio::runtime::Handle::current();
    let (full, by_reference) = tokio::task::spawn_blocking(move || {
        (
            explore(client.clone(), handle.clone(), false, Strategy::AlcV2Distance),
            explore(client, handle, true, Strategy::AlcV2Distance),
        )
    })
    .await
    .unwrap();
    let ((full, full_stats), (refs, refs_stats)) = (full, by_reference);

    // The run asked often and went back at least once, so there are
    // decisions to compare.
    assert!(full.answers.len() > 20, "only {} ShouldTrigger calls", full.answers.len());
    assert!(full.answers.iter().any(|a| a.trigger) && full.triggers > 0, "the run never triggered");
    // The same answers, call by call: decisions, targets, paths, digests.
    assert_eq!(full.answers.len(), refs.answers.len());
    for (k, (a, b)) in full.answers.iter().zip(&refs.answers).enumerate() {
        assert_eq!(a, b, "answer {k} differs");
    }
    let decisions = |r: &RunResult| -> Vec<(bool, Option<u64>)> {
        r.answers
            .iter()
            .map(|a| {
                let target = a.plan.as_ref().and_then(|p| match &p.outcome {
                    Some(alc_wire::compute_target_response::Outcome::Target(t)) => Some(t.representative_keyframe_id),
                    _ => None,
                });
                (a.trigger, target)
            })
            .collect()
    };
    assert_eq!(decisions(&full), decisions(&refs));
    // Hence the same exploration.
    assert_eq!(full.true_path, refs.true_path);
    assert_eq!(full.estimated_path, refs.estimated_path);
    assert_eq!(full.trigger_points, refs.trigger_points);
    assert_eq!((full.triggers, full.loop_closures, full.keyframes), (refs.triggers, refs.loop_closures, refs.keyframes));

    // Full sends no references; the references run refers on every call
    // after the first and never misses (one session, one server that keeps
    // every state).
    assert_eq!((full_stats.map_references, full_stats.graph_references, full_stats.misses), (0, 0, 0));
    let calls = refs_stats.calls;
    assert_eq!(calls, refs.answers.len() as u64);
    assert_eq!((refs_stats.map_references, refs_stats.graph_references, refs_stats.misses), (calls - 1, calls - 1, 0));
    // Some calls came after a SLAM optimization, so moved keyframes went as
    // updates too.
    assert!(refs.traffic.iter().any(|c| c.moved_keyframes > 0), "no call moved keyframes");
    // The planner's per-call counts add up to the session's.
    let t = Traffic::of(&refs.traffic);
    assert_eq!((t.calls, t.request_bytes, t.response_bytes), (calls, refs_stats.request_bytes, refs_stats.response_bytes));
    assert_eq!(full_stats.response_bytes, refs_stats.response_bytes, "the responses are the same, so are their sizes");

    // Every call after the first (which is in full either way): references
    // send a small part of the full bytes. (Over the whole run the ratio
    // also depends on how many calls share the first one's cost.)
    let after_first = |r: &RunResult| r.traffic.iter().skip(1).map(|c| c.request_bytes).sum::<u64>() as f64;
    let ratio = after_first(&refs) / after_first(&full);
    let whole = refs_stats.request_bytes as f64 / full_stats.request_bytes as f64;
    eprintln!("{calls} calls: references sent {:.2} % of the full bytes after the first call, {:.2} % in all", 100.0 * ratio, 100.0 * whole);
    assert!(ratio < 0.05, "references sent {:.2} % of the full bytes after the first call", 100.0 * ratio);
    server.stop().await;
}
