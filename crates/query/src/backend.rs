//! Where a scene's scans run: [`CpuScan`] (SIMD kernels over the memory-mapped rows) or
//! [`GpuFeatures`] (a copy of the rows on a wgpu device), siblings behind
//! [`ScanBackend`]. The catalog chooses one per loaded scene
//! ([`SceneIndex::set_scan_backend`](crate::SceneIndex::set_scan_backend)); the scans in
//! `similarity` only call the trait. A new backend is a new implementation of it.

use rayon::prelude::*;

use crate::gpu::GpuFeatures;
use crate::kernel::{self, Isa};
use crate::{Budget, QueryError};
use lesv_volume::FeatureRows;

/// A scan's engine.
pub trait ScanBackend: Send + Sync {
    /// "cpu" or the GPU's name.
    fn name(&self) -> String;
    /// Every voxel's dot product with each of `queries` (unit rows): `queries.len()`
    /// values a voxel, voxel-major, in volume order. `rows` are the scene's rows (a
    /// device backend was made from them and reads its own copy).
    fn cosines(
        &self,
        rows: &[FeatureRows],
        queries: &[Vec<f32>],
        budget: &Budget,
    ) -> Result<Vec<f32>, QueryError>;
    /// True when the backend answers whole scans at once (a device): selections then take
    /// their scores from one [`ScanBackend::cosines`] call, where the CPU streams the rows
    /// chunk by chunk and never holds every score.
    fn answers_whole_scans(&self) -> bool;
}

/// Scans on the CPU with the best SIMD kernel this CPU has, in parallel chunks, checking
/// the budget between chunks.
pub struct CpuScan;

impl ScanBackend for CpuScan {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn cosines(
        &self,
        rows: &[FeatureRows],
        queries: &[Vec<f32>],
        budget: &Budget,
    ) -> Result<Vec<f32>, QueryError> {
        let isa = Isa::detect();
        let q = queries.len();
        let flat = flatten(queries);
        let voxels: usize = rows.iter().map(|p| p.len()).sum();
        let mut scores = vec![0f32; voxels * q];
        let chunks = chunks(rows);
        with_outputs(&chunks, &mut scores, q)
            .into_par_iter()
            .try_for_each(|(chunk, out)| {
                budget.check()?;
                kernel::dot_rows(isa, chunk.rows, &flat, out);
                Ok(())
            })?;
        Ok(scores)
    }

    fn answers_whole_scans(&self) -> bool {
        false
    }
}

impl ScanBackend for GpuFeatures {
    fn name(&self) -> String {
        self.gpu().name()
    }

    fn cosines(
        &self,
        _rows: &[FeatureRows],
        queries: &[Vec<f32>],
        budget: &Budget,
    ) -> Result<Vec<f32>, QueryError> {
        budget.check()?;
        self.dots(queries)
            .map_err(|e| QueryError::Internal(format!("the GPU scan failed: {e}")))
    }

    fn answers_whole_scans(&self) -> bool {
        true
    }
}

/// Feature bytes one parallel work item reads: big enough to amortise scheduling, small
/// enough that its scores stay in L2 and that both cores get an even share.
const CHUNK_BYTES: usize = 1 << 20;

/// A run of voxels inside one shard (the unit of parallel work and of budget checks).
pub(crate) struct Chunk<'a> {
    /// Global index of the first voxel.
    pub first: usize,
    pub rows: FeatureRows<'a>,
}

/// What a scan reads: every shard's feature rows in volume order, and the backend that
/// scans them (a device backend holds its own copy of the same rows). The benchmark
/// builds these over in-memory rows.
#[derive(Clone, Copy)]
pub struct ScanSource<'a> {
    pub parts: &'a [FeatureRows<'a>],
    pub backend: &'a dyn ScanBackend,
}

impl ScanSource<'_> {
    pub(crate) fn voxel_count(&self) -> usize {
        self.parts.iter().map(|p| p.len()).sum()
    }
}

pub(crate) fn chunks<'a>(parts: &[FeatureRows<'a>]) -> Vec<Chunk<'a>> {
    let mut out = Vec::new();
    let mut first = 0;
    for &rows in parts {
        let per_chunk = (CHUNK_BYTES / rows.encoding().bytes_per_voxel(rows.dim())).max(64);
        let mut start = 0;
        while start < rows.len() {
            let count = per_chunk.min(rows.len() - start);
            out.push(Chunk {
                first: first + start,
                rows: rows.slice(start, count),
            });
            start += count;
        }
        first += rows.len();
    }
    out
}

/// Each chunk paired with its part of `out` (`per_row` values a row), for parallel work.
pub(crate) fn with_outputs<'c, 'o, 'r>(
    chunks: &'c [Chunk<'r>],
    out: &'o mut [f32],
    per_row: usize,
) -> Vec<(&'c Chunk<'r>, &'o mut [f32])> {
    let mut rest = out;
    let mut work = Vec::with_capacity(chunks.len());
    for chunk in chunks {
        let (part, tail) = rest.split_at_mut(chunk.rows.len() * per_row);
        work.push((chunk, part));
        rest = tail;
    }
    work
}

/// `queries` (unit rows, `q` of them) back to back, the layout the kernels take.
pub(crate) fn flatten(queries: &[Vec<f32>]) -> Vec<f32> {
    queries.iter().flatten().copied().collect()
}
