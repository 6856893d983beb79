//! `lesv.v1.SceneQuery`.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::Stream;
use lesv_proto::v1::{self as pb, scene_query_server::SceneQuery};
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

mod render;

use crate::catalog::{Catalog, LoadedScene, Lookup, SceneSummary};
use lesv_models::text::TextTower;
use lesv_query::{
    self as query, Budget, LabelMatrix, QueryError, QueryInput, Ranked, ScoreMode, Selection,
};

/// Voxels per response message unless the request says otherwise, and the most it may ask.
const DEFAULT_CHUNK_VOXELS: usize = 65_536;
const MAX_CHUNK_VOXELS: usize = 1 << 20;

pub struct SceneQueryService {
    catalog: Arc<Catalog>,
    tower: Option<Arc<TextTower>>,
    limits: crate::config::Limits,
    metrics: Arc<crate::metrics::Metrics>,
}

impl SceneQueryService {
    pub fn new(
        catalog: Arc<Catalog>,
        tower: Option<Arc<TextTower>>,
        limits: crate::config::Limits,
        metrics: Arc<crate::metrics::Metrics>,
    ) -> Self {
        SceneQueryService {
            catalog,
            tower,
            limits,
            metrics,
        }
    }

    /// RESOURCE_EXHAUSTED when an answer would hold more voxels than `max_results`.
    fn check_answer_size(&self, voxels: usize, hint: &str) -> Result<(), Status> {
        if voxels > self.limits.max_results {
            return Err(Status::resource_exhausted(format!(
                "the answer would hold {voxels} voxels, more than this server's limit of {} (limits.max_results); {hint}",
                self.limits.max_results
            )));
        }
        Ok(())
    }

    /// RESOURCE_EXHAUSTED when a call brings more texts to encode than the limit.
    fn check_text_count(&self, count: usize, what: &str) -> Result<(), Status> {
        if count > self.limits.max_texts_per_request {
            return Err(Status::resource_exhausted(format!(
                "{count} {what} is more than this server's limit of {} per call (limits.max_texts_per_request); split them over several calls",
                self.limits.max_texts_per_request
            )));
        }
        Ok(())
    }

    fn scan_failed(&self, scene: &str, status: Status) -> Status {
        reverify_on_data_loss(&self.catalog, scene, &status);
        status
    }

    /// Counts the feature bytes a scan of `scene` read.
    fn count_scan(&self, scene: &LoadedScene) {
        let volume = scene.index.volume();
        self.metrics
            .scan_bytes
            .inc_by((volume.voxel_count() * volume.feature_dim() * 2) as u64);
    }

