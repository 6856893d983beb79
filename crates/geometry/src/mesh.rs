//! Surface nets on a sparse corner field: one vertex per cell the surface crosses (the
//! mean of its edges' zero crossings), one quad per crossed edge joining the four cells
//! around it. Written here because the maintained surface-nets crates work on dense
//! arrays, and a sparse scene's bounding grid would be mostly empty.

use glam::DVec3;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::CellBox;
use super::blend::{Field, FieldReader};
use super::bricks::BrickMap;
use super::tsdf::{Corner, morton};

#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// The surface cell each vertex belongs to (empty for meshes made elsewhere): a
    /// vertex's identity across the tiles of one scene.
    pub cells: Vec<Corner>,
    /// `triangles[..owned]` come from cells this mesh owns; the rest (a tile's margin)
    /// only help rendering and belong to a neighbouring tile.
    pub owned: usize,
}

/// Open edges and holes of a mesh.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MeshBoundary {
    /// Edges used by one triangle only.
    pub boundary_edges: usize,
    /// Connected loops of boundary edges: holes (and the mesh's outer borders).
    pub holes: usize,
}

fn value(field: &mut FieldReader<'_>, c: Corner) -> Option<f32> {
    Some(field.get(c)).filter(|v| !v.is_nan())
}

/// Extracts the zero level set of `field`, whose corner `(i, j, k)` is at
/// `origin + (i, j, k) * field.voxel_size`.
pub fn surface_nets(field: &Field, origin: DVec3) -> Mesh {
    surface_nets_in(field, origin, CellBox::ALL, &|_| true)
}

/// [`surface_nets`] for the quads whose first cell is in `keep`; those whose first cell
/// is `owned` too come first and are counted in [`Mesh::owned`].
pub fn surface_nets_in(
    field: &Field,
    origin: DVec3,
    keep: CellBox,
    owned: &(dyn Fn(Corner) -> bool + Sync),
) -> Mesh {
    let mut cells = field.surface_cells();
    super::tsdf::sort_dedup_corners(&mut cells); // deterministic vertex order
    let vertices: Vec<[f32; 3]> = cells
        .par_iter()
        .map_init(
            || field.reader(),
            |f, &cell| cell_vertex_position(f, cell, origin),
        )
        .collect();
    let cell_vertex = BrickMap::from_grouped(&cells, u32::MAX, |i| i as u32);
    // Each crossed edge from corner c along `axis` is shared by the four cells whose min
    // corners are c minus 0/1 steps along the other two axes. One of them is the cell
    // whose min corner is c, and a quad needs all four to be surface cells, so walking
    // the surface cells' min-corner edges finds every quad (without visiting the field's
    // many uncrossed corners).
    let quads: Vec<([u32; 6], bool)> = cells
        .par_iter()
        .filter(|&&c| keep.contains(c))
        .map_init(
            || (field.reader(), cell_vertex.reader()),
            |(field, cell_vertex), &c| {
                let mut out = Vec::new();
                let own = owned(c);
                let Some(v0) = value(field, c) else {
                    return out;
                };
                for axis in 0..3 {
                    let mut next = c;
                    next[axis] += 1;
                    let Some(v1) = value(field, next) else {
                        continue;
                    };
                    if (v0 < 0.0) == (v1 < 0.0) {
                        continue;
                    }
                    let (b, d) = ((axis + 1) % 3, (axis + 2) % 3);
                    let mut cell = |db: i32, dd: i32| {
                        let mut k = c;
                        k[b] -= db;
                        k[d] -= dd;
                        Some(cell_vertex.get(k)).filter(|&i| i != u32::MAX)
                    };
                    let (Some(q0), Some(q1), Some(q2), Some(q3)) =
                        (cell(0, 0), cell(1, 0), cell(1, 1), cell(0, 1))
                    else {
                        continue;
                    };
                    // Wind the quad so that its normal points from inside (< 0) to outside.
                    let quad = if v0 < 0.0 {
                        [q0, q1, q2, q0, q2, q3]
                    } else {
                        [q0, q2, q1, q0, q3, q2]
                    };
                    out.push((quad, own));
                }
                out
            },
        )
        .flatten_iter()
        .collect();
    let owned_quads = quads.iter().filter(|(_, own)| *own).count();
    let triangles = quads
        .iter()
        .filter(|(_, own)| *own)
        .chain(quads.iter().filter(|(_, own)| !*own))
        .flat_map(|(q, _)| [[q[0], q[1], q[2]], [q[3], q[4], q[5]]])
        .collect();
    Mesh {
        vertices,
        triangles,
        cells,
        owned: 2 * owned_quads,
    }
}

