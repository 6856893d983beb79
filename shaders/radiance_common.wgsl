// What the forward and backward radiance kernels share (each is this file followed by
// its own, see crates/radiance/src/gpu.rs). One invocation per ray walks the ray's hits
// front to back exactly as the CPU does (crates/radiance/src/render.rs, after SVRaster's
// forward.cu): `samples` equal steps per chord, density `exp_linear_11` of the trilinear
// interpolation of the 8 corner parameters, alpha `1 - exp(-100 step density)` clamped
// to MAX_ALPHA, chords under MIN_ALPHA skipped, stop once T < EARLY_STOP_T.

struct Params {
    rays: u32,
    samples: u32,
    groups_x: u32,
    _pad: u32,
    background: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
// Two per ray: (origin, depth_scale), (unit direction, 0).
@group(0) @binding(1) var<storage, read> rays: array<vec4<f32>>;
// Ray r's hits are offsets[r] .. offsets[r + 1].
@group(0) @binding(2) var<storage, read> offsets: array<u32>;
// Two per hit: (voxel as bits, entry a, exit b, 0), (colour shown to the ray, 0).
@group(0) @binding(3) var<storage, read> hits: array<vec4<f32>>;
// One per voxel: (centre, edge).
@group(0) @binding(4) var<storage, read> boxes: array<vec4<f32>>;
// Two per voxel: raw density at corners 0-3 (x = 0) and 4-7 (x = 1); corner i sits at
// (i >> 2 & 1, i >> 1 & 1, i & 1).
@group(0) @binding(5) var<storage, read> density: array<vec4<f32>>;

const STEP_SZ_SCALE: f32 = 100.0;
const MAX_ALPHA: f32 = 0.99999;
const MIN_ALPHA: f32 = 0.00001;
const EARLY_STOP_T: f32 = 0.0001;

fn exp_linear_11(x: f32) -> f32 {
    if x > 1.1 {
        return x;
    }
    return exp(0.9090909 * x - 0.9046898);
}

fn exp_linear_11_grad(x: f32) -> f32 {
    if x > 1.1 {
        return 1.0;
    }
    return 0.9090909 * exp(0.9090909 * x - 0.9046898);
}

// Trilinear weights of corners 0-3 and 4-7.
struct Corners {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

// The ray's chord through one hit's voxel.
struct Chord {
    voxel: u32,
    a: f32,
    b: f32,
    // Step length (metres).
    step: f32,
    // The voxel's lowest corner, and its edge.
    corner: vec3<f32>,
    size: f32,
}

struct RayOf {
    origin: vec3<f32>,
    dir: vec3<f32>,
    depth_scale: f32,
}

fn ray_index(group: vec3<u32>, lane: u32) -> u32 {
    return (group.y * params.groups_x + group.x) * 64u + lane;
}

fn ray_of(r: u32) -> RayOf {
    let head = rays[2u * r];
    return RayOf(head.xyz, rays[2u * r + 1u].xyz, head.w);
}

fn chord_of(h: u32) -> Chord {
    let hit = hits[2u * h];
    let voxel = bitcast<u32>(hit.x);
    let cube = boxes[voxel];
    let step = (hit.z - hit.y) / f32(params.samples);
    return Chord(voxel, hit.y, hit.z, step, cube.xyz - vec3<f32>(0.5 * cube.w), cube.w);
}

fn weights_at(c: Chord, ray: RayOf, t: f32) -> Corners {
    let q = (ray.origin + t * ray.dir - c.corner) / c.size;
    let yz = vec4<f32>(1.0 - q.y, 1.0 - q.y, q.y, q.y) * vec4<f32>(1.0 - q.z, q.z, 1.0 - q.z, q.z);
    return Corners(yz * (1.0 - q.x), yz * q.x);
}

fn raw_at(c: Chord, w: Corners) -> f32 {
    return dot(density[2u * c.voxel], w.lo) + dot(density[2u * c.voxel + 1u], w.hi);
}

// Where step k of a chord samples.
fn step_at(c: Chord, k: u32) -> f32 {
    return c.a + (f32(k) + 0.5) * c.step;
}

// Whether the chord adds enough alpha to be composited (SVRaster's MIN_ALPHA skip).
fn composited(c: Chord, ray: RayOf) -> bool {
    var optical = 0.0;
    for (var k = 0u; k < params.samples; k++) {
        let raw = raw_at(c, weights_at(c, ray, step_at(c, k)));
        optical += STEP_SZ_SCALE * c.step * exp_linear_11(raw);
    }
    return 1.0 - exp(-optical) >= MIN_ALPHA;
}

// One step's alpha (clamped) and whether the clamp acted.
fn alpha_of(c: Chord, raw: f32) -> vec2<f32> {
    let alpha = 1.0 - exp(-STEP_SZ_SCALE * c.step * exp_linear_11(raw));
    return vec2<f32>(min(alpha, MAX_ALPHA), select(0.0, 1.0, alpha > MAX_ALPHA));
}
