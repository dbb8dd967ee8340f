//! Admission of a planning request that passed the limits: its working
//! memory from the server's budget (`--max-memory`), then one of the job
//! slots (`--max-jobs`); and the job that then runs on the blocking pool
//! holding both, cancelled when the call's future is dropped (deadline,
//! disconnect), and handing large freed memory back to the system.

use crate::metrics::{GaugeGuard, Metrics};
use alc_core::cancel::{Cancel, CancelOnDrop};
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::Status;

/// The job slots and the memory budget of a service. Clones share them.
#[derive(Clone, Debug)]
pub(crate) struct Resources {
    /// One permit per planning job: held by the blocking work itself, so a
    /// job that outlives its request still holds its slot until it stops.
    jobs: Arc<Semaphore>,
    memory: Arc<MemoryBudget>,
}

impl Resources {
    /// `jobs` slots (at least one) and `memory_bytes` of working memory.
    pub(crate) fn new(jobs: usize, memory_bytes: u64) -> Self {
        Self { jobs: Arc::new(Semaphore::new(jobs.max(1))), memory: Arc::new(MemoryBudget::new(memory_bytes)) }
    }

    /// Admits a request that needs `bytes` of working memory: waits for
    /// them in the budget, then for a job slot (both waits end when the
    /// call's deadline drops this future). Returns the job, to move onto
    /// the blocking pool ([`run`]), and the guard that cancels it: keep the
    /// guard in the call's future. The job's token carries `deadline`, so
    /// that a step which cannot be interrupted and would end after it is
    /// not started.
    pub(crate) async fn admit(&self, bytes: u64, deadline: Option<std::time::Instant>) -> Result<(Job, CancelOnDrop), Status> {
        let memory = Arc::new(std::sync::Mutex::new(self.memory.reserve(bytes).await?));
        let slot = self.jobs.clone().acquire_owned().await.map_err(|_| Status::unavailable("the server is shutting down"))?;
        // What the planning core learns it needs once it has started (a
        // sparse factor's size after its symbolic analysis) joins the
        // reservation through the token, without waiting.
        let budget = Arc::downgrade(&memory);
        let cancel = Cancel::with_budget_and_deadline(
            move |more| match budget.upgrade() {
                Some(r) => r.lock().unwrap_or_else(|e| e.into_inner()).grow(more, "its sparse factor").map_err(|st| st.message().to_string()),
                None => Err("the request has ended".to_string()),
            },
            deadline,
        );
        let large = bytes >= TRIM_AFTER_BYTES;
        let job = Job { permits: Permits { _slot: slot, memory }, trim: TrimIfCancelled { large, cancel: cancel.clone() }, cancel: cancel.clone() };
        Ok((job, CancelOnDrop(cancel)))
    }
}

/// An admitted request's hold on the server while it is planned. Its
/// fields drop in declaration order, after everything the work made: the
/// job slot and the memory go back, and only then, for a large call that
/// was cancelled, the freed memory goes back to the system.
#[derive(Debug)]
pub(crate) struct Job {
    permits: Permits,
    trim: TrimIfCancelled,
    cancel: Cancel,
}

impl Job {
    /// The job's cancel token: set when the call's future is dropped.
    pub(crate) fn cancel(&self) -> &Cancel {
        &self.cancel
    }

    /// Adds `bytes` to the job's memory reservation without waiting (the
    /// job already holds a slot, and waiting here could deadlock jobs on
    /// each other): `RESOURCE_EXHAUSTED` when the budget has not that much
    /// free.
    pub(crate) fn grow_memory(&mut self, bytes: u64) -> Result<(), Status> {
        self.permits.memory.lock().unwrap_or_else(|e| e.into_inner()).grow(bytes, "its clusters")
    }
}

