//! A field on disk: the layout `lesv fuse --svraster DIR` reads, training checkpoints
//! write, and `deploy/models/export_svraster.py` produces from the reference
//! implementation's checkpoints.
//!
//! ```text
//! DIR/field.json    {"format": "lesv-radiance-field", "version": 1,
//!                    "origin": [x, y, z], "root_size": s, "sh_degree": d, "voxels": N}
//! DIR/keys.npy      int32 (N, 4): level, i, j, k of each leaf (voxel edge root_size / 2^level,
//!                   min corner origin + (i, j, k) * edge; world metres, the scene's axes)
//! DIR/density.npy   float32 (N, 8): raw density at each voxel's corners, before SVRaster's
//!                   exp-linear activation; corner c at offset (c >> 2 & 1, c >> 1 & 1, c & 1)
//! DIR/sh.npy        float32 (N, (d + 1)^2, 3): SH coefficients, SVRaster's order; colour is
//!                   0.5 + sum(Y_i(dir) c_i), clamped at 0
//! ```
//!
//! Corners that coincide are one grid point: on reading, their values are averaged. A
//! checkpoint adds `grid.npy` (float32 (G,)) and `corners.npy` (int32 (N, 8)), the shared
//! points themselves, so that it reads back bit for bit.

use std::path::Path;

use glam::DVec3;
use lesv_scene::npy;
use lesv_volume::{RootCube, VoxelKey};
use serde::{Deserialize, Serialize};

use crate::field::Field;
use crate::sh;

pub const FORMAT: &str = "lesv-radiance-field";
pub const VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Io(String),
    #[error("{path}: {reason}")]
    Bad { path: String, reason: String },
}

#[derive(Serialize, Deserialize)]
struct Header {
    format: String,
    version: u32,
    origin: [f64; 3],
    root_size: f64,
    sh_degree: usize,
    voxels: usize,
}

/// A file-system error on `path`.
pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> StoreError {
    StoreError::Io(format!("{}: {e}", path.display()))
}

/// Writes `field` to `dir` (created); `exact` adds the shared grid points.
pub fn save(field: &Field, dir: &Path, exact: bool) -> Result<(), StoreError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let n = field.len();
    let header = Header {
        format: FORMAT.into(),
        version: VERSION,
        origin: field.root.origin.to_array(),
        root_size: field.root.root_size,
        sh_degree: field.sh_degree,
        voxels: n,
    };
    let keys: Vec<i32> = field
        .keys
        .iter()
        .flat_map(|k| [k.level as i32, k.i as i32, k.j as i32, k.k as i32])
        .collect();
    let density: Vec<f32> = (0..n).flat_map(|v| field.corner_values(v)).collect();
    let sh_values: Vec<f32> = field.sh.iter().flatten().copied().collect();
    let npy_err = |e: lesv_scene::SceneError| StoreError::Io(e.to_string());
    npy::write_i32(&dir.join("keys.npy"), &[n, 4], &keys).map_err(npy_err)?;
    npy::write_f32(&dir.join("density.npy"), &[n, 8], &density).map_err(npy_err)?;
    npy::write_f32(
        &dir.join("sh.npy"),
        &[n, field.sh_per_voxel(), 3],
        &sh_values,
    )
    .map_err(npy_err)?;
    if exact {
        let corners: Vec<i32> = field.corners.iter().flatten().map(|&c| c as i32).collect();
        npy::write_f32(&dir.join("grid.npy"), &[field.grid.len()], &field.grid).map_err(npy_err)?;
        npy::write_i32(&dir.join("corners.npy"), &[n, 8], &corners).map_err(npy_err)?;
    }
    let path = dir.join("field.json");
    std::fs::write(
        &path,
        serde_json::to_vec_pretty(&header).expect("serialisable"),
    )
    .map_err(|e| io(&path, e))
}

