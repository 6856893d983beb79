"""Python client of the LESV service: open-vocabulary 3D scene queries over gRPC.

    import lesv
    with lesv.Client("127.0.0.1:50051") as client:
        labels = client.transfer("room", points, labels=["floor", "sofa", "lamp"])

See README.md beside this package, and the service's proto/lesv/v1/*.proto.
"""

from .camera import Camera
from .client import DEFAULT_CHUNK_POINTS, Client
from .errors import (
    DataLoss,
    DeadlineExceeded,
    FailedPrecondition,
    InvalidArgument,
    LesvError,
    NotFound,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)
from .results import JOB_STATES, Job, Mask, MaskStats, SceneInfo, Transfer, View, Voxels

__version__ = "0.2.0"

__all__ = [
    "Client",
    "Camera",
    "View",
    "DEFAULT_CHUNK_POINTS",
    "LesvError",
    "NotFound",
    "InvalidArgument",
    "FailedPrecondition",
    "ResourceExhausted",
    "Unavailable",
    "DataLoss",
    "Unauthenticated",
    "DeadlineExceeded",
    "SceneInfo",
    "Voxels",
    "Mask",
    "MaskStats",
    "Transfer",
    "Job",
    "JOB_STATES",
]
