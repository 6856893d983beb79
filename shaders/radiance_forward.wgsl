// The forward pass (follows radiance_common.wgsl): each ray's colour over the
// background, expected and median depth, transmittance, and each hit's largest blending
// weight. Matches `Trace::render` in crates/radiance/src/render.rs.

// Two per ray: (colour, expected depth), (median depth or -1 when never half opaque,
// transmittance, sum of the steps' weights w, sum of w t) (the last two for the backward
// pass's distortion term).
@group(0) @binding(6) var<storage, read_write> outputs: array<vec4<f32>>;
// One per hit; hits never composited keep 0 (buffers start zeroed).
@group(0) @binding(7) var<storage, read_write> max_weight: array<f32>;
// One per hit: the transmittance where the ray enters it, -1 where it is not composited
// (skipped, or past the early stop), for the backward pass.
@group(0) @binding(8) var<storage, read_write> entry_t: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let r = ray_index(group, lane);
    if r >= params.rays {
        return;
    }
    let ray = ray_of(r);
    var t = 1.0;
    var colour = vec3<f32>(0.0);
    var depth = 0.0;
    var median = -1.0;
    var sum_w = 0.0;
    var sum_wt = 0.0;
    for (var h = offsets[r]; h < offsets[r + 1u]; h++) {
        entry_t[h] = -1.0;
        if t < EARLY_STOP_T {
            continue;
        }
        let c = chord_of(h);
        if !composited(c, ray) {
            continue;
        }
        entry_t[h] = t;
        let rgb = hits[2u * h + 1u].xyz;
        var most = 0.0;
        for (var k = 0u; k < params.samples; k++) {
            let at = step_at(c, k);
            let alpha = alpha_of(c, raw_at(c, weights_at(c, ray, at))).x;
            let w = t * alpha;
            colour += w * rgb;
            depth += w * at * ray.depth_scale;
            most = max(most, w);
            sum_w += w;
            sum_wt += w * at;
            t *= 1.0 - alpha;
            if t <= 0.5 && median < 0.0 {
                median = at * ray.depth_scale;
            }
        }
        max_weight[h] = most;
    }
    colour += t * params.background.xyz;
    outputs[2u * r] = vec4<f32>(colour, depth);
    outputs[2u * r + 1u] = vec4<f32>(median, t, sum_w, sum_wt);
}
