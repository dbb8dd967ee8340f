//! [`AttemptLog`]: the robot's record of its active loop-closure trips, the
//! input of `CalibrateLoopClosure` and of `alc calibrate`.
//!
//! A trip starts when the robot heads for a target the service proposed
//! ([`AttemptLog::propose`], which keeps the target's `members`: each
//! member keyframe's view score and `l_-`, and the `P_LC` the service
//! predicted) and ends when the robot knows whether its SLAM closed a loop
//! there ([`AttemptLog::resolve`]). Resolved trips are [`Attempt`]s; the
//! log persists them as JSON Lines, the format `alc calibrate` reads
//! (docs/design/calibration.md), one object per line:
//!
//! ```json
//! {"members": [{"view_score": 0.5, "l_minus": 12.25}], "closed": true, "predicted": 0.8427, "time": 31.5}
//! ```
//!
//! `members` and `closed` are the format; `predicted` (the service's
//! `loop_closure_probability` for the target) and `time` (seconds, of the
//! robot's clock) are extra keys this module writes when it has them.
//! Readers ignore keys they do not know, this one included, so a robot may
//! add its own. Numbers are written as the shortest decimal that reads
//! back to the same `f64`, and read back bit for bit.

use crate::proto;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The server's default `--max-attempts`: the most attempts one
/// `CalibrateLoopClosure` request may carry.
pub const SERVER_MAX_ATTEMPTS: usize = 20_000;

/// The server's default `--max-attempt-members`: the most members, over
/// all attempts, one `CalibrateLoopClosure` request may carry.
pub const SERVER_MAX_ATTEMPT_MEMBERS: usize = 500_000;

/// One active loop-closure trip whose outcome is known.
#[derive(Clone, Debug, PartialEq)]
pub struct Attempt {
    /// The target's member keyframes, each with its view score `s_v` (in
    /// [0, 1]) and `l_-` (metres, >= 0): `Candidate.members`. At least one.
    pub members: Vec<proto::AttemptMember>,
    /// Whether the SLAM closed a loop with one of the members.
    pub closed: bool,
    /// What the service predicted: the target's `loop_closure_probability`
    /// (in [0, 1]) under the parameters of that request. JSON key
    /// `predicted`; `None` when not known.
    pub predicted: Option<f64>,
    /// When the trip ended, seconds of the robot's clock (mission time,
    /// Unix time: the log does not care). JSON key `time`; `None` when not
    /// given.
    pub time: Option<f64>,
}

impl Attempt {
    /// The attempt as `CalibrateLoopClosure` takes it.
    pub fn to_proto(&self) -> proto::LoopClosureAttempt {
        proto::LoopClosureAttempt { members: self.members.clone(), closed: self.closed }
    }

    /// Its JSON Lines line, with the newline.
    pub fn to_json_line(&self) -> String {
        let mut line = String::from("{\"members\": [");
        for (k, m) in self.members.iter().enumerate() {
            if k > 0 {
                line.push_str(", ");
            }
            line.push_str(&format!("{{\"view_score\": {}, \"l_minus\": {}}}", number(m.view_score), number(m.l_minus)));
        }
        line.push_str(&format!("], \"closed\": {}", self.closed));
        if let Some(p) = self.predicted {
            line.push_str(&format!(", \"predicted\": {}", number(p)));
        }
        if let Some(t) = self.time {
            line.push_str(&format!(", \"time\": {}", number(t)));
        }
        line.push_str("}\n");
        line
    }

    /// The attempt of one JSON Lines line (without its newline). Errors
    /// are `(field, message)`, the field `None` for the line as a whole.
    fn from_json_line(line: &str) -> Result<Self, (Option<String>, String)> {
        let value: serde_json::Value = serde_json::from_str(line).map_err(|e| (None, format!("not JSON: {e}")))?;
        let object = value.as_object().ok_or_else(|| (None, "must be a JSON object".to_string()))?;
        let field = |name: &str, message: &str| (Some(name.to_string()), message.to_string());
        let closed = object.get("closed").and_then(serde_json::Value::as_bool).ok_or_else(|| field("closed", "must be true or false"))?;
        let list = object.get("members").and_then(serde_json::Value::as_array).ok_or_else(|| field("members", "must be a list"))?;
        let mut members = Vec::with_capacity(list.len());
        for (k, m) in list.iter().enumerate() {
            let number = |name: &str| {
                m.get(name).and_then(serde_json::Value::as_f64).ok_or_else(|| (Some(format!("members[{k}].{name}")), "must be a number".to_string()))
            };
            members.push(proto::AttemptMember { view_score: number("view_score")?, l_minus: number("l_minus")? });
        }
        let optional = |name: &str| match object.get(name) {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(v) => v.as_f64().map(Some).ok_or_else(|| field(name, "must be a number")),
        };
        let attempt = Self { members, closed, predicted: optional("predicted")?, time: optional("time")? };
        attempt.check().map_err(|(field, message)| (Some(field), message))?;
        Ok(attempt)
    }

