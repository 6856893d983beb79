//! The shard file: a fixed header, a column table, and 64-byte-aligned little-endian
//! columns that are memory-mapped and read in place. See FORMAT.md for the byte layout.

use std::path::{Path, PathBuf};

use half::f16;

use super::directory::{Directory, FileBytes, LocalDirectory, PendingSync};
use super::encoding::{FeatureEncoding, FeatureRows};
use super::error::{Result, VolumeError};
use super::radiance::RadianceRows;

pub const SHARD_MAGIC: [u8; 8] = *b"LESVSHRD";
pub const SHARD_VERSION: u32 = 1;
pub const ALIGN: u64 = 64;
const FIXED_HEADER_LEN: usize = 40;
const COLUMN_ENTRY_LEN: usize = 32;

/// The columns of a shard, in file order. The numeric ids are part of the format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Column {
    /// `u64` voxel keys, strictly increasing (Morton order).
    Keys = 1,
    /// `f32` geometry value per voxel (surface density today; TSDF later).
    Geometry = 2,
    /// `u8 x 4` RGBA colour per voxel.
    Colour = 3,
    /// `f16 x D` L2-normalised language feature per voxel.
    Feature = 4,
    /// `f32` sum of fusion weights per voxel.
    Weight = 5,
    /// `i8 x D` feature codes per voxel (int8 volumes, in place of `Feature`).
    FeatureCodes = 6,
    /// `f32` per-voxel scale of the codes: `x = scale * code / 127` (int8 volumes).
    FeatureScale = 7,
    /// `f32 x 8` a radiance field's raw density at the voxel's corners (optional).
    RadianceDensity = 8,
    /// `f16 x 3C` its SH colour coefficients, `C = (degree + 1)^2` (optional).
    RadianceSh = 9,
}

/// The optional columns after an encoding's set, when a shard has radiance.
const RADIANCE_COLUMNS: [Column; 2] = [Column::RadianceDensity, Column::RadianceSh];

const F16_COLUMNS: [Column; 5] = [
    Column::Keys,
    Column::Geometry,
    Column::Colour,
    Column::Feature,
    Column::Weight,
];

const INT8_COLUMNS: [Column; 6] = [
    Column::Keys,
    Column::Geometry,
    Column::Colour,
    Column::FeatureCodes,
    Column::FeatureScale,
    Column::Weight,
];

/// The columns of a shard with features stored as `encoding`, in file order.
pub fn columns_for(encoding: FeatureEncoding) -> &'static [Column] {
    match encoding {
        FeatureEncoding::F16 => &F16_COLUMNS,
        FeatureEncoding::Int8 => &INT8_COLUMNS,
    }
}

/// Every column of a shard, in file order: its encoding's, then the radiance columns when
/// it has `coefficients` SH coefficients per channel (0: none).
fn column_set(encoding: FeatureEncoding, coefficients: usize) -> Vec<Column> {
    let radiance: &[Column] = if coefficients > 0 {
        &RADIANCE_COLUMNS
    } else {
        &[]
    };
    columns_for(encoding)
        .iter()
        .chain(radiance)
        .copied()
        .collect()
}

/// The slot that tells the encodings apart: the fourth column is `Feature` or
/// `FeatureCodes`.
const FEATURE_SLOT: usize = 3;

impl Column {
    pub fn name(self) -> &'static str {
        match self {
            Column::Keys => "keys",
            Column::Geometry => "geometry",
            Column::Colour => "colour",
            Column::Feature => "feature",
            Column::Weight => "weight",
            Column::FeatureCodes => "feature codes",
            Column::FeatureScale => "feature scale",
            Column::RadianceDensity => "radiance density",
            Column::RadianceSh => "radiance SH",
        }
    }

    /// Bytes per voxel, with `coefficients` SH coefficients per channel.
    fn width(self, feature_dim: usize, coefficients: usize) -> u64 {
        match self {
            Column::Keys => 8,
            Column::Geometry | Column::Weight | Column::Colour | Column::FeatureScale => 4,
            Column::Feature => 2 * feature_dim as u64,
            Column::FeatureCodes => feature_dim as u64,
            Column::RadianceDensity => 32,
            Column::RadianceSh => 6 * coefficients as u64,
        }
    }
}

