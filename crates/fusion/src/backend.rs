//! The fusion step's backends: where a batch of voxels accumulates its frames' samples.
//! [`CpuFusion`] (rayon over voxels) and [`GpuFusion`](crate::gpu::GpuFusion) (wgpu) are
//! siblings behind [`FusionBackend`]; [`backend`] picks one per run from the
//! [`ComputeDevice`], and nothing else in the crate knows which it got. A new backend is
//! a new implementation of the two traits here, added to [`backend`].

use std::sync::atomic::{AtomicU64, Ordering};

use glam::DVec3;
use lesv_gpu::ComputeDevice;
use lesv_scene::{Frame, raster_cell};
use rayon::prelude::*;

use crate::gpu::GpuFusion;
use crate::{FrameData, FusionError, taps};

/// Weighted sums for one batch: `feature` is `sum w f` (n x D), `colour` `sum w rgb`
/// (n x 3), `weight` `sum w`.
pub struct BatchSums {
    pub feature: Vec<f32>,
    pub colour: Vec<f32>,
    pub weight: Vec<f32>,
}

/// How a sample is weighted, the same on every backend:
/// `w = exp(-(z - s D)^2 / (2 beta^2))` (1 without `depth_weight`) times the confidence,
/// with `s` the view's `depth_scale`; with `edge_aware_taps` the feature taps are
/// weighted by their cells' depth agreement ([`crate::taps`]).
#[derive(Clone, Copy, Debug)]
pub struct Weighting {
    pub depth_weight: bool,
    pub inv_two_beta_sq: f64,
    /// The view's fitted depth scale (1: its depth as read).
    pub depth_scale: f32,
    pub edge_aware_taps: bool,
}

/// One view's confidence (one byte per depth pixel, 255 = 1) over the window of its
/// depth raster that a tile's voxels project into; pixels outside the window weigh 0.
#[derive(Clone, Copy, Debug)]
pub struct Confidence<'a> {
    pub map: &'a [u8],
    pub window: lesv_geometry::Window,
}

impl Confidence<'_> {
    /// The confidence (0..1) of depth-raster pixel `(x, y)`.
    #[inline]
    pub fn at(&self, x: u32, y: u32) -> f32 {
        self.window
            .index(x, y)
            .map_or(0.0, |i| self.map[i] as f32 / 255.0)
    }

    /// The whole raster's map (`raster_width x raster_height`), 0 outside the window.
    pub fn full(&self, raster_width: u32, raster_height: u32) -> Vec<u8> {
        let w = self.window;
        if (w.x0, w.y0, w.width, w.height) == (0, 0, raster_width, raster_height) {
            return self.map.to_vec();
        }
        let mut out = vec![0u8; raster_width as usize * raster_height as usize];
        for (row, values) in self.map.chunks_exact(w.width.max(1) as usize).enumerate() {
            let at = (w.y0 as usize + row) * raster_width as usize + w.x0 as usize;
            out[at..at + values.len()].copy_from_slice(values);
        }
        out
    }
}

/// Where the fusion step runs.
pub trait FusionBackend: Sync {
    /// "cpu" or the GPU's name, for the report and the manifest's provenance.
    fn name(&self) -> String;
    /// Starts a batch of voxels at `centres` with zeroed sums of `dim` features.
    fn begin<'a>(
        &'a self,
        centres: &'a [DVec3],
        dim: usize,
    ) -> Result<Box<dyn FusionBatch + 'a>, FusionError>;
}

/// One frame's share of a batch, as [`FusionBatch::add_frames`] takes it.
#[derive(Clone, Copy)]
pub struct FrameInput<'a> {
    pub frame: &'a Frame,
    pub data: &'a FrameData,
    /// Multiplies each sample's weight when given.
    pub confidence: Option<Confidence<'a>>,
    pub weighting: Weighting,
}

/// One batch on a backend: frames are added in order, then the sums come back once.
pub trait FusionBatch {
    /// Adds the samples of `frames` to every voxel of the batch. Each voxel takes its
    /// samples in frame order whatever the grouping, so the sums do not depend on how
    /// the caller groups frames into calls.
    fn add_frames(&mut self, frames: &[FrameInput<'_>]) -> Result<(), FusionError>;
    /// The sums, and how many (voxel, view) samples contributed.
    fn finish(self: Box<Self>) -> Result<(BatchSums, u64), FusionError>;
}

/// The backend for `device`, chosen once per fusion run.
pub fn backend(device: ComputeDevice) -> Result<Box<dyn FusionBackend>, FusionError> {
    Ok(match device.resolve()? {
        Some(gpu) => Box::new(GpuFusion::new(gpu)),
        None => Box::new(CpuFusion),
    })
}

/// The fusion step on the CPU: voxels in parallel tasks, each frame's samples in turn.
pub struct CpuFusion;

impl FusionBackend for CpuFusion {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn begin<'a>(
        &'a self,
        centres: &'a [DVec3],
        dim: usize,
    ) -> Result<Box<dyn FusionBatch + 'a>, FusionError> {
        let n = centres.len();
        Ok(Box::new(CpuBatch {
            centres,
            chunk_bounds: run_bounds(centres, VOXELS_PER_TASK),
            run_bounds: run_bounds(centres, VOXELS_PER_RUN),
            dim,
            sums: BatchSums {
                feature: zeroed_written(n * dim),
                colour: vec![0.0; n * 3],
                weight: vec![0.0; n],
            },
            samples: AtomicU64::new(0),
        }))
    }
}