    /// The bounds the service and `alc calibrate` check: `(field,
    /// message)` of the first value out of them.
    fn check(&self) -> Result<(), (String, String)> {
        if self.members.is_empty() {
            return Err(("members".into(), "must not be empty".into()));
        }
        for (k, m) in self.members.iter().enumerate() {
            if !(0.0..=1.0).contains(&m.view_score) {
                return Err((format!("members[{k}].view_score"), format!("must be in [0, 1], got {}", m.view_score)));
            }
            if !(m.l_minus.is_finite() && m.l_minus >= 0.0) {
                return Err((format!("members[{k}].l_minus"), format!("must be >= 0 metres, got {}", m.l_minus)));
            }
        }
        if let Some(p) = self.predicted
            && !(0.0..=1.0).contains(&p)
        {
            return Err(("predicted".into(), format!("must be in [0, 1], got {p}")));
        }
        if let Some(t) = self.time
            && !t.is_finite()
        {
            return Err(("time".into(), format!("must be finite, got {t}")));
        }
        Ok(())
    }
}

/// A finite `f64` as serde_json writes it: the shortest decimal that reads
/// back to the same bits.
fn number(x: f64) -> String {
    serde_json::Number::from_f64(x).map_or_else(|| "null".to_string(), |n| n.to_string())
}

impl From<&Attempt> for proto::LoopClosureAttempt {
    fn from(a: &Attempt) -> Self {
        a.to_proto()
    }
}

/// A trip under way: returned by [`AttemptLog::propose`], given back to
/// [`AttemptLog::resolve`] or [`AttemptLog::abandon`]. Unique over every
/// log of the process, so a ticket of another log is refused, not
/// confused with one of this log.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Ticket(u64);

static NEXT_TICKET: AtomicU64 = AtomicU64::new(0);

#[derive(Clone, Debug)]
struct Pending {
    ticket: Ticket,
    members: Vec<proto::AttemptMember>,
    predicted: Option<f64>,
}

/// Why a trip could not be logged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AttemptError {
    /// The candidate carries no `members`: it was not evaluated (status
    /// UNREACHABLE, PRUNED or EXCLUDED), or the server predates
    /// `Candidate.members`.
    #[error(
        "candidate {index} has no members (status {status}): only an EVALUATED candidate, such as the target of a ComputeTarget or ShouldTrigger response, carries the view scores and l_- of an attempt"
    )]
    NoMembers {
        /// `Candidate.index`.
        index: u32,
        /// `Candidate.status`, by name.
        status: String,
    },
    /// `members` and `member_keyframe_ids` differ in length.
    #[error("candidate {index}: {members} members for {ids} member_keyframe_ids; the two lists go together")]
    MemberMismatch {
        /// `Candidate.index`.
        index: u32,
        /// `members.len()`.
        members: usize,
        /// `member_keyframe_ids.len()`.
        ids: usize,
    },
    /// A value outside the format's bounds.
    #[error("{field}: {message}")]
    Invalid {
        /// The field's path, e.g. `members[2].l_minus`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// The ticket is not pending in this log: resolved or abandoned
    /// already, or from another log.
    #[error("ticket {0:?} is not pending in this log (resolved or abandoned already, or another log's)")]
    UnknownTicket(Ticket),
}

/// Why a log could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// Reading or writing the file failed.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The failure.
        #[source]
        source: io::Error,
    },
    /// A line the format rejects: `line 3: members[0].view_score: must be
    /// in [0, 1], got 2`, as `alc calibrate` says it.
    #[error("{}line {line}: {}{message}", .path.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default(), .field.as_ref().map(|f| format!("{f}: ")).unwrap_or_default())]
    Line {
        /// The file, when read from one.
        path: Option<PathBuf>,
        /// Its number, from 1.
        line: usize,
        /// The field's path (`closed`, `members[0].l_minus`), `None` when
        /// the line as a whole is wrong (not JSON, not an object).
        field: Option<String>,
        /// What is wrong.
        message: String,
    },
}

