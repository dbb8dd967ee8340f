//! Prometheus metrics, served on a separate HTTP port (`--metrics-listen`),
//! with the official `prometheus-client` crate, in the format the scraper
//! asks for (see [`Format`]).
//!
//! | metric | type | labels | meaning |
//! | --- | --- | --- | --- |
//! | `alc_requests_total` | counter | `method`, `code` | every call to the planning service, by its canonical gRPC code (`OK`, `INVALID_ARGUMENT`, …), counted by the server's outermost layer when the answer is sent: also those refused before planning (`UNAUTHENTICATED`, `RESOURCE_EXHAUSTED` when shed or over a size limit, `UNAVAILABLE` during the drain, `DEADLINE_EXCEEDED`, `OUT_OF_RANGE`, `INTERNAL` for undecodable bytes, `UNIMPLEMENTED` with `method="unknown"`), and `CANCELLED` when the client went away; health and reflection calls are not counted |
//! | `alc_request_duration_seconds` | histogram | `method` | the same calls, from their arrival at the server's outermost layer to the end of their answer (its trailers) |
//! | `alc_request_queue_seconds` | histogram | `method` | from arrival until the call gets a planning worker slot (calls that never get one are not in it) |
//! | `alc_request_decode_seconds` | histogram | `method` | from the worker slot until the handler starts: reading, decompressing, scanning and decoding the request |
//! | `alc_shed_total` | counter | | calls refused with RESOURCE_EXHAUSTED because every worker was busy and the queue full |
//! | `alc_jobs_running` | gauge | | planning jobs running now |
//! | `alc_queue_depth` | gauge | | planning calls admitted and waiting for a worker |
//! | `alc_state_cache_lookups_total` | counter | `kind` (`map`, `graph`), `result` (`hit`, `miss`) | references to a map or graph state, by whether the server held it |
//! | `alc_state_cache_bytes` | gauge | `kind` | bytes the state cache holds (at most `--map-cache-bytes`, `--graph-cache-bytes`) |
//! | `alc_state_cache_entries` | gauge | `kind` | entries the state cache holds |
//! | `alc_state_cache_evictions_total` | counter | `kind` | entries evicted, least recently used first |
//! | `process_cpu_seconds_total`, `process_resident_memory_bytes`, `process_virtual_memory_bytes`, `process_open_fds`, `process_max_fds`, `process_start_time_seconds`, `process_threads` | counter, gauges | | the standard process metrics (as Prometheus' Go client defines them), read at each scrape (from /proc on Linux) by the `metrics-process` crate |

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, EncodeMetric};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::{ConstGauge, Gauge};
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use std::time::Instant;

