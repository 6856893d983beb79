"""The LESV client: one object per server, a method per RPC, numpy in and out."""

from __future__ import annotations

import os
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import grpc
import numpy as np
from google.protobuf import json_format

from . import errors
from .camera import Camera
from .results import JOB_STATES, Job, Mask, MaskStats, SceneInfo, Transfer, View, Voxels
from .v1 import reconstruction_pb2 as rpb
from .v1 import reconstruction_pb2_grpc as rgrpc
from .v1 import scene_query_pb2 as pb
from .v1 import scene_query_pb2_grpc as qgrpc

#: Points per TransferPoints request message: 64 Ki points = 768 KiB of xyz.
DEFAULT_CHUNK_POINTS = 65_536
#: The largest message either side accepts (the server's default too).
MAX_MESSAGE_BYTES = 64 << 20

ArrayLike = Union[np.ndarray, Sequence[float], Sequence[Sequence[float]]]
Text = Union[str, Sequence[str]]
_MODES = {
    None: pb.SCORE_MODE_UNSPECIFIED,
    "cosine": pb.COSINE,
    "normalized": pb.NORMALIZED,
    "relevancy": pb.RELEVANCY,
}


def _mode(mode: Optional[str]) -> int:
    key = mode.lower() if isinstance(mode, str) else mode
    if key not in _MODES:
        raise ValueError(f"unknown score mode {mode!r}: use 'cosine', 'normalized' or 'relevancy'")
    return _MODES[key]


def _packed_floats(field_number: int, values: np.ndarray) -> bytes:
    """The wire form of a packed ``repeated float`` field holding ``values``.

    A packed fixed-width field is its little-endian array behind a tag and a length, so
    large arrays are handed to protobuf as bytes (parsed at C speed) instead of being
    appended element by element from Python.
    """
    data = np.ascontiguousarray(values, dtype="<f4").tobytes()
    return _varint((field_number << 3) | 2) + _varint(len(data)) + data


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _matrix(values: ArrayLike, what: str, width: Optional[int] = None) -> np.ndarray:
    """``values`` as a C-contiguous float32 2-D array, or a ValueError naming ``what``."""
    array = np.asarray(values, dtype=np.float32)
    if array.ndim != 2 or (width is not None and array.shape[1] != width):
        shape = f"(N, {width})" if width is not None else "2-D (rows, dim)"
        raise ValueError(f"{what} must be a {shape} array, got shape {array.shape}")
    return np.ascontiguousarray(array)


def _query(text: Optional[str], embedding: Optional[ArrayLike], what: str = "query") -> pb.Query:
    if (text is None) == (embedding is None):
        raise ValueError(f"give exactly one of text= or embedding= for the {what}")
    if text is not None:
        if not isinstance(text, str):
            raise ValueError(f"the {what} text must be a string, got {type(text).__name__}")
        return pb.Query(text=text)
    vector = np.asarray(embedding, dtype=np.float32)
    if vector.ndim != 1 or vector.size == 0:
        raise ValueError(f"the {what} embedding must be a non-empty 1-D array, got shape {vector.shape}")
    query = pb.Query()
    query.MergeFromString(_packed_floats(2, vector))
    return query


def _negatives(negatives: Optional[Iterable[Union[str, ArrayLike]]]) -> List[pb.Query]:
    out = []
    for negative in negatives or ():
        if isinstance(negative, str):
            out.append(_query(negative, None, "negative"))
        else:
            out.append(_query(None, negative, "negative"))
    return out


def _scan(scene, text, embedding, mode, negatives, chunk_voxels) -> Dict[str, Any]:
    """The fields Similarity and Mask requests share."""
    return dict(
        scene=scene,
        query=_query(text, embedding),
        mode=_mode(mode),
        negatives=_negatives(negatives),
        chunk_voxels=chunk_voxels,
    )


