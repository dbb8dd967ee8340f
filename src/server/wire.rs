//! The per-request limits checked on the wire bytes, before decoding.
//!
//! prost decodes a whole request before the service can look at its sizes,
//! and decoding a repeated field grows its `Vec` by doubling: 8,390,000
//! edges of 6 bytes each (50 MB on the wire) become a 2 GiB allocation of
//! decoded `Edge`s before the edge limit is ever compared. So the planning
//! calls' message is collected and walked here first, field by field,
//! counting what [`Limits`] bound without decoding any of it; a request
//! over a limit is refused with the same RESOURCE_EXHAUSTED that the
//! service's own check gives ([`Limits::refusal`]), and any other is passed
//! on, its bytes untouched. `CalibrateLoopClosure` is walked the same way
//! for its attempts and their members ([`scan_attempts`],
//! [`Limits::attempts_refusal`]).

use super::{HttpRequest, HttpResponse};
use crate::api::limits::{Limits, RequestCounts};
use http_body::{Body as _, Frame};
use std::pin::Pin;
use std::task::{Context, Poll};
use tonic::body::Body;
use tonic::codegen::{BoxFuture, Bytes};
use tower::Service;

// Wire types (protobuf encoding).
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const START_GROUP: u8 = 3;
const END_GROUP: u8 = 4;
const FIXED32: u8 = 5;

/// How deep groups may nest, as prost allows (its `RECURSION_LIMIT`).
const MAX_DEPTH: u32 = 100;

/// The counts of an encoded `ComputeTargetRequest` or `ShouldTriggerRequest`
/// (both carry `graph` = 1, `map` = 2 and `lighthouses` = 4), as prost would
/// decode them: fields that occur more than once merge (the graph's
/// keyframes and edges add up; the map's `width`, `height` and `data` are
/// the last ones sent), lighthouse ids count packed and unpacked alike.
/// `long_lighthouse` is the first lighthouse over
/// `max_lighthouse_keyframes`.
///
/// Malformed bytes end the walk: the counts are then those of the bytes
/// before the fault, which prost too would have decoded (and allocated)
/// before failing on it, so a request over a limit is refused however it
/// ends. Below the limits, such a request is left to prost, which answers
/// it as it always did.
pub fn scan(message: &[u8], max_lighthouse_keyframes: usize) -> RequestCounts {
    let mut counts = RequestCounts::default();
    // `None` is a malformed message: the counts so far stand.
    let _ = request(message, max_lighthouse_keyframes, &mut counts);
    counts
}

