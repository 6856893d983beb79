//! The geometry stage on the GPU, the sibling of
//! [`CpuGeometry`](crate::geometry_backend::CpuGeometry) behind
//! [`GeometryBackend`]: TSDF integration (`shaders/tsdf.wgsl`) keeps a tile's corners
//! and sums on the device while its views are added in order, then reads the sums back
//! once; mesh depth (`shaders/mesh_depth.wgsl`) is a compute rasteriser that follows
//! `MeshRaster`'s coverage and depth rules, a few views queued at a time.

use std::sync::Arc;

use bytemuck::{Pod, Zeroable};
use lesv_geometry::{Mesh, TsdfGrid};
use lesv_gpu::{Gpu, GpuError};
use lesv_scene::{DepthMap, Frame};

use crate::FusionError;
use crate::geometry_backend::{GeometryBackend, MeshDepth, RasterView, Rendered, TsdfBatch};
use crate::gpu::{CameraParams, depth_without_nan};

/// `View` of `shaders/tsdf.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct TsdfParams {
    camera: CameraParams,
    image_w: u32,
    image_h: u32,
    depth_w: u32,
    depth_h: u32,
    corners: u32,
    groups_x: u32,
    _pad: [u32; 2],
}

/// `View` of `shaders/mesh_depth.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RasterParams {
    camera: CameraParams,
    x0: u32,
    y0: u32,
    width: u32,
    height: u32,
    vertices: u32,
    triangles: u32,
    groups_x: u32,
    _pad: u32,
}

/// The compiled geometry kernels.
pub struct GpuGeometry {
    gpu: Arc<Gpu>,
    tsdf: wgpu::ComputePipeline,
    /// clear, project, raster, winner, resolve (`shaders/mesh_depth.wgsl`).
    raster: Vec<wgpu::ComputePipeline>,
}

impl GpuGeometry {
    pub fn new(gpu: Arc<Gpu>) -> GpuGeometry {
        GpuGeometry {
            tsdf: gpu.pipeline("tsdf", include_str!("../../../shaders/tsdf.wgsl")),
            raster: gpu.pipelines(
                "mesh depth",
                include_str!("../../../shaders/mesh_depth.wgsl"),
                &["clear", "project", "raster", "winner_pass", "resolve"],
            ),
            gpu,
        }
    }

    /// The largest count of `bytes`-sized items one binding holds.
    fn per_binding(&self, bytes: usize) -> usize {
        (self.gpu.max_binding_bytes() / bytes as u64) as usize
    }
}

impl GeometryBackend for GpuGeometry {
    fn name(&self) -> String {
        self.gpu.name()
    }

    fn begin_tsdf<'a>(
        &'a self,
        levels: &'a mut [TsdfGrid],
    ) -> Result<Box<dyn TsdfBatch + 'a>, FusionError> {
        // Every level's corners in one list: xyz the position, w the level's truncation;
        // the sums start from the levels' own.
        let mut corners: Vec<[f32; 4]> = Vec::new();
        let mut sums: Vec<[f32; 2]> = Vec::new();
        for level in levels.iter_mut() {
            let truncation = level.truncation as f32;
            let (origin, size) = (level.origin(), level.voxel_size);
            let (cs, phi, weight) = level.sums_mut();
            corners.extend(cs.iter().map(|c| {
                let p = lesv_geometry::corner_point(origin, size, c);
                [p.x as f32, p.y as f32, p.z as f32, truncation]
            }));
            sums.extend(phi.iter().zip(weight.iter()).map(|(&p, &w)| [p, w]));
        }
        let per_part = self.per_binding(16);
        let gpu = &self.gpu;
        let parts = corners
            .chunks(per_part.max(1))
            .zip(sums.chunks(per_part.max(1)))
            .map(|(c, s)| TsdfPart {
                corners: c.len(),
                positions: gpu.buffer_init(
                    "tsdf corners",
                    bytemuck::cast_slice(c),
                    wgpu::BufferUsages::STORAGE,
                ),
                sums: gpu.buffer_init(
                    "tsdf sums",
                    bytemuck::cast_slice(s),
                    wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                ),
            })
            .collect();
        Ok(Box::new(GpuTsdf {
            geometry: self,
            levels,
            parts,
        }))
    }

    fn mesh_depth<'a>(&'a self, mesh: &'a Mesh) -> Result<Box<dyn MeshDepth + 'a>, FusionError> {
        let (vertices, triangles) = (mesh.vertices.len(), mesh.triangles.len());
        if vertices.max(triangles) > self.per_binding(16) {
            return Err(GpuError::TooLarge(format!(
                "a mesh of {vertices} vertices and {triangles} triangles exceeds the adapter's binding limit"
            ))
            .into());
        }
        if triangles == 0 {
            return Ok(Box::new(GpuMeshDepth {
                geometry: self,
                buffers: None,
            }));
        }
        let gpu = &self.gpu;
        let packed_vertices: Vec<[f32; 4]> = mesh
            .vertices
            .iter()
            .map(|v| [v[0], v[1], v[2], 1.0])
            .collect();
        let packed_triangles: Vec<[u32; 4]> = mesh
            .triangles
            .iter()
            .map(|t| [t[0], t[1], t[2], 0])
            .collect();
        let storage = wgpu::BufferUsages::STORAGE;
        Ok(Box::new(GpuMeshDepth {
            geometry: self,
            buffers: Some(MeshBuffers {
                vertices: gpu.buffer_init(
                    "mesh vertices",
                    bytemuck::cast_slice(&packed_vertices),
                    storage,
                ),
                triangles: gpu.buffer_init(
                    "mesh triangles",
                    bytemuck::cast_slice(&packed_triangles),
                    storage,
                ),
                vertex_count: vertices as u32,
                triangle_count: triangles as u32,
            }),
        }))
    }
}