/// The canonical name of a gRPC status code, as the gRPC specification
/// (`doc/statuscodes.md`) and every other gRPC implementation spell it:
/// `OK`, `INVALID_ARGUMENT`, `DEADLINE_EXCEEDED`, …, for the `code` label
/// and the `finished` log line.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CallLabels {
    method: &'static str,
    code: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct EncodingLabels {
    encoding: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct LookupLabels {
    kind: &'static str,
    result: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct KindLabels {
    kind: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct MethodLabels {
    method: &'static str,
}

/// The families of one registry, and the two counts its gauges are read
/// from at each scrape.
struct Families {
    registry: Registry,
    requests: Family<CallLabels, Counter>,
    durations: Family<MethodLabels, Histogram>,
    queue_waits: Family<MethodLabels, Histogram>,
    decodes: Family<MethodLabels, Histogram>,
    shed: Counter,
    running: Gauge,
    queued: Gauge,
    compressed: Family<EncodingLabels, Counter>,
    compressed_bytes: Family<EncodingLabels, Counter>,
    decompressed_bytes: Family<EncodingLabels, Counter>,
    lookups: Family<LookupLabels, Counter>,
    cache_bytes: Family<KindLabels, Gauge>,
    cache_entries: Family<KindLabels, Gauge>,
    evictions: Family<KindLabels, Counter>,
    /// Calls admitted past load shedding and not yet answered.
    admitted: Arc<AtomicUsize>,
    /// Planning jobs running now, on the blocking pool.
    running_jobs: Arc<AtomicUsize>,
    /// The series every call counts in, by method and code.
    handles: Handles,
}

/// The methods the server labels calls with (`method_of` in the server's
/// layers), in the order of [`Handles`]' arrays.
const METHODS: [&str; 4] = ["ComputeTarget", "ShouldTrigger", "CalibrateLoopClosure", "unknown"];

/// The request encodings, in the order of [`Handles::compressed`].
const ENCODINGS: [&str; 2] = ["gzip", "zstd"];

/// Handles of the series every call counts in, each taken from its family
/// the first time a call counts in it and kept: a call then looks up no
/// labels (a hash and a lock per series). Taken on first use, as the
/// family itself creates a series, so `/metrics` lists the same series.
#[derive(Default)]
struct Handles {
    requests: [[OnceLock<Counter>; 17]; METHODS.len()],
    durations: [OnceLock<Histogram>; METHODS.len()],
    queue_waits: [OnceLock<Histogram>; METHODS.len()],
    decodes: [OnceLock<Histogram>; METHODS.len()],
    /// Requests, bytes sent and bytes decompressed, by encoding.
    compressed: [[OnceLock<Counter>; 3]; ENCODINGS.len()],
}

/// The handle in `slot`, taken from `family` under `labels` on first use.
fn handle<'a, L: Clone + std::hash::Hash + Eq, M: Clone, C: prometheus_client::metrics::family::MetricConstructor<M>>(
    slot: Option<&'a OnceLock<M>>,
    family: &Family<L, M, C>,
    labels: L,
) -> std::borrow::Cow<'a, M> {
    match slot {
        Some(slot) => std::borrow::Cow::Borrowed(slot.get_or_init(|| family.get_or_create(&labels).clone())),
        // A label outside the arrays: looked up.
        None => std::borrow::Cow::Owned(family.get_or_create(&labels).clone()),
    }
}

/// One server's metrics: a `prometheus-client` registry with the families
/// above. Clones share it. Each server gets its own
/// ([`crate::server::ServerConfig::metrics`]), so that servers in one
/// process (tests, the simulator's in-process server) count apart; `GET
/// /metrics` ([`serve`]) renders one of them.
#[derive(Clone)]
pub struct Metrics(Arc<Families>);

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").field("running_jobs", &self.running_jobs()).finish_non_exhaustive()
    }
}

