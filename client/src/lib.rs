//! Typed Rust client for the LESV service (`lesv.v1` over gRPC).
//!
//! Depends on the wire contract (`lesv-proto`) and tonic only — never on the server — so
//! a robot links this crate alone:
//!
//! ```no_run
//! # async fn run() -> Result<(), lesv_client::ClientError> {
//! let mut client = lesv_client::Client::connect("http://127.0.0.1:50051").await?;
//! let scenes = client.list_scenes().await?;
//! let points = vec![[1.0f32, 2.0, 0.5]];
//! let labels = lesv_client::Labels::new(2, 4, vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0])?;
//! let out = client.transfer_points(&scenes[0].scene_id, &points, &labels, Default::default()).await?;
//! println!("point 0 is label {}", out.labels[0]);
//! // Text queries need a server started with a text tower (`--text-model DIR`):
//! let mask = client.mask(&scenes[0].scene_id, &"red chair".into(), &Default::default()).await?;
//! println!("{} voxels match", mask.stats.count);
//! # Ok(()) }
//! ```

use lesv_proto::v1 as pb;
use pb::reconstruction_client::ReconstructionClient;
use pb::scene_query_client::SceneQueryClient;
use tonic::transport::Channel;

pub use lesv_proto::v1::{Camera, FusionOptions, Job, JobEvent, JobState, SceneInfo};
pub use render::{RenderOptions, RenderedView};

mod render;

/// Points per request chunk by default: 64 Ki points = 768 KiB of xyz.
pub const DEFAULT_CHUNK_POINTS: usize = 65_536;
const MAX_MESSAGE_BYTES: usize = 64 << 20;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot connect to {url}: {source}")]
    Connect {
        url: String,
        #[source]
        source: tonic::transport::Error,
    },
    /// The server's answer: a gRPC status code and a sentence saying what to fix.
    #[error("{:?}: {}", .0.code(), .0.message())]
    Status(tonic::Status),
    #[error("invalid request: {0}")]
    InvalidInput(String),
    #[error("the server broke the protocol: {0}")]
    Protocol(String),
}

impl From<tonic::Status> for ClientError {
    fn from(status: tonic::Status) -> Self {
        ClientError::Status(status)
    }
}

impl ClientError {
    /// The gRPC status code, when the server answered with one.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            ClientError::Status(s) => Some(s.code()),
            _ => None,
        }
    }
}

/// A label set for point transfer: `count x dim` float32 embeddings (row-major), or text
/// prompts that the server's text tower encodes.
#[derive(Clone, Debug)]
pub struct Labels {
    kind: LabelKind,
}

#[derive(Clone, Debug)]
enum LabelKind {
    Embeddings {
        count: usize,
        dim: usize,
        data: Vec<f32>,
    },
    Texts(Vec<String>),
}

impl Labels {
    pub fn new(count: usize, dim: usize, data: Vec<f32>) -> Result<Self, ClientError> {
        if count == 0 || dim == 0 || data.len() != count * dim {
            return Err(ClientError::InvalidInput(format!(
                "labels must be a non-empty count x dim matrix: {count} x {dim} needs {} floats, got {}",
                count * dim,
                data.len()
            )));
        }
        Ok(Labels {
            kind: LabelKind::Embeddings { count, dim, data },
        })
    }

    /// Labels given as text prompts (`["chair", "table"]`), encoded by the server.
    pub fn texts(prompts: Vec<String>) -> Result<Self, ClientError> {
        if prompts.is_empty() || prompts.iter().any(|p| p.trim().is_empty()) {
            return Err(ClientError::InvalidInput(
                "label prompts must be a non-empty list of non-empty texts".into(),
            ));
        }
        Ok(Labels {
            kind: LabelKind::Texts(prompts),
        })
    }

    pub fn count(&self) -> usize {
        match &self.kind {
            LabelKind::Embeddings { count, .. } => *count,
            LabelKind::Texts(t) => t.len(),
        }
    }

