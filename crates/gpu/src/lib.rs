//! The GPU device and its buffers, through wgpu: opening an adapter once per process,
//! compiling a WGSL pipeline, uploading, dispatching and reading back. No kernel lives
//! here: the scan backend is `lesv-query`'s (`gpu.rs`) and the fusion backend
//! `lesv-fusion`'s (`gpu.rs`), each a sibling of a CPU kernel whose results it matches
//! (WGSL in `shaders/`, embedded at build time).
//!
//! [`ComputeDevice`] is the user's choice (`--device auto|cpu|gpu`). `auto` takes a real
//! GPU when one exists and stays on the CPU otherwise: a software adapter (lavapipe) is
//! correct but slower than the CPU kernels, so it is only used when asked for.

use std::sync::{Arc, OnceLock};

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found (on Linux install a Vulkan driver: `apt-get install mesa-vulkan-drivers libvulkan1` gives lavapipe, a software one)"
    )]
    NoAdapter,
    #[error("the GPU device could not be opened: {0}")]
    Device(String),
    #[error("{0}")]
    TooLarge(String),
    #[error("GPU work failed: {0}")]
    Failed(String),
}

/// Where kernels run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputeDevice {
    /// A real GPU if there is one, else the CPU.
    #[default]
    Auto,
    Cpu,
    /// Any wgpu adapter, software ones included; an error when there is none.
    Gpu,
}

impl std::str::FromStr for ComputeDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(ComputeDevice::Auto),
            "cpu" => Ok(ComputeDevice::Cpu),
            "gpu" => Ok(ComputeDevice::Gpu),
            other => Err(format!("unknown device {other:?}: use auto, cpu or gpu")),
        }
    }
}

impl std::fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ComputeDevice::Auto => "auto",
            ComputeDevice::Cpu => "cpu",
            ComputeDevice::Gpu => "gpu",
        })
    }
}

impl ComputeDevice {
    /// The GPU to use, or `None` for the CPU.
    pub fn resolve(self) -> Result<Option<Arc<Gpu>>, GpuError> {
        match self {
            ComputeDevice::Cpu => Ok(None),
            ComputeDevice::Gpu => Gpu::shared().map(Some),
            // Probing is not free of side effects: Mesa's Vulkan drivers print
            // `XDG_RUNTIME_DIR is invalid` on a headless box. Where no GPU device node
            // exists, `auto` could only find a software adapter it would refuse anyway.
            ComputeDevice::Auto if !hardware_gpu_may_exist() => Ok(None),
            ComputeDevice::Auto => Ok(Gpu::shared()
                .ok()
                .filter(|gpu| gpu.info.device_type != wgpu::DeviceType::Cpu)),
        }
    }
}

/// Whether this machine could hold a hardware GPU: on Linux, a DRM render node
/// (`/dev/dri/renderD*`: Mesa's AMD and Intel drivers, NVIDIA's too), an NVIDIA device
/// (`/dev/nvidia0`…) or WSL's `/dev/dxg`; elsewhere, always (no cheap test).
pub fn hardware_gpu_may_exist() -> bool {
    if !cfg!(target_os = "linux") {
        return true;
    }
    let any_named = |dir: &str, prefix: &str, digits: bool| {
        std::fs::read_dir(dir).is_ok_and(|entries| {
            entries.flatten().any(|entry| {
                let name = entry.file_name();
                let name = name.to_string_lossy();
                name.strip_prefix(prefix).is_some_and(|rest| {
                    !digits || (!rest.is_empty() && rest.bytes().all(|b| b.is_ascii_digit()))
                })
            })
        })
    };
    any_named("/dev/dri", "renderD", false)
        || any_named("/dev", "nvidia", true)
        || std::path::Path::new("/dev/dxg").exists()
}

/// An opened adapter and device, with the limits it was opened with.
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// Invocations per workgroup in every shader (`@workgroup_size(64)`).
pub const WORKGROUP: u32 = 64;