/// The robot's record of its active loop-closure trips: the trips under
/// way (pending: proposed, outcome not known yet) and the attempts
/// (resolved), oldest first.
///
/// * [`propose`](Self::propose) a target when the robot sets off for it,
///   [`resolve`](Self::resolve) the [`Ticket`] when it knows whether a loop
///   closed there, or [`abandon`](Self::abandon) it when the trip ended
///   otherwise (cancelled, another target chosen, a loop closed on the way
///   by chance): an abandoned trip is no attempt.
/// * [`append`](Self::append) writes the attempts resolved since the last
///   write to a JSON Lines file; [`open`](Self::open) reads it back at the
///   next start. Pending trips are never written.
/// * [`calibrate_request`](Self::calibrate_request) is the
///   `CalibrateLoopClosure` request of the attempts; [`apply_calibration`]
///   puts its answer into the robot's parameters.
/// * Logs of robots of the same kind (same camera, same SLAM) pool:
///   [`merge`](Self::merge), or [`Extend`] with [`Attempt`]s.
///
/// A target lists at most the server's `--max-member-ids` (default 1,000)
/// members; of a larger cluster (`Candidate.member_count` above
/// `members.len()`) the attempt holds the listed ones only, while the
/// `predicted` probability was the service's over all of them.
#[derive(Clone, Debug, Default)]
pub struct AttemptLog {
    attempts: Vec<Attempt>,
    pending: Vec<Pending>,
    /// How many of `attempts` are in a file already: read from it, or
    /// appended.
    written: usize,
}

