"""A pinhole camera for ``Client.render``, as nerfstudio's transforms.json describes one."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Union

import numpy as np


@dataclass(eq=False)
class Camera:
    """Image size in pixels, focal lengths and principal point in pixels, and the
    camera-to-world pose (4 x 4, OpenGL axes: the camera looks down -Z, +Y up)."""

    width: int
    height: int
    fl_x: float
    fl_y: float
    cx: float
    cy: float
    camera_to_world: np.ndarray

    @classmethod
    def from_transforms(cls, path: Union[str, os.PathLike], frame: int) -> "Camera":
        """Frame ``frame`` of a transforms.json (intrinsics per frame or for all frames)."""
        with open(path) as f:
            doc = json.load(f)
        frames = doc.get("frames", [])
        if not 0 <= frame < len(frames):
            raise ValueError(f"{path} has {len(frames)} frames; frame {frame} does not exist")
        entry = frames[frame]

        def field(*names):
            for name in names:
                for source in (entry, doc):
                    if name in source:
                        return source[name]
            raise ValueError(f"{path}: frame {frame} has no {names[0]}")

        return cls(
            width=int(field("w", "width")),
            height=int(field("h", "height")),
            fl_x=float(field("fl_x")),
            fl_y=float(field("fl_y", "fl_x")),
            cx=float(field("cx")),
            cy=float(field("cy")),
            camera_to_world=np.asarray(entry["transform_matrix"], dtype=np.float64),
        )

    def to_pb(self, pb):
        pose = np.asarray(self.camera_to_world, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"camera_to_world must be 4 x 4, got shape {pose.shape}")
        return pb.Camera(
            width=self.width,
            height=self.height,
            fl_x=self.fl_x,
            fl_y=self.fl_y,
            cx=self.cx,
            cy=self.cy,
            camera_to_world=pose.ravel().tolist(),
        )
