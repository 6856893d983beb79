#!/usr/bin/env python3
"""Convert a checkpoint of the reference SVRaster implementation (NVlabs/svraster,
`checkpoints/iterNNNNNN_model.pt`, written by `SVInOut.save`) into the field layout
`lesv fuse --svraster DIR` reads (crates/radiance/src/store.rs):

    DIR/field.json   {"format": "lesv-radiance-field", "version": 1, "origin", "root_size",
                      "sh_degree", "voxels"}
    DIR/keys.npy     int32 (N, 4): level, i, j, k
    DIR/density.npy  float32 (N, 8): raw density at each voxel's corners
    DIR/sh.npy       float32 (N, (d+1)^2, 3): SH coefficients, sh0 first

What the checkpoint holds and how it maps (SVRaster's src/utils/octree_utils.py):
- `octpath` (int64) and `octlevel`: a voxel's path from the root, 3 bits per level
  (x << 2 | y << 1 | z), the finest bit of i, j, k lowest in the level's block, the block
  shifted up by 3 * (16 - level); level L has edge `scene_extent * 2^-L`;
- `scene_center`, `scene_extent`: the root cube (min corner `center - extent / 2`);
- `_geo_grid_pts` (M, 1): raw density per grid point; the points are the voxels' corners
  at the finest level's integer coordinates (`(ijk + corner) << (16 - level)`), in the
  sorted order `torch.unique(dim=0)` gives them;
- `_sh0` (N, 3) and `_shs` (N, (d+1)^2 - 1, 3): SH coefficients in the same basis and
  order as this repository's `sh.rs` (colour = 0.5 + sum Y_i c_i).
Quantised checkpoints (`quantized: true`) are refused: save one without `--quantize`.

Usage: export_svraster.py CHECKPOINT.pt OUT_DIR     (needs torch and numpy)
"""

import json
import os
import sys

import numpy as np

MAX_NUM_LEVELS = 16
CORNERS = np.array([[c >> 2 & 1, c >> 1 & 1, c & 1] for c in range(8)], dtype=np.int64)


def octpath_to_ijk(octpath, octlevel):
    """(N,) int64 paths and levels -> (N, 3) int64 voxel coordinates at their levels."""
    path = octpath >> (3 * (MAX_NUM_LEVELS - octlevel))
    ijk = np.zeros((len(octpath), 3), dtype=np.int64)
    for bit in range(MAX_NUM_LEVELS):
        group = (path >> (3 * bit)) & 0b111
        ijk[:, 0] |= ((group >> 2) & 1) << bit
        ijk[:, 1] |= ((group >> 1) & 1) << bit
        ijk[:, 2] |= (group & 1) << bit
    return ijk


def grid_point_links(ijk, octlevel):
    """Each voxel's 8 corners as indices into the sorted unique grid points."""
    shift = (MAX_NUM_LEVELS - octlevel)[:, None, None]
    points = (ijk[:, None, :] << shift) + (CORNERS[None, :, :] << shift)
    _, inverse = np.unique(points.reshape(-1, 3), axis=0, return_inverse=True)
    return inverse.reshape(-1, 8)


def export(state, out):
    if state.get("quantized", False):
        raise SystemExit("quantized checkpoint: save it again without quantisation")
    as_np = lambda v: v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
    octpath = as_np(state["octpath"]).reshape(-1).astype(np.int64)
    octlevel = as_np(state["octlevel"]).reshape(-1).astype(np.int64)
    if len(octpath) != len(octlevel) or len(octpath) == 0:
        raise SystemExit("octpath and octlevel must be non-empty and of one length")
    if octlevel.min() < 1 or octlevel.max() > MAX_NUM_LEVELS:
        raise SystemExit(f"levels must be 1 to {MAX_NUM_LEVELS}")
    grid = as_np(state["_geo_grid_pts"]).reshape(-1).astype(np.float32)
    sh0 = as_np(state["_sh0"]).astype(np.float32).reshape(len(octpath), 1, 3)
    shs = as_np(state["_shs"]).astype(np.float32).reshape(len(octpath), -1, 3)
    coefficients = 1 + shs.shape[1]
    degree = int(round(coefficients ** 0.5)) - 1
    if (degree + 1) ** 2 != coefficients or degree > 3:
        raise SystemExit(f"{coefficients} SH coefficients per channel is no degree 0 to 3")
    ijk = octpath_to_ijk(octpath, octlevel)
    links = grid_point_links(ijk, octlevel)
    if links.max() >= len(grid):
        raise SystemExit(f"{len(grid)} grid points, but the voxels' corners need {links.max() + 1}")
    center = as_np(state["scene_center"]).reshape(3).astype(np.float64)
    extent = float(as_np(state["scene_extent"]).reshape(-1)[0])
    os.makedirs(out, exist_ok=True)
    keys = np.concatenate([octlevel[:, None], ijk], axis=1).astype(np.int32)
    np.save(os.path.join(out, "keys.npy"), keys)
    np.save(os.path.join(out, "density.npy"), grid[links].astype(np.float32))
    np.save(os.path.join(out, "sh.npy"), np.concatenate([sh0, shs], axis=1))
    header = {
        "format": "lesv-radiance-field",
        "version": 1,
        "origin": (center - 0.5 * extent).tolist(),
        "root_size": extent,
        "sh_degree": degree,
        "voxels": int(len(octpath)),
    }
    with open(os.path.join(out, "field.json"), "w") as f:
        json.dump(header, f, indent=2)
    return header


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    import torch

    state = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
    header = export(state, sys.argv[2])
    print(json.dumps(header))


if __name__ == "__main__":
    main()