impl AttemptLog {
    /// An empty log.
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts a trip to `target` (the target of a `ComputeTarget` or
    /// `ShouldTrigger` response): keeps its members and predicted
    /// probability until the trip is resolved. Refuses a candidate without
    /// members (not EVALUATED) and values outside the format's bounds.
    pub fn propose(&mut self, target: &proto::Candidate) -> Result<Ticket, AttemptError> {
        if target.members.is_empty() {
            let status = proto::CandidateStatus::try_from(target.status).map_or_else(|_| target.status.to_string(), |s| s.as_str_name().to_string());
            return Err(AttemptError::NoMembers { index: target.index, status });
        }
        if target.members.len() != target.member_keyframe_ids.len() {
            return Err(AttemptError::MemberMismatch { index: target.index, members: target.members.len(), ids: target.member_keyframe_ids.len() });
        }
        let attempt = Attempt { members: target.members.clone(), closed: false, predicted: target.loop_closure_probability, time: None };
        attempt.check().map_err(|(field, message)| AttemptError::Invalid { field, message })?;
        let ticket = Ticket(NEXT_TICKET.fetch_add(1, Ordering::Relaxed));
        self.pending.push(Pending { ticket, members: attempt.members, predicted: attempt.predicted });
        Ok(ticket)
    }

    /// Ends the trip of `ticket`: a loop closed there or not. The attempt
    /// goes to the end of the log.
    pub fn resolve(&mut self, ticket: Ticket, closed: bool) -> Result<&Attempt, AttemptError> {
        self.finish(ticket, closed, None)
    }

    /// [`resolve`](Self::resolve), recording when the trip ended (seconds
    /// of the robot's clock; finite).
    pub fn resolve_at(&mut self, ticket: Ticket, closed: bool, time: f64) -> Result<&Attempt, AttemptError> {
        if !time.is_finite() {
            return Err(AttemptError::Invalid { field: "time".into(), message: format!("must be finite, got {time}") });
        }
        self.finish(ticket, closed, Some(time))
    }

    fn finish(&mut self, ticket: Ticket, closed: bool, time: Option<f64>) -> Result<&Attempt, AttemptError> {
        let k = self.pending.iter().position(|p| p.ticket == ticket).ok_or(AttemptError::UnknownTicket(ticket))?;
        let p = self.pending.remove(k);
        self.attempts.push(Attempt { members: p.members, closed, predicted: p.predicted, time });
        Ok(self.attempts.last().expect("just pushed"))
    }

    /// Drops the trip of `ticket` without an outcome: it is no attempt.
    pub fn abandon(&mut self, ticket: Ticket) -> Result<(), AttemptError> {
        let k = self.pending.iter().position(|p| p.ticket == ticket).ok_or(AttemptError::UnknownTicket(ticket))?;
        self.pending.remove(k);
        Ok(())
    }

    /// Trips proposed and neither resolved nor abandoned.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// The resolved attempts, oldest first.
    pub fn attempts(&self) -> &[Attempt] {
        &self.attempts
    }

    /// Number of resolved attempts.
    pub fn len(&self) -> usize {
        self.attempts.len()
    }

    /// Whether there is no resolved attempt.
    pub fn is_empty(&self) -> bool {
        self.attempts.is_empty()
    }

    /// Adds an attempt made elsewhere, checked as a line of the file is.
    pub fn push(&mut self, attempt: Attempt) -> Result<(), AttemptError> {
        attempt.check().map_err(|(field, message)| AttemptError::Invalid { field, message })?;
        self.attempts.push(attempt);
        Ok(())
    }

    /// Pools `other`'s resolved attempts (another robot of the same kind,
    /// or another day's file) after this log's; its pending trips stay its
    /// own. They count as not written: [`append`](Self::append) would
    /// write them.
    pub fn merge(&mut self, other: &AttemptLog) {
        self.attempts.extend_from_slice(&other.attempts);
    }

    /// The `CalibrateLoopClosure` request of every attempt, oldest first,
    /// with the prior centred on `prior`, the parameters the robot plans
    /// with now (its `view_score_gain` and `loop_closure_length_scale`;
    /// unset ones, or `None`, mean the service's defaults 2 and 30 m).
    /// `prior_log_sd` is left unset (1); set it on the request to trust
    /// the prior more or less. A log over the server's limits is refused
    /// with `RESOURCE_EXHAUSTED`; see
    /// [`calibrate_request_newest`](Self::calibrate_request_newest).
    pub fn calibrate_request(&self, prior: Option<&proto::PlannerParameters>) -> proto::CalibrateLoopClosureRequest {
        request(&self.attempts, prior)
    }

    /// [`calibrate_request`](Self::calibrate_request) of the newest
    /// attempts only: as many as fit in `max_attempts` attempts and
    /// `max_members` members in all (the server's `--max-attempts` and
    /// `--max-attempt-members`; by default [`SERVER_MAX_ATTEMPTS`] and
    /// [`SERVER_MAX_ATTEMPT_MEMBERS`]), oldest of them first.
    pub fn calibrate_request_newest(&self, prior: Option<&proto::PlannerParameters>, max_attempts: usize, max_members: usize) -> proto::CalibrateLoopClosureRequest {
        let mut members = 0usize;
        let mut first = self.attempts.len();
        for (k, a) in self.attempts.iter().enumerate().rev() {
            members += a.members.len();
            if self.attempts.len() - k > max_attempts || members > max_members {
                break;
            }
            first = k;
        }
        request(&self.attempts[first..], prior)
    }

    /// The resolved attempts as JSON Lines, one line each.
    pub fn to_jsonl(&self) -> String {
        self.attempts.iter().map(Attempt::to_json_line).collect()
    }

    /// Writes [`to_jsonl`](Self::to_jsonl) to `out`.
    pub fn write_to(&self, mut out: impl Write) -> io::Result<()> {
        for a in &self.attempts {
            out.write_all(a.to_json_line().as_bytes())?;
        }
        out.flush()
    }

    /// The attempts of JSON Lines `text`, in its order; blank lines are
    /// skipped and unknown keys ignored. An error names the line (from 1)
    /// and the field. The attempts count as written.
    pub fn from_jsonl(text: &str) -> Result<Self, LogError> {
        let mut attempts = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = if i == 0 { line.strip_prefix('\u{feff}').unwrap_or(line) } else { line };
            if line.trim().is_empty() {
                continue;
            }
            let attempt = Attempt::from_json_line(line).map_err(|(field, message)| LogError::Line { path: None, line: i + 1, field, message })?;
            attempts.push(attempt);
        }
        let written = attempts.len();
        Ok(Self { attempts, pending: Vec::new(), written })
    }

