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
    // serde_json is allowed: the attempt log (`alc_client::AttemptLog`) is
    // JSON Lines, read and written through it without derive macros.
    assert_none(
        "alc-client",
        &[
            "alc", "alc-core", "alc-formats", "alc-scenarios", "alc-sim", "alc-cli", "faer", "nalgebra", "image", "axum", "prometheus-client",
            "tonic-health", "tonic-reflection", "tracing-subscriber", "clap", "indicatif", "pathfinding", "prost-reflect",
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
    // The wire crate's stubs bring tonic's types, not its transport.
    assert_none("alc-svg", &["alc", "alc-core", "faer", "nalgebra", "hyper", "h2", "resvg", "alc-cli"]);
}

#[test]
fn the_simulator_draws_without_the_command_line() {
    assert_none("alc-sim", &["alc-cli", "resvg", "indicatif"]);
}

/// The modules of the crate whose sources are under `src` (binaries left
/// out), by their path (`""` for the root, `api::state`), with their text
/// outside comments and unit-test modules.
fn module_texts(src: &std::path::Path) -> std::collections::BTreeMap<String, String> {
    let mut out = std::collections::BTreeMap::new();
    let mut dirs = vec![src.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let rel = path.strip_prefix(src).unwrap().with_extension("");
            let parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
            if parts[0] == "bin" {
                continue;
            }
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let mut parts = parts;
            if matches!(parts.last().map(String::as_str), Some("lib" | "main" | "mod")) {
                parts.pop();
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let code: String = text.lines().map(|l| l.split("//").next().unwrap()).collect::<Vec<_>>().join("\n");
            let code = code.split("#[cfg(test)]\nmod tests").next().unwrap().to_string();
            out.insert(parts.join("::"), code);
        }
    }
    out
}

/// The paths a module's text names: every `crate::…` and `super::…` path
/// (each item of a `{…}` group as a path of its own) and every
/// `child::…` of a child module, as absolute module paths.
fn named_paths(module: &str, code: &str) -> Vec<Vec<String>> {
    let ident = |s: &str| s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    let mut paths = Vec::new();
    let here: Vec<String> = if module.is_empty() { Vec::new() } else { module.split("::").map(str::to_string).collect() };
    let bytes = code.as_bytes();
    let mut i = 0;
    while i < code.len() {
        if !code.is_char_boundary(i) {
            i += 1;
            continue;
        }
        let starts_word = i == 0 || !(bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_' || bytes[i - 1] == b':');
        let rest = &code[i..];
        let base = if !starts_word {
            None
        } else if rest.starts_with("crate::") {
            Some((Vec::new(), "crate::".len()))
        } else if rest.starts_with("super::") {
            Some((here[..here.len().saturating_sub(1)].to_vec(), "super::".len()))
        } else if rest.starts_with("self::") {
            Some((here.clone(), "self::".len()))
        } else {
            // `child::…`: a path relative to this module.
            let word = ident(rest);
            (!word.is_empty() && rest[word.len()..].starts_with("::")).then(|| (here.clone(), 0))
        };
        let Some((mut path, skip)) = base else {
            i += 1;
            continue;
        };
        let mut j = i + skip;
        loop {
            let word = ident(&code[j..]);
            if word == "super" {
                path.pop();
            } else if !word.is_empty() {
                path.push(word.clone());
            }
            j += word.len();
            let group = if code[j..].starts_with("::{") {
                Some(j + 3)
            } else {
                (word.is_empty() && code[j..].starts_with('{')).then_some(j + 1)
            };
            if let Some(open) = group {
                let end = code[j..].find('}').map_or(code.len(), |e| j + e);
                for item in code[open..end].split(',') {
                    let mut p = path.clone();
                    p.push(ident(item.trim()));
                    paths.push(p);
                }
                j = end;
                break;
            }
            if code[j..].starts_with("::") && !word.is_empty() {
                j += 2;
            } else {
                break;
            }
        }
        paths.push(path);
        i = j.max(i + 1);
    }
    paths
}

/// `use` edges between the files of the crate under `src`, leaving out
/// those between a module and its own ancestors (a parent's `mod` and
/// re-exports, a child's use of its parent's items): a cycle among the
/// rest means two files that each need the other.
fn file_cycles(src: &std::path::Path) -> Vec<Vec<String>> {
    let texts = module_texts(src);
    let related = |a: &str, b: &str| a.is_empty() || b.is_empty() || a.starts_with(&format!("{b}::")) || b.starts_with(&format!("{a}::"));
    let mut edges: std::collections::BTreeMap<&str, BTreeSet<&str>> = std::collections::BTreeMap::new();
    for (module, code) in &texts {
        let targets = edges.entry(module).or_default();
        for path in named_paths(module, code) {
            let found = (0..=path.len()).rev().map(|k| path[..k].join("::")).find(|m| texts.contains_key(m));
            if let Some((m, _)) = found.as_ref().and_then(|m| texts.get_key_value(m))
                && m != module
                && !related(m, module)
            {
                targets.insert(m);
            }
        }
    }
    let mut cycles = Vec::new();
    let mut state: std::collections::BTreeMap<&str, u8> = std::collections::BTreeMap::new();
    fn visit<'a>(
        v: &'a str,
        edges: &std::collections::BTreeMap<&'a str, BTreeSet<&'a str>>,
        state: &mut std::collections::BTreeMap<&'a str, u8>,
        stack: &mut Vec<&'a str>,
        cycles: &mut Vec<Vec<String>>,
    ) {
        state.insert(v, 1);
        stack.push(v);
        for &w in &edges[v] {
            match state.get(w) {
                Some(1) => {
                    let from = stack.iter().position(|&s| s == w).unwrap();
                    cycles.push(stack[from..].iter().chain([&w]).map(|s| s.to_string()).collect());
                }
                Some(_) => {}
                None => visit(w, edges, state, stack, cycles),
            }
        }
        stack.pop();
        state.insert(v, 2);
    }
    for &v in edges.keys() {
        if !state.contains_key(v) {
            visit(v, &edges, &mut state, &mut Vec::new(), &mut cycles);
        }
    }
    cycles
}

#[test]
fn no_two_files_of_a_crate_import_each_other() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut sources = vec![root.join("src")];
    for entry in std::fs::read_dir(root.join("crates")).unwrap() {
        sources.push(entry.unwrap().path().join("src"));
    }
    let mut found = Vec::new();
    for src in &sources {
        for cycle in file_cycles(src) {
            found.push(format!("{}: {}", src.display(), cycle.join(" -> ")));
        }
    }
    assert!(found.is_empty(), "import cycles between files:\n{}", found.join("\n"));
}