/// The surface-nets vertex of a crossed cell: the mean of its edges' zero crossings.
fn cell_vertex_position(field: &mut FieldReader<'_>, cell: Corner, origin: DVec3) -> [f32; 3] {
    let corner = |d: i32| {
        [
            cell[0] + (d & 1),
            cell[1] + ((d >> 1) & 1),
            cell[2] + ((d >> 2) & 1),
        ]
    };
    let values: [f32; 8] = std::array::from_fn(|d| {
        value(field, corner(d as i32)).expect("surface cells are complete")
    });
    let (mut sum, mut crossings) = (DVec3::ZERO, 0);
    for a in 0..8i32 {
        for axis in 0..3 {
            let b = a | (1 << axis);
            if b == a {
                continue;
            }
            let (va, vb) = (values[a as usize], values[b as usize]);
            if (va < 0.0) != (vb < 0.0) {
                let t = (va / (va - vb)) as f64;
                let pa = DVec3::new((a & 1) as f64, ((a >> 1) & 1) as f64, ((a >> 2) & 1) as f64);
                let pb = DVec3::new((b & 1) as f64, ((b >> 1) & 1) as f64, ((b >> 2) & 1) as f64);
                sum += pa + (pb - pa) * t;
                crossings += 1;
            }
        }
    }
    let local = sum / crossings.max(1) as f64;
    let p = origin
        + (DVec3::new(cell[0] as f64, cell[1] as f64, cell[2] as f64) + local) * field.voxel_size;
    [p.x as f32, p.y as f32, p.z as f32]
}

impl Mesh {
    /// Open edges and holes of the owned triangles.
    pub fn boundary(&self) -> MeshBoundary {
        let mut tally = EdgeTally::default();
        tally.add(self, CellBox::ALL);
        tally.finish()
    }

    /// A vertex's identity: its cell's Morton key, or its index for meshes without cells.
    fn vertex_id(&self, v: u32) -> u64 {
        match self.cells.get(v as usize) {
            Some(c) => morton(c),
            None => v as u64,
        }
    }
}

/// Counts the open edges of a mesh made tile by tile, holding only each tile's edges
/// near its borders: an edge whose cells both lie at least one cell inside the tile's
/// owned box on its upper sides is used only by quads of that tile (a quad's cells are
/// its first cell and the ones one step below it), so it is settled within the tile.
#[derive(Default)]
pub struct EdgeTally {
    /// Edges used once, settled.
    open: Vec<(u64, u64)>,
    /// Every use of an edge near a tile border, settled at the end.
    seams: Vec<(u64, u64)>,
}