    /// The wire's two forms: embeddings or prompts (one of them empty).
    fn to_pb(&self) -> (Option<pb::LabelEmbeddings>, Vec<String>) {
        match &self.kind {
            LabelKind::Embeddings { count, dim, data } => (
                Some(pb::LabelEmbeddings {
                    data: data.clone(),
                    count: *count as u32,
                    dim: *dim as u32,
                }),
                vec![],
            ),
            LabelKind::Texts(t) => (None, t.clone()),
        }
    }

    /// `(count, dim, row-major data)` for embeddings, `None` for text prompts.
    pub fn embeddings(&self) -> Option<(usize, usize, &[f32])> {
        match &self.kind {
            LabelKind::Embeddings { count, dim, data } => Some((*count, *dim, data)),
            LabelKind::Texts(_) => None,
        }
    }

    /// Embedding width, or `None` for text prompts.
    pub fn dim(&self) -> Option<usize> {
        match &self.kind {
            LabelKind::Embeddings { dim, .. } => Some(*dim),
            LabelKind::Texts(_) => None,
        }
    }
}

/// What to look for: text (encoded by the server's tower) or the client's own embedding.
#[derive(Clone, Debug)]
pub enum Query {
    Text(String),
    Embedding(Vec<f32>),
}

impl From<&str> for Query {
    fn from(text: &str) -> Self {
        Query::Text(text.into())
    }
}

impl From<Vec<f32>> for Query {
    fn from(embedding: Vec<f32>) -> Self {
        Query::Embedding(embedding)
    }
}

impl Query {
    fn to_pb(&self) -> pb::Query {
        match self {
            Query::Text(text) => pb::Query {
                text: text.clone(),
                embedding: vec![],
            },
            Query::Embedding(e) => pb::Query {
                text: String::new(),
                embedding: e.clone(),
            },
        }
    }
}

pub use pb::ScoreMode;

#[derive(Clone, Debug, Default)]
pub struct SimilarityOptions {
    /// `Unspecified` = the server default (cosine).
    pub mode: ScoreMode,
    /// Relevancy negatives (empty = the server's canonical ones).
    pub negatives: Vec<Query>,
    pub top_k: Option<u32>,
    pub min_score: Option<f32>,
    /// Voxels per response chunk (0 = server default).
    pub chunk_voxels: u32,
}

#[derive(Clone, Debug, Default)]
pub struct MaskOptions {
    /// `Unspecified` = the server default (normalized).
    pub mode: ScoreMode,
    pub negatives: Vec<Query>,
    /// `None` = the mode's default threshold.
    pub threshold: Option<f32>,
    pub chunk_voxels: u32,
}

/// Voxels in an answer, as parallel arrays.
#[derive(Clone, Debug, Default)]
pub struct Voxels {
    /// `(morton << 5) | level` keys.
    pub ids: Vec<u64>,
    pub centres: Vec<[f32; 3]>,
    pub sizes: Vec<f32>,
    pub scores: Vec<f32>,
}

