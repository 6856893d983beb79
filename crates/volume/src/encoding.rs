//! How a volume stores its voxel features: `f16` rows (the default), or `int8` rows with
//! one `f32` scale per voxel (half the bytes again, so scans read half as much).
//!
//! int8 codes are symmetric: `x_i ≈ scale * q_i / 127` with `scale = max_i |x_i|`, so
//! every row uses the full code range whatever its spread, and a dot product is
//! `scale / 127 * Σ q_i y_i`.

use half::f16;
use serde::{Deserialize, Serialize};

/// The stored element type of the feature column.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FeatureEncoding {
    #[default]
    F16,
    Int8,
}

impl FeatureEncoding {
    pub fn name(self) -> &'static str {
        match self {
            FeatureEncoding::F16 => "f16",
            FeatureEncoding::Int8 => "int8",
        }
    }

    /// Feature bytes per voxel at width `dim` (codes plus the scale for int8).
    pub fn bytes_per_voxel(self, dim: usize) -> usize {
        match self {
            FeatureEncoding::F16 => 2 * dim,
            FeatureEncoding::Int8 => dim + 4,
        }
    }
}

impl std::str::FromStr for FeatureEncoding {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f16" => Ok(FeatureEncoding::F16),
            "int8" | "i8" => Ok(FeatureEncoding::Int8),
            other => Err(format!(
                "unknown feature encoding {other:?}: use f16 or int8"
            )),
        }
    }
}

impl std::fmt::Display for FeatureEncoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A run of feature rows, borrowed from a mapped shard (or any buffer), voxel-major.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FeatureRows<'a> {
    F16 {
        dim: usize,
        values: &'a [f16],
    },
    Int8 {
        dim: usize,
        codes: &'a [i8],
        scales: &'a [f32],
    },
}

impl<'a> FeatureRows<'a> {
    /// f16 rows of width `dim`, checked: `values` must hold whole rows.
    pub fn f16(dim: usize, values: &'a [f16]) -> Result<FeatureRows<'a>, String> {
        let rows = FeatureRows::F16 { dim, values };
        rows.check().map(|()| rows)
    }

    /// int8 rows of width `dim` with one scale each, checked: `codes` must hold exactly
    /// `scales.len()` rows.
    pub fn int8(dim: usize, codes: &'a [i8], scales: &'a [f32]) -> Result<FeatureRows<'a>, String> {
        let rows = FeatureRows::Int8 { dim, codes, scales };
        rows.check().map(|()| rows)
    }

    /// Whether the parts agree: a width of at least 1 and whole rows (int8: one scale per
    /// row). The SIMD kernels check this before reading (`query::kernel::dot_rows`), so
    /// rows built by hand can be wrong but never unsound.
    pub fn check(&self) -> Result<(), String> {
        match *self {
            FeatureRows::F16 { dim, values } => {
                if dim == 0 || !values.len().is_multiple_of(dim) {
                    return Err(format!(
                        "{} f16 values are not whole rows of {dim}",
                        values.len()
                    ));
                }
            }
            FeatureRows::Int8 { dim, codes, scales } => {
                if dim == 0 || Some(codes.len()) != scales.len().checked_mul(dim) {
                    return Err(format!(
                        "{} int8 codes are not {} rows of {dim}",
                        codes.len(),
                        scales.len()
                    ));
                }
            }
        }
        Ok(())
    }

    pub fn dim(&self) -> usize {
        match *self {
            FeatureRows::F16 { dim, .. } | FeatureRows::Int8 { dim, .. } => dim,
        }
    }

    pub fn len(&self) -> usize {
        match *self {
            FeatureRows::F16 { dim, values } => values.len() / dim.max(1),
            FeatureRows::Int8 { scales, .. } => scales.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn encoding(&self) -> FeatureEncoding {
        match self {
            FeatureRows::F16 { .. } => FeatureEncoding::F16,
            FeatureRows::Int8 { .. } => FeatureEncoding::Int8,
        }
    }

    /// The values of f16 rows (`None` for int8).
    pub fn as_f16(&self) -> Option<&'a [f16]> {
        match *self {
            FeatureRows::F16 { values, .. } => Some(values),
            FeatureRows::Int8 { .. } => None,
        }
    }

    /// Rows `start .. start + count`.
    pub fn slice(&self, start: usize, count: usize) -> FeatureRows<'a> {
        match *self {
            FeatureRows::F16 { dim, values } => FeatureRows::F16 {
                dim,
                values: &values[start * dim..(start + count) * dim],
            },
            FeatureRows::Int8 { dim, codes, scales } => FeatureRows::Int8 {
                dim,
                codes: &codes[start * dim..(start + count) * dim],
                scales: &scales[start..start + count],
            },
        }
    }

