//! The browser viewer (`lesv serve --http ADDR`): one page (`viewer/index.html`,
//! `viewer/viewer.js`, embedded in the binary; plain canvas, no library) and the small
//! JSON and binary endpoints it reads. Like `api`, this layer translates: scenes come
//! from the catalog, scores from `lesv-query`, views from `lesv-render`.
//!
//! JSON over plain HTTP rather than gRPC-web: the page needs five GETs, each answerable
//! by a URL (an `<img>` can show a heatmap directly), and no protobuf runtime in the
//! browser. Arrays travel as little-endian binary (`application/octet-stream`).
//!
//! - `GET /api/scenes`: the scenes, with their bounds.
//! - `GET /api/voxels?scene=ID&max=N`: every k-th voxel (k the smallest that keeps at
//!   most N, default 300 000): `u32` count, then `f32` xyz centres, `f32` sizes, RGBA.
//! - `GET /api/scores?scene=ID&text=T[&mode=normalized|cosine|relevancy]&max=N`: the
//!   same voxels' scores (`f32`); the scene-wide range in `x-lesv-min` / `x-lesv-max`.
//! - `GET /api/cameras?scene=ID`: the cameras of the scene the volume was fused from (its
//!   `transforms.json`, named in the manifest's provenance), when the server can read it.
//! - `GET /api/render?scene=ID&text=T&width=W&height=H&fl_x=&fl_y=&cx=&cy=&pose=16
//!   numbers, row-major camera-to-world` (or `frame=K` of `/api/cameras`): the heatmap
//!   PNG of that view.
//!
//! With tokens configured, every `/api/` call needs one (`authorization: Bearer` or
//! `?token=`). Errors are JSON `{"error": "..."}` with 400, 401, 404, 412 or 500.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use lesv_models::text::TextTower;
use lesv_query::{self as query, Budget, QueryError, QueryInput, ScoreMode};
use lesv_render::{Camera, VoxelLayers};

use crate::catalog::{Catalog, LoadedScene, Lookup};
use crate::config::Limits;

const INDEX: &str = include_str!("viewer/index.html");
const SCRIPT: &str = include_str!("viewer/viewer.js");

/// Voxels the page gets at most unless it asks for fewer.
const DEFAULT_MAX_VOXELS: usize = 300_000;

#[derive(Clone)]
pub struct Viewer {
    catalog: Arc<Catalog>,
    tower: Option<Arc<TextTower>>,
    tokens: Arc<Vec<Vec<u8>>>,
    limits: Limits,
}

/// An error as the page reads it.
struct ApiError(StatusCode, String);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::json!({ "error": self.1 }).to_string();
        (self.0, [(header::CONTENT_TYPE, "application/json")], body).into_response()
    }
}

fn bad(message: impl Into<String>) -> ApiError {
    ApiError(StatusCode::BAD_REQUEST, message.into())
}

