//! Compression of the planning service's messages, with one zstd context
//! per thread kept from call to call.
//!
//! A zstd context costs more to make than a small message costs to
//! compress or decompress: tonic makes one per message (and its streaming
//! encoder sizes its tables for a message of unknown length). So the
//! planning service's responses are compressed here, in
//! [`CompressResponses`], rather than by tonic, and compressed requests are
//! decompressed (in [`super::wire`]) with the thread's decoder
//! ([`with_decoder`]). A thread keeps its contexts while they hold at most
//! [`KEEP_CONTEXT_BYTES`]; a larger one (a very large message, or a frame
//! that asks for a large window) is freed after its message.

use super::{HttpRequest, HttpResponse};
use http_body::Frame;
use std::cell::RefCell;
use std::pin::Pin;
use std::task::{Context, Poll};
use tonic::body::Body;
use tonic::codegen::{BoxFuture, Bytes};
use tower::Service;
use zstd::zstd_safe;

/// The gRPC message prefix: the compressed flag and the length (big endian).
const PREFIX: usize = 5;

/// The largest zstd context a thread keeps for its next message, bytes.
pub(crate) const KEEP_CONTEXT_BYTES: usize = 8 << 20;

/// The zstd level responses are compressed at: tonic's (zstd's default).
const ZSTD_LEVEL: i32 = zstd::DEFAULT_COMPRESSION_LEVEL;

/// The gzip level responses are compressed at: tonic's.
const GZIP_LEVEL: u32 = 6;

