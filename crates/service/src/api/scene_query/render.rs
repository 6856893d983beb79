//! `SceneQuery/Render`: a camera's view of a scene, streamed in bands of rows.

use lesv_render::{Camera, RenderError, VoxelLayers};
use lesv_scene::Intrinsics;

use super::*;

/// Pixels per band unless the request says otherwise.
const DEFAULT_BAND_PIXELS: u64 = 1 << 18;

/// Bytes one pixel takes in a response at most: RGB, depth, score, label.
const BYTES_PER_PIXEL: u64 = 3 + 4 + 4 + 4;

fn camera(camera: Option<&pb::Camera>) -> Result<Camera, Status> {
    let c = camera.ok_or_else(|| {
        Status::invalid_argument(
            "camera is missing: give width, height, fl_x, fl_y, cx, cy and camera_to_world (16 numbers, row-major, as transforms.json)",
        )
    })?;
    let pose: [f64; 16] = c.camera_to_world.as_slice().try_into().map_err(|_| {
        Status::invalid_argument(format!(
            "camera_to_world has {} numbers; it must have 16 (a 4 x 4 matrix, row-major)",
            c.camera_to_world.len()
        ))
    })?;
    let intrinsics = Intrinsics {
        fx: c.fl_x,
        fy: c.fl_y,
        cx: c.cx,
        cy: c.cy,
        width: c.width,
        height: c.height,
    };
    Camera::from_rows(intrinsics, pose).map_err(render_status)
}

fn render_status(e: RenderError) -> Status {
    Status::invalid_argument(e.to_string())
}

impl SceneQueryService {
    /// Rows per band: the request's, else about [`DEFAULT_BAND_PIXELS`]; a band must fit
    /// in one message.
    fn band_rows(&self, requested: u32, camera: &Camera) -> Result<u32, Status> {
        let (width, height) = (camera.width() as u64, camera.height() as u64);
        let fits = (self.limits.max_message_bytes as u64 / 2) / (width * BYTES_PER_PIXEL);
        let rows = match requested as u64 {
            0 => (DEFAULT_BAND_PIXELS / width)
                .clamp(1, height)
                .min(fits.max(1)),
            n if n > fits => {
                return Err(Status::invalid_argument(format!(
                    "chunk_rows {n} of {width} pixels would not fit in one message of this server's limit ({} bytes, limits.max_message_bytes); ask for at most {fits}",
                    self.limits.max_message_bytes
                )));
            }
            n => n.min(height),
        };
        Ok(rows as u32)
    }

    pub(super) async fn render_view(
        &self,
        request: Request<pb::RenderRequest>,
    ) -> Result<RenderStream, Status> {
        let budget = Budget::with_deadline(deadline(&request)?);
        let r = request.into_inner();
        let scene = self.scene(&r.scene)?;
        let camera = camera(r.camera.as_ref())?;
        let pixels = camera.width() as u64 * camera.height() as u64;
        if pixels > self.limits.max_render_pixels {
            return Err(Status::resource_exhausted(format!(
                "a {} x {} view is {pixels} pixels, more than this server's limit of {} (limits.max_render_pixels); ask for a smaller view",
                camera.width(),
                camera.height(),
                self.limits.max_render_pixels
            )));
        }
        let band = self.band_rows(r.chunk_rows, &camera)?;
        let query = match &r.query {
            Some(q) => {
                Some(self.resolve(&scene, Some(q), r.mode, &r.negatives, pb::ScoreMode::Cosine)?)
            }
            None if r.mode != 0 || !r.negatives.is_empty() => {
                return Err(Status::invalid_argument(
                    "mode and negatives score a query: give one, or leave them out",
                ));
            }
            None => None,
        };
        let min_score = match (r.min_score, &query) {
            (Some(floor), Some((_, mode))) => {
                in_range(floor, mode, "min_score")?;
                Some(floor)
            }
            (Some(_), None) => {
                return Err(Status::invalid_argument(
                    "min_score selects the voxels a query scores: give a query",
                ));
            }
            (None, _) => None,
        };
        let labels = self
            .label_set(&scene, r.labels.as_ref(), &r.label_texts, &budget)
            .await?;
        let mode = query
            .as_ref()
            .map_or(pb::ScoreMode::Unspecified, |(_, m)| pb_mode(m));
        if query.is_some() {
            self.count_scan(&scene);
        }
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        let catalog = self.catalog.clone();
        tokio::task::spawn_blocking(move || {
            let _cancel_when_done = budget.cancel_on_drop();
            let fail = |status: Status| {
                reverify_on_data_loss(&catalog, scene.index.volume().scene_id(), &status);
                let _ = tx.blocking_send(Err(status));
            };
            let scores = match &query {
                Some((embedding, mode)) => {
                    match query::scores(&scene.index, embedding, mode, &budget) {
                        Ok(s) => Some(s),
                        Err(e) => return fail(query_status(e)),
                    }
                }
                None => None,
            };
            let labels = match &labels {
                Some(matrix) => match scene.index.voxel_labels(matrix, &budget) {
                    Ok(l) => Some(l),
                    Err(e) => return fail(query_status(e)),
                },
                None => None,
            };
            let visible: Option<Vec<bool>> = min_score
                .zip(scores.as_ref())
                .map(|(floor, scores)| scores.iter().map(|&s| s >= floor).collect());
            let layers = VoxelLayers {
                scores: scores.as_deref(),
                labels: labels.as_deref(),
                visible: visible.as_deref(),
            };
            let renderer = scene.renderer();
            let geometry = renderer.geometry().name();
            let height = camera.height();
            for (chunk_index, start) in (0..height).step_by(band as usize).enumerate() {
                if let Err(e) = budget.check() {
                    return fail(query_status(e));
                }
                let rows = match renderer.render_rows(&camera, start..start + band, &layers) {
                    Ok(rows) => rows,
                    Err(e) => return fail(render_status(e)),
                };
                let message = pb::RenderResponse {
                    chunk_index: chunk_index as u32,
                    width: camera.width(),
                    height,
                    row_offset: rows.rows.start,
                    row_count: rows.rows.len() as u32,
                    colour: rows.colour.as_flattened().to_vec(),
                    depth: rows.depth,
                    scores: rows.scores.unwrap_or_default(),
                    labels: rows.labels.unwrap_or_default(),
                    geometry: geometry.into(),
                    mode: mode as i32,
                };
                if tx.blocking_send(Ok(message)).is_err() {
                    return; // the client went away
                }
            }
            if let Err(e) = scene.index.check_mapping() {
                fail(query_status(e));
            }
        });
        Ok(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx)))
    }
}
