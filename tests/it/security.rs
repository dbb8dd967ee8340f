//! TLS, mutual TLS and the bearer token, with certificates generated at test
//! time by rcgen: accepted with the right credentials, refused without.

use alc_test_support as support;

use alc::proto::active_loop_closure_client::ActiveLoopClosureClient;
use alc::server::{ServerConfig, TlsFiles};
use support::TestServer;
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

struct Pki {
    ca_pem: String,
    issuer: CertifiedIssuer<'static, KeyPair>,
}

impl Pki {
    fn new() -> Self {
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        let issuer = CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap();
        Self { ca_pem: issuer.pem(), issuer }
    }

    /// A certificate and key for `names`, signed by this CA.
    fn leaf(&self, names: &[&str]) -> (String, String) {
        let key = KeyPair::generate().unwrap();
        let params = CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        (cert.pem(), key.serialize_pem())
    }
}

async fn tls_channel(server: &TestServer, ca: &str, identity: Option<&(String, String)>) -> Result<Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca)).domain_name("localhost");
    if let Some((cert, key)) = identity {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    Channel::from_shared(format!("https://{}", server.addr)).unwrap().tls_config(tls)?.connect().await
}

async fn plan(channel: Channel) -> Result<(), tonic::Status> {
    ActiveLoopClosureClient::new(channel).compute_target(alc_scenarios::fig1_loop()).await.map(|_| ())
}

/// Whether a connection attempt ended without a plan: the handshake failed,
/// or the call on the connection did.
async fn refused(connection: Result<Channel, tonic::transport::Error>) -> bool {
    match connection {
        Err(_) => true,
        Ok(c) => plan(c).await.is_err(),
    }
}

#[tokio::test]
async fn tls_serves_verified_clients_and_plaintext_is_refused() {
    let pki = Pki::new();
    let (cert, key) = pki.leaf(&["localhost"]);
    let tls = TlsFiles { cert: cert.into_bytes(), key: key.into_bytes(), client_ca: None };
    let server = TestServer::start_with(ServerConfig { tls: Some(tls), ..Default::default() }).await;
    plan(tls_channel(&server, &pki.ca_pem, None).await.expect("TLS handshake")).await.expect("planned over TLS");
    // A client that trusts another CA refuses the server.
    let other = Pki::new();
    assert!(refused(tls_channel(&server, &other.ca_pem, None).await).await, "a client trusting another CA got through");
    // Plaintext against the TLS port fails.
    let plain = Channel::from_shared(format!("http://{}", server.addr)).unwrap().connect().await;
    assert!(refused(plain).await, "plaintext was served on the TLS port");
    server.stop().await;
}

#[tokio::test]
async fn mutual_tls_requires_a_client_certificate_from_the_ca() {
    let pki = Pki::new();
    let (cert, key) = pki.leaf(&["localhost"]);
    let tls = TlsFiles { cert: cert.into_bytes(), key: key.into_bytes(), client_ca: Some(pki.ca_pem.clone().into_bytes()) };
    let server = TestServer::start_with(ServerConfig { tls: Some(tls), ..Default::default() }).await;
    let client = pki.leaf(&["robot-7"]);
    plan(tls_channel(&server, &pki.ca_pem, Some(&client)).await.expect("mTLS handshake")).await.expect("planned");
    for identity in [None, Some(Pki::new().leaf(&["intruder"]))] {
        let attempt = tls_channel(&server, &pki.ca_pem, identity.as_ref()).await;
        assert!(refused(attempt).await, "a client without a certificate from the CA got through");
    }
    server.stop().await;
}

#[tokio::test]
async fn the_bearer_token_guards_planning_but_not_health() {
    let server = TestServer::start_with(ServerConfig { auth_token: Some("s3cret-fleet".into()), ..Default::default() }).await;
    let channel = server.channel().await;
    let call = |token: Option<&str>| {
        let channel = channel.clone();
        let token = token.map(str::to_string);
        async move {
            let mut request = tonic::Request::new(alc_scenarios::fig1_loop());
            if let Some(t) = token {
                request.metadata_mut().insert("authorization", t.parse().unwrap());
            }
            ActiveLoopClosureClient::new(channel).compute_target(request).await.map(|_| ())
        }
    };
    for bad in [None, Some("Bearer wrong"), Some("s3cret-fleet"), Some("Bearer s3cret-flee"), Some("Bearer s3cret-fleet2")] {
        let status = call(bad).await.expect_err("refused");
        assert_eq!(status.code(), Code::Unauthenticated, "{bad:?}");
    }
    call(Some("Bearer s3cret-fleet")).await.expect("accepted with the token");
    let health = HealthClient::new(channel.clone()).check(HealthCheckRequest { service: String::new() }).await;
    assert!(health.is_ok(), "probes need no token");
    server.stop().await;
}

