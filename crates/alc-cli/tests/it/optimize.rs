//! Consistency and optimization from the command line: `alc optimize` on
//! SE(2) and SE(3) files, the unoptimized-graph warning of `target`,
//! `trigger` and `render`, `--optimize`, and the response's `consistency`.
//!
//! The graphs are rings walked once (24 poses, 4 m radius; the SE(3) one
//! climbs 0.1 m a step, a ramp) with exact odometry and loop-closure
//! measurements; the "initial guess" in the file chains the odometry with
//! a gyro bias, so the loop closures disagree with the poses by metres
//! while the true poses satisfy every edge.

use alc_test_support as support;

use alc_cli::optimize::file_consistency;
use alc_core::Pose;
use alc_formats::RequestFiles;
use alc_wire::{self as proto, compute_target_response::Outcome};
use support::TestServer;
use nalgebra::{Isometry2, Isometry3, Translation3, UnitQuaternion, Vector2};
use std::f64::consts::TAU;
use std::fmt::Write;
use tempfile::TempDir;
use std::process::Output;

const N: usize = 24;
const RADIUS: f64 = 4.0;

/// The loop closures of the ring: the last pose to the first, and four
/// pairs across it.
const LOOP_CLOSURES: [(usize, usize); 5] = [(N - 1, 0), (0, N / 2), (3, 3 + N / 2), (6, 6 + N / 2), (9, 9 + N / 2)];

/// True pose `i` of the ring.
fn truth(i: usize, spatial: bool) -> Pose {
    let t = TAU * i as f64 / N as f64;
    let (x, y) = (RADIUS * t.sin(), RADIUS * (1.0 - t.cos()));
    if spatial {
        Pose::Spatial(Isometry3::from_parts(Translation3::new(x, y, 0.1 * i as f64), UnitQuaternion::from_euler_angles(0.0, 0.0, t)))
    } else {
        Pose::Planar(Isometry2::new(Vector2::new(x, y), t))
    }
}

/// `a⁻¹ b`.
fn between(a: &Pose, b: &Pose) -> Pose {
    match (a, b) {
        (Pose::Planar(a), Pose::Planar(b)) => Pose::Planar(a.inverse() * b),
        (Pose::Spatial(a), Pose::Spatial(b)) => Pose::Spatial(a.inverse() * b),
        _ => unreachable!("one kind per ring"),
    }
}

/// `p · z · bias`, the bias a yaw of `drift` (and, in 3D, a little roll and
/// pitch).
fn step(p: &Pose, z: &Pose, drift: f64) -> Pose {
    match (p, z) {
        (Pose::Planar(p), Pose::Planar(z)) => Pose::Planar(p * z * Isometry2::rotation(drift)),
        (Pose::Spatial(p), Pose::Spatial(z)) => {
            let bias = UnitQuaternion::from_euler_angles(drift / 3.0, drift / 6.0, drift);
            Pose::Spatial(p * z * Isometry3::from_parts(Translation3::identity(), bias))
        }
        _ => unreachable!("one kind per ring"),
    }
}

/// The numbers of a g2o record for `pose`.
fn numbers(pose: &Pose) -> String {
    match pose {
        Pose::Planar(p) => format!("{} {} {}", p.translation.x, p.translation.y, p.rotation.angle()),
        Pose::Spatial(p) => {
            let (t, q) = (p.translation.vector, p.rotation.quaternion());
            format!("{} {} {} {} {} {} {}", t.x, t.y, t.z, q.i, q.j, q.k, q.w)
        }
    }
}

