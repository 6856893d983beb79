#!/usr/bin/env python3
"""Test fixture: write a field of this repository (crates/radiance/src/store.rs layout)
as a checkpoint in the reference SVRaster layout (`SVInOut.save`'s dict, torch.save),
so that deploy/models/export_svraster.py can be tested on a real .pt file.

Usage: make-svraster-checkpoint.py FIELD_DIR OUT.pt     (needs torch and numpy)
"""

import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "deploy", "models"))
from export_svraster import MAX_NUM_LEVELS, grid_point_links  # noqa: E402


def ijk_to_octpath(ijk, level):
    path = np.zeros(len(level), dtype=np.int64)
    for bit in range(MAX_NUM_LEVELS):
        group = (((ijk[:, 0] >> bit) & 1) << 2) | (((ijk[:, 1] >> bit) & 1) << 1) | ((ijk[:, 2] >> bit) & 1)
        path |= group << (3 * bit)
    return path << (3 * (MAX_NUM_LEVELS - level))


def main():
    field_dir, out = sys.argv[1], sys.argv[2]
    header = json.load(open(os.path.join(field_dir, "field.json")))
    keys = np.load(os.path.join(field_dir, "keys.npy")).astype(np.int64)
    density = np.load(os.path.join(field_dir, "density.npy"))
    sh = np.load(os.path.join(field_dir, "sh.npy"))
    level, ijk = keys[:, 0], keys[:, 1:]
    links = grid_point_links(ijk, level)
    grid = np.zeros(links.max() + 1, dtype=np.float32)
    grid[links.reshape(-1)] = density.reshape(-1)  # coinciding corners hold one value
    extent = header["root_size"]
    center = np.array(header["origin"]) + 0.5 * extent
    state = {
        "active_sh_degree": header["sh_degree"],
        "scene_center": torch.tensor(center, dtype=torch.float32),
        "inside_extent": torch.tensor([extent], dtype=torch.float32),
        "scene_extent": torch.tensor([extent], dtype=torch.float32),
        "octpath": torch.from_numpy(ijk_to_octpath(ijk, level)).reshape(-1, 1),
        "octlevel": torch.from_numpy(level.astype(np.int8)).reshape(-1, 1),
        "_geo_grid_pts": torch.from_numpy(grid).reshape(-1, 1),
        "_sh0": torch.from_numpy(np.ascontiguousarray(sh[:, 0, :])),
        "_shs": torch.from_numpy(np.ascontiguousarray(sh[:, 1:, :])),
        "quantized": False,
    }
    torch.save(state, out)


if __name__ == "__main__":
    main()
