//! Bad input: every malformed request gets INVALID_ARGUMENT naming the
//! field, and the server keeps serving.

use alc_test_support as support;

use alc::proto::{self, keyframe::Pose};
use alc_scenarios as scenarios;
use support::TestServer;
use tonic::Code;

type Mutation = Box<dyn Fn(&mut proto::ComputeTargetRequest)>;

fn graph(r: &mut proto::ComputeTargetRequest) -> &mut proto::PoseGraph {
    r.graph.as_mut().unwrap()
}

fn planar(r: &mut proto::ComputeTargetRequest, k: usize) -> &mut proto::Pose2D {
    match graph(r).keyframes[k].pose.as_mut().unwrap() {
        Pose::Planar(p) => p,
        Pose::Spatial(_) => unreachable!(),
    }
}

fn params(r: &mut proto::ComputeTargetRequest) -> &mut proto::PlannerParameters {
    r.parameters.get_or_insert_with(Default::default)
}

fn map(r: &mut proto::ComputeTargetRequest) -> &mut proto::OccupancyGrid {
    r.map.as_mut().unwrap()
}

fn spatial_pose(q: (f64, f64, f64, f64)) -> Pose {
    Pose::Spatial(proto::Pose3D {
        position: Some(proto::Vector3 { x: 1.5, y: 1.5, z: 0.0 }),
        orientation: Some(proto::Quaternion { x: q.0, y: q.1, z: q.2, w: q.3 }),
    })
}

fn area(x: f64, y: f64, radius: f64) -> proto::ExcludedArea {
    proto::ExcludedArea { center: Some(proto::Point2D { x, y }), radius }
}