#[test]
fn the_cycle_scan_sees_a_cycle_and_its_edges() {
    let dir = std::env::temp_dir().join(format!("alc-cycle-scan-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("api")).unwrap();
    std::fs::write(dir.join("lib.rs"), "pub mod api;\npub use api::b::B;\n").unwrap();
    std::fs::write(dir.join("api/mod.rs"), "pub mod a;\npub mod b;\npub use a::A;\n").unwrap();
    std::fs::write(dir.join("api/a.rs"), "use crate::api::b::B;\npub struct A(B);\n").unwrap();
    std::fs::write(dir.join("api/b.rs"), "use super::{a, c};\n// crate::api::a in a comment\npub struct B;\nfn f(_: a::A) {}\n").unwrap();
    std::fs::write(dir.join("api/c.rs"), "pub struct C;\n").unwrap();
    let cycles = file_cycles(&dir);
    assert_eq!(cycles.len(), 1, "{cycles:?}");
    assert!(cycles[0].contains(&"api::a".to_string()) && cycles[0].contains(&"api::b".to_string()), "{cycles:?}");
    std::fs::write(dir.join("api/b.rs"), "use super::c::C;\npub struct B(C);\n").unwrap();
    assert!(file_cycles(&dir).is_empty(), "{:?}", file_cycles(&dir));
    std::fs::remove_dir_all(&dir).unwrap();
}