    fn scene(&self, id: &str) -> Result<Arc<LoadedScene>, Status> {
        if id.is_empty() {
            return Err(Status::invalid_argument(
                "scene is empty: name the scene to query (ListScenes shows them)",
            ));
        }
        match self.catalog.get_from_task(id) {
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

/// A call found `scene`'s data not as verified: have the catalog check it again (in the
/// background), so later calls get DATA_LOSS at once.
fn reverify_on_data_loss(catalog: &Arc<Catalog>, scene: &str, status: &Status) {
    if status.code() == tonic::Code::DataLoss {
        let (catalog, id) = (catalog.clone(), scene.to_string());
        tokio::task::spawn_blocking(move || catalog.reverify(&id));
    }
}

fn query_status(e: QueryError) -> Status {
    match e {
        QueryError::InvalidArgument(msg) => Status::invalid_argument(msg),
        QueryError::FailedPrecondition(msg) => Status::failed_precondition(msg),
        QueryError::Cancelled => Status::cancelled(e.to_string()),
        QueryError::DeadlineExceeded => Status::deadline_exceeded(e.to_string()),
        QueryError::Internal(msg) => Status::internal(msg),
        QueryError::DataLoss(msg) => Status::data_loss(msg),
    }
}

/// The request's deadline from its `grpc-timeout` header ("{digits}{H|M|S|m|u|n}").
fn deadline<T>(request: &Request<T>) -> Result<Option<Instant>, Status> {
    let Some(value) = request.metadata().get("grpc-timeout") else {
        return Ok(None);
    };
    let text = value.to_str().unwrap_or("");
    let timeout = super::guard::parse_grpc_timeout(text).ok_or_else(|| {
        Status::invalid_argument(format!("grpc-timeout {text:?} is not a valid timeout"))
    })?;
    Ok(Instant::now().checked_add(timeout))
}

/// Runs CPU work off the async threads. The returned future holds a guard that cancels
/// `budget` when dropped, so a scan stops soon after its caller goes away.
async fn run_blocking<T: Send + 'static>(
    budget: &Budget,
    work: impl FnOnce() -> Result<T, QueryError> + Send + 'static,
) -> Result<T, Status> {
    let cancel_when_abandoned = budget.cancel_on_drop();
    let result = tokio::task::spawn_blocking(work).await;
    cancel_when_abandoned.disarm();
    result
        .map_err(|e| Status::internal(format!("query task failed: {e}")))?
        .map_err(query_status)
}

fn chunk_size(requested: u32) -> Result<usize, Status> {
    match requested as usize {
        0 => Ok(DEFAULT_CHUNK_VOXELS),
        n if n > MAX_CHUNK_VOXELS => Err(Status::invalid_argument(format!(
            "chunk_voxels {n} is more than the maximum of {MAX_CHUNK_VOXELS}"
        ))),
        n => Ok(n),
    }
}

/// A score bound (min_score, threshold) must be a number inside the mode's range.
fn in_range(value: f32, mode: &ScoreMode, what: &str) -> Result<(), Status> {
    let (lo, hi) = mode.range();
    if value.is_finite() && (lo..=hi).contains(&value) {
        return Ok(());
    }
    Err(Status::invalid_argument(format!(
        "{what} {value} is outside the {} range [{lo}, {hi}]",
        mode.name()
    )))
}

fn pb_mode(mode: &ScoreMode) -> pb::ScoreMode {
    match mode {
        ScoreMode::Cosine => pb::ScoreMode::Cosine,
        ScoreMode::Normalized => pb::ScoreMode::Normalized,
        ScoreMode::Relevancy { .. } => pb::ScoreMode::Relevancy,
    }
}

/// One chunk of voxels as the wire's parallel arrays (centres flat, 3 a voxel).
struct VoxelChunk {
    voxel_ids: Vec<u64>,
    centres: Vec<f32>,
    sizes: Vec<f32>,
    scores: Vec<f32>,
}

impl VoxelChunk {
    fn of(scene: &LoadedScene, globals: &[usize], chunk_scores: &[f32]) -> VoxelChunk {
        let (voxel_ids, centres, sizes) = query::voxel_rows(&scene.index, globals);
        VoxelChunk {
            voxel_ids,
            centres: centres.into_flattened(),
            sizes,
            scores: chunk_scores.to_vec(),
        }
    }
}

/// A scored, selected answer, ready to be streamed in chunks.
struct Scored {
    scene: Arc<LoadedScene>,
    ranked: Ranked,
    mode: ScoreMode,
}

impl SceneQueryService {
    fn input<'a>(query: Option<&'a pb::Query>, what: &str) -> Result<QueryInput<'a>, Status> {
        let query = query.ok_or_else(|| {
            Status::invalid_argument(format!(
                "{what} is missing: give {{\"text\": ...}} or {{\"embedding\": [...]}}"
            ))
        })?;
        match (query.text.is_empty(), query.embedding.is_empty()) {
            (false, true) => Ok(QueryInput::Text(&query.text)),
            (true, false) => Ok(QueryInput::Embedding(&query.embedding)),
            (true, true) => Err(Status::invalid_argument(format!(
                "{what} is empty: give a text or an embedding"
            ))),
            (false, false) => Err(Status::invalid_argument(format!(
                "{what} has both a text and an embedding: give one"
            ))),
        }
    }