def _set_labels(request, labels: Optional[Sequence[str]], label_embeddings: Optional[ArrayLike]) -> None:
    """A request's label set (TransferPoints, Render): ``label_texts`` from ``labels``, or
    the ``labels`` matrix from ``label_embeddings``; neither leaves both unset."""
    if labels is not None:
        if isinstance(labels, str):
            raise ValueError("labels= is a list of texts, not one string")
        request.label_texts.extend(labels)
    elif label_embeddings is not None:
        matrix = _matrix(label_embeddings, "label_embeddings")
        request.labels.count, request.labels.dim = matrix.shape
        request.labels.MergeFromString(_packed_floats(1, matrix))


def _array(values, dtype) -> np.ndarray:
    return np.fromiter(values, dtype=dtype, count=len(values))


def _scene_info(m: pb.SceneInfo) -> SceneInfo:
    return SceneInfo(
        scene_id=m.scene_id,
        feature_dim=m.feature_dim,
        embedding_space=m.embedding_space,
        voxel_count=m.voxel_count,
        shard_count=m.shard_count,
        origin=_array(m.origin, np.float32),
        root_size=m.root_size,
        min_level=m.min_level,
        max_level=m.max_level,
        bounds=_array(m.bounds, np.float32).reshape(-1, 3),
        mapped_bytes=m.mapped_bytes,
        finest_voxel_size=m.finest_voxel_size,
    )


def _fields(message) -> Dict[str, Any]:
    """The fields a message sets, by proto name: numbers stay numbers (proto3 JSON would
    make 64-bit ones strings), enums become their names, sub-messages dicts."""
    out = {}
    for field, value in message.ListFields():
        if field.message_type is not None:
            out[field.name] = _fields(value)
        elif field.enum_type is not None:
            out[field.name] = field.enum_type.values_by_number[value].name
        else:
            out[field.name] = value
    return out


def _job(m: rpb.Job) -> Job:
    as_dict = _fields

    state = rpb.JobState.Name(m.state) if m.state else "JOB_STATE_UNSPECIFIED"
    return Job(
        id=m.id,
        scene_id=m.scene_id,
        source=m.source,
        state=state,
        stage=m.stage,
        fraction=m.fraction,
        voxels=m.voxels,
        eta_seconds=m.eta_seconds,
        message=m.message,
        attempts=m.attempts,
        created_at=m.created_at,
        started_at=m.started_at,
        finished_at=m.finished_at,
        result=as_dict(m.result) if m.HasField("result") else None,
        training=as_dict(m.training) if m.HasField("training") else None,
        options=as_dict(m.options),
    )


def _protocol(message: str) -> errors.LesvError:
    return errors.LesvError(grpc.StatusCode.INTERNAL, f"the server broke the protocol: {message}")


