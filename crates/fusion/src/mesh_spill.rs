//! The scene's mesh, assembled without holding it: each tile's owned part goes to a
//! scratch file as its geometry finishes, its vertices in id order; at the end the parts'
//! vertices are merged in id order twice, a piece of each part at a time (once for the
//! ids alone, 8 bytes a vertex, once to stream the positions into the volume's mesh
//! file), and the triangles are streamed after them tile by tile, mapped from vertex ids
//! to indices. Keeping the tiles' meshes in memory instead nearly tripled the peak
//! memory of a 20-tile fusion (195 against 69 MiB); sorting all the parts' (id, position)
//! pairs at once (32 bytes a vertex with the ids) was the 8x room's peak. A scene of one
//! tile writes its mesh into the volume as soon as it is made instead.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use lesv_geometry::{Corner, IndexedPart, Mesh, OwnedPart};
use lesv_scene::SceneError;
use lesv_volume::{MeshSink, VolumeWriter};
use rayon::prelude::*;

use crate::FusionError;
use crate::frames::Scratch;

/// Triangles mapped and written per step of the final pass.
const TRIANGLES_PER_STEP: usize = 1 << 16;

/// A spilled vertex: its id (u64) and position (3 x f32), little-endian.
const VERTEX_BYTES: usize = 20;

