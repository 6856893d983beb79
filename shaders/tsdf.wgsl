// One TSDF integration step: every corner of a tile's levels against one view. Matches
// `TsdfGrid::integrate` in crates/geometry/src/tsdf.rs: project the corner, take the
// depth pixel under it (nearest sample, `raster_index`), skip it when the depth is
// invalid or the corner lies more than the truncation behind the surface, else
// phi += clamp(sdf / truncation, -1, 1) and weight += 1. One invocation per corner owns
// its sums, so views accumulate in submission order: deterministic.

struct View {
    world_to_cam: mat4x4<f32>,
    fx: f32, fy: f32, cx: f32, cy: f32,
    image_w: u32, image_h: u32,
    depth_w: u32, depth_h: u32,
    corners: u32,
    groups_x: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> view: View;
// xyz: the corner's world position; w: its level's truncation (metres).
@group(0) @binding(1) var<storage, read> corners: array<vec4<f32>>;
// Invalid depth travels as the largest f32 (shaders may assume no NaN exists).
@group(0) @binding(2) var<storage, read> depth: array<f32>;
// (phi sum, weight) per corner.
@group(0) @binding(3) var<storage, read_write> sums: array<vec2<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let i = (group.y * view.groups_x + group.x) * 64u + lane;
    if i >= view.corners {
        return;
    }
    let corner = corners[i];
    let cam = view.world_to_cam * vec4<f32>(corner.xyz, 1.0);
    let z = -cam.z; // OpenGL: the camera looks down -Z
    if z <= 1e-9 {
        return;
    }
    let u = view.fx * cam.x / z + view.cx;
    let v = view.cy - view.fy * cam.y / z;
    let x = floor(u * f32(view.depth_w) / f32(view.image_w));
    let y = floor(v * f32(view.depth_h) / f32(view.image_h));
    if !(u >= 0.0 && v >= 0.0 && x >= 0.0 && y >= 0.0 && x < f32(view.depth_w) && y < f32(view.depth_h)) {
        return;
    }
    let d = depth[u32(y) * view.depth_w + u32(x)];
    if d >= 3.0e38 {
        return;
    }
    let truncation = corner.w;
    let sdf = d - z;
    if sdf < -truncation {
        return;
    }
    sums[i] += vec2<f32>(clamp(sdf / truncation, -1.0, 1.0), 1.0);
}