/// `(expected message prefix, mutation)`: the prefix is the field path.
fn cases() -> Vec<(&'static str, Mutation)> {
    vec![
        ("graph: required", Box::new(|r| r.graph = None)),
        ("map: required", Box::new(|r| r.map = None)),
        ("graph.robot_keyframe_id: required", Box::new(|r| graph(r).robot_keyframe_id = None)),
        ("graph.robot_keyframe_id: unknown keyframe 424242", Box::new(|r| graph(r).robot_keyframe_id = Some(424242))),
        ("graph.keyframes[3].id: duplicate id 1 (also keyframes[0])", Box::new(|r| graph(r).keyframes[3].id = 1)),
        ("graph.keyframes[2].pose: required", Box::new(|r| graph(r).keyframes[2].pose = None)),
        ("graph.keyframes[5].planar.x: must be a finite number", Box::new(|r| planar(r, 5).x = f64::NAN)),
        ("graph.keyframes[5].planar.yaw: must be a finite number", Box::new(|r| planar(r, 5).yaw = f64::INFINITY)),
        ("graph.keyframes[7].view_score: must be in [0, 1], got 1.5", Box::new(|r| graph(r).keyframes[7].view_score = 1.5)),
        ("graph.keyframes[7].view_score: must be in [0, 1], got -0.1", Box::new(|r| graph(r).keyframes[7].view_score = -0.1)),
        ("graph.keyframes[4].spatial: all keyframes must use the same pose kind", Box::new(|r| {
            graph(r).keyframes[4].pose = Some(spatial_pose((0.0, 0.0, 0.0, 1.0)))
        })),
        ("graph.keyframes[0].spatial.orientation: must be a unit quaternion", Box::new(|r| {
            for kf in &mut graph(r).keyframes {
                kf.pose = Some(spatial_pose((0.0, 0.0, 0.0, 1.0)));
            }
            graph(r).keyframes[0].pose = Some(spatial_pose((0.0, 0.0, 0.5, 0.5)));
        })),
        ("graph.keyframes[1].spatial.position: required", Box::new(|r| {
            for kf in &mut graph(r).keyframes {
                kf.pose = Some(spatial_pose((0.0, 0.0, 0.0, 1.0)));
            }
            if let Some(Pose::Spatial(p)) = graph(r).keyframes[1].pose.as_mut() {
                p.position = None;
            }
        })),
        ("graph.edges[17].to_id: unknown keyframe 9999", Box::new(|r| graph(r).edges[17].to_id = 9999)),
        ("graph.edges[3].from_id: unknown keyframe 9999", Box::new(|r| graph(r).edges[3].from_id = 9999)),
        ("graph.edges[2].kind: required", Box::new(|r| graph(r).edges[2].kind = 0)),
        ("graph.edges[2].kind: unknown value 42", Box::new(|r| graph(r).edges[2].kind = 42)),
        ("graph.edges[6].to_id: a prior must have to_id == from_id", Box::new(|r| {
            graph(r).edges[6].kind = proto::EdgeKind::Prior.into()
        })),
        ("graph.edges[6].to_id: equals from_id", Box::new(|r| {
            let e = &mut graph(r).edges[6];
            e.to_id = e.from_id;
        })),
        ("graph.edges[8].information: must hold 6 values", Box::new(|r| graph(r).edges[8].information = vec![1.0; 5])),
        ("graph.edges[8].information[3]: must be a finite number", Box::new(|r| {
            graph(r).edges[8].information = vec![1.0, 0.0, 0.0, f64::NAN, 0.0, 1.0]
        })),
        ("graph.edges[8].information: must be symmetric positive definite", Box::new(|r| {
            // Upper triangle of [[1, 2, 0], [2, 1, 0], [0, 0, 1]]: eigenvalue -1.
            graph(r).edges[8].information = vec![1.0, 2.0, 0.0, 1.0, 0.0, 1.0]
        })),
        ("graph.edges[8].spatial_measurement: the graph's keyframes are planar", Box::new(|r| {
            graph(r).edges[8].measurement = Some(proto::edge::Measurement::SpatialMeasurement(proto::Pose3D::default()))
        })),
        ("graph.edges[8].planar_measurement.x: must be a finite number", Box::new(|r| {
            graph(r).edges[8].measurement = Some(proto::edge::Measurement::PlanarMeasurement(proto::Pose2D {
                x: f64::NEG_INFINITY,
                ..Default::default()
            }))
        })),
        ("map.resolution: must be > 0 and <= 100, got 0", Box::new(|r| map(r).resolution = 0.0)),
        ("map.resolution: must be > 0 and <= 100, got -0.05", Box::new(|r| map(r).resolution = -0.05)),
        ("map.resolution: must be > 0 and <= 100, got 1000", Box::new(|r| map(r).resolution = 1000.0)),
        ("graph.keyframes[9].planar.y: must be within ±1e9 m, got 1e300", Box::new(|r| planar(r, 9).y = 1e300)),
        ("map.origin.x: must be within ±1e9 m", Box::new(|r| map(r).origin.as_mut().unwrap().x = -2e9)),
        ("map.resolution: must be a finite number", Box::new(|r| map(r).resolution = f64::NAN)),
        ("map.origin.yaw: must be a finite number", Box::new(|r| map(r).origin.as_mut().unwrap().yaw = f64::NAN)),
        ("map.width: must be > 0", Box::new(|r| map(r).width = 0)),
        ("map.data: must hold width * height = 200 * 120 = 24000 cells, got 23999", Box::new(|r| {
            map(r).data.pop();
        })),
        ("map.data: must hold width * height", Box::new(|r| map(r).height = u32::MAX)),
        ("map.data[77]: must be -1 (unknown) or 0..100, got -2", Box::new(|r| map(r).data[77] = 0xFE)),
        ("map.data[78]: must be -1 (unknown) or 0..100, got 101", Box::new(|r| map(r).data[78] = 101)),
        ("traversability.occupied_threshold: must be in 1..100, got 0", Box::new(|r| {
            r.traversability = Some(proto::Traversability { occupied_threshold: Some(0), ..Default::default() })
        })),
        ("traversability.robot_radius: must be >= 0, got -1", Box::new(|r| {
            r.traversability = Some(proto::Traversability { robot_radius: Some(-1.0), ..Default::default() })
        })),
        ("traversability.snap_radius: must be >= 0, got NaN", Box::new(|r| {
            r.traversability = Some(proto::Traversability { snap_radius: Some(f64::NAN), ..Default::default() })
        })),
        ("lighthouses[1].id: duplicate id 5 (also lighthouses[0])", Box::new(|r| {
            r.lighthouses = vec![
                proto::Lighthouse { id: 5, keyframe_ids: vec![1] },
                proto::Lighthouse { id: 5, keyframe_ids: vec![2] },
            ]
        })),
        ("lighthouses[0].keyframe_ids: must name at least one keyframe", Box::new(|r| {
            r.lighthouses = vec![proto::Lighthouse { id: 5, keyframe_ids: vec![] }]
        })),
        ("lighthouses[0].keyframe_ids[2]: unknown keyframe 31337", Box::new(|r| {
            r.lighthouses = vec![proto::Lighthouse { id: 5, keyframe_ids: vec![1, 2, 31337] }]
        })),
        ("parameters.max_euclidean_range: must be > 0, got 0", Box::new(|r| params(r).max_euclidean_range = Some(0.0))),
        ("parameters.min_graph_distance: must be >= 0, got -3", Box::new(|r| params(r).min_graph_distance = Some(-3.0))),
        ("parameters.min_view_score: must be in [0, 1], got 2", Box::new(|r| params(r).min_view_score = Some(2.0))),
        ("parameters.downsample_stride: must be >= 1, got 0", Box::new(|r| params(r).downsample_stride = Some(0))),
        ("parameters.cluster_radius: must be in [0, 10], got 11", Box::new(|r| params(r).cluster_radius = Some(11.0))),
        ("parameters.view_score_gain: must be > 0, got 0", Box::new(|r| params(r).view_score_gain = Some(0.0))),
        ("parameters.loop_closure_length_scale: must be > 0, got inf", Box::new(|r| {
            params(r).loop_closure_length_scale = Some(f64::INFINITY)
        })),
        ("parameters.travel_cost_weight: must be in [0, 1e270], got -0.5", Box::new(|r| params(r).travel_cost_weight = Some(-0.5))),
        // c_t · l must stay finite for every distance a request can hold
        // (< 1e30 m), so that R and R_ub (Eq. 10) are finite.
        ("parameters.travel_cost_weight: must be in [0, 1e270], got 1e308", Box::new(|r| {
            params(r).travel_cost_weight = Some(1e308)
        })),
        ("parameters.travel_cost_weight: must be in [0, 1e270], got 1.0000000000000002e270", Box::new(|r| {
            params(r).travel_cost_weight = Some(f64::from_bits(1e270f64.to_bits() + 1))
        })),
        ("parameters.closure_noise.translation_variance: must be in [1e-18, 1e270], got 1e-300", Box::new(|r| {
            params(r).closure_noise = Some(proto::ClosureNoise { translation_variance: Some(1e-300), ..Default::default() })
        })),
        ("parameters.closure_noise.rotation_variance: must be in [1e-18, 1e270], got 1e300", Box::new(|r| {
            params(r).closure_noise = Some(proto::ClosureNoise { rotation_variance: Some(1e300), ..Default::default() })
        })),
        ("parameters.closure_noise.translation_variance_per_metre: must be in [0, 1e270], got 1e308", Box::new(|r| {
            params(r).closure_noise =
                Some(proto::ClosureNoise { translation_variance_per_metre: Some(1e308), ..Default::default() })
        })),
        ("parameters.closure_noise.rotation_variance_per_metre: must be in [0, 1e270], got -1", Box::new(|r| {
            params(r).closure_noise = Some(proto::ClosureNoise { rotation_variance_per_metre: Some(-1.0), ..Default::default() })
        })),
        ("parameters.closure_noise.rotation_variance_per_metre: must be in [0, 1e270], got inf", Box::new(|r| {
            params(r).closure_noise =
                Some(proto::ClosureNoise { rotation_variance_per_metre: Some(f64::INFINITY), ..Default::default() })
        })),
        ("parameters.strategy: unknown value 9", Box::new(|r| params(r).strategy = 9)),
        ("parameters.trigger_schedule.initial: must be >= floor (3)", Box::new(|r| {
            params(r).trigger_schedule =
                Some(proto::ThresholdSchedule { initial: Some(1.0), floor: Some(3.0), ..Default::default() })
        })),
        ("parameters.trigger_schedule.time_constant: must be > 0, got 0", Box::new(|r| {
            params(r).trigger_schedule = Some(proto::ThresholdSchedule { time_constant: Some(0.0), ..Default::default() })
        })),
        ("parameters.trigger_schedule.shape: unknown value -1", Box::new(|r| {
            params(r).trigger_schedule = Some(proto::ThresholdSchedule { shape: -1, ..Default::default() })
        })),
        ("parameters.d_optimality_scale: unknown value 7", Box::new(|r| params(r).d_optimality_scale = 7)),
        ("parameters.max_height_difference: must be > 0, got 0", Box::new(|r| params(r).max_height_difference = Some(0.0))),
        ("parameters.level.max_z: must be >= level.min_z (3), got 1", Box::new(|r| {
            params(r).level = Some(proto::HeightBand { min_z: 3.0, max_z: 1.0 })
        })),
        ("parameters.level.min_z: must be a finite number", Box::new(|r| {
            params(r).level = Some(proto::HeightBand { min_z: f64::NAN, max_z: 1.0 })
        })),
        ("parameters.level: the robot's keyframe", Box::new(|r| {
            params(r).level = Some(proto::HeightBand { min_z: 3.0, max_z: 6.0 })
        })),
        ("map: must be unset with graph_only", Box::new(|r| r.graph_only = true)),
        ("excluded[1].center: required", Box::new(|r| {
            r.excluded = vec![area(1.0, 1.0, 0.5), proto::ExcludedArea { center: None, radius: 1.0 }]
        })),
        ("excluded[0].center.y: must be a finite number", Box::new(|r| r.excluded = vec![area(1.0, f64::NAN, 0.5)])),
        ("excluded[0].center.x: must be within ±1e9 m, got 1e12", Box::new(|r| r.excluded = vec![area(1e12, 0.0, 0.5)])),
        ("excluded[2].radius: must be >= 0, got -0.5", Box::new(|r| {
            r.excluded = vec![area(0.0, 0.0, 0.0), area(1.0, 0.0, 1.0), area(2.0, 0.0, -0.5)]
        })),
        ("excluded[0].radius: must be a finite number", Box::new(|r| r.excluded = vec![area(0.0, 0.0, f64::INFINITY)])),
        ("excluded: at most 1024 areas, got 1025", Box::new(|r| r.excluded = vec![area(0.0, 0.0, 0.1); 1025])),
    ]
}

