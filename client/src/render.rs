//! `Client::render`: a camera's view of a scene, received band by band.

use lesv_proto::v1 as pb;

use crate::{Client, ClientError, Labels, Query, ScoreMode};

#[derive(Clone, Debug, Default)]
pub struct RenderOptions {
    /// Score every pixel against this query.
    pub query: Option<Query>,
    /// `Unspecified` = the server default (cosine).
    pub mode: ScoreMode,
    pub negatives: Vec<Query>,
    /// Label every pixel with the best of these labels.
    pub labels: Option<Labels>,
    /// Rows per response band (0 = server default).
    pub chunk_rows: u32,
    /// With a query: render only the voxels scoring at least this.
    pub min_score: Option<f32>,
}

/// A rendered view, row-major from the top-left pixel.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderedView {
    pub width: u32,
    pub height: u32,
    /// 8-bit RGB, 3 bytes a pixel; black where the view sees nothing.
    pub colour: Vec<u8>,
    /// z-depth, metres; NaN where the view sees nothing.
    pub depth: Vec<f32>,
    /// With a query: NaN where the view sees nothing.
    pub scores: Option<Vec<f32>>,
    /// With labels: -1 where the view sees nothing.
    pub labels: Option<Vec<i32>>,
    /// What the server composited: "radiance" or "voxels".
    pub geometry: String,
    pub mode: ScoreMode,
}

impl Client {
    /// Renders `scene_id` as `camera` sees it.
    pub async fn render(
        &mut self,
        scene_id: &str,
        camera: &pb::Camera,
        options: &RenderOptions,
    ) -> Result<RenderedView, ClientError> {
        let (labels, label_texts) = options
            .labels
            .as_ref()
            .map(Labels::to_pb)
            .unwrap_or_default();
        let request = self.request(pb::RenderRequest {
            scene: scene_id.into(),
            camera: Some(camera.clone()),
            query: options.query.as_ref().map(Query::to_pb),
            mode: options.mode as i32,
            negatives: options.negatives.iter().map(Query::to_pb).collect(),
            labels,
            label_texts,
            chunk_rows: options.chunk_rows,
            min_score: options.min_score,
        });
        let mut stream = self.inner.render(request).await?.into_inner();
        let mut view = RenderedView {
            width: camera.width,
            height: camera.height,
            scores: options.query.as_ref().map(|_| Vec::new()),
            labels: options.labels.as_ref().map(|_| Vec::new()),
            ..RenderedView::default()
        };
        let mut rows = 0u32;
        while let Some(band) = stream.message().await? {
            let pixels = band.row_count as usize * band.width as usize;
            let sized = |len: usize, per: usize| len == pixels * per;
            // Scores and labels come in every band exactly when they were asked for.
            if band.width != camera.width
                || band.height != camera.height
                || band.row_offset != rows
                || !sized(band.colour.len(), 3)
                || !sized(band.depth.len(), 1)
                || (pixels > 0 && view.scores.is_some() == band.scores.is_empty())
                || (pixels > 0 && view.labels.is_some() == band.labels.is_empty())
            {
                return Err(ClientError::Protocol(format!(
                    "band {} (rows {} + {} of a {} x {} view) does not follow rows 0..{rows} of the {} x {} view asked for, or its arrays are not one value a pixel",
                    band.chunk_index,
                    band.row_offset,
                    band.row_count,
                    band.width,
                    band.height,
                    camera.width,
                    camera.height
                )));
            }
            rows += band.row_count;
            view.colour.extend(band.colour);
            view.depth.extend(band.depth);
            if let Some(s) = view.scores.as_mut() {
                s.extend(band.scores);
            }
            if let Some(l) = view.labels.as_mut() {
                l.extend(band.labels);
            }
            view.geometry = band.geometry;
            view.mode = ScoreMode::try_from(band.mode).unwrap_or_default();
        }
        if rows != camera.height {
            return Err(ClientError::Protocol(format!(
                "received {rows} of the view's {} rows",
                camera.height
            )));
        }
        Ok(view)
    }
}