/// Runs `work` with `job` on tokio's blocking pool, counted in
/// `metrics`' running jobs while it runs (and until it stops, even when
/// its call was dropped). A panic in it (a bug, never bad input) becomes
/// INTERNAL for this request; the server keeps serving. After a large
/// call, the freed memory goes back to the system off the answer's path.
pub(crate) async fn run<T: Send + 'static>(
    job: Job,
    metrics: &Metrics,
    work: impl FnOnce(&mut Job) -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    let large = job.trim.large;
    // Counted from the moment it holds its slot and is handed to the pool
    // (a busy pool may start it later), so the gauge never reads a slot
    // as free while a job holds it.
    let running: GaugeGuard = metrics.job_started();
    let result = tokio::task::spawn_blocking(move || {
        let mut job = job;
        // Moved in after the job, so dropped before it: the job stops
        // counting as running before its slot can go to the next.
        let _running = running;
        work(&mut job)
    })
    .await
    .map_err(|e| {
        tracing::error!(error = %e, "planning task failed");
        Status::internal("planning failed unexpectedly")
    })
    .and_then(|r| r);
    if large {
        tokio::task::spawn_blocking(release_free_memory);
    }
    result
}

/// The permits a job holds.
#[derive(Debug)]
struct Permits {
    _slot: OwnedSemaphorePermit,
    /// Shared with the job's cancel token, which grows it
    /// ([`Cancel::reserve`]) and holds it weakly.
    memory: Arc<std::sync::Mutex<Reservation>>,
}

/// Runs [`release_free_memory`] when dropped, for a large call that was
/// cancelled (answered calls trim after their answer is handed over, in
/// [`run`]).
#[derive(Debug)]
struct TrimIfCancelled {
    large: bool,
    cancel: Cancel,
}

impl Drop for TrimIfCancelled {
    fn drop(&mut self) {
        if self.large && self.cancel.is_cancelled() {
            release_free_memory();
        }
    }
}

/// Bytes of working memory a request may need besides its cluster
/// members, from its sizes alone: the decoded graph, its index and adjacency,
/// the graph distances, the map's inflation tiles and search pages, the
/// lighthouses, and (for Neighbor D-optimality) the linearized system and
/// its factor. The coefficients are upper bounds measured by the
/// adversarial bench (`benches/adversarial.rs`), with margin.
pub fn estimate_memory_of(keyframes: usize, edges: usize, cells: u64, lighthouse_ids: usize, information: usize) -> u64 {
    const BASE: u64 = 1 << 20;
    BASE + 400 * keyframes as u64 + 360 * edges as u64 + 24 * cells + 24 * lighthouse_ids as u64 + 160 * information as u64
}

/// Bytes the candidates add: their member pool and their reports.
pub(crate) fn members_memory(set: &alc_core::candidates::CandidateSet) -> u64 {
    4 * set.member_count() as u64 + 512 * set.candidates.len() as u64
}

/// Requests that reserved at least this much working memory return the
/// allocator's free memory to the system when they end (see
/// [`release_free_memory`]).
const TRIM_AFTER_BYTES: u64 = 64 << 20;

/// Returns free heap memory to the system. glibc's allocator keeps freed
/// memory in its arenas (a container limit sees it as used: after a burst
/// of large requests the server held hundreds of MiB it no longer used);
/// `malloc_trim` gives back what is free. A no-op with other allocators.
fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu", not(feature = "jemalloc"), not(feature = "mimalloc")))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: malloc_trim only releases free memory of glibc's own
        // arenas; it takes no pointer and is thread-safe.
        unsafe {
            malloc_trim(0);
        }
    }
}

/// The server-wide budget of working memory (`--max-memory`): a request
/// reserves its estimate before it runs, waiting while others hold the
/// budget, and is refused when its estimate alone is more than the budget.
#[derive(Debug)]
pub struct MemoryBudget {
    /// Permits of [`MemoryBudget::UNIT`] bytes.
    permits: Arc<Semaphore>,
    total_units: u32,
}

impl MemoryBudget {
    /// Bytes per permit.
    pub const UNIT: u64 = 64 * 1024;