impl Voxels {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Appends one response chunk after checking that it comes in order and its
    /// arrays agree on the count.
    fn append_chunk(&mut self, chunk: ChunkColumns<'_>) -> Result<(), ClientError> {
        let ChunkColumns {
            index,
            offset,
            ids,
            centres,
            sizes,
            scores,
            count,
        } = chunk;
        if offset != self.ids.len() as u64 {
            return Err(ClientError::Protocol(format!(
                "chunk {index} arrived out of order"
            )));
        }
        if ids.len() != count
            || centres.len() != count * 3
            || sizes.len() != count
            || scores.len() != count
        {
            return Err(ClientError::Protocol(format!(
                "a chunk of {count} voxels carried {} ids, {} centre coordinates, {} sizes and {} scores",
                ids.len(),
                centres.len(),
                sizes.len(),
                scores.len()
            )));
        }
        self.ids.extend_from_slice(ids);
        self.centres
            .extend(centres.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        self.sizes.extend_from_slice(sizes);
        self.scores.extend_from_slice(scores);
        Ok(())
    }
}

#[derive(Clone, Debug, Default)]
pub struct SimilarityAnswer {
    pub voxels: Voxels,
    pub scene_voxels: u64,
    pub mode: ScoreMode,
}

#[derive(Clone, Debug, Default)]
pub struct MaskAnswer {
    pub stats: pb::MaskStats,
    pub voxels: Voxels,
}

#[derive(Clone, Copy, Debug, Default)]
pub struct TransferOptions {
    /// Neighbours per point (0 = server default, 8).
    pub k: u32,
    /// Gaussian scale, metres (0 = the scene's finest voxel size).
    pub sigma: f32,
    /// Reach, metres (0 = 4 sigma, and a point beyond it takes its nearest voxel's
    /// label; set, a point beyond it gets -1).
    pub max_distance: f32,
    pub return_features: bool,
    /// Points per chunk (0 = [`DEFAULT_CHUNK_POINTS`]).
    pub chunk_points: usize,
}

#[derive(Clone, Debug, Default)]
pub struct Transferred {
    /// Label row per point; -1 where no voxel was within a reach the caller set.
    pub labels: Vec<i32>,
    pub scores: Vec<f32>,
    /// Distance from each point to its nearest voxel's cube, metres (0 inside one);
    /// empty from a server older than 0.3.
    pub distances: Vec<f32>,
    /// `N x D` when asked for.
    pub features: Vec<f32>,
}

#[derive(Clone)]
pub struct Client {
    inner: SceneQueryClient<Channel>,
    jobs: ReconstructionClient<Channel>,
    health: tonic_health::pb::health_client::HealthClient<Channel>,
    timeout: Option<std::time::Duration>,
    token: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

/// One chunk of a voxel stream, borrowed from its message.
struct ChunkColumns<'a> {
    index: u32,
    offset: u64,
    ids: &'a [u64],
    centres: &'a [f32],
    sizes: &'a [f32],
    scores: &'a [f32],
    count: usize,
}

/// What Similarity and Mask responses share.
trait VoxelChunk {
    fn columns(&self) -> ChunkColumns<'_>;
}

/// The two responses carry the same chunk fields; one impl for both.
macro_rules! voxel_chunk {
    ($($message:ty),*) => {$(
        impl VoxelChunk for $message {
            fn columns(&self) -> ChunkColumns<'_> {
                ChunkColumns {
                    index: self.chunk_index,
                    offset: self.voxel_offset,
                    ids: &self.voxel_ids,
                    centres: &self.centres,
                    sizes: &self.sizes,
                    scores: &self.scores,
                    count: self.voxel_count as usize,
                }
            }
        }
    )*};
}

voxel_chunk!(pb::SimilarityResponse, pb::MaskResponse);

/// Reads a voxel stream into `voxels` (checking each chunk's order and sizes), showing
/// each message to `each` first.
async fn receive_voxels<M: VoxelChunk>(
    mut stream: tonic::Streaming<M>,
    voxels: &mut Voxels,
    mut each: impl FnMut(&M),
) -> Result<(), ClientError> {
    while let Some(m) = stream.message().await? {
        each(&m);
        voxels.append_chunk(m.columns())?;
    }
    Ok(())
}

/// How to reach a server that asks for TLS or a bearer token.
#[derive(Clone, Debug, Default)]
pub struct ConnectOptions {
    /// Sent on every call as `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM CA that signed the server's certificate (a private CA); without it an
    /// `https://` server is checked against the built-in web PKI roots.
    pub ca_pem: Option<Vec<u8>>,
    /// Client certificate chain and key (PEM), for servers that require mTLS.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// Name the server's certificate must carry (default: the URL's host).
    pub domain: Option<String>,
}

