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

/// Where a mesh is written: its vertices, then its triangles, in as many pieces as the
/// writer likes (a large scene's mesh never has to be in memory at once), each checked
/// as it comes: positions finite, indices below the vertex count, counts as announced.
pub struct MeshSink<'a> {
    out: &'a mut dyn std::io::Write,
    crc: crc32fast::Hasher,
    bytes: u64,
    vertices: u64,
    triangles: u64,
    written_vertices: u64,
    written_triangles: u64,
}

impl<'a> MeshSink<'a> {
    pub(crate) fn new(
        out: &'a mut dyn std::io::Write,
        vertices: u64,
        triangles: u64,
    ) -> std::io::Result<MeshSink<'a>> {
        let mut sink = MeshSink {
            out,
            crc: crc32fast::Hasher::new(),
            bytes: 0,
            vertices,
            triangles,
            written_vertices: 0,
            written_triangles: 0,
        };
        sink.put(header(vertices as usize, triangles as usize).as_bytes())?;
        Ok(sink)
    }

    fn put(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.crc.update(bytes);
        self.bytes += bytes.len() as u64;
        self.out.write_all(bytes)
    }

    fn invalid(reason: String) -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, reason)
    }

    /// The next vertices (all of them come before any triangle).
    pub fn vertices(&mut self, vertices: &[[f32; 3]]) -> std::io::Result<()> {
        if self.written_triangles > 0
            || self.written_vertices + vertices.len() as u64 > self.vertices
        {
            return Err(Self::invalid(format!(
                "more than the {} mesh vertices announced, or vertices after triangles",
                self.vertices
            )));
        }
        if vertices.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Self::invalid("a mesh vertex is not finite".into()));
        }
        let bytes: Vec<u8> = vertices
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        self.written_vertices += vertices.len() as u64;
        self.put(&bytes)
    }

    /// The next triangles, as indices into the vertices.
    pub fn triangles(&mut self, triangles: &[[u32; 3]]) -> std::io::Result<()> {
        if self.written_vertices != self.vertices
            || self.written_triangles + triangles.len() as u64 > self.triangles
        {
            return Err(Self::invalid(format!(
                "triangles before all {} vertices, or more than the {} announced",
                self.vertices, self.triangles
            )));
        }
        if let Some(t) = triangles
            .iter()
            .find(|t| t.iter().any(|&i| u64::from(i) >= self.vertices))
        {
            return Err(Self::invalid(format!(
                "mesh triangle {t:?} names a vertex beyond the {} given",
                self.vertices
            )));
        }
        let mut bytes = Vec::with_capacity(triangles.len() * 13);
        for t in triangles {
            bytes.push(3);
            bytes.extend(t.iter().flat_map(|i| i.to_le_bytes()));
        }
        self.written_triangles += triangles.len() as u64;
        self.put(&bytes)
    }

    /// The file's length and CRC32, once every announced vertex and triangle came.
    pub(crate) fn finish(self) -> std::io::Result<(u64, u32)> {
        if (self.written_vertices, self.written_triangles) != (self.vertices, self.triangles) {
            return Err(Self::invalid(format!(
                "{} of {} mesh vertices and {} of {} triangles were written",
                self.written_vertices, self.vertices, self.written_triangles, self.triangles
            )));
        }
        Ok((self.bytes, self.crc.finalize()))
    }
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
