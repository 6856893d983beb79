//! Answering questions about a fused volume: today, point transfer (labels or features
//! for arbitrary 3D points from their K nearest voxels).
//!
//! Depends on `volume` only. Knows nothing of gRPC: `api` translates requests into these
//! calls and errors into status codes.

mod transfer;

pub use transfer::{LabelMatrix, SceneIndex, TransferParams, TransferResult};

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    /// The request is malformed (bad shape, NaN, wrong width): the caller must fix it.
    #[error("{0}")]
    InvalidArgument(String),
}
