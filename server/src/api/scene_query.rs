//! `lesv.v1.SceneQuery`.

use std::pin::Pin;
use std::sync::Arc;

use futures::Stream;
use lesv_proto::v1::{self as pb, scene_query_server::SceneQuery};
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::catalog::{Catalog, LoadedScene, Lookup};
use crate::query::{LabelMatrix, QueryError};

pub struct SceneQueryService {
    catalog: Arc<Catalog>,
}

impl SceneQueryService {
    pub fn new(catalog: Arc<Catalog>) -> Self {
        SceneQueryService { catalog }
    }

    fn scene(&self, id: &str) -> Result<Arc<LoadedScene>, Status> {
        if id.is_empty() {
            return Err(Status::invalid_argument(
                "scene_id is empty: name the scene to query (ListScenes shows them)",
            ));
        }
        match self.catalog.get(id) {
            Lookup::Found(scene) => Ok(scene),
            Lookup::Broken(reason) => Err(Status::data_loss(format!(
                "scene {id:?} cannot be served: {reason}"
            ))),
            Lookup::Missing => Err(Status::not_found(format!(
                "no scene {id:?} on this server; ListScenes shows the loaded ones"
            ))),
        }
    }
}

fn query_status(e: QueryError) -> Status {
    match e {
        QueryError::InvalidArgument(msg) => Status::invalid_argument(msg),
    }
}

fn scene_info(scene: &LoadedScene) -> pb::SceneInfo {
    let volume = scene.index.volume();
    let manifest = volume.manifest();
    let [lo, hi] = scene.index.bounds();
    pb::SceneInfo {
        scene_id: manifest.scene_id.clone(),
        feature_dim: manifest.feature_dim,
        embedding_space: manifest.embedding_space.clone(),
        voxel_count: manifest.voxel_count,
        shard_count: manifest.shards.len() as u32,
        origin: manifest.origin.iter().map(|&v| v as f32).collect(),
        root_size: manifest.root_size as f32,
        min_level: manifest.min_level,
        max_level: manifest.max_level,
        bounds: lo.iter().chain(&hi).copied().collect(),
        mapped_bytes: volume.mapped_bytes(),
        finest_voxel_size: scene.index.finest_voxel_size() as f32,
    }
}

/// Packed little-endian f32 -> values; the length must be a multiple of `group` floats.
fn unpack_f32(bytes: &[u8], group: usize, what: &str) -> Result<Vec<f32>, Status> {
    if !bytes.len().is_multiple_of(4 * group) {
        return Err(Status::invalid_argument(format!(
            "{what} is {} bytes, not a whole number of {group} little-endian float32 values",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect())
}

fn pack<T: Copy>(values: &[T], to_le: impl Fn(T) -> [u8; 4]) -> Vec<u8> {
    values.iter().flat_map(|&v| to_le(v)).collect()
}

type TransferStream =
    Pin<Box<dyn Stream<Item = Result<pb::TransferPointsResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SceneQuery for SceneQueryService {
    async fn list_scenes(
        &self,
        _: Request<pb::ListScenesRequest>,
    ) -> Result<Response<pb::ListScenesResponse>, Status> {
        let scenes = self.catalog.list().iter().map(|s| scene_info(s)).collect();
        Ok(Response::new(pb::ListScenesResponse { scenes }))
    }

    async fn get_scene(
        &self,
        request: Request<pb::GetSceneRequest>,
    ) -> Result<Response<pb::SceneInfo>, Status> {
        let scene = self.scene(&request.get_ref().scene_id)?;
        Ok(Response::new(scene_info(&scene)))
    }

    type TransferPointsStream = TransferStream;

    async fn transfer_points(
        &self,
        request: Request<Streaming<pb::TransferPointsRequest>>,
    ) -> Result<Response<Self::TransferPointsStream>, Status> {
        let mut incoming = request.into_inner();
        let first = match incoming.next().await {
            Some(message) => message?,
            None => {
                return Err(Status::invalid_argument(
                    "the request stream is empty: send at least one chunk",
                ));
            }
        };
        let scene = self.scene(&first.scene_id)?;
        let label_msg = first.labels.as_ref().ok_or_else(|| {
            Status::invalid_argument(
                "the first chunk must carry the labels (a C x D embedding matrix)",
            )
        })?;
        let rows = unpack_f32(&label_msg.data, 1, "labels.data")?;
        let labels = LabelMatrix::new(label_msg.count as usize, label_msg.dim as usize, rows)
            .map_err(query_status)?;
        let params = scene
            .index
            .params(first.k, first.sigma, first.max_distance)
            .map_err(query_status)?;
        let want_features = first.return_features;
        let scene_id = first.scene_id.clone();

        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let labels = Arc::new(labels);
        tokio::spawn(async move {
            let mut chunk = Some(first);
            let mut chunk_index = 0u64;
            let mut offset = 0u64;
            loop {
                let message = match chunk.take() {
                    Some(m) => m,
                    None => match incoming.next().await {
                        Some(Ok(m)) => m,
                        Some(Err(status)) => {
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                        None => return,
                    },
                };
                if !message.scene_id.is_empty() && message.scene_id != scene_id {
                    let _ = tx
                        .send(Err(Status::invalid_argument(format!(
                            "chunk {chunk_index} names scene {:?}, but this stream queries {scene_id:?}",
                            message.scene_id
                        ))))
                        .await;
                    return;
                }
                let result = unpack_f32(&message.points, 3, &format!("chunk {chunk_index} points"))
                    .and_then(|flat| {
                        let points: Vec<[f32; 3]> =
                            flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                        let (scene, labels) = (scene.clone(), labels.clone());
                        tokio::task::block_in_place(|| {
                            scene
                                .index
                                .transfer(&points, &labels, params, want_features)
                        })
                        .map_err(|e| Status::invalid_argument(format!("chunk {chunk_index}: {e}")))
                    });
                let reply = result.map(|r| {
                    let n = r.labels.len() as u64;
                    let response = pb::TransferPointsResponse {
                        chunk_index,
                        point_offset: offset,
                        point_count: n as u32,
                        labels: pack(&r.labels, i32::to_le_bytes),
                        scores: pack(&r.scores, f32::to_le_bytes),
                        features: r
                            .features
                            .map(|f| pack(&f, f32::to_le_bytes))
                            .unwrap_or_default(),
                    };
                    offset += n;
                    response
                });
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    return; // client went away, or we reported an error and end the stream
                }
                chunk_index += 1;
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}
