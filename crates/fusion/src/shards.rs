//! Fused sums turned into the volume's columns: unit f16 features, mean colour, the
//! blended TSDF at each centre, the weight; voxels no view weighted are dropped. Shards
//! are written once half a tile's worth has gathered.

use half::f16;
use half::slice::HalfFloatSliceExt;
use lesv_geometry as geometry;
use lesv_volume::{
    FeatureRows, Manifest, RadianceRows, RadianceSampler, RootCube, ShardColumns, VolumeWriter,
    VoxelKey,
};

use rayon::prelude::*;

use crate::FusionError;
use crate::accumulate::sub_batch_voxels;
use crate::backend::BatchSums;

#[derive(Default)]
struct FusedColumns {
    keys: Vec<u64>,
    geometry: Vec<f32>,
    colour: Vec<[u8; 4]>,
    feature: Vec<f16>,
    weight: Vec<f32>,
    /// The radiance columns, when the volume has them.
    density: Vec<[f32; 8]>,
    sh: Vec<f16>,
}

impl FusedColumns {
    fn reserve(&mut self, voxels: usize, dim: usize) {
        self.keys.reserve_exact(voxels);
        self.geometry.reserve_exact(voxels);
        self.colour.reserve_exact(voxels);
        self.feature.reserve_exact(voxels * dim);
        self.weight.reserve_exact(voxels);
    }

    /// Empties the columns but keeps their memory: the next shard's rows go into pages
    /// already mapped. Fresh ones cost a page clearing each, and on room-200 (D = 256)
    /// filling each new shard's f16 rows took 60-69 ms of a tile's serial hand-over for
    /// that alone.
    fn clear(&mut self) {
        self.keys.clear();
        self.geometry.clear();
        self.colour.clear();
        self.feature.clear();
        self.weight.clear();
        self.density.clear();
        self.sh.clear();
    }

    /// Writes the gathered voxels as one shard (none when empty) and starts again;
    /// returns how many it wrote.
    fn write(
        &mut self,
        writer: &mut VolumeWriter,
        dim: usize,
        coefficients: Option<usize>,
    ) -> Result<u64, FusionError> {
        if self.keys.is_empty() {
            return Ok(0);
        }
        let count = self.keys.len() as u64;
        writer.write_shard(&ShardColumns {
            radiance: coefficients.map(|coefficients| RadianceRows {
                coefficients,
                density: &self.density,
                sh: &self.sh,
            }),
            keys: &self.keys,
            geometry: &self.geometry,
            colour: &self.colour,
            feature: FeatureRows::F16 {
                dim,
                values: &self.feature,
            },
            weight: &self.weight,
        })?;
        self.clear();
        Ok(count)
    }
}

/// Gathers fused voxels into shards of a volume being written.
pub(crate) struct ShardGatherer<'a> {
    writer: VolumeWriter,
    /// Fills the radiance columns, when the volume has them.
    radiance: Option<&'a dyn RadianceSampler>,
    pending: FusedColumns,
    dim: usize,
    /// `FusionOptions::batch_voxels`.
    batch: usize,
    /// Voxels allocated in the whole scene (the most a shard could ever hold).
    total_voxels: usize,
    pub written: u64,
    pub unobserved: u64,
}

impl<'a> ShardGatherer<'a> {
    pub fn new(
        writer: VolumeWriter,
        radiance: Option<&'a dyn RadianceSampler>,
        dim: usize,
        batch: usize,
        total_voxels: usize,
    ) -> Self {
        ShardGatherer {
            writer,
            radiance,
            pending: FusedColumns::default(),
            dim,
            batch,
            total_voxels,
            written: 0,
            unobserved: 0,
        }
    }

    /// Before a tile: voxels gathered from earlier tiles are written now, unless few, so
    /// that they are not held through this tile's geometry (the peak of a tile's memory;
    /// the columns' emptied memory is, see `FusedColumns::clear`).
    pub fn write_before_tile(&mut self) -> Result<(), FusionError> {
        if self.pending.keys.len() >= self.batch.div_ceil(8) {
            let coefficients = self.coefficients();
            self.written += self
                .pending
                .write(&mut self.writer, self.dim, coefficients)?;
        }
        Ok(())
    }