    /// [`from_jsonl`](Self::from_jsonl) of the file at `path`; errors name
    /// the file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LogError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| LogError::Io { path: path.to_owned(), source })?;
        Self::from_jsonl(&text).map_err(|e| match e {
            LogError::Line { line, field, message, .. } => LogError::Line { path: Some(path.to_owned()), line, field, message },
            e => e,
        })
    }

    /// [`load`](Self::load), or an empty log when there is no file at
    /// `path` yet (a robot's first run).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, LogError> {
        match Self::load(path.as_ref()) {
            Err(LogError::Io { source, .. }) if source.kind() == io::ErrorKind::NotFound => Ok(Self::new()),
            r => r,
        }
    }

    /// Attempts not written to a file yet: resolved, pushed or merged
    /// since the log was read or last appended.
    pub fn unwritten(&self) -> usize {
        self.attempts.len() - self.written
    }

    /// Appends the [`unwritten`](Self::unwritten) attempts to the file at
    /// `path` (created if need be), one line each, in one write, and
    /// syncs the file's data to disk so that a trip survives a power loss;
    /// returns how many lines it wrote. Call it after each
    /// [`resolve`](Self::resolve). On an error nothing counts as written,
    /// so the next call tries them again.
    pub fn append(&mut self, path: impl AsRef<Path>) -> Result<usize, LogError> {
        let path = path.as_ref();
        let new = &self.attempts[self.written..];
        if new.is_empty() {
            return Ok(0);
        }
        let mut text: String = new.iter().map(Attempt::to_json_line).collect();
        let io = |source| LogError::Io { path: path.to_owned(), source };
        let mut file = std::fs::OpenOptions::new().create(true).read(true).append(true).open(path).map_err(io)?;
        // A file whose last line lacks its newline (edited by hand) would
        // join it with the first new one.
        if file.metadata().map_err(io)?.len() > 0 {
            use std::io::{Read, Seek, SeekFrom};
            let mut last = [0u8];
            file.seek(SeekFrom::End(-1)).map_err(io)?;
            file.read_exact(&mut last).map_err(io)?;
            if last[0] != b'\n' {
                text.insert(0, '\n');
            }
        }
        file.write_all(text.as_bytes()).map_err(io)?;
        file.sync_data().map_err(io)?;
        let n = new.len();
        self.written = self.attempts.len();
        Ok(n)
    }
}

impl Extend<Attempt> for AttemptLog {
    /// Adds attempts as they are; [`push`](AttemptLog::push) checks them.
    fn extend<I: IntoIterator<Item = Attempt>>(&mut self, iter: I) {
        self.attempts.extend(iter);
    }
}

fn request(attempts: &[Attempt], prior: Option<&proto::PlannerParameters>) -> proto::CalibrateLoopClosureRequest {
    proto::CalibrateLoopClosureRequest {
        attempts: attempts.iter().map(Attempt::to_proto).collect(),
        prior_view_score_gain: prior.and_then(|p| p.view_score_gain),
        prior_loop_closure_length_scale: prior.and_then(|p| p.loop_closure_length_scale),
        prior_log_sd: None,
    }
}