/// Two handles are equal when they share one registry.
impl PartialEq for Metrics {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Histograms of seconds per method: 0.1 ms to ~3.3 s in 16 doublings for
/// the queue and decoding, 0.5 ms to ~16 s for whole calls.
fn seconds_family(first: f64) -> Family<MethodLabels, Histogram> {
    let constructor: fn() -> Histogram = if first < 0.0005 {
        || Histogram::new(exponential_buckets(0.0001, 2.0, 16))
    } else {
        || Histogram::new(exponential_buckets(0.0005, 2.0, 16))
    };
    Family::new_with_constructor(constructor)
}

impl Metrics {
    /// A new registry with every family at zero.
    pub fn new() -> Self {
        let mut registry = Registry::default();
        let requests = Family::<CallLabels, Counter>::default();
        let (durations, queue_waits, decodes) = (seconds_family(0.0005), seconds_family(0.0001), seconds_family(0.0001));
        let (shed, running, queued) = (Counter::default(), Gauge::default(), Gauge::default());
        registry.register("alc_requests", "Calls to the planning service by method and canonical gRPC code, refused ones included", requests.clone());
        registry.register(
            "alc_request_duration_seconds",
            "Call time from arrival at the server to the end of the answer, seconds",
            durations.clone(),
        );
        registry.register("alc_request_queue_seconds", "Time from arrival until a planning worker slot, seconds", queue_waits.clone());
        registry.register(
            "alc_request_decode_seconds",
            "Time from the worker slot until the handler starts (reading, decompressing and decoding the request), seconds",
            decodes.clone(),
        );
        registry.register("alc_shed", "Calls refused because every worker was busy and the queue full", shed.clone());
        registry.register("alc_jobs_running", "Planning jobs running now", running.clone());
        registry.register("alc_queue_depth", "Planning calls admitted and waiting for a worker", queued.clone());
        let (compressed, compressed_bytes, decompressed_bytes) = (Family::default(), Family::default(), Family::default());
        registry.register("alc_compressed_requests", "Planning requests received compressed, by grpc-encoding", compressed.clone());
        registry.register("alc_compressed_request_bytes", "Bytes of compressed planning requests as received", compressed_bytes.clone());
        registry.register("alc_decompressed_request_bytes", "Bytes of those requests once decompressed", decompressed_bytes.clone());
        let (lookups, cache_bytes, cache_entries, evictions) = (Family::default(), Family::default(), Family::default(), Family::default());
        registry.register("alc_state_cache_lookups", "References to a cached map or graph state, by kind and result", lookups.clone());
        registry.register("alc_state_cache_bytes", "Bytes held by the state cache, by kind", cache_bytes.clone());
        registry.register("alc_state_cache_entries", "Entries held by the state cache, by kind", cache_entries.clone());
        registry.register("alc_state_cache_evictions", "State cache entries evicted, least recently used first", evictions.clone());
        registry.register_collector(Box::new(ProcessMetrics));
        Self(Arc::new(Families {
            registry,
            requests,
            durations,
            queue_waits,
            decodes,
            shed,
            running,
            queued,
            compressed,
            compressed_bytes,
            decompressed_bytes,
            lookups,
            cache_bytes,
            cache_entries,
            evictions,
            admitted: Arc::default(),
            running_jobs: Arc::default(),
            handles: Handles::default(),
        }))
    }
}

/// The standard process metrics, read at each scrape by `metrics-process`
/// (a port of Prometheus' Go client's process collector: /proc on Linux,
/// the system's own calls elsewhere). A value the platform cannot give is
/// left out; so are the "unlimited" (0) maxima.
#[derive(Debug)]
struct ProcessMetrics;

impl Collector for ProcessMetrics {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let m = metrics_process::collector::collect();
        if let Some(cpu) = m.cpu_seconds_total {
            let c = ConstCounter::new(cpu);
            c.encode(encoder.encode_descriptor("process_cpu_seconds", "Total user and system CPU time spent in seconds.", None, c.metric_type())?)?;
        }
        let gauges = [
            ("process_resident_memory_bytes", "Resident memory size in bytes.", m.resident_memory_bytes),
            ("process_virtual_memory_bytes", "Virtual memory size in bytes.", m.virtual_memory_bytes),
            ("process_virtual_memory_max_bytes", "Maximum amount of virtual memory available in bytes.", m.virtual_memory_max_bytes.filter(|&v| v > 0)),
            ("process_open_fds", "Number of open file descriptors.", m.open_fds),
            ("process_max_fds", "Maximum number of open file descriptors.", m.max_fds.filter(|&v| v > 0)),
            ("process_start_time_seconds", "Start time of the process since unix epoch in seconds.", m.start_time_seconds),
            ("process_threads", "Number of OS threads in the process.", m.threads),
        ];
        for (name, help, value) in gauges {
            if let Some(v) = value {
                let g = ConstGauge::new(v as f64);
                g.encode(encoder.encode_descriptor(name, help, None, g.metric_type())?)?;
            }
        }
        Ok(())
    }
}

/// One call to the server, from its arrival at the outermost layer (which
/// creates it, see `Observe` in the server) to the end of its answer, when
/// it is counted, exactly once.
#[derive(Debug)]
pub(crate) struct CallRecord {
    metrics: Metrics,
    method: &'static str,
    /// Counted in `alc_requests_total` (planning calls; not health or
    /// reflection).
    counted: bool,
    arrived: Instant,
    /// When the call got a planning worker slot.
    left_queue: OnceLock<Instant>,
    /// What the planning handler recorded: its code and when it started.
    handled: Mutex<Option<(tonic::Code, Instant)>>,
    finished: std::sync::atomic::AtomicBool,
}

impl CallRecord {
    pub(crate) fn new(metrics: Metrics, method: &'static str, counted: bool) -> Arc<Self> {
        Arc::new(Self {
            metrics,
            method,
            counted,
            arrived: Instant::now(),
            left_queue: OnceLock::new(),
            handled: Mutex::new(None),
            finished: std::sync::atomic::AtomicBool::new(false),
        })
    }

