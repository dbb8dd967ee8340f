//! The adversarial bench: every request shape of `alc_test_support::adversarial`
//! at full scale, each against a fresh `alc-server` binary (`--max-jobs 2`,
//! default limits, 64 MiB messages) under an address-space limit, with a
//! 1 s client deadline. Prints a markdown table and exits non-zero, listing
//! the violations, when a shape breaks a floor of the issue:
//!
//! - peak RSS ≤ 30 × request bytes + 64 MiB;
//! - `alc_jobs_running` back to 0 within 100 ms of the deadline (or of the
//!   answer, for calls answered before it);
//! - the server survives (answers its health check after the call) and the
//!   status is one the shape may end with.
//!
//! ```text
//! cargo bench --bench adversarial
//! cargo bench --bench adversarial -- --scale 0.1 --shape maze
//! cargo bench --bench adversarial -- --no-prlimit --shape edges
//! cargo bench --bench adversarial -- --shape neighbor --deadline 5    # the shape given time
//! ALC_SERVER_BIN=path/to/alc-server cargo bench --bench adversarial   # another build, same shapes
//! ```

use alc_test_support::adversarial;

use clap::Parser;

#[derive(Parser, Debug)]
struct Args {
    /// Scale factor of every shape (1: the full shapes).
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Only the shapes whose name contains this.
    #[arg(long)]
    shape: Option<String>,
    /// The client's deadline of every shape, in seconds, instead of the
    /// shape's own (1 s; 10 s for the refusals): a longer one shows what a
    /// shape refused for its deadline answers given the time.
    #[arg(long)]
    deadline: Option<f64>,
    /// Run the servers without the address-space limit, to see what the
    /// shapes cost unbounded.
    #[arg(long)]
    no_prlimit: bool,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let shapes: Vec<_> = adversarial::shapes()
        .into_iter()
        .filter(|s| args.shape.as_deref().is_none_or(|f| s.name.contains(f)))
        .map(|s| adversarial::Shape { deadline: args.deadline.map_or(s.deadline, std::time::Duration::from_secs_f64), ..s })
        .collect();
    println!(
        "adversarial: scale {}, server --max-jobs 2 under prlimit --as = {} × request bytes + {} MiB; \
         floors: peak RSS <= {} × request bytes + {} MiB, jobs free within {} ms",
        args.scale,
        adversarial::AS_PER_REQUEST_BYTE,
        adversarial::AS_BASE >> 20,
        adversarial::AS_PER_REQUEST_BYTE,
        adversarial::RSS_BASE >> 20,
        adversarial::JOBS_FREE_WITHIN.as_millis()
    );
    let mut measurements = Vec::new();
    let mut violations = Vec::new();
    for shape in &shapes {
        let m = runtime.block_on(adversarial::run_limited(shape, args.scale, !args.no_prlimit));
        eprintln!(
            "{}: {:?} in {} ms, {} bytes, peak RSS {} MiB",
            m.shape,
            m.code,
            m.elapsed.as_millis(),
            m.request_bytes,
            adversarial::mib(m.peak_rss)
        );
        violations.extend(m.violations(shape.expected));
        measurements.push(m);
    }
    println!();
    print!("{}", adversarial::table(&measurements));
    if violations.is_empty() {
        println!("\nall floors hold");
        std::process::ExitCode::SUCCESS
    } else {
        println!("\n{} violation(s):", violations.len());
        for v in &violations {
            println!("- {v}");
        }
        std::process::ExitCode::FAILURE
    }
}