/// `len` zeros, written rather than mapped: a zeroed allocation this large comes from
/// fresh pages the kernel maps on first touch, and the fusion step's first touch of
/// each is a read then a write (two faults a page, the second a copy-on-write that
/// shoots down the other cores' TLB entries). Writing them here, on every thread,
/// takes one fault a page, outside the sampling loop.
fn zeroed_written(len: usize) -> Vec<f32> {
    let mut values: Vec<f32> = Vec::with_capacity(len);
    values
        .spare_capacity_mut()
        .par_chunks_mut(1 << 16)
        .for_each(|chunk| {
            chunk.iter_mut().for_each(|v| {
                v.write(0.0);
            })
        });
    // SAFETY: every element up to `len` was written just above.
    unsafe { values.set_len(len) };
    values
}

/// The bounds of each run of `run` centres, grown by a micrometre: a box a frame cannot
/// see ([`Frame::may_see_box`]) holds no centre the frame's projection takes, with room
/// to spare for rounding (a centre on the box's face would otherwise project exactly as
/// the corner that decided).
fn run_bounds(centres: &[DVec3], run: usize) -> Vec<(DVec3, DVec3)> {
    const GROWTH: f64 = 1e-6;
    centres
        .par_chunks(run)
        .map(|chunk| {
            let (lo, hi) = chunk.iter().fold(
                (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
                |(lo, hi), &c| (lo.min(c), hi.max(c)),
            );
            (lo - GROWTH, hi + GROWTH)
        })
        .collect()
}

struct CpuBatch<'a> {
    centres: &'a [DVec3],
    /// Bounds of each task's centres: a task the frame cannot see skips it whole (the
    /// centres are Morton-ordered, so a task's and a run's are spatially compact).
    chunk_bounds: Vec<(DVec3, DVec3)>,
    /// Bounds of each run of [`VOXELS_PER_RUN`] centres, tested the same way within a
    /// task.
    run_bounds: Vec<(DVec3, DVec3)>,
    dim: usize,
    sums: BatchSums,
    samples: AtomicU64,
}

