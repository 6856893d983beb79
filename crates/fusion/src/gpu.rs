//! The fusion step on the GPU, the CPU backend's sibling behind
//! [`FusionBackend`](crate::backend::FusionBackend): a batch's voxel centres and sums
//! live on the device while every frame that may see the batch is added in order
//! (`shaders/fuse.wgsl`), then the sums come back once. Batches larger than one binding
//! are split into parts.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use glam::DVec3;

use crate::FrameData;
use crate::FusionError;
use crate::backend::{BatchSums, Confidence, FrameInput, FusionBackend, FusionBatch, Weighting};
use lesv_gpu::{Gpu, GpuError};
use lesv_scene::Frame;

/// The head of every fusion kernel's per-view uniform: the view's pose and its pinhole
/// intrinsics at the raster a kernel samples (the WGSL structs spell the same fields out).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct CameraParams {
    world_to_cam: [[f32; 4]; 4],
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

impl CameraParams {
    /// `frame`'s camera for a raster `sx` and `sy` times the image's size.
    pub(crate) fn new(frame: &Frame, sx: f64, sy: f64) -> CameraParams {
        let k = frame.intrinsics;
        CameraParams {
            world_to_cam: frame.world_to_cam.as_mat4().to_cols_array_2d(),
            fx: (k.fx * sx) as f32,
            fy: (k.fy * sy) as f32,
            cx: (k.cx * sx) as f32,
            cy: (k.cy * sy) as f32,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FrameParams {
    camera: CameraParams,
    image_w: u32,
    image_h: u32,
    depth_w: u32,
    depth_h: u32,
    map_w: u32,
    map_h: u32,
    rgb_w: u32,
    rgb_h: u32,
    dim: u32,
    voxels: u32,
    groups_x: u32,
    depth_weight: u32,
    has_confidence: u32,
    inv_two_beta_sq: f32,
    depth_scale: f32,
    edge_aware_taps: u32,
}

/// A depth map's values for a kernel: shaders may assume no NaN exists, so invalid
/// depth travels as the largest f32.
pub(crate) fn depth_without_nan(depth: &lesv_scene::DepthMap) -> Vec<f32> {
    depth
        .data
        .iter()
        .map(|&d| if d.is_finite() { d } else { f32::MAX })
        .collect()
}

/// The compiled fusion kernel.
pub struct GpuFusion {
    gpu: Arc<Gpu>,
    pipeline: wgpu::ComputePipeline,
}

struct Part {
    voxels: usize,
    centres: wgpu::Buffer,
    feature_sums: wgpu::Buffer,
    colour_weight_sums: wgpu::Buffer,
}

/// One batch's device-side state.
struct GpuBatch {
    parts: Vec<Part>,
    taken: wgpu::Buffer,
    dim: usize,
    voxels: usize,
}

/// What a finished batch sums to, laid out as [`BatchSums`].
struct BatchTotals {
    /// `sum w f`, voxel-major, `dim` per voxel.
    feature: Vec<f32>,
    /// `sum w rgb`, 3 per voxel.
    colour: Vec<f32>,
    /// `sum w`.
    weight: Vec<f32>,
    /// Voxel-view samples taken.
    samples: u64,
}

impl GpuFusion {
    pub fn new(gpu: Arc<Gpu>) -> GpuFusion {
        GpuFusion {
            pipeline: gpu.pipeline("fuse", include_str!("../../../shaders/fuse.wgsl")),
            gpu,
        }
    }

    /// Uploads a batch's voxel centres with zeroed sums.
    fn upload_batch(&self, centres: &[DVec3], dim: usize) -> Result<GpuBatch, GpuError> {
        let gpu = &self.gpu;
        let max_voxels = (gpu.max_binding_bytes() / (4 * dim.max(4)) as u64) as usize;
        if max_voxels == 0 {
            return Err(GpuError::TooLarge(format!(
                "one {dim}-wide feature sum exceeds the adapter's binding limit"
            )));
        }
        let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
        let parts = centres
            .chunks(max_voxels)
            .map(|chunk| {
                let packed: Vec<[f32; 4]> = chunk
                    .iter()
                    .map(|c| [c.x as f32, c.y as f32, c.z as f32, 0.0])
                    .collect();
                Part {
                    voxels: chunk.len(),
                    centres: gpu.buffer_init(
                        "centres",
                        bytemuck::cast_slice(&packed),
                        wgpu::BufferUsages::STORAGE,
                    ),
                    // Buffers are created zeroed (wgpu guarantees it).
                    feature_sums: gpu.buffer(
                        "feature sums",
                        (chunk.len() * dim * 4) as u64,
                        storage,
                    ),
                    colour_weight_sums: gpu.buffer(
                        "colour sums",
                        (chunk.len() * 16) as u64,
                        storage,
                    ),
                }
            })
            .collect();
        Ok(GpuBatch {
            parts,
            taken: gpu.buffer("taken", 4, storage),
            dim,
            voxels: centres.len(),
        })
    }

    /// Adds one frame to every voxel of `batch` (queued; frames run in submission order).
    fn queue_frame(
        &self,
        batch: &GpuBatch,
        frame: &Frame,
        data: &FrameData,
        confidence: Option<Confidence<'_>>,
        Weighting {
            depth_weight,
            inv_two_beta_sq,
            depth_scale,
            edge_aware_taps,
        }: Weighting,
    ) -> Result<(), GpuError> {
        let gpu = &self.gpu;
        let storage = wgpu::BufferUsages::STORAGE;
        let map = &data.features;
        if map.dim != batch.dim {
            return Err(GpuError::Failed(format!(
                "the frame's features are {}-wide, the batch's {}",
                map.dim, batch.dim
            )));
        }
        let map_bytes = (map.data.len() * 2) as u64;
        if map_bytes > gpu.max_binding_bytes() {
            return Err(GpuError::TooLarge(format!(
                "a {} x {} x {} feature map ({map_bytes} bytes) exceeds the adapter's binding limit",
                map.height, map.width, map.dim
            )));
        }
        let depth = depth_without_nan(&data.depth);
        // The kernel reads a whole raster's map: the window goes up inside zeros.
        let confidence: Vec<f32> = confidence
            .map(|c| {
                c.full(data.depth.width, data.depth.height)
                    .iter()
                    .map(|&v| v as f32 / 255.0)
                    .collect()
            })
            .unwrap_or_default();
        let rgb: Vec<u32> = data
            .rgb
            .data
            .iter()
            .map(|p| p[0] as u32 | (p[1] as u32) << 8 | (p[2] as u32) << 16)
            .collect();
        // Cells without depth travel as (largest f32, -largest f32): their gap is 0 in
        // the kernel as in the CPU loop.
        let cells: Vec<[f32; 2]> = data
            .cells
            .ranges
            .iter()
            .map(|r| r.map(|d| d.clamp(-f32::MAX, f32::MAX)))
            .collect();
        let cells = gpu.buffer_init("cell depths", bytemuck::cast_slice(&cells), storage);
        let depth = gpu.buffer_init("depth", bytemuck::cast_slice(&depth), storage);
        let has_confidence = !confidence.is_empty();
        let confidence = gpu.buffer_init("confidence", bytemuck::cast_slice(&confidence), storage);
        // f16 pairs in u32 words (the kernel's `feature`): an odd count gets one pad value.
        let halves: std::borrow::Cow<[half::f16]> = if map.data.len().is_multiple_of(2) {
            (&map.data[..]).into()
        } else {
            [&map.data[..], &[half::f16::ZERO]].concat().into()
        };
        let feature_map = gpu.buffer_init("feature map", bytemuck::cast_slice(&halves), storage);
        let rgb_buffer = gpu.buffer_init("rgb", bytemuck::cast_slice(&rgb), storage);
        let k = frame.intrinsics;
        let mut encoder = gpu.encoder("fuse");
        let mut uniforms = Vec::new();
        for part in &batch.parts {
            let (x, y) = gpu.grid(part.voxels as u32);
            let params = FrameParams {
                camera: CameraParams::new(frame, 1.0, 1.0),
                image_w: k.width,
                image_h: k.height,
                depth_w: data.depth.width,
                depth_h: data.depth.height,
                map_w: map.width as u32,
                map_h: map.height as u32,
                rgb_w: data.rgb.width,
                rgb_h: data.rgb.height,
                dim: batch.dim as u32,
                voxels: part.voxels as u32,
                groups_x: x,
                depth_weight: depth_weight as u32,
                has_confidence: has_confidence as u32,
                inv_two_beta_sq: inv_two_beta_sq as f32,
                depth_scale,
                edge_aware_taps: edge_aware_taps as u32,
            };
            let uniform = gpu.uniform("frame", &params);
            let entries = [
                &uniform,
                &part.centres,
                &depth,
                &confidence,
                &feature_map,
                &rgb_buffer,
                &part.feature_sums,
                &part.colour_weight_sums,
                &batch.taken,
                &cells,
            ];
            gpu.dispatch(&mut encoder, "fuse", &self.pipeline, &entries, (x, y));
            uniforms.push(uniform);
        }
        gpu.submit(encoder);
        Ok(())
    }

    /// Waits for the batch's frames and reads its sums back.
    fn read_sums(&self, batch: GpuBatch) -> Result<BatchTotals, GpuError> {
        let gpu = &self.gpu;
        let encoder = gpu.encoder("fuse read back");
        let mut sources: Vec<(&wgpu::Buffer, u64)> = vec![(&batch.taken, 4)];
        for part in &batch.parts {
            sources.push((&part.feature_sums, (part.voxels * batch.dim * 4) as u64));
            sources.push((&part.colour_weight_sums, (part.voxels * 16) as u64));
        }
        let bytes = gpu.read_back(encoder, &sources)?;
        let mut totals = BatchTotals {
            feature: Vec::with_capacity(batch.voxels * batch.dim),
            colour: Vec::with_capacity(batch.voxels * 3),
            weight: Vec::with_capacity(batch.voxels),
            samples: u32::from_le_bytes(bytes[0][..4].try_into().unwrap()) as u64,
        };
        for pair in bytes[1..].chunks_exact(2) {
            totals
                .feature
                .extend_from_slice(&bytemuck::pod_collect_to_vec::<u8, f32>(&pair[0]));
            for cw in bytemuck::pod_collect_to_vec::<u8, [f32; 4]>(&pair[1]) {
                totals.colour.extend_from_slice(&cw[..3]);
                totals.weight.push(cw[3]);
            }
        }
        Ok(totals)
    }
}

impl FusionBackend for GpuFusion {
    fn name(&self) -> String {
        self.gpu.name()
    }

    fn begin<'a>(
        &'a self,
        centres: &'a [DVec3],
        dim: usize,
    ) -> Result<Box<dyn FusionBatch + 'a>, FusionError> {
        Ok(Box::new(QueuedBatch {
            fusion: self,
            batch: self.upload_batch(centres, dim)?,
        }))
    }
}

/// A batch on the device and the kernel that fills it.
struct QueuedBatch<'a> {
    fusion: &'a GpuFusion,
    batch: GpuBatch,
}

impl FusionBatch for QueuedBatch<'_> {
    fn add_frames(&mut self, frames: &[FrameInput<'_>]) -> Result<(), FusionError> {
        for f in frames {
            self.fusion
                .queue_frame(&self.batch, f.frame, f.data, f.confidence, f.weighting)?;
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(BatchSums, u64), FusionError> {
        let totals = self.fusion.read_sums(self.batch)?;
        let sums = BatchSums {
            feature: totals.feature,
            colour: totals.colour,
            weight: totals.weight,
        };
        Ok((sums, totals.samples))
    }
}

#[cfg(test)]
#[path = "gpu_tests.rs"]
mod tests;
