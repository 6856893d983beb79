//! The gate every call passes before a service sees it: bearer-token auth, load
//! shedding, deadlines, and the per-call metrics. Health checks pass untouched, so that
//! probes work without tokens and under load.

use std::collections::HashSet;
use std::future::Future as _;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use bytes::Bytes;
use http_body::{Body as _, Frame, SizeHint};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::Status;
use tracing::Instrument;

use crate::metrics::Metrics;

const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// Calls that may stay open for as long as what they watch: they take a watch permit
/// (`max_watch_streams`) instead of a call permit, and no deadline ends them.
const WATCH_PATHS: [&str; 2] = [
    "/lesv.v1.Reconstruction/WatchJob",
    "/grpc.health.v1.Health/Watch",
];

/// What the gate enforces.
pub struct GuardConfig {
    /// Accepted bearer tokens; empty = no auth.
    pub tokens: Vec<String>,
    pub max_concurrent: usize,
    /// Open WatchJob and Health/Watch streams at once.
    pub max_watch_streams: usize,
    /// Given to calls without `grpc-timeout`; longer ones are cut to `max_deadline`.
    pub default_deadline: Duration,
    pub max_deadline: Duration,
}

struct State {
    tokens: Vec<Vec<u8>>,
    permits: Arc<Semaphore>,
    max_concurrent: usize,
    watch_permits: Arc<Semaphore>,
    max_watch_streams: usize,
    default_deadline: Duration,
    max_deadline: Duration,
    metrics: Arc<Metrics>,
    /// Every method path this server answers: metrics label calls by these alone, so a
    /// caller cannot mint a series per path it makes up.
    known: HashSet<String>,
}

/// `/package.Service/Method` of every method in the encoded descriptor sets.
fn method_paths(sets: &[&[u8]]) -> HashSet<String> {
    use prost::Message;
    let mut paths = HashSet::new();
    for bytes in sets {
        let Ok(set) = prost_types::FileDescriptorSet::decode(*bytes) else {
            continue;
        };
        for file in set.file {
            for service in &file.service {
                for method in &service.method {
                    paths.insert(format!(
                        "/{}.{}/{}",
                        file.package(),
                        service.name(),
                        method.name()
                    ));
                }
            }
        }
    }
    for version in ["v1", "v1alpha"] {
        paths.insert(format!(
            "/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo"
        ));
    }
    paths
}

impl State {
    /// `authorization: Bearer <token>` matching one of the tokens, compared in constant
    /// time (every token is compared, so the time does not say which one matched).
    fn authorized(&self, headers: &http::HeaderMap) -> bool {
        crate::auth::bearer_matches(&self.tokens, headers)
    }

    /// The metrics label of `path`: the method, or `other` for a path no service has.
    fn rpc_label(&self, path: &str) -> String {
        if self.known.contains(path) {
            path.trim_start_matches('/').to_string()
        } else {
            "other".to_string()
        }
    }

    /// The call's `grpc-timeout`, defaulted and capped; returns it.
    fn deadline(&self, headers: &mut http::HeaderMap) -> Duration {
        let asked = headers
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout);
        let deadline = asked
            .unwrap_or(self.default_deadline)
            .min(self.max_deadline);
        if asked != Some(deadline) {
            let millis = deadline.as_millis().clamp(1, 99_999_999);
            headers.insert(
                "grpc-timeout",
                http::HeaderValue::from_str(&format!("{millis}m")).expect("ascii"),
            );
        }
        deadline
    }
}