    /// The registry the call counts in.
    pub(crate) fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The call got a planning worker slot: its wait in the queue is over.
    pub(crate) fn left_queue(&self) {
        let _ = self.left_queue.set(Instant::now());
    }

    /// The code the planning handler recorded (and logged a `finished`
    /// line for), if it saw the call.
    pub(crate) fn handled(&self) -> Option<tonic::Code> {
        self.handled.lock().unwrap_or_else(|e| e.into_inner()).map(|(code, _)| code)
    }

    /// Whether the call counts in `alc_requests_total` (a planning call).
    pub(crate) fn counted(&self) -> bool {
        self.counted
    }

    /// Seconds since the call arrived.
    pub(crate) fn seconds(&self) -> f64 {
        self.arrived.elapsed().as_secs_f64()
    }

    /// Counts the finished call under `code` with its times; only the
    /// first call of this counts. Returns whether this was the first.
    pub(crate) fn finish(&self, code: tonic::Code) -> bool {
        if self.finished.swap(true, Ordering::Relaxed) {
            return false;
        }
        if !self.counted {
            return true;
        }
        let m = &self.metrics.0;
        let (h, method) = (&m.handles, MethodLabels { method: self.method });
        let at = METHODS.iter().position(|&n| n == self.method);
        let series = at.and_then(|i| h.requests[i].get(code as usize));
        handle(series, &m.requests, CallLabels { method: self.method, code: code_name(code) }).inc();
        handle(at.map(|i| &h.durations[i]), &m.durations, method.clone()).observe(self.seconds());
        if let Some(&left) = self.left_queue.get() {
            let queued = left.saturating_duration_since(self.arrived).as_secs_f64();
            handle(at.map(|i| &h.queue_waits[i]), &m.queue_waits, method.clone()).observe(queued);
            if let Some((_, started)) = *self.handled.lock().unwrap_or_else(|e| e.into_inner()) {
                let decoding = started.saturating_duration_since(left).as_secs_f64();
                handle(at.map(|i| &h.decodes[i]), &m.decodes, method).observe(decoding);
            }
        }
        true
    }
}

tokio::task_local! {
    /// The call whose future is being polled, set by the server's
    /// outermost layer around it, so that [`call_finished`] reaches it.
    static CALL: Arc<CallRecord>;
}

/// Runs `call` (a call's whole future) with `record` as the current call.
pub(crate) async fn in_call<F: std::future::Future>(record: Arc<CallRecord>, call: F) -> F::Output {
    CALL.scope(record, call).await
}

/// The code the planning handler recorded for the current call (see
/// [`in_call`]), if it ran: when it did not, the server logs the call.
pub(crate) fn current_call_handled() -> Option<tonic::Code> {
    CALL.try_with(|c| c.handled()).ok().flatten()
}

/// The planning handler's record of its call, which it ran for `seconds`
/// and answered with `code` (and logged a `finished` line for). The call
/// is counted once, by the server's outermost layer, when its answer has
/// been sent (or the client went away); this gives it the handler's code
/// and start, from which the decode time is measured.
pub fn call_finished(_method: &'static str, code: tonic::Code, seconds: f64) {
    let started = Instant::now().checked_sub(std::time::Duration::from_secs_f64(seconds.max(0.0))).unwrap_or_else(Instant::now);
    let _ = CALL.try_with(|c| {
        let mut handled = c.handled.lock().unwrap_or_else(|e| e.into_inner());
        if handled.is_none() {
            *handled = Some((code, started));
        }
    });
}

impl Metrics {
    /// Records a planning request received compressed with `encoding`:
    /// `sent` bytes on the wire, `plain` once decompressed.
    pub(crate) fn request_decompressed(&self, encoding: &'static str, sent: usize, plain: usize) {
        let (m, labels) = (&self.0, EncodingLabels { encoding });
        let slots = ENCODINGS.iter().position(|&n| n == encoding).map(|i| &m.handles.compressed[i]);
        handle(slots.map(|s| &s[0]), &m.compressed, labels.clone()).inc();
        handle(slots.map(|s| &s[1]), &m.compressed_bytes, labels.clone()).inc_by(sent as u64);
        handle(slots.map(|s| &s[2]), &m.decompressed_bytes, labels).inc_by(plain as u64);
    }