/// The ring as a g2o file whose vertex records hold the odometry chained
/// with a yaw bias of `drift` rad a step (0: the true poses). A comment, a
/// `FIX` and a blank line test that `alc optimize` copies them.
fn ring(spatial: bool, drift: f64) -> String {
    let (vertex, edge) = if spatial { ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT") } else { ("VERTEX_SE2", "EDGE_SE2") };
    let dims = if spatial { 6 } else { 3 };
    let mut information = String::new();
    for r in 0..dims {
        for c in r..dims {
            let rotation = if spatial { r >= 3 } else { r == 2 };
            let v = if r != c { 0.0 } else if rotation { 400.0 } else { 100.0 };
            let _ = write!(information, " {v}");
        }
    }
    let mut text = String::from("# a ring walked once, its odometry chained with a gyro bias\n");
    let mut pose = truth(0, spatial);
    for i in 0..N {
        let _ = writeln!(text, "{vertex} {i} {}", numbers(&pose));
        if i + 1 < N {
            pose = step(&pose, &between(&truth(i, spatial), &truth(i + 1, spatial)), drift);
        }
    }
    text.push_str("\nFIX 0\n");
    let edges = (0..N - 1).map(|i| (i, i + 1)).chain(LOOP_CLOSURES);
    for (i, j) in edges {
        let _ = writeln!(text, "{edge} {i} {j} {}{information}", numbers(&between(&truth(i, spatial), &truth(j, spatial))));
    }
    text
}

/// A scratch directory, removed on drop.
fn scratch() -> TempDir {
    tempfile::Builder::new().prefix("alc-optimize-").tempdir().unwrap()
}

/// Writes `dir/name`; its path.
fn write(dir: &TempDir, name: &str, bytes: impl AsRef<[u8]>) -> String {
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    p.display().to_string()
}

/// A free 20 m × 20 m map at 0.1 m around the ring; its YAML's path.
fn free_map(dir: &TempDir) -> String {
    let mut pgm = b"P5\n200 200\n255\n".to_vec();
    pgm.extend(std::iter::repeat_n(254u8, 200 * 200));
    write(dir, "free.pgm", pgm);
    let yaml = "image: free.pgm\nmode: trinary\nresolution: 0.1\norigin: [-10.0, -6.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n";
    write(dir, "free.yaml", yaml)
}

fn alc(args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_alc")).args(args).output().unwrap()
}

/// stdout and stderr of a run that must succeed.
fn succeeds(o: &Output) -> (String, String) {
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(o.status.success(), "alc failed: {err}");
    (out, err)
}

fn parse(text: &str) -> alc_formats::GraphFile {
    alc_formats::parse_graph(text, "test").unwrap()
}

/// Largest translation and rotation difference between corresponding poses.
fn distance(a: &Pose, b: &Pose) -> f64 {
    match between(a, b) {
        Pose::Planar(e) => e.translation.vector.norm().max(e.rotation.angle().abs()),
        Pose::Spatial(e) => e.translation.vector.norm().max(e.rotation.angle()),
    }
}

#[test]
fn optimize_round_trips_se2_and_se3_files_and_removes_the_residuals() {
    let dir = scratch();
    for spatial in [false, true] {
        let text = ring(spatial, 0.03);
        let input = write(&dir, "in.g2o", &text);
        let output = dir.path().join("out.g2o").display().to_string();
        let before = file_consistency(&parse(&text));
        assert_eq!((before.loop_closures.count, before.odometry.count), (5, N - 1));
        assert!(before.loop_closures.median_translation > 1.0, "{before:?}");
        // The chained odometry agrees with its measurements up to the bias.
        assert!(before.odometry.max_translation < 1e-9 && (before.odometry.median_rotation - 0.03).abs() < 0.03, "{before:?}");

        let (stdout, stderr) = succeeds(&alc(&["optimize", "--graph", &input, "--output", &output]));
        assert!(stdout.is_empty(), "{stdout}");
        assert!(stderr.contains("optimized in") && stderr.contains("vertex 0 fixed"), "{stderr}");
        let lc = before.loop_closures;
        let said = format!("loop-closure residuals median {:.3} m, max {:.3} m over 5 -> median 0.000 m", lc.median_translation, lc.max_translation);
        assert!(stderr.contains(&said), "{stderr}");

        let written = std::fs::read_to_string(&output).unwrap();
        let optimized = parse(&written);
        // The true poses satisfy every edge, and vertex 0 is true: the
        // optimum is the truth.
        for (i, v) in optimized.vertices.iter().enumerate() {
            assert_eq!(v.id, i as u64);
            assert!(distance(&v.pose, &truth(i, spatial)) < 1e-6, "vertex {i}: {:?}", v.pose);
        }
        let after = file_consistency(&optimized);
        assert!(after.loop_closures.max_translation < 1e-6 && after.odometry.max_translation < 1e-6, "{after:?}");
        // Only the vertex records' numbers changed.
        assert_eq!(written.lines().count(), text.lines().count());
        for (a, b) in text.lines().zip(written.lines()) {
            if a.starts_with("VERTEX") {
                assert_eq!(a.split_whitespace().take(2).collect::<Vec<_>>(), b.split_whitespace().take(2).collect::<Vec<_>>());
            } else {
                assert_eq!(a, b);
            }
        }
        assert_eq!(optimized.edges, parse(&text).edges);
        assert_eq!(optimized.fixed, vec![0]);

        // Optimizing the optimum changes nothing: written to stdout, the
        // same poses.
        let (again, _) = succeeds(&alc(&["optimize", "--graph", &output]));
        for (a, b) in parse(&again).vertices.iter().zip(&optimized.vertices) {
            assert!(distance(&a.pose, &b.pose) < 1e-9, "{a:?} {b:?}");
        }
    }
}

#[test]
fn optimize_names_what_it_cannot_solve() {
    let dir = scratch();
    let island = write(&dir, "island.g2o", "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 5 3 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n");
    let o = alc(&["optimize", "--graph", &island]);
    assert_eq!(o.status.code(), Some(1));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(&island) && e.contains("vertex 5 is not connected to the fixed vertex 0"), "{e}");

    // Zero information along θ (it would leave the normal equations
    // singular), in 2D and 3D: refused by line, exit 1, no panic.
    let flat = write(&dir, "flat.g2o", "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 2 0 0.5\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 0\n");
    let o = alc(&["optimize", "--graph", &flat]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains(&format!("{flat}:3: the edge's information matrix is not positive definite")), "{e}");
    let spatial = ring(true, 0.0);
    let last = spatial.trim_end().rsplit_once(' ').unwrap().0;
    let flat = write(&dir, "flat3.g2o", format!("{last} 0\n"));
    let e = String::from_utf8_lossy(&alc(&["optimize", "--graph", &flat]).stderr).into_owned();
    let line = spatial.lines().count();
    assert!(e.contains(&format!("{flat}:{line}: the edge's information matrix is not positive definite")), "{e}");

    let missing = dir.path().join("missing.g2o").display().to_string();
    let e = String::from_utf8_lossy(&alc(&["optimize", "--graph", &missing]).stderr).into_owned();
    assert!(e.contains(&missing), "{e}");
}

