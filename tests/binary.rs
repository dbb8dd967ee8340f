//! The `alc-server` binary: listens where told, serves health, and exits
//! cleanly on SIGTERM.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};

/// Starts the binary and returns it with the address it logged.
fn start(args: &[&str], env: &[(&str, &str)]) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_alc-server"))
        .args(args)
        .envs(env.iter().copied())
        .env("ALC_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn alc-server");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    loop {
        let Ok(line) = rx.recv_timeout(Duration::from_secs(30)) else {
            let _ = child.kill();
            let _ = child.wait();
            panic!("alc-server did not log its address within 30 s");
        };
        if let Some((_, addr)) = line.split_once("listening on ") {
            let addr = addr.trim().to_string();
            // Keep draining stderr so the child never blocks on a full pipe.
            std::thread::spawn(move || while rx.recv().is_ok() {});
            return (child, addr);
        }
    }
}

async fn health(addr: &str) -> i32 {
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
    let mut client = HealthClient::new(channel);
    client.check(HealthCheckRequest { service: "alc.v1.ActiveLoopClosure".into() }).await.unwrap().into_inner().status
}

async fn terminate(child: &mut Child) {
    let status = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().expect("kill");
    assert!(status.success());
    for _ in 0..300 {
        if let Some(code) = child.try_wait().unwrap() {
            assert!(code.success(), "alc-server exited with {code}");
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let _ = child.kill();
    panic!("alc-server did not exit within 6 s of SIGTERM");
}

#[tokio::test]
async fn listens_on_flag_address_and_stops_on_sigterm() {
    let (mut child, addr) = start(&["--listen", "127.0.0.1:0"], &[]);
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    assert_eq!(health(&addr).await, ServingStatus::Serving as i32);
    terminate(&mut child).await;
}

#[tokio::test]
async fn listens_on_environment_address() {
    let (mut child, addr) = start(&[], &[("ALC_LISTEN", "127.0.0.1:0")]);
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    assert_eq!(health(&addr).await, ServingStatus::Serving as i32);
    terminate(&mut child).await;
}

#[tokio::test]
async fn a_client_holding_its_connection_cannot_delay_exit_beyond_the_grace_period() {
    let (mut child, addr) = start(&["--listen", "127.0.0.1:0", "--grace-period", "0.5"], &[]);
    // The channel stays open, and this thread blocks so its runtime never
    // answers the server's GOAWAY.
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut client = HealthClient::new(channel.clone());
    client.check(HealthCheckRequest { service: String::new() }).await.unwrap();
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let started = std::time::Instant::now();
    let code = loop {
        if let Some(code) = child.try_wait().unwrap() {
            break code;
        }
        assert!(started.elapsed() < Duration::from_secs(20), "alc-server ignored its grace period");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(code.success(), "{code}");
    drop(channel);
}

#[test]
fn rejects_a_bad_listen_address_with_a_clear_message() {
    let out = Command::new(env!("CARGO_BIN_EXE_alc-server")).args(["--listen", "not-an-address"]).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--listen"), "{stderr}");
}