    /// Planning requests received compressed with `encoding` so far.
    pub fn compressed_requests(&self, encoding: &'static str) -> u64 {
        self.0.compressed.get_or_create(&EncodingLabels { encoding }).get()
    }

    /// Bytes of planning requests received compressed with `encoding` so
    /// far, as sent.
    pub fn compressed_request_bytes(&self, encoding: &'static str) -> u64 {
        self.0.compressed_bytes.get_or_create(&EncodingLabels { encoding }).get()
    }

    /// A reference to a cached `kind` of state, held or not.
    pub(crate) fn cache_lookup(&self, kind: &'static str, hit: bool) {
        self.0.lookups.get_or_create(&LookupLabels { kind, result: if hit { "hit" } else { "miss" } }).inc();
    }

    /// References to `kind` that the cache held (`hit`) or not, so far.
    pub fn cache_lookups(&self, kind: &'static str, hit: bool) -> u64 {
        self.0.lookups.get_or_create(&LookupLabels { kind, result: if hit { "hit" } else { "miss" } }).get()
    }

    /// What the `kind` part of the state cache holds now.
    pub(crate) fn cache_size(&self, kind: &'static str, bytes: u64, entries: usize) {
        self.0.cache_bytes.get_or_create(&KindLabels { kind }).set(bytes as i64);
        self.0.cache_entries.get_or_create(&KindLabels { kind }).set(entries as i64);
    }

    /// `count` entries of `kind` evicted.
    pub(crate) fn cache_evicted(&self, kind: &'static str, count: usize) {
        if count > 0 {
            self.0.evictions.get_or_create(&KindLabels { kind }).inc_by(count as u64);
        }
    }

    /// Records a shed call.
    pub(crate) fn shed(&self) {
        self.0.shed.inc();
    }

    /// A call passed load shedding: counted until the guard is dropped.
    pub(crate) fn admitted(&self) -> GaugeGuard {
        GaugeGuard::new(&self.0.admitted)
    }

    /// A planning job started: counted in [`Metrics::running_jobs`] until
    /// the guard is dropped, however the job ends. The service holds it
    /// inside the job's slot, so the count never exceeds the slots.
    pub(crate) fn job_started(&self) -> GaugeGuard {
        GaugeGuard::new(&self.0.running_jobs)
    }

    /// Planning jobs running right now, on the blocking pool: a job that
    /// keeps running after its request was dropped shows here.
    pub fn running_jobs(&self) -> usize {
        self.0.running_jobs.load(Ordering::Relaxed)
    }
}

/// Counts itself in a gauge's count from creation until dropped, however
/// the holder ends (answered, cancelled, panicked).
#[derive(Debug)]
pub(crate) struct GaugeGuard(Arc<AtomicUsize>);

impl GaugeGuard {
    fn new(count: &Arc<AtomicUsize>) -> Self {
        count.fetch_add(1, Ordering::Relaxed);
        Self(count.clone())
    }
}

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The exposition formats `/metrics` serves, chosen by the scrape's
/// `Accept` header ([`Format::negotiate`]) as Prometheus' own client
/// libraries choose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// OpenMetrics 1.0.0 text (`application/openmetrics-text`), what
    /// Prometheus asks for first.
    OpenMetrics,
    /// The Prometheus text format 0.0.4 (`text/plain`), for a scrape that
    /// does not ask for OpenMetrics (curl, older agents).
    Text,
}

