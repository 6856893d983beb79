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
//! # Ok(()) }
//! ```

use lesv_proto::v1 as pb;
use pb::scene_query_client::SceneQueryClient;
use tonic::transport::Channel;

pub use lesv_proto::v1::SceneInfo;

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

/// A label set as `count x dim` float32 embeddings, row-major.
#[derive(Clone, Debug)]
pub struct Labels {
    count: usize,
    dim: usize,
    data: Vec<f32>,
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
        Ok(Labels { count, dim, data })
    }

    pub fn count(&self) -> usize {
        self.count
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
}

#[derive(Clone, Copy, Debug, Default)]
pub struct TransferOptions {
    /// Neighbours per point (0 = server default, 8).
    pub k: u32,
    /// Gaussian scale, metres (0 = the scene's finest voxel size).
    pub sigma: f32,
    /// Reach, metres (0 = 4 sigma).
    pub max_distance: f32,
    pub return_features: bool,
    /// Points per chunk (0 = [`DEFAULT_CHUNK_POINTS`]).
    pub chunk_points: usize,
}

#[derive(Clone, Debug, Default)]
pub struct Transferred {
    /// Label row per point; -1 where no voxel was within reach.
    pub labels: Vec<i32>,
    pub scores: Vec<f32>,
    /// `N x D` when asked for.
    pub features: Vec<f32>,
}

#[derive(Clone)]
pub struct Client {
    inner: SceneQueryClient<Channel>,
}

fn le_f32(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

impl Client {
    pub async fn connect(url: &str) -> Result<Client, ClientError> {
        let url = if url.contains("://") {
            url.to_string()
        } else {
            format!("http://{url}")
        };
        let endpoint = Channel::from_shared(url.clone())
            .map_err(|e| ClientError::InvalidInput(format!("bad server URL {url:?}: {e}")))?
            .connect_timeout(std::time::Duration::from_secs(10));
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ClientError::Connect { url, source })?;
        let inner = SceneQueryClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Ok(Client { inner })
    }

    pub async fn list_scenes(&mut self) -> Result<Vec<SceneInfo>, ClientError> {
        Ok(self
            .inner
            .list_scenes(pb::ListScenesRequest {})
            .await?
            .into_inner()
            .scenes)
    }

    pub async fn get_scene(&mut self, scene_id: &str) -> Result<SceneInfo, ClientError> {
        Ok(self
            .inner
            .get_scene(pb::GetSceneRequest {
                scene_id: scene_id.into(),
            })
            .await?
            .into_inner())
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
                scene_id: if first {
                    scene_id.into()
                } else {
                    String::new()
                },
                labels: first.then(|| pb::LabelEmbeddings {
                    data: labels.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    count: labels.count as u32,
                    dim: labels.dim as u32,
                }),
                points: part
                    .iter()
                    .flatten()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                return_features: options.return_features,
                k: options.k,
                sigma: options.sigma,
                max_distance: options.max_distance,
            });
        }
        let expected_chunks = requests.len();
        let mut responses = self
            .inner
            .transfer_points(tokio_stream::iter(requests))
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
            out.labels.extend(
                message
                    .labels
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes(b.try_into().unwrap())),
            );
            out.scores.extend(le_f32(&message.scores));
            out.features.extend(le_f32(&message.features));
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

    /// The generated tonic client, for calls this wrapper does not cover yet.
    pub fn raw(&mut self) -> &mut SceneQueryClient<Channel> {
        &mut self.inner
    }
}
