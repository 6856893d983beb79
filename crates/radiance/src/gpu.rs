//! Ray compositing on the GPU, [`CpuKernel`](crate::kernel::CpuKernel)'s sibling behind
//! [`RayKernel`]: one invocation per ray runs `shaders/radiance_forward.wgsl`, and the
//! backward pass `shaders/radiance_backward.wgsl` over the same device buffers. The
//! voxels go up once per traced batch; rays are split into parts so that no binding
//! passes the adapter's limit.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use lesv_gpu::{Gpu, GpuError};

use crate::kernel::{Forward, KernelError, RayBatch, RayKernel, TracedBatch};
use crate::render::{HitGrad, OutputGrad, RayOutput, RenderVoxel};

const COMMON: &str = include_str!("../../../shaders/radiance_common.wgsl");

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    rays: u32,
    samples: u32,
    groups_x: u32,
    _pad: u32,
    background: [f32; 4],
}

/// Bytes per hit in the largest per-hit binding (the backward pass's three vec4s).
const HIT_GRAD_BYTES: u64 = 48;
/// Bytes per ray in the largest per-ray binding (two vec4s).
const RAY_BYTES: u64 = 32;

/// The compiled forward and backward kernels.
pub struct GpuKernel {
    gpu: Arc<Gpu>,
    forward: wgpu::ComputePipeline,
    backward: wgpu::ComputePipeline,
    /// Bytes one binding may hold (the adapter's limit; lower in tests, to split).
    binding_limit: u64,
}

impl GpuKernel {
    pub fn new(gpu: Arc<Gpu>) -> GpuKernel {
        let source = |own: &str| format!("{COMMON}\n{own}");
        GpuKernel {
            forward: gpu.pipeline(
                "radiance forward",
                &source(include_str!("../../../shaders/radiance_forward.wgsl")),
            ),
            backward: gpu.pipeline(
                "radiance backward",
                &source(include_str!("../../../shaders/radiance_backward.wgsl")),
            ),
            binding_limit: gpu.max_binding_bytes(),
            gpu,
        }
    }
}

/// A run of whole rays small enough for one dispatch, on the device.
struct Part {
    /// The batch's rays `rays.start..rays.end` and hits `hits.start..hits.end`.
    rays: std::ops::Range<usize>,
    hits: std::ops::Range<usize>,
    ray_buffer: wgpu::Buffer,
    offsets: wgpu::Buffer,
    hit_buffer: wgpu::Buffer,
    params: wgpu::Buffer,
    grid: (u32, u32),
    /// The forward pass's outputs, per ray and per hit (the backward pass reads them).
    outputs: wgpu::Buffer,
    max_weight: wgpu::Buffer,
    entry_t: wgpu::Buffer,
}

struct GpuTraced<'a> {
    kernel: &'a GpuKernel,
    batch: &'a RayBatch,
    boxes: wgpu::Buffer,
    density: wgpu::Buffer,
    parts: Vec<Part>,
    forward: Forward,
}

/// Splits `batch` into runs of rays whose hits and rays fit `max_bytes` per binding.
fn split(batch: &RayBatch, max_bytes: u64) -> Result<Vec<(usize, usize)>, GpuError> {
    let (max_hits, max_rays) = (
        (max_bytes / HIT_GRAD_BYTES) as usize,
        (max_bytes / RAY_BYTES) as usize,
    );
    let mut parts = Vec::new();
    let mut start = 0;
    while start < batch.len() {
        let first_hit = batch.offsets[start] as usize;
        let mut end = start;
        while end < batch.len()
            && end - start < max_rays
            && batch.offsets[end + 1] as usize - first_hit <= max_hits
        {
            end += 1;
        }
        if end == start {
            return Err(GpuError::TooLarge(format!(
                "one ray crosses {} voxels, more than one binding holds",
                batch.range(start).len()
            )));
        }
        parts.push((start, end));
        start = end;
    }
    Ok(parts)
}

impl RayKernel for GpuKernel {
    fn name(&self) -> String {
        self.gpu.name()
    }

