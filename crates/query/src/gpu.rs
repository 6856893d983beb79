//! The similarity scan on the GPU: a scene's features uploaded once (packed f16 or int8
//! words, split into segments no larger than one binding), then any number of scans.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use half::f16;

use lesv_gpu::{Gpu, GpuError};
use lesv_volume::{FeatureEncoding, FeatureRows};

/// Query rows one dispatch takes (the shader's `MAX_QUERIES`).
const MAX_QUERIES: usize = 8;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    rows: u32,
    words_per_row: u32,
    queries: u32,
    encoding: u32,
    groups_x: u32,
    dim_padded: u32,
    _pad: [u32; 2],
}

struct Segment {
    rows: usize,
    features: wgpu::Buffer,
    scales: wgpu::Buffer,
}

/// A scene's features resident on the GPU.
pub struct GpuFeatures {
    gpu: Arc<Gpu>,
    pipeline: wgpu::ComputePipeline,
    segments: Vec<Segment>,
    dim: usize,
    encoding: FeatureEncoding,
    words_per_row: usize,
    /// Floats per padded query row: `words_per_row` words of 2 (f16) or 4 (int8) values.
    dim_padded: usize,
    voxels: usize,
    bytes: u64,
}

impl std::fmt::Debug for GpuFeatures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "GpuFeatures({} voxels on {})",
            self.voxels,
            self.gpu.name()
        )
    }
}

