//! View-dependent colour by real spherical harmonics, as SVRaster (after 3D Gaussian
//! Splatting) computes it per voxel (`cuda/src/sh_compute.cu`): the direction is from the
//! camera to the voxel's centre, the colour `sum_i Y_i(dir) c_i + 0.5`, clamped at 0.
//! Degrees 0 to 3, `(degree + 1)^2` coefficients of RGB each.

use glam::Vec3;

pub const SH_C0: f32 = 0.282_094_8;
pub const SH_C1: f32 = 0.488_602_5;
pub const SH_C2: [f32; 5] = [
    1.092_548_4,
    -1.092_548_4,
    0.315_391_57,
    -1.092_548_4,
    0.546_274_2,
];
pub const SH_C3: [f32; 7] = [
    -0.590_043_6,
    2.890_611_4,
    -0.457_045_8,
    0.373_176_33,
    -0.457_045_8,
    1.445_305_7,
    -0.590_043_6,
];

/// The highest degree supported.
pub const MAX_DEGREE: usize = 3;

/// Coefficients per colour channel at `degree`.
pub const fn coefficients(degree: usize) -> usize {
    (degree + 1) * (degree + 1)
}

/// The basis functions at unit direction `dir`, in SVRaster's coefficient order (the
/// first `coefficients(degree)` are meaningful; the rest are 0).
pub fn basis(degree: usize, dir: Vec3) -> [f32; 16] {
    let mut b = [0.0f32; 16];
    b[0] = SH_C0;
    if degree == 0 {
        return b;
    }
    let Vec3 { x, y, z } = dir;
    b[1] = -SH_C1 * y;
    b[2] = SH_C1 * z;
    b[3] = -SH_C1 * x;
    if degree == 1 {
        return b;
    }
    let (xx, yy, zz, xy, yz, xz) = (x * x, y * y, z * z, x * y, y * z, x * z);
    b[4] = SH_C2[0] * xy;
    b[5] = SH_C2[1] * yz;
    b[6] = SH_C2[2] * (2.0 * zz - xx - yy);
    b[7] = SH_C2[3] * xz;
    b[8] = SH_C2[4] * (xx - yy);
    if degree == 2 {
        return b;
    }
    b[9] = SH_C3[0] * y * (3.0 * xx - yy);
    b[10] = SH_C3[1] * xy * z;
    b[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
    b[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
    b[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
    b[14] = SH_C3[5] * z * (xx - yy);
    b[15] = SH_C3[6] * x * (xx - 3.0 * yy);
    b
}

/// The colour of `coeffs` (`coefficients(degree)` RGB triples) seen along `dir` (unit).
pub fn colour(degree: usize, coeffs: &[[f32; 3]], dir: Vec3) -> [f32; 3] {
    let b = basis(degree, dir);
    let mut rgb = [0.5f32; 3];
    for (c, w) in coeffs.iter().zip(&b[..coefficients(degree)]) {
        for (out, v) in rgb.iter_mut().zip(c) {
            *out += w * v;
        }
    }
    rgb.map(|v| v.max(0.0))
}

/// Adds `d_rgb`'s gradient with respect to the coefficients to `d_coeffs`. The colour is
/// linear in them (`d colour / d c_i = Y_i(dir)`); like SVRaster's backward pass, the
/// clamp at 0 does not stop the gradient.
pub fn colour_grad(degree: usize, dir: Vec3, d_rgb: [f32; 3], d_coeffs: &mut [[f32; 3]]) {
    let b = basis(degree, dir);
    for (d, w) in d_coeffs.iter_mut().zip(&b[..coefficients(degree)]) {
        for (out, g) in d.iter_mut().zip(d_rgb) {
            *out += w * g;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_basis_is_orthonormal_on_the_sphere() {
        // Monte Carlo over uniform directions: 4 pi mean(Y_i Y_j) = delta_ij.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 200_000;
        let mut gram = [[0.0f64; 16]; 16];
        for _ in 0..n {
            let z: f32 = rng.random_range(-1.0..1.0);
            let phi: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let r = (1.0 - z * z).sqrt();
            let b = basis(MAX_DEGREE, Vec3::new(r * phi.cos(), r * phi.sin(), z));
            for i in 0..16 {
                for j in 0..16 {
                    gram[i][j] += (b[i] * b[j]) as f64;
                }
            }
        }
        for (i, row) in gram.iter().enumerate() {
            for (j, &g) in row.iter().enumerate() {
                let v = 4.0 * std::f64::consts::PI * g / n as f64;
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 0.03, "<Y{i}, Y{j}> = {v}");
            }
        }
    }

    #[test]
    fn degree_zero_is_the_dc_term_and_the_gradient_matches_the_colour() {
        // Degree 0: 0.5 + C0 c, whatever the direction.
        let c = [[1.0, -0.5, 0.2]];
        let a = colour(0, &c, Vec3::X);
        let b = colour(0, &c, Vec3::new(0.0, -0.6, 0.8));
        assert_eq!(a, b);
        assert!((a[0] - (0.5 + SH_C0)).abs() < 1e-6);
        // Degree 3: colour is linear in the coefficients, so a difference quotient is exact
        // up to rounding (away from the clamp).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let coeffs: Vec<[f32; 3]> = (0..16)
            .map(|_| {
                [
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                ]
            })
            .collect();
        let dir = Vec3::new(0.3, -0.5, 0.7).normalize();
        let d_rgb = [0.4, -1.0, 0.7];
        let mut grads = vec![[0.0; 3]; 16];
        colour_grad(3, dir, d_rgb, &mut grads);
        let loss = |c: &[[f32; 3]]| -> f32 {
            colour(3, c, dir)
                .iter()
                .zip(d_rgb)
                .map(|(a, b)| a * b)
                .sum()
        };
        for i in 0..16 {
            for ch in 0..3 {
                let mut plus = coeffs.clone();
                plus[i][ch] += 1e-2;
                let fd = (loss(&plus) - loss(&coeffs)) / 1e-2;
                assert!(
                    (fd - grads[i][ch]).abs() < 1e-3,
                    "coefficient {i}/{ch}: {fd} vs {}",
                    grads[i][ch]
                );
            }
        }
        // The direction matters from degree 1 on.
        assert_ne!(colour(3, &coeffs, dir), colour(3, &coeffs, -dir));
    }
}