impl FusionBatch for CpuBatch<'_> {
    fn add_frames(&mut self, frames: &[FrameInput<'_>]) -> Result<(), FusionError> {
        fuse_frames(
            frames,
            self.centres,
            &self.chunk_bounds,
            &self.run_bounds,
            &mut self.sums,
            self.dim,
            &self.samples,
        );
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(BatchSums, u64), FusionError> {
        Ok((self.sums, self.samples.into_inner()))
    }
}

/// Voxels handed to one rayon task: small enough to balance, large enough to amortise.
const VOXELS_PER_TASK: usize = 2048;

/// Voxels whose box is tested against each frame of a task before any of them is
/// projected. Most (voxel, frame) pairs a task's frames offer lie outside the frame (on
/// the 48-view room, 2.7 M of 3.8 M projections before runs were tested), and a run's
/// test costs eight projections where its voxels' would cost 64.
const VOXELS_PER_RUN: usize = 64;

/// Adds a group of frames' samples to every voxel of a batch on the CPU. Voxel by
/// voxel, each voxel taking every frame of the group in turn: its row of sums stays
/// in cache across the group's frames instead of coming back from memory once per
/// frame (at D = 256 a sample moves 2 KiB of sums).
fn fuse_frames(
    frames: &[FrameInput<'_>],
    centres: &[DVec3],
    chunk_bounds: &[(DVec3, DVec3)],
    run_bounds: &[(DVec3, DVec3)],
    sums: &mut BatchSums,
    dim: usize,
    samples: &AtomicU64,
) {
    const RUNS_PER_TASK: usize = VOXELS_PER_TASK / VOXELS_PER_RUN;
    sums.feature
        .par_chunks_mut(VOXELS_PER_TASK * dim)
        .zip(sums.colour.par_chunks_mut(VOXELS_PER_TASK * 3))
        .zip(sums.weight.par_chunks_mut(VOXELS_PER_TASK))
        .zip(centres.par_chunks(VOXELS_PER_TASK))
        .zip(
            chunk_bounds
                .par_iter()
                .zip(run_bounds.par_chunks(RUNS_PER_TASK)),
        )
        .for_each(
            |((((feature, colour), weight), centres), (&(lo, hi), runs))| {
                // Only the frames that may see this task's voxels, then each run's.
                let seeing: Vec<&FrameInput<'_>> = frames
                    .iter()
                    .filter(|f| f.frame.may_see_box(lo, hi))
                    .collect();
                if seeing.is_empty() {
                    return;
                }
                let mut run_seeing: Vec<&FrameInput<'_>> = Vec::with_capacity(seeing.len());
                let mut taken = 0u64;
                for (r, &(lo, hi)) in runs.iter().enumerate() {
                    run_seeing.clear();
                    run_seeing.extend(seeing.iter().filter(|f| f.frame.may_see_box(lo, hi)));
                    if run_seeing.is_empty() {
                        continue;
                    }
                    let first = r * VOXELS_PER_RUN;
                    let last = (first + VOXELS_PER_RUN).min(centres.len());
                    for v in first..last {
                        let sums = VoxelSums {
                            feature: &mut feature[v * dim..(v + 1) * dim],
                            colour: &mut colour[v * 3..(v + 1) * 3],
                            weight: &mut weight[v],
                        };
                        taken += sample_voxel(&run_seeing, centres[v], sums);
                    }
                }
                samples.fetch_add(taken, Ordering::Relaxed);
            },
        );
}

/// One voxel's running sums.
struct VoxelSums<'a> {
    feature: &'a mut [f32],
    colour: &'a mut [f32],
    weight: &'a mut f32,
}

/// Adds one voxel's sample from each of `frames`, in order; returns how many it took.
#[inline]
fn sample_voxel(frames: &[&FrameInput<'_>], centre: DVec3, sums: VoxelSums<'_>) -> u64 {
    let mut taken = 0;
    for f in frames {
        let (frame, data) = (f.frame, f.data);
        let Weighting {
            depth_weight,
            inv_two_beta_sq,
            depth_scale,
            edge_aware_taps,
        } = f.weighting;
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let (dw, dh) = (data.depth.width, data.depth.height);
        let Some((u, px_v, z)) = frame.project(centre) else {
            continue;
        };
        if !(u >= 0.0 && px_v >= 0.0 && u < w as f64 && px_v < h as f64) {
            continue;
        }
        let Some((x, y)) = raster_cell(u, px_v, w, h, dw, dh) else {
            continue;
        };
        let pixel = y as usize * dw as usize + x as usize;
        let surface = (data.depth.data[pixel] * depth_scale) as f64;
        if !surface.is_finite() {
            continue;
        }
        let mut ws = if depth_weight {
            let exponent = (z - surface).powi(2) * inv_two_beta_sq;
            // exp(-18.5) < 1e-8: such a sample would be dropped below anyway, so the
            // exponential is not taken for the many voxels a view sees occluded.
            if exponent > 18.5 {
                continue;
            }
            (-exponent).exp() as f32
        } else {
            1.0
        };
        if let Some(conf) = f.confidence {
            ws *= conf.at(x, y);
        }
        if ws < 1e-8 {
            continue;
        }
        let edge =
            edge_aware_taps.then_some((&data.cells, z as f32, depth_scale, inv_two_beta_sq as f32));
        let taps = taps::taps(&data.features, u, px_v, w, h, edge);
        taps::add_taps(&data.features, taps, ws, sums.feature);
        // A colour raster the depth's size has the depth's pixel (the same arithmetic).
        let rgb = if (data.rgb.width, data.rgb.height) == (dw, dh) {
            data.rgb.data.get(pixel).copied()
        } else {
            data.rgb.at_image_pixel(u, px_v, w, h)
        };
        if let Some(rgb) = rgb {
            for (sum, &c) in sums.colour.iter_mut().zip(&rgb) {
                *sum += ws * c as f32;
            }
        }
        *sums.weight += ws;
        taken += 1;
    }
    taken
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_windowed_confidence_reads_as_its_whole_raster_with_zeros_around() {
        let window = lesv_geometry::Window {
            x0: 2,
            y0: 1,
            width: 3,
            height: 2,
        };
        let map: Vec<u8> = vec![10, 20, 30, 40, 50, 255];
        let c = Confidence { map: &map, window };
        let full = c.full(6, 4);
        assert_eq!(
            full,
            vec![
                0, 0, 0, 0, 0, 0, //
                0, 0, 10, 20, 30, 0, //
                0, 0, 40, 50, 255, 0, //
                0, 0, 0, 0, 0, 0,
            ]
        );
        for (pixel, &v) in full.iter().enumerate() {
            let (x, y) = (pixel as u32 % 6, pixel as u32 / 6);
            assert_eq!(c.at(x, y), v as f32 / 255.0, "pixel {pixel}");
        }
        let whole = Confidence {
            map: &full,
            window: lesv_geometry::Window::full(6, 4),
        };
        assert_eq!(whole.full(6, 4), full);
    }
}
