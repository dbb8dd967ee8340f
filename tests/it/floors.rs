//! Floors: an SE(3) graph is planned on the robot's level. Synthetic two-
//! and three-storey buildings, with a ramp and a staircase between levels:
//! the floors lie on top of each other, so a planner that ignores z finds
//! a "candidate" straight below or above the robot, zero metres away on the
//! map and tens of metres away in the graph.

use alc_test_support as support;

use alc::proto::{self, compute_target_response::Outcome, keyframe::Pose};
use support::TestServer;
use tonic::Code;

/// Keyframes 0.5 m apart from `a` to `b` (both (x, y, z); `b` included,
/// `a` not), heading along x.
fn walk(points: &mut Vec<[f64; 3]>, b: [f64; 3], steps: usize) {
    let a = *points.last().expect("a start");
    for s in 1..=steps {
        let t = s as f64 / steps as f64;
        points.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])]);
    }
}

/// The keyframes of a building walked floor by floor, 0.5 m apart, the
/// floors on top of each other (z = 3 f). Floor 0: the corridor y = 0 from
/// x = 0 to 30. A ramp (x 30 -> 35 -> 30 in y = 0, z rising linearly, 10 m)
/// to floor 1: back along y = 0 to x = 0, 6 m up to y = 6 and along y = 6
/// to x = 15, 6 m from where it passed first (a loop-closure candidate
/// with 30 m of graph saved). A staircase (x 15 -> 10 -> 15 in y = 6, a
/// 0.3 m step every metre) to floor 2: along y = 6 to x = 30, down to y =
/// 0 and back to x = 0.
fn building(floors: usize) -> Vec<[f64; 3]> {
    let mut p = vec![[0.0, 0.0, 0.0]];
    walk(&mut p, [30.0, 0.0, 0.0], 60);
    if floors >= 2 {
        walk(&mut p, [35.0, 0.0, 1.5], 10);
        walk(&mut p, [30.0, 0.0, 3.0], 10);
        walk(&mut p, [0.0, 0.0, 3.0], 60);
        walk(&mut p, [0.0, 6.0, 3.0], 12);
        walk(&mut p, [15.0, 6.0, 3.0], 30);
    }
    if floors >= 3 {
        for s in 1..=10 {
            let x = if s <= 5 { 15.0 - s as f64 } else { 5.0 + s as f64 };
            let z = p.last().unwrap()[2];
            walk(&mut p, [x, 6.0, z], 2);
            p.push([x, 6.0, 3.0 + 0.3 * s as f64]);
        }
        walk(&mut p, [30.0, 6.0, 6.0], 30);
        walk(&mut p, [30.0, 0.0, 6.0], 12);
        walk(&mut p, [0.0, 0.0, 6.0], 60);
    }
    p
}

fn keyframe(id: u64, [x, y, z]: [f64; 3]) -> proto::Keyframe {
    proto::Keyframe {
        id,
        pose: Some(Pose::Spatial(proto::Pose3D {
            position: Some(proto::Vector3 { x, y, z }),
            orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
        })),
        view_score: 0.9,
    }
}

/// A free 45 m x 16 m map (x from -7.5, y from -5) at 0.25 m: every
/// floor's footprint, since the floors lie on top of each other.
fn free_map() -> proto::OccupancyGrid {
    let (w, h) = (180u32, 64u32);
    proto::OccupancyGrid {
        resolution: 0.25,
        origin: Some(proto::Pose2D { x: -7.5, y: -5.0, yaw: 0.0 }),
        width: w,
        height: h,
        data: vec![0; (w * h) as usize],
    }
}