impl EdgeTally {
    /// Adds the owned triangles of `mesh`, made for the tile owning the cells `owned`.
    pub fn add(&mut self, mesh: &Mesh, owned: CellBox) {
        let inner = CellBox {
            lo: owned.lo,
            hi: owned.hi.map(|v| if v == i32::MAX { v } else { v - 1 }),
        };
        let settled: Vec<bool> = (0..mesh.vertices.len())
            .into_par_iter()
            .map(|v| mesh.cells.get(v).is_none_or(|&c| inner.contains(c)))
            .collect();
        let triangles = &mesh.triangles[..mesh.owned];
        let edges = || {
            triangles
                .iter()
                .flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
                .map(|(a, b)| (a.min(b), a.max(b)))
        };
        // Settled edges are counted by their vertices' indices in this mesh, grouped by
        // the lower one (counting sort): each vertex's few edges are then sorted alone,
        // several times faster than sorting every edge by its two cells' Morton keys.
        let mut starts = vec![0u32; mesh.vertices.len() + 1];
        for (a, b) in edges() {
            if settled[a as usize] && settled[b as usize] {
                starts[a as usize + 1] += 1;
            } else {
                let (ka, kb) = (mesh.vertex_id(a), mesh.vertex_id(b));
                self.seams.push((ka.min(kb), ka.max(kb)));
            }
        }
        for v in 1..starts.len() {
            starts[v] += starts[v - 1];
        }
        let mut fill = starts.clone();
        let mut uppers = vec![0u32; *starts.last().unwrap_or(&0) as usize];
        for (a, b) in edges() {
            if settled[a as usize] && settled[b as usize] {
                let at = &mut fill[a as usize];
                uppers[*at as usize] = b;
                *at += 1;
            }
        }
        let open = (0..mesh.vertices.len())
            .into_par_iter()
            .fold(
                || (Vec::new(), Vec::new()),
                |(mut open, mut ends): (Vec<(u64, u64)>, Vec<u32>), a| {
                    ends.clear();
                    ends.extend_from_slice(&uppers[starts[a] as usize..starts[a + 1] as usize]);
                    ends.sort_unstable();
                    for b in used_once(&ends) {
                        let (ka, kb) = (mesh.vertex_id(a as u32), mesh.vertex_id(b));
                        open.push((ka.min(kb), ka.max(kb)));
                    }
                    (open, ends)
                },
            )
            .map(|(open, _)| open)
            .reduce(Vec::new, |mut a, mut b| {
                a.append(&mut b);
                a
            });
        self.open.extend(open);
    }

    pub fn finish(mut self) -> MeshBoundary {
        self.seams.par_sort_unstable();
        let mut open = used_once(&self.seams);
        open.append(&mut self.open);
        // Union-find over the vertices of open edges: each component is one loop.
        let mut parent: FxHashMap<u64, u64> = FxHashMap::default();
        fn find(parent: &mut FxHashMap<u64, u64>, x: u64) -> u64 {
            let p = *parent.get(&x).unwrap_or(&x);
            if p == x {
                return x;
            }
            let root = find(parent, p);
            parent.insert(x, root);
            root
        }
        for &(a, b) in &open {
            parent.entry(a).or_insert(a);
            parent.entry(b).or_insert(b);
            let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
            if ra != rb {
                parent.insert(ra, rb);
            }
        }
        let vertices: Vec<u64> = parent.keys().copied().collect();
        let mut roots: Vec<u64> = vertices.into_iter().map(|v| find(&mut parent, v)).collect();
        roots.sort_unstable();
        roots.dedup();
        MeshBoundary {
            boundary_edges: open.len(),
            holes: roots.len(),
        }
    }
}

/// What a tile contributes to the scene's mesh: the vertices of the cells it owns, with
/// their ids, and its owned triangles as vertex ids (vertices shared across tiles by
/// cell, each owned by one tile), ready to be joined with the other tiles' by id.
pub struct OwnedPart {
    pub vertices: Vec<(u64, [f32; 3])>,
    pub triangles: Vec<[u64; 3]>,
}

impl Mesh {
    /// This tile mesh's [`OwnedPart`]: `owns(cell)` says which vertices are its own.
    pub fn owned_part(&self, owns: impl Fn(Corner) -> bool + Sync) -> OwnedPart {
        let vertices = (0..self.vertices.len())
            .into_par_iter()
            .filter(|&v| self.cells.get(v).is_none_or(|&c| owns(c)))
            .map(|v| (self.vertex_id(v as u32), self.vertices[v]))
            .collect();
        let triangles = self.triangles[..self.owned]
            .par_iter()
            .map(|t| t.map(|v| self.vertex_id(v)))
            .collect();
        OwnedPart {
            vertices,
            triangles,
        }
    }