    fn trace<'a>(
        &'a self,
        voxels: &'a [RenderVoxel],
        batch: &'a RayBatch,
        samples: usize,
        background: [f32; 3],
    ) -> Result<Box<dyn TracedBatch + 'a>, KernelError> {
        batch.check(voxels.len())?;
        let gpu = &self.gpu;
        let max_bytes = self.binding_limit;
        if voxels.len() as u64 * 32 > max_bytes {
            return Err(GpuError::TooLarge(format!(
                "{} voxels' densities exceed the adapter's binding limit",
                voxels.len()
            ))
            .into());
        }
        let storage = wgpu::BufferUsages::STORAGE;
        let out = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
        // Arrays of vec4 bind at least 16 bytes: empty ones get one unused entry (here
        // and for parts without hits below).
        let mut boxes: Vec<[f32; 4]> = voxels
            .iter()
            .map(|v| [v.centre.x, v.centre.y, v.centre.z, v.size])
            .collect();
        let mut density: Vec<[f32; 8]> = voxels.iter().map(|v| v.density).collect();
        if voxels.is_empty() {
            boxes.push([0.0; 4]);
            density.push([0.0; 8]);
        }
        let boxes = gpu.buffer_init("voxel boxes", bytemuck::cast_slice(&boxes), storage);
        let density = gpu.buffer_init("voxel density", bytemuck::cast_slice(&density), storage);
        let mut parts = Vec::new();
        for (start, end) in split(batch, max_bytes)? {
            let hits = batch.offsets[start] as usize..batch.offsets[end] as usize;
            let rays: Vec<[f32; 8]> = batch.rays[start..end]
                .iter()
                .map(|r| {
                    [
                        r.origin.x,
                        r.origin.y,
                        r.origin.z,
                        r.depth_scale,
                        r.dir.x,
                        r.dir.y,
                        r.dir.z,
                        0.0,
                    ]
                })
                .collect();
            let offsets: Vec<u32> = batch.offsets[start..=end]
                .iter()
                .map(|o| o - hits.start as u32)
                .collect();
            let mut packed: Vec<[f32; 8]> = batch.hits[hits.clone()]
                .iter()
                .zip(&batch.colours[hits.clone()])
                .map(|(h, c)| {
                    [
                        f32::from_bits(h.voxel as u32),
                        h.a,
                        h.b,
                        0.0,
                        c[0],
                        c[1],
                        c[2],
                        0.0,
                    ]
                })
                .collect();
            if packed.is_empty() {
                packed.push([0.0; 8]);
            }
            let grid = gpu.grid((end - start) as u32);
            let params = Params {
                rays: (end - start) as u32,
                samples: samples.max(1) as u32,
                groups_x: grid.0,
                _pad: 0,
                background: [background[0], background[1], background[2], 0.0],
            };
            parts.push(Part {
                rays: start..end,
                ray_buffer: gpu.buffer_init("rays", bytemuck::cast_slice(&rays), storage),
                offsets: gpu.buffer_init("ray offsets", bytemuck::cast_slice(&offsets), storage),
                hit_buffer: gpu.buffer_init("hits", bytemuck::cast_slice(&packed), storage),
                params: gpu.uniform("radiance params", &params),
                grid,
                outputs: gpu.buffer("ray outputs", (end - start) as u64 * RAY_BYTES, out),
                max_weight: gpu.buffer("max weights", hits.len() as u64 * 4, out),
                entry_t: gpu.buffer("entry transmittance", hits.len() as u64 * 4, out),
                hits,
            });
        }
        let mut traced = GpuTraced {
            kernel: self,
            batch,
            boxes,
            density,
            parts,
            forward: Forward::default(),
        };
        traced.forward = traced.run_forward()?;
        Ok(Box::new(traced))
    }
}

