//! The adversarial shapes of `alc_test_support::adversarial`, scaled down so
//! the file runs in seconds, each against a fresh `alc-server` binary under
//! an address-space limit: every shape ends with a code it may end with,
//! the server survives it (a process that aborted on an allocation past
//! the limit fails the test) and still answers its health check, and its
//! job slots come free again. The full shapes, with the memory and timing
//! floors, are the bench (`cargo bench --bench adversarial`).
//!
//! And the pile-up: slow calls with short deadlines on a server with two
//! job slots never run more than two jobs at once, because the slots are
//! held by the planning work itself, not by the calls that gave up.
//!
//! And the densest `CalibrateLoopClosure` the default limits accept, under
//! an address-space limit, answered and stopped by deadlines.

use alc_test_support::adversarial;
use alc_test_support::framed;

use std::time::Duration;
use tonic::Code;

/// Scale of the shapes here (1: the bench's).
const SCALE: f64 = 0.02;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_shape_ends_with_an_expected_code_and_the_server_survives() {
    let mut failures = Vec::new();
    for shape in adversarial::shapes() {
        let m = adversarial::run(&shape, SCALE).await;
        eprintln!("{}: {:?} {} in {} ms, {} bytes, prlimit --as {} MiB", m.shape, m.code, m.message, m.elapsed.as_millis(), m.request_bytes, m.as_limit >> 20);
        if !m.alive {
            failures.push(format!("{}: the server died or stopped answering: {:?}", m.shape, m.death));
        }
        if !shape.expected.contains(&m.code) {
            failures.push(format!("{}: {:?} ({}), expected one of {:?}", m.shape, m.code, m.message, shape.expected));
        }
        if m.jobs_free_after.is_none() {
            failures.push(format!("{}: alc_jobs_running never came back to 0", m.shape));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The refusals name the limit that refused them, so a refusal for some
/// other reason (the message size, the memory budget) does not pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limit_refusals_name_their_flag() {
    for (name, flag) in [("lighthouse over limit", "--max-lighthouse-keyframes"), ("too many edges", "--max-edges")] {
        let shape = adversarial::shapes().into_iter().find(|s| s.name == name).expect(name);
        let m = adversarial::run(&shape, SCALE).await;
        assert_eq!(m.code, Code::ResourceExhausted, "{name}: {}", m.message);
        assert!(m.message.contains(flag), "{name}: {}", m.message);
        assert!(m.alive, "{name}: {:?}", m.death);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pile_up_of_abandoned_slow_calls_never_runs_more_jobs_than_slots() {
    const CALLS: usize = 8;
    const ROUNDS: usize = 5;
    let request = adversarial::maze_exhaustive(0.05);
    let mut server = adversarial::Server::start(&["--max-jobs", "2", "--queue", "8"].map(String::from), None);
    let client = server.client().await;
    let poller = adversarial::JobsPoller::start(&server.metrics, Duration::from_millis(2));
    // Rounds of the pile-up: every one frees and refills the slots many
    // times, and each handover is a chance to run a third job.
    for _ in 0..ROUNDS {
        let calls: Vec<_> = (0..CALLS)
            .map(|_| {
                let (mut client, request) = (client.clone(), request.clone());
                tokio::spawn(async move {
                    let mut call = tonic::Request::new(request);
                    call.set_timeout(Duration::from_millis(200));
                    client.compute_target(call).await.map(|_| ())
                })
            })
            .collect();
        for call in calls {
            let status = call.await.unwrap().expect_err("a call finished within its 200 ms deadline: the shape is too fast for this test");
            // The client's own timer may fire before the server's answer.
            let deadline = status.code() == Code::DeadlineExceeded || (status.code() == Code::Cancelled && status.message().contains("Timeout"));
            assert!(deadline, "{status:?}");
        }
    }
    let after = std::time::Instant::now();
    let free = poller.zero_after(after, Duration::from_secs(30));
    let samples = poller.finish();
    let most = samples.iter().map(|&(_, v)| v).max().unwrap_or(0);
    assert!(samples.len() > 10, "too few readings of alc_jobs_running: {}", samples.len());
    assert!(most >= 1, "no job was ever seen running");
    // How long the gauge stayed above the slots, for the report.
    let (mut over, mut longest, mut since) = (0, Duration::ZERO, None);
    for &(t, v) in &samples {
        if v > 2 {
            over += 1;
            let start = *since.get_or_insert(t);
            longest = longest.max(t - start);
        } else {
            since = None;
        }
    }
    assert!(
        most <= 2,
        "alc_jobs_running read {most} with --max-jobs 2 ({over} of {} readings above 2, the longest stretch {} µs from its first reading to its last)",
        samples.len(),
        longest.as_micros()
    );
    assert!(free.is_some(), "alc_jobs_running did not come back to 0 after the calls");
    assert!(server.healthy().await, "the server stopped answering after the pile-up");
    // Every call ended long ago: no job may start or run any more.
    let settled = std::time::Instant::now() + Duration::from_secs(5);
    while adversarial::jobs_running(&server.metrics) != Some(0) && std::time::Instant::now() < settled {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(adversarial::jobs_running(&server.metrics), Some(0), "a job was still running 5 s after the pile-up ended");
    assert!(server.stop().is_none(), "the server died during the pile-up");
}

/// A zstd bomb: 2 GiB of zeros in about 64 KB, sent as a compressed
/// planning request to a server under an address-space limit sized for the
/// bytes sent. The server stops inflating at `--max-message-bytes` (64 MiB
/// by default), refuses the call and keeps serving; inflating it whole
/// would abort the process on the limit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_compression_bomb_is_refused_within_the_address_space_limit() {
    use std::io::Read;
    let mut compressed = Vec::new();
    zstd::stream::copy_encode(std::io::repeat(0).take(2 << 30), &mut compressed, 1).expect("zstd");
    let body = framed::frame(true, &compressed);
    let limit = adversarial::as_limit(body.len());
    let mut server = adversarial::Server::start(&[], Some(limit));
    let status = framed::compute_target_framed(&server.addr, Some("zstd"), body.clone()).await;
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("once decompressed"), "{}", status.message());
    assert!(server.healthy().await, "the server did not survive {} bytes that inflate to 2 GiB under prlimit --as {} MiB", body.len(), limit >> 20);
    let (peak_rss, _, _) = server.memory();
    eprintln!("zstd bomb: {} bytes sent, refused: {}; server peak RSS {} MiB under --as {} MiB", body.len(), status.message(), peak_rss >> 20, limit >> 20);
    assert!(server.stop().is_none(), "the server exited");
}

/// A flood of distinct maps and graphs from many clients at once, each
/// kept by the server for later references: the cache never holds more
/// than its budget, and the server stays within an address-space limit
/// that a cache without bound would pass many times over (160 distinct
/// 1 Mi-cell maps are 480 MiB as the cache counts them).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_distinct_states_stays_within_the_cache_budget() {
    use alc::proto;
    const CLIENTS: usize = 8;
    const CALLS: usize = 20;
    const SIDE: u32 = 1024;
    let (map_budget, graph_budget) = (24u64 << 20, 4u64 << 20);
    let request_bytes = (SIDE * SIDE) as usize;
    let limit = adversarial::as_limit(request_bytes) + map_budget + graph_budget;
    let args = [
        "--max-jobs".to_owned(),
        "2".to_owned(),
        "--queue".to_owned(),
        "64".to_owned(),
        "--map-cache-bytes".to_owned(),
        map_budget.to_string(),
        "--graph-cache-bytes".to_owned(),
        graph_budget.to_string(),
    ];
    let mut server = adversarial::Server::start(&args, Some(limit));
    let client = server.client().await;
    let metrics = server.metrics.clone();
    let most = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let watching = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let watcher = {
        let (most, watching, metrics) = (most.clone(), watching.clone(), metrics.clone());
        std::thread::spawn(move || {
            while watching.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(v) = adversarial::metric(&metrics, "alc_state_cache_bytes{kind=\"map\"} ") {
                    most.fetch_max(v as u64, std::sync::atomic::Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };
    let tasks: Vec<_> = (0..CLIENTS)
        .map(|c| {
            let mut client = client.clone();
            tokio::spawn(async move {
                let mut digests = Vec::new();
                for k in 0..CALLS {
                    let seed = (c * CALLS + k) as u64;
                    // A free map with a wall whose place makes it distinct.
                    let mut data = vec![0u8; (SIDE * SIDE) as usize];
                    for j in 0..SIDE as usize {
                        data[j * SIDE as usize + 100 + (seed as usize % 800)] = 100;
                    }
                    let keyframes = (0..50u64)
                        .map(|i| proto::Keyframe {
                            id: i,
                            pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: 1.0 + 0.2 * i as f64, y: 1.0, yaw: 0.0 })),
                            view_score: (seed as f64 + 1.0) / 1000.0,
                        })
                        .collect();
                    let edges = (1..50u64)
                        .map(|i| proto::Edge { from_id: i - 1, to_id: i, kind: proto::EdgeKind::Odometry as i32, ..Default::default() })
                        .collect();
                    let request = proto::ComputeTargetRequest {
                        graph: Some(proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(49) }),
                        map: Some(proto::OccupancyGrid { resolution: 0.05, origin: None, width: SIDE, height: SIDE, data }),
                        ..Default::default()
                    };
                    let r = client.compute_target(request).await.expect("a flood call").into_inner();
                    digests.push(r.map_digest);
                }
                digests
            })
        })
        .collect();
    let mut all = std::collections::HashSet::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    watching.store(false, std::sync::atomic::Ordering::Relaxed);
    watcher.join().unwrap();
    assert_eq!(all.len(), CLIENTS * CALLS, "every map was distinct");
    let held = adversarial::metric(&metrics, "alc_state_cache_bytes{kind=\"map\"} ").expect("the cache gauge") as u64;
    let graphs = adversarial::metric(&metrics, "alc_state_cache_bytes{kind=\"graph\"} ").expect("the cache gauge") as u64;
    let evicted = adversarial::metric(&metrics, "alc_state_cache_evictions_total{kind=\"map\"} ").unwrap_or(0.0);
    let most = most.load(std::sync::atomic::Ordering::Relaxed);
    assert!(most <= map_budget && held <= map_budget, "map cache held {most} bytes at most, budget {map_budget}");
    assert!(graphs <= graph_budget, "graph cache {graphs} bytes, budget {graph_budget}");
    assert!(evicted > 0.0, "a flood this size must evict");
    assert!(server.healthy().await, "the server did not survive the flood under prlimit --as {} MiB", limit >> 20);
    let (peak_rss, _, _) = server.memory();
    eprintln!(
        "cache flood: {} distinct 1 Mi-cell maps from {CLIENTS} clients; map cache at most {} MiB of {} MiB ({} evicted), server peak RSS {} MiB under --as {} MiB",
        all.len(),
        most >> 20,
        map_budget >> 20,
        evicted,
        peak_rss >> 20,
        limit >> 20
    );
    assert!(server.stop().is_none(), "the server exited");
}

/// `attempts` attempts of `members` members each, deterministic: view
/// scores and `l_-` spread over [0, 1] and [0, 60] m, about a third closed.
fn dense_calibration(attempts: usize, members: usize) -> alc::proto::CalibrateLoopClosureRequest {
    use alc::proto;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        // xorshift64*: a fixed sequence, no dependency on a generator's version.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    };
    proto::CalibrateLoopClosureRequest {
        attempts: (0..attempts)
            .map(|_| proto::LoopClosureAttempt {
                members: (0..members).map(|_| proto::AttemptMember { view_score: next(), l_minus: 60.0 * next() }).collect(),
                closed: next() < 0.35,
            })
            .collect(),
        ..Default::default()
    }
}

/// The largest calibration the default limits accept (20,000 attempts of
/// 25 members: 500,000 members, `--max-attempt-members`) is answered by
/// the binary under an address-space limit sized for its bytes, within
/// the resident memory the planning shapes may take; one member more is
/// refused before any work. The same request with a tiny deadline ends
/// with DEADLINE_EXCEEDED (or the tonic client's own CANCELLED), its job
/// slot comes free, and the server keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_densest_calibration_is_answered_within_bounded_memory_and_a_deadline_stops_it() {
    use alc::api::Limits;
    let defaults = Limits::default();
    let request = dense_calibration(defaults.max_attempts, defaults.max_attempt_members / defaults.max_attempts);
    let bytes = prost::Message::encoded_len(&request);
    let limit = adversarial::as_limit(bytes);
    let mut server = adversarial::Server::start(&[], Some(limit));
    let mut client = server.client().await;
    let (idle, _, _) = server.memory();

    let started = std::time::Instant::now();
    let mut call = tonic::Request::new(request.clone());
    call.set_timeout(Duration::from_secs(600));
    let answer = client.calibrate_loop_closure(call).await.unwrap_or_else(|s| panic!("{s:?}: {:?}", server.log.lock().unwrap())).into_inner();
    let elapsed = started.elapsed();
    let paper = answer.paper.as_ref().expect("diagnostics");
    assert_eq!(paper.reliability.iter().map(|b| u64::from(b.attempts)).sum::<u64>(), defaults.max_attempts as u64);
    let p = answer.parameters.as_ref().expect("parameters");
    assert!(p.view_score_gain.unwrap().is_finite() && p.loop_closure_length_scale.unwrap().is_finite(), "{p:?}");
    let (peak_rss, _, peak_as) = server.memory();
    let rss_bound = adversarial::RSS_BASE + adversarial::AS_PER_REQUEST_BYTE * bytes as u64;
    eprintln!(
        "calibration of {} attempts, {} members ({bytes} bytes): {} Newton steps, answered in {} ms; server peak RSS {} MiB (idle {} MiB), peak address space {} MiB, under prlimit --as {} MiB; memory_of {} MiB",
        defaults.max_attempts,
        defaults.max_attempt_members,
        paper.iterations,
        elapsed.as_millis(),
        adversarial::mib(peak_rss),
        adversarial::mib(idle),
        adversarial::mib(peak_as),
        adversarial::mib(limit),
        adversarial::mib(alc::api::calibrate::memory_of(defaults.max_attempts, defaults.max_attempt_members)),
    );
    assert!(peak_rss <= rss_bound, "peak RSS {} over {}", adversarial::mib(peak_rss), adversarial::mib(rss_bound));

    let mut over = request.clone();
    over.attempts[0].members.push(alc::proto::AttemptMember::default());
    let status = client.calibrate_loop_closure(over).await.expect_err("one member over the limit");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("--max-attempt-members"), "{}", status.message());

    // A deadline that falls inside the fit (a third of the time the
    // answer took), and one that falls before it even starts: both end
    // the call, and the fit, at once.
    let mut ran = 0;
    for timeout in [elapsed / 3, Duration::from_millis(100)] {
        let poller = adversarial::JobsPoller::start(&server.metrics, Duration::from_millis(2));
        let mut call = tonic::Request::new(request.clone());
        call.set_timeout(timeout);
        let started = std::time::Instant::now();
        let status = client.calibrate_loop_closure(call).await.expect_err("a deadline shorter than the fit");
        let ended = std::time::Instant::now();
        let deadline = status.code() == Code::DeadlineExceeded || (status.code() == Code::Cancelled && status.message().contains("Timeout"));
        assert!(deadline, "{status:?}");
        let free = poller.zero_after(ended, Duration::from_secs(30));
        let most = poller.max();
        poller.finish();
        eprintln!(
            "with a {} ms deadline: {:?} after {} ms; job slots free {} ms after that (at most {most} running)",
            timeout.as_millis(),
            status.code(),
            (ended - started).as_millis(),
            free.map_or(-1.0, |d| d.as_secs_f64() * 1e3)
        );
        assert!(ended - started < timeout + Duration::from_secs(2), "the call outlived its deadline by {:?}", ended - started - timeout);
        let free = free.expect("alc_jobs_running did not come back to 0 after the deadline");
        assert!(free < Duration::from_secs(2), "the fit ran on {free:?} after its deadline");
        ran += most;
    }
    assert!(ran >= 1, "the fit never ran under the longer deadline: the test does not test stopping it");
    assert!(server.healthy().await, "the server stopped answering: {:?}", server.log.lock().unwrap());
    assert!(server.stop().is_none(), "the server died");
}
