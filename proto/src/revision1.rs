//! The bulk messages as wire revision 1 declared them: the same field numbers, every
//! array a little-endian `bytes` field. Kept for the compatibility test
//! (`tests/revision1.rs`) and the wire benchmark (`benches/wire.rs`), which show what
//! revision 2's numeric fields cost against them; no server or client uses these.

#[derive(Clone, PartialEq, prost::Message)]
pub struct SimilarityResponse {
    #[prost(uint32, tag = "1")]
    pub chunk_index: u32,
    #[prost(uint64, tag = "2")]
    pub voxel_offset: u64,
    #[prost(uint32, tag = "3")]
    pub voxel_count: u32,
    #[prost(uint64, tag = "4")]
    pub total_voxels: u64,
    #[prost(uint64, tag = "5")]
    pub scene_voxels: u64,
    #[prost(bytes = "vec", tag = "6")]
    pub voxel_ids: Vec<u8>,
    #[prost(bytes = "vec", tag = "7")]
    pub centres: Vec<u8>,
    #[prost(bytes = "vec", tag = "8")]
    pub sizes: Vec<u8>,
    #[prost(bytes = "vec", tag = "9")]
    pub scores: Vec<u8>,
    #[prost(int32, tag = "10")]
    pub mode: i32,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct LabelEmbeddings {
    #[prost(bytes = "vec", tag = "1")]
    pub data: Vec<u8>,
    #[prost(uint32, tag = "2")]
    pub count: u32,
    #[prost(uint32, tag = "3")]
    pub dim: u32,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct TransferPointsRequest {
    #[prost(string, tag = "1")]
    pub scene: String,
    #[prost(message, optional, tag = "2")]
    pub labels: Option<LabelEmbeddings>,
    #[prost(bytes = "vec", tag = "3")]
    pub points: Vec<u8>,
    #[prost(bool, tag = "4")]
    pub return_features: bool,
    #[prost(uint32, tag = "5")]
    pub k: u32,
    #[prost(float, tag = "6")]
    pub sigma: f32,
    #[prost(float, tag = "7")]
    pub max_distance: f32,
    #[prost(string, repeated, tag = "8")]
    pub label_texts: Vec<String>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct TransferPointsResponse {
    #[prost(uint64, tag = "1")]
    pub chunk_index: u64,
    #[prost(uint64, tag = "2")]
    pub point_offset: u64,
    #[prost(uint32, tag = "3")]
    pub point_count: u32,
    #[prost(bytes = "vec", tag = "4")]
    pub labels: Vec<u8>,
    #[prost(bytes = "vec", tag = "5")]
    pub scores: Vec<u8>,
    #[prost(bytes = "vec", tag = "6")]
    pub features: Vec<u8>,
}

/// Little-endian bytes of fixed-width values, as revision 1 packed them.
pub fn le_bytes<T: Copy, const N: usize>(values: &[T], to_le: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    values.iter().flat_map(|&v| to_le(v)).collect()
}