    /// The bytes a scan over these rows reads.
    pub fn byte_len(&self) -> usize {
        self.encoding().bytes_per_voxel(self.dim()) * self.len()
    }

    /// Row `voxel` decoded into `out` (length `dim`).
    pub fn decode_into(&self, voxel: usize, out: &mut [f32]) {
        match *self {
            FeatureRows::F16 { dim, values } => {
                for (o, v) in out.iter_mut().zip(&values[voxel * dim..(voxel + 1) * dim]) {
                    *o = v.to_f32();
                }
            }
            FeatureRows::Int8 { dim, codes, scales } => {
                let step = scales[voxel] / 127.0;
                for (o, &c) in out.iter_mut().zip(&codes[voxel * dim..(voxel + 1) * dim]) {
                    *o = c as f32 * step;
                }
            }
        }
    }

    /// `acc += weight * row(voxel)`, decoding on the fly (no per-row allocation).
    pub fn add_scaled(&self, voxel: usize, weight: f32, acc: &mut [f32]) {
        match *self {
            FeatureRows::F16 { dim, values } => {
                for (a, v) in acc.iter_mut().zip(&values[voxel * dim..(voxel + 1) * dim]) {
                    *a += weight * v.to_f32();
                }
            }
            FeatureRows::Int8 { dim, codes, scales } => {
                let step = weight * scales[voxel] / 127.0;
                for (a, &c) in acc.iter_mut().zip(&codes[voxel * dim..(voxel + 1) * dim]) {
                    *a += step * c as f32;
                }
            }
        }
    }

    /// Elements `from..dim` of row `voxel`, decoded (without the int8 scale) into
    /// `out[..dim - from]`: the tail a SIMD kernel leaves.
    pub fn decode_tail(&self, voxel: usize, from: usize, out: &mut [f32]) {
        match *self {
            FeatureRows::F16 { dim, values } => {
                for (o, v) in out
                    .iter_mut()
                    .zip(&values[voxel * dim + from..(voxel + 1) * dim])
                {
                    *o = v.to_f32();
                }
            }
            FeatureRows::Int8 { dim, codes, .. } => {
                for (o, &c) in out
                    .iter_mut()
                    .zip(&codes[voxel * dim + from..(voxel + 1) * dim])
                {
                    *o = c as f32;
                }
            }
        }
    }

    /// Row `voxel` as f32.
    pub fn decode(&self, voxel: usize) -> Vec<f32> {
        let mut out = vec![0f32; self.dim()];
        self.decode_into(voxel, &mut out);
        out
    }
}

/// Symmetric int8 codes of one row and its scale (`max |x|`; 0 for an all-zero row).
/// Non-finite inputs are the caller's bug; they code as 0.
pub fn quantize_row(row: &[f32], codes: &mut [i8]) -> f32 {
    let scale = row
        .iter()
        .filter(|v| v.is_finite())
        .fold(0f32, |m, v| m.max(v.abs()));
    if scale == 0.0 {
        codes.iter_mut().for_each(|c| *c = 0);
        return 0.0;
    }
    let inv = 127.0 / scale;
    for (c, &v) in codes.iter_mut().zip(row) {
        *c = if v.is_finite() {
            (v * inv).round().clamp(-127.0, 127.0) as i8
        } else {
            0
        };
    }
    scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_codes_round_trip_within_half_a_step() {
        let row: Vec<f32> = (0..97)
            .map(|i| ((i * 37) % 23) as f32 / 11.0 - 1.0)
            .collect();
        let mut codes = vec![0i8; row.len()];
        let scale = quantize_row(&row, &mut codes);
        assert_eq!(scale, row.iter().fold(0f32, |m, v| m.max(v.abs())));
        assert!(codes.iter().any(|&c| c.unsigned_abs() == 127));
        let rows = FeatureRows::Int8 {
            dim: row.len(),
            codes: &codes,
            scales: &[scale],
        };
        for (a, b) in rows.decode(0).iter().zip(&row) {
            assert!((a - b).abs() <= scale / 127.0 / 2.0 + 1e-6, "{a} vs {b}");
        }
        let mut zeros = vec![5i8; 4];
        assert_eq!(quantize_row(&[0.0; 4], &mut zeros), 0.0);
        assert_eq!(zeros, vec![0; 4]);
    }

    #[test]
    fn encodings_parse_and_count_bytes() {
        assert_eq!("INT8".parse::<FeatureEncoding>(), Ok(FeatureEncoding::Int8));
        assert!(
            "bf16"
                .parse::<FeatureEncoding>()
                .unwrap_err()
                .contains("f16 or int8")
        );
        assert_eq!(FeatureEncoding::F16.bytes_per_voxel(256), 512);
        assert_eq!(FeatureEncoding::Int8.bytes_per_voxel(256), 260);
    }
}
