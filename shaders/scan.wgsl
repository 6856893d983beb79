// Similarity scan: dot products of stored voxel features with up to MAX_QUERIES query
// rows, one invocation per voxel. Matches crates/query/src/kernel.rs.
//
// Features arrive packed in u32 words, each row padded to a whole number of words:
//   encoding 0 (f16):  two halves per word (low half first), decoded by unpack2x16float;
//   encoding 1 (int8): four codes per word (lowest byte first), sign-extended with
//                      extractBits, times scales[voxel] / 127.
// Output: out[voxel * queries + j], f32.

const MAX_QUERIES: u32 = 8u;

struct Params {
    rows: u32,          // voxels in this segment
    words_per_row: u32, // u32 words per stored row
    queries: u32,       // query rows (<= MAX_QUERIES)
    encoding: u32,      // 0 = f16, 1 = int8
    groups_x: u32,      // workgroups along x (the grid is 2D past 65535 groups)
    dim_padded: u32,    // floats per query row (words_per_row * 2 or * 4)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> features: array<u32>;
@group(0) @binding(2) var<storage, read> scales: array<f32>;
@group(0) @binding(3) var<storage, read> query_rows: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) group: vec3<u32>, @builtin(local_invocation_index) lane: u32) {
    let voxel = (group.y * params.groups_x + group.x) * 64u + lane;
    if voxel >= params.rows {
        return;
    }
    var acc: array<f32, MAX_QUERIES>;
    for (var j = 0u; j < MAX_QUERIES; j++) {
        acc[j] = 0.0;
    }
    let base = voxel * params.words_per_row;
    let q = params.queries;
    if params.encoding == 0u {
        for (var w = 0u; w < params.words_per_row; w++) {
            let pair = unpack2x16float(features[base + w]);
            let at = 2u * w;
            for (var j = 0u; j < q; j++) {
                let o = j * params.dim_padded + at;
                acc[j] += pair.x * query_rows[o] + pair.y * query_rows[o + 1u];
            }
        }
    } else {
        for (var w = 0u; w < params.words_per_row; w++) {
            let word = bitcast<i32>(features[base + w]);
            let c = vec4<f32>(
                f32(extractBits(word, 0u, 8u)),
                f32(extractBits(word, 8u, 8u)),
                f32(extractBits(word, 16u, 8u)),
                f32(extractBits(word, 24u, 8u)),
            );
            let at = 4u * w;
            for (var j = 0u; j < q; j++) {
                let o = j * params.dim_padded + at;
                acc[j] += dot(c, vec4<f32>(query_rows[o], query_rows[o + 1u], query_rows[o + 2u], query_rows[o + 3u]));
            }
        }
        let step = scales[voxel] / 127.0;
        for (var j = 0u; j < q; j++) {
            acc[j] *= step;
        }
    }
    for (var j = 0u; j < q; j++) {
        out[voxel * q + j] = acc[j];
    }
}
