// Mesh depth rendered into one view's window, the sibling of `MeshRaster::render` in
// crates/geometry/src/render.rs: the same pinhole projection at the raster's resolution,
// the same coverage rule (pixel centres inside the triangle, barycentrics >= 0), depth
// interpolated perspective-correct (linear in 1/z), the nearest surface winning.
// A compute rasteriser rather than the hardware one, so that coverage and depth follow
// the CPU's rules exactly (up to f32 rounding) on every adapter.
//
// Entry points, dispatched in this order per view:
//   clear    per window pixel: no depth, no winner yet;
//   project  per vertex: its raster position and z (w < 0: behind the camera);
//   raster   per triangle: atomicMin of z's bits over the pixels it covers (positive
//            floats order like their bits);
//   winner   per triangle (incidence only): the lowest triangle index among those at
//            the winning depth, as the CPU keeps the first triangle of equal depth;
//   resolve  per window pixel: depth (NaN-free: the largest f32 where nothing covers
//            the pixel) and the winner's incidence.

struct View {
    world_to_cam: mat4x4<f32>,
    // The raster's intrinsics (the image's scaled to the raster).
    fx: f32, fy: f32, cx: f32, cy: f32,
    // The window: [x0, x0 + width) x [y0, y0 + height) of the raster.
    x0: u32, y0: u32, width: u32, height: u32,
    vertices: u32,
    triangles: u32,
    groups_x: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<storage, read> vertices: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> triangles: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read_write> projected: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> depth_bits: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> winner: array<atomic<u32>>;
// (depth, incidence) per window pixel.
@group(0) @binding(6) var<storage, read_write> out: array<vec2<f32>>;

const NONE: u32 = 0xffffffffu;

fn item(group: vec3<u32>, lane: u32) -> u32 {
    return (group.y * view.groups_x + group.x) * 64u + lane;
}

@compute @workgroup_size(64)
fn clear(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let i = item(group, lane);
    if i >= view.width * view.height {
        return;
    }
    atomicStore(&depth_bits[i], NONE);
    atomicStore(&winner[i], NONE);
}

@compute @workgroup_size(64)
fn project(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let i = item(group, lane);
    if i >= view.vertices {
        return;
    }
    let cam = view.world_to_cam * vec4<f32>(vertices[i].xyz, 1.0);
    let z = -cam.z; // OpenGL: the camera looks down -Z
    if z <= 1e-9 {
        projected[i] = vec4<f32>(0.0, 0.0, 0.0, -1.0);
        return;
    }
    projected[i] = vec4<f32>(view.fx * cam.x / z + view.cx, view.cy - view.fy * cam.y / z, z, 1.0);
}

// A triangle's projected vertices and its pixel bounds within the window; `ok` false
// when it is behind the camera, degenerate or outside the window.
struct Setup {
    a: vec3<f32>,
    b: vec3<f32>,
    c: vec3<f32>,
    area: f32,
    lo: vec2<i32>,
    hi: vec2<i32>,
    ok: bool,
}

fn setup(t: u32) -> Setup {
    var s: Setup;
    s.ok = false;
    let tri = triangles[t];
    let pa = projected[tri.x];
    let pb = projected[tri.y];
    let pc = projected[tri.z];
    if pa.w < 0.0 || pb.w < 0.0 || pc.w < 0.0 {
        return s;
    }
    s.a = pa.xyz;
    s.b = pb.xyz;
    s.c = pc.xyz;
    s.area = (s.b.x - s.a.x) * (s.c.y - s.a.y) - (s.b.y - s.a.y) * (s.c.x - s.a.x);
    if abs(s.area) < 1e-12 {
        return s;
    }
    let w_lo = vec2<i32>(i32(view.x0), i32(view.y0));
    let w_hi = w_lo + vec2<i32>(i32(view.width), i32(view.height)) - vec2<i32>(1, 1);
    let lo = floor(min(min(s.a.xy, s.b.xy), s.c.xy));
    let hi = ceil(max(max(s.a.xy, s.b.xy), s.c.xy));
    // Clamped in float first: a vertex far outside must not overflow the integer.
    s.lo = max(vec2<i32>(clamp(lo, vec2<f32>(-1.0), vec2<f32>(1.0e9))), w_lo);
    s.hi = min(vec2<i32>(clamp(hi, vec2<f32>(-1.0), vec2<f32>(1.0e9))), w_hi);
    s.ok = s.lo.x <= s.hi.x && s.lo.y <= s.hi.y;
    return s;
}

// The triangle's depth at pixel (x, y)'s centre, or a negative value when the centre
// lies outside it.
fn depth_at(s: Setup, x: i32, y: i32) -> f32 {
    let px = f32(x) + 0.5;
    let py = f32(y) + 0.5;
    let w0 = ((s.b.x - px) * (s.c.y - py) - (s.b.y - py) * (s.c.x - px)) / s.area;
    let w1 = ((s.c.x - px) * (s.a.y - py) - (s.c.y - py) * (s.a.x - px)) / s.area;
    let w2 = 1.0 - w0 - w1;
    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
        return -1.0;
    }
    return 1.0 / (w0 / s.a.z + w1 / s.b.z + w2 / s.c.z);
}

fn pixel(x: i32, y: i32) -> u32 {
    return u32(y - i32(view.y0)) * view.width + u32(x - i32(view.x0));
}

// Every pixel centre triangle `t` covers: the nearest depth first (`pick_winner` false),
// then, once every triangle has been drawn, the lowest index at that depth.
fn cover(t: u32, pick_winner: bool) {
    if t >= view.triangles {
        return;
    }
    let s = setup(t);
    if !s.ok {
        return;
    }
    for (var y = s.lo.y; y <= s.hi.y; y++) {
        for (var x = s.lo.x; x <= s.hi.x; x++) {
            let z = depth_at(s, x, y);
            if z <= 0.0 {
                continue;
            }
            let at = pixel(x, y);
            if !pick_winner {
                atomicMin(&depth_bits[at], bitcast<u32>(z));
            } else if bitcast<u32>(z) == atomicLoad(&depth_bits[at]) {
                atomicMin(&winner[at], t);
            }
        }
    }
}

@compute @workgroup_size(64)
fn raster(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    cover(item(group, lane), false);
}

@compute @workgroup_size(64)
fn winner_pass(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    cover(item(group, lane), true);
}

@compute @workgroup_size(64)
fn resolve(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let i = item(group, lane);
    if i >= view.width * view.height {
        return;
    }
    let bits = atomicLoad(&depth_bits[i]);
    var value = vec2<f32>(3.4028235e38, 3.4028235e38);
    if bits != NONE {
        value.x = bitcast<f32>(bits);
    }
    let t = atomicLoad(&winner[i]);
    if t != NONE {
        let tri = triangles[t];
        let p0 = vertices[tri.x].xyz;
        let p1 = vertices[tri.y].xyz;
        let p2 = vertices[tri.z].xyz;
        let n = (view.world_to_cam * vec4<f32>(cross(p1 - p0, p2 - p0), 0.0)).xyz;
        let length_n = length(n);
        let px = f32(view.x0 + i % view.width) + 0.5;
        let py = f32(view.y0 + i / view.width) + 0.5;
        // The pixel's ray in camera axes (OpenGL: -Z ahead, +Y up).
        let ray = vec3<f32>((px - view.cx) / view.fx, -(py - view.cy) / view.fy, -1.0);
        if length_n > 0.0 {
            value.y = abs(dot(n / length_n, ray)) / length(ray);
        } else {
            value.y = 0.0;
        }
    }
    out[i] = value;
}