    /// This mesh's [`OwnedPart`] joined on its own: its owned vertices in id order, each
    /// id once, and its owned triangles as indices into them (what the scene's mesh is
    /// when one tile makes all of it). Surface nets lists vertices in their cells' Morton
    /// order, so the ids already rise and nothing is sorted or searched (sorting the part
    /// and searching it for each triangle corner took a sixth of the room's fusing
    /// stage); other meshes are sorted. `Err(id)`: an owned triangle uses vertex `id`,
    /// which is not owned.
    pub fn owned_indexed(&self, owns: impl Fn(Corner) -> bool + Sync) -> Result<IndexedPart, u64> {
        let mut kept: Vec<(u64, u32)> = (0..self.vertices.len())
            .into_par_iter()
            .filter(|&v| self.cells.get(v).is_none_or(|&c| owns(c)))
            .map(|v| (self.vertex_id(v as u32), v as u32))
            .collect();
        if !kept.is_sorted_by(|a, b| a.0 < b.0) {
            kept.par_sort_unstable();
        }
        // Mesh vertex -> its index in the part (u32::MAX: not owned).
        let mut rank = vec![u32::MAX; self.vertices.len()];
        let mut part = IndexedPart {
            ids: Vec::with_capacity(kept.len()),
            vertices: Vec::with_capacity(kept.len()),
            triangles: Vec::new(),
        };
        for &(id, v) in &kept {
            if part.ids.last() != Some(&id) {
                part.ids.push(id);
                part.vertices.push(self.vertices[v as usize]);
            }
            rank[v as usize] = (part.ids.len() - 1) as u32;
        }
        part.triangles = self.triangles[..self.owned]
            .par_iter()
            .map(|t| {
                let index = |v: u32| match rank[v as usize] {
                    u32::MAX => Err(self.vertex_id(v)),
                    r => Ok(r),
                };
                Ok([index(t[0])?, index(t[1])?, index(t[2])?])
            })
            .collect::<Result<_, u64>>()?;
        Ok(part)
    }
}

/// An [`OwnedPart`] joined on its own (see [`Mesh::owned_indexed`]): `ids[i]` is the id
/// of `vertices[i]`, rising, and `triangles` index `vertices`.
pub struct IndexedPart {
    pub ids: Vec<u64>,
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// The items of a sorted list that appear exactly once (edges, or a vertex's other ends).
fn used_once<T: Copy + PartialEq>(sorted: &[T]) -> Vec<T> {
    let mut open = Vec::new();
    let mut i = 0;
    while i < sorted.len() {
        let mut j = i + 1;
        while j < sorted.len() && sorted[j] == sorted[i] {
            j += 1;
        }
        if j - i == 1 {
            open.push(sorted[i]);
        }
        i = j;
    }
    open
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The signed distance to a sphere of radius 1.3 around (2, 2, 2), at corners 0..=4.
    fn sphere(skip: Option<Corner>) -> Field {
        let mut values = Vec::new();
        for i in 0..=4 {
            for j in 0..=4 {
                for k in 0..=4 {
                    let p = DVec3::new(i as f64, j as f64, k as f64);
                    values.push(([i, j, k], ((p - DVec3::splat(2.0)).length() - 1.3) as f32));
                }
            }
        }
        values.retain(|(c, _)| Some(*c) != skip);
        Field::from_pairs(1.0, values)
    }

    #[test]
    fn a_sphere_becomes_a_closed_mesh_near_its_surface() {
        let mesh = surface_nets(&sphere(None), DVec3::ZERO);
        assert!(
            mesh.triangles.len() >= 24,
            "{} triangles",
            mesh.triangles.len()
        );
        for v in &mesh.vertices {
            let r =
                (DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64) - DVec3::splat(2.0)).length();
            assert!((r - 1.3).abs() < 0.35, "vertex at radius {r}");
        }
        assert_eq!(
            mesh.boundary(),
            MeshBoundary {
                boundary_edges: 0,
                holes: 0
            }
        );
    }

    #[test]
    fn an_unknown_corner_on_the_surface_opens_one_hole() {
        // Corner (2, 2, 1) is 1 from the centre: next to the surface, so cells around it drop out.
        let mesh = surface_nets(&sphere(Some([2, 2, 1])), DVec3::ZERO);
        let boundary = mesh.boundary();
        assert!(boundary.boundary_edges > 0);
        assert_eq!(boundary.holes, 1);
    }