    /// The unit query vector and score mode of a Similarity or Mask request.
    fn resolve(
        &self,
        scene: &LoadedScene,
        query: Option<&pb::Query>,
        mode: i32,
        negatives: &[pb::Query],
        default: pb::ScoreMode,
    ) -> Result<(Vec<f32>, ScoreMode), Status> {
        let tower = self.tower.as_deref();
        let input = Self::input(query, "query")?;
        let embedding = query::query_embedding(&scene.index, tower, input).map_err(query_status)?;
        let mode = match pb::ScoreMode::try_from(mode) {
            Ok(pb::ScoreMode::Unspecified) => default,
            Ok(m) => m,
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "mode {mode} is not a score mode"
                )));
            }
        };
        if negatives.len() > self.limits.max_negatives {
            return Err(Status::resource_exhausted(format!(
                "{} negatives is more than this server's limit of {} per query (limits.max_negatives)",
                negatives.len(),
                self.limits.max_negatives
            )));
        }
        if mode != pb::ScoreMode::Relevancy && !negatives.is_empty() {
            return Err(Status::invalid_argument(
                "negatives are only used with mode RELEVANCY",
            ));
        }
        let mode = match mode {
            pb::ScoreMode::Cosine | pb::ScoreMode::Unspecified => ScoreMode::Cosine,
            pb::ScoreMode::Normalized => ScoreMode::Normalized,
            pb::ScoreMode::Relevancy => {
                let given = negatives
                    .iter()
                    .enumerate()
                    .map(|(i, n)| Self::input(Some(n), &format!("negative {i}")))
                    .collect::<Result<Vec<_>, _>>()?;
                let negatives = query::relevancy_negatives(&scene.index, tower, &given)
                    .map_err(query_status)?;
                ScoreMode::Relevancy { negatives }
            }
        };
        Ok((embedding, mode))
    }

    /// What Similarity and Mask share: the scene, the chunk size, the unit query and the
    /// score mode (`default` when the request leaves it unspecified).
    fn scan_request(
        &self,
        scene: &str,
        chunk_voxels: u32,
        query: Option<&pb::Query>,
        mode: i32,
        negatives: &[pb::Query],
        default: pb::ScoreMode,
    ) -> Result<(Arc<LoadedScene>, usize, Vec<f32>, ScoreMode), Status> {
        let scene = self.scene(scene)?;
        let chunk = chunk_size(chunk_voxels)?;
        let (embedding, mode) = self.resolve(&scene, query, mode, negatives, default)?;
        Ok((scene, chunk, embedding, mode))
    }

    /// The scan Similarity and Mask share: `selection` of `scene`'s voxels scored by
    /// `embedding` in `mode`, off the async runtime, with `then` run on the result there
    /// too; counted, and refused past the answer cap (`hint` says how to ask for less).
    async fn scan<T: Send + 'static>(
        &self,
        scene: &Arc<LoadedScene>,
        (embedding, mode): (Vec<f32>, ScoreMode),
        selection: Selection,
        budget: &Budget,
        hint: &str,
        then: impl FnOnce(&Scored) -> T + Send + 'static,
    ) -> Result<(Scored, T), Status> {
        let (s, b) = (scene.clone(), budget.clone());
        let (scored, extra) = run_blocking(budget, move || {
            let ranked = query::search(&s.index, &embedding, &mode, selection, &b)?;
            let scored = Scored {
                scene: s,
                ranked,
                mode,
            };
            let extra = then(&scored);
            Ok((scored, extra))
        })
        .await
        .map_err(|e| self.scan_failed(scene.index.volume().scene_id(), e))?;
        self.count_scan(scene);
        self.check_answer_size(scored.ranked.voxels.len(), hint)?;
        Ok((scored, extra))
    }

    /// A request's label set: `labels` (C x D embeddings) or `label_texts` (prompts for
    /// the text tower), `None` when it brings neither.
    async fn label_set(
        &self,
        scene: &Arc<LoadedScene>,
        labels: Option<&pb::LabelEmbeddings>,
        texts: &[String],
        budget: &Budget,
    ) -> Result<Option<LabelMatrix>, Status> {
        match (labels, texts.is_empty()) {
            (Some(matrix), true) => LabelMatrix::new(
                matrix.count as usize,
                matrix.dim as usize,
                matrix.data.clone(),
            )
            .map(Some)
            .map_err(query_status),
            (None, false) => {
                self.check_text_count(texts.len(), "label_texts")?;
                let (scene, tower, texts) = (scene.clone(), self.tower.clone(), texts.to_vec());
                run_blocking(budget, move || {
                    query::label_matrix(&scene.index, tower.as_deref(), &texts)
                })
                .await
                .map(Some)
            }
            (Some(_), false) => Err(Status::invalid_argument(
                "the request carries both labels and label_texts: give one label set",
            )),
            (None, true) => Ok(None),
        }
    }

    /// Streams `scored.selected` in chunks of `chunk`, each built by `message`.
    fn stream_chunks<M: Send + 'static>(
        scored: Scored,
        chunk: usize,
        budget: Budget,
        message: impl Fn(&Scored, usize, usize, VoxelChunk, usize) -> M + Send + 'static,
    ) -> Pin<Box<dyn Stream<Item = Result<M, Status>> + Send>> {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::task::spawn_blocking(move || {
            let total = scored.ranked.voxels.len();
            let chunks: Vec<(&[usize], &[f32])> = if total == 0 {
                vec![(&[], &[])]
            } else {
                scored
                    .ranked
                    .voxels
                    .chunks(chunk)
                    .zip(scored.ranked.scores.chunks(chunk))
                    .collect()
            };
            let mut offset = 0;
            for (i, (globals, chunk_scores)) in chunks.into_iter().enumerate() {
                if let Err(e) = budget.check() {
                    let _ = tx.blocking_send(Err(query_status(e)));
                    return;
                }
                let rows = VoxelChunk::of(&scored.scene, globals, chunk_scores);
                if tx
                    .blocking_send(Ok(message(&scored, i, offset, rows, globals.len())))
                    .is_err()
                {
                    return; // the client went away
                }
                offset += globals.len();
            }
        });
        Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
    }
}