/// The request's own fields.
fn request(message: &[u8], max_ids: usize, c: &mut RequestCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (1, LEN) => graph(r.bytes()?, c)?,
            (2, LEN) => map(r.bytes()?, c)?,
            (4, LEN) => {
                let index = c.lighthouses;
                c.lighthouses += 1;
                let ids = lighthouse_ids(r.bytes()?)?;
                if ids > max_ids && c.long_lighthouse.is_none() {
                    c.long_lighthouse = Some((index, ids));
                }
            }
            (7, LEN) => graph_update(r.bytes()?, max_ids, c)?,
            (8, LEN) => map_update(r.bytes()?, c)?,
            // A known field with the wrong wire type: prost refuses it.
            (1 | 2 | 4 | 7 | 8, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// `GraphUpdate`: added_keyframes = 2, updated_keyframes = 4 and the
/// entries of moved_planar = 7 and moved_spatial = 8 count as its keyframe
/// entries, added_edges = 3 as its edges, added_lighthouses = 5 as
/// lighthouses (numbered after the request's own).
fn graph_update(message: &[u8], max_ids: usize, c: &mut RequestCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (2 | 4, LEN) => {
                r.bytes()?;
                c.update_keyframes += 1;
            }
            (3, LEN) => {
                r.bytes()?;
                c.update_edges += 1;
            }
            (5, LEN) => {
                let index = c.lighthouses;
                c.lighthouses += 1;
                let ids = lighthouse_ids(r.bytes()?)?;
                if ids > max_ids && c.long_lighthouse.is_none() {
                    c.long_lighthouse = Some((index, ids));
                }
            }
            (7, LEN) => c.update_keyframes += moves(r.bytes()?, 4)?,
            (8, LEN) => c.update_keyframes += moves(r.bytes()?, 8)?,
            (2..=5 | 7 | 8, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// `PlanarMoves` (`columns` = 4) or `SpatialMoves` (8): the longest of its
/// columns, fields 1 to `columns` (packed or not), which is what decoding
/// them costs per entry, counted as keyframes.
fn moves(message: &[u8], columns: u32) -> Option<usize> {
    let mut counts = [0usize; 8];
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (f, LEN) if (1..=columns).contains(&f) => {
                let mut packed = Reader(r.bytes()?);
                while !packed.0.is_empty() {
                    packed.varint()?;
                    counts[f as usize - 1] += 1;
                }
            }
            (f, VARINT) if (1..=columns).contains(&f) => {
                r.varint()?;
                counts[f as usize - 1] += 1;
            }
            (f, _) if (1..=columns).contains(&f) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    counts.into_iter().max()
}

/// `MapUpdate`: patches = 3, counted without being walked.
fn map_update(message: &[u8], c: &mut RequestCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (3, LEN) => {
                r.bytes()?;
                c.patches += 1;
            }
            (3, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// `PoseGraph`: keyframes = 1, edges = 2, counted without being walked.
fn graph(message: &[u8], c: &mut RequestCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (1, LEN) => {
                r.bytes()?;
                c.keyframes += 1;
            }
            (2, LEN) => {
                r.bytes()?;
                c.edges += 1;
            }
            (1 | 2, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// `OccupancyGrid`: width = 3, height = 4 (uint32: prost keeps the low 32
/// bits of the varint), data = 5.
fn map(message: &[u8], c: &mut RequestCounts) -> Option<()> {
    let (width, height, cells) = c.map.get_or_insert((0, 0, 0));
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (3, VARINT) => *width = r.varint()? as u32,
            (4, VARINT) => *height = r.varint()? as u32,
            (5, LEN) => *cells = r.bytes()?.len() as u64,
            (3..=5, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// The number of `keyframe_ids` (field 2, repeated uint64) of a
/// `Lighthouse`: one per varint of a packed run, one per unpacked value.
fn lighthouse_ids(message: &[u8]) -> Option<usize> {
    let mut ids = 0;
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (2, LEN) => {
                let mut packed = Reader(r.bytes()?);
                while !packed.0.is_empty() {
                    packed.varint()?;
                    ids += 1;
                }
            }
            (2, VARINT) => {
                r.varint()?;
                ids += 1;
            }
            (2, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(ids)
}

/// The attempts of an encoded `CalibrateLoopClosureRequest` (`attempts` =
/// 1, repeated `LoopClosureAttempt`) and their members in all (`members` =
/// 1 inside each, repeated `AttemptMember`), as prost would decode them:
/// every occurrence of a repeated message field is one more element, so a
/// request sent in pieces adds up; members are counted without being
/// walked. Malformed bytes end the walk as in [`scan`]: the counts are
/// those of the bytes before the fault.
pub fn scan_attempts(message: &[u8]) -> AttemptCounts {
    let mut counts = AttemptCounts::default();
    let _ = calibrate_request(message, &mut counts);
    counts
}

/// What [`scan_attempts`] counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AttemptCounts {
    /// `attempts` entries.
    pub attempts: usize,
    /// `members` entries over all attempts.
    pub members: usize,
}

/// `CalibrateLoopClosureRequest`: attempts = 1; the prior's fields
/// (2 to 4, doubles) and unknown fields are skipped.
fn calibrate_request(message: &[u8], c: &mut AttemptCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (1, LEN) => {
                let attempt = r.bytes()?;
                c.attempts += 1;
                attempt_members(attempt, c)?;
            }
            (1, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// `LoopClosureAttempt`: members = 1, counted without being walked.
fn attempt_members(message: &[u8], c: &mut AttemptCounts) -> Option<()> {
    let mut r = Reader(message);
    while !r.0.is_empty() {
        match r.key()? {
            (1, LEN) => {
                r.bytes()?;
                c.members += 1;
            }
            (1, _) => return None,
            (field, wire) => r.skip(field, wire, 0)?,
        }
    }
    Some(())
}

/// The unread rest of a message; every read is `None` where prost would
/// fail to decode.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    /// A varint of at most 10 bytes whose 10th is at most 1 (prost's rule).
    fn varint(&mut self) -> Option<u64> {
        let mut value = 0u64;
        for (i, &b) in self.0.iter().enumerate().take(10) {
            if i == 9 && b > 1 {
                return None;
            }
            value |= u64::from(b & 0x7f) << (7 * i);
            if b < 0x80 {
                self.0 = &self.0[i + 1..];
                return Some(value);
            }
        }
        None
    }

    /// A field key: its number (at least 1, the key at most `u32::MAX`)
    /// and its wire type (0 to 5).
    fn key(&mut self) -> Option<(u32, u8)> {
        let key = self.varint()?;
        let key = u32::try_from(key).ok()?;
        let (field, wire) = (key >> 3, (key & 7) as u8);
        (field >= 1 && wire <= FIXED32).then_some((field, wire))
    }

    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let (head, rest) = self.0.split_at_checked(n)?;
        self.0 = rest;
        Some(head)
    }

    /// A length-delimited payload.
    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.varint()?).ok()?;
        self.take(n)
    }

    /// Skips a field the limits do not look at, groups included (up to
    /// prost's nesting limit); a stray end of group is malformed.
    fn skip(&mut self, field: u32, wire: u8, depth: u32) -> Option<()> {
        if depth >= MAX_DEPTH {
            return None;
        }
        match wire {
            VARINT => self.varint().map(drop),
            FIXED64 => self.take(8).map(drop),
            LEN => self.bytes().map(drop),
            FIXED32 => self.take(4).map(drop),
            START_GROUP => loop {
                match self.key()? {
                    (inner, END_GROUP) => return (inner == field).then_some(()),
                    (inner, wire) => self.skip(inner, wire, depth + 1)?,
                }
            },
            _ => None,
        }
    }
}

/// The calls whose requests the limits bound, by what is counted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scanned {
    /// `ComputeTarget`, `ShouldTrigger`: [`scan`].
    Planning,
    /// `CalibrateLoopClosure`: [`scan_attempts`].
    Calibration,
}

impl Scanned {
    fn of(path: &str) -> Option<Self> {
        match path {
            "/alc.v1.ActiveLoopClosure/ComputeTarget" | "/alc.v1.ActiveLoopClosure/ShouldTrigger" => Some(Self::Planning),
            "/alc.v1.ActiveLoopClosure/CalibrateLoopClosure" => Some(Self::Calibration),
            _ => None,
        }
    }

    /// Why `message` is refused, in the words of the service's own check.
    fn refusal(self, message: &[u8], limits: &Limits) -> Option<String> {
        match self {
            Self::Planning => limits.refusal(&scan(message, limits.max_lighthouse_keyframes)),
            Self::Calibration => {
                let c = scan_attempts(message);
                limits.attempts_refusal(c.attempts, c.members)
            }
        }
    }
}

/// The gRPC message prefix: the compressed flag and the length (big endian).
const PREFIX: usize = 5;

/// Compressed requests of at most this many bytes, that inflate to at most
/// as many, are decompressed on the I/O thread that read them (tens of
/// microseconds at most); larger ones on the blocking pool.
const INLINE_BYTES: usize = 64 * 1024;

/// In front of the generated planning server (after authentication and
/// admission, see `serve_with_health`): collects a call's first message,
/// up to `max_message_bytes`, refuses it when [`scan`] (a planning call)
/// or [`scan_attempts`] (`CalibrateLoopClosure`) finds it over a limit,
/// and otherwise passes the call on with a body that replays the
/// collected bytes and then the rest of the original.
///
/// A message compressed with gzip or zstd (`grpc-encoding`) is
/// decompressed here, on the blocking pool and at most `max_message_bytes`
/// of it (RESOURCE_EXHAUSTED beyond), scanned like any other, and passed
/// on uncompressed, so it is decompressed once.
///
/// Left to tonic, untouched, so that its answers stay as they are: a
/// message whose prefix announces more than `max_message_bytes` (tonic
/// answers OUT_OF_RANGE from the prefix alone, before reading the body), a
/// message compressed with an encoding the server does not accept (tonic
/// answers UNIMPLEMENTED), and a body that ends, fails or sends trailers
/// before its message is complete.
#[derive(Clone)]
pub(crate) struct WireLimits<S> {
    inner: S,
    limits: Limits,
    max_message_bytes: usize,
}

impl<S> WireLimits<S> {
    pub(crate) fn new(inner: S, limits: Limits, max_message_bytes: usize) -> Self {
        Self { inner, limits, max_message_bytes }
    }
}

impl<S> Service<HttpRequest> for WireLimits<S>
where
    S: Service<HttpRequest, Response = HttpResponse> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        let Some(scanned) = Scanned::of(request.uri().path()) else {
            return Box::pin(self.inner.call(request));
        };
        // Called once a worker slot is free (inside the concurrency
        // limit): the call's wait in the queue ends here, and
        // its decoding (reading, decompressing, scanning) begins.
        let record = request.extensions().get::<std::sync::Arc<crate::metrics::CallRecord>>().cloned();
        if let Some(record) = &record {
            record.left_queue();
        }
        // The service that was made ready goes with the call (the body is
        // read before it is called); a clone takes its place here.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let (limits, max) = (self.limits, self.max_message_bytes);
        Box::pin(async move {
            let method = super::layers::method_of(request.uri().path());
            let (mut parts, body) = request.into_parts();
            let encoding = parts.headers.get("grpc-encoding").and_then(|v| v.to_str().ok()).and_then(Encoding::parse);
            let (mut replay, message) = collect(body, max, encoding.is_some()).await;
            if let Some(length) = message {
                let compressed = replay.head[0] != 0;
                let plain = match encoding.filter(|_| compressed) {
                    Some(encoding) => {
                        let data = &replay.head[PREFIX..PREFIX + length];
                        // A small message here, without a hand-off; a
                        // larger one, or one that inflates further, on the
                        // blocking pool.
                        let inflated = match encoding.decompress_small(data, max) {
                            Some(answer) => Ok(answer),
                            None => {
                                let data = data.to_vec();
                                tokio::task::spawn_blocking(move || encoding.decompress(&data, max)).await
                            }
                        };
                        match inflated {
                            Ok(Ok(framed)) => {
                                if let Some(record) = &record {
                                    record.metrics().request_decompressed(encoding.name(), length, framed.len() - PREFIX);
                                }
                                Some(framed)
                            }
                            Ok(Err(status)) => {
                                tracing::info!(method, "refused before decoding: {}", status.message());
                                return Ok(status.into_http());
                            }
                            Err(e) => {
                                let status = tonic::Status::internal(format!("decompressing the request failed: {e}"));
                                return Ok(status.into_http());
                            }
                        }
                    }
                    None => None,
                };
                let bytes = plain.as_deref().map_or(&replay.head[PREFIX..PREFIX + length], |framed| &framed[PREFIX..]);
                if let Some(why) = scanned.refusal(bytes, &limits) {
                    tracing::info!(method, "refused before decoding: {why}");
                    return Ok(tonic::Status::resource_exhausted(why).into_http());
                }
                if let Some(framed) = plain {
                    // Decompressed once, here: tonic gets the message as if
                    // it had been sent uncompressed. The response's
                    // compression follows grpc-accept-encoding, untouched.
                    replay.replace_first(length, framed);
                    parts.headers.remove("grpc-encoding");
                }
            }
            inner.call(HttpRequest::from_parts(parts, Body::new(replay.into_body()))).await
        })
    }
}

/// A request compression the server accepts (`grpc-encoding`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Gzip,
    Zstd,
}

impl Encoding {
    fn parse(name: &str) -> Option<Self> {
        match name {
            "gzip" => Some(Self::Gzip),
            "zstd" => Some(Self::Zstd),
            _ => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Gzip => "gzip",
            Self::Zstd => "zstd",
        }
    }

    /// `data` decompressed, at most `max` bytes of it, as an uncompressed
    /// gRPC frame (the prefix, then the message): a message that inflates
    /// beyond is refused as soon as it passes `max` (memory stays within
    /// `max` plus the decoder's window), and corrupt data is INTERNAL, as
    /// tonic answers it.
    fn decompress(self, data: &[u8], max: usize) -> Result<Vec<u8>, tonic::Status> {
        self.answer(data, max, self.inflate(data, max))
    }

    /// [`Encoding::decompress`] of a message of at most [`INLINE_BYTES`]
    /// that inflates to at most as many (cheap enough for an I/O thread);
    /// `None` for a larger one, which goes to the blocking pool.
    fn decompress_small(self, data: &[u8], max: usize) -> Option<Result<Vec<u8>, tonic::Status>> {
        if data.len() > INLINE_BYTES {
            return None;
        }
        let limit = INLINE_BYTES.min(max);
        match self.inflate(data, limit) {
            Ok(None) if limit < max => None,
            inflated => Some(self.answer(data, max, inflated)),
        }
    }

    /// `data` decompressed into a frame, `None` when it inflates past
    /// `limit` (it stops there).
    fn inflate(self, data: &[u8], limit: usize) -> std::io::Result<Option<Vec<u8>>> {
        use std::io::Read;
        let mut out = Vec::with_capacity(PREFIX + data.len().saturating_mul(4).min(limit));
        out.resize(PREFIX, 0);
        let most = limit as u64 + 1;
        match self {
            Self::Gzip => flate2::read::GzDecoder::new(data).take(most).read_to_end(&mut out)?,
            // The thread's decoder, kept from message to message.
            Self::Zstd => super::compress::with_decoder(|c| zstd::stream::read::Decoder::with_context(data, c).take(most).read_to_end(&mut out))?,
        };
        Ok((out.len() - PREFIX <= limit).then_some(out))
    }

    /// The answer to a decompression of `data`: the frame, or why not.
    fn answer(self, data: &[u8], max: usize, inflated: std::io::Result<Option<Vec<u8>>>) -> Result<Vec<u8>, tonic::Status> {
        match inflated {
            Err(e) => Err(tonic::Status::internal(format!("request: not valid {} data: {e}", self.name()))),
            Ok(None) => Err(tonic::Status::resource_exhausted(format!(
                "request: more than {max} bytes once decompressed from {} ({} bytes sent); the limit is --max-message-bytes",
                self.name(),
                data.len()
            ))),
            Ok(Some(mut out)) => {
                // plain <= max <= 2 GiB (--max-message-bytes), so the
                // frame's u32 length holds it.
                let plain = out.len() - PREFIX;
                out[1..PREFIX].copy_from_slice(&(plain as u32).to_be_bytes());
                Ok(out)
            }
        }
    }
}

/// What was read of a request body, to be replayed in order before the
/// rest of it.
struct Replay {
    /// The data read, in one buffer.
    head: Vec<u8>,
    /// A frame that ended the collection early (trailers or an error).
    held: Option<Result<Frame<Bytes>, tonic::Status>>,
    /// The body still to read; `None` once it ended.
    rest: Option<Body>,
}

/// Reads `body` until its first message is complete; with the message's
/// length when it is (at most `max` bytes; compressed only when
/// `compressed_ok`), found at `head[PREFIX..PREFIX + length]`.
async fn collect(body: Body, max: usize, compressed_ok: bool) -> (Replay, Option<usize>) {
    let mut replay = Replay { head: Vec::new(), held: None, rest: Some(body) };
    let mut wanted = PREFIX;
    let mut length = None;
    while let Some(body) = replay.rest.as_mut() {
        if replay.head.len() >= wanted {
            if length.is_some() {
                break;
            }
            let prefix = &replay.head[..PREFIX];
            let n = u32::from_be_bytes([prefix[1], prefix[2], prefix[3], prefix[4]]) as usize;
            if !(prefix[0] == 0 || (prefix[0] == 1 && compressed_ok)) || n > max {
                return (replay, None);
            }
            // As tonic does, room for the announced length at once, which
            // is at most `max`: one buffer, no doubling.
            replay.head.reserve_exact((PREFIX + n).saturating_sub(replay.head.len()));
            wanted = PREFIX + n;
            length = Some(n);
            continue;
        }
        match std::future::poll_fn(|cx| Pin::new(&mut *body).poll_frame(cx)).await {
            None => replay.rest = None,
            Some(Ok(frame)) => match frame.into_data() {
                Ok(data) => replay.head.extend_from_slice(&data),
                Err(other) => {
                    replay.held = Some(Ok(other));
                    break;
                }
            },
            Some(Err(e)) => {
                replay.held = Some(Err(e));
                break;
            }
        }
    }
    let complete = replay.head.len() >= wanted;
    (replay, length.filter(|_| complete))
}

impl Replay {
    /// Puts `framed` (a whole uncompressed frame, prefix included) in
    /// place of the first message (`length` bytes after its prefix); its
    /// buffer becomes the head, so the message is not copied again.
    fn replace_first(&mut self, length: usize, mut framed: Vec<u8>) {
        framed.extend_from_slice(&self.head[PREFIX + length..]);
        self.head = framed;
    }

    fn into_body(self) -> ReplayBody {
        let head = (!self.head.is_empty()).then(|| Bytes::from(self.head));
        ReplayBody { head, held: self.held, rest: self.rest }
    }
}

/// The collected data as one frame, then the held frame, then the rest.
struct ReplayBody {
    head: Option<Bytes>,
    held: Option<Result<Frame<Bytes>, tonic::Status>>,
    rest: Option<Body>,
}

impl http_body::Body for ReplayBody {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        if let Some(head) = self.head.take() {
            return Poll::Ready(Some(Ok(Frame::data(head))));
        }
        if let Some(held) = self.held.take() {
            return Poll::Ready(Some(held));
        }
        match self.rest.as_mut() {
            Some(rest) => Pin::new(rest).poll_frame(cx),
            None => Poll::Ready(None),
        }
    }

    fn is_end_stream(&self) -> bool {
        self.head.is_none() && self.held.is_none() && self.rest.as_ref().is_none_or(|r| r.is_end_stream())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto;
    use prost::Message;

    fn request() -> proto::ComputeTargetRequest {
        let mut r = alc_scenarios::fig1_loop();
        r.lighthouses = vec![
            proto::Lighthouse { id: 1, keyframe_ids: vec![1, 2, 300] },
            proto::Lighthouse { id: 2, keyframe_ids: vec![1, 2, 3, 4, 5] },
        ];
        r
    }

    /// The counts of the service's own check on the decoded request.
    fn decoded(r: &proto::ComputeTargetRequest, max_ids: usize) -> RequestCounts {
        RequestCounts::carried_by(&crate::api::resolve::Parts::from(r.clone()), max_ids)
    }

    #[test]
    fn the_scan_counts_updates_as_prost_decodes_them() {
        let mut r = request();
        let g = r.graph.take().unwrap();
        r.lighthouses.truncate(1);
        r.graph_update = Some(proto::GraphUpdate {
            base_digest: "blake3:00".into(),
            added_keyframes: g.keyframes[..3].to_vec(),
            updated_keyframes: g.keyframes[3..5].to_vec(),
            added_edges: g.edges.clone(),
            added_lighthouses: vec![proto::Lighthouse { id: 7, keyframe_ids: vec![1; 9] }],
            robot_keyframe_id: Some(1),
            moved_planar: Some(proto::PlanarMoves { ids: vec![1, 2], x_xor: vec![1 << 40, 3, 0], y_xor: vec![], yaw_xor: vec![7] }),
            moved_spatial: Some(proto::SpatialMoves { ids: vec![3], qw_xor: vec![1, 2, 3, 4], ..Default::default() }),
        });
        r.map = None;
        r.map_update = Some(proto::MapUpdate {
            base_digest: "blake3:00".into(),
            resize: Some(proto::MapResize { origin: None, width: 9, height: 9 }),
            patches: vec![proto::MapPatch { x: 1, y: 1, width: 1, height: 1, data: vec![0] }; 5],
        });
        let bytes = r.encode_to_vec();
        for max_ids in [0, 3, 8, 10] {
            assert_eq!(scan(&bytes, max_ids), decoded(&r, max_ids), "max ids {max_ids}");
        }
        let c = scan(&bytes, 8);
        // 3 added, 2 updated, 3 moved in the plane and 4 in 3D (the
        // longest columns).
        assert_eq!((c.keyframes, c.edges, c.update_keyframes, c.update_edges), (0, 0, 3 + 2 + 3 + 4, g.edges.len()));
        assert_eq!((c.lighthouses, c.patches, c.long_lighthouse), (2, 5, Some((1, 9))));
    }

    #[test]
    fn the_scan_counts_what_prost_decodes() {
        let r = request();
        let bytes = r.encode_to_vec();
        for max_ids in [0, 3, 4, 10] {
            assert_eq!(scan(&bytes, max_ids), decoded(&r, max_ids), "max ids {max_ids}");
        }
        let trigger = r.should_trigger_request(2.0).encode_to_vec();
        assert_eq!(scan(&trigger, 3), decoded(&r, 3));
    }

    /// A field sent twice merges in prost: the graph's repeated fields add
    /// up, the map's scalars and data are the last ones; unknown fields of
    /// every wire type (groups too) are skipped; unpacked ids count.
    #[test]
    fn merged_fields_unknown_fields_and_unpacked_ids_count_as_prost_decodes_them() {
        let r = request();
        let mut bytes = r.encode_to_vec();
        let mut second = proto::ComputeTargetRequest {
            graph: r.graph.clone(),
            map: Some(proto::OccupancyGrid { width: 7, data: vec![0; 3], ..Default::default() }),
            ..Default::default()
        }
        .encode_to_vec();
        // Unknown fields: 11 varint, 12 fixed64, 13 bytes, 14 group
        // holding a varint, 15 fixed32.
        second.extend([11 << 3, 0x96, 0x01, (12 << 3) | 1, 0, 0, 0, 0, 0, 0, 0, 0, (13 << 3) | 2, 2, 9, 9]);
        second.extend([(14 << 3) | 3, 0x08, 0x01, (14 << 3) | 4, (15 << 3) | 5, 1, 2, 3, 4]);
        // A lighthouse with unpacked ids: field 2 varints.
        second.extend([(4 << 3) | 2, 6, 0x08, 0x03, 0x10, 0x01, 0x10, 0x02]);
        bytes.extend(&second);
        let merged = proto::ComputeTargetRequest::decode(&bytes[..]).expect("prost decodes it");
        assert_eq!(merged.lighthouses[2].keyframe_ids, vec![1, 2]);
        assert_eq!(scan(&bytes, 1), decoded(&merged, 1));
        assert_eq!(scan(&bytes, 1).map, Some((7, merged.map.as_ref().unwrap().height, 3)));
    }

    /// Malformed bytes stop the count where prost too stops decoding.
    #[test]
    fn malformed_messages_count_up_to_the_fault() {
        let r = request();
        let good = r.encode_to_vec();
        let edges = r.graph.as_ref().unwrap().edges.len();
        let graph_only = proto::ComputeTargetRequest { graph: r.graph.clone(), ..Default::default() }.encode_to_vec();
        for tail in [&[0x0f_u8, 0xff][..], &[0xff; 11], &[(1 << 3) | 2, 100], &[(15 << 3) | 4], &[2 << 3]] {
            let mut bytes = graph_only.clone();
            bytes.extend(tail);
            assert!(proto::ComputeTargetRequest::decode(&bytes[..]).is_err(), "{tail:?}");
            let c = scan(&bytes, 10);
            assert_eq!((c.edges, c.map, c.lighthouses), (edges, None, 0), "{tail:?}");
        }
        // Truncated in the middle: everything before the cut still counts.
        let c = scan(&good[..good.len() - 1], 10);
        assert_eq!(c.edges, edges);
        assert_eq!(scan(&[], 10), RequestCounts::default());
    }

    #[test]
    fn varints_follow_prosts_rules() {
        assert_eq!(Reader(&[0x96, 0x01]).varint(), Some(150));
        let max = [0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01];
        assert_eq!(Reader(&max).varint(), Some(u64::MAX));
        let mut over = max;
        over[9] = 0x02;
        assert_eq!(Reader(&over).varint(), None);
        assert_eq!(Reader(&[0x80]).varint(), None);
        assert_eq!(Reader(&[0x00]).key(), None, "field number 0");
        assert_eq!(Reader(&[0x0e]).key(), None, "wire type 6");
    }

    /// Seven attempts of one to three members each, with a prior.
    fn calibration() -> proto::CalibrateLoopClosureRequest {
        proto::CalibrateLoopClosureRequest {
            attempts: (0..7)
                .map(|k| proto::LoopClosureAttempt {
                    members: (0..k % 3 + 1).map(|i| proto::AttemptMember { view_score: 0.25 * i as f64, l_minus: k as f64 }).collect(),
                    closed: k % 2 == 0,
                })
                .collect(),
            prior_view_score_gain: Some(2.0),
            prior_loop_closure_length_scale: Some(30.0),
            prior_log_sd: Some(1.0),
        }
    }

    /// The counts of the service's own check on the decoded request.
    fn decoded_attempts(r: &proto::CalibrateLoopClosureRequest) -> AttemptCounts {
        AttemptCounts { attempts: r.attempts.len(), members: r.attempts.iter().map(|a| a.members.len()).sum() }
    }

    #[test]
    fn the_attempt_scan_counts_what_prost_decodes() {
        let r = calibration();
        let bytes = r.encode_to_vec();
        assert_eq!(scan_attempts(&bytes), decoded_attempts(&r));
        assert_eq!(scan_attempts(&bytes), AttemptCounts { attempts: 7, members: 1 + 2 + 3 + 1 + 2 + 3 + 1 });
        // A member of zeros and an attempt of none are empty messages on
        // the wire: each still counts as one.
        let empty = proto::CalibrateLoopClosureRequest {
            attempts: vec![proto::LoopClosureAttempt { members: vec![proto::AttemptMember::default()], closed: false }, proto::LoopClosureAttempt::default()],
            ..Default::default()
        };
        let bytes = empty.encode_to_vec();
        assert_eq!(bytes, [0x0a, 0x02, 0x0a, 0x00, 0x0a, 0x00]);
        assert_eq!(scan_attempts(&bytes), AttemptCounts { attempts: 2, members: 1 });
        assert_eq!(scan_attempts(&[]), AttemptCounts::default());
    }

    /// A request sent in pieces adds up (every occurrence of a repeated
    /// message is one more element), an attempt's members sent in two
    /// runs around its `closed` count together, and unknown fields of
    /// every wire type are skipped at both levels.
    #[test]
    fn attempts_in_pieces_and_unknown_fields_count_as_prost_decodes_them() {
        let r = calibration();
        let mut bytes = r.encode_to_vec();
        let mut attempt = proto::LoopClosureAttempt { members: vec![proto::AttemptMember { view_score: 0.5, l_minus: 1.0 }; 2], closed: true }.encode_to_vec();
        attempt.extend(proto::LoopClosureAttempt { members: vec![proto::AttemptMember { view_score: 0.5, l_minus: 2.0 }; 3], closed: false }.encode_to_vec());
        // Unknown fields inside the attempt: 5 varint, 6 group holding a
        // fixed32, 7 bytes.
        attempt.extend([5 << 3, 0x01, (6 << 3) | 3, (1 << 3) | 5, 1, 2, 3, 4, (6 << 3) | 4, (7 << 3) | 2, 1, 0]);
        bytes.extend(field(1, &attempt));
        // Unknown fields of the request: 9 fixed64, 10 bytes; the prior
        // again (fixed64), which prost takes as the last value.
        bytes.extend([(9 << 3) | 1, 0, 0, 0, 0, 0, 0, 0, 0, (10 << 3) | 2, 2, 9, 9]);
        bytes.extend(proto::CalibrateLoopClosureRequest { prior_log_sd: Some(2.0), ..calibration() }.encode_to_vec());
        let merged = proto::CalibrateLoopClosureRequest::decode(&bytes[..]).expect("prost decodes it");
        assert_eq!(merged.attempts.len(), 7 + 1 + 7);
        assert_eq!(merged.attempts[7].members.len(), 5);
        assert_eq!(merged.prior_log_sd, Some(2.0));
        assert_eq!(scan_attempts(&bytes), decoded_attempts(&merged));
    }

    /// Malformed bytes stop the count where prost too stops decoding.
    #[test]
    fn malformed_attempts_count_up_to_the_fault() {
        let r = calibration();
        let good = r.encode_to_vec();
        let counts = decoded_attempts(&r);
        // Garbage; a length past the end; a stray end of group; attempts
        // as a varint; an attempt whose members are a varint.
        for tail in [&[0x0f_u8, 0xff][..], &[(1 << 3) | 2, 100], &[(15 << 3) | 4], &[1 << 3, 1], &[(1 << 3) | 2, 2, 1 << 3, 1]] {
            let mut bytes = good.clone();
            bytes.extend(tail);
            assert!(proto::CalibrateLoopClosureRequest::decode(&bytes[..]).is_err(), "{tail:?}");
            let c = scan_attempts(&bytes);
            assert!(c.attempts >= counts.attempts && c.members == counts.members, "{tail:?}: {c:?}");
        }
        // Truncated inside the last attempt (no prior after it): the
        // attempts before it count.
        let attempts_only = proto::CalibrateLoopClosureRequest { attempts: r.attempts.clone(), ..Default::default() }.encode_to_vec();
        let c = scan_attempts(&attempts_only[..attempts_only.len() - 1]);
        assert_eq!(c.attempts, counts.attempts - 1);
        assert_eq!(c.members, counts.members - r.attempts.last().unwrap().members.len());
    }

    #[test]
    fn the_attempt_refusal_is_the_services_own() {
        let r = calibration();
        let bytes = r.encode_to_vec();
        let c = decoded_attempts(&r);
        let calibration = Scanned::of("/alc.v1.ActiveLoopClosure/CalibrateLoopClosure").unwrap();
        assert_eq!(calibration, Scanned::Calibration);
        assert_eq!(Scanned::of("/alc.v1.ActiveLoopClosure/ComputeTarget"), Some(Scanned::Planning));
        assert_eq!(Scanned::of("/alc.v1.ActiveLoopClosure/Nope"), None);
        for limits in [
            Limits { max_attempts: c.attempts - 1, ..Limits::default() },
            Limits { max_attempt_members: c.members - 1, ..Limits::default() },
        ] {
            let why = calibration.refusal(&bytes, &limits).expect("over a limit");
            assert_eq!(Some(why.clone()), limits.attempts_refusal(c.attempts, c.members));
            assert!(why.starts_with("attempts: "), "{why}");
        }
        let at = Limits { max_attempts: c.attempts, max_attempt_members: c.members, ..Limits::default() };
        assert_eq!(calibration.refusal(&bytes, &at), None);
    }

    /// `field` (a length-delimited field number) holding `payload`.
    fn field(number: u8, payload: &[u8]) -> Vec<u8> {
        let mut out = vec![(number << 3) | 2];
        prost::encoding::encode_varint(payload.len() as u64, &mut out);
        out.extend(payload);
        out
    }

    #[test]
    fn the_refusal_names_the_first_limit_passed() {
        let r = request();
        let counts = scan(&r.encode_to_vec(), 4);
        let limits = Limits { max_edges: 1, max_lighthouses: 1, max_lighthouse_keyframes: 4, ..Limits::default() };
        assert!(limits.refusal(&counts).unwrap().starts_with("graph.edges: "));
        let limits = Limits { max_lighthouses: 1, max_lighthouse_keyframes: 4, ..Limits::default() };
        assert!(limits.refusal(&counts).unwrap().starts_with("lighthouses: 2 lighthouses"));
        let limits = Limits { max_lighthouse_keyframes: 4, ..Limits::default() };
        assert!(limits.refusal(&counts).unwrap().starts_with("lighthouses[1].keyframe_ids: 5 keyframes"));
        assert_eq!(Limits::default().refusal(&counts), None);
    }
}
