//! The optional radiance columns (format version 2): per voxel, a radiance field's raw
//! density at the voxel's 8 corners and its spherical-harmonic colour coefficients, so a
//! volume reconstructed from posed images can render colour and be edited without the
//! field it came from.
//!
//! The field's voxels are not the volume's: a [`RadianceSampler`] (the radiance crate's
//! trained field) is asked for each volume voxel as the shards are written.

use half::f16;

use super::key::{RootCube, VoxelKey};

/// Raw density where no field voxel is: `exp_linear_11` of it is 0 in f32.
pub const EMPTY_DENSITY: f32 = -100.0;

/// Answers the radiance columns for any voxel of a volume.
pub trait RadianceSampler: Sync {
    /// Spherical-harmonic degree of the colour (0 to 3).
    fn sh_degree(&self) -> usize;

    /// Fills `density` with the raw density at voxel `key`'s 8 corners (corner `c` at
    /// offset `(c >> 2 & 1, c >> 1 & 1, c & 1)` voxel edges from its min corner) and `sh`
    /// (`3 * (degree + 1)^2` values, coefficient-major, RGB inner) with the colour
    /// coefficients at its centre; [`EMPTY_DENSITY`] and zeros outside the field.
    fn sample(&self, root: &RootCube, key: VoxelKey, density: &mut [f32; 8], sh: &mut [f32]);
}

/// Coefficients per colour channel at `degree`.
pub fn sh_coefficients(degree: usize) -> usize {
    (degree + 1) * (degree + 1)
}

/// One shard's radiance columns, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct RadianceRows<'a> {
    /// Coefficients per channel, `(degree + 1)^2`.
    pub coefficients: usize,
    pub density: &'a [[f32; 8]],
    /// `3 * coefficients` per voxel.
    pub sh: &'a [f16],
}

impl RadianceRows<'_> {
    pub fn len(&self) -> usize {
        self.density.len()
    }

    pub fn is_empty(&self) -> bool {
        self.density.is_empty()
    }

    /// Voxel `voxel`'s coefficients, `[c][rgb]`.
    pub fn coefficients_of(&self, voxel: usize) -> Vec<[f32; 3]> {
        let per = 3 * self.coefficients;
        self.sh[voxel * per..(voxel + 1) * per]
            .chunks_exact(3)
            .map(|c| [c[0].to_f32(), c[1].to_f32(), c[2].to_f32()])
            .collect()
    }
}
