//! The bounded load test: 16 clients for 3 s on loopback against a server
//! with one job slot and a queue of two, so it must shed. Every call ends
//! served or shed, none in any other error; the figures are printed
//! (`cargo test --release --test load -- --nocapture`). The longer run with
//! peak memory is `cargo bench --bench load`.

use alc_test_support as support;

use alc_test_support::load;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_clients_for_a_fixed_time_are_served_or_shed_and_nothing_else() {
    let server = support::TestServer::start_with(alc::server::ServerConfig {
        max_concurrent_jobs: 1,
        queue: 2,
        ..Default::default()
    })
    .await;
    let mut slow = support::slow_request();
    // The default strategy: milliseconds per call, so the 3 s see many.
    slow.parameters.as_mut().unwrap().strategy = alc::proto::SelectionStrategy::Unspecified.into();
    let requests = [alc_scenarios::fig1_loop(), slow];
    let report = load::run_load(server.addr, &requests, 16, 3.0).await;
    println!("load: 16 clients for 3 s, jobs 1 queue 2: {}", report.summary());
    if let Some(peak) = load::peak_rss_mib() {
        println!("peak memory of the test process: {peak:.0} MiB");
    }
    assert_eq!(report.errors, 0, "calls failed with errors other than shedding");
    assert!(report.served > 0, "nothing was served");
    assert!(report.shed > 0, "16 clients on 3 slots were never shed: admission is not bounded");
    server.stop().await;
}
