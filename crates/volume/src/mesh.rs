//! The optional stored surface (`manifest.json` "mesh", FORMAT.md): fusion's mesh of the
//! TSDF's zero level set, kept because the voxels alone (a one-voxel shell around the
//! surface) cannot give it back. A binary little-endian PLY that MeshLab or Open3D open
//! as it is, in one exact layout so that reading it back is a strict check, not a parser.

use std::path::Path;

use super::error::{Result, VolumeError};
use super::manifest::MeshEntry;

/// A triangle mesh, vertices in world metres.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StoredMesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

fn header(vertices: usize, triangles: usize) -> String {
    format!(
        "ply\nformat binary_little_endian 1.0\ncomment lesv volume mesh\nelement vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\nelement face {triangles}\nproperty list uchar uint vertex_indices\nend_header\n"
    )
}

pub(crate) fn encode(vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> Result<Vec<u8>> {
    if let Some(t) = triangles
        .iter()
        .find(|t| t.iter().any(|&i| i as usize >= vertices.len()))
    {
        return Err(VolumeError::InvalidInput(format!(
            "mesh triangle {t:?} names a vertex beyond the {} given",
            vertices.len()
        )));
    }
    if vertices.iter().flatten().any(|v| !v.is_finite()) {
        return Err(VolumeError::InvalidInput(
            "a mesh vertex is not finite".into(),
        ));
    }
    let head = header(vertices.len(), triangles.len());
    let mut out = Vec::with_capacity(head.len() + vertices.len() * 12 + triangles.len() * 13);
    out.extend_from_slice(head.as_bytes());
    out.extend(vertices.iter().flatten().flat_map(|v| v.to_le_bytes()));
    for t in triangles {
        out.push(3);
        out.extend(t.iter().flat_map(|i| i.to_le_bytes()));
    }
    Ok(out)
}

pub(crate) fn decode(bytes: &[u8], entry: &MeshEntry, path: &Path) -> Result<StoredMesh> {
    let bad = |reason: String| VolumeError::MalformedShard {
        path: path.into(),
        reason,
    };
    let (n, m) = (entry.vertices as usize, entry.triangles as usize);
    let head = header(n, m);
    let body = bytes.strip_prefix(head.as_bytes()).ok_or_else(|| {
        bad(format!(
            "not the mesh of {n} vertices and {m} triangles the manifest lists"
        ))
    })?;
    if body.len() as u64 != entry.vertices * 12 + entry.triangles * 13 {
        return Err(bad(format!(
            "{} bytes of mesh data, expected {}",
            body.len(),
            n * 12 + m * 13
        )));
    }
    let (xyz, faces) = body.split_at(n * 12);
    let vertices = xyz
        .chunks_exact(12)
        .map(|c| {
            std::array::from_fn(|a| f32::from_le_bytes(c[4 * a..4 * a + 4].try_into().unwrap()))
        })
        .collect();
    let mut triangles = Vec::with_capacity(m);
    for face in faces.chunks_exact(13) {
        let t: [u32; 3] = std::array::from_fn(|a| {
            u32::from_le_bytes(face[1 + 4 * a..5 + 4 * a].try_into().unwrap())
        });
        if face[0] != 3 || t.iter().any(|&i| i as usize >= n) {
            return Err(bad(format!(
                "face {} is not a triangle of listed vertices",
                triangles.len()
            )));
        }
        triangles.push(t);
    }
    Ok(StoredMesh {
        vertices,
        triangles,
    })
}