/// Vertices read from each part at a time while the parts are merged.
const VERTICES_PER_READ: usize = 1 << 12;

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
            return self.spill(mesh.owned_part(owns));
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

    fn spill(&mut self, mut part: OwnedPart) -> Result<(), FusionError> {
        // In id order, as the final merge reads them (surface nets' parts mostly are).
        if !part.vertices.is_sorted_by_key(|&(id, _)| id) {
            part.vertices.par_sort_unstable_by_key(|&(id, _)| id);
        }
        let mut vertices = Vec::with_capacity(part.vertices.len() * VERTEX_BYTES);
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

    fn read(&self, offset: u64, len: usize) -> Result<Vec<u8>, SceneError> {
        let mut bytes = vec![0u8; len];
        self.scratch.read(offset, &mut bytes)?;
        Ok(bytes)
    }

    /// Calls `each(id, position)` for the parts' vertices in id order, each id once: a
    /// vertex that several tiles hold comes from the first of them. A failed read of the
    /// scratch file is `E` by `wrap` (the caller's error: the mesh sink's is `io::Error`).
    fn merge_vertices<E>(
        &self,
        wrap: impl Fn(SceneError) -> E,
        each: &mut dyn FnMut(u64, [f32; 3]) -> Result<(), E>,
    ) -> Result<(), E> {
        let mut parts: Vec<PartVertices> = (self.parts.iter())
            .map(|part| PartVertices {
                spill: self,
                next: part.offset,
                left: part.vertices,
                bytes: Vec::new(),
                piece: Vec::new(),
                at: 0,
            })
            .collect();
        // (id, part): of equal ids the first part's comes out first.
        let mut heads = BinaryHeap::with_capacity(parts.len());
        for (i, part) in parts.iter_mut().enumerate() {
            if let Some((id, _)) = part.head().map_err(&wrap)? {
                heads.push(Reverse((id, i)));
            }
        }
        let mut last = None;
        while let Some(Reverse((id, i))) = heads.pop() {
            let part = &mut parts[i];
            let (_, position) = part
                .head()
                .map_err(&wrap)?
                .expect("a part in the heap has a head");
            part.at += 1;
            if last != Some(id) {
                each(id, position)?;
                last = Some(id);
            }
            if let Some((next, _)) = part.head().map_err(&wrap)? {
                heads.push(Reverse((next, i)));
            }
        }
        Ok(())
    }

    /// Joins the parts into `writer`'s mesh (a scene of one tile wrote its own already);
    /// returns its vertex and triangle counts.
    pub fn write_into(self, writer: &mut VolumeWriter) -> Result<(u64, u64), FusionError> {
        if let Some(counts) = self.written {
            return Ok(counts);
        }
        // The ids first (the mesh's header needs the count; the triangles, the ids).
        let mut ids: Vec<u64> = Vec::with_capacity(self.parts.iter().map(|p| p.vertices).sum());
        self.merge_vertices(FusionError::Scene, &mut |id, _| {
            ids.push(id);
            Ok(())
        })?;
        ids.shrink_to_fit();
        let triangles: u64 = self.parts.iter().map(|p| p.triangles as u64).sum();
        let counts = (ids.len() as u64, triangles);
        writer.write_mesh_with(counts.0, counts.1, &mut |sink: &mut MeshSink<'_>| {
            let mut positions = Vec::with_capacity(TRIANGLES_PER_STEP);
            self.merge_vertices(std::io::Error::other, &mut |_, position| {
                positions.push(position);
                if positions.len() == TRIANGLES_PER_STEP {
                    sink.vertices(&positions)?;
                    positions.clear();
                }
                Ok(())
            })?;
            sink.vertices(&positions)?;
            for part in &self.parts {
                let start = part.offset + (part.vertices * VERTEX_BYTES) as u64;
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

/// One spilled part's vertices, read a piece at a time.
struct PartVertices<'a> {
    spill: &'a MeshSpill,
    /// Where the next unread vertex starts in the scratch file.
    next: u64,
    /// Vertices not yet read.
    left: usize,
    /// The piece as read, kept for the next read (one buffer a part, not one a piece).
    bytes: Vec<u8>,
    piece: Vec<(u64, [f32; 3])>,
    /// The piece's next vertex.
    at: usize,
}

impl PartVertices<'_> {
    /// The next vertex, reading the part's next piece first when this one is done.
    fn head(&mut self) -> Result<Option<(u64, [f32; 3])>, SceneError> {
        if self.at == self.piece.len() {
            if self.left == 0 {
                return Ok(None);
            }
            let n = self.left.min(VERTICES_PER_READ);
            self.bytes.resize(n * VERTEX_BYTES, 0);
            self.spill.scratch.read(self.next, &mut self.bytes)?;
            self.piece.clear();
            self.piece
                .extend(self.bytes.chunks_exact(VERTEX_BYTES).map(|c| {
                    let id = u64::from_le_bytes(c[..8].try_into().unwrap());
                    let p = std::array::from_fn(|a| {
                        f32::from_le_bytes(c[8 + 4 * a..12 + 4 * a].try_into().unwrap())
                    });
                    (id, p)
                }));
            self.at = 0;
            self.left -= n;
            self.next += (n * VERTEX_BYTES) as u64;
        }
        Ok(Some(self.piece[self.at]))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_merge_in_id_order_each_id_once_from_the_first_part_that_holds_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut spill = MeshSpill::new(Some(dir.path()), 3);
        // Part 0 sorted, past one read's piece; part 1 unsorted and sharing ids with
        // part 0 (at other positions, to see whose is kept); part 2 empty.
        let big = 3 * VERTICES_PER_READ + 17;
        let part = |ids: &mut dyn Iterator<Item = u64>, tag: f32| OwnedPart {
            vertices: ids.map(|id| (id, [id as f32, tag, 0.0])).collect(),
            triangles: Vec::new(),
        };
        spill
            .spill(part(&mut (0..big as u64).map(|i| 3 * i), 0.0))
            .unwrap();
        spill
            .spill(part(&mut (0..1000u64).rev().map(|i| 7 * i + 1), 1.0))
            .unwrap();
        spill.spill(part(&mut std::iter::empty(), 2.0)).unwrap();
        let mut merged = Vec::new();
        spill
            .merge_vertices(FusionError::Scene, &mut |id, p| {
                merged.push((id, p));
                Ok(())
            })
            .unwrap();
        let mut expected: Vec<(u64, [f32; 3])> = (0..big as u64)
            .map(|i| (3 * i, [(3 * i) as f32, 0.0, 0.0]))
            .collect();
        for i in 0..1000u64 {
            let id = 7 * i + 1;
            if id % 3 != 0 {
                expected.push((id, [id as f32, 1.0, 0.0]));
            }
        }
        expected.sort_by_key(|&(id, _)| id);
        assert!(expected.len() < big + 1000, "the parts share ids");
        assert_eq!(merged, expected);
    }
}
