//! Wire revision 2 moved every bulk array from `bytes` to packed fixed-width numeric
//! fields with the same numbers. Packed `float` / `fixed64` / `sfixed32` encode exactly as
//! those `bytes` did, so binary clients of either revision read the other's messages:
//! checked here both ways, value for value.

use lesv_proto::revision1 as r1;
use lesv_proto::v1 as r2;
use prost::Message;

fn similarity_r2() -> r2::SimilarityResponse {
    r2::SimilarityResponse {
        chunk_index: 3,
        voxel_offset: 196_608,
        voxel_count: 3,
        total_voxels: 200_000,
        scene_voxels: 1_000_000,
        voxel_ids: vec![0, (1 << 63) | 0x1f, 2_544_047_289_928_777_737],
        centres: vec![0.5, -1.25, 3.0, f32::NAN, 1e-30, f32::MAX, 0.0, -0.0, 7.5],
        sizes: vec![0.026, 0.052, 0.104],
        scores: vec![0.9, -1.0, f32::INFINITY],
        mode: r2::ScoreMode::Relevancy as i32,
    }
}

#[test]
fn revision_2_voxel_chunks_read_as_revision_1_bytes_and_back() {
    let new = similarity_r2();
    let wire = new.encode_to_vec();
    let old = r1::SimilarityResponse::decode(&wire[..]).unwrap();
    assert_eq!(
        old.voxel_ids,
        r1::le_bytes(&new.voxel_ids, u64::to_le_bytes)
    );
    assert_eq!(old.centres, r1::le_bytes(&new.centres, f32::to_le_bytes));
    assert_eq!(old.sizes, r1::le_bytes(&new.sizes, f32::to_le_bytes));
    assert_eq!(old.scores, r1::le_bytes(&new.scores, f32::to_le_bytes));
    assert_eq!((old.chunk_index, old.voxel_count, old.mode), (3, 3, 3));
    // Byte for byte the same message, so the other way round holds too.
    assert_eq!(old.encode_to_vec(), wire);
    let back = r2::SimilarityResponse::decode(&old.encode_to_vec()[..]).unwrap();
    assert_eq!(back.voxel_ids, new.voxel_ids);
    assert_eq!(
        back.centres.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        new.centres.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn a_revision_1_transfer_request_is_read_as_numbers() {
    let points = [1.0f32, 2.0, 3.0, -4.5, 0.25, 1e6];
    let labels = [0.6f32, 0.8, 1.0, 0.0];
    let old = r1::TransferPointsRequest {
        scene: "room".into(),
        labels: Some(r1::LabelEmbeddings {
            data: r1::le_bytes(&labels, f32::to_le_bytes),
            count: 2,
            dim: 2,
        }),
        points: r1::le_bytes(&points, f32::to_le_bytes),
        k: 4,
        ..Default::default()
    };
    let new = r2::TransferPointsRequest::decode(&old.encode_to_vec()[..]).unwrap();
    assert_eq!(new.points, points);
    assert_eq!(new.labels.as_ref().unwrap().data, labels);
    assert_eq!((new.scene.as_str(), new.k), ("room", 4));

    let answer = r2::TransferPointsResponse {
        chunk_index: 1,
        point_offset: 2,
        point_count: 2,
        labels: vec![-1, 1],
        scores: vec![f32::NAN, 0.75],
        features: vec![],
        // Added after revision 2 (lesv 0.3): a revision-1 reader skips it.
        distances: vec![0.0, 0.01],
    };
    let old = r1::TransferPointsResponse::decode(&answer.encode_to_vec()[..]).unwrap();
    assert_eq!(old.labels, r1::le_bytes(&[-1i32, 1], i32::to_le_bytes));
    assert_eq!(old.scores[4..], 0.75f32.to_le_bytes());
}

/// The contrary case, so the test above could fail: a varint field (`int32`) does not
/// share the encoding, which is why the bulk fields are fixed-width.
#[test]
fn a_varint_array_would_not_have_been_compatible() {
    #[derive(Clone, PartialEq, prost::Message)]
    struct VarintLabels {
        #[prost(int32, repeated, tag = "4")]
        labels: Vec<i32>,
    }
    let wire = VarintLabels {
        labels: vec![-1, 1],
    }
    .encode_to_vec();
    let old = r1::TransferPointsResponse::decode(&wire[..]).unwrap();
    assert_ne!(old.labels, r1::le_bytes(&[-1i32, 1], i32::to_le_bytes));
    assert_eq!(old.labels.len(), 11, "varint -1 is 10 bytes, 1 is one");
}