    /// A budget of `bytes` (at least one unit, at most 2³² units).
    pub fn new(bytes: u64) -> Self {
        let units = (bytes / Self::UNIT).clamp(1, u64::from(u32::MAX >> 3)) as u32;
        Self { permits: Arc::new(Semaphore::new(units as usize)), total_units: units }
    }

    /// The budget in bytes.
    pub fn bytes(&self) -> u64 {
        u64::from(self.total_units) * Self::UNIT
    }

    /// The default: three quarters of the container's memory limit (cgroup
    /// v2 `memory.max`, or v1 `memory.limit_in_bytes`) when there is one,
    /// else of the machine's memory.
    pub fn default_bytes() -> u64 {
        Self::memory_limit() / 4 * 3
    }

    /// The container's memory limit (cgroup v2 `memory.max`, or v1
    /// `memory.limit_in_bytes`) when there is one, else the machine's
    /// memory, bytes.
    pub fn memory_limit() -> u64 {
        let read = |p: &str| std::fs::read_to_string(p).ok().and_then(|s| s.trim().parse::<u64>().ok());
        let physical = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("MemTotal:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        });
        let physical = physical.map_or(8 << 30, |kib| kib * 1024);
        let cgroup = read("/sys/fs/cgroup/memory.max").or_else(|| read("/sys/fs/cgroup/memory/memory.limit_in_bytes"));
        // cgroup v1 reports "no limit" as a huge number.
        cgroup.filter(|&c| c < physical).unwrap_or(physical)
    }

    fn units(bytes: u64) -> u64 {
        bytes.div_ceil(Self::UNIT).max(1)
    }

    fn refused(&self, bytes: u64) -> Status {
        Status::resource_exhausted(format!(
            "the request needs about {} MiB of working memory, more than this server's memory budget ({} MiB, set by --max-memory)",
            bytes.div_ceil(1 << 20),
            self.bytes() >> 20
        ))
    }

    /// Waits until `bytes` of the budget are free and reserves them.
    async fn reserve(self: &Arc<Self>, bytes: u64) -> Result<Reservation, Status> {
        let units = Self::units(bytes);
        if units > u64::from(self.total_units) {
            return Err(self.refused(bytes));
        }
        let permit = self.permits.clone().acquire_many_owned(units as u32).await.map_err(|_| self.refused(bytes))?;
        Ok(Reservation { budget: self.clone(), permit, bytes })
    }
}

/// Part of the [`MemoryBudget`], given back when dropped.
#[derive(Debug)]
struct Reservation {
    budget: Arc<MemoryBudget>,
    permit: OwnedSemaphorePermit,
    bytes: u64,
}

impl Reservation {
    /// Adds `bytes` to the reservation without waiting (the job already
    /// holds a job slot, and waiting here could deadlock jobs on each
    /// other): `RESOURCE_EXHAUSTED` when the budget has not that much free.
    /// `what` names what needs it, for the refusal's message ("its
    /// clusters").
    fn grow(&mut self, bytes: u64, what: &str) -> Result<(), Status> {
        let units = MemoryBudget::units(bytes);
        let total = self.bytes + bytes;
        if MemoryBudget::units(total) > u64::from(self.budget.total_units) {
            return Err(Status::resource_exhausted(format!(
                "the request needs about {} MiB of working memory with {what}, more than this server's memory budget \
                 ({} MiB, set by --max-memory)",
                total.div_ceil(1 << 20),
                self.budget.bytes() >> 20
            )));
        }
        let more = self.budget.permits.clone().try_acquire_many_owned(units as u32).map_err(|_| {
            Status::resource_exhausted(format!(
                "the request needs {} MiB more working memory for {what} and the server's memory budget ({} MiB, \
                 --max-memory) is in use by other requests; retry with backoff",
                bytes.div_ceil(1 << 20),
                self.budget.bytes() >> 20
            ))
        })?;
        self.permit.merge(more);
        self.bytes = total;
        Ok(())
    }
}