struct TsdfPart {
    corners: usize,
    positions: wgpu::Buffer,
    sums: wgpu::Buffer,
}

struct GpuTsdf<'a> {
    geometry: &'a GpuGeometry,
    levels: &'a mut [TsdfGrid],
    parts: Vec<TsdfPart>,
}

impl GpuTsdf<'_> {
    /// Queues one view's update of every part.
    fn add_view(&mut self, frame: &Frame, depth: &DepthMap) {
        if self.parts.is_empty() {
            return;
        }
        let gpu = &self.geometry.gpu;
        let depth_buffer = gpu.buffer_init(
            "tsdf depth",
            bytemuck::cast_slice(&depth_without_nan(depth)),
            wgpu::BufferUsages::STORAGE,
        );
        let k = frame.intrinsics;
        let mut encoder = gpu.encoder("tsdf");
        for part in &self.parts {
            let (x, y) = gpu.grid(part.corners as u32);
            let params = TsdfParams {
                camera: CameraParams::new(frame, 1.0, 1.0),
                image_w: k.width,
                image_h: k.height,
                depth_w: depth.width,
                depth_h: depth.height,
                corners: part.corners as u32,
                groups_x: x,
                _pad: [0; 2],
            };
            let uniform = gpu.uniform("tsdf view", &params);
            gpu.dispatch(
                &mut encoder,
                "tsdf",
                &self.geometry.tsdf,
                &[&uniform, &part.positions, &depth_buffer, &part.sums],
                (x, y),
            );
        }
        gpu.submit(encoder);
    }
}

impl TsdfBatch for GpuTsdf<'_> {
    fn add_views(&mut self, views: &[(&Frame, &DepthMap)]) -> Result<(), FusionError> {
        for &(frame, depth) in views {
            self.add_view(frame, depth);
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(), FusionError> {
        if self.parts.is_empty() {
            return Ok(());
        }
        let gpu = &self.geometry.gpu;
        let sources: Vec<(&wgpu::Buffer, u64)> = self
            .parts
            .iter()
            .map(|p| (&p.sums, (p.corners * 8) as u64))
            .collect();
        let bytes = gpu.read_back(gpu.encoder("tsdf read back"), &sources)?;
        let mut sums = bytes
            .iter()
            .flat_map(|b| bytemuck::pod_collect_to_vec::<u8, [f32; 2]>(b));
        for level in self.levels.iter_mut() {
            let (_, phi, weight) = level.sums_mut();
            for (p, w) in phi.iter_mut().zip(weight.iter_mut()) {
                [*p, *w] = sums.next().expect("one sum per corner");
            }
        }
        Ok(())
    }
}

struct MeshBuffers {
    vertices: wgpu::Buffer,
    triangles: wgpu::Buffer,
    vertex_count: u32,
    triangle_count: u32,
}

struct GpuMeshDepth<'a> {
    geometry: &'a GpuGeometry,
    /// `None` for a mesh without triangles (it covers no pixel).
    buffers: Option<MeshBuffers>,
}