impl GpuFeatures {
    /// Uploads `parts` (e.g. every shard's rows, in volume order) as one sequence of voxels.
    pub fn upload(gpu: Arc<Gpu>, parts: &[FeatureRows<'_>]) -> Result<GpuFeatures, GpuError> {
        let limit = gpu.max_binding_bytes();
        Self::upload_split(gpu, parts, limit)
    }

    /// [`upload`](Self::upload) with segments of at most `segment_bytes` per binding.
    pub fn upload_split(
        gpu: Arc<Gpu>,
        parts: &[FeatureRows<'_>],
        segment_bytes: u64,
    ) -> Result<GpuFeatures, GpuError> {
        let segment_bytes = segment_bytes.min(gpu.max_binding_bytes());
        let dim = parts.first().map_or(1, |p| p.dim());
        let encoding = parts.first().map_or(FeatureEncoding::F16, |p| p.encoding());
        if parts
            .iter()
            .any(|p| p.dim() != dim || p.encoding() != encoding)
        {
            return Err(GpuError::Failed("parts differ in width or encoding".into()));
        }
        let per_word = match encoding {
            FeatureEncoding::F16 => 2,
            FeatureEncoding::Int8 => 4,
        };
        let words_per_row = dim.div_ceil(per_word);
        let row_bytes = 4 * words_per_row as u64;
        // A segment's rows, scores and scales must each fit one binding.
        let max_rows = (segment_bytes / row_bytes.max(4 * MAX_QUERIES as u64)) as usize;
        if max_rows == 0 {
            return Err(GpuError::TooLarge(format!(
                "one {dim}-wide feature row exceeds the adapter's binding limit"
            )));
        }
        let voxels: usize = parts.iter().map(|p| p.len()).sum();
        let usage = wgpu::BufferUsages::STORAGE;
        let mut segments = Vec::new();
        let mut words: Vec<u32> = Vec::new();
        let mut scales: Vec<f32> = Vec::new();
        let mut bytes = 0u64;
        let mut flush = |words: &mut Vec<u32>, scales: &mut Vec<f32>| {
            let rows = words.len() / words_per_row;
            if rows == 0 {
                return;
            }
            bytes += (words.len() * 4 + scales.len() * 4) as u64;
            segments.push(Segment {
                rows,
                features: gpu.buffer_init("features", bytemuck::cast_slice(words), usage),
                scales: gpu.buffer_init("scales", bytemuck::cast_slice(scales), usage),
            });
            words.clear();
            scales.clear();
        };
        for part in parts {
            for v in 0..part.len() {
                pack_row(part, v, words_per_row, &mut words, &mut scales);
                if words.len() / words_per_row == max_rows {
                    flush(&mut words, &mut scales);
                }
            }
        }
        flush(&mut words, &mut scales);
        Ok(GpuFeatures {
            pipeline: gpu.pipeline("scan", include_str!("../../../shaders/scan.wgsl")),
            gpu,
            segments,
            dim,
            encoding,
            words_per_row,
            dim_padded: words_per_row * per_word,
            voxels,
            bytes,
        })
    }

    /// Bindings the features are split into.
    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }

    pub fn voxel_count(&self) -> usize {
        self.voxels
    }

    /// GPU memory the features take.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Dot products of `queries` with every voxel: `queries.len()` per voxel,
    /// voxel-major, as [`crate::cosines`] returns them.
    pub fn dots(&self, queries: &[Vec<f32>]) -> Result<Vec<f32>, GpuError> {
        let q = queries.len();
        let mut out = vec![0f32; self.voxels * q];
        for (group_start, group) in (0..q)
            .step_by(MAX_QUERIES)
            .map(|s| (s, &queries[s..(s + MAX_QUERIES).min(q)]))
        {
            let scores = self.dispatch(group)?;
            let g = group.len();
            for (v, row) in scores.chunks_exact(g).enumerate() {
                out[v * q + group_start..v * q + group_start + g].copy_from_slice(row);
            }
        }
        Ok(out)
    }

    fn dispatch(&self, queries: &[Vec<f32>]) -> Result<Vec<f32>, GpuError> {
        let gpu = &self.gpu;
        let dim_padded = self.dim_padded;
        let mut flat = vec![0f32; queries.len() * dim_padded];
        for (j, query) in queries.iter().enumerate() {
            flat[j * dim_padded..j * dim_padded + self.dim].copy_from_slice(&query[..self.dim]);
        }
        let query_buffer = gpu.buffer_init(
            "queries",
            bytemuck::cast_slice(&flat),
            wgpu::BufferUsages::STORAGE,
        );
        let mut encoder = gpu.encoder("scan");
        let mut outputs = Vec::with_capacity(self.segments.len());
        let mut keep = Vec::new();
        for segment in &self.segments {
            let (x, y) = gpu.grid(segment.rows as u32);
            let params = Params {
                rows: segment.rows as u32,
                words_per_row: self.words_per_row as u32,
                queries: queries.len() as u32,
                encoding: (self.encoding == FeatureEncoding::Int8) as u32,
                groups_x: x,
                dim_padded: dim_padded as u32,
                _pad: [0; 2],
            };
            let uniform = gpu.uniform("scan params", &params);
            let size = (segment.rows * queries.len() * 4) as u64;
            let out = gpu.buffer(
                "scores",
                size,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            );
            gpu.dispatch(
                &mut encoder,
                "scan",
                &self.pipeline,
                &[
                    &uniform,
                    &segment.features,
                    &segment.scales,
                    &query_buffer,
                    &out,
                ],
                (x, y),
            );
            outputs.push((out, size));
            keep.push(uniform);
        }
        let sources: Vec<(&wgpu::Buffer, u64)> = outputs.iter().map(|(b, s)| (b, *s)).collect();
        let bytes = gpu.read_back(encoder, &sources)?;
        let mut scores = Vec::with_capacity(self.voxels * queries.len());
        for chunk in bytes {
            scores.extend_from_slice(&bytemuck::pod_collect_to_vec::<u8, f32>(&chunk));
        }
        Ok(scores)
    }
}

/// Appends row `v` of `rows` as `words_per_row` packed words (zero padded), and its scale.
fn pack_row(
    rows: &FeatureRows<'_>,
    v: usize,
    words_per_row: usize,
    words: &mut Vec<u32>,
    scales: &mut Vec<f32>,
) {
    match *rows {
        FeatureRows::F16 { dim, values } => {
            let row = &values[v * dim..(v + 1) * dim];
            for w in 0..words_per_row {
                let lo = row.get(2 * w).map_or(0, |h: &f16| h.to_bits()) as u32;
                let hi = row.get(2 * w + 1).map_or(0, |h: &f16| h.to_bits()) as u32;
                words.push(lo | hi << 16);
            }
            scales.push(1.0);
        }
        FeatureRows::Int8 {
            dim,
            codes,
            scales: s,
        } => {
            let row = &codes[v * dim..(v + 1) * dim];
            for w in 0..words_per_row {
                let mut word = 0u32;
                for b in 0..4 {
                    word |= (row.get(4 * w + b).copied().unwrap_or(0) as u8 as u32) << (8 * b);
                }
                words.push(word);
            }
            scales.push(s[v]);
        }
    }
}

#[cfg(test)]
#[path = "gpu_tests.rs"]
mod tests;