/// One shard's data, borrowed: what the writer takes.
#[derive(Clone, Copy, Debug)]
pub struct ShardColumns<'a> {
    pub keys: &'a [u64],
    pub geometry: &'a [f32],
    pub colour: &'a [[u8; 4]],
    /// Rows in the encoding they are written with.
    pub feature: FeatureRows<'a>,
    pub weight: &'a [f32],
    /// The optional radiance columns (all shards of a volume have them or none).
    pub radiance: Option<RadianceRows<'a>>,
}

impl ShardColumns<'_> {
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    fn bytes(&self, column: Column) -> &[u8] {
        match column {
            Column::Keys => bytemuck::cast_slice(self.keys),
            Column::Geometry => bytemuck::cast_slice(self.geometry),
            Column::Colour => bytemuck::cast_slice(self.colour),
            Column::Weight => bytemuck::cast_slice(self.weight),
            Column::RadianceDensity => {
                bytemuck::cast_slice(self.radiance.expect("asked with radiance").density)
            }
            Column::RadianceSh => {
                bytemuck::cast_slice(self.radiance.expect("asked with radiance").sh)
            }
            feature => match (feature, self.feature) {
                (Column::Feature, FeatureRows::F16 { values, .. }) => bytemuck::cast_slice(values),
                (Column::FeatureCodes, FeatureRows::Int8 { codes, .. }) => {
                    bytemuck::cast_slice(codes)
                }
                (Column::FeatureScale, FeatureRows::Int8 { scales, .. }) => {
                    bytemuck::cast_slice(scales)
                }
                _ => unreachable!("the column set follows the rows' encoding"),
            },
        }
    }

    pub(crate) fn validate(&self, feature_dim: usize) -> Result<()> {
        let n = self.keys.len();
        let feature_values = match self.feature {
            FeatureRows::F16 { values, .. } => values.len(),
            FeatureRows::Int8 { codes, .. } => codes.len(),
        };
        let lens = [
            self.geometry.len(),
            self.colour.len(),
            self.weight.len(),
            self.feature.len(),
        ];
        if lens.iter().any(|&l| l != n)
            || feature_values != n * feature_dim
            || self.feature.dim() != feature_dim
        {
            return Err(VolumeError::InvalidInput(format!(
                "shard columns disagree in length: {n} keys, {} geometry, {} colour, {} weight, {feature_values} feature values of width {} (D = {feature_dim})",
                self.geometry.len(),
                self.colour.len(),
                self.weight.len(),
                self.feature.dim()
            )));
        }
        if let Some(r) = self.radiance
            && (r.density.len() != n
                || r.sh.len() != n * 3 * r.coefficients
                || !(1..=16).contains(&r.coefficients))
        {
            return Err(VolumeError::InvalidInput(format!(
                "radiance columns disagree: {n} keys, {} corner densities, {} SH values of {} coefficients (1 to 16)",
                r.density.len(),
                r.sh.len(),
                r.coefficients
            )));
        }
        if let Some(w) = self.keys.windows(2).position(|w| w[0] >= w[1]) {
            return Err(VolumeError::InvalidInput(format!(
                "voxel keys must be strictly increasing (Morton order): key {} is not below key {}",
                w,
                w + 1
            )));
        }
        Ok(())
    }
}

/// What the header says about one column.
#[derive(Clone, Copy, Debug)]
struct ColumnEntry {
    id: u32,
    offset: u64,
    length: u64,
    crc32: u32,
}

fn align_up(v: u64) -> u64 {
    v.div_ceil(ALIGN) * ALIGN
}

fn header_len(columns: usize) -> u64 {
    align_up((FIXED_HEADER_LEN + columns * COLUMN_ENTRY_LEN) as u64)
}

