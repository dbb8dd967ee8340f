//! The workspace's layering, checked on the resolved dependency graph
//! (`cargo tree`): what each crate may link, transitively, through its
//! normal dependencies (dev-dependencies are the tests' business).
//!
//! The README's crate diagram draws the same arrows.

use std::collections::BTreeSet;
use std::process::Command;

/// Every package `name` links through normal dependencies, itself
/// included, with the features it would be built with alone (`cargo tree
/// -p`; a workspace build unifies features across members, which would
/// blame a lean crate for what another member turns on).
fn closure(name: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["tree", "--locked", "-p", name, "-e", "normal", "--prefix", "none", "--format", "{p}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    assert!(out.status.success(), "cargo tree -p {name}: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("cargo tree prints UTF-8");
    text.lines().filter_map(|l| l.split_whitespace().next()).map(str::to_string).collect()
}

fn assert_none(crate_name: &str, forbidden: &[&str]) {
    let linked = closure(crate_name);
    assert!(linked.contains(crate_name), "cargo tree -p {crate_name} lists {linked:?}");
    let found: Vec<&&str> = forbidden.iter().filter(|f| linked.contains(**f)).collect();
    assert!(found.is_empty(), "{crate_name} links {found:?}; its layer must not");
}

#[test]
fn the_core_links_no_protobuf_runtime_or_transport() {
    assert_none("alc-core", &["prost", "tokio", "tonic", "alc-wire", "alc", "hyper", "h2", "image", "serde_yaml_ng"]);
}

#[test]
fn the_wire_types_link_no_core_or_transport() {
    // tokio's types come with tonic (through tokio-stream), its runtime
    // does not: no hyper, no h2.
    assert_none("alc-wire", &["alc-core", "faer", "nalgebra", "hyper", "h2", "axum", "tower", "alc"]);
}

#[test]
fn the_client_a_robot_links_is_lean() {
    assert_none(
        "alc-client",
        &[
            "alc", "alc-core", "alc-formats", "alc-scenarios", "alc-sim", "alc-cli", "faer", "nalgebra", "image", "axum", "prometheus-client",
            "tonic-health", "tonic-reflection", "tracing-subscriber", "clap", "indicatif", "pathfinding", "prost-reflect", "serde_json",
        ],
    );
}

#[test]
fn the_file_formats_and_scenarios_link_no_transport_or_server() {
    for c in ["alc-formats", "alc-scenarios"] {
        assert_none(c, &["alc", "alc-client", "hyper", "h2", "axum", "alc-sim", "alc-cli"]);
    }
}

#[test]
fn the_server_links_no_client_tooling_or_simulator() {
    assert_none("alc", &["alc-client", "alc-formats", "alc-scenarios", "alc-sim", "alc-cli", "image", "indicatif"]);
}

#[test]
fn the_optimiser_and_the_svg_primitives_are_small_crates_of_their_own() {
    assert_none("alc-optimize", &["alc", "alc-wire", "prost", "tokio", "tonic", "alc-formats", "alc-cli", "alc-sim"]);
    assert_none("alc-svg", &["alc", "alc-core", "faer", "nalgebra", "tokio", "tonic", "resvg", "alc-cli"]);
}

#[test]
fn the_simulator_draws_without_the_command_line() {
    assert_none("alc-sim", &["alc-cli", "resvg", "indicatif"]);
}