class Client:
    """A connection to one LESV server.

    ``addr`` is ``host:port`` (plaintext), ``http://host:port`` or ``https://host:port``
    (TLS with the system's roots, or with ``ca``). ``token`` is sent as
    ``authorization: Bearer TOKEN`` on every call. ``ca`` is a PEM file path or PEM bytes
    of the CA that signed the server's certificate (implies TLS); ``tls_domain`` overrides
    the name checked against it. ``timeout`` (seconds) is every call's deadline; a
    streaming call's covers the whole stream.

    Every method raises :class:`lesv.LesvError` (a subclass per common code) when the
    server refuses, and ``ValueError`` for input it can reject before sending.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        addr: str,
        token: Optional[str] = None,
        ca: Optional[Union[str, bytes, os.PathLike]] = None,
        timeout: Optional[float] = None,
        tls_domain: Optional[str] = None,
    ):
        secure = ca is not None
        target = addr
        for scheme, tls in (("https://", True), ("http://", False)):
            if addr.startswith(scheme):
                target, secure = addr[len(scheme):].rstrip("/"), secure or tls
        options = [
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ]
        if tls_domain:
            options.append(("grpc.ssl_target_name_override", tls_domain))
        if secure:
            root = ca
            if isinstance(ca, (str, os.PathLike)):
                with open(ca, "rb") as f:
                    root = f.read()
            credentials = grpc.ssl_channel_credentials(root_certificates=root)
            self._channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._metadata: Tuple[Tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        self.timeout = timeout
        self._query = qgrpc.SceneQueryStub(self._channel)
        self._jobs = rgrpc.ReconstructionStub(self._channel)
        # grpc.health.v1 by hand (a string field in, an enum field out) rather than one
        # more dependency (grpcio-health-checking).
        self._health = self._channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=lambda service: (
                b"\x0a" + _varint(len(service.encode())) + service.encode() if service else b""
            ),
            response_deserializer=lambda data: data,
        )

    # -- plumbing ---------------------------------------------------------------------

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def _call(self, method, request, name: str):
        try:
            return method(request, timeout=self.timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e, name) from None

    def _stream(self, method, request, name: str) -> Iterator:
        """The messages of a server stream, with errors (also mid-stream) as LesvError."""
        try:
            for message in method(request, timeout=self.timeout, metadata=self._metadata):
                yield message
        except grpc.RpcError as e:
            raise errors.from_rpc_error(e, name) from None

    # -- scenes -----------------------------------------------------------------------

    def health(self, service: str = "") -> bool:
        """Whether the server reports ``service`` ("" = the whole server) as serving."""
        response = self._call(self._health, service, "Health/Check")
        return response == b"\x08\x01"  # status = SERVING

    def list_scenes(self) -> List[SceneInfo]:
        """Every scene the server has loaded."""
        response = self._call(self._query.ListScenes, pb.ListScenesRequest(), "ListScenes")
        return [_scene_info(s) for s in response.scenes]

    def get_scene(self, scene: str) -> SceneInfo:
        """One scene's summary; :class:`lesv.NotFound` if the server has no such scene."""
        return _scene_info(self._call(self._query.GetScene, pb.GetSceneRequest(scene=scene), "GetScene"))

    def encode_text(self, texts: Text) -> np.ndarray:
        """The server's text-tower embeddings of ``texts``: float32 (N, D), one row per text
        (unit length when the tower normalises). A single string gives (1, D)."""
        texts = [texts] if isinstance(texts, str) else list(texts)
        response = self._call(self._query.EncodeText, pb.EncodeTextRequest(texts=texts), "EncodeText")
        rows = [_array(e.values, np.float32) for e in response.embeddings]
        if len(rows) != len(texts) or any(r.shape != (response.dim,) for r in rows):
            raise _protocol(f"{len(texts)} texts came back as {len(rows)} embeddings")
        return np.stack(rows) if rows else np.zeros((0, response.dim), np.float32)

    # -- voxel queries ----------------------------------------------------------------

    def _voxels(self, stream, name: str, with_stats: bool):
        ids, centres, sizes, scores = [], [], [], []
        stats, scene_voxels, mode, received = None, 0, "", 0
        for m in self._stream(*stream, name):
            n = m.voxel_count
            if m.voxel_offset != received:
                raise _protocol(f"chunk {m.chunk_index} arrived out of order")
            if (len(m.voxel_ids), len(m.centres), len(m.sizes), len(m.scores)) != (n, 3 * n, n, n):
                raise _protocol(f"a chunk of {n} voxels carried arrays of other lengths")
            ids.append(_array(m.voxel_ids, np.uint64))
            centres.append(_array(m.centres, np.float32))
            sizes.append(_array(m.sizes, np.float32))
            scores.append(_array(m.scores, np.float32))
            received += n
            if with_stats and m.HasField("stats"):
                s = m.stats
                mode, scene_voxels = pb.ScoreMode.Name(s.mode), s.scene_voxels
                stats = MaskStats(
                    count=s.count,
                    bounds=_array(s.bounds, np.float32).reshape(-1, 3),
                    min_score=s.min_score,
                    max_score=s.max_score,
                    mean_score=s.mean_score,
                    scene_min_score=s.scene_min_score,
                    scene_max_score=s.scene_max_score,
                    threshold=s.threshold,
                    mode=mode,
                    scene_voxels=s.scene_voxels,
                )
            elif not with_stats:
                mode, scene_voxels = pb.ScoreMode.Name(m.mode), m.scene_voxels
        join = lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype)
        fields = dict(
            ids=join(ids, np.uint64),
            centres=join(centres, np.float32).reshape(-1, 3),
            sizes=join(sizes, np.float32),
            scores=join(scores, np.float32),
            scene_voxels=scene_voxels,
            mode=mode,
        )
        if with_stats:
            if stats is None:
                raise _protocol("the mask answer carried no stats")
            return Mask(stats=stats, **fields)
        return Voxels(**fields)

    def similarity(
        self,
        scene: str,
        text: Optional[str] = None,
        embedding: Optional[ArrayLike] = None,
        top_k: Optional[int] = None,
        min_score: Optional[float] = None,
        mode: Optional[str] = None,
        negatives: Optional[Iterable[Union[str, ArrayLike]]] = None,
        chunk_voxels: int = 0,
    ) -> Voxels:
        """Scores ``scene``'s voxels against one query (``text=`` for the server's text
        tower, or ``embedding=`` from your own encoder).

        ``top_k``: the k best, best first; ``min_score``: those scoring at least that;
        neither: every voxel in volume order. ``mode``: "cosine" (default), "normalized"
        or "relevancy" (against ``negatives``: texts or embeddings).
        """
        request = pb.SimilarityRequest(**_scan(scene, text, embedding, mode, negatives, chunk_voxels))
        if top_k is not None:
            request.top_k = top_k
        if min_score is not None:
            request.min_score = min_score
        return self._voxels((self._query.Similarity, request), "Similarity", with_stats=False)

    def mask(
        self,
        scene: str,
        text: Optional[str] = None,
        embedding: Optional[ArrayLike] = None,
        threshold: Optional[float] = None,
        mode: Optional[str] = None,
        negatives: Optional[Iterable[Union[str, ArrayLike]]] = None,
        chunk_voxels: int = 0,
    ) -> Mask:
        """The voxels whose score passes ``threshold`` (default: the mode's, 0.7 for the
        default "normalized"), with count, bounds and score statistics in ``.stats``."""
        request = pb.MaskRequest(**_scan(scene, text, embedding, mode, negatives, chunk_voxels))
        if threshold is not None:
            request.threshold = threshold
        return self._voxels((self._query.Mask, request), "Mask", with_stats=True)

    def transfer(
        self,
        scene: str,
        points: ArrayLike,
        labels: Optional[Sequence[str]] = None,
        label_embeddings: Optional[ArrayLike] = None,
        k: Optional[int] = None,
        sigma: Optional[float] = None,
        max_distance: Optional[float] = None,
        return_scores: bool = False,
        return_features: bool = False,
        chunk_points: int = DEFAULT_CHUNK_POINTS,
    ) -> Union[np.ndarray, Transfer]:
        """Labels 3D points with the scene's nearby voxel features.

        ``points``: (N, 3) xyz in the scene's frame, metres. The label set is ``labels``
        (C prompts for the server's text tower) or ``label_embeddings`` (C, D). Returns
        int32 (N,) rows of the label set: without ``max_distance``, a point beyond the
        neighbours' reach takes its nearest voxel's label; with it, such a point gets
        -1. With ``return_scores`` or ``return_features`` a :class:`Transfer` with the
        scores, each point's distance to its nearest voxel (and (N, D) features). Points go up in chunks of ``chunk_points`` on one stream,
        answered in order as they arrive.
        """
        pts = _matrix(points, "points", 3)
        if chunk_points < 1:
            raise ValueError(f"chunk_points must be at least 1, got {chunk_points}")
        first = pb.TransferPointsRequest(
            scene=scene,
            return_features=return_features,
            k=k or 0,
            sigma=sigma or 0.0,
            max_distance=max_distance or 0.0,
        )
        if (labels is None) == (label_embeddings is None):
            raise ValueError("give exactly one of labels= (texts) or label_embeddings= (C, D)")
        _set_labels(first, labels, label_embeddings)
        n = pts.shape[0]
        if n == 0:  # nothing to label (the server refuses an empty chunk)
            empty = np.zeros(0, np.int32)
            if not (return_scores or return_features):
                return empty
            features = np.zeros((0, 0), np.float32) if return_features else None
            return Transfer(labels=empty, scores=np.zeros(0, np.float32), features=features,
                            distances=np.zeros(0, np.float32))
        starts = list(range(0, n, chunk_points))

        def requests():
            for i, start in enumerate(starts):
                message = first if i == 0 else pb.TransferPointsRequest(
                    return_features=return_features
                )
                message.MergeFromString(_packed_floats(3, pts[start : start + chunk_points]))
                yield message

        out_labels, out_scores, out_features, out_distances = [], [], [], []
        received = 0
        for i, m in enumerate(self._stream(self._query.TransferPoints, requests(), "TransferPoints")):
            if i >= len(starts):
                raise _protocol(f"answered {i + 1} chunks to {len(starts)}")
            expected = min(chunk_points, n - starts[i])
            if m.chunk_index != i or m.point_offset != received or m.point_count != expected:
                raise _protocol(f"chunk {m.chunk_index} arrived out of order")
            if len(m.labels) != expected or len(m.scores) != expected:
                raise _protocol(f"chunk {i} of {expected} points carried {len(m.labels)} labels")
            # Distances come with every chunk, or (servers before 0.3) with none.
            if i == 0:
                with_distances = len(m.distances) > 0
            if len(m.distances) != (expected if with_distances else 0):
                raise _protocol(f"chunk {i} of {expected} points carried {len(m.distances)} distances")
            out_labels.append(_array(m.labels, np.int32))
            out_scores.append(_array(m.scores, np.float32))
            if len(m.distances):
                out_distances.append(_array(m.distances, np.float32))
            if return_features:
                out_features.append(_array(m.features, np.float32))
            received += expected
        if received != n:
            raise _protocol(f"answered {received} of {n} points")
        result_labels = np.concatenate(out_labels) if out_labels else np.zeros(0, np.int32)
        if not (return_scores or return_features):
            return result_labels
        features = None
        if return_features:
            flat = np.concatenate(out_features) if out_features else np.zeros(0, np.float32)
            features = flat.reshape(n, -1)
        return Transfer(
            labels=result_labels,
            scores=np.concatenate(out_scores) if out_scores else np.zeros(0, np.float32),
            features=features,
            distances=np.concatenate(out_distances) if out_distances else None,
        )

    def render(
        self,
        scene: str,
        camera: Camera,
        text: Optional[str] = None,
        embedding: Optional[ArrayLike] = None,
        mode: Optional[str] = None,
        negatives: Optional[Iterable[Union[str, ArrayLike]]] = None,
        labels: Optional[Sequence[str]] = None,
        label_embeddings: Optional[ArrayLike] = None,
        min_score: Optional[float] = None,
        chunk_rows: int = 0,
    ) -> View:
        """What ``camera`` sees of ``scene``: colour and depth per pixel, and with a query
        (``text=`` / ``embedding=``) its score per pixel, with a label set (``labels=`` texts
        or ``label_embeddings=`` (C, D)) a label per pixel. ``min_score`` renders only the
        voxels scoring at least that."""
        request = pb.RenderRequest(
            scene=scene,
            camera=camera.to_pb(pb),
            mode=_mode(mode),
            negatives=_negatives(negatives),
            chunk_rows=chunk_rows,
        )
        if text is not None or embedding is not None:
            request.query.CopyFrom(_query(text, embedding))
        if min_score is not None:
            request.min_score = min_score
        if labels is not None and label_embeddings is not None:
            raise ValueError("give at most one of labels= (texts) or label_embeddings= (C, D)")
        _set_labels(request, labels, label_embeddings)
        want_scores = request.HasField("query")
        want_labels = labels is not None or label_embeddings is not None
        w, h = camera.width, camera.height
        colour, depth, scores, label_rows = [], [], [], []
        rows, geometry, view_mode = 0, "", ""
        for band in self._stream(self._query.Render, request, "Render"):
            pixels = band.row_count * band.width
            if (
                (band.width, band.height, band.row_offset) != (w, h, rows)
                or len(band.colour) != 3 * pixels
                or len(band.depth) != pixels
                or (pixels and want_scores != bool(len(band.scores)))
                or (pixels and want_labels != bool(len(band.labels)))
            ):
                raise _protocol(f"band {band.chunk_index} does not follow rows 0..{rows} of the {w} x {h} view")
            colour.append(np.frombuffer(band.colour, np.uint8))
            depth.append(_array(band.depth, np.float32))
            if want_scores:
                scores.append(_array(band.scores, np.float32))
            if want_labels:
                label_rows.append(_array(band.labels, np.int32))
            rows += band.row_count
            geometry, view_mode = band.geometry, pb.ScoreMode.Name(band.mode)
        if rows != h:
            raise _protocol(f"received {rows} of the view's {h} rows")
        plane = lambda parts, dtype: np.concatenate(parts).astype(dtype, copy=False).reshape(h, w)
        return View(
            colour=np.concatenate(colour).reshape(h, w, 3),
            depth=plane(depth, np.float32),
            scores=plane(scores, np.float32) if want_scores else None,
            labels=plane(label_rows, np.int32) if want_labels else None,
            geometry=geometry,
            mode=view_mode,
        )

    # -- fusion jobs ------------------------------------------------------------------

    def submit_fusion(self, source: str, scene_id: str, **options: Any) -> Job:
        """Queues a fusion of the scene directory ``source`` (on the server's file system,
        inside one of its allowed roots) into volume ``scene_id``.

        ``options`` are FusionOptions fields (``voxel_size=0.02``, ``replace=True``,
        ``reconstruction={"iterations": 2000}``, ...); unset ones take the server's defaults.
        """
        fusion_options = rpb.FusionOptions()
        try:
            json_format.ParseDict(options, fusion_options)
        except json_format.ParseError as e:
            raise ValueError(f"fusion options: {e}") from None
        request = rpb.SubmitFusionRequest(source=source, scene_id=scene_id, options=fusion_options)
        return _job(self._call(self._jobs.SubmitFusion, request, "SubmitFusion"))

    def get_job(self, job_id: str) -> Job:
        return _job(self._call(self._jobs.GetJob, rpb.GetJobRequest(id=job_id), "GetJob"))

    def list_jobs(self, state: Optional[str] = None, limit: Optional[int] = None) -> List[Job]:
        """Jobs newest first, optionally only those in ``state`` (one of JOB_STATES)."""
        request = rpb.ListJobsRequest(limit=limit or 0)
        if state is not None:
            if state.upper() not in JOB_STATES:
                raise ValueError(f"unknown job state {state!r}: use one of {', '.join(JOB_STATES)}")
            request.state = rpb.JobState.Value(state.upper())
        return [_job(j) for j in self._call(self._jobs.ListJobs, request, "ListJobs").jobs]

    def cancel_job(self, job_id: str) -> Job:
        """Cancels a queued or running job; a finished one is returned unchanged."""
        return _job(self._call(self._jobs.CancelJob, rpb.CancelJobRequest(id=job_id), "CancelJob"))

    def watch_job(self, job_id: str) -> Iterator[Job]:
        """The job now, then every change until it finishes (an iterator; leaving it early
        does not stop the job)."""
        for event in self._stream(self._jobs.WatchJob, rpb.WatchJobRequest(id=job_id), "WatchJob"):
            yield _job(event.job)
