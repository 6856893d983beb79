//! Answering questions about a fused volume: similarity scans and masks (one query against
//! every voxel) and point transfer (labels or features for arbitrary 3D points from their
//! K nearest voxels). Text queries are turned into embeddings by the `text` tower here,
//! after the embedding-space guard.
//!
//! Scans run on a [`ScanBackend`] chosen once per loaded scene: [`CpuScan`] (SIMD) or
//! [`gpu::GpuFeatures`] (wgpu).
//!
//! Depends on `lesv-volume`, `lesv-models` (the text tower) and `lesv-gpu`. Knows nothing
//! of gRPC: `lesv-service`'s `api` translates requests into these calls and errors into
//! status codes.

mod backend;
mod budget;
mod embed;
pub mod gpu;
pub mod kernel;
mod pool;
mod similarity;
mod transfer;

pub use backend::{CpuScan, ScanBackend, ScanSource};
pub use budget::{Budget, CancelOnDrop};
pub use embed::{QueryInput, label_matrix, query_embedding, relevancy_negatives, text_embeddings};
pub use similarity::{
    DEFAULT_NEGATIVES, MAX_TOP_K, MaskStats, RELEVANCY_TEMPERATURE, Ranked, ScoreMode, Selection,
    cosines, cosines_in, default_mask_threshold, mask_stats, scores, scores_in, search, search_in,
    select, unit_query, voxel_rows,
};
pub use transfer::{LabelMatrix, SceneIndex, TransferParams, TransferResult};

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    /// The request is malformed (bad shape, NaN, wrong width): the caller must fix it.
    #[error("{0}")]
    InvalidArgument(String),
    /// The request is well-formed but this server or scene cannot answer it as asked
    /// (no text tower, or the scene's features are in another embedding space).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The caller went away or cancelled.
    #[error("the request was cancelled")]
    Cancelled,
    /// The request's deadline passed before the answer was ready.
    #[error("the request's deadline passed before the scan finished")]
    DeadlineExceeded,
    /// A fault on our side (e.g. the text tower failed at run time).
    #[error("{0}")]
    Internal(String),
    /// The scene's data cannot be what was published (e.g. cosines outside [-1, 1]: a
    /// shard changed on disk after it was verified).
    #[error("{0}")]
    DataLoss(String),
}
