// The backward pass (follows radiance_common.wgsl): each hit's gradient of a loss whose
// gradient at its ray's outputs is given. Matches `Trace::backward` in
// crates/radiance/src/render.rs step for step: a sweep from back to front, carrying what
// lies behind each step (colour, depth, the distortion term) as sums of the steps already
// swept, so nothing is a difference of totals. The forward pass left the transmittance
// where the ray enters each hit, and the ray's totals.

// Two per ray: (dL/dcolour, dL/ddepth), (dL/dT, distortion weight, ascending weight, 0).
@group(0) @binding(6) var<storage, read> grads: array<vec4<f32>>;
// Three per hit: dL/d(raw density) at corners 0-3 and 4-7, (dL/dcolour, priority).
@group(0) @binding(7) var<storage, read_write> hit_grads: array<vec4<f32>>;
// The forward pass's outputs and entry transmittances (radiance_forward.wgsl).
@group(0) @binding(8) var<storage, read> outputs: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> entry_t: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let r = ray_index(group, lane);
    if r >= params.rays {
        return;
    }
    let ray = ray_of(r);
    let d_colour = grads[2u * r].xyz;
    let d_depth = grads[2u * r].w;
    let d_t = grads[2u * r + 1u].x;
    let distortion = grads[2u * r + 1u].y;
    let ascending = grads[2u * r + 1u].z;
    let totals = outputs[2u * r + 1u];
    let t_end = totals.y;
    let total_w = totals.z;
    let total_wt = totals.w;

    var behind = t_end * params.background.xyz;
    var depth_behind = 0.0;
    var suffix_w = 0.0;
    var suffix_wt = 0.0;
    var distortion_behind = 0.0;
    let first = offsets[r];
    for (var h = offsets[r + 1u]; h > first; h--) {
        let n = h - 1u;
        let t_in = entry_t[n];
        if t_in < 0.0 {
            continue;
        }
        let c = chord_of(n);
        let rgb = hits[2u * n + 1u].xyz;
        var grad_lo = vec4<f32>(0.0);
        var grad_hi = vec4<f32>(0.0);
        var grad_rgb = vec3<f32>(0.0);
        var priority = 0.0;
        var hit_w = 0.0;
        for (var k = params.samples; k > 0u; k--) {
            let at = step_at(c, k - 1u);
            let weights = weights_at(c, ray, at);
            let raw = raw_at(c, weights);
            let alpha_clamped = alpha_of(c, raw);
            let alpha = alpha_clamped.x;
            // The transmittance before this step, from the hit's entry (as the CPU
            // composites it: one product per earlier step).
            var before = t_in;
            for (var j = 0u; j + 1u < k; j++) {
                before *= 1.0 - alpha_of(c, raw_at(c, weights_at(c, ray, step_at(c, j)))).x;
            }
            let w = before * alpha;
            let keep = 1.0 - alpha;
            let step_depth = at * ray.depth_scale;
            var d_alpha = 0.0;
            if distortion != 0.0 {
                let prefix_w = total_w - suffix_w - w;
                let prefix_wt = total_wt - suffix_wt - w * at;
                let d_w = distortion * (2.0 * (at * (prefix_w - suffix_w) - (prefix_wt - suffix_wt))
                    + 2.0 / 3.0 * w * c.step);
                d_alpha += before * d_w - distortion_behind / keep;
                distortion_behind += w * d_w;
                suffix_w += w;
                suffix_wt += w * at;
            }
            grad_rgb += d_colour * w;
            d_alpha += dot(d_colour, before * rgb - behind / keep);
            behind += w * rgb;
            d_alpha += d_depth * (before * step_depth - depth_behind / keep);
            d_alpha -= d_t * t_end / keep;
            priority += abs(d_alpha * alpha);
            if alpha_clamped.y == 0.0 {
                let d_raw = d_alpha * keep * STEP_SZ_SCALE * c.step * exp_linear_11_grad(raw);
                grad_lo += d_raw * weights.lo;
                grad_hi += d_raw * weights.hi;
            }
            depth_behind += w * step_depth;
            hit_w += w;
        }
        if ascending != 0.0 {
            // SVRaster's ascending regulariser: density should not fall along the ray.
            let entry = weights_at(c, ray, c.a);
            let exit = weights_at(c, ray, c.b);
            if raw_at(c, entry) > raw_at(c, exit) {
                let scale = ascending * hit_w;
                grad_lo += scale * (entry.lo - exit.lo);
                grad_hi += scale * (entry.hi - exit.hi);
            }
        }
        hit_grads[3u * n] = grad_lo;
        hit_grads[3u * n + 1u] = grad_hi;
        hit_grads[3u * n + 2u] = vec4<f32>(grad_rgb, priority);
    }
}