thread_local! {
    static DECODER: RefCell<Option<zstd_safe::DCtx<'static>>> = const { RefCell::new(None) };
    static ENCODER: RefCell<Option<zstd_safe::CCtx<'static>>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's zstd decoding context (made on first use),
/// which a decoder given it resets first
/// ([`zstd::stream::read::Decoder::with_context`]); the context is kept
/// for the thread's next message unless it grew past
/// [`KEEP_CONTEXT_BYTES`].
pub(crate) fn with_decoder<T>(f: impl FnOnce(&mut zstd_safe::DCtx<'static>) -> T) -> T {
    DECODER.with(|cell| {
        // Taken out while in use: `f` cannot reach it again.
        let mut context = cell.take().or_else(zstd_safe::DCtx::try_create);
        let out = match context.as_mut() {
            Some(c) => f(c),
            None => f(&mut zstd_safe::DCtx::create()),
        };
        if let Some(c) = context.filter(|c| c.sizeof() <= KEEP_CONTEXT_BYTES) {
            *cell.borrow_mut() = Some(c);
        }
        out
    })
}

/// Runs `f` with this thread's zstd compression context, as
/// [`with_decoder`].
fn with_encoder<T>(f: impl FnOnce(&mut zstd_safe::CCtx<'static>) -> T) -> T {
    ENCODER.with(|cell| {
        let mut context = cell.take().or_else(zstd_safe::CCtx::try_create);
        let out = match context.as_mut() {
            Some(c) => f(c),
            None => f(&mut zstd_safe::CCtx::create()),
        };
        if let Some(c) = context.filter(|c| c.sizeof() <= KEEP_CONTEXT_BYTES) {
            *cell.borrow_mut() = Some(c);
        }
        out
    })
}

/// `message` compressed with zstd at tonic's level, by this thread's
/// context, appended to `out`.
fn zstd_compress(message: &[u8], out: &mut Vec<u8>) -> std::io::Result<()> {
    with_encoder(|c| {
        let io = |code: zstd_safe::ErrorCode| std::io::Error::other(zstd_safe::get_error_name(code));
        // A context left mid-frame by a failed call starts afresh.
        c.reset(zstd_safe::ResetDirective::SessionAndParameters).map_err(io)?;
        c.set_parameter(zstd_safe::CParameter::CompressionLevel(ZSTD_LEVEL)).map_err(io)?;
        out.reserve(zstd_safe::compress_bound(message.len()));
        // After what `out` holds, into its spare room (not zeroed first).
        let start = out.len() as u64;
        let mut cursor = std::io::Cursor::new(std::mem::take(out));
        cursor.set_position(start);
        // The whole message at once: zstd knows its length and sizes its
        // tables and window for it.
        let written = c.compress2(&mut cursor, message).map_err(io);
        *out = cursor.into_inner();
        written.map(drop)
    })
}

/// A response compression the server offers (`grpc-accept-encoding`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Gzip,
    Zstd,
}

impl Encoding {
    /// The encoding tonic would answer with: the first of the client's
    /// `grpc-accept-encoding` values that the server compresses with.
    fn accepted(headers: &tonic::codegen::http::HeaderMap) -> Option<Self> {
        let value = headers.get("grpc-accept-encoding")?.to_str().ok()?;
        value.split(',').map(str::trim).find_map(|name| match name {
            "gzip" => Some(Self::Gzip),
            "zstd" => Some(Self::Zstd),
            _ => None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Self::Gzip => "gzip",
            Self::Zstd => "zstd",
        }
    }

    /// `message` compressed, appended to `out`.
    fn compress(self, message: &[u8], out: &mut Vec<u8>) -> std::io::Result<()> {
        match self {
            Self::Zstd => zstd_compress(message, out),
            // As tonic compresses it: gzip holds no context worth keeping
            // next to its own per-message cost.
            Self::Gzip => {
                let mut encoder = flate2::read::GzEncoder::new(message, flate2::Compression::new(GZIP_LEVEL));
                std::io::copy(&mut encoder, out).map(drop)
            }
        }
    }
}

/// Around the generated planning server (which compresses nothing): the
/// answer of a call whose client accepts gzip or zstd is compressed as
/// tonic compresses it (its `grpc-encoding` header, every message with
/// the compressed flag, an error for a compressed message over
/// `--max-message-bytes`), but with the thread's zstd context
/// ([`zstd_compress`]) instead of a new one per message. Refusals
/// (trailers-only) pass untouched, as tonic sends them.
#[derive(Clone)]
pub(crate) struct CompressResponses<S> {
    inner: S,
    max_message_bytes: usize,
}

impl<S> CompressResponses<S> {
    pub(crate) fn new(inner: S, max_message_bytes: usize) -> Self {
        Self { inner, max_message_bytes }
    }
}

impl<S> Service<HttpRequest> for CompressResponses<S>
where
    S: Service<HttpRequest, Response = HttpResponse>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        let encoding = Encoding::accepted(request.headers());
        let call = self.inner.call(request);
        let Some(encoding) = encoding else { return Box::pin(call) };
        let max = self.max_message_bytes;
        Box::pin(async move {
            let response = call.await?;
            // A trailers-only answer (every refusal) has no message.
            if response.headers().contains_key("grpc-status") {
                return Ok(response);
            }
            let (mut parts, body) = response.into_parts();
            parts.headers.insert("grpc-encoding", tonic::codegen::http::HeaderValue::from_static(encoding.name()));
            let body = Compressed { inner: body, encoding, max, pending: Vec::new(), ended: false };
            Ok(HttpResponse::from_parts(parts, Body::new(body)))
        })
    }
}

/// A response body whose messages are compressed as they pass.
struct Compressed {
    inner: Body,
    encoding: Encoding,
    max: usize,
    /// The start of a message whose end has not come yet.
    pending: Vec<u8>,
    /// Ended early by an error's trailers.
    ended: bool,
}

impl Compressed {
    /// The whole messages of `data` (after what is pending), compressed
    /// and framed; an incomplete last one is kept pending.
    fn compress(&mut self, data: Bytes) -> Result<Bytes, tonic::Status> {
        let mut input = if self.pending.is_empty() {
            data
        } else {
            self.pending.extend_from_slice(&data);
            Bytes::from(std::mem::take(&mut self.pending))
        };
        let mut out = Vec::new();
        while input.len() >= PREFIX {
            let length = u32::from_be_bytes([input[1], input[2], input[3], input[4]]) as usize;
            if input.len() < PREFIX + length {
                break;
            }
            let message = input.split_to(PREFIX + length);
            if message[0] != 0 {
                // Already compressed (never, from tonic): as it is.
                out.extend_from_slice(&message);
                continue;
            }
            let start = out.len();
            out.extend_from_slice(&[0; PREFIX]);
            self.encoding
                .compress(&message[PREFIX..], &mut out)
                .map_err(|e| tonic::Status::internal(format!("Error compressing: {e}")))?;
            let compressed = out.len() - start - PREFIX;
            // tonic's check and words, on the compressed length.
            if compressed > self.max {
                return Err(tonic::Status::out_of_range(format!(
                    "Error, encoded message length too large: found {compressed} bytes, the limit is: {} bytes",
                    self.max
                )));
            }
            let prefix = &mut out[start..start + PREFIX];
            prefix[0] = 1;
            prefix[1..].copy_from_slice(&(compressed as u32).to_be_bytes());
        }
        if !input.is_empty() {
            self.pending.extend_from_slice(&input);
        }
        Ok(Bytes::from(out))
    }
}

impl http_body::Body for Compressed {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, tonic::Status>>> {
        let this = &mut *self;
        loop {
            if this.ended {
                return Poll::Ready(None);
            }
            let frame = match std::task::ready!(Pin::new(&mut this.inner).poll_frame(cx)) {
                Some(Ok(frame)) => frame,
                other => return Poll::Ready(other),
            };
            let data = match frame.into_data() {
                Ok(data) => data,
                // The trailers, as they are.
                Err(frame) => return Poll::Ready(Some(Ok(frame))),
            };
            match this.compress(data) {
                Ok(out) if out.is_empty() => continue,
                Ok(out) => return Poll::Ready(Some(Ok(Frame::data(out)))),
                // As tonic's server ends a body whose message fails: the
                // status in the trailers.
                Err(status) => {
                    this.ended = true;
                    let mut trailers = status.into_http::<()>().into_parts().0.headers;
                    trailers.remove(tonic::codegen::http::header::CONTENT_TYPE);
                    return Poll::Ready(Some(Ok(Frame::trailers(trailers))));
                }
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.ended || (self.pending.is_empty() && self.inner.is_end_stream())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    fn frame(message: &[u8]) -> Bytes {
        let mut f = vec![0, 0, 0, 0, 0];
        f[1..].copy_from_slice(&(message.len() as u32).to_be_bytes());
        f.extend_from_slice(message);
        f.into()
    }

    fn decompress(encoding: Encoding, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        match encoding {
            Encoding::Zstd => zstd::stream::read::Decoder::new(data).unwrap().read_to_end(&mut out).unwrap(),
            Encoding::Gzip => flate2::read::GzDecoder::new(data).read_to_end(&mut out).unwrap(),
        };
        out
    }

    /// Messages split across data frames anyhow, and several in one
    /// frame, come out whole, compressed and flagged.
    #[test]
    fn messages_come_out_compressed_however_the_frames_split_them() {
        let messages: Vec<Vec<u8>> = vec![b"first message ".repeat(300), Vec::new(), (0..=255u8).cycle().take(70_000).collect()];
        let framed: Vec<u8> = messages.iter().flat_map(|m| frame(m)).collect();
        for encoding in [Encoding::Zstd, Encoding::Gzip] {
            for cut in [1, 4, 5, 6, 1000, framed.len()] {
                let mut body = Compressed { inner: Body::empty(), encoding, max: usize::MAX, pending: Vec::new(), ended: false };
                let mut out = Vec::new();
                for chunk in framed.chunks(cut) {
                    out.extend_from_slice(&body.compress(Bytes::copy_from_slice(chunk)).unwrap());
                }
                assert!(body.pending.is_empty());
                let mut rest = &out[..];
                for m in &messages {
                    assert_eq!(rest[0], 1, "{encoding:?} cut {cut}: the compressed flag");
                    let n = u32::from_be_bytes([rest[1], rest[2], rest[3], rest[4]]) as usize;
                    assert_eq!(&decompress(encoding, &rest[PREFIX..PREFIX + n]), m, "{encoding:?} cut {cut}");
                    rest = &rest[PREFIX + n..];
                }
                assert!(rest.is_empty());
            }
        }
    }

    #[test]
    fn a_compressed_message_over_the_limit_is_refused_in_tonics_words() {
        let mut body = Compressed { inner: Body::empty(), encoding: Encoding::Zstd, max: 8, pending: Vec::new(), ended: false };
        let status = body.compress(frame(&(0..=255u8).collect::<Vec<_>>())).unwrap_err();
        assert_eq!(status.code(), tonic::Code::OutOfRange);
        assert!(status.message().starts_with("Error, encoded message length too large: found "), "{}", status.message());
    }

    #[test]
    fn the_encoding_is_the_first_accepted_one_the_server_offers() {
        let headers = |v: &str| {
            let mut h = tonic::codegen::http::HeaderMap::new();
            h.insert("grpc-accept-encoding", v.parse().unwrap());
            h
        };
        assert_eq!(Encoding::accepted(&headers("zstd,gzip")), Some(Encoding::Zstd));
        assert_eq!(Encoding::accepted(&headers("identity, gzip , zstd")), Some(Encoding::Gzip));
        assert_eq!(Encoding::accepted(&headers("br,identity")), None);
        assert_eq!(Encoding::accepted(&tonic::codegen::http::HeaderMap::new()), None);
    }

    /// The thread's contexts are reused, and a context left mid-frame by
    /// a message that stopped early decodes the next one afresh.
    #[test]
    fn the_threads_contexts_serve_message_after_message() {
        let a = b"abcabcabc".repeat(1000);
        let mut compressed = Vec::new();
        zstd_compress(&a, &mut compressed).unwrap();
        let partial = with_decoder(|c| {
            let mut buf = [0u8; 100];
            zstd::stream::read::Decoder::with_context(&compressed[..], c).read_exact(&mut buf).map(|()| buf.to_vec())
        });
        assert_eq!(partial.unwrap(), a[..100]);
        for _ in 0..3 {
            let whole = with_decoder(|c| {
                let mut v = Vec::new();
                zstd::stream::read::Decoder::with_context(&compressed[..], c).read_to_end(&mut v).map(|_| v)
            });
            assert_eq!(whole.unwrap(), a);
            let mut again = Vec::new();
            zstd_compress(&a, &mut again).unwrap();
            assert_eq!(again, compressed, "the same bytes from a reused context");
        }
    }
}