fn scene_info(summary: &SceneSummary) -> pb::SceneInfo {
    let manifest = &summary.manifest;
    let [lo, hi] = summary.bounds;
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
        mapped_bytes: summary.mapped_bytes,
        finest_voxel_size: summary.finest_voxel_size as f32,
    }
}

/// A flat xyz list -> points; its length must be a multiple of 3.
fn xyz_points(flat: &[f32], what: &str) -> Result<Vec<[f32; 3]>, Status> {
    if !flat.len().is_multiple_of(3) {
        return Err(Status::invalid_argument(format!(
            "{what} holds {} numbers, not a whole number of x, y, z triples",
            flat.len()
        )));
    }
    Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

type TransferStream =
    Pin<Box<dyn Stream<Item = Result<pb::TransferPointsResponse, Status>> + Send>>;
type SimilarityStream = Pin<Box<dyn Stream<Item = Result<pb::SimilarityResponse, Status>> + Send>>;
type MaskStream = Pin<Box<dyn Stream<Item = Result<pb::MaskResponse, Status>> + Send>>;
type RenderStream = Pin<Box<dyn Stream<Item = Result<pb::RenderResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SceneQuery for SceneQueryService {
    async fn list_scenes(
        &self,
        _: Request<pb::ListScenesRequest>,
    ) -> Result<Response<pb::ListScenesResponse>, Status> {
        let scenes = self.catalog.summaries().iter().map(scene_info).collect();
        Ok(Response::new(pb::ListScenesResponse { scenes }))
    }

    async fn get_scene(
        &self,
        request: Request<pb::GetSceneRequest>,
    ) -> Result<Response<pb::SceneInfo>, Status> {
        let scene = self.scene(&request.get_ref().scene)?;
        Ok(Response::new(scene_info(&scene.summary())))
    }

    type TransferPointsStream = TransferStream;

    async fn transfer_points(
        &self,
        request: Request<Streaming<pb::TransferPointsRequest>>,
    ) -> Result<Response<Self::TransferPointsStream>, Status> {
        let budget = Budget::with_deadline(deadline(&request)?);
        let mut incoming = request.into_inner();
        let first = match incoming.next().await {
            Some(message) => message?,
            None => {
                return Err(Status::invalid_argument(
                    "the request stream is empty: send at least one chunk",
                ));
            }
        };
        let scene = self.scene(&first.scene)?;
        let labels = self
            .label_set(&scene, first.labels.as_ref(), &first.label_texts, &budget)
            .await?
            .ok_or_else(|| {
                Status::invalid_argument(
                    "the first chunk must carry the labels: a C x D embedding matrix (labels) or text prompts (label_texts)",
                )
            })?;
        let params = scene
            .index
            .params(first.k, first.sigma, first.max_distance)
            .map_err(query_status)?;
        let want_features = first.return_features;
        let scene_id = first.scene.clone();

        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let labels = Arc::new(labels);
        let max_points = self.limits.max_points_per_request as u64;
        let max_pairs = self.limits.max_label_point_pairs;
        let catalog = self.catalog.clone();
        tokio::spawn(async move {
            // Cancelled when this task ends early (the client went away), so a chunk being
            // scored stops at its next block.
            let _cancel_when_done = budget.cancel_on_drop();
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
                if !message.scene.is_empty() && message.scene != scene_id {
                    let _ = tx
                        .send(Err(Status::invalid_argument(format!(
                            "chunk {chunk_index} names scene {:?}, but this stream queries {scene_id:?}",
                            message.scene
                        ))))
                        .await;
                    return;
                }
                let result = xyz_points(&message.points, &format!("chunk {chunk_index} points"))
                    .and_then(|points| {
                        let total = offset + points.len() as u64;
                        if total > max_points {
                            return Err(Status::resource_exhausted(format!(
                                "this call has sent {total} points, more than this server's limit of {max_points} per call (limits.max_points_per_request); split the cloud over several calls"
                            )));
                        }
                        let pairs = points.len() as u64 * labels.count() as u64;
                        if pairs > max_pairs {
                            return Err(Status::resource_exhausted(format!(
                                "chunk {chunk_index}: {} points x {} labels is {pairs} label-point pairs, more than this server's limit of {max_pairs} per chunk (limits.max_label_point_pairs); send smaller chunks or fewer labels",
                                points.len(),
                                labels.count()
                            )));
                        }
                        Ok(points)
                    })
                    .and_then(|points| {
                        let (scene, labels) = (scene.clone(), labels.clone());
                        tokio::task::block_in_place(|| {
                            scene
                                .index
                                .transfer(&points, &labels, params, want_features, &budget)
                        })
                        .map_err(|e| match e {
                            QueryError::InvalidArgument(m) => {
                                Status::invalid_argument(format!("chunk {chunk_index}: {m}"))
                            }
                            other => query_status(other),
                        })
                    });
                let reply = result.map(|r| {
                    let n = r.labels.len() as u64;
                    let response = pb::TransferPointsResponse {
                        chunk_index,
                        point_offset: offset,
                        point_count: n as u32,
                        labels: r.labels,
                        scores: r.scores,
                        features: r.features.unwrap_or_default(),
                        distances: r.distances,
                    };
                    offset += n;
                    response
                });
                if let Err(status) = &reply {
                    reverify_on_data_loss(&catalog, &scene_id, status);
                }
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

    async fn encode_text(
        &self,
        request: Request<pb::EncodeTextRequest>,
    ) -> Result<Response<pb::EncodeTextResponse>, Status> {
        let tower = self.tower.clone().ok_or_else(|| {
            Status::failed_precondition(
                "this server has no text tower loaded (start it with --text-model DIR)",
            )
        })?;
        let budget = Budget::with_deadline(deadline(&request)?);
        let texts = request.into_inner().texts;
        if texts.is_empty() {
            return Err(Status::invalid_argument(
                "texts is empty: give at least one text",
            ));
        }
        self.check_text_count(texts.len(), "texts")?;
        let (t, input) = (tower.clone(), texts.clone());
        let rows = run_blocking(&budget, move || {
            t.encode(&input).map_err(|e| match e {
                lesv_models::text::TextError::InvalidInput(m) => QueryError::InvalidArgument(m),
                other => QueryError::Internal(other.to_string()),
            })
        })
        .await?;
        let dim = tower.embedding_dim();
        let spec = tower.spec();
        Ok(Response::new(pb::EncodeTextResponse {
            embeddings: texts
                .into_iter()
                .zip(rows.chunks_exact(dim))
                .map(|(text, values)| pb::TextEmbedding {
                    text,
                    values: values.to_vec(),
                })
                .collect(),
            dim: dim as u32,
            embedding_space: tower.embedding_space().into(),
            normalized: spec.normalize,
            logit_scale: spec.logit_scale.unwrap_or(0.0),
            logit_bias: spec.logit_bias.unwrap_or(0.0),
        }))
    }

    type SimilarityStream = SimilarityStream;

    async fn similarity(
        &self,
        request: Request<pb::SimilarityRequest>,
    ) -> Result<Response<Self::SimilarityStream>, Status> {
        let budget = Budget::with_deadline(deadline(&request)?);
        let r = request.into_inner();
        let (scene, chunk, embedding, mode) = self.scan_request(
            &r.scene,
            r.chunk_voxels,
            r.query.as_ref(),
            r.mode,
            &r.negatives,
            pb::ScoreMode::Cosine,
        )?;
        if let Some(floor) = r.min_score {
            in_range(floor, &mode, "min_score")?;
        }
        let max_k = query::MAX_TOP_K.min(self.limits.max_results);
        if let Some(k) = r.top_k
            && (k == 0 || k as usize > max_k)
        {
            return Err(Status::invalid_argument(format!(
                "top_k {k} must be between 1 and {max_k}; leave it out to get every voxel"
            )));
        }
        let selection = Selection {
            top_k: r.top_k.map(|k| k as usize),
            min_score: r.min_score,
        };
        let (scored, ()) = self
            .scan(
                &scene,
                (embedding, mode),
                selection,
                &budget,
                "ask for top_k or a higher min_score",
                |_| (),
            )
            .await?;
        let scene_voxels = scene.index.volume().voxel_count() as u64;
        let stream = Self::stream_chunks(
            scored,
            chunk,
            budget,
            move |scored, i, offset, rows, count| pb::SimilarityResponse {
                chunk_index: i as u32,
                voxel_offset: offset as u64,
                voxel_count: count as u32,
                total_voxels: scored.ranked.voxels.len() as u64,
                scene_voxels,
                voxel_ids: rows.voxel_ids,
                centres: rows.centres,
                sizes: rows.sizes,
                scores: rows.scores,
                mode: pb_mode(&scored.mode) as i32,
            },
        );
        Ok(Response::new(stream))
    }

    type MaskStream = MaskStream;

    async fn mask(
        &self,
        request: Request<pb::MaskRequest>,
    ) -> Result<Response<Self::MaskStream>, Status> {
        let budget = Budget::with_deadline(deadline(&request)?);
        let r = request.into_inner();
        let (scene, chunk, embedding, mode) = self.scan_request(
            &r.scene,
            r.chunk_voxels,
            r.query.as_ref(),
            r.mode,
            &r.negatives,
            pb::ScoreMode::Normalized,
        )?;
        let threshold = r
            .threshold
            .unwrap_or_else(|| query::default_mask_threshold(&mode));
        in_range(threshold, &mode, "threshold")?;
        let (scored, stats) = self
            .scan(
                &scene,
                (embedding, mode),
                Selection::min_score(threshold),
                &budget,
                "raise the threshold",
                |scored| query::mask_stats(&scored.scene.index, &scored.ranked),
            )
            .await?;
        let stats = pb::MaskStats {
            count: stats.count as u64,
            bounds: stats.bounds.as_flattened().to_vec(),
            min_score: stats.min_score,
            max_score: stats.max_score,
            mean_score: stats.mean_score,
            scene_min_score: stats.scene_min_score,
            scene_max_score: stats.scene_max_score,
            threshold,
            mode: pb_mode(&scored.mode) as i32,
            scene_voxels: scene.index.volume().voxel_count() as u64,
        };
        let stream =
            Self::stream_chunks(scored, chunk, budget, move |_, i, offset, rows, count| {
                pb::MaskResponse {
                    stats: (i == 0).then(|| stats.clone()),
                    chunk_index: i as u32,
                    voxel_offset: offset as u64,
                    voxel_count: count as u32,
                    voxel_ids: rows.voxel_ids,
                    centres: rows.centres,
                    sizes: rows.sizes,
                    scores: rows.scores,
                }
            });
        Ok(Response::new(stream))
    }

    type RenderStream = RenderStream;

    async fn render(
        &self,
        request: Request<pb::RenderRequest>,
    ) -> Result<Response<Self::RenderStream>, Status> {
        self.render_view(request).await.map(Response::new)
    }
}