impl From<QueryError> for ApiError {
    fn from(e: QueryError) -> Self {
        let code = match &e {
            QueryError::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            QueryError::FailedPrecondition(_) => StatusCode::PRECONDITION_FAILED,
            QueryError::Cancelled | QueryError::DeadlineExceeded => StatusCode::REQUEST_TIMEOUT,
            QueryError::Internal(_) | QueryError::DataLoss(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError(code, e.to_string())
    }
}

type Params = HashMap<String, String>;

impl Viewer {
    pub fn new(
        catalog: Arc<Catalog>,
        tower: Option<Arc<TextTower>>,
        tokens: Vec<String>,
        limits: Limits,
    ) -> Viewer {
        Viewer {
            catalog,
            tower,
            tokens: Arc::new(tokens.into_iter().map(String::into_bytes).collect()),
            limits,
        }
    }

    fn authorise(&self, headers: &HeaderMap, params: &Params) -> Result<(), ApiError> {
        if self.tokens.is_empty() || crate::auth::bearer_matches(&self.tokens, headers) {
            return Ok(());
        }
        let given = params.get("token").map(|t| t.as_bytes());
        if given.is_some_and(|t| crate::auth::token_matches(&self.tokens, t)) {
            return Ok(());
        }
        Err(ApiError(
            StatusCode::UNAUTHORIZED,
            "this server needs a token: open the page with ?token=... or send authorization: Bearer".into(),
        ))
    }

    /// The call's scene, once its token is checked.
    fn authorised_scene(
        &self,
        headers: &HeaderMap,
        params: &Params,
    ) -> Result<Arc<LoadedScene>, ApiError> {
        self.authorise(headers, params)?;
        self.scene(params)
    }

    fn scene(&self, params: &Params) -> Result<Arc<LoadedScene>, ApiError> {
        let id = params
            .get("scene")
            .filter(|s| !s.is_empty())
            .ok_or_else(|| bad("give ?scene=ID"))?;
        match self.catalog.get_from_task(id) {
            Lookup::Found(scene) => Ok(scene),
            Lookup::Broken(reason) => Err(ApiError(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("scene {id:?} cannot be served: {reason}"),
            )),
            Lookup::Missing => Err(ApiError(
                StatusCode::NOT_FOUND,
                format!("no scene {id:?} on this server"),
            )),
        }
    }

    /// Every voxel's score for `?text=` in `?mode=` (default normalized, as Mask).
    fn scores(
        &self,
        scene: &LoadedScene,
        params: &Params,
    ) -> Result<(Vec<f32>, ScoreMode), ApiError> {
        let text = params
            .get("text")
            .map(|t| t.trim())
            .filter(|t| !t.is_empty())
            .ok_or_else(|| bad("give ?text=..."))?;
        let tower = self.tower.as_deref();
        let embedding = query::query_embedding(&scene.index, tower, QueryInput::Text(text))?;
        let mode = match params
            .get("mode")
            .map(String::as_str)
            .unwrap_or("normalized")
        {
            "normalized" => ScoreMode::Normalized,
            "cosine" => ScoreMode::Cosine,
            "relevancy" => ScoreMode::Relevancy {
                negatives: query::relevancy_negatives(&scene.index, tower, &[])?,
            },
            other => {
                return Err(bad(format!(
                    "mode {other:?} is not normalized, cosine or relevancy"
                )));
            }
        };
        let deadline = std::time::Duration::from_secs_f64(self.limits.default_deadline_secs);
        let budget = Budget::with_deadline(std::time::Instant::now().checked_add(deadline));
        Ok((
            query::scores(&scene.index, &embedding, &mode, &budget)?,
            mode,
        ))
    }
}

/// The stride that keeps at most `?max=` of `n` voxels.
fn stride(n: usize, params: &Params) -> Result<usize, ApiError> {
    let max = match params.get("max") {
        Some(m) => m
            .parse::<usize>()
            .ok()
            .filter(|&m| m > 0)
            .ok_or_else(|| bad(format!("max {m:?} is not a positive count")))?,
        None => DEFAULT_MAX_VOXELS,
    };
    Ok(n.div_ceil(max).max(1))
}

fn binary(bytes: Vec<u8>, extra: Vec<(&'static str, String)>) -> Response {
    let mut response =
        ([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response();
    for (name, value) in extra {
        if let Ok(v) = value.parse() {
            response.headers_mut().insert(name, v);
        }
    }
    response
}

/// Runs a handler's work off the async threads.
async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| ApiError(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
}

async fn scenes(
    State(v): State<Viewer>,
    headers: HeaderMap,
    Query(p): Query<Params>,
) -> Result<Response, ApiError> {
    v.authorise(&headers, &p)?;
    let list: Vec<serde_json::Value> = v
        .catalog
        .summaries()
        .iter()
        .map(|s| {
            serde_json::json!({
                "id": s.manifest.scene_id, "voxels": s.manifest.voxel_count,
                "bounds": s.bounds, "embedding_space": s.manifest.embedding_space,
                "finest_voxel_size": s.finest_voxel_size,
            })
        })
        .collect();
    Ok(
        axum::Json(serde_json::json!({ "scenes": list, "text": v.tower.is_some() }))
            .into_response(),
    )
}

async fn voxels(
    State(v): State<Viewer>,
    headers: HeaderMap,
    Query(p): Query<Params>,
) -> Result<Response, ApiError> {
    let scene = v.authorised_scene(&headers, &p)?;
    blocking(move || {
        let volume = scene.index.volume();
        let step = stride(volume.voxel_count(), &p)?;
        let root = volume.root_cube();
        let (mut centres, mut sizes, mut colours) = (Vec::new(), Vec::new(), Vec::new());
        let mut global = 0;
        for shard in volume.shards() {
            for (local, &raw) in shard.keys().iter().enumerate() {
                if global % step == 0 {
                    let key = lesv_volume::VoxelKey::decode(raw).expect("keys verified on open");
                    centres.extend(root.centre_f32(key).to_array());
                    sizes.push(root.voxel_size(key.level) as f32);
                    colours.extend(shard.colour()[local]);
                }
                global += 1;
            }
        }
        let mut out = Vec::with_capacity(4 + centres.len() * 4 + sizes.len() * 8);
        out.extend((sizes.len() as u32).to_le_bytes());
        out.extend(centres.iter().flat_map(|c| c.to_le_bytes()));
        out.extend(sizes.iter().flat_map(|s| s.to_le_bytes()));
        out.extend(colours);
        Ok(binary(out, vec![("x-lesv-stride", step.to_string())]))
    })
    .await
}

async fn scores(
    State(v): State<Viewer>,
    headers: HeaderMap,
    Query(p): Query<Params>,
) -> Result<Response, ApiError> {
    let scene = v.authorised_scene(&headers, &p)?;
    blocking(move || {
        let (scores, _) = v.scores(&scene, &p)?;
        let step = stride(scores.len(), &p)?;
        let (lo, hi) = lesv_render::score_range(&scores).unwrap_or((0.0, 0.0));
        let out: Vec<u8> = scores
            .iter()
            .step_by(step)
            .flat_map(|s| s.to_le_bytes())
            .collect();
        Ok(binary(
            out,
            vec![
                ("x-lesv-min", lo.to_string()),
                ("x-lesv-max", hi.to_string()),
            ],
        ))
    })
    .await
}

/// The frames of the scene a volume was fused from (none when it cannot be read).
fn source_frames(scene: &LoadedScene) -> Vec<lesv_scene::Frame> {
    let provenance = &scene.index.volume().manifest().provenance;
    provenance["source"]
        .as_str()
        .and_then(|source| lesv_scene::read_scene(std::path::Path::new(source)).ok())
        .map_or_else(Vec::new, |read| read.frames)
}

async fn cameras(
    State(v): State<Viewer>,
    headers: HeaderMap,
    Query(p): Query<Params>,
) -> Result<Response, ApiError> {
    let scene = v.authorised_scene(&headers, &p)?;
    let list: Vec<serde_json::Value> = blocking(move || Ok(source_frames(&scene)))
        .await?
        .iter()
        .map(|f| {
            let k = f.intrinsics;
            serde_json::json!({
                "name": f.name, "width": k.width, "height": k.height,
                "fl_x": k.fx, "fl_y": k.fy, "cx": k.cx, "cy": k.cy,
                "pose": f.cam_to_world.transpose().to_cols_array(),
            })
        })
        .collect();
    Ok(axum::Json(serde_json::json!({ "cameras": list })).into_response())
}

/// The camera of a render request: `frame=K` of the scene's cameras, or the numbers.
fn camera(scene: &LoadedScene, p: &Params, max_pixels: u64) -> Result<Camera, ApiError> {
    let number = |name: &str| -> Result<f64, ApiError> {
        p.get(name)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad(format!("give {name}= (a number)")))
    };
    let camera = if let Some(k) = p.get("frame") {
        let k: usize = k
            .parse()
            .map_err(|_| bad(format!("frame {k:?} is not an index")))?;
        let frames = source_frames(scene);
        let f = frames.get(k).ok_or_else(|| {
            bad(format!(
                "the scene has {} cameras; frame {k} is not one",
                frames.len()
            ))
        })?;
        let camera = Camera::new(f.intrinsics, f.cam_to_world).map_err(|e| bad(e.to_string()))?;
        match (p.get("width"), p.get("height")) {
            (Some(_), Some(_)) => camera
                .resized(number("width")? as u32, number("height")? as u32)
                .map_err(|e| bad(e.to_string()))?,
            _ => camera,
        }
    } else {
        let pose: Vec<f64> = p
            .get("pose")
            .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
            .unwrap_or_default();
        let pose: [f64; 16] = pose.try_into().map_err(|_| {
            bad("give pose= as 16 comma-separated numbers (row-major camera-to-world) or frame=K")
        })?;
        let intrinsics = lesv_scene::Intrinsics {
            fx: number("fl_x")?,
            fy: number("fl_y")?,
            cx: number("cx")?,
            cy: number("cy")?,
            width: number("width")? as u32,
            height: number("height")? as u32,
        };
        Camera::from_rows(intrinsics, pose).map_err(|e| bad(e.to_string()))?
    };
    let pixels = camera.width() as u64 * camera.height() as u64;
    if pixels > max_pixels {
        return Err(bad(format!(
            "{pixels} pixels is more than this server renders at once ({max_pixels}, limits.max_render_pixels)"
        )));
    }
    Ok(camera)
}

async fn render(
    State(v): State<Viewer>,
    headers: HeaderMap,
    Query(p): Query<Params>,
) -> Result<Response, ApiError> {
    let scene = v.authorised_scene(&headers, &p)?;
    blocking(move || {
        let camera = camera(&scene, &p, v.limits.max_render_pixels)?;
        let (scores, _) = v.scores(&scene, &p)?;
        let layers = VoxelLayers {
            scores: Some(&scores),
            ..Default::default()
        };
        let view = scene
            .renderer()
            .render(&camera, &layers)
            .map_err(|e| bad(e.to_string()))?;
        let pixel_scores = view.scores.unwrap_or_default();
        let colour = view.colour.as_flattened();
        let (w, h) = (camera.width(), camera.height());
        let (total, rgb) = lesv_render::heatmap(
            w,
            h,
            colour,
            &pixel_scores,
            lesv_render::score_range(&pixel_scores),
        );
        let png = lesv_scene::rgb_png_bytes(total, h, &rgb).ok_or_else(|| {
            ApiError(
                StatusCode::INTERNAL_SERVER_ERROR,
                "PNG encoding failed".into(),
            )
        })?;
        Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
    })
    .await
}

fn page(body: &'static str, kind: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, kind),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// Serves the viewer on `addr` until `shutdown` resolves; returns the bound address.
pub async fn serve(
    addr: SocketAddr,
    viewer: Viewer,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<SocketAddr> {
    use axum::routing::get;
    let app = axum::Router::new()
        .route(
            "/",
            get(|| async { page(INDEX, "text/html; charset=utf-8") }),
        )
        .route(
            "/viewer.js",
            get(|| async { page(SCRIPT, "text/javascript; charset=utf-8") }),
        )
        .route("/api/scenes", get(scenes))
        .route("/api/voxels", get(voxels))
        .route("/api/scores", get(scores))
        .route("/api/cameras", get(cameras))
        .route("/api/render", get(render))
        .with_state(viewer);
    crate::metrics::spawn_http(addr, app, shutdown, "the viewer").await
}
