"""The Python client against a real server over loopback (see conftest.py)."""

import subprocess

import grpc
import numpy as np
import pytest

import lesv

from conftest import LESV, TOKEN, Server, lesv as run_lesv, tower_flags


def miou(pred, truth, classes):
    ious = []
    for c in range(classes):
        union = np.sum((pred == c) | (truth == c))
        if union:
            ious.append(np.sum((pred == c) & (truth == c)) / union)
    return float(np.mean(ious))


def test_scenes(client):
    scenes = client.list_scenes()
    assert [s.scene_id for s in scenes] == ["demo"]
    info = client.get_scene("demo")
    assert (info.scene_id, info.voxel_count) == (scenes[0].scene_id, scenes[0].voxel_count)
    assert info.feature_dim == 64 and info.voxel_count > 10_000
    assert info.bounds.shape == (2, 3) and np.all(info.bounds[0] < info.bounds[1])
    assert info.origin.shape == (3,) and info.finest_voxel_size > 0
    assert client.health()


def test_unknown_scene_is_not_found_with_the_servers_message(client):
    with pytest.raises(lesv.NotFound) as caught:
        client.get_scene("no-such-room")
    error = caught.value
    assert error.code == grpc.StatusCode.NOT_FOUND
    assert "no-such-room" in error.details
    assert isinstance(error, lesv.LesvError) and "GetScene" in str(error)


def test_encode_text(client, room):
    embeddings = client.encode_text(["sofa", "floor"])
    assert embeddings.shape == (2, 64) and embeddings.dtype == np.float32
    assert np.allclose(np.linalg.norm(embeddings, axis=1), 1.0, atol=1e-4)
    assert client.encode_text("sofa").shape == (1, 64)
    assert np.allclose(client.encode_text("sofa")[0], embeddings[0])
    with pytest.raises(lesv.InvalidArgument):
        client.encode_text([" "])


def test_similarity_top_k_by_text_and_by_embedding(client):
    best = client.similarity("demo", text="sofa", top_k=5)
    assert len(best) == 5 and best.mode == "COSINE"
    assert best.ids.dtype == np.uint64 and best.centres.shape == (5, 3)
    assert best.sizes.shape == (5,) and np.all(best.sizes > 0)
    assert np.all(np.diff(best.scores) <= 0), "top_k comes best first"
    assert best.scene_voxels == client.get_scene("demo").voxel_count
    same = client.similarity("demo", embedding=client.encode_text("sofa")[0], top_k=5)
    assert np.array_equal(same.ids, best.ids)
    assert np.allclose(same.scores, best.scores, atol=1e-6)


def test_similarity_chunks_join_into_one_answer(client):
    whole = client.similarity("demo", text="sofa", mode="normalized", min_score=0.8)
    chunked = client.similarity("demo", text="sofa", mode="normalized", min_score=0.8, chunk_voxels=97)
    assert len(whole) > 3 * 97, "the answer should span several chunks"
    assert np.array_equal(whole.ids, chunked.ids)
    assert np.array_equal(whole.centres, chunked.centres)
    assert np.array_equal(whole.scores, chunked.scores)
    assert np.all(whole.scores >= 0.8) and whole.mode == "NORMALIZED"


def test_mask(client):
    mask = client.mask("demo", text="globe")
    stats = mask.stats
    assert stats.count == len(mask) > 0
    assert stats.threshold == pytest.approx(0.7) and stats.mode == "NORMALIZED"
    assert np.all(mask.scores >= stats.threshold)
    assert stats.min_score == pytest.approx(mask.scores.min())
    lo = mask.centres - mask.sizes[:, None] / 2
    hi = mask.centres + mask.sizes[:, None] / 2
    assert np.allclose(stats.bounds[0], lo.min(axis=0), atol=1e-5)
    assert np.allclose(stats.bounds[1], hi.max(axis=0), atol=1e-5)
    relevancy = client.mask("demo", text="globe", mode="relevancy", threshold=0.9, negatives=["floor", "wall"])
    assert relevancy.stats.mode == "RELEVANCY" and len(relevancy) <= len(mask) + relevancy.stats.count


def test_transfer_with_texts_and_with_embeddings(client, room):
    labels = client.transfer("demo", room.points, labels=room.classes)
    assert labels.dtype == np.int32 and labels.shape == (len(room.points),)
    assert miou(labels, room.truth, len(room.classes)) >= 0.7
    # The same label set as embeddings, in small chunks on one stream: the same answer.
    embeddings = client.encode_text(room.classes)
    chunked = client.transfer("demo", room.points, label_embeddings=embeddings, chunk_points=5000)
    assert np.array_equal(chunked, labels)
    full = client.transfer("demo", room.points[:100], labels=room.classes, return_features=True)
    assert isinstance(full, lesv.Transfer)
    assert np.array_equal(full.labels, labels[:100])
    assert full.features.shape == (100, 64) and full.scores.shape == (100,)
    # A point's score is its feature's cosine with its label's embedding.
    unit = full.features / np.linalg.norm(full.features, axis=1, keepdims=True)
    cosines = np.sum(unit * embeddings[full.labels], axis=1)
    assert np.allclose(cosines, full.scores, atol=1e-3)


def test_transfer_far_points_and_empty_input(client, room):
    far = np.array([[1e3, 1e3, 1e3]], np.float32)
    # Beyond reach: the nearest voxel's label, and how far away it is.
    out = client.transfer("demo", far, labels=room.classes, return_scores=True)
    assert 0 <= out.labels[0] < len(room.classes) and np.isfinite(out.scores[0])
    assert out.distances.shape == (1,) and 1.6e3 < out.distances[0] < 1.8e3
    # A reach the caller sets is a hard limit.
    out = client.transfer("demo", far, labels=room.classes, max_distance=0.5, return_scores=True)
    assert out.labels.tolist() == [-1] and np.isnan(out.scores[0])
    near = client.transfer("demo", room.points[:100], labels=room.classes, return_scores=True)
    assert (near.distances < 0.1).all()
    # No points, no call: an empty answer.
    assert client.transfer("demo", np.zeros((0, 3)), labels=room.classes).shape == (0,)


