//! gRPC layer: translates `lesv.v1` requests into `catalog`/`query` calls and errors into
//! status codes. Holds no logic of its own.

mod guard;
mod reconstruction;
mod scene_query;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use lesv_proto::v1::reconstruction_server::ReconstructionServer;
use lesv_proto::v1::scene_query_server::SceneQueryServer;
use tokio_stream::StreamExt;
use tonic::transport::Server;

use crate::catalog::Catalog;
use crate::config::Limits;
use crate::metrics::Metrics;
pub use guard::GuardConfig;
use lesv_jobs::Jobs;
use lesv_models::text::TextTower;
pub use reconstruction::{ReconstructionService, pb_features, pb_reconstruction};
pub use scene_query::SceneQueryService;

/// TLS material, PEM.
pub struct TlsFiles {
    pub cert: Vec<u8>,
    pub key: Vec<u8>,
    /// When given, clients must present a certificate this CA signed.
    pub client_ca: Option<Vec<u8>>,
}

pub struct ServeOptions {
    pub addr: SocketAddr,
    /// How often to look for new or replaced volumes; `None` only at start.
    pub rescan: Option<Duration>,
    /// The text tower for text queries; without one, only embedding queries work.
    pub tower: Option<Arc<TextTower>>,
    /// The fusion job queue; without it the Reconstruction service is not offered.
    pub jobs: Option<Arc<Jobs>>,
    pub limits: Limits,
    /// Accepted bearer tokens; empty = no auth.
    pub tokens: Vec<String>,
    pub tls: Option<TlsFiles>,
    pub metrics: Arc<Metrics>,
}

impl ServeOptions {
    /// Plain loopback-style serving with default limits (tests, the demo).
    pub fn new(addr: SocketAddr) -> ServeOptions {
        ServeOptions {
            addr,
            rescan: None,
            tower: None,
            jobs: None,
            limits: Limits::default(),
            tokens: Vec::new(),
            tls: None,
            metrics: Arc::new(Metrics::new()),
        }
    }
}

/// Serves until SIGINT/SIGTERM (or `shutdown` resolves), then drains in-flight calls.
pub async fn serve(
    catalog: Arc<Catalog>,
    options: ServeOptions,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ready: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<SceneQueryServer<SceneQueryService>>()
        .await;
    let reconstruction = options
        .jobs
        .clone()
        .map(|jobs| ReconstructionServer::new(ReconstructionService::new(jobs)));
    if reconstruction.is_some() {
        health_reporter
            .set_serving::<ReconstructionServer<ReconstructionService>>()
            .await;
    }
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(lesv_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    // grpcurl 1.8 speaks only the v1alpha reflection API.
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(lesv_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let max_message = options.limits.max_message_bytes;
    let query = SceneQueryServer::new(SceneQueryService::new(
        catalog.clone(),
        options.tower.clone(),
        options.limits.clone(),
        options.metrics.clone(),
    ))
    .max_decoding_message_size(max_message)
    .max_encoding_message_size(max_message);
    let reconstruction = reconstruction.map(|r| {
        r.max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message)
    });
    let guard = guard::GuardLayer::new(
        GuardConfig {
            tokens: options.tokens.clone(),
            max_concurrent: options.limits.max_concurrent_requests,
            max_watch_streams: options.limits.max_watch_streams,
            default_deadline: Duration::from_secs_f64(options.limits.default_deadline_secs),
            max_deadline: Duration::from_secs_f64(options.limits.max_deadline_secs),
        },
        options.metrics.clone(),
    );
    let mut builder = Server::builder();
    if let Some(tls) = &options.tls {
        let mut config = tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&tls.cert, &tls.key));
        if let Some(ca) = &tls.client_ca {
            config = config.client_ca_root(tonic::transport::Certificate::from_pem(ca));
        }
        builder = builder
            .tls_config(config)
            .map_err(|e| anyhow::anyhow!("TLS configuration: {e}"))?;
    }

    if let Some(every) = options.rescan {
        let catalog = catalog.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.tick().await;
            loop {
                tick.tick().await;
                let catalog = catalog.clone();
                match tokio::task::spawn_blocking(move || catalog.refresh()).await {
                    Ok(Ok(n)) if n > 0 => tracing::info!(loaded = n, "rescan loaded scenes"),
                    Ok(Err(e)) => tracing::warn!(error = %e, "rescan failed"),
                    _ => {}
                }
            }
        });
    }

    let listener = tokio::net::TcpListener::bind(options.addr).await?;
    let local = listener.local_addr()?;
    ready(local);
    let reporter = health_reporter.clone();
    let shutdown = async move {
        shutdown.await;
        tracing::info!("shutting down: finishing in-flight calls");
        reporter
            .set_not_serving::<SceneQueryServer<SceneQueryService>>()
            .await;
    };
    builder
        .layer(guard)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(query)
        .add_optional_service(reconstruction)
        .serve_with_incoming_shutdown(
            // Small replies must not wait for Nagle + delayed ACK (a 40 ms stall each).
            tokio_stream::wrappers::TcpListenerStream::new(listener).map(|stream| {
                let stream = stream?;
                stream.set_nodelay(true)?;
                Ok::<_, std::io::Error>(stream)
            }),
            shutdown,
        )
        .await?;
    Ok(())
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