/// Writes one shard file; returns the header's CRC (recorded in the manifest).
/// Little-endian only: this crate does not build for big-endian targets (see mod.rs).
/// Writes a shard file to `directory`; returns its header CRC and length.
pub(crate) fn write_shard(
    directory: &dyn Directory,
    path: &Path,
    columns: &ShardColumns,
    feature_dim: usize,
) -> Result<(u32, u64, PendingSync)> {
    let n = columns.len() as u64;
    let coefficients = columns.radiance.map_or(0, |r| r.coefficients);
    let set = column_set(columns.feature.encoding(), coefficients);
    let mut entries = Vec::with_capacity(set.len());
    let mut offset = header_len(set.len());
    for &column in &set {
        let bytes = columns.bytes(column);
        debug_assert_eq!(
            bytes.len() as u64,
            n * column.width(feature_dim, coefficients)
        );
        entries.push(ColumnEntry {
            id: column as u32,
            offset,
            length: bytes.len() as u64,
            crc32: crc32fast::hash(bytes),
        });
        offset = align_up(offset + bytes.len() as u64);
    }
    let header = encode_header(n, feature_dim as u32, coefficients as u32, &entries);
    let header_crc = le_u32(&header, 32);
    let (len, sync) = directory
        .write_unsynced(path, &mut |out| {
            let mut written = header.len() as u64;
            out.write_all(&header)?;
            for (column, entry) in set.iter().zip(&entries) {
                let pad = entry.offset - written;
                out.write_all(&[0u8; ALIGN as usize][..pad as usize])?;
                out.write_all(columns.bytes(*column))?;
                written = entry.offset + entry.length;
            }
            let pad = align_up(written) - written;
            out.write_all(&[0u8; ALIGN as usize][..pad as usize])
        })
        .map_err(VolumeError::io(path))?;
    Ok((header_crc, len, sync))
}