/// Puts the parameters `CalibrateLoopClosure` fitted (its response's
/// `parameters`) into the ones the robot plans with: `view_score_gain` and
/// `loop_closure_length_scale` when set, and `loop_closure_recalibration`
/// as it is, cleared when the service chose the paper's model (unset), so
/// that an earlier recalibration does not outlive the fit it belonged to.
/// Every other parameter stays.
pub fn apply_calibration(parameters: &mut proto::PlannerParameters, fitted: &proto::PlannerParameters) {
    if fitted.view_score_gain.is_some() {
        parameters.view_score_gain = fitted.view_score_gain;
    }
    if fitted.loop_closure_length_scale.is_some() {
        parameters.loop_closure_length_scale = fitted.loop_closure_length_scale;
    }
    parameters.loop_closure_recalibration = fitted.loop_closure_recalibration;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn member(view_score: f64, l_minus: f64) -> proto::AttemptMember {
        proto::AttemptMember { view_score, l_minus }
    }

    fn target(members: Vec<proto::AttemptMember>, predicted: Option<f64>) -> proto::Candidate {
        proto::Candidate {
            index: 3,
            member_keyframe_ids: (0..members.len() as u64).collect(),
            member_count: members.len() as u32,
            members,
            loop_closure_probability: predicted,
            status: proto::CandidateStatus::Evaluated.into(),
            ..Default::default()
        }
    }

    /// Values whose shortest decimals are long, tiny, huge, or zero of
    /// either sign.
    fn awkward() -> Vec<proto::AttemptMember> {
        vec![
            member(0.1 + 0.2, 12.25),
            member(1.0 / 3.0, std::f64::consts::PI * 1e7),
            member(f64::MIN_POSITIVE, 5e-324),
            member(-0.0, 0.0),
            member(1.0, 1e300),
            member(0.999_999_999_999_999_9, 123_456_789.012_345_68),
        ]
    }

    /// An attempt's bits: members, closed, predicted, time.
    type Bits = (Vec<(u64, u64)>, bool, Option<u64>, Option<u64>);

    fn bits(a: &[Attempt]) -> Vec<Bits> {
        a.iter()
            .map(|a| {
                (
                    a.members.iter().map(|m| (m.view_score.to_bits(), m.l_minus.to_bits())).collect(),
                    a.closed,
                    a.predicted.map(f64::to_bits),
                    a.time.map(f64::to_bits),
                )
            })
            .collect()
    }

    #[test]
    fn a_log_round_trips_through_json_lines_bit_for_bit() {
        let mut log = AttemptLog::new();
        let t = log.propose(&target(awkward(), Some(0.7312345678901234))).unwrap();
        log.resolve_at(t, true, 1_700_000_000.123_456_7).unwrap();
        let t = log.propose(&target(vec![member(0.5, 3.0)], None)).unwrap();
        log.resolve(t, false).unwrap();
        let text = log.to_jsonl();
        assert_eq!(text.lines().count(), 2);
        assert!(text.ends_with("\"closed\": false}\n"), "{text}");
        let back = AttemptLog::from_jsonl(&text).unwrap();
        assert_eq!(bits(back.attempts()), bits(log.attempts()));
        assert_eq!(back.to_jsonl(), text, "written again, the same bytes");
        let mut out = Vec::new();
        log.write_to(&mut out).unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), text);
    }

    #[test]
    fn the_written_line_is_the_documented_format() {
        let a = Attempt { members: vec![member(0.5, 12.25), member(1.0, 3.0)], closed: true, predicted: Some(0.25), time: Some(31.5) };
        assert_eq!(
            a.to_json_line(),
            "{\"members\": [{\"view_score\": 0.5, \"l_minus\": 12.25}, {\"view_score\": 1.0, \"l_minus\": 3.0}], \"closed\": true, \"predicted\": 0.25, \"time\": 31.5}\n"
        );
        let a = Attempt { predicted: None, time: None, closed: false, ..a };
        assert!(a.to_json_line().ends_with("], \"closed\": false}\n"));
    }

    #[test]
    fn unknown_keys_blank_lines_and_integers_are_read() {
        let text = "\u{feff}{\"robot\": \"rover-7\", \"members\": [{\"view_score\": 1, \"l_minus\": 0, \"keyframe\": 17}], \"closed\": true, \"target\": {\"id\": 4}}\r\n\
                    \n   \n\
                    {\"members\": [{\"view_score\": 0.25, \"l_minus\": 2.5}], \"closed\": false, \"predicted\": null, \"time\": 12}\n";
        let log = AttemptLog::from_jsonl(text).unwrap();
        assert_eq!(
            log.attempts(),
            [
                Attempt { members: vec![member(1.0, 0.0)], closed: true, predicted: None, time: None },
                Attempt { members: vec![member(0.25, 2.5)], closed: false, predicted: None, time: Some(12.0) },
            ]
        );
        assert_eq!(log.unwritten(), 0, "read from a file: written");
    }

    #[test]
    fn a_rejected_line_names_its_number_and_field() {
        let good = "{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": true}\n";
        let error = |bad: &str| {
            let e = AttemptLog::from_jsonl(&format!("{good}\n{good}{bad}\n{good}")).unwrap_err();
            let LogError::Line { line, ref field, .. } = e else { panic!("{e}") };
            assert_eq!(line, 4, "{e}");
            (field.clone(), e.to_string())
        };
        for (bad, field, text) in [
            ("{\"members\": [{\"view_score\": 2, \"l_minus\": 1}], \"closed\": true}", Some("members[0].view_score"), "line 4: members[0].view_score: must be in [0, 1], got 2"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}, {\"view_score\": 0.5, \"l_minus\": -1}], \"closed\": true}", Some("members[1].l_minus"), "line 4: members[1].l_minus: must be >= 0 metres, got -1"),
            ("{\"members\": [{\"view_score\": 0.5}], \"closed\": true}", Some("members[0].l_minus"), "line 4: members[0].l_minus: must be a number"),
            ("{\"members\": [{\"view_score\": \"high\", \"l_minus\": 1}], \"closed\": true}", Some("members[0].view_score"), "must be a number"),
            ("{\"members\": [], \"closed\": true}", Some("members"), "line 4: members: must not be empty"),
            ("{\"members\": {}, \"closed\": true}", Some("members"), "line 4: members: must be a list"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}]}", Some("closed"), "line 4: closed: must be true or false"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": 1}", Some("closed"), "must be true or false"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": true, \"predicted\": 1.5}", Some("predicted"), "line 4: predicted: must be in [0, 1], got 1.5"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": true, \"time\": \"noon\"}", Some("time"), "line 4: time: must be a number"),
            ("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": tru", None, "line 4: not JSON"),
            ("[1, 2]", None, "line 4: must be a JSON object"),
        ] {
            let (f, e) = error(bad);
            assert_eq!(f.as_deref(), field, "{bad}: {e}");
            assert!(e.contains(text), "{bad}: {e}");
        }
    }

    #[test]
    fn a_loaded_file_is_named_in_its_errors() {
        let dir = std::env::temp_dir().join(format!("alc-client-attempts-{}-named", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.jsonl");
        std::fs::write(&path, "{\"members\": [], \"closed\": true}\n").unwrap();
        let e = AttemptLog::load(&path).unwrap_err().to_string();
        assert_eq!(e, format!("{}: line 1: members: must not be empty", path.display()));
        let missing = dir.join("missing.jsonl");
        assert!(matches!(AttemptLog::load(&missing), Err(LogError::Io { .. })));
        assert!(AttemptLog::open(&missing).unwrap().is_empty(), "no file yet: an empty log");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn pending_trips_are_not_written_and_append_writes_each_attempt_once() {
        let dir = std::env::temp_dir().join(format!("alc-client-attempts-{}-append", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("attempts.jsonl");
        let _ = std::fs::remove_file(&path);

        let mut log = AttemptLog::open(&path).unwrap();
        let first = log.propose(&target(vec![member(0.5, 1.0)], Some(0.5))).unwrap();
        let second = log.propose(&target(vec![member(0.75, 2.0)], Some(0.75))).unwrap();
        assert_eq!((log.pending(), log.len()), (2, 0));
        assert_eq!(log.to_jsonl(), "", "pending trips are no attempts");
        assert_eq!(log.append(&path).unwrap(), 0);
        assert!(!path.exists(), "nothing to write, no file");

        log.resolve(second, true).unwrap();
        assert_eq!(log.append(&path).unwrap(), 1);
        assert_eq!(log.append(&path).unwrap(), 0, "written once");
        log.resolve(first, false).unwrap();
        let third = log.propose(&target(vec![member(1.0, 3.0)], None)).unwrap();
        assert_eq!(log.append(&path).unwrap(), 1);
        assert_eq!(log.pending(), 1);

        // The next start reads what was written, in the order resolved.
        let mut again = AttemptLog::open(&path).unwrap();
        assert_eq!(again.attempts(), log.attempts());
        assert_eq!(again.attempts().iter().map(|a| a.closed).collect::<Vec<_>>(), [true, false]);
        assert_eq!(again.unwritten(), 0);
        assert_eq!(again.resolve(third, true).unwrap_err(), AttemptError::UnknownTicket(third), "another log's ticket");
        log.abandon(third).unwrap();
        assert_eq!(log.resolve(third, true).unwrap_err(), AttemptError::UnknownTicket(third), "abandoned");
        assert_eq!(log.resolve(second, true).unwrap_err(), AttemptError::UnknownTicket(second), "resolved already");
        again.push(Attempt { members: vec![member(0.0, 0.0)], closed: false, predicted: None, time: Some(5.0) }).unwrap();
        assert_eq!(again.append(&path).unwrap(), 1);
        assert_eq!(AttemptLog::load(&path).unwrap().len(), 3);
        // A last line without its newline is not joined with the next.
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.trim_end()).unwrap();
        again.push(Attempt { members: vec![member(0.5, 0.5)], closed: true, predicted: None, time: None }).unwrap();
        assert_eq!(again.append(&path).unwrap(), 1);
        assert_eq!(AttemptLog::load(&path).unwrap().attempts(), again.attempts());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_candidate_without_members_is_refused() {
        let mut log = AttemptLog::new();
        let mut pruned = target(vec![], None);
        pruned.status = proto::CandidateStatus::Pruned.into();
        pruned.member_keyframe_ids = vec![4, 5];
        let e = log.propose(&pruned).unwrap_err();
        assert_eq!(e, AttemptError::NoMembers { index: 3, status: "CANDIDATE_STATUS_PRUNED".into() });
        assert!(e.to_string().contains("only an EVALUATED candidate"), "{e}");
        let mut odd = target(vec![member(0.5, 1.0)], Some(0.5));
        odd.member_keyframe_ids.push(9);
        assert!(matches!(log.propose(&odd), Err(AttemptError::MemberMismatch { members: 1, ids: 2, .. })));
        let e = log.propose(&target(vec![member(0.5, 1.0), member(0.5, f64::NAN)], None)).unwrap_err();
        assert_eq!(e.to_string(), "members[1].l_minus: must be >= 0 metres, got NaN");
        assert!(log.push(Attempt { members: vec![], closed: true, predicted: None, time: None }).is_err());
        assert_eq!((log.pending(), log.len()), (0, 0));
    }

    #[test]
    fn logs_of_several_robots_pool() {
        let mut a = AttemptLog::from_jsonl("{\"members\": [{\"view_score\": 0.5, \"l_minus\": 1}], \"closed\": true}\n").unwrap();
        let mut b = AttemptLog::new();
        let t = b.propose(&target(vec![member(0.25, 4.0), member(0.75, 8.0)], Some(0.4))).unwrap();
        b.resolve(t, false).unwrap();
        let _still_pending = b.propose(&target(vec![member(1.0, 1.0)], None)).unwrap();
        a.merge(&b);
        a.extend([Attempt { members: vec![member(1.0, 2.0)], closed: true, predicted: None, time: None }]);
        assert_eq!(a.len(), 3);
        assert_eq!((a.pending(), b.pending()), (0, 1), "pending trips stay with their log");
        assert_eq!(a.unwritten(), 2, "the pooled attempts are not in a's file");
        assert_eq!(a.attempts()[1], b.attempts()[0]);
        // Concatenated files read as the pooled log.
        let pooled = AttemptLog::from_jsonl(&(AttemptLog::from_jsonl(&a.to_jsonl()).unwrap().to_jsonl())).unwrap();
        assert_eq!(pooled.attempts(), a.attempts());

        let request = a.calibrate_request(None);
        assert_eq!(request.attempts.len(), 3);
        assert_eq!(request.attempts[1], proto::LoopClosureAttempt { members: vec![member(0.25, 4.0), member(0.75, 8.0)], closed: false });
        assert_eq!((request.prior_view_score_gain, request.prior_loop_closure_length_scale, request.prior_log_sd), (None, None, None));
    }

    #[test]
    fn the_request_centres_the_prior_on_the_parameters_in_use_and_fits_the_limits() {
        let mut log = AttemptLog::new();
        for k in 0..5 {
            log.push(Attempt { members: vec![member(0.5, k as f64); k + 1], closed: k % 2 == 0, predicted: None, time: None }).unwrap();
        }
        let in_use = proto::PlannerParameters { view_score_gain: Some(0.8), loop_closure_length_scale: Some(12.0), min_view_score: Some(0.1), ..Default::default() };
        let r = log.calibrate_request(Some(&in_use));
        assert_eq!((r.prior_view_score_gain, r.prior_loop_closure_length_scale), (Some(0.8), Some(12.0)));
        let sizes = |r: &proto::CalibrateLoopClosureRequest| r.attempts.iter().map(|a| a.members.len()).collect::<Vec<_>>();
        assert_eq!(sizes(&r), [1, 2, 3, 4, 5]);
        assert_eq!(sizes(&log.calibrate_request_newest(None, 3, 1000)), [3, 4, 5], "the newest three");
        assert_eq!(sizes(&log.calibrate_request_newest(None, 10, 9)), [4, 5], "4 + 5 members fit in 9");
        assert_eq!(sizes(&log.calibrate_request_newest(None, 10, 8)), [5]);
        assert!(log.calibrate_request_newest(None, 10, 4).attempts.is_empty());
        assert_eq!(sizes(&log.calibrate_request_newest(None, SERVER_MAX_ATTEMPTS, SERVER_MAX_ATTEMPT_MEMBERS)), [1, 2, 3, 4, 5]);
    }

    #[test]
    fn applying_a_calibration_replaces_p_lc_and_keeps_the_rest() {
        let mut parameters = proto::PlannerParameters {
            view_score_gain: Some(2.0),
            min_view_score: Some(0.2),
            loop_closure_recalibration: Some(proto::LoopClosureRecalibration { intercept: 1.0, slope: 0.5 }),
            ..Default::default()
        };
        let paper = proto::PlannerParameters { view_score_gain: Some(0.3), loop_closure_length_scale: Some(150.0), ..Default::default() };
        apply_calibration(&mut parameters, &paper);
        assert_eq!(
            parameters,
            proto::PlannerParameters { view_score_gain: Some(0.3), loop_closure_length_scale: Some(150.0), min_view_score: Some(0.2), ..Default::default() },
            "the old recalibration goes"
        );
        let recalibrated = proto::PlannerParameters { loop_closure_recalibration: Some(proto::LoopClosureRecalibration { intercept: -0.5, slope: 2.0 }), ..paper };
        apply_calibration(&mut parameters, &recalibrated);
        assert_eq!(parameters.loop_closure_recalibration, recalibrated.loop_closure_recalibration);
    }
}
