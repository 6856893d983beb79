// One fusion step: every voxel of a batch against one frame. Matches the CPU loop in
// crates/fusion/src/backend.rs (`fuse_frame`): project the voxel centre, look up the depth
// under it (times the view's fitted scale), weight w = exp(-(z - d)^2 / (2 beta^2)) (or
// 1), times the mesh-depth confidence, then accumulate w * bilinear(feature map), w * rgb
// and w. Edge-aware taps (crates/fusion/src/taps.rs) weight each bilinear tap by its
// cell's depth agreement with z and renormalise. One invocation per voxel owns that
// voxel's sums, so frames accumulate in order: deterministic.

struct Frame {
    world_to_cam: mat4x4<f32>,
    fx: f32, fy: f32, cx: f32, cy: f32,
    image_w: u32, image_h: u32,
    depth_w: u32, depth_h: u32,
    map_w: u32, map_h: u32,
    rgb_w: u32, rgb_h: u32,
    dim: u32,
    voxels: u32,
    groups_x: u32,
    depth_weight: u32,       // 0: w = 1 (ablation)
    has_confidence: u32,
    inv_two_beta_sq: f32,
    depth_scale: f32,
    edge_aware_taps: u32,
}

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> centres: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
@group(0) @binding(3) var<storage, read> confidence: array<f32>;
// The frame's f16 feature map, two values per word (the lower half first), as the
// CPU holds it: half the upload of f32.
@group(0) @binding(4) var<storage, read> feature_map: array<u32>;
@group(0) @binding(5) var<storage, read> rgb: array<u32>;
@group(0) @binding(6) var<storage, read_write> feature_sums: array<f32>;
@group(0) @binding(7) var<storage, read_write> colour_weight_sums: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> taken: atomic<u32>;
// Each feature cell's (min, max) depth; (max f32, -max f32) for a cell without depth.
@group(0) @binding(9) var<storage, read> cell_depths: array<vec2<f32>>;

// Feature value j of the map, widened exactly.
fn feature(j: u32) -> f32 {
    let pair = unpack2x16float(feature_map[j >> 1u]);
    return select(pair.x, pair.y, (j & 1u) == 1u);
}

// How far z lies outside a cell's depth range (scaled by the view's scale); 0 inside or
// for a cell without depth.
fn tap_gap(cell: u32, z: f32) -> f32 {
    let range = cell_depths[cell];
    if range.x > range.y {
        return 0.0;
    }
    return max(max(range.x * frame.depth_scale - z, z - range.y * frame.depth_scale), 0.0);
}

// Nearest sample of a width x height raster covering the image; -1 outside.
fn raster_index(u: f32, v: f32, width: u32, height: u32) -> i32 {
    let x = floor(u * f32(width) / f32(frame.image_w));
    let y = floor(v * f32(height) / f32(frame.image_h));
    if x < 0.0 || y < 0.0 || x >= f32(width) || y >= f32(height) {
        return -1;
    }
    return i32(u32(y) * width + u32(x));
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let voxel = (group.y * frame.groups_x + group.x) * 64u + lane;
    if voxel >= frame.voxels {
        return;
    }
    let cam = frame.world_to_cam * vec4<f32>(centres[voxel].xyz, 1.0);
    let z = -cam.z; // OpenGL: the camera looks down -Z
    if z <= 1e-9 {
        return;
    }
    let u = frame.fx * cam.x / z + frame.cx;
    let v = frame.cy - frame.fy * cam.y / z;
    if !(u >= 0.0 && v >= 0.0 && u < f32(frame.image_w) && v < f32(frame.image_h)) {
        return;
    }
    let pixel = raster_index(u, v, frame.depth_w, frame.depth_h);
    if pixel < 0 {
        return;
    }
    // Invalid depth arrives as the largest f32 (shaders may assume no NaN exists).
    let raw = depth[pixel];
    if raw >= 3.0e38 {
        return;
    }
    let surface = raw * frame.depth_scale;
    var w = 1.0;
    if frame.depth_weight != 0u {
        let d = z - surface;
        w = exp(-d * d * frame.inv_two_beta_sq);
    }
    if frame.has_confidence != 0u {
        w *= confidence[pixel];
    }
    if w < 1e-8 {
        return;
    }
    // Bilinear taps of the feature map (cell centres at half-integers).
    let fx = clamp(u * f32(frame.map_w) / f32(frame.image_w) - 0.5, 0.0, f32(frame.map_w - 1u));
    let fy = clamp(v * f32(frame.map_h) / f32(frame.image_h) - 0.5, 0.0, f32(frame.map_h - 1u));
    let x0 = u32(floor(fx));
    let y0 = u32(floor(fy));
    let x1 = min(x0 + 1u, frame.map_w - 1u);
    let y1 = min(y0 + 1u, frame.map_h - 1u);
    let tx = fx - f32(x0);
    let ty = fy - f32(y0);
    let cells = vec4<u32>(y0 * frame.map_w + x0, y0 * frame.map_w + x1,
                          y1 * frame.map_w + x0, y1 * frame.map_w + x1);
    var taps = vec4<f32>((1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty);
    if frame.edge_aware_taps != 0u {
        var agreed = taps;
        for (var t = 0u; t < 4u; t++) {
            let gap = tap_gap(cells[t], z);
            agreed[t] *= exp(-gap * gap * frame.inv_two_beta_sq);
        }
        let sum = agreed.x + agreed.y + agreed.z + agreed.w;
        if sum >= 1e-3 {
            taps = agreed / sum;
        }
    }
    let w00 = taps.x * w;
    let w01 = taps.y * w;
    let w10 = taps.z * w;
    let w11 = taps.w * w;
    let d = frame.dim;
    let a = cells.x * d;
    let b = cells.y * d;
    let c = cells.z * d;
    let e = cells.w * d;
    let out = voxel * d;
    for (var i = 0u; i < d; i++) {
        feature_sums[out + i] += w00 * feature(a + i) + w01 * feature(b + i)
            + w10 * feature(c + i) + w11 * feature(e + i);
    }
    var cw = colour_weight_sums[voxel];
    let at = raster_index(u, v, frame.rgb_w, frame.rgb_h);
    if at >= 0 {
        let p = rgb[at];
        cw += vec4<f32>(w * f32(p & 255u), w * f32((p >> 8u) & 255u), w * f32((p >> 16u) & 255u), 0.0);
    }
    cw.w += w;
    colour_weight_sums[voxel] = cw;
    atomicAdd(&taken, 1u);
}