impl Gpu {
    /// Opens the best adapter wgpu finds (honouring `WGPU_BACKEND` and friends), with the
    /// largest limits it offers.
    pub fn open() -> Result<Gpu, GpuError> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter =
            futures::executor::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                ..Default::default()
            }))
            .map_err(|_| GpuError::NoAdapter)?;
        let limits = adapter.limits();
        let (device, queue) =
            futures::executor::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                label: Some("lesv"),
                required_limits: limits.clone(),
                ..Default::default()
            }))
            .map_err(|e| GpuError::Device(e.to_string()))?;
        Ok(Gpu {
            device,
            queue,
            info: adapter.get_info(),
            limits,
        })
    }

    /// One device per process, opened on first use (opening costs tens of milliseconds
    /// and drivers dislike many devices).
    pub fn shared() -> Result<Arc<Gpu>, GpuError> {
        static SHARED: OnceLock<Result<Arc<Gpu>, String>> = OnceLock::new();
        match SHARED.get_or_init(|| match Gpu::open() {
            Ok(gpu) => Ok(Arc::new(gpu)),
            Err(GpuError::NoAdapter) => Err(String::new()),
            Err(e) => Err(e.to_string()),
        }) {
            Ok(gpu) => Ok(gpu.clone()),
            Err(e) if e.is_empty() => Err(GpuError::NoAdapter),
            Err(e) => Err(GpuError::Device(e.clone())),
        }
    }

    /// "NVIDIA H100 (DiscreteGpu, Vulkan)".
    pub fn name(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.device_type, self.info.backend
        )
    }

    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The largest buffer one binding may cover, in bytes (a multiple of 256).
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
            / 256
            * 256
    }

    /// A command encoder on this device.
    pub fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Queues `encoder`'s commands without waiting for them.
    pub fn submit(&self, encoder: wgpu::CommandEncoder) {
        self.queue.submit([encoder.finish()]);
    }

    /// Workgroups along x and y for `items` invocations (2D past the per-dimension limit).
    pub fn grid(&self, items: u32) -> (u32, u32) {
        let groups = items.div_ceil(WORKGROUP).max(1);
        let x = groups.min(self.limits.max_compute_workgroups_per_dimension);
        (x, groups.div_ceil(x))
    }

    pub fn pipeline(&self, label: &str, source: &str) -> wgpu::ComputePipeline {
        self.pipelines(label, source, &["main"])
            .pop()
            .expect("one entry point asked for")
    }

    /// One pipeline per entry point of a module compiled once, in `entry_points` order.
    pub fn pipelines(
        &self,
        label: &str,
        source: &str,
        entry_points: &[&str],
    ) -> Vec<wgpu::ComputePipeline> {
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        entry_points
            .iter()
            .map(|&entry| {
                self.device
                    .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(label),
                        layout: None,
                        module: &module,
                        entry_point: Some(entry),
                        compilation_options: Default::default(),
                        cache: None,
                    })
            })
            .collect()
    }

    /// One compute pass of `pipeline` over a `grid` of workgroups, with `buffers` bound
    /// at bindings 0, 1, 2, ... of group 0 in order.
    pub fn dispatch(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        label: &str,
        pipeline: &wgpu::ComputePipeline,
        buffers: &[&wgpu::Buffer],
        grid: (u32, u32),
    ) {
        let bound: Vec<(u32, &wgpu::Buffer)> = (0..).zip(buffers.iter().copied()).collect();
        self.dispatch_bound(encoder, label, pipeline, &bound, grid);
    }

    /// [`dispatch`](Self::dispatch) with each buffer at the binding it names: for the
    /// entry points of one module that each use only some of its bindings (a pipeline's
    /// derived layout holds only those).
    pub fn dispatch_bound(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        label: &str,
        pipeline: &wgpu::ComputePipeline,
        buffers: &[(u32, &wgpu::Buffer)],
        (x, y): (u32, u32),
    ) {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .map(|&(binding, b)| wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            })
            .collect();
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(label),
            timestamp_writes: None,
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(x, y, 1);
    }

    /// A uniform buffer holding `value`.
    pub fn uniform<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.buffer_init(
            label,
            bytemuck::bytes_of(value),
            wgpu::BufferUsages::UNIFORM,
        )
    }

    pub fn buffer_init(
        &self,
        label: &str,
        bytes: &[u8],
        usage: wgpu::BufferUsages,
    ) -> wgpu::Buffer {
        use wgpu::util::DeviceExt;
        // Bindings may not be empty: pad to one word.
        let bytes = if bytes.is_empty() {
            &[0u8; 4][..]
        } else {
            bytes
        };
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
    }

    pub fn buffer(&self, label: &str, size: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: size.max(4).next_multiple_of(4),
            usage,
            mapped_at_creation: false,
        })
    }

    /// Copies `sources` (buffer, bytes) into mappable buffers, waits, and returns their
    /// contents, in order.
    pub fn read_back(
        &self,
        mut encoder: wgpu::CommandEncoder,
        sources: &[(&wgpu::Buffer, u64)],
    ) -> Result<Vec<Vec<u8>>, GpuError> {
        let staging: Vec<wgpu::Buffer> = sources
            .iter()
            .map(|&(source, size)| {
                let size = size.max(4).next_multiple_of(4);
                let buffer = self.buffer(
                    "read back",
                    size,
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                );
                encoder.copy_buffer_to_buffer(source, 0, &buffer, 0, size);
                buffer
            })
            .collect();
        self.queue.submit([encoder.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        for (i, buffer) in staging.iter().enumerate() {
            let tx = tx.clone();
            buffer.map_async(wgpu::MapMode::Read, .., move |r| {
                let _ = tx.send((i, r));
            });
        }
        drop(tx);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Failed(e.to_string()))?;
        for (_, result) in rx.iter() {
            result.map_err(|e| GpuError::Failed(e.to_string()))?;
        }
        staging
            .iter()
            .zip(sources)
            .map(|(buffer, &(_, size))| {
                let view = buffer
                    .get_mapped_range(..)
                    .map_err(|e| GpuError::Failed(e.to_string()))?;
                let bytes = view[..size as usize].to_vec();
                drop(view);
                buffer.unmap();
                Ok(bytes)
            })
            .collect()
    }
}

/// For kernel tests: the shared adapter, or `None` (printing that `test` skipped) when
/// none exists at all. With `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter
/// panics instead.
pub fn adapter_for_test(test: &str) -> Option<Arc<Gpu>> {
    match Gpu::shared() {
        Ok(gpu) => {
            eprintln!("{test}: on {}", gpu.name());
            Some(gpu)
        }
        Err(GpuError::NoAdapter) if std::env::var("LESV_REQUIRE_GPU").as_deref() != Ok("1") => {
            eprintln!("{test}: SKIPPED, no GPU adapter exists on this machine (not even lavapipe)");
            None
        }
        Err(e) => panic!("{test}: {e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_cpu_resolves_to_none() {
        assert_eq!("GPU".parse::<ComputeDevice>(), Ok(ComputeDevice::Gpu));
        assert!(
            "tpu"
                .parse::<ComputeDevice>()
                .unwrap_err()
                .contains("auto, cpu or gpu")
        );
        assert!(ComputeDevice::Cpu.resolve().unwrap().is_none());
        // Auto never picks a software adapter.
        if let Some(gpu) = ComputeDevice::Auto.resolve().unwrap() {
            assert!(!gpu.is_software());
        }
    }
}
