//! Wire benchmark: `cargo bench -p lesv-proto --bench wire`.
//!
//! What revision 2's numeric fields cost against revision 1's packed `bytes`, side by
//! side in one run: one Similarity chunk of 65 536 voxels (the default chunk) and one
//! TransferPoints request of 65 536 points, each from typed arrays to the wire and back
//! to typed arrays (revision 1 needs a little-endian conversion at both ends, revision 2
//! none). Also the sizes of the alternatives not taken: varint `uint64` ids, and a render
//! band's colour as numbers instead of bytes. Best of 20 runs.

use std::time::Instant;

use lesv_proto::revision1 as r1;
use lesv_proto::v1 as r2;
use prost::Message;

const N: usize = 65_536;
const RUNS: usize = 20;

fn best_of(mut f: impl FnMut()) -> f64 {
    (0..RUNS)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn from_le<const W: usize, T>(bytes: &[u8], from: impl Fn([u8; W]) -> T) -> Vec<T> {
    bytes
        .chunks_exact(W)
        .map(|b| from(b.try_into().unwrap()))
        .collect()
}

/// A deterministic pseudo-random stream (splitmix64), so both revisions carry the same data.
fn stream(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

fn main() {
    let mut next = stream(7);
    let unit = |r: u64| (r >> 40) as f32 / (1u64 << 24) as f32;
    // Voxel keys as crates/volume/src/key.rs writes them: a 57-bit Morton code (19 bits
    // an axis, whatever the level), then 5 bits of level.
    let ids: Vec<u64> = (0..N).map(|_| ((next() >> 7) << 5) | 12).collect();
    let centres: Vec<f32> = (0..3 * N).map(|_| 5.0 * unit(next())).collect();
    let sizes = vec![0.026f32; N];
    let scores: Vec<f32> = (0..N).map(|_| unit(next())).collect();

    let typed = || r2::SimilarityResponse {
        voxel_count: N as u32,
        voxel_ids: ids.clone(),
        centres: centres.clone(),
        sizes: sizes.clone(),
        scores: scores.clone(),
        ..Default::default()
    };
    let bytes = || r1::SimilarityResponse {
        voxel_count: N as u32,
        voxel_ids: r1::le_bytes(&ids, u64::to_le_bytes),
        centres: r1::le_bytes(&centres, f32::to_le_bytes),
        sizes: r1::le_bytes(&sizes, f32::to_le_bytes),
        scores: r1::le_bytes(&scores, f32::to_le_bytes),
        ..Default::default()
    };
    let wire2 = typed().encode_to_vec();
    let wire1 = bytes().encode_to_vec();
    assert_eq!(wire1, wire2, "the revisions' encodings differ");

    let encode2 = best_of(|| drop(std::hint::black_box(typed().encode_to_vec())));
    let encode1 = best_of(|| drop(std::hint::black_box(bytes().encode_to_vec())));
    let decode2 = best_of(|| {
        let m = r2::SimilarityResponse::decode(&wire2[..]).unwrap();
        std::hint::black_box((m.voxel_ids, m.centres, m.sizes, m.scores));
    });
    let decode1 = best_of(|| {
        let m = r1::SimilarityResponse::decode(&wire1[..]).unwrap();
        std::hint::black_box((
            from_le(&m.voxel_ids, u64::from_le_bytes),
            from_le(&m.centres, f32::from_le_bytes),
            from_le(&m.sizes, f32::from_le_bytes),
            from_le(&m.scores, f32::from_le_bytes),
        ));
    });
    println!(
        "Similarity chunk, {N} voxels: {} bytes on the wire in both revisions",
        wire2.len()
    );
    let per_voxel = |s: f64| s * 1e9 / N as f64;
    println!(
        "  encode from typed arrays: numeric {:.2} ns/voxel, bytes {:.2} ns/voxel ({:.2}x)",
        per_voxel(encode2),
        per_voxel(encode1),
        encode2 / encode1
    );
    println!(
        "  decode to typed arrays:   numeric {:.2} ns/voxel, bytes {:.2} ns/voxel ({:.2}x)",
        per_voxel(decode2),
        per_voxel(decode1),
        decode2 / decode1
    );

    // TransferPoints: the client's xyz up.
    let points: Vec<f32> = (0..3 * N).map(|_| 5.0 * unit(next())).collect();
    let request2 = r2::TransferPointsRequest {
        points: points.clone(),
        ..Default::default()
    };
    let wire = request2.encode_to_vec();
    let up2 = best_of(|| {
        let m = r2::TransferPointsRequest::decode(&request2.encode_to_vec()[..]).unwrap();
        std::hint::black_box(m.points);
    });
    let up1 = best_of(|| {
        let m = r1::TransferPointsRequest {
            points: r1::le_bytes(&points, f32::to_le_bytes),
            ..Default::default()
        };
        let m = r1::TransferPointsRequest::decode(&m.encode_to_vec()[..]).unwrap();
        std::hint::black_box(from_le(&m.points, f32::from_le_bytes));
    });
    println!(
        "TransferPoints request, {N} points ({} bytes): encode + decode numeric {:.2} ns/point, bytes {:.2} ns/point ({:.2}x)",
        wire.len(),
        up2 * 1e9 / N as f64,
        up1 * 1e9 / N as f64,
        up2 / up1
    );

    // Alternatives not taken.
    #[derive(Clone, PartialEq, prost::Message)]
    struct VarintIds {
        #[prost(uint64, repeated, tag = "6")]
        voxel_ids: Vec<u64>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    struct NumericColour {
        #[prost(uint32, repeated, tag = "6")]
        colour: Vec<u32>,
    }
    let varint = VarintIds {
        voxel_ids: ids.clone(),
    }
    .encoded_len();
    println!(
        "  ids as varint uint64: {varint} bytes, fixed64: {} ({:.2}x)",
        8 * N + 4,
        varint as f64 / (8 * N + 4) as f64
    );
    // A 512 x 512 band of a rendered room: channels spread over 0..255.
    let colour: Vec<u8> = (0..512 * 512 * 3).map(|_| (next() >> 56) as u8).collect();
    let as_numbers = NumericColour {
        colour: colour.iter().map(|&c| c as u32).collect(),
    }
    .encoded_len();
    println!(
        "Render colour, 512 x 512 pixels: bytes {} B, repeated uint32 {as_numbers} B ({:.2}x)",
        colour.len() + 5,
        as_numbers as f64 / (colour.len() + 5) as f64
    );
}
