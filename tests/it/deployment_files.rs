//! The deployment files in `docker/` agree with the binary and with each
//! other: every `ALC_*` variable they set is one `alc-server` reads, the
//! Kubernetes objects select the same pods, the probes check the port the
//! container serves, the grace periods leave room for the drain, Envoy
//! keeps each robot on one replica (consistent hashing on the header the
//! client sends), the memory limit holds the caches, and the metrics port
//! is served, exposed and announced for scraping. The Kubernetes files are
//! checked against the API's own schemas with `kubernetes-validate` (from
//! PyPI, installed once under `$CARGO_TARGET_TMPDIR`, or
//! `$ALC_KUBERNETES_VALIDATE` when set).
//! (No container engine or cluster runs here; `docker/buildah-scratch.sh`
//! runs the `FROM scratch` image for real.)

use serde_yaml_ng::Value;
use std::collections::BTreeSet;
use std::path::Path;

fn read(path: &str) -> String {
    let full = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    std::fs::read_to_string(&full).unwrap_or_else(|e| panic!("{}: {e}", full.display()))
}

fn yaml(path: &str) -> Value {
    serde_yaml_ng::from_str(&read(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The environment variables `alc-server --help` documents.
fn server_env_vars() -> BTreeSet<String> {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_alc-server")).arg("--help").output().unwrap();
    let help = String::from_utf8(out.stdout).unwrap();
    let vars: BTreeSet<String> = help.split("[env: ").skip(1).map(|s| s.split('=').next().unwrap().to_string()).collect();
    assert!(vars.contains("ALC_LISTEN"), "--help lists no environment variables: {help}");
    vars
}

/// Every `ALC_…` word in `text`.
fn alc_words(text: &str) -> BTreeSet<String> {
    text.split(|c: char| !(c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_'))
        .filter(|w| w.starts_with("ALC_") && w.len() > 4)
        .map(str::to_string)
        .collect()
}

#[test]
fn every_variable_the_files_and_readme_name_is_one_the_server_reads() {
    // ALC_LOG is read by the log filter, not by clap.
    let mut known = server_env_vars();
    known.insert("ALC_LOG".into());
    for file in ["docker/Dockerfile", "docker/Dockerfile.scratch", "docker/compose.yaml", "docker/k8s/deployment.yaml"] {
        for var in alc_words(&read(file)) {
            assert!(known.contains(&var), "{file} names {var}, which alc-server does not read (it reads {known:?})");
        }
    }
    // The README's configuration table documents exactly the server's
    // variables (other ALC_ words in the README belong to benches).
    let readme = read("README.md");
    let table: String = readme.lines().filter(|l| l.starts_with("| `--")).collect::<Vec<_>>().join("\n");
    let documented = alc_words(&table);
    known.remove("ALC_LOG");
    assert_eq!(documented, known, "the README's configuration table and `alc-server --help` disagree");
}

fn seconds(v: &Value) -> f64 {
    match v {
        Value::Number(n) => n.as_f64().unwrap(),
        Value::String(s) => s.trim_end_matches('s').parse().unwrap_or_else(|_| panic!("not seconds: {s}")),
        other => panic!("not seconds: {other:?}"),
    }
}

#[test]
fn kubernetes_objects_select_the_deployment_and_probe_its_grpc_port() {
    let deployment = yaml("docker/k8s/deployment.yaml");
    let service = yaml("docker/k8s/service.yaml");
    let hpa = yaml("docker/k8s/hpa.yaml");
    let pdb = yaml("docker/k8s/pdb.yaml");
    assert_eq!(deployment["kind"], "Deployment");
    let name = &deployment["metadata"]["name"];
    let labels = &deployment["spec"]["template"]["metadata"]["labels"];
    assert_eq!(&deployment["spec"]["selector"]["matchLabels"], labels, "the Deployment selects its own pods");
    assert_eq!(&service["spec"]["selector"], labels, "the Service selects the Deployment's pods");
    assert_eq!(&pdb["spec"]["selector"]["matchLabels"], labels, "the PodDisruptionBudget covers the Deployment's pods");
    assert_eq!(&hpa["spec"]["scaleTargetRef"]["name"], name);
    assert_eq!(hpa["spec"]["scaleTargetRef"]["kind"], "Deployment");
    let min_available = pdb["spec"]["minAvailable"].as_u64().unwrap();
    assert!(hpa["spec"]["minReplicas"].as_u64().unwrap() > min_available, "the PDB would block every drain");

    let pod = &deployment["spec"]["template"]["spec"];
    let container = &pod["containers"][0];
    let env: Vec<(String, String)> = container["env"]
        .as_sequence()
        .unwrap()
        .iter()
        .map(|e| (e["name"].as_str().unwrap().to_string(), e["value"].as_str().unwrap().to_string()))
        .collect();
    let var = |n: &str| env.iter().find(|(k, _)| k == n).map(|(_, v)| v.clone());
    let listen: std::net::SocketAddr = var("ALC_LISTEN").expect("ALC_LISTEN").parse().unwrap();
    let port = container["ports"][0]["containerPort"].as_u64().unwrap();
    assert_eq!(u64::from(listen.port()), port, "the container port is the one alc-server listens on");
    let port_name = &container["ports"][0]["name"];
    assert_eq!(&service["spec"]["ports"][0]["targetPort"], port_name);
    for probe in ["readinessProbe", "livenessProbe"] {
        assert_eq!(container[probe]["grpc"]["port"].as_u64(), Some(port), "{probe} checks the gRPC port");
    }
    assert_eq!(container["readinessProbe"]["grpc"]["service"], alc::server::SERVICE_NAME, "readiness follows the planner's status");
    let grace = var("ALC_GRACE_PERIOD").map_or(10.0, |g| g.parse().unwrap());
    assert!(seconds(&pod["terminationGracePeriodSeconds"]) > grace, "Kubernetes would SIGKILL before the drain ends");

    // The memory limit holds the planning budget and both state caches.
    let limit = bytes(container["resources"]["limits"]["memory"].as_str().expect("a memory limit"));
    let budget = var("ALC_MAX_MEMORY").map_or(limit / 4 * 3, |b| bytes(&b));
    let cache = |name: &str| var(name).map_or((256 << 20).min(limit / 16), |b| bytes(&b));
    let (maps, graphs) = (cache("ALC_MAP_CACHE_BYTES"), cache("ALC_GRAPH_CACHE_BYTES"));
    assert!(var("ALC_MAP_CACHE_BYTES").is_some() && var("ALC_GRAPH_CACHE_BYTES").is_some(), "the Deployment sets both cache sizes");
    assert!(maps > 0 && graphs > 0, "a zero cache makes every reference miss");
    assert!(
        budget + maps + graphs + (128 << 20) <= limit,
        "budget {budget} + caches {maps} + {graphs} leave less than 128 MiB of the {limit}-byte limit"
    );
}

/// Bytes of a Kubernetes quantity (`2Gi`, `512Mi`) or an alc-server size
/// (`128MiB`, `1048576`).
fn bytes(s: &str) -> u64 {
    let s = s.trim();
    let split = s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len());
    let (digits, unit) = s.split_at(split);
    let scale: u64 = match unit.trim_end_matches('B') {
        "" => 1,
        "Ki" | "K" => 1 << 10,
        "Mi" | "M" => 1 << 20,
        "Gi" | "G" => 1 << 30,
        other => panic!("unit {other:?} of {s:?}"),
    };
    digits.parse::<u64>().unwrap_or_else(|e| panic!("{s:?}: {e}")) * scale
}

#[test]
fn compose_and_dockerfiles_run_the_server_with_room_to_drain() {
    let compose = yaml("docker/compose.yaml");
    let alc = &compose["services"]["alc"];
    assert_eq!(alc["build"]["dockerfile"], "docker/Dockerfile");
    let grace = alc["environment"].get("ALC_GRACE_PERIOD").map_or(10.0, seconds);
    assert!(seconds(&alc["stop_grace_period"]) > grace, "compose would SIGKILL before the drain ends");
    assert!(alc["deploy"]["replicas"].as_u64().unwrap() >= 2);
    // Envoy routes to the compose service by its name.
    let envoy = read("docker/envoy.yaml");
    assert!(envoy.contains("address: alc"), "envoy.yaml does not resolve the `alc` service");
    for var in ["ALC_MAP_CACHE_BYTES", "ALC_GRAPH_CACHE_BYTES"] {
        if let Some(v) = alc["environment"].get(var) {
            assert!(bytes(v.as_str().expect("a string")) > 0, "{var}");
        }
    }

    let dockerfile = read("docker/Dockerfile");
    let entry = dockerfile.lines().find_map(|l| l.strip_prefix("ENTRYPOINT [\"")).expect("ENTRYPOINT").split('"').next().unwrap().to_string();
    assert!(dockerfile.contains(&format!("CMD [\"{entry}\", \"--health-check\"]")), "the health check runs the entrypoint's binary");
    assert!(dockerfile.contains("USER nonroot"), "runs as non-root");
    let scratch = read("docker/Dockerfile.scratch");
    assert!(scratch.contains("FROM scratch") && scratch.contains("USER 65532"), "scratch image, non-root");
}

/// The build stage of `docker/Dockerfile` copies every top-level path the
/// workspace needs: cargo reads all members' manifests (and checks their
/// declared targets exist) even to build `alc-server` alone.
#[test]
fn the_dockerfile_copies_the_whole_workspace() {
    let dockerfile = read("docker/Dockerfile");
    let copied: BTreeSet<&str> = dockerfile
        .lines()
        .filter_map(|l| l.strip_prefix("COPY "))
        .filter(|l| !l.starts_with("--from"))
        .flat_map(|l| {
            let words: Vec<&str> = l.split_whitespace().collect();
            words[..words.len() - 1].to_vec()
        })
        .collect();
    let manifest: toml_edit::DocumentMut = read("Cargo.toml").parse().expect("Cargo.toml is TOML");
    let mut needed: BTreeSet<String> = ["Cargo.toml", "Cargo.lock", "proto", "src", "tests", "examples"].map(String::from).into();
    for member in manifest["workspace"]["members"].as_array().expect("workspace members").iter() {
        needed.insert(member.as_str().unwrap().split('/').next().unwrap().to_string());
    }
    if manifest.get("bench").is_some() {
        needed.insert("benches".into());
    }
    needed.remove(".");
    for path in &needed {
        assert!(copied.contains(path.as_str()), "docker/Dockerfile does not COPY {path} (copies {copied:?})");
    }
}

/// Envoy hashes the header the client sends its robot id in onto a ring of
/// the replicas, so each robot keeps reaching the replica that holds its
/// state (references hit), and it still health-checks and retries.
#[test]
fn envoy_keeps_each_robot_on_one_replica() {
    let envoy = yaml("docker/envoy.yaml");
    let clusters = envoy["static_resources"]["clusters"].as_sequence().expect("clusters");
    let alc = clusters.iter().find(|c| c["name"] == "alc").expect("the alc cluster");
    assert_eq!(alc["lb_policy"], "RING_HASH", "consistent hashing over the replicas");
    assert!(alc["health_checks"][0]["grpc_health_check"].is_mapping(), "a replica failing its health check leaves the ring");

    let listeners = envoy["static_resources"]["listeners"].as_sequence().expect("listeners");
    let manager = &listeners[0]["filter_chains"][0]["filters"][0]["typed_config"];
    let routes = manager["route_config"]["virtual_hosts"][0]["routes"].as_sequence().expect("routes");
    assert!(!routes.is_empty());
    for route in routes {
        let action = &route["route"];
        assert_eq!(action["cluster"], "alc");
        let headers: Vec<&str> = action["hash_policy"]
            .as_sequence()
            .unwrap_or_else(|| panic!("route {:?} has no hash_policy", route["match"]))
            .iter()
            .filter_map(|p| p["header"]["header_name"].as_str())
            .collect();
        assert_eq!(headers, [alc_client::ROBOT_ID_HEADER], "the route hashes the robot id header the client sends");
        assert!(action["retry_policy"]["retry_on"].as_str().unwrap().contains("unavailable"));
    }
}

/// The port of a `[::]:PORT` listen address.
fn listen_port(addr: &str) -> u64 {
    u64::from(addr.parse::<std::net::SocketAddr>().unwrap_or_else(|e| panic!("{addr:?}: {e}")).port())
}

/// Every pod serves metrics on one port, which the container exposes under
/// the name `metrics`, the Service names, the pod's `prometheus.io`
/// annotations announce, and the images and compose set and expose.
#[test]
fn the_metrics_port_is_served_exposed_and_announced_for_scraping() {
    let deployment = yaml("docker/k8s/deployment.yaml");
    let template = &deployment["spec"]["template"];
    let container = &template["spec"]["containers"][0];
    let listen = container["env"]
        .as_sequence()
        .unwrap()
        .iter()
        .find(|e| e["name"] == "ALC_METRICS_LISTEN")
        .and_then(|e| e["value"].as_str())
        .expect("the Deployment sets ALC_METRICS_LISTEN");
    let port = listen_port(listen);
    let ports = container["ports"].as_sequence().unwrap();
    let named = ports.iter().find(|p| p["name"] == "metrics").expect("a container port named metrics");
    assert_eq!(named["containerPort"].as_u64(), Some(port), "the metrics container port is the one alc-server listens on");
    let annotations = &template["metadata"]["annotations"];
    assert_eq!(annotations["prometheus.io/scrape"], "true");
    assert_eq!(annotations["prometheus.io/port"].as_str(), Some(port.to_string().as_str()));
    assert_eq!(annotations["prometheus.io/path"], "/metrics");
    let service = yaml("docker/k8s/service.yaml");
    let service_ports = service["spec"]["ports"].as_sequence().unwrap();
    assert!(service_ports.iter().any(|p| p["targetPort"] == "metrics" && p["port"].as_u64() == Some(port)), "{service_ports:?}");

    let compose = yaml("docker/compose.yaml");
    assert_eq!(compose["services"]["alc"]["environment"]["ALC_METRICS_LISTEN"].as_str().map(listen_port), Some(port));
    for file in ["docker/Dockerfile", "docker/Dockerfile.scratch"] {
        let text = read(file);
        let exposed: Vec<u64> = text
            .lines()
            .filter_map(|l| l.strip_prefix("EXPOSE "))
            .flat_map(|l| l.split_whitespace().map(|p| p.parse::<u64>().unwrap()))
            .collect();
        assert!(exposed.contains(&port), "{file} does not EXPOSE {port}: {exposed:?}");
        let set = text.lines().filter(|l| l.starts_with("ENV ")).flat_map(|l| l.split_whitespace()).find_map(|w| w.strip_prefix("ALC_METRICS_LISTEN="));
        assert_eq!(set.map(listen_port), Some(port), "{file}");
    }
}

/// `kubernetes-validate`'s command, installed once per test process (see
/// the module comment); panics with what to install when it cannot be.
fn kubernetes_validate() -> std::process::Command {
    use std::process::Command;
    if let Some(exe) = std::env::var_os("ALC_KUBERNETES_VALIDATE") {
        return Command::new(exe);
    }
    const PACKAGE: &str = "kubernetes-validate==1.37.0";
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("kubernetes-validate-1.37.0");
    let command = |dir: &Path| {
        let mut c = Command::new("python3");
        c.args(["-m", "kubernetes_validate"]).env("PYTHONPATH", dir);
        c
    };
    let works = |dir: &Path| command(dir).arg("--version").output().is_ok_and(|o| o.status.success());
    if !works(&dir) {
        // Installed into a directory of its own, then renamed into place:
        // a concurrent test process never sees a half-made one.
        let tmp = dir.with_extension(format!("tmp-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let pip = Command::new("python3")
            .args(["-m", "pip", "install", "--disable-pip-version-check", "--quiet", "--no-warn-script-location", "--target"])
            .arg(&tmp)
            .arg(PACKAGE)
            .output()
            .unwrap_or_else(|e| panic!("python3 did not start ({e}): kubernetes-validate needs Python 3 with pip"));
        assert!(
            pip.status.success(),
            "pip install {PACKAGE} failed (Python 3 with pip and PyPI are needed, or set ALC_KUBERNETES_VALIDATE):\n{}",
            String::from_utf8_lossy(&pip.stderr)
        );
        if std::fs::rename(&tmp, &dir).is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        assert!(works(&dir), "{PACKAGE} was installed into {} but does not run", dir.display());
    }
    command(&dir)
}

/// The Kubernetes files are valid objects of the API (strict: no unknown
/// field) for the oldest version the Deployment supports (gRPC probes
/// are GA since 1.27), and the validator does reject a broken one.
#[test]
fn kubernetes_files_validate_against_the_api_schemas() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files: Vec<_> = ["deployment", "service", "hpa", "pdb"].iter().map(|f| root.join(format!("docker/k8s/{f}.yaml"))).collect();
    for version in ["1.27.0", "1.33.0"] {
        let out = kubernetes_validate().args(["--strict", "--kubernetes-version", version]).args(&files).output().expect("kubernetes-validate");
        assert!(
            out.status.success(),
            "against Kubernetes {version}:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // A misspelt field in the container: the same check fails.
    let broken = read("docker/k8s/deployment.yaml").replace("containerPort: 9464", "containerPrt: 9464");
    assert!(broken.contains("containerPrt"), "the Deployment no longer has the metrics port this check breaks");
    let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("broken-deployment-{}.yaml", std::process::id()));
    std::fs::write(&path, broken).unwrap();
    let out = kubernetes_validate().args(["--strict", "--kubernetes-version", "1.33.0"]).arg(&path).output().expect("kubernetes-validate");
    let _ = std::fs::remove_file(&path);
    assert!(!out.status.success(), "a misspelt field passed: {}", String::from_utf8_lossy(&out.stdout));
}

/// The markdown files of the manual: the README, CHANGELOG.md and every
/// page under docs/.
fn manual_pages() -> Vec<std::path::PathBuf> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pages = vec![root.join("README.md"), root.join("CHANGELOG.md")];
    let mut dirs = vec![root.join("docs")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "md") {
                pages.push(path);
            }
        }
    }
    pages
}

/// The targets of a markdown text's inline links and images
/// (`[text](target)`, `![alt](target "title")`), outside code.
fn link_targets(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // Inline code spans hold no links.
        let prose: String = line.split('`').step_by(2).collect::<Vec<_>>().join(" ");
        let mut rest = prose.as_str();
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            let target = after[..end].split_whitespace().next().unwrap_or("");
            out.push(target.trim_matches(['<', '>']).to_string());
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_relative_link_of_the_readme_and_docs_resolves() {
    let pages = manual_pages();
    assert!(pages.len() > 3, "docs/ has pages: {pages:?}");
    let mut broken = Vec::new();
    let mut checked = 0;
    for page in &pages {
        let text = std::fs::read_to_string(page).unwrap();
        for target in link_targets(&text) {
            if target.is_empty() || target.starts_with('#') || target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let file = target.split('#').next().unwrap();
            checked += 1;
            if !page.parent().unwrap().join(file).exists() {
                broken.push(format!("{}: {target}", page.display()));
            }
        }
    }
    assert!(checked > 10, "only {checked} relative links found: the scan is broken");
    assert!(broken.is_empty(), "links to files that do not exist:\n{}", broken.join("\n"));
}

#[test]
fn the_link_scan_finds_links_and_skips_code() {
    let text = "see [a](docs/a.md#x) and ![p](b.svg \"t\")\n`[no](c.md)`\n```\n[no](d.md)\n```\n[e](<e.md>)";
    assert_eq!(link_targets(text), ["docs/a.md#x", "b.svg", "e.md"]);
}
