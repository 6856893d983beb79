//! Prometheus metrics: calls by RPC and code with latency histograms, shed calls, bytes
//! scanned, loaded scenes and their bytes, jobs by state. Served as text on
//! `GET /metrics` (see [`serve`]); the scene and job gauges are read at scrape time.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CallLabels {
    rpc: String,
    code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RpcLabels {
    rpc: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct SceneLabels {
    scene: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabels {
    state: String,
}

type Histograms = Family<RpcLabels, Histogram, fn() -> Histogram>;

/// What the scrape-time gauges read: `(scene id, mapped bytes)` of the loaded scenes and
/// `(job state, count)`.
pub type Snapshot = Box<dyn Fn() -> (Vec<(String, u64)>, Vec<(String, u64)>) + Send + Sync>;

pub struct Metrics {
    registry: Registry,
    calls: Family<CallLabels, Counter>,
    latency: Histograms,
    pub shed: Counter,
    pub scan_bytes: Counter,
    scenes_loaded: Gauge,
    scene_bytes: Family<SceneLabels, Gauge>,
    jobs: Family<StateLabels, Gauge>,
    snapshot: std::sync::Mutex<Option<Snapshot>>,
}

fn latency_histogram() -> Histogram {
    // 0.1 ms .. about 6.5 s.
    Histogram::new(exponential_buckets(0.0001, 2.0, 17))
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    pub fn new() -> Metrics {
        let mut registry = Registry::with_prefix("lesv");
        let calls = Family::<CallLabels, Counter>::default();
        let latency = Histograms::new_with_constructor(latency_histogram);
        let shed = Counter::default();
        let scan_bytes = Counter::default();
        let scenes_loaded = Gauge::default();
        let scene_bytes = Family::<SceneLabels, Gauge>::default();
        let jobs = Family::<StateLabels, Gauge>::default();
        registry.register(
            "calls",
            "Finished gRPC calls by RPC and status code",
            calls.clone(),
        );
        registry.register(
            "call_seconds",
            "Duration of gRPC calls to their last message, by RPC",
            latency.clone(),
        );
        registry.register(
            "shed_calls",
            "Calls refused with RESOURCE_EXHAUSTED at the concurrency limit",
            shed.clone(),
        );
        registry.register(
            "scan_bytes",
            "Feature bytes read by similarity and mask scans",
            scan_bytes.clone(),
        );
        registry.register(
            "scenes_loaded",
            "Scenes the catalog serves",
            scenes_loaded.clone(),
        );
        registry.register(
            "scene_bytes",
            "Mapped bytes of each loaded scene",
            scene_bytes.clone(),
        );
        registry.register("jobs", "Fusion jobs by state", jobs.clone());
        Metrics {
            registry,
            calls,
            latency,
            shed,
            scan_bytes,
            scenes_loaded,
            scene_bytes,
            jobs,
            snapshot: std::sync::Mutex::new(None),
        }
    }

    /// One finished call: `rpc` is the method (`lesv.v1.SceneQuery/Similarity`) or `other`;
    /// the gate passes only names from a fixed set, never a caller's raw path.
    pub fn observe_call(&self, path: &str, code: tonic::Code, took: Duration) {
        let rpc = path.trim_start_matches('/').to_string();
        self.calls
            .get_or_create(&CallLabels {
                rpc: rpc.clone(),
                code: format!("{code:?}"),
            })
            .inc();
        self.latency
            .get_or_create(&RpcLabels { rpc })
            .observe(took.as_secs_f64());
    }

    /// Sets what the scene and job gauges read at each scrape.
    pub fn set_snapshot(&self, snapshot: Snapshot) {
        *self.snapshot.lock().unwrap_or_else(|p| p.into_inner()) = Some(snapshot);
    }

    /// The text exposition format.
    pub fn encode(&self) -> String {
        if let Some(snapshot) = &*self.snapshot.lock().unwrap_or_else(|p| p.into_inner()) {
            let (scenes, jobs) = snapshot();
            self.scenes_loaded.set(scenes.len() as i64);
            self.scene_bytes.clear();
            for (scene, bytes) in scenes {
                self.scene_bytes
                    .get_or_create(&SceneLabels { scene })
                    .set(bytes as i64);
            }
            self.jobs.clear();
            for (state, count) in jobs {
                self.jobs
                    .get_or_create(&StateLabels { state })
                    .set(count as i64);
            }
        }
        let mut text = String::new();
        prometheus_client::encoding::text::encode(&mut text, &self.registry)
            .expect("writing to a String");
        text
    }
}

/// Serves `GET /metrics` on `addr` until `shutdown` resolves; returns the bound address.
/// With `tokens`, a scrape must carry `authorization: Bearer <one of them>` (else 401).
pub async fn serve(
    addr: SocketAddr,
    metrics: Arc<Metrics>,
    tokens: Vec<String>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<SocketAddr> {
    use axum::response::IntoResponse;
    let tokens: Arc<Vec<Vec<u8>>> = Arc::new(tokens.into_iter().map(String::into_bytes).collect());
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move |headers: axum::http::HeaderMap| {
            let (metrics, tokens) = (metrics.clone(), tokens.clone());
            async move {
                if !crate::auth::bearer_matches(&tokens, &headers) {
                    return (
                        axum::http::StatusCode::UNAUTHORIZED,
                        "send `authorization: Bearer <token>`\n",
                    )
                        .into_response();
                }
                (
                    [(
                        axum::http::header::CONTENT_TYPE,
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                    )],
                    metrics.encode(),
                )
                    .into_response()
            }
        }),
    );
    spawn_http(addr, app, shutdown, "the metrics endpoint").await
}

/// Binds `addr` and serves `app` on it in the background until `shutdown` resolves
/// (the metrics endpoint and the viewer); returns the bound address.
pub(crate) async fn spawn_http(
    addr: SocketAddr,
    app: axum::Router,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    what: &'static str,
) -> std::io::Result<SocketAddr> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await
        {
            tracing::warn!(error = %e, "{what} stopped");
        }
    });
    Ok(local)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calls_scenes_and_jobs_appear_in_the_exposition() {
        let metrics = Metrics::new();
        metrics.observe_call(
            "/lesv.v1.SceneQuery/Similarity",
            tonic::Code::Ok,
            Duration::from_millis(3),
        );
        metrics.observe_call(
            "/lesv.v1.SceneQuery/Similarity",
            tonic::Code::NotFound,
            Duration::ZERO,
        );
        metrics.scan_bytes.inc_by(1024);
        metrics.set_snapshot(Box::new(|| {
            (vec![("room".into(), 4096)], vec![("succeeded".into(), 2)])
        }));
        let text = metrics.encode();
        for want in [
            "lesv_calls_total{rpc=\"lesv.v1.SceneQuery/Similarity\",code=\"Ok\"} 1",
            "lesv_calls_total{rpc=\"lesv.v1.SceneQuery/Similarity\",code=\"NotFound\"} 1",
            "lesv_call_seconds_count{rpc=\"lesv.v1.SceneQuery/Similarity\"} 2",
            "lesv_scan_bytes_total 1024",
            "lesv_scenes_loaded 1",
            "lesv_scene_bytes{scene=\"room\"} 4096",
            "lesv_jobs{state=\"succeeded\"} 2",
        ] {
            assert!(text.contains(want), "{want} missing from\n{text}");
        }
    }
}