/// The request for `points` with the robot at keyframe index `robot`, and
/// one lighthouse per floor at its corridor's x = 10 (ids 100 + floor).
fn request(points: &[[f64; 3]], robot: usize) -> proto::ComputeTargetRequest {
    let keyframes: Vec<proto::Keyframe> = points.iter().enumerate().map(|(i, &p)| keyframe(i as u64, p)).collect();
    let edges = (1..points.len())
        .map(|i| proto::Edge {
            from_id: i as u64 - 1,
            to_id: i as u64,
            kind: proto::EdgeKind::Odometry.into(),
            ..Default::default()
        })
        .collect();
    let lighthouses = (0..4)
        .filter_map(|f| {
            let z = 3.0 * f as f64;
            let k = points.iter().position(|p| (p[0] - 10.0).abs() < 1e-9 && p[1] == 0.0 && (p[2] - z).abs() < 1e-9)?;
            Some(proto::Lighthouse { id: 100 + f, keyframe_ids: vec![k as u64] })
        })
        .collect();
    proto::ComputeTargetRequest {
        graph: Some(proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(robot as u64) }),
        map: Some(free_map()),
        lighthouses,
        ..Default::default()
    }
}

fn z_of(points: &[[f64; 3]], id: u64) -> f64 {
    points[id as usize][2]
}

/// The index of the first keyframe at `q`.
fn at(points: &[[f64; 3]], q: [f64; 3]) -> usize {
    points.iter().position(|p| (0..3).all(|i| (p[i] - q[i]).abs() < 1e-9)).expect("a keyframe there")
}

fn target_z(points: &[[f64; 3]], r: &proto::ComputeTargetResponse) -> f64 {
    z_of(points, support::target(r).representative_keyframe_id)
}

#[test]
fn the_building_has_its_floors_stacked() {
    let p = building(3);
    // Floor 0: 61 keyframes; ramp 20; floor 1: 102; stairs 30; floor 2: 102.
    assert_eq!(p.len(), 61 + 20 + 102 + 30 + 102);
    assert_eq!(*p.last().unwrap(), [0.0, 0.0, 6.0]);
    // Every floor's corridor y = 0 lies over the one below.
    for z in [0.0, 3.0, 6.0] {
        assert_eq!(p.iter().filter(|q| q[2] == z && q[1] == 0.0 && q[0] >= 0.0 && q[0] <= 30.0).count(), 61, "floor at {z}");
    }
    // The staircase is steps, not a ramp: its heights are 3 + 0.3 k, and
    // it starts and ends at floor heights.
    let stairs = &p[183..213];
    assert!(stairs.iter().all(|q| ((q[2] - 3.0) / 0.3 - ((q[2] - 3.0) / 0.3).round()).abs() < 1e-9), "{stairs:?}");
    assert_eq!(p[182], [15.0, 6.0, 3.0]);
    assert!((stairs[29][2] - 6.0).abs() < 1e-9 && stairs[29][0] == 15.0);
}

#[tokio::test]
async fn a_three_storey_graph_is_planned_on_the_robots_floor() {
    let p = building(3);
    let robot = at(&p, [15.0, 6.0, 3.0]);
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let r = client.compute_target(request(&p, robot)).await.expect("planned").into_inner();
    // The default tolerance: the robot's height +- 1 m.
    assert_eq!(r.level, Some(proto::HeightBand { min_z: 2.0, max_z: 4.0 }));
    let on_level = |z: f64| (2.0..=4.0).contains(&z);
    for c in &r.candidates {
        assert!(on_level(z_of(&p, c.representative_keyframe_id)), "candidate {} off the robot's floor", c.representative_keyframe_id);
        for &m in &c.member_keyframe_ids {
            assert!(on_level(z_of(&p, m)), "member {m} off the robot's floor");
        }
    }
    // The loop on the robot's own floor: the corridor y = 0, 6 m away on
    // the map and about 36 m away in the graph.
    let t = support::target(&r);
    assert_eq!(p[t.representative_keyframe_id as usize][1], 0.0);
    assert_eq!(target_z(&p, &r), 3.0);
    assert!(t.uncertainty_reduction.unwrap() > 20.0, "{t:?}");
    // Everything connected but off the level is counted, and the other
    // floors' lighthouses are named.
    let off = p.iter().filter(|q| !on_level(q[2])).count() as u64;
    assert_eq!(r.other_level_keyframe_count, off);
    assert!(off > 120, "{off}");
    assert_eq!(r.other_level_lighthouse_ids, vec![100, 102]);
    assert!(r.disconnected_keyframe_ids.is_empty());
}