#[tokio::test]
async fn every_malformed_request_is_invalid_argument_naming_the_field() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let base = scenarios::fig1_loop();
    let mut failures = Vec::new();
    for (expected, mutate) in cases() {
        let mut request = base.clone();
        mutate(&mut request);
        match client.compute_target(request).await {
            Ok(_) => failures.push(format!("{expected}: accepted")),
            Err(status) => {
                if status.code() != Code::InvalidArgument || !status.message().starts_with(expected) {
                    failures.push(format!("{expected}: got {:?} {:?}", status.code(), status.message()));
                }
                // The google.rpc.BadRequest detail names the same field.
                use tonic_types::StatusExt;
                let field = expected.split(": ").next().unwrap();
                let details = status.get_error_details();
                let violation = details.bad_request().and_then(|b| b.field_violations.first());
                if violation.map(|v| v.field.as_str()) != Some(field) {
                    failures.push(format!("{expected}: BadRequest detail {violation:?}, expected field {field}"));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    // Still serving after all of that.
    assert!(client.compute_target(base).await.is_ok());
    server.stop().await;
}

#[tokio::test]
async fn should_trigger_validates_its_inputs_and_its_time() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let base = scenarios::fig1_loop();
    let request = |seconds: f64, edit: &dyn Fn(&mut proto::ShouldTriggerRequest)| {
        let mut r = base.should_trigger_request(seconds);
        edit(&mut r);
        r
    };
    for (seconds, expected) in [
        (-1.0, "seconds_since_last_loop_closure: must be >= 0, got -1"),
        (f64::NAN, "seconds_since_last_loop_closure: must be a finite number"),
    ] {
        let status = client.should_trigger(request(seconds, &|_| {})).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(status.message().starts_with(expected), "{}", status.message());
    }
    let status = client.should_trigger(request(1.0, &|r| r.graph.as_mut().unwrap().edges[0].kind = 0)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().starts_with("graph.edges[0].kind: required"), "{}", status.message());
    assert!(client.should_trigger(request(1.0, &|_| {})).await.is_ok());
    server.stop().await;
}

#[tokio::test]
async fn garbage_bytes_and_empty_requests_do_not_hurt_the_server() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    // An empty request: the first missing field is named.
    let status = client.compute_target(proto::ComputeTargetRequest::default()).await.unwrap_err();
    assert_eq!((status.code(), status.message()), (Code::InvalidArgument, "graph: required (or graph_update)"));
    // A graph with only the robot keyframe and an empty map.
    let mut r = scenarios::fig1_loop();
    r.graph.as_mut().unwrap().keyframes.truncate(1);
    r.graph.as_mut().unwrap().edges.clear();
    r.graph.as_mut().unwrap().robot_keyframe_id = Some(1);
    let ok = client.compute_target(r).await.unwrap().into_inner();
    assert!(ok.candidates.is_empty());

    // Bytes that are not a valid protobuf message, sent over raw HTTP/2 with
    // gRPC framing, come back as an error status.
    let channel = server.channel().await;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    let path = http::uri::PathAndQuery::from_static("/alc.v1.ActiveLoopClosure/ComputeTarget");
    let garbage = RawCodec;
    let result = grpc.unary(tonic::Request::new(vec![0xFFu8, 0xFF, 0xFF, 0x0F, 0x12]), path, garbage).await;
    let status = result.unwrap_err();
    assert_ne!(status.code(), Code::Ok);
    assert!(client.compute_target(scenarios::fig1_loop()).await.is_ok());
    server.stop().await;
}

/// A codec that sends raw bytes and decodes nothing, to put arbitrary bytes
/// on the wire.
#[derive(Clone, Copy, Default)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }
    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), Self::Error> {
        use bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Self::Error> {
        use bytes::Buf;
        let v = src.chunk().to_vec();
        src.advance(v.len());
        Ok(Some(v))
    }
}