impl Format {
    /// The response's `Content-Type`.
    pub fn content_type(self) -> &'static str {
        match self {
            Format::OpenMetrics => "application/openmetrics-text; version=1.0.0; charset=utf-8",
            Format::Text => "text/plain; version=0.0.4; charset=utf-8",
        }
    }

    /// The format an `Accept` header asks for: of the media ranges that
    /// name one of the formats, the one with the highest `q` (the first on
    /// a tie); `*/*` and `text/*` are the text format, and so is a header
    /// that names neither, or none at all (as Prometheus' Go client
    /// answers). OpenMetrics versions 1.0.0 and 0.0.1 are the same text
    /// for these metrics; a range with `q=0` is refused.
    pub fn negotiate(accept: Option<&str>) -> Format {
        let Some(accept) = accept else { return Format::Text };
        let mut best: Option<(f32, Format)> = None;
        for range in accept.split(',') {
            let Ok(mime) = range.trim().parse::<mime::Mime>() else { continue };
            let q = match mime.get_param("q") {
                None => 1.0,
                Some(q) => match q.as_str().parse::<f32>() {
                    Ok(q) if (0.0..=1.0).contains(&q) => q,
                    _ => continue,
                },
            };
            let version = mime.get_param("version").map(|v| v.as_str().to_string());
            let format = match (mime.type_().as_str(), mime.subtype().as_str(), version.as_deref()) {
                ("application", "openmetrics-text", None | Some("1.0.0" | "0.0.1")) => Format::OpenMetrics,
                ("text", "plain", None | Some("0.0.4")) | ("text" | "*", "*", _) => Format::Text,
                _ => continue,
            };
            if q > 0.0 && best.is_none_or(|(b, _)| q > b) {
                best = Some((q, format));
            }
        }
        best.map_or(Format::Text, |(_, f)| f)
    }
}

impl Metrics {
    /// The metrics in OpenMetrics text format.
    pub fn render(&self) -> String {
        let m = &self.0;
        let running = self.running_jobs();
        m.running.set(running as i64);
        m.queued.set(m.admitted.load(Ordering::Relaxed).saturating_sub(running) as i64);
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &m.registry);
        out
    }

    /// The metrics in `format`.
    pub fn render_as(&self, format: Format) -> String {
        match format {
            Format::OpenMetrics => self.render(),
            Format::Text => prometheus_text(&self.render()),
        }
    }
}

/// OpenMetrics text as the Prometheus text format 0.0.4: the same samples,
/// with a counter's `# HELP` and `# TYPE` naming its `_total` sample (as
/// 0.0.4 wants), `info` as `gauge` and `unknown` as `untyped`, and without
/// what 0.0.4 lacks (`# UNIT`, `# EOF`, exemplars). `prometheus-client`
/// writes OpenMetrics only; these are the differences between the two
/// formats for the metric types it writes.
fn prometheus_text(openmetrics: &str) -> String {
    let mut out = String::with_capacity(openmetrics.len());
    let mut help: Option<(&str, &str)> = None;
    for line in openmetrics.lines() {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            help = Some(rest.split_once(' ').unwrap_or((rest, "")));
        } else if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').unwrap_or((rest, "untyped"));
            let (name, kind) = match kind {
                "counter" => (format!("{name}_total"), "counter"),
                "info" => (format!("{name}_info"), "gauge"),
                "unknown" => (name.to_string(), "untyped"),
                other => (name.to_string(), other),
            };
            if let Some((_, text)) = help.take() {
                out.push_str(&format!("# HELP {name} {text}\n"));
            }
            out.push_str(&format!("# TYPE {name} {kind}\n"));
        } else if line.starts_with("# ") {
            // `# UNIT`, `# EOF`.
        } else if !line.is_empty() {
            out.push_str(without_exemplar(line));
            out.push('\n');
        }
    }
    out
}

/// A sample line without its OpenMetrics exemplar (` # {labels} value`),
/// which follows the value, outside the sample's quoted label values.
fn without_exemplar(line: &str) -> &str {
    let (mut quoted, mut escaped) = (false, false);
    for (i, c) in line.char_indices() {
        match c {
            _ if escaped => escaped = false,
            '\\' if quoted => escaped = true,
            '"' => quoted = !quoted,
            '#' if !quoted && line[..i].ends_with(' ') => return line[..i].trim_end(),
            _ => {}
        }
    }
    line
}