impl Client {
    /// Connects to `url` (`http://host:port`, or `https://` for TLS).
    pub async fn connect(url: &str) -> Result<Client, ClientError> {
        Client::connect_with(url, ConnectOptions::default()).await
    }

    pub async fn connect_with(url: &str, options: ConnectOptions) -> Result<Client, ClientError> {
        let url = if url.contains("://") {
            url.to_string()
        } else {
            format!("http://{url}")
        };
        let mut endpoint = Channel::from_shared(url.clone())
            .map_err(|e| ClientError::InvalidInput(format!("bad server URL {url:?}: {e}")))?
            .connect_timeout(std::time::Duration::from_secs(10));
        let tls_wanted =
            url.starts_with("https://") || options.ca_pem.is_some() || options.identity.is_some();
        if tls_wanted {
            let mut tls = tonic::transport::ClientTlsConfig::new();
            tls = match &options.ca_pem {
                Some(ca) => tls.ca_certificate(tonic::transport::Certificate::from_pem(ca)),
                None => tls.with_webpki_roots(),
            };
            if let Some((cert, key)) = &options.identity {
                tls = tls.identity(tonic::transport::Identity::from_pem(cert, key));
            }
            if let Some(domain) = &options.domain {
                tls = tls.domain_name(domain.clone());
            }
            endpoint = endpoint
                .tls_config(tls)
                .map_err(|e| ClientError::InvalidInput(format!("TLS settings: {e}")))?;
        }
        let token = match &options.token {
            Some(t) => Some(
                format!("Bearer {t}")
                    .parse::<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>()
                    .map_err(|_| {
                        ClientError::InvalidInput("the token must be printable ASCII".into())
                    })?,
            ),
            None => None,
        };
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ClientError::Connect { url, source })?;
        let jobs = ReconstructionClient::new(channel.clone());
        let health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let inner = SceneQueryClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Client {
            inner,
            jobs,
            health,
            timeout: None,
            token,
        })
    }

    /// Every later call carries this deadline (`grpc-timeout`); the server stops work
    /// on a call whose deadline passed and answers DEADLINE_EXCEEDED.
    pub fn with_timeout(mut self, timeout: std::time::Duration) -> Client {
        self.timeout = Some(timeout);
        self
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        if let Some(t) = self.timeout {
            request.set_timeout(t);
        }
        if let Some(token) = &self.token {
            request
                .metadata_mut()
                .insert("authorization", token.clone());
        }
        request
    }

    /// Whether the server reports itself serving (`grpc.health.v1`; no token needed).
    /// `service` "" is the whole server, or e.g. "lesv.v1.SceneQuery".
    pub async fn health(&mut self, service: &str) -> Result<bool, ClientError> {
        let request = self.request(tonic_health::pb::HealthCheckRequest {
            service: service.into(),
        });
        let status = self.health.check(request).await?.into_inner().status;
        Ok(status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32)
    }

    pub async fn list_scenes(&mut self) -> Result<Vec<SceneInfo>, ClientError> {
        Ok(self
            .inner
            .list_scenes(self.request(pb::ListScenesRequest {}))
            .await?
            .into_inner()
            .scenes)
    }

    pub async fn get_scene(&mut self, scene_id: &str) -> Result<SceneInfo, ClientError> {
        let request = self.request(pb::GetSceneRequest {
            scene: scene_id.into(),
        });
        Ok(self.inner.get_scene(request).await?.into_inner())
    }

    /// Labels `points` with the nearest-voxel features of `scene_id`, streaming them in
    /// chunks; `progress(done, total)` is called as answers arrive.
    pub async fn transfer_points_with_progress(
        &mut self,
        scene_id: &str,
        points: &[[f32; 3]],
        labels: &Labels,
        options: TransferOptions,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Transferred, ClientError> {
        let chunk = if options.chunk_points == 0 {
            DEFAULT_CHUNK_POINTS
        } else {
            options.chunk_points
        };
        let mut requests = Vec::with_capacity(points.len().div_ceil(chunk).max(1));
        let chunks: Vec<&[[f32; 3]]> = if points.is_empty() {
            vec![&[]]
        } else {
            points.chunks(chunk).collect()
        };
        for (i, part) in chunks.into_iter().enumerate() {
            let first = i == 0;
            requests.push(pb::TransferPointsRequest {
                scene: if first {
                    scene_id.into()
                } else {
                    String::new()
                },
                labels: first.then(|| labels.to_pb().0).flatten(),
                label_texts: if first { labels.to_pb().1 } else { vec![] },
                points: part.as_flattened().to_vec(),
                return_features: options.return_features,
                k: options.k,
                sigma: options.sigma,
                max_distance: options.max_distance,
            });
        }
        let expected_chunks = requests.len();
        let mut responses = self
            .inner
            .transfer_points(self.request(tokio_stream::iter(requests)))
            .await?
            .into_inner();
        let mut out = Transferred::default();
        let mut received = 0;
        while let Some(message) = responses.message().await? {
            if message.chunk_index != received as u64
                || message.point_offset != out.labels.len() as u64
            {
                return Err(ClientError::Protocol(format!(
                    "chunk {} arrived out of order",
                    message.chunk_index
                )));
            }
            let n = message.point_count as usize;
            // Distances come with every chunk, or (servers before 0.3) with none: the
            // first chunk says which.
            let with_distances = if received == 0 {
                !message.distances.is_empty()
            } else {
                !out.distances.is_empty()
            };
            let distances_ok = message.distances.len() == if with_distances { n } else { 0 };
            if message.labels.len() != n
                || message.scores.len() != n
                || !distances_ok
                || (options.return_features && (n == 0) != message.features.is_empty())
            {
                return Err(ClientError::Protocol(format!(
                    "chunk {} of {n} points carried {} labels, {} scores, {} distances and {} feature values",
                    message.chunk_index,
                    message.labels.len(),
                    message.scores.len(),
                    message.distances.len(),
                    message.features.len()
                )));
            }
            out.labels.extend_from_slice(&message.labels);
            out.scores.extend_from_slice(&message.scores);
            out.distances.extend_from_slice(&message.distances);
            out.features.extend_from_slice(&message.features);
            received += 1;
            progress(out.labels.len(), points.len());
        }
        if received != expected_chunks || out.labels.len() != points.len() {
            return Err(ClientError::Protocol(format!(
                "answered {} of {} points in {received} of {expected_chunks} chunks",
                out.labels.len(),
                points.len()
            )));
        }
        Ok(out)
    }

    pub async fn transfer_points(
        &mut self,
        scene_id: &str,
        points: &[[f32; 3]],
        labels: &Labels,
        options: TransferOptions,
    ) -> Result<Transferred, ClientError> {
        self.transfer_points_with_progress(scene_id, points, labels, options, |_, _| {})
            .await
    }

    /// Embeddings of `texts` from the server's text tower.
    pub async fn encode_text(
        &mut self,
        texts: &[String],
    ) -> Result<pb::EncodeTextResponse, ClientError> {
        let request = self.request(pb::EncodeTextRequest {
            texts: texts.to_vec(),
        });
        Ok(self.inner.encode_text(request).await?.into_inner())
    }

    /// Scores the voxels of `scene_id` against `query`.
    pub async fn similarity(
        &mut self,
        scene_id: &str,
        query: &Query,
        options: &SimilarityOptions,
    ) -> Result<SimilarityAnswer, ClientError> {
        let request = self.request(pb::SimilarityRequest {
            scene: scene_id.into(),
            query: Some(query.to_pb()),
            mode: options.mode as i32,
            negatives: options.negatives.iter().map(Query::to_pb).collect(),
            top_k: options.top_k,
            min_score: options.min_score,
            chunk_voxels: options.chunk_voxels,
        });
        let stream = self.inner.similarity(request).await?.into_inner();
        let mut answer = SimilarityAnswer::default();
        let mut total = None;
        let (mut scene_voxels, mut mode) = (0, answer.mode);
        receive_voxels(stream, &mut answer.voxels, |m: &pb::SimilarityResponse| {
            scene_voxels = m.scene_voxels;
            mode = m.mode();
            total = Some(m.total_voxels);
        })
        .await?;
        (answer.scene_voxels, answer.mode) = (scene_voxels, mode);
        if total.is_some_and(|t| t != answer.voxels.len() as u64) {
            return Err(ClientError::Protocol(format!(
                "received {} of {} voxels",
                answer.voxels.len(),
                total.unwrap_or(0)
            )));
        }
        Ok(answer)
    }

    /// The voxels of `scene_id` whose score passes the threshold, with statistics.
    pub async fn mask(
        &mut self,
        scene_id: &str,
        query: &Query,
        options: &MaskOptions,
    ) -> Result<MaskAnswer, ClientError> {
        let request = self.request(pb::MaskRequest {
            scene: scene_id.into(),
            query: Some(query.to_pb()),
            mode: options.mode as i32,
            negatives: options.negatives.iter().map(Query::to_pb).collect(),
            threshold: options.threshold,
            chunk_voxels: options.chunk_voxels,
        });
        let stream = self.inner.mask(request).await?.into_inner();
        let mut answer = MaskAnswer::default();
        let mut stats = None;
        receive_voxels(stream, &mut answer.voxels, |m: &pb::MaskResponse| {
            if let Some(s) = &m.stats {
                stats = Some(s.clone());
            }
        })
        .await?;
        let have_stats = stats.is_some();
        answer.stats = stats.unwrap_or_default();
        if !have_stats || answer.stats.count != answer.voxels.len() as u64 {
            return Err(ClientError::Protocol(format!(
                "the mask announced {} voxels and sent {}",
                answer.stats.count,
                answer.voxels.len()
            )));
        }
        Ok(answer)
    }

    /// Queues a fusion job of the scene directory `source` (a path on the server).
    pub async fn submit_fusion(
        &mut self,
        source: &str,
        scene_id: &str,
        options: FusionOptions,
    ) -> Result<Job, ClientError> {
        let request = self.request(pb::SubmitFusionRequest {
            source: source.into(),
            scene_id: scene_id.into(),
            options: Some(options),
        });
        Ok(self.jobs.submit_fusion(request).await?.into_inner())
    }

    pub async fn get_job(&mut self, id: &str) -> Result<Job, ClientError> {
        let request = self.request(pb::GetJobRequest { id: id.into() });
        Ok(self.jobs.get_job(request).await?.into_inner())
    }

    /// Newest first; `state` `Unspecified` = every state, `limit` 0 = the server's default.
    pub async fn list_jobs(
        &mut self,
        state: JobState,
        limit: u32,
    ) -> Result<Vec<Job>, ClientError> {
        let request = self.request(pb::ListJobsRequest {
            state: state as i32,
            limit,
        });
        Ok(self.jobs.list_jobs(request).await?.into_inner().jobs)
    }

    pub async fn cancel_job(&mut self, id: &str) -> Result<Job, ClientError> {
        let request = self.request(pb::CancelJobRequest { id: id.into() });
        Ok(self.jobs.cancel_job(request).await?.into_inner())
    }

    /// The job now, then every change until it finishes.
    pub async fn watch_job(&mut self, id: &str) -> Result<tonic::Streaming<JobEvent>, ClientError> {
        // No deadline here: a watch lasts as long as the job.
        let request = pb::WatchJobRequest { id: id.into() };
        Ok(self.jobs.watch_job(request).await?.into_inner())
    }

    /// The generated tonic client, for calls this wrapper does not cover yet.
    pub fn raw(&mut self) -> &mut SceneQueryClient<Channel> {
        &mut self.inner
    }
}
