//! A trained field as the volume's radiance columns ([`lesv_volume::RadianceSampler`]):
//! each volume voxel gets the field's raw density at its corners (trilinear in the field
//! voxel that holds each, which a trilinear interpolation inside the volume voxel then
//! reproduces wherever the volume voxel lies inside one field voxel) and the SH
//! coefficients of the field voxel that holds its centre.

use glam::{DVec3, Vec3};
use lesv_volume::{EMPTY_DENSITY, RadianceSampler, RootCube, Volume, VoxelKey};

use crate::field::Field;
use crate::octree::LeafIndex;
use crate::render::trilinear_weights;

pub struct FieldSampler<'a> {
    field: &'a Field,
    leaves: LeafIndex,
}

impl<'a> FieldSampler<'a> {
    pub fn new(field: &'a Field) -> FieldSampler<'a> {
        FieldSampler {
            field,
            leaves: field.leaf_index(),
        }
    }

    /// The field's raw density at `point`, [`EMPTY_DENSITY`] outside its voxels.
    pub fn density_at(&self, point: DVec3) -> f32 {
        let Some(n) = self.leaves.leaf_at(point) else {
            return EMPTY_DENSITY;
        };
        let size = self.field.root.voxel_size(self.field.keys[n].level);
        let min = self.field.root.centre(self.field.keys[n]) - DVec3::splat(0.5 * size);
        let q = ((point - min) / size).clamp(DVec3::ZERO, DVec3::ONE);
        let weights = trilinear_weights(Vec3::new(q.x as f32, q.y as f32, q.z as f32));
        let values = self.field.corner_values(n);
        weights.iter().zip(&values).map(|(w, v)| w * v).sum()
    }
}

impl RadianceSampler for FieldSampler<'_> {
    fn sh_degree(&self) -> usize {
        self.field.sh_degree
    }

    fn sample(&self, root: &RootCube, key: VoxelKey, density: &mut [f32; 8], sh: &mut [f32]) {
        let size = root.voxel_size(key.level);
        let centre = root.centre(key);
        let min = centre - DVec3::splat(0.5 * size);
        for (c, d) in density.iter_mut().enumerate() {
            let corner = min
                + DVec3::new(((c >> 2) & 1) as f64, ((c >> 1) & 1) as f64, (c & 1) as f64) * size;
            // A hair inside the voxel: on a face, the field voxel it overlaps decides.
            *d = self.density_at(corner + (centre - corner) * 1e-6);
        }
        sh.fill(0.0);
        if let Some(n) = self.leaves.leaf_at(centre) {
            for (out, c) in sh.chunks_exact_mut(3).zip(self.field.coefficients(n)) {
                out.copy_from_slice(c);
            }
        }
    }
}

/// The field a volume's radiance columns hold (on the volume's own voxels), `None` when
/// the volume has none: what renders a reconstructed volume's colour.
pub fn field_of_volume(volume: &Volume) -> Option<Field> {
    let info = volume.manifest().radiance?;
    let root = volume.manifest().root_cube();
    let (mut keys, mut values, mut sh) = (Vec::new(), Vec::new(), Vec::new());
    for shard in volume.shards() {
        let rows = shard.radiance()?;
        for (v, &raw) in shard.keys().iter().enumerate() {
            keys.push(VoxelKey::decode(raw)?);
            values.push(rows.density[v]);
            sh.extend(rows.coefficients_of(v));
        }
    }
    Some(Field::from_corner_values(
        root,
        keys,
        &values,
        info.sh_degree as usize,
        sh,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_reproduce_the_fields_density_and_colour() {
        let root = RootCube {
            origin: DVec3::ZERO,
            root_size: 1.0,
        };
        // Two level-1 voxels with distinct corner values and colours.
        let keys = vec![
            VoxelKey::new(1, 0, 0, 0).unwrap(),
            VoxelKey::new(1, 1, 1, 1).unwrap(),
        ];
        let mut field = Field::new(root, keys, 1, 0.0);
        for (g, v) in field.grid.iter_mut().enumerate() {
            *v = g as f32 * 0.5 - 1.0;
        }
        for (i, c) in field.sh.iter_mut().enumerate() {
            *c = [i as f32, -(i as f32), 0.25];
        }
        let sampler = FieldSampler::new(&field);
        // A volume voxel of another root, inside the first field voxel: its corners hold
        // the field's trilinear density there, its SH the first voxel's.
        let volume_root = RootCube {
            origin: DVec3::splat(-0.5),
            root_size: 2.0,
        };
        let key = VoxelKey::new(4, 5, 6, 7).unwrap(); // edge 0.125, min (0.125, 0.25, 0.375)
        let (mut density, mut sh) = ([0.0; 8], vec![0.0; 12]);
        sampler.sample(&volume_root, key, &mut density, &mut sh);
        let min = volume_root.centre(key) - DVec3::splat(0.0625);
        assert!(min.max_element() < 0.5 && min.min_element() > 0.0);
        let values = field.corner_values(0);
        for (c, d) in density.iter().enumerate() {
            let p = min
                + DVec3::new(((c >> 2) & 1) as f64, ((c >> 1) & 1) as f64, (c & 1) as f64) * 0.125;
            let q = p / 0.5;
            let w = trilinear_weights(Vec3::new(q.x as f32, q.y as f32, q.z as f32));
            let want: f32 = w.iter().zip(&values).map(|(a, b)| a * b).sum();
            assert!((d - want).abs() < 1e-4, "corner {c}: {d} vs {want}");
        }
        let want: Vec<f32> = field.coefficients(0).iter().flatten().copied().collect();
        assert_eq!(sh, want);
        // Outside every field voxel: empty, no colour.
        let outside = VoxelKey::new(4, 0, 0, 0).unwrap();
        sampler.sample(&volume_root, outside, &mut density, &mut sh);
        assert!(density.iter().all(|&d| d == EMPTY_DENSITY));
        assert!(sh.iter().all(|&c| c == 0.0));
    }
}