impl GpuTraced<'_> {
    fn inputs<'b>(&'b self, part: &'b Part) -> [&'b wgpu::Buffer; 6] {
        [
            &part.params,
            &part.ray_buffer,
            &part.offsets,
            &part.hit_buffer,
            &self.boxes,
            &self.density,
        ]
    }

    fn run_forward(&self) -> Result<Forward, GpuError> {
        let gpu = &self.kernel.gpu;
        let mut encoder = gpu.encoder("radiance forward");
        for part in &self.parts {
            let [a, b, c, d, e, f] = self.inputs(part);
            gpu.dispatch(
                &mut encoder,
                "radiance forward",
                &self.kernel.forward,
                &[
                    a,
                    b,
                    c,
                    d,
                    e,
                    f,
                    &part.outputs,
                    &part.max_weight,
                    &part.entry_t,
                ],
                part.grid,
            );
        }
        let sources: Vec<(&wgpu::Buffer, u64)> = self
            .parts
            .iter()
            .flat_map(|part| {
                [
                    (&part.outputs, part.rays.len() as u64 * RAY_BYTES),
                    (&part.max_weight, part.hits.len() as u64 * 4),
                ]
            })
            .collect();
        let bytes = gpu.read_back(encoder, &sources)?;
        let mut forward = Forward {
            outputs: Vec::with_capacity(self.batch.len()),
            max_weight: Vec::with_capacity(self.batch.hits.len()),
        };
        for pair in bytes.chunks_exact(2) {
            for o in bytemuck::pod_collect_to_vec::<u8, [f32; 8]>(&pair[0]) {
                forward.outputs.push(RayOutput {
                    colour: [o[0], o[1], o[2]],
                    depth: o[3],
                    median_depth: if o[4] < 0.0 { f32::INFINITY } else { o[4] },
                    transmittance: o[5],
                });
            }
            forward
                .max_weight
                .extend(bytemuck::pod_collect_to_vec::<u8, f32>(&pair[1]));
        }
        Ok(forward)
    }
}

impl TracedBatch for GpuTraced<'_> {
    fn forward(&self) -> &Forward {
        &self.forward
    }

    fn backward(&self, grads: &[OutputGrad]) -> Result<Vec<HitGrad>, KernelError> {
        self.batch.check_grads(grads)?;
        let gpu = &self.kernel.gpu;
        let mut encoder = gpu.encoder("radiance backward");
        let mut outputs = Vec::new();
        for part in &self.parts {
            let packed: Vec<[f32; 8]> = grads[part.rays.clone()]
                .iter()
                .map(|g| {
                    [
                        g.colour[0],
                        g.colour[1],
                        g.colour[2],
                        g.depth,
                        g.transmittance,
                        g.distortion,
                        g.ascending,
                        0.0,
                    ]
                })
                .collect();
            let grad_buffer = gpu.buffer_init(
                "output grads",
                bytemuck::cast_slice(&packed),
                wgpu::BufferUsages::STORAGE,
            );
            let hit_grads = gpu.buffer(
                "hit grads",
                // At least one entry of three vec4s, as for the inputs.
                part.hits.len().max(1) as u64 * HIT_GRAD_BYTES,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            );
            let [a, b, c, d, e, f] = self.inputs(part);
            gpu.dispatch(
                &mut encoder,
                "radiance backward",
                &self.kernel.backward,
                &[
                    a,
                    b,
                    c,
                    d,
                    e,
                    f,
                    &grad_buffer,
                    &hit_grads,
                    &part.outputs,
                    &part.entry_t,
                ],
                part.grid,
            );
            outputs.push((grad_buffer, hit_grads));
        }
        let sources: Vec<(&wgpu::Buffer, u64)> = self
            .parts
            .iter()
            .zip(&outputs)
            .map(|(part, (_, hit_grads))| (hit_grads, part.hits.len() as u64 * HIT_GRAD_BYTES))
            .collect();
        let bytes = gpu.read_back(encoder, &sources)?;
        let mut out = Vec::with_capacity(self.batch.hits.len());
        for part in &bytes {
            for g in bytemuck::pod_collect_to_vec::<u8, [f32; 12]>(part) {
                out.push(HitGrad {
                    density: [g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7]],
                    colour: [g[8], g[9], g[10]],
                    priority: g[11],
                });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
#[path = "gpu_tests.rs"]
mod tests;
