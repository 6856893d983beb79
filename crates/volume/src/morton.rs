//! Morton (Z-order) bit interleaving of three 21-bit coordinates, shared by the volume's
//! voxel keys (19 bits an axis) and the TSDF's corner keys (21 bits an axis, offset).
//! Hand-written: three shifts-and-masks per axis is smaller than any crate's API.

/// The low 21 bits of `v` spread so that bit `b` lands at bit `3b` (higher bits ignored).
#[inline]
pub fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    (x | (x << 2)) & 0x1249_2492_4924_9249
}

/// Inverse of [`spread3`]: every third bit of `v`, from bit 0, gathered into 21 bits.
#[inline]
pub fn compact3(v: u64) -> u64 {
    let mut x = v & 0x1249_2492_4924_9249;
    x = (x | (x >> 2)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x >> 4)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x >> 8)) & 0x001f_0000_ff00_00ff;
    x = (x | (x >> 16)) & 0x001f_0000_0000_ffff;
    (x | (x >> 32)) & 0x1f_ffff
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreading_and_compacting_round_trip_and_interleave_x_fastest() {
        for v in [0u64, 1, 2, 3, 0x7ffff, 0x1f_ffff, 0x15_5555, 123_456] {
            assert_eq!(compact3(spread3(v)), v);
        }
        let key = |x: u64, y: u64, z: u64| spread3(x) | spread3(y) << 1 | spread3(z) << 2;
        assert_eq!(key(1, 0, 0), 1);
        assert_eq!(key(0, 1, 0), 2);
        assert_eq!(key(0, 0, 1), 4);
        assert_eq!(key(2, 0, 0), 8);
        assert_eq!(spread3(1 << 21), 0, "bits past 21 are ignored");
    }
}
