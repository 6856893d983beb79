//! The scene's mesh, assembled without holding it: each tile's owned part goes to a
//! scratch file as its geometry finishes; at the end the vertices are sorted by id once
//! (20 bytes each) and the triangles are streamed into the volume's mesh file tile by
//! tile, mapped from vertex ids to indices. Keeping the tiles' meshes in memory instead
//! nearly tripled the peak memory of a 20-tile fusion (195 against 69 MiB). A scene of
//! one tile writes its mesh into the volume as soon as it is made instead.

use lesv_geometry::{Corner, IndexedPart, Mesh, OwnedPart};
use lesv_volume::{MeshSink, VolumeWriter};
use rayon::prelude::*;

use crate::FusionError;
use crate::frames::Scratch;

/// Triangles mapped and written per step of the final pass.
const TRIANGLES_PER_STEP: usize = 1 << 16;

struct SpilledPart {
    offset: u64,
    vertices: usize,
    triangles: usize,
}

pub(crate) struct MeshSpill {
    scratch: Scratch,
    parts: Vec<SpilledPart>,
    /// A scene of one tile writes its mesh into the volume as soon as it is made, joined
    /// on its own (`Mesh::owned_indexed`): nothing comes after it to join, spilling it and
    /// reading it back was a third of the room's fusing stage, and its sync then overlaps
    /// the fusion instead of holding up the publish. Its counts, once written.
    written: Option<(u64, u64)>,
    one_tile: bool,
}

impl MeshSpill {
    /// For a scene of `tiles` tiles.
    pub fn new(scratch_dir: Option<&std::path::Path>, tiles: usize) -> MeshSpill {
        MeshSpill {
            scratch: Scratch::new(scratch_dir),
            parts: Vec::new(),
            written: None,
            one_tile: tiles == 1,
        }
    }

    /// Takes one tile's mesh: the part whose cells `owns` says are the tile's. In a
    /// scene of one tile that is the scene's mesh, written into `writer` now.
    pub fn add(
        &mut self,
        mesh: &Mesh,
        owns: impl Fn(Corner) -> bool + Sync,
        writer: &mut VolumeWriter,
    ) -> Result<(), FusionError> {
        if !self.one_tile {
            return self.spill(&mesh.owned_part(owns));
        }
        if self.written.is_some() {
            return Err(FusionError::Invalid(
                "a scene of one tile gave a second tile mesh".into(),
            ));
        }
        let part = (mesh.owned_indexed(owns)).map_err(|id| FusionError::Invalid(no_owner(id)))?;
        let IndexedPart {
            vertices,
            triangles,
            ..
        } = part;
        let counts = (vertices.len() as u64, triangles.len() as u64);
        writer.write_mesh_with(counts.0, counts.1, &mut |sink: &mut MeshSink<'_>| {
            sink.vertices(&vertices)?;
            for piece in triangles.chunks(TRIANGLES_PER_STEP) {
                sink.triangles(piece)?;
            }
            Ok(())
        })?;
        self.written = Some(counts);
        Ok(())
    }

    fn spill(&mut self, part: &OwnedPart) -> Result<(), FusionError> {
        let mut vertices = Vec::with_capacity(part.vertices.len() * 20);
        for (id, p) in &part.vertices {
            vertices.extend(id.to_le_bytes());
            vertices.extend(p.iter().flat_map(|v| v.to_le_bytes()));
        }
        let triangles: Vec<u8> = part
            .triangles
            .iter()
            .flatten()
            .flat_map(|id| id.to_le_bytes())
            .collect();
        let offset = self.scratch.append(&[&vertices, &triangles])?;
        self.parts.push(SpilledPart {
            offset,
            vertices: part.vertices.len(),
            triangles: part.triangles.len(),
        });
        Ok(())
    }

    fn read(&self, offset: u64, len: usize) -> Result<Vec<u8>, FusionError> {
        let mut bytes = vec![0u8; len];
        self.scratch.read(offset, &mut bytes)?;
        Ok(bytes)
    }

    /// Joins the parts into `writer`'s mesh (a scene of one tile wrote its own already);
    /// returns its vertex and triangle counts.
    pub fn write_into(self, writer: &mut VolumeWriter) -> Result<(u64, u64), FusionError> {
        if let Some(counts) = self.written {
            return Ok(counts);
        }
        let mut vertices: Vec<(u64, [f32; 3])> =
            Vec::with_capacity(self.parts.iter().map(|p| p.vertices).sum());
        for part in &self.parts {
            let bytes = self.read(part.offset, part.vertices * 20)?;
            vertices.extend(bytes.chunks_exact(20).map(|c| {
                let id = u64::from_le_bytes(c[..8].try_into().unwrap());
                let p = std::array::from_fn(|a| {
                    f32::from_le_bytes(c[8 + 4 * a..12 + 4 * a].try_into().unwrap())
                });
                (id, p)
            }));
        }
        let ids = sort_by_id(&mut vertices);
        let triangles: u64 = self.parts.iter().map(|p| p.triangles as u64).sum();
        let counts = (ids.len() as u64, triangles);
        let mut vertices = Some(vertices);
        writer.write_mesh_with(counts.0, counts.1, &mut |sink: &mut MeshSink<'_>| {
            // Positions go out in pieces, and the sorted pairs are freed before the
            // triangles are read back.
            let sorted = vertices.take().unwrap_or_default();
            for piece in sorted.chunks(TRIANGLES_PER_STEP) {
                let positions: Vec<[f32; 3]> = piece.iter().map(|&(_, p)| p).collect();
                sink.vertices(&positions)?;
            }
            drop(sorted);
            for part in &self.parts {
                let start = part.offset + part.vertices as u64 * 20;
                for first in (0..part.triangles).step_by(TRIANGLES_PER_STEP) {
                    let n = TRIANGLES_PER_STEP.min(part.triangles - first);
                    let bytes = self
                        .read(start + first as u64 * 24, n * 24)
                        .map_err(std::io::Error::other)?;
                    let piece: Vec<[u64; 3]> = bytes
                        .chunks_exact(24)
                        .map(|c| {
                            std::array::from_fn(|a| {
                                u64::from_le_bytes(c[8 * a..8 * a + 8].try_into().unwrap())
                            })
                        })
                        .collect();
                    let mapped = indices_of(&ids, &piece)?;
                    sink.triangles(&mapped)?;
                }
            }
            Ok(())
        })?;
        Ok(counts)
    }
}

/// The triangles with each vertex id replaced by its index in `ids` (sorted), in
/// parallel; an error names an id that is not there.
fn indices_of(ids: &[u64], triangles: &[[u64; 3]]) -> std::io::Result<Vec<[u32; 3]>> {
    triangles
        .par_iter()
        .map(|t| {
            let index = |id: u64| {
                (ids.binary_search(&id).map(|i| i as u32))
                    .map_err(|_| std::io::Error::other(no_owner(id)))
            };
            Ok([index(t[0])?, index(t[1])?, index(t[2])?])
        })
        .collect()
}

fn no_owner(id: u64) -> String {
    format!("a triangle names vertex {id:#x}, which no tile owns")
}

/// Sorts `vertices` by id, each id once (a vertex shared by tiles comes from each), and
/// returns the ids in that order.
fn sort_by_id(vertices: &mut Vec<(u64, [f32; 3])>) -> Vec<u64> {
    vertices.par_sort_unstable_by_key(|&(id, _)| id);
    vertices.dedup_by_key(|&mut (id, _)| id);
    vertices.iter().map(|&(id, _)| id).collect()
}