const WARNING: &str = "warning: the graph looks unoptimized";

#[test]
fn target_trigger_and_render_warn_about_an_unoptimized_graph_until_it_is_optimized() {
    let dir = scratch();
    let map = free_map(&dir);
    let drifted = write(&dir, "drifted.g2o", ring(false, 0.03));
    let exact = write(&dir, "exact.g2o", ring(false, 0.0));
    let local = |sub: &str, graph: &str, more: &[&str]| {
        let mut args = vec![sub, "--local", "--graph", graph, "--map", &map];
        args.extend(more);
        succeeds(&alc(&args))
    };

    let (_, err) = local("target", &drifted, &[]);
    assert!(err.contains(WARNING) && err.contains("5 loop closures") && err.contains("alc optimize") && err.contains("--optimize"), "{err}");
    let (_, err) = local("trigger", &drifted, &["--since", "0"]);
    assert!(err.contains(WARNING), "{err}");
    let (_, err) = local("target", &exact, &[]);
    assert!(!err.contains(WARNING), "{err}");

    // --optimize plans on the optimized poses: no warning, and the same
    // answer as for the exact graph.
    let (optimized, err) = local("target", &drifted, &["--optimize", "--json"]);
    assert!(err.contains("optimized in") && !err.contains(WARNING), "{err}");
    let (truth, _) = local("target", &exact, &["--json"]);
    let read = |json: &str| -> proto::ComputeTargetResponse {
        alc_formats::requests::from_json(json, "alc.v1.ComputeTargetResponse", "stdout").unwrap()
    };
    let (optimized, truth) = (read(&optimized), read(&truth));
    let target = |r: &proto::ComputeTargetResponse| match &r.outcome {
        Some(Outcome::Target(t)) => Some(t.index),
        _ => None,
    };
    assert_eq!(target(&optimized), target(&truth));
    assert_eq!(optimized.path.len(), truth.path.len());
    let c = optimized.consistency.unwrap();
    assert!(c.loop_closures.unwrap().max_translation < 1e-6, "{c:?}");

    let (_, err) = local("trigger", &drifted, &["--since", "0", "--optimize"]);
    assert!(!err.contains(WARNING), "{err}");
    let svg = dir.path().join("decision.svg").display().to_string();
    let (_, err) = local("render", &drifted, &["--output", &svg]);
    assert!(err.contains(WARNING), "{err}");
    let (_, err) = local("render", &drifted, &["--output", &svg, "--optimize"]);
    assert!(!err.contains(WARNING) && err.contains("optimized in"), "{err}");
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_reports_the_residuals_of_the_edges() {
    let dir = scratch();
    let map = free_map(&dir);
    let server = TestServer::start().await;
    let mut client = server.client().await;
    for spatial in [false, true] {
        let text = ring(spatial, 0.03);
        let graph = write(&dir, "ring.g2o", &text);
        let request = RequestFiles::new(&graph, &map).compute_target_request().unwrap();
        let response = client.compute_target(request).await.unwrap().into_inner();
        let got = response.consistency.expect("consistency is always set");
        let want = file_consistency(&parse(&text));
        for (got, want) in [(got.loop_closures.unwrap(), want.loop_closures), (got.odometry.unwrap(), want.odometry)] {
            assert_eq!(got.count as usize, want.count);
            for (g, w) in [
                (got.median_translation, want.median_translation),
                (got.max_translation, want.max_translation),
                (got.median_rotation, want.median_rotation),
                (got.max_rotation, want.max_rotation),
            ] {
                assert!((g - w).abs() < 1e-9, "{got:?} {want:?}");
            }
        }
        // The worst edge is a loop closure, named by its keyframe ids.
        let worst = got.worst_edge.unwrap();
        let (i, j) = LOOP_CLOSURES[want.worst.unwrap().edge - (N - 1)];
        assert_eq!((worst.from_keyframe_id, worst.to_keyframe_id, worst.loop_closure), (i as u64, j as u64, true));
        assert!((worst.translation - want.loop_closures.max_translation).abs() < 1e-9);
    }
    // A chain without loop closures: zero counts, the worst edge odometry.
    let is_loop_closure = |l: &str| {
        let f: Vec<&str> = l.split_whitespace().collect();
        f.first() == Some(&"EDGE_SE2") && f[1].parse::<usize>().unwrap().abs_diff(f[2].parse().unwrap()) != 1
    };
    let chain: String = ring(false, 0.03).lines().filter(|l| !is_loop_closure(l)).map(|l| format!("{l}\n")).collect();
    let graph = write(&dir, "chain.g2o", &chain);
    let request = RequestFiles::new(&graph, &map).compute_target_request().unwrap();
    let c = client.compute_target(request).await.unwrap().into_inner().consistency.unwrap();
    assert_eq!(c.loop_closures.unwrap(), proto::EdgeResiduals::default());
    assert_eq!(c.odometry.unwrap().count as usize, N - 1);
    assert!(!c.worst_edge.unwrap().loop_closure);
    server.stop().await;
}