/// Serves `metrics` as `GET /metrics` on `listener` until `shutdown`
/// completes, in the format the request's `Accept` header asks for
/// ([`Format::negotiate`]).
pub async fn serve(
    metrics: Metrics,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::http::header::{ACCEPT, CONTENT_TYPE, VARY};
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move |headers: axum::http::HeaderMap| {
            let metrics = metrics.clone();
            async move {
                let format = Format::negotiate(headers.get(ACCEPT).and_then(|v| v.to_str().ok()));
                ([(CONTENT_TYPE, format.content_type()), (VARY, "Accept")], metrics.render_as(format))
            }
        }),
    );
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_code_names_are_the_grpc_specification_s() {
        let all = (0..=16).map(tonic::Code::from_i32).map(code_name).collect::<Vec<_>>();
        assert_eq!(
            all,
            [
                "OK", "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "NOT_FOUND", "ALREADY_EXISTS",
                "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "ABORTED", "OUT_OF_RANGE", "UNIMPLEMENTED",
                "INTERNAL", "UNAVAILABLE", "DATA_LOSS", "UNAUTHENTICATED"
            ]
        );
    }

    #[test]
    fn accept_headers_choose_the_format_as_prometheus_clients_do() {
        use Format::*;
        for (accept, want) in [
            (None, Text),
            (Some(""), Text),
            (Some("*/*"), Text),
            (Some("text/plain"), Text),
            (Some("application/json"), Text),
            (Some("application/openmetrics-text"), OpenMetrics),
            // Prometheus 2's default scrape header.
            (
                Some("application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;q=0.75,text/plain;version=0.0.4;q=0.5,*/*;q=0.1"),
                OpenMetrics,
            ),
            // Prometheus 3's.
            (
                Some("application/openmetrics-text;version=1.0.0;escaping=allow-utf-8;q=0.6,application/openmetrics-text;version=0.0.1;q=0.5,text/plain;version=1.0.0;escaping=allow-utf-8;q=0.4,text/plain;version=0.0.4;q=0.3,*/*;q=0.2"),
                OpenMetrics,
            ),
            // scrape_protocols: [PrometheusText0.0.4]
            (Some("text/plain;version=0.0.4;q=1,*/*;q=0.1"), Text),
            (Some("text/plain;q=0.9, application/openmetrics-text;q=0.5"), Text),
            (Some("text/plain;q=0.4, application/openmetrics-text; version=1.0.0; q=0.5"), OpenMetrics),
            (Some("application/openmetrics-text;q=0, text/plain"), Text),
            (Some("application/openmetrics-text;version=2.0.0"), Text),
            (Some("application/openmetrics-text;q=bogus"), Text),
        ] {
            assert_eq!(Format::negotiate(accept), want, "{accept:?}");
        }
    }

    #[test]
    fn the_text_format_renames_counters_and_drops_what_0_0_4_lacks() {
        let om = "# HELP alc_requests Calls.\n# TYPE alc_requests counter\n\
                  alc_requests_total{method=\"A\",code=\"OK\"} 2\n\
                  # HELP up_seconds Up.\n# TYPE up_seconds gauge\n# UNIT up_seconds seconds\nup_seconds 3.5\n\
                  # HELP build Build.\n# TYPE build info\nbuild_info{v=\"a # b\"} 1\n\
                  # HELP hits Hits.\n# TYPE hits counter\nhits_total{k=\"x\\\"# y\"} 1 # {trace=\"1\"} 1.0\n\
                  # HELP raw Raw.\n# TYPE raw unknown\nraw 1\n# EOF\n";
        let want = "# HELP alc_requests_total Calls.\n# TYPE alc_requests_total counter\n\
                    alc_requests_total{method=\"A\",code=\"OK\"} 2\n\
                    # HELP up_seconds Up.\n# TYPE up_seconds gauge\nup_seconds 3.5\n\
                    # HELP build_info Build.\n# TYPE build_info gauge\nbuild_info{v=\"a # b\"} 1\n\
                    # HELP hits_total Hits.\n# TYPE hits_total counter\nhits_total{k=\"x\\\"# y\"} 1\n\
                    # HELP raw Raw.\n# TYPE raw untyped\nraw 1\n";
        assert_eq!(prometheus_text(om), want);
        // And on the registry itself: no OpenMetrics-only line is left,
        // every counter family's TYPE names its `_total` samples.
        let metrics = Metrics::new();
        metrics.0.requests.get_or_create(&CallLabels { method: "ComputeTarget", code: "OK" }).inc();
        let text = metrics.render_as(Format::Text);
        assert!(!text.contains("# EOF") && !text.contains("# UNIT"), "{text}");
        assert!(text.contains("# TYPE alc_requests_total counter\n"), "{text}");
        assert!(text.contains("# TYPE process_cpu_seconds_total counter\n"), "{text}");
        assert!(metrics.render_as(Format::OpenMetrics).ends_with("# EOF\n"));
    }
}