#[tokio::test]
async fn without_the_height_filter_the_target_is_on_another_floor() {
    // What the filter prevents: with it off, the best "candidate" is the
    // keyframe right below or above the robot, zero metres away on the map
    // and 40 m away in the graph.
    let p = building(3);
    let robot = at(&p, [15.0, 6.0, 3.0]);
    let mut req = request(&p, robot);
    req.parameters = Some(proto::PlannerParameters { max_height_difference: Some(3e9), ..Default::default() });
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let r = client.compute_target(req).await.expect("planned").into_inner();
    assert_eq!(r.level, None);
    assert_eq!(r.other_level_keyframe_count, 0);
    assert!(r.other_level_lighthouse_ids.is_empty());
    let z = target_z(&p, &r);
    assert!(z != 3.0 && !(2.0..=4.0).contains(&z), "target at z = {z}");
}

#[tokio::test]
async fn a_height_band_selects_the_floor_and_must_hold_the_robot() {
    let p = building(3);
    let robot = at(&p, [5.0, 0.0, 6.0]);
    let mut req = request(&p, robot);
    // The top floor with the staircase's upper half.
    req.parameters = Some(proto::PlannerParameters { level: Some(proto::HeightBand { min_z: 4.5, max_z: 7.0 }), ..Default::default() });
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let r = client.compute_target(req.clone()).await.expect("planned").into_inner();
    assert_eq!(r.level, Some(proto::HeightBand { min_z: 4.5, max_z: 7.0 }));
    for c in &r.candidates {
        assert!(z_of(&p, c.representative_keyframe_id) >= 4.5);
    }
    assert_eq!(r.other_level_keyframe_count, p.iter().filter(|q| q[2] < 4.5).count() as u64);
    assert_eq!(r.other_level_lighthouse_ids, vec![100, 101]);
    // A band the robot is not in: the map is not its floor.
    req.parameters = Some(proto::PlannerParameters { level: Some(proto::HeightBand { min_z: -1.0, max_z: 1.0 }), ..Default::default() });
    let e = client.compute_target(req).await.expect_err("robot outside the band");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("parameters.level: the robot's keyframe"), "{}", e.message());
    assert!(e.message().contains("z = 6 m"), "{}", e.message());
}

#[tokio::test]
async fn two_storeys_on_the_ramp_include_the_ramp_within_tolerance() {
    // The robot halfway up the ramp (z = 1.5): both floors are more than
    // 1 m away, the ramp's middle is its level.
    let p = building(2);
    let robot = at(&p, [35.0, 0.0, 1.5]);
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let r = client.compute_target(request(&p, robot)).await.expect("planned").into_inner();
    assert_eq!(r.level, Some(proto::HeightBand { min_z: 0.5, max_z: 2.5 }));
    let on = p.iter().filter(|q| (0.5..=2.5).contains(&q[2])).count() as u64;
    assert_eq!(r.other_level_keyframe_count, p.len() as u64 - on);
    assert_eq!(r.other_level_lighthouse_ids, vec![100, 101]);
    // Nothing on the ramp is 5 m of graph away and a candidate's worth:
    // either no target, or one on the ramp.
    if let Some(Outcome::Target(t)) = &r.outcome {
        assert!((0.5..=2.5).contains(&z_of(&p, t.representative_keyframe_id)));
    }
}

#[tokio::test]
async fn should_trigger_reports_the_level_too() {
    let p = building(3);
    let robot = at(&p, [15.0, 6.0, 3.0]);
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let r = client.should_trigger(request(&p, robot).should_trigger_request(0.0)).await.expect("planned").into_inner();
    let plan = r.plan.expect("plan");
    assert_eq!(plan.level, Some(proto::HeightBand { min_z: 2.0, max_z: 4.0 }));
    assert_eq!(plan.other_level_lighthouse_ids, vec![100, 102]);
}