/// Header bytes; the CRC field (bytes 32..36) covers the whole header with itself zeroed.
fn encode_header(
    voxel_count: u64,
    feature_dim: u32,
    coefficients: u32,
    entries: &[ColumnEntry],
) -> Vec<u8> {
    let len = header_len(entries.len()) as usize;
    let mut h = Vec::with_capacity(len);
    h.extend_from_slice(&SHARD_MAGIC);
    h.extend_from_slice(&SHARD_VERSION.to_le_bytes());
    h.extend_from_slice(&(len as u32).to_le_bytes());
    h.extend_from_slice(&voxel_count.to_le_bytes());
    h.extend_from_slice(&feature_dim.to_le_bytes());
    h.extend_from_slice(&(entries.len() as u32).to_le_bytes());
    h.extend_from_slice(&0u32.to_le_bytes()); // header CRC, filled below
    h.extend_from_slice(&coefficients.to_le_bytes()); // radiance SH coefficients, 0: none
    for e in entries {
        h.extend_from_slice(&e.id.to_le_bytes());
        h.extend_from_slice(&0u32.to_le_bytes()); // reserved
        h.extend_from_slice(&e.offset.to_le_bytes());
        h.extend_from_slice(&e.length.to_le_bytes());
        h.extend_from_slice(&e.crc32.to_le_bytes());
        h.extend_from_slice(&0u32.to_le_bytes()); // reserved
    }
    h.resize(len, 0);
    let crc = crc32fast::hash(&h);
    h[32..36].copy_from_slice(&crc.to_le_bytes());
    h
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn le_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

/// A shard whose header, lengths and checksums have been checked, read in place from
/// its [`Directory`]'s bytes (a memory mapping on a local disk). Column accessors borrow
/// straight from those bytes: nothing is copied to the heap.
#[derive(Debug)]
pub struct Shard {
    path: PathBuf,
    file: Box<dyn FileBytes>,
    voxel_count: usize,
    feature_dim: usize,
    encoding: FeatureEncoding,
    header_crc: u32,
    /// Radiance SH coefficients per channel; 0 when the shard has no radiance columns.
    coefficients: usize,
    /// Byte ranges of `columns_for(encoding)` and then the radiance columns, in order.
    ranges: Vec<(usize, usize)>,
}

impl Shard {
    /// Maps `path` (a local file) and checks everything before trusting a byte; see
    /// [`Shard::open_in`].
    pub fn open(path: &Path, verify_data: bool) -> Result<Shard> {
        Self::open_in(&LocalDirectory, path, verify_data)
    }

    /// Opens `path` in `directory` and checks everything before trusting a byte: magic,
    /// version, header CRC, column table, bounds, alignment, then (if `verify_data`) every
    /// column's CRC; key order and validity always.
    pub fn open_in(directory: &dyn Directory, path: &Path, verify_data: bool) -> Result<Shard> {
        let file = directory.open(path).map_err(VolumeError::io(path))?;
        let b = file.bytes();
        let file_len = b.len() as u64;
        let truncated = |what: &str, needed: u64| VolumeError::Truncated {
            path: path.into(),
            what: what.into(),
            needed,
            actual: file_len,
        };
        if file_len < FIXED_HEADER_LEN as u64 {
            if file_len >= 8 && b[..8] != SHARD_MAGIC {
                return Err(VolumeError::BadMagic { path: path.into() });
            }
            return Err(truncated("the shard header", FIXED_HEADER_LEN as u64));
        }
        // Columns are cast in place: a `Directory` must hand out 64-aligned bytes (a
        // mapping is page-aligned; `RamDirectory` aligns its buffers).
        if !(b.as_ptr() as usize).is_multiple_of(ALIGN as usize) {
            return Err(VolumeError::MalformedShard {
                path: path.into(),
                reason: "the store handed out bytes that are not 64-byte aligned".into(),
            });
        }
        if b[..8] != SHARD_MAGIC {
            return Err(VolumeError::BadMagic { path: path.into() });
        }
        let version = le_u32(b, 8);
        if version != SHARD_VERSION {
            return Err(VolumeError::UnsupportedVersion {
                path: path.into(),
                found: version,
                supported: SHARD_VERSION,
            });
        }
        let header_len = le_u32(b, 12) as u64;
        let voxel_count = le_u64(b, 16);
        let feature_dim = le_u32(b, 24) as usize;
        let column_count = le_u32(b, 28) as usize;
        let malformed = |reason: String| VolumeError::MalformedShard {
            path: path.into(),
            reason,
        };
        if column_count > 64 || header_len != self::header_len(column_count) {
            return Err(malformed(format!(
                "header length {header_len} does not fit {column_count} columns"
            )));
        }
        if file_len < header_len {
            return Err(truncated("the column table", header_len));
        }
        let mut header = b[..header_len as usize].to_vec();
        let stored_crc = le_u32(&header, 32);
        header[32..36].fill(0);
        let computed = crc32fast::hash(&header);
        if stored_crc != computed {
            return Err(VolumeError::ChecksumMismatch {
                path: path.into(),
                what: "header".into(),
                stored: stored_crc,
                computed,
            });
        }
        if feature_dim == 0 || feature_dim > 65536 {
            return Err(malformed(format!(
                "feature dimension {feature_dim} is out of range 1..=65536"
            )));
        }
        let slot_id = |slot: usize| le_u32(b, FIXED_HEADER_LEN + slot * COLUMN_ENTRY_LEN);
        let encoding = if column_count > FEATURE_SLOT
            && slot_id(FEATURE_SLOT) == Column::FeatureCodes as u32
        {
            FeatureEncoding::Int8
        } else {
            FeatureEncoding::F16
        };
        // Version-1 volumes wrote 0 here (then reserved): no radiance columns.
        let coefficients = le_u32(b, 36) as usize;
        if coefficients > 16 {
            return Err(malformed(format!(
                "{coefficients} radiance SH coefficients per channel (at most 16)"
            )));
        }
        let set = column_set(encoding, coefficients);
        let mut ranges = Vec::with_capacity(set.len());
        for (slot, column) in set.iter().enumerate() {
            let at = FIXED_HEADER_LEN + slot * COLUMN_ENTRY_LEN;
            let entry = ColumnEntry {
                id: le_u32(b, at),
                offset: le_u64(b, at + 8),
                length: le_u64(b, at + 16),
                crc32: le_u32(b, at + 24),
            };
            if slot >= column_count || entry.id != *column as u32 {
                return Err(malformed(format!(
                    "column {} ({}) is missing from the column table",
                    *column as u32,
                    column.name()
                )));
            }
            let expected_len = voxel_count.checked_mul(column.width(feature_dim, coefficients));
            if expected_len != Some(entry.length) {
                return Err(malformed(format!(
                    "column {} holds {} bytes, but {voxel_count} voxels need {:?}",
                    column.name(),
                    entry.length,
                    expected_len
                )));
            }
            if !entry.offset.is_multiple_of(ALIGN) || entry.offset < header_len {
                return Err(malformed(format!(
                    "column {} starts at offset {}, not 64-byte aligned after the header",
                    column.name(),
                    entry.offset
                )));
            }
            let end = entry
                .offset
                .checked_add(entry.length)
                .ok_or_else(|| malformed("column end overflows".into()))?;
            if end > file_len {
                return Err(truncated(&format!("column {}", column.name()), end));
            }
            let range = (entry.offset as usize, end as usize);
            if verify_data {
                let computed = crc32fast::hash(&b[range.0..range.1]);
                if computed != entry.crc32 {
                    return Err(VolumeError::ChecksumMismatch {
                        path: path.into(),
                        what: format!("column {}", column.name()),
                        stored: entry.crc32,
                        computed,
                    });
                }
            }
            ranges.push(range);
        }
        let shard = Shard {
            path: path.into(),
            voxel_count: voxel_count as usize,
            feature_dim,
            encoding,
            header_crc: stored_crc,
            coefficients,
            ranges,
            file,
        };
        // Keys are checked even without `verify_data` (8 bytes a voxel): every reader
        // decodes them and may rely on them being valid and sorted.
        if let Some(at) = shard.keys().windows(2).position(|w| w[0] >= w[1]) {
            return Err(malformed(format!(
                "voxel keys are not strictly increasing at voxel {at}"
            )));
        }
        if let Some(at) = shard
            .keys()
            .iter()
            .position(|&k| super::VoxelKey::decode(k).is_none())
        {
            return Err(malformed(format!(
                "voxel {at} has an invalid key {:#x}",
                shard.keys()[at]
            )));
        }
        if shard.faulted() {
            return Err(malformed(
                "the file shrank while it was being verified".into(),
            ));
        }
        // The checks just touched pages through the mapping (every page, with
        // `verify_data`); let go of those page-table entries so an idle scene costs
        // (almost) no resident memory. The pages stay in the page cache.
        shard.release();
        Ok(shard)
    }

    /// Whether a read of this shard's mapping went past the file's end (it was truncated
    /// on disk after it was mapped): its data can no longer be trusted.
    pub fn faulted(&self) -> bool {
        self.file.faulted()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn len(&self) -> usize {
        self.voxel_count
    }

    pub fn is_empty(&self) -> bool {
        self.voxel_count == 0
    }

    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    pub fn header_crc(&self) -> u32 {
        self.header_crc
    }

    pub fn mapped_bytes(&self) -> usize {
        self.file.bytes().len()
    }

    fn column(&self, column: Column) -> &[u8] {
        let slot = columns_for(self.encoding)
            .iter()
            .chain(&RADIANCE_COLUMNS)
            .position(|c| *c == column)
            .expect("only columns of the shard's encoding are asked for");
        let (start, end) = self.ranges[slot];
        &self.file.bytes()[start..end]
    }

    // The casts cannot fail: the bytes start 64-aligned, every column offset is 64-aligned
    // and every length a multiple of the element size (all checked in `open`).
    pub fn keys(&self) -> &[u64] {
        bytemuck::cast_slice(self.column(Column::Keys))
    }

    pub fn geometry(&self) -> &[f32] {
        bytemuck::cast_slice(self.column(Column::Geometry))
    }

    pub fn colour(&self) -> &[[u8; 4]] {
        bytemuck::cast_slice(self.column(Column::Colour))
    }

    /// Asks for the whole shard to be read into memory ahead of use (async; on a local
    /// disk, into the page cache).
    pub fn prefetch(&self) {
        self.file.prefetch();
    }

    /// Drops this process's resident pages of the shard; on a local disk the data stays
    /// in the page cache.
    pub fn release(&self) {
        self.file.release();
    }

    /// Fraction of the shard resident in memory (on a local disk: in the page cache).
    pub fn cached_fraction(&self) -> f64 {
        self.file.cached_fraction()
    }

    pub fn feature_encoding(&self) -> FeatureEncoding {
        self.encoding
    }

    /// All features, voxel-major, in their stored encoding.
    pub fn features(&self) -> FeatureRows<'_> {
        let dim = self.feature_dim;
        match self.encoding {
            FeatureEncoding::F16 => FeatureRows::F16 {
                dim,
                values: bytemuck::cast_slice::<u8, f16>(self.column(Column::Feature)),
            },
            FeatureEncoding::Int8 => FeatureRows::Int8 {
                dim,
                codes: bytemuck::cast_slice(self.column(Column::FeatureCodes)),
                scales: bytemuck::cast_slice(self.column(Column::FeatureScale)),
            },
        }
    }

    /// Voxel `voxel`'s feature as f32.
    pub fn feature(&self, voxel: usize) -> Vec<f32> {
        self.features().decode(voxel)
    }

    pub fn weight(&self) -> &[f32] {
        bytemuck::cast_slice(self.column(Column::Weight))
    }

    /// The radiance columns, when the shard has them.
    pub fn radiance(&self) -> Option<RadianceRows<'_>> {
        (self.coefficients > 0).then(|| RadianceRows {
            coefficients: self.coefficients,
            density: bytemuck::cast_slice(self.column(Column::RadianceDensity)),
            sh: bytemuck::cast_slice(self.column(Column::RadianceSh)),
        })
    }
}