impl MeshDepth for GpuMeshDepth<'_> {
    fn render(
        &self,
        views: &[RasterView<'_>],
        with_incidence: bool,
    ) -> Result<Vec<Rendered>, FusionError> {
        let nothing = |v: &RasterView<'_>| {
            let n = v.window.len();
            (vec![f32::NAN; n], with_incidence.then(|| vec![f32::NAN; n]))
        };
        let Some(mesh) = &self.buffers else {
            return Ok(views.iter().map(nothing).collect());
        };
        let gpu = &self.geometry.gpu;
        let [clear, project, raster, winner, resolve] = &self.geometry.raster[..] else {
            unreachable!("five entry points compiled")
        };
        let storage = wgpu::BufferUsages::STORAGE;
        let projected = gpu.buffer(
            "projected vertices",
            u64::from(mesh.vertex_count) * 16,
            storage,
        );
        let mut encoder = gpu.encoder("mesh depth");
        // Per view: its uniform and pixel buffers (kept alive until the read back).
        let mut queued = Vec::with_capacity(views.len());
        for view in views {
            let w = view.window;
            if w.is_empty() {
                queued.push(None);
                continue;
            }
            let k = view.frame.intrinsics;
            let (sx, sy) = (
                view.width as f64 / k.width as f64,
                view.height as f64 / k.height as f64,
            );
            let pixels = w.len() as u64;
            let (vx, vy) = gpu.grid(mesh.vertex_count);
            let (tx, ty) = gpu.grid(mesh.triangle_count);
            let (px, py) = gpu.grid(pixels as u32);
            let params = |groups_x: u32| RasterParams {
                camera: CameraParams::new(view.frame, sx, sy),
                x0: w.x0,
                y0: w.y0,
                width: w.width,
                height: w.height,
                vertices: mesh.vertex_count,
                triangles: mesh.triangle_count,
                groups_x,
                _pad: 0,
            };
            let [u_vertices, u_triangles, u_pixels] =
                [vx, tx, px].map(|x| gpu.uniform("mesh depth view", &params(x)));
            let depth_bits = gpu.buffer("depth bits", pixels * 4, storage);
            let winners = gpu.buffer("winners", pixels * 4, storage);
            let out = gpu.buffer(
                "mesh depth out",
                pixels * 8,
                storage | wgpu::BufferUsages::COPY_SRC,
            );
            let mut pass = |label: &str,
                            pipeline: &wgpu::ComputePipeline,
                            bound: &[(u32, &wgpu::Buffer)],
                            grid: (u32, u32)| {
                gpu.dispatch_bound(&mut encoder, label, pipeline, bound, grid);
            };
            pass(
                "clear",
                clear,
                &[(0, &u_pixels), (4, &depth_bits), (5, &winners)],
                (px, py),
            );
            pass(
                "project",
                project,
                &[(0, &u_vertices), (1, &mesh.vertices), (3, &projected)],
                (vx, vy),
            );
            let triangles_pass = [
                (0, &u_triangles),
                (2, &mesh.triangles),
                (3, &projected),
                (4, &depth_bits),
                (5, &winners),
            ];
            pass("raster", raster, &triangles_pass, (tx, ty));
            if with_incidence {
                pass("winner", winner, &triangles_pass, (tx, ty));
            }
            pass(
                "resolve",
                resolve,
                &[
                    (0, &u_pixels),
                    (1, &mesh.vertices),
                    (2, &mesh.triangles),
                    (4, &depth_bits),
                    (5, &winners),
                    (6, &out),
                ],
                (px, py),
            );
            queued.push(Some((out, pixels, [u_vertices, u_triangles, u_pixels])));
        }
        let sources: Vec<(&wgpu::Buffer, u64)> = queued
            .iter()
            .flatten()
            .map(|(out, pixels, _)| (out, pixels * 8))
            .collect();
        let mut bytes = gpu.read_back(encoder, &sources)?.into_iter();
        let unset = |v: f32| if v == f32::MAX { f32::NAN } else { v };
        Ok(views
            .iter()
            .zip(&queued)
            .map(|(view, q)| match q {
                None => nothing(view),
                Some(_) => {
                    let values =
                        bytemuck::pod_collect_to_vec::<u8, [f32; 2]>(&bytes.next().expect("read"));
                    let depth = values.iter().map(|v| unset(v[0])).collect();
                    let incidence =
                        with_incidence.then(|| values.iter().map(|v| unset(v[1])).collect());
                    (depth, incidence)
                }
            })
            .collect())
    }
}