def test_bad_input_raises_before_or_from_the_server(client, room):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        client.transfer("demo", np.zeros((4, 2)), labels=room.classes)
    with pytest.raises(ValueError, match="exactly one"):
        client.transfer("demo", room.points[:4])
    with pytest.raises(ValueError, match="exactly one"):
        client.similarity("demo", text="sofa", embedding=np.ones(64))
    with pytest.raises(ValueError, match="score mode"):
        client.similarity("demo", text="sofa", mode="loudest")
    # What only the server can judge comes back with its code and sentence.
    with pytest.raises(lesv.InvalidArgument) as caught:
        client.similarity("demo", embedding=np.ones(63), top_k=1)
    assert "64" in caught.value.details and "63" in caught.value.details
    nan = room.points[:4].copy()
    nan[1, 2] = np.nan
    with pytest.raises(lesv.InvalidArgument):
        client.transfer("demo", nan, labels=room.classes)
    with pytest.raises(lesv.NotFound):
        client.transfer("nowhere", room.points[:4], labels=room.classes)


def test_cli_gives_the_same_labels(client, room, server, tmp_path):
    points = tmp_path / "points.npy"
    np.save(points, room.points[:20_000])
    pred = tmp_path / "pred.npy"
    run_lesv(
        "transfer", "--server", server.url, "--scene", "demo", "--points", str(points),
        "--labels", ",".join(room.classes), "--out", str(pred),
    )
    assert np.array_equal(np.load(pred), client.transfer("demo", room.points[:20_000], labels=room.classes))


def test_fusion_jobs(client, room):
    inbox = room.data / "inbox"
    run_lesv("demo-scene", "--out", str(inbox / "second"), "--seed", "3", *tower_flags())
    job = client.submit_fusion(str(inbox / "second"), "second", voxel_size=0.05, replace=True)
    assert job.state in ("QUEUED", "RUNNING", "SUCCEEDED") and job.scene_id == "second"
    assert job.options["voxel_size"] == pytest.approx(0.05)
    seen = list(client.watch_job(job.id))
    assert seen and seen[-1].done and seen[-1].state == "SUCCEEDED", seen[-1]
    fractions = [j.fraction for j in seen]
    drops = [(a.stage, a.fraction, b.stage, b.fraction) for a, b in zip(seen, seen[1:]) if b.fraction < a.fraction]
    assert not drops, drops
    done = client.get_job(job.id)
    assert done.result["voxel_count"] > 0 and done.result["frames"] > 0
    assert job.id in [j.id for j in client.list_jobs(state="succeeded")]
    assert client.cancel_job(job.id).state == "SUCCEEDED", "cancelling a finished job changes nothing"
    with pytest.raises(lesv.NotFound):
        client.get_job("no-such-job")
    with pytest.raises(lesv.InvalidArgument):
        client.submit_fusion("/etc", "escape")
    with pytest.raises(ValueError, match="fusion options"):
        client.submit_fusion(str(inbox / "second"), "x", voxel_sise=0.05)


def test_tokens(room):
    tokens = room.root / "tokens"
    tokens.write_text(f"{TOKEN}\n")
    server = Server(room.data, "--tokens-file", str(tokens))
    try:
        with lesv.Client(server.addr) as anonymous, pytest.raises(lesv.Unauthenticated):
            anonymous.list_scenes()
        with lesv.Client(server.url, token=TOKEN) as allowed:
            assert "demo" in [s.scene_id for s in allowed.list_scenes()]
    finally:
        server.stop()


def test_unreachable_server_is_unavailable():
    with lesv.Client("127.0.0.1:1", timeout=5) as client, pytest.raises(lesv.Unavailable):
        client.list_scenes()


def test_render_matches_the_cli(client, room, server, tmp_path):
    transforms = room.scene / "transforms.json"
    camera = lesv.Camera.from_transforms(transforms, 3)
    view = client.render("demo", camera, text="sofa", labels=room.classes, chunk_rows=7)
    h, w = camera.height, camera.width
    assert view.colour.shape == (h, w, 3) and view.colour.dtype == np.uint8
    assert view.depth.shape == (h, w) and view.scores.shape == (h, w) and view.labels.shape == (h, w)
    seen = np.isfinite(view.depth)
    assert seen.mean() > 0.9 and view.colour[seen].mean() > 10
    assert np.all(view.labels[seen] >= 0) and np.all(view.labels[~seen] == -1)
    out = {name: tmp_path / f"{name}.npy" for name in ("depth", "scores", "labels")}
    run_lesv(
        "render", "--server", server.url, "--scene", "demo", "--camera", str(transforms), "--frame", "3",
        "--out", str(tmp_path / "view.png"), "--text", "sofa", "--labels", ",".join(room.classes),
        "--depth-out", str(out["depth"]), "--scores-out", str(out["scores"]), "--labels-out", str(out["labels"]),
    )
    assert np.array_equal(np.load(out["depth"]), view.depth, equal_nan=True)
    assert np.array_equal(np.load(out["scores"]), view.scores, equal_nan=True)
    assert np.array_equal(np.load(out["labels"]), view.labels)
    plain = client.render("demo", camera)
    assert plain.scores is None and plain.labels is None
    assert np.array_equal(plain.colour, view.colour)
    with pytest.raises(ValueError, match="frame 99"):
        lesv.Camera.from_transforms(transforms, 99)