    #[test]
    fn open_edges_are_the_ones_a_single_triangle_uses_and_loops_are_counted_apart() {
        // Two triangles sharing the edge 1-2 (4 open edges, one loop), and one apart
        // (3 more, a second loop); the shared edge is listed once each way round.
        let mesh = Mesh {
            vertices: vec![[0.0; 3]; 7],
            triangles: vec![[0, 1, 2], [2, 1, 3], [4, 5, 6]],
            cells: Vec::new(),
            owned: 3,
        };
        assert_eq!(
            mesh.boundary(),
            MeshBoundary {
                boundary_edges: 7,
                holes: 2
            }
        );
        // Closing the pair into a tetrahedron leaves only the lone triangle open.
        let closed = Mesh {
            triangles: vec![[0, 1, 2], [2, 1, 3], [0, 3, 1], [0, 2, 3], [4, 5, 6]],
            owned: 5,
            ..mesh
        };
        assert_eq!(
            closed.boundary(),
            MeshBoundary {
                boundary_edges: 3,
                holes: 1
            }
        );
    }

    /// The join `owned_indexed` skips, done the long way: the owned part's vertices
    /// sorted by id, and each triangle corner's id searched for.
    fn joined_by_search(part: OwnedPart) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
        let mut vertices = part.vertices;
        vertices.sort_by_key(|&(id, _)| id);
        let ids: Vec<u64> = vertices.iter().map(|&(id, _)| id).collect();
        let triangles = (part.triangles.iter())
            .map(|t| t.map(|id| ids.binary_search(&id).unwrap() as u32))
            .collect();
        (vertices.into_iter().map(|(_, p)| p).collect(), triangles)
    }

    #[test]
    fn a_mesh_joined_on_its_own_is_its_owned_part_sorted_and_searched() {
        let mesh = surface_nets(&sphere(None), DVec3::ZERO);
        assert!(mesh.triangles.len() > 20 && mesh.cells.len() == mesh.vertices.len());
        let owns_all = |_: Corner| true;
        let part = mesh.owned_indexed(owns_all).unwrap();
        assert_eq!(
            (part.vertices.clone(), part.triangles.clone()),
            joined_by_search(mesh.owned_part(owns_all))
        );
        // Surface nets lists vertices in id order: the join keeps the mesh as it is.
        assert_eq!(part.vertices, mesh.vertices);
        assert_eq!(part.triangles, mesh.triangles[..mesh.owned]);
        assert!(part.ids.windows(2).all(|w| w[0] < w[1]));

        // Vertices listed out of id order are put in it, triangles following them.
        let mut shuffled = mesh.clone();
        let n = mesh.vertices.len() as u32;
        let new_index = |v: u32| (v * 7 + 3) % n; // a permutation: gcd(7, n) = 1 here
        assert_ne!(n % 7, 0);
        for v in 0..n {
            shuffled.vertices[new_index(v) as usize] = mesh.vertices[v as usize];
            shuffled.cells[new_index(v) as usize] = mesh.cells[v as usize];
        }
        for t in &mut shuffled.triangles {
            *t = t.map(new_index);
        }
        let part = shuffled.owned_indexed(owns_all).unwrap();
        assert_eq!(part.vertices, mesh.vertices);
        assert_eq!(part.triangles, mesh.triangles[..mesh.owned]);

        // Owning half the cells: the part is the owned part, joined; a triangle that uses
        // a vertex not owned is an error naming that vertex.
        let owns = |c: Corner| c[0] < 2;
        let triangle_owned = |t: &[u32; 3]| t.iter().all(|&v| owns(mesh.cells[v as usize]));
        let mut half = mesh.clone();
        half.triangles.retain(triangle_owned);
        half.owned = half.triangles.len();
        assert!(half.owned > 0 && half.owned < mesh.owned);
        let part = half.owned_indexed(owns).unwrap();
        assert!(part.vertices.len() < mesh.vertices.len());
        assert_eq!(
            (part.vertices, part.triangles),
            joined_by_search(half.owned_part(owns))
        );
        let stray = mesh.triangles.iter().find(|t| !triangle_owned(t)).unwrap();
        let unowned = *stray
            .iter()
            .find(|&&v| !owns(mesh.cells[v as usize]))
            .unwrap();
        half.triangles.insert(0, *stray);
        half.owned += 1;
        assert_eq!(
            half.owned_indexed(owns).err(),
            Some(morton(&mesh.cells[unowned as usize]))
        );
    }
}