/// Reads a field written by [`save`] or by `export_svraster.py`, checking every shape
/// and key.
pub fn load(dir: &Path) -> Result<Field, StoreError> {
    let path = dir.join("field.json");
    let bad = |path: &Path, reason: String| StoreError::Bad {
        path: path.display().to_string(),
        reason,
    };
    let text = std::fs::read(&path).map_err(|e| io(&path, e))?;
    let header: Header = serde_json::from_slice(&text)
        .map_err(|e| bad(&path, format!("not a field header: {e}")))?;
    if header.format != FORMAT || header.version != VERSION {
        return Err(bad(
            &path,
            format!(
                "format {:?} version {}, expected {FORMAT:?} version {VERSION}",
                header.format, header.version
            ),
        ));
    }
    let finite = header.root_size.is_finite() && header.origin.iter().all(|v| v.is_finite());
    if !(finite && header.root_size > 0.0) {
        return Err(bad(
            &path,
            "origin and root_size must be finite, root_size > 0".into(),
        ));
    }
    if header.sh_degree > sh::MAX_DEGREE {
        return Err(bad(
            &path,
            format!("sh_degree {} is above {}", header.sh_degree, sh::MAX_DEGREE),
        ));
    }
    let n = header.voxels;
    let per = sh::coefficients(header.sh_degree);
    let npy_err = |e: lesv_scene::SceneError| StoreError::Io(e.to_string());
    let shape_is = |file: &str, shape: &[usize], want: &[usize]| {
        if shape != want {
            Err(bad(
                &dir.join(file),
                format!("shape {shape:?}, expected {want:?}"),
            ))
        } else {
            Ok(())
        }
    };
    let (shape, raw_keys) = npy::read_i32(&dir.join("keys.npy")).map_err(npy_err)?;
    shape_is("keys.npy", &shape, &[n, 4])?;
    let keys = raw_keys
        .chunks_exact(4)
        .enumerate()
        .map(|(v, k)| {
            let key = (k.iter().all(|&x| x >= 0))
                .then(|| VoxelKey::new(k[0] as u32, k[1] as u32, k[2] as u32, k[3] as u32))
                .flatten();
            key.ok_or_else(|| {
                bad(
                    &dir.join("keys.npy"),
                    format!("row {v}: {k:?} is not a voxel of the octree"),
                )
            })
        })
        .collect::<Result<Vec<VoxelKey>, StoreError>>()?;
    let density = npy::read_f32(&dir.join("density.npy")).map_err(npy_err)?;
    shape_is("density.npy", &density.shape, &[n, 8])?;
    let sh_array = npy::read_f32(&dir.join("sh.npy")).map_err(npy_err)?;
    shape_is("sh.npy", &sh_array.shape, &[n, per, 3])?;
    if let Some(i) = density
        .data
        .iter()
        .chain(&sh_array.data)
        .position(|v| !v.is_finite())
    {
        return Err(bad(dir, format!("value {i} is not finite")));
    }
    let values: Vec<[f32; 8]> = density
        .data
        .chunks_exact(8)
        .map(|c| c.try_into().expect("8"))
        .collect();
    let sh_values: Vec<[f32; 3]> = sh_array
        .data
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let root = RootCube {
        origin: DVec3::from_array(header.origin),
        root_size: header.root_size,
    };
    let mut field = Field::from_corner_values(root, keys, &values, header.sh_degree, sh_values);
    let (grid_path, corners_path) = (dir.join("grid.npy"), dir.join("corners.npy"));
    if grid_path.exists() && corners_path.exists() {
        let grid = npy::read_f32(&grid_path).map_err(npy_err)?;
        let (shape, corners) = npy::read_i32(&corners_path).map_err(npy_err)?;
        shape_is("corners.npy", &shape, &[n, 8])?;
        let g = grid.data.len();
        if corners.iter().any(|&c| c < 0 || c as usize >= g) {
            return Err(bad(
                &corners_path,
                format!("a corner names no point of {g}"),
            ));
        }
        field.grid = grid.data;
        field.corners = corners
            .chunks_exact(8)
            .map(|c| std::array::from_fn(|i| c[i] as u32))
            .collect();
    }
    Ok(field)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::octree::uniform_leaves;

    #[test]
    fn a_field_reads_back_as_written_and_a_damaged_one_is_refused() {
        let root = RootCube {
            origin: DVec3::new(1.0, -2.0, 0.5),
            root_size: 3.0,
        };
        let mut field = Field::new(root, uniform_leaves(2), 2, -4.0);
        for (n, g) in field.grid.iter_mut().enumerate() {
            *g = (n as f32 * 0.37).sin() * 3.0;
        }
        for (n, c) in field.sh.iter_mut().enumerate() {
            *c = [n as f32 * 0.01, -0.2, 0.3];
        }
        field.subdivide(&(0..64).map(|n| n % 5 == 0).collect::<Vec<_>>());
        let dir = tempfile::tempdir().unwrap();
        save(&field, &dir.path().join("exact"), true).unwrap();
        assert_eq!(load(&dir.path().join("exact")).unwrap(), field);
        // Without the grid points the corners are averaged back: the same densities.
        save(&field, &dir.path().join("plain"), false).unwrap();
        let plain = load(&dir.path().join("plain")).unwrap();
        assert_eq!(plain.keys, field.keys);
        for v in 0..field.len() {
            let (a, b) = (plain.corner_values(v), field.corner_values(v));
            assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
        }
        // A key outside the octree, a wrong shape, a version from elsewhere.
        let broken = dir.path().join("plain");
        npy::write_i32(&broken.join("keys.npy"), &[1, 4], &[2, 9, 0, 0]).unwrap();
        let e = load(&broken).unwrap_err().to_string();
        assert!(e.contains("keys.npy") && e.contains("shape"), "{e}");
        let n = field.len();
        let mut keys = vec![0i32; n * 4];
        keys[..4].copy_from_slice(&[2, 9, 0, 0]);
        npy::write_i32(&broken.join("keys.npy"), &[n, 4], &keys).unwrap();
        let e = load(&broken).unwrap_err().to_string();
        assert!(e.contains("row 0") && e.contains("not a voxel"), "{e}");
        std::fs::write(
            broken.join("field.json"),
            r#"{"format":"x","version":9,"origin":[0,0,0],"root_size":1,"sh_degree":0,"voxels":1}"#,
        )
        .unwrap();
        let e = load(&broken).unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");
    }
}
