"""What the client's calls return: plain dataclasses of numpy arrays and numbers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np


# eq=False: numpy fields have no single truth value; compare fields instead.
@dataclass(frozen=True, eq=False)
class SceneInfo:
    """One served scene's summary (``GetScene``)."""

    scene_id: str
    #: Width of every voxel feature.
    feature_dim: int
    #: The encoder the features are aligned with; text queries need the same one.
    embedding_space: str
    voxel_count: int
    shard_count: int
    #: Octree root cube: min corner (3,) and edge length, metres.
    origin: np.ndarray
    root_size: float
    min_level: int
    max_level: int
    #: Axis-aligned bounds of the voxels, metres: ``[[min x, y, z], [max x, y, z]]``.
    bounds: np.ndarray
    #: Bytes the scene occupies on disk (memory-mapped by the server).
    mapped_bytes: int
    finest_voxel_size: float


@dataclass(eq=False)
class Voxels:
    """Voxels of an answer, as parallel arrays (``Similarity``; ``Mask`` adds stats)."""

    #: uint64 keys ``(morton(i, j, k) << 5) | level``, (N,).
    ids: np.ndarray
    #: float32 centres, metres, (N, 3).
    centres: np.ndarray
    #: float32 edge lengths, metres, (N,).
    sizes: np.ndarray
    #: float32 scores in ``mode``, (N,).
    scores: np.ndarray
    #: Voxels in the whole scene.
    scene_voxels: int
    #: "COSINE", "NORMALIZED" or "RELEVANCY".
    mode: str

    def __len__(self) -> int:
        return int(self.ids.shape[0])


# eq=False: numpy fields have no single truth value; compare fields instead.
@dataclass(frozen=True, eq=False)
class MaskStats:
    count: int
    #: Bounds of the selected voxel cubes, ``[[min], [max]]`` (zeros when empty).
    bounds: np.ndarray
    min_score: float
    max_score: float
    mean_score: float
    #: The score range over the whole scene, to judge the threshold by.
    scene_min_score: float
    scene_max_score: float
    threshold: float
    mode: str
    scene_voxels: int


@dataclass(eq=False)
class Mask(Voxels):
    """The voxels passing a threshold, and statistics about them."""

    stats: Optional[MaskStats] = None


@dataclass(eq=False)
class Transfer:
    """Point transfer with scores (and features when asked)."""

    #: int32 (N,): row of the label set, -1 where no voxel was within a
    #: ``max_distance`` the caller set (without one, the nearest voxel's label).
    labels: np.ndarray
    #: float32 (N,): cosine of each point's feature with its label (NaN for -1).
    scores: np.ndarray
    #: float32 (N, D) interpolated features, when ``return_features``.
    features: Optional[np.ndarray] = None
    #: float32 (N,): distance from each point to its nearest voxel's cube, metres (0
    #: inside one); None from a server before lesv 0.3.
    distances: Optional[np.ndarray] = None


@dataclass(eq=False)
class View:
    """What a camera sees of a scene (``Render``), row-major from the top-left pixel."""

    #: uint8 (H, W, 3); black where the view sees nothing.
    colour: np.ndarray
    #: float32 (H, W) z-depth along the camera axis, metres; NaN where nothing is seen.
    depth: np.ndarray
    #: float32 (H, W) scores of the query in ``mode`` (NaN where nothing is seen), or None.
    scores: Optional[np.ndarray]
    #: int32 (H, W) rows of the label set (-1 where nothing is seen), or None.
    labels: Optional[np.ndarray]
    #: "radiance" or "voxels": what was composited.
    geometry: str
    mode: str


#: Job states, as the wire names them.
JOB_STATES = ("QUEUED", "RUNNING", "SUCCEEDED", "FAILED", "CANCELLED")


@dataclass(frozen=True)
class Job:
    """A fusion job (``SubmitFusion``, ``GetJob``, ``WatchJob``)."""

    id: str
    scene_id: str
    source: str
    #: One of :data:`JOB_STATES`.
    state: str
    #: What the worker is doing ("reading frames", "fusing", ...), empty when queued.
    stage: str
    #: 0 to 1 over the whole job.
    fraction: float
    voxels: int
    eta_seconds: float
    #: Why it failed or was cancelled.
    message: str
    attempts: int
    created_at: float
    started_at: float
    finished_at: float
    #: The FusionResult once succeeded (voxel_count, shard_count, frames, ...).
    result: Optional[Dict[str, Any]] = None
    #: The last training iteration of a reconstruction (iteration, iterations, loss, psnr).
    training: Optional[Dict[str, Any]] = None
    options: Dict[str, Any] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        """Whether the job has finished (succeeded, failed or cancelled)."""
        return self.state in ("SUCCEEDED", "FAILED", "CANCELLED")