/// With TLS on, a separate plaintext port serves health alone, for probes
/// that cannot speak TLS; it reports the planner's status and serves
/// nothing else.
#[tokio::test]
async fn a_tls_server_answers_plaintext_health_probes_on_its_health_port() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let pki = Pki::new();
    let (cert, key) = pki.leaf(&["localhost"]);
    let config = ServerConfig { tls: Some(TlsFiles { cert: cert.into_bytes(), key: key.into_bytes(), client_ca: None }), ..Default::default() };
    let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (health_listener, health_addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(async move {
        alc::server::serve_with_health(listener, Some(health_listener), &config, async {
            let _ = stopped.await;
        })
        .await
    });
    let plain = Channel::from_shared(format!("http://{health_addr}")).unwrap().connect().await.expect("plaintext health port");
    let status = HealthClient::new(plain.clone())
        .check(HealthCheckRequest { service: alc::server::SERVICE_NAME.into() })
        .await
        .expect("health over plaintext")
        .into_inner()
        .status;
    assert_eq!(status, ServingStatus::Serving as i32);
    let planning = plan(plain).await.expect_err("the health port serves no planning");
    assert_eq!(planning.code(), Code::Unimplemented);
    let main_port = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await;
    assert!(refused(main_port).await, "plaintext was served on the TLS port");
    let _ = stop.send(());
    server.await.unwrap().expect("server");
    let after = Channel::from_shared(format!("http://{health_addr}")).unwrap().connect().await;
    assert!(after.is_err(), "the health port outlived the server");
}

/// The token is checked before admission: with one job slot and no queue,
/// a slow authenticated call in flight and a flood of calls without the
/// token, the flood gets UNAUTHENTICATED (never RESOURCE_EXHAUSTED: it
/// takes no slot), and once the slot is free again authenticated calls
/// are served while the flood goes on, none shed because of it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_without_the_token_take_no_job_or_queue_slot() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    const TOKEN: &str = "fleet-token";
    let config = ServerConfig {
        auth_token: Some(TOKEN.into()),
        max_concurrent_jobs: 1,
        queue: 0,
        // Ends the slow call below (the server's deadline: no race with
        // the client's own timer).
        default_deadline: Some(std::time::Duration::from_millis(1500)),
        ..Default::default()
    };
    let server = TestServer::start_with(config).await;
    let channel = server.channel().await;
    let client = || ActiveLoopClosureClient::new(channel.clone()).max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES);
    let authenticated = |message: alc::proto::ComputeTargetRequest| {
        let mut r = tonic::Request::new(message);
        r.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
        r
    };
    let light = alc_scenarios::fig1_loop();

    // A slow authenticated call takes the only slot, for at most 1.5 s.
    let slow_request = support::slow_request();
    let start_slow = || {
        let r = authenticated(slow_request.clone());
        let mut c = client();
        tokio::spawn(async move { c.compute_target(r).await })
    };
    let mut slow = start_slow();
    // The slot is taken once an authenticated call is shed. (A probe may
    // take the slot first and get the slow call shed: then it starts
    // again.)
    let mut busy = false;
    for _ in 0..500 {
        if slow.is_finished() {
            slow = start_slow();
        }
        match client().compute_target(authenticated(light.clone())).await {
            Err(s) if s.code() == Code::ResourceExhausted => {
                busy = true;
                break;
            }
            _ => tokio::time::sleep(std::time::Duration::from_millis(10)).await,
        }
    }
    assert!(busy, "the slow call never took the slot");
    let flood: Vec<_> = (0..64)
        .map(|_| {
            let mut c = client();
            let r = light.clone();
            tokio::spawn(async move { c.compute_target(r).await })
        })
        .collect();
    for call in flood {
        let status = call.await.unwrap().expect_err("no token");
        assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    }
    let status = slow.await.unwrap().expect_err("ended by its deadline");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("--default-deadline"), "{}", status.message());

    // Wait for the slot to be free (the cancelled planning may hold it
    // until it stops), then flood from six tasks while authenticated calls
    // go one after another: each must be served.
    let mut free = false;
    for _ in 0..500 {
        if client().compute_target(authenticated(light.clone())).await.is_ok() {
            free = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    assert!(free, "the slot never came free");
    let stop = Arc::new(AtomicBool::new(false));
    let refused = Arc::new(AtomicUsize::new(0));
    let flooders: Vec<_> = (0..6)
        .map(|_| {
            let (stop, refused, mut c, r) = (stop.clone(), refused.clone(), client(), light.clone());
            tokio::spawn(async move {
                while !stop.load(Ordering::Relaxed) {
                    let status = c.compute_target(r.clone()).await.expect_err("no token");
                    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
                    refused.fetch_add(1, Ordering::Relaxed);
                }
            })
        })
        .collect();
    let before = refused.load(Ordering::Relaxed);
    for i in 0..30 {
        client().compute_target(authenticated(light.clone())).await.unwrap_or_else(|s| panic!("call {i} during the flood: {s:?}"));
    }
    let during = refused.load(Ordering::Relaxed) - before;
    stop.store(true, Ordering::Relaxed);
    for f in flooders {
        f.await.expect("flooder");
    }
    assert!(during >= 30, "the flood hardly ran alongside the authenticated calls ({during} calls)");
    server.stop().await;
}