/// `{digits}{H|M|S|m|u|n}` (the gRPC wire format, at most 8 digits).
pub(super) fn parse_grpc_timeout(text: &str) -> Option<Duration> {
    let (digits, unit) = text.split_at(text.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The tower layer for `tonic::transport::Server::layer`.
#[derive(Clone)]
pub struct GuardLayer {
    state: Arc<State>,
}

impl GuardLayer {
    pub fn new(config: GuardConfig, metrics: Arc<Metrics>) -> GuardLayer {
        GuardLayer {
            state: Arc::new(State {
                tokens: config.tokens.into_iter().map(String::into_bytes).collect(),
                permits: Arc::new(Semaphore::new(config.max_concurrent)),
                max_concurrent: config.max_concurrent,
                watch_permits: Arc::new(Semaphore::new(config.max_watch_streams)),
                max_watch_streams: config.max_watch_streams,
                default_deadline: config.default_deadline,
                max_deadline: config.max_deadline,
                metrics,
                known: method_paths(&[
                    lesv_proto::FILE_DESCRIPTOR_SET,
                    tonic_health::pb::FILE_DESCRIPTOR_SET,
                ]),
            }),
        }
    }
}

impl<S> tower::Layer<S> for GuardLayer {
    type Service = Guard<S>;

    fn layer(&self, inner: S) -> Guard<S> {
        Guard {
            inner,
            state: self.state.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Guard<S> {
    inner: S,
    state: Arc<State>,
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

/// The gRPC status in a header map (`grpc-status`), if any.
fn status_in(headers: &http::HeaderMap) -> Option<tonic::Code> {
    headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
        .map(tonic::Code::from_i32)
}

/// Records one call in the metrics once, when it ends.
struct CallRecord {
    state: Arc<State>,
    rpc: String,
    started: Instant,
    span: tracing::Span,
}

impl CallRecord {
    fn finish(self, code: tonic::Code) {
        let took = self.started.elapsed();
        self.state.metrics.observe_call(&self.rpc, code, took);
        self.span.in_scope(
            || tracing::debug!(code = ?code, ms = took.as_secs_f64() * 1e3, "call answered"),
        );
    }
}

/// A response body that holds the call's permit until its last frame (so a streaming call
/// counts against the limit for as long as it streams), ends the stream with
/// DEADLINE_EXCEEDED when its deadline passes first, and records the call's real final
/// code: the trailers' status, or CANCELLED when the client went away.
struct CallBody {
    inner: Option<tonic::body::Body>,
    _permit: Option<OwnedSemaphorePermit>,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    record: Option<CallRecord>,
    /// The status the headers carried (trailers-only responses).
    header_code: Option<tonic::Code>,
}

impl CallBody {
    fn end(&mut self, code: tonic::Code) {
        self.inner = None;
        self._permit = None;
        if let Some(record) = self.record.take() {
            record.finish(code);
        }
    }
}

impl http_body::Body for CallBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        let Some(inner) = this.inner.as_mut() else {
            return Poll::Ready(None);
        };
        match Pin::new(inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref() {
                    let code = status_in(trailers).unwrap_or(tonic::Code::Ok);
                    this.end(code);
                }
                return Poll::Ready(Some(Ok(frame)));
            }
            Poll::Ready(Some(Err(e))) => {
                this.end(tonic::Code::Internal);
                return Poll::Ready(Some(Err(e)));
            }
            Poll::Ready(None) => {
                let code = this.header_code.unwrap_or(tonic::Code::Ok);
                this.end(code);
                return Poll::Ready(None);
            }
            Poll::Pending => {}
        }
        if let Some(sleep) = this.deadline.as_mut()
            && sleep.as_mut().poll(cx).is_ready()
        {
            // Dropping the inner body drops the service's stream, which stops its producer.
            this.end(tonic::Code::DeadlineExceeded);
            let mut trailers = http::HeaderMap::new();
            trailers.insert("grpc-status", http::HeaderValue::from(4));
            trailers.insert(
                "grpc-message",
                http::HeaderValue::from_static("the call's deadline passed while it streamed"),
            );
            return Poll::Ready(Some(Ok(Frame::trailers(trailers))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.as_ref().is_none_or(|b| b.is_end_stream())
    }

    fn size_hint(&self) -> SizeHint {
        self.inner
            .as_ref()
            .map_or_else(|| SizeHint::with_exact(0), |b| b.size_hint())
    }
}

impl Drop for CallBody {
    fn drop(&mut self) {
        // A body with nothing left (a trailers-only error) need not be polled to its
        // end; one dropped with more to send was abandoned: the client went away.
        if let Some(record) = self.record.take() {
            let code = if self.inner.as_ref().is_some_and(|b| b.is_end_stream()) {
                self.header_code.unwrap_or(tonic::Code::Ok)
            } else {
                tonic::Code::Cancelled
            };
            record.finish(code);
        }
    }
}

impl<S, B> tower::Service<http::Request<B>> for Guard<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        let path = request.uri().path().to_string();
        let state = self.state.clone();
        let rpc = state.rpc_label(&path);
        let refuse = |status: Status, state: &State| {
            state
                .metrics
                .observe_call(&rpc, status.code(), Duration::ZERO);
            let response = status.into_http::<tonic::body::Body>();
            Box::pin(async move { Ok(response) }) as Self::Future
        };
        let watch = WATCH_PATHS.contains(&path.as_str());
        let health = path.starts_with(HEALTH_PREFIX);
        if !health && !state.authorized(request.headers()) {
            return refuse(
                Status::unauthenticated(
                    "missing or unknown bearer token: send `authorization: Bearer <token>`",
                ),
                &state,
            );
        }
        // Health checks take no permit (probes must work under load); watches take a
        // watch permit; everything else a call permit.
        let pool = if health && !watch {
            None
        } else if watch {
            Some(&state.watch_permits)
        } else {
            Some(&state.permits)
        };
        let permit = match pool.map(|p| p.clone().try_acquire_owned()) {
            None => None,
            Some(Ok(permit)) => Some(permit),
            Some(Err(_)) => {
                state.metrics.shed.inc();
                let full = if watch {
                    format!(
                        "the server is at its limit of {} open watch streams (limits.max_watch_streams); close one or retry later",
                        state.max_watch_streams
                    )
                } else {
                    format!(
                        "the server is at its limit of {} calls in flight; retry with backoff",
                        state.max_concurrent
                    )
                };
                return refuse(Status::resource_exhausted(full), &state);
            }
        };
        let deadline = (!watch && !health).then(|| state.deadline(request.headers_mut()));
        // The clone is the one that was polled ready (tower's usual swap).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let span = tracing::info_span!("rpc", rpc = %rpc);
        Box::pin(async move {
            let started = Instant::now();
            let ends_at = deadline.map(|d| tokio::time::Instant::now() + d);
            let response = inner.call(request).instrument(span.clone()).await?;
            let (parts, body) = response.into_parts();
            let body = CallBody {
                inner: Some(body),
                _permit: permit,
                deadline: ends_at.map(|t| Box::pin(tokio::time::sleep_until(t))),
                header_code: status_in(&parts.headers),
                record: Some(CallRecord {
                    state,
                    rpc,
                    started,
                    span,
                }),
            };
            Ok(http::Response::from_parts(
                parts,
                tonic::body::Body::new(body),
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse_as_the_wire_format_says() {
        assert_eq!(parse_grpc_timeout("5S"), Some(Duration::from_secs(5)));
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("2H"), Some(Duration::from_secs(7200)));
        assert_eq!(parse_grpc_timeout("123456789S"), None);
        assert_eq!(parse_grpc_timeout("S"), None);
        assert_eq!(parse_grpc_timeout("5x"), None);
        assert_eq!(parse_grpc_timeout(""), None);
    }

    fn state(tokens: &[&str]) -> State {
        State {
            tokens: tokens.iter().map(|t| t.as_bytes().to_vec()).collect(),
            permits: Arc::new(Semaphore::new(1)),
            max_concurrent: 1,
            watch_permits: Arc::new(Semaphore::new(1)),
            max_watch_streams: 1,
            known: method_paths(&[lesv_proto::FILE_DESCRIPTOR_SET]),
            default_deadline: Duration::from_secs(30),
            max_deadline: Duration::from_secs(60),
            metrics: Arc::new(Metrics::new()),
        }
    }

    #[test]
    fn only_a_listed_bearer_token_passes() {
        let s = state(&["first-token-0123456789", "second-token-0123456789"]);
        let with = |value: &str| {
            let mut h = http::HeaderMap::new();
            h.insert(http::header::AUTHORIZATION, value.parse().unwrap());
            s.authorized(&h)
        };
        assert!(with("Bearer second-token-0123456789"));
        assert!(with("Bearer first-token-0123456789"));
        assert!(!with("Bearer first-token-012345678"));
        assert!(!with("Basic first-token-0123456789"));
        assert!(!with("first-token-0123456789"));
        assert!(!s.authorized(&http::HeaderMap::new()));
        assert!(state(&[]).authorized(&http::HeaderMap::new()));
    }

    #[test]
    fn metrics_labels_are_known_methods_or_other() {
        let s = state(&[]);
        assert_eq!(
            s.rpc_label("/lesv.v1.SceneQuery/Similarity"),
            "lesv.v1.SceneQuery/Similarity"
        );
        assert_eq!(
            s.rpc_label("/lesv.v1.Reconstruction/WatchJob"),
            "lesv.v1.Reconstruction/WatchJob"
        );
        assert_eq!(s.rpc_label("/lesv.v1.SceneQuery/Nope"), "other");
        assert_eq!(s.rpc_label(&format!("/{}", "x".repeat(4000))), "other");
    }

    #[test]
    fn deadlines_are_defaulted_and_capped() {
        let s = state(&[]);
        let mut h = http::HeaderMap::new();
        s.deadline(&mut h);
        assert_eq!(h["grpc-timeout"], "30000m");
        h.insert("grpc-timeout", "2H".parse().unwrap());
        s.deadline(&mut h);
        assert_eq!(h["grpc-timeout"], "60000m");
        h.insert("grpc-timeout", "5S".parse().unwrap());
        s.deadline(&mut h);
        assert_eq!(h["grpc-timeout"], "5S");
    }
}
