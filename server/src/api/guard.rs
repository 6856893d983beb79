//! The gate every call passes before a service sees it: bearer-token auth, load
//! shedding, deadlines, and the per-call metrics. Health checks pass untouched, so that
//! probes work without tokens and under load.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use subtle::ConstantTimeEq;
use tokio::sync::Semaphore;
use tonic::Status;
use tracing::Instrument;

use crate::metrics::Metrics;

const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// What the gate enforces.
pub struct GuardConfig {
    /// Accepted bearer tokens; empty = no auth.
    pub tokens: Vec<String>,
    pub max_concurrent: usize,
    /// Given to calls without `grpc-timeout`; longer ones are cut to `max_deadline`.
    pub default_deadline: Duration,
    pub max_deadline: Duration,
}

struct State {
    tokens: Vec<Vec<u8>>,
    permits: Arc<Semaphore>,
    max_concurrent: usize,
    default_deadline: Duration,
    max_deadline: Duration,
    metrics: Arc<Metrics>,
}

impl State {
    /// `authorization: Bearer <token>` matching one of the tokens, compared in constant
    /// time (every token is compared, so the time does not say which one matched).
    fn authorized(&self, headers: &http::HeaderMap) -> bool {
        if self.tokens.is_empty() {
            return true;
        }
        let Some(given) = headers
            .get(http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
        else {
            return false;
        };
        let given = given.trim().as_bytes();
        let mut ok = subtle::Choice::from(0);
        for token in &self.tokens {
            ok |= token.as_slice().ct_eq(given);
        }
        ok.into()
    }

    /// The call's `grpc-timeout`, defaulted and capped.
    fn deadline(&self, headers: &mut http::HeaderMap) {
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
                default_deadline: config.default_deadline,
                max_deadline: config.max_deadline,
                metrics,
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
        let refuse = |status: Status, state: &State| {
            state
                .metrics
                .observe_call(&path, status.code(), Duration::ZERO);
            let response = status.into_http::<tonic::body::Body>();
            Box::pin(async move { Ok(response) }) as Self::Future
        };
        let permit = if path.starts_with(HEALTH_PREFIX) {
            None
        } else {
            if !state.authorized(request.headers()) {
                return refuse(
                    Status::unauthenticated(
                        "missing or unknown bearer token: send `authorization: Bearer <token>`",
                    ),
                    &state,
                );
            }
            match state.permits.clone().try_acquire_owned() {
                Ok(permit) => Some(permit),
                Err(_) => {
                    state.metrics.shed.inc();
                    return refuse(
                        Status::resource_exhausted(format!(
                            "the server is at its limit of {} calls in flight; retry with backoff",
                            state.max_concurrent
                        )),
                        &state,
                    );
                }
            }
        };
        if permit.is_some() {
            state.deadline(request.headers_mut());
        }
        // The clone is the one that was polled ready (tower's usual swap).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let span = tracing::info_span!("rpc", rpc = %path.trim_start_matches('/'));
        Box::pin(async move {
            let started = Instant::now();
            let response = inner.call(request).instrument(span.clone()).await;
            drop(permit);
            if let Ok(r) = &response {
                // Errors raised before any message travel in the headers (trailers-only);
                // calls that stream count as OK here.
                let code = r
                    .headers()
                    .get("grpc-status")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.parse::<i32>().ok())
                    .map_or(tonic::Code::Ok, tonic::Code::from_i32);
                let took = started.elapsed();
                state.metrics.observe_call(&path, code, took);
                span.in_scope(|| {
                    tracing::debug!(code = ?code, ms = took.as_secs_f64() * 1e3, "call answered")
                });
            }
            response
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