    /// One sub-batch's sums for `sub_keys`, sampling `field` (the tile's blended TSDF)
    /// at each voxel centre when there is one.
    pub fn add(
        &mut self,
        sub_keys: &[u64],
        fused: BatchSums,
        field: Option<&geometry::Field>,
        root: &RootCube,
    ) -> Result<(), FusionError> {
        let dim = self.dim;
        if self.pending.keys.is_empty() {
            // The most it holds before a write: no growth by doubling and copying.
            let most = self.batch.div_ceil(2).saturating_add(sub_batch_voxels(dim));
            self.pending.reserve(most.min(self.total_voxels), dim);
        }
        // Which voxels stay (some view weighted them), with their feature sums' norms;
        // their columns are then filled in place, the costly ones in parallel.
        let norms: Vec<f32> = (0..sub_keys.len())
            .into_par_iter()
            .map(|v| {
                let feature = &fused.feature[v * dim..(v + 1) * dim];
                let norm = feature.iter().map(|x| x * x).sum::<f32>().sqrt();
                let observed = fused.weight[v] > 1e-6 && norm > 1e-12;
                if observed { norm } else { 0.0 }
            })
            .collect();
        let kept: Vec<usize> = (0..sub_keys.len()).filter(|&v| norms[v] > 0.0).collect();
        self.unobserved += (sub_keys.len() - kept.len()) as u64;
        let pending = &mut self.pending;
        let at = pending.keys.len();
        pending.keys.extend(kept.iter().map(|&v| sub_keys[v]));
        pending.weight.extend(kept.iter().map(|&v| fused.weight[v]));
        pending.colour.extend(kept.iter().map(|&v| {
            let (c, weight) = (&fused.colour[v * 3..v * 3 + 3], fused.weight[v]);
            let channel = |x: f32| (x / weight).round().clamp(0.0, 255.0) as u8;
            [channel(c[0]), channel(c[1]), channel(c[2]), 255]
        }));
        let voxel = |k: u64| VoxelKey::decode(k).expect("keys made here");
        pending.geometry.resize(at + kept.len(), f32::NAN);
        if let Some(field) = field {
            pending.geometry[at..]
                .par_iter_mut()
                .zip(&pending.keys[at..])
                .for_each_init(
                    || field.reader(),
                    |field, (g, &k)| *g = field.sample(root.origin, root.centre(voxel(k))),
                );
        }
        // The rows are written straight into the column's spare room, on every thread:
        // zeroing it first (a resize) was a serial pass over fresh pages that took
        // longer than the conversion.
        pending.feature.reserve(kept.len() * dim); // reserved above: no-op as a rule
        let rows = pending.feature.spare_capacity_mut();
        rows[..kept.len() * dim]
            .par_chunks_mut(dim)
            .zip(&kept)
            .for_each_init(
                || (Vec::new(), vec![f16::ZERO; dim]),
                |(unit, half), (row, &v)| {
                    // One slice conversion a row: half's SIMD path (F16C), not a feature
                    // test per value.
                    unit.clear();
                    unit.extend(
                        fused.feature[v * dim..(v + 1) * dim]
                            .iter()
                            .map(|x| x / norms[v]),
                    );
                    half.convert_from_f32_slice(unit);
                    for (slot, &x) in row.iter_mut().zip(half.iter()) {
                        slot.write(x);
                    }
                },
            );
        // SAFETY: every value from the old length to the new one was written just above.
        unsafe { pending.feature.set_len((at + kept.len()) * dim) };
        if let Some(radiance) = self.radiance {
            let width = 3 * lesv_volume::sh_coefficients(radiance.sh_degree());
            pending.density.resize(at + kept.len(), [0.0; 8]);
            pending.sh.resize((at + kept.len()) * width, f16::ZERO);
            pending.density[at..]
                .par_iter_mut()
                .zip(pending.sh[at * width..].par_chunks_mut(width))
                .zip(&pending.keys[at..])
                .for_each_init(
                    || vec![0.0; width],
                    |sh, ((density, out), &k)| {
                        sh.fill(0.0);
                        radiance.sample(root, voxel(k), density, sh);
                        out.convert_from_f32_slice(sh);
                    },
                );
        }
        // A shard is written once half a tile's worth has gathered (small tiles share
        // one; a tile never spans more than two).
        if self.pending.keys.len() >= self.batch.div_ceil(2) {
            let coefficients = self.coefficients();
            self.written += self.pending.write(&mut self.writer, dim, coefficients)?;
        }
        Ok(())
    }

    /// Writes what is left as a last shard.
    pub fn write_rest(&mut self) -> Result<(), FusionError> {
        let coefficients = self.coefficients();
        self.written += self
            .pending
            .write(&mut self.writer, self.dim, coefficients)?;
        Ok(())
    }

    fn coefficients(&self) -> Option<usize> {
        self.radiance
            .map(|r| lesv_volume::sh_coefficients(r.sh_degree()))
    }

    /// Publishes the volume.
    pub fn finish(self) -> Result<Manifest, FusionError> {
        Ok(self.writer.finish()?)
    }

    /// The volume being written (for the scene's mesh).
    pub fn writer(&mut self) -> &mut VolumeWriter {
        &mut self.writer
    }
}
