#!/usr/bin/env python3
"""The held-out accuracy suite: generated scenes of several kinds and seeds, each fused by
lesv under several configurations and by a plain implementation of the method written
here in numpy, all scored by point transfer of the scene's ground-truth points.

    scripts/heldout [--kinds cluttered,multiroom,noisy,room] [--seeds 4,5,6]
                    [--configs full,lesv-plain,...] [--work DIR] [--json OUT]

The plain method (`plain_fusion`) is the method as the paper states it and nothing
more, written from its formulas without reading lesv's fusion code: uniform voxels
wherever a depth pixel lands, per view the depth weight w = exp(-(z - D)^2 / (2 beta^2))
(beta = the voxel size), bilinear features, weighted mean, L2 normalisation; transfer
by the K = 8 nearest voxels within 4 sigma, weights exp(-d^2 / (2 sigma^2)), sigma =
the voxel size. No TSDF, no confidence, no octree. The voxel size is the one lesv's
default rule picked for the scene (its finest level), so both work at one resolution.

lesv's volumes are scored through its real interfaces: `lesv fuse`, a `lesv serve` on
loopback, `lesv transfer`. Seeds 1-3 are the ones options were tuned on; the default
seeds 4-6 are held out. Needs numpy and Pillow (scripts/setup-tools puts both in
.tools/venv).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent

# Scene kinds: `lesv demo-scene` arguments.
NOISY_DEPTH = ["--depth-noise", "0.01", "--depth-dropout", "0.03", "--flying-pixels", "0.5",
               "--depth-scale-error", "0.03"]
KINDS = {
    "room": ["--geometry", "room"],
    "cluttered": ["--geometry", "cluttered"],
    "multiroom": ["--geometry", "multiroom", "--frames", "72"],
    "noisy": ["--geometry", "cluttered"] + NOISY_DEPTH,
}

# lesv configurations: `lesv fuse` arguments. `lesv-plain` is lesv run as the plain
# method (one level, no confidence); `method` the method as the paper has it (multi-level
# TSDF and confidence, none of the refinements); the rest the defaults and ablations.
CONFIGS = {
    "full": [],
    "lesv-plain": ["--no-confidence", "--octree-levels", "1", "--tsdf-levels", "1"],
    "no-confidence": ["--no-confidence"],
    "no-edge-taps": ["--no-edge-taps"],
    "no-depth-fit": ["--no-depth-fit"],
    "residual-sigma": ["--residual-sigma"],
    "no-incidence": ["--no-incidence-weight"],
    "no-distance": ["--no-distance-weight"],
    "refine": ["--refine-share", "0.1"],
    "method": ["--no-edge-taps", "--no-depth-fit", "--no-incidence-weight",
               "--no-distance-weight"],
}


def run(cmd, **kw):
    result = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if result.returncode != 0:
        sys.exit(f"{' '.join(map(str, cmd))} failed:\n{result.stderr[-4000:]}")
    return result.stdout


# --- the plain method ---------------------------------------------------------------

def read_frames(scene):
    meta = json.loads((scene / "transforms.json").read_text())
    scale = meta.get("depth_unit_scale_factor", 0.001)
    for frame in meta["frames"]:
        fx, fy = frame.get("fl_x", meta["fl_x"]), frame.get("fl_y", meta["fl_y"])
        cx, cy = frame.get("cx", meta["cx"]), frame.get("cy", meta["cy"])
        w, h = frame.get("w", meta["w"]), frame.get("h", meta["h"])
        depth = np.asarray(Image.open(scene / frame["depth_file_path"]), dtype=np.float64)
        depth = depth * scale
        depth[depth <= 0] = np.nan
        features = np.load(scene / frame["feature_file_path"]).astype(np.float32)
        yield {
            "c2w": np.asarray(frame["transform_matrix"], dtype=np.float64),
            "K": (fx, fy, cx, cy, w, h),
            "depth": depth,
            "features": features,
        }


def unproject(frame):
    fx, fy, cx, cy, w, h = frame["K"]
    depth = frame["depth"]
    v, u = np.nonzero(np.isfinite(depth))
    z = depth[v, u]
    # OpenGL camera: x right, y up, looking down -z.
    cam = np.stack([(u + 0.5 - cx) / fx * z, -(v + 0.5 - cy) / fy * z, -z, np.ones_like(z)])
    return (frame["c2w"] @ cam)[:3].T, z


def project(frame, points):
    fx, fy, cx, cy, w, h = frame["K"]
    world_to_cam = np.linalg.inv(frame["c2w"])
    cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = -cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * cam[:, 0] / z + cx
        v = cy - fy * cam[:, 1] / z
    inside = (z > 1e-9) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    return u, v, z, inside


def bilinear(features, u, v, w, h):
    fh, fw, _ = features.shape
    x = np.clip(u * fw / w - 0.5, 0, fw - 1)
    y = np.clip(v * fh / h - 0.5, 0, fh - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, fw - 1), np.minimum(y0 + 1, fh - 1)
    tx, ty = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - tx) * (1 - ty) * features[y0, x0] + tx * (1 - ty) * features[y0, x1]
            + (1 - tx) * ty * features[y1, x0] + tx * ty * features[y1, x1])


def plain_fusion(scene, size):
    """(voxel centres (M, 3), unit features (M, D)) by the plain method at voxel edge
    `size` metres."""
    frames = list(read_frames(scene))
    keys = np.unique(np.concatenate([
        np.floor(unproject(f)[0] / size).astype(np.int64) for f in frames]), axis=0)
    centres = (keys + 0.5) * size
    dim = frames[0]["features"].shape[2]
    sums = np.zeros((len(centres), dim), dtype=np.float64)
    inv_two_beta_sq = 1.0 / (2.0 * size * size)
    for f in frames:
        u, v, z, inside = project(f, centres)
        index = np.nonzero(inside)[0]
        surface = f["depth"][v[index].astype(int), u[index].astype(int)]
        valid = np.isfinite(surface)
        index, surface = index[valid], surface[valid]
        weight = np.exp(-(z[index] - surface) ** 2 * inv_two_beta_sq)
        keep = weight >= 1e-8
        index, weight = index[keep], weight[keep]
        w, h = f["K"][4], f["K"][5]
        sums[index] += weight[:, None] * bilinear(f["features"], u[index], v[index], w, h)
    norms = np.linalg.norm(sums, axis=1)
    seen = norms > 0
    features = (sums[seen] / norms[seen, None]).astype(np.float32)
    return centres[seen], features


def plain_transfer(centres, features, size, points, labels, k=8):
    """Labels of `points` by the K nearest voxels within 4 sigma (sigma = the voxel
    size), -1 where none is in reach. Voxels are cells of one grid, so the candidates
    are the cells within 4 cells of the point's."""
    sigma, reach = size, 4.0 * size
    span = 1 << 20

    def flat_key(cells):  # one int64 per cell (|index| < 2^19 per axis)
        c = cells + span // 2
        return (c[:, 0] * span + c[:, 1]) * span + c[:, 2]

    flat = flat_key(np.floor(centres / size).astype(np.int64))
    order = np.argsort(flat)
    flat = flat[order]
    cell = np.floor(points / size).astype(np.int64)
    best_d = np.full((len(points), k), np.inf)
    best_i = np.zeros((len(points), k), dtype=np.int64)
    r = int(np.ceil(reach / size))
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            for dz in range(-r, r + 1):
                # Skip cells wholly beyond reach of any point in the centre cell.
                gap = np.maximum(np.abs([dx, dy, dz]) - 1, 0) * size
                if np.sqrt((gap ** 2).sum()) > reach:
                    continue
                q = flat_key(cell + [dx, dy, dz])
                at = np.minimum(np.searchsorted(flat, q), len(flat) - 1)
                hit = flat[at] == q
                idx = order[at]
                d = np.where(hit, np.linalg.norm(centres[idx] - points, axis=1), np.inf)
                worst = np.argmax(best_d, axis=1)
                rows = np.arange(len(points))
                better = d < best_d[rows, worst]
                best_d[rows[better], worst[better]] = d[better]
                best_i[rows[better], worst[better]] = idx[better]
    in_reach = best_d <= reach
    weight = np.where(in_reach, np.exp(-best_d ** 2 / (2 * sigma * sigma)), 0.0)
    mixed = np.einsum("nk,nkd->nd", weight, features[best_i])
    unit_labels = labels / np.linalg.norm(labels, axis=1, keepdims=True)
    predicted = np.argmax(mixed @ unit_labels.T, axis=1).astype(np.int32)
    predicted[~in_reach.any(axis=1)] = -1
    return predicted


def miou(predicted, truth, classes):
    """Mean IoU over the classes present in the truth; a -1 prediction is a miss.
    Returns (mIoU, per-class IoU list with None for absent classes)."""
    ious = []
    for c in range(classes):
        t, p = truth == c, predicted == c
        if not t.any():
            ious.append(None)
            continue
        ious.append(float((t & p).sum() / (t | p).sum()))
    present = [i for i in ious if i is not None]
    return float(np.mean(present)), ious


# --- the suite -----------------------------------------------------------------------

class Server:
    def __init__(self, lesv, data):
        self.proc = subprocess.Popen(
            [lesv, "serve", "--data", str(data), "--addr", "127.0.0.1:0", "--rescan-secs", "1"],
            stdout=subprocess.PIPE, text=True, env={**os.environ, "RUST_LOG": "warn"})
        for line in self.proc.stdout:
            if line.startswith("lesv: listening on "):
                self.url = "http://" + line.split("lesv: listening on ")[1].strip()
                return
        sys.exit("lesv serve exited before listening")

    def close(self):
        self.proc.kill()
        self.proc.wait()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kinds", default="cluttered,multiroom,noisy,room")
    parser.add_argument("--seeds", default="4,5,6", help="1-3 were tuned on")
    parser.add_argument("--configs", default="full,lesv-plain")
    parser.add_argument("--work", type=Path, default=ROOT / "target" / "heldout")
    parser.add_argument("--lesv", default=str(ROOT / "target" / "release" / "lesv"))
    parser.add_argument("--json", type=Path, help="write every score here")
    parser.add_argument("--extra", default="", help="more lesv fuse arguments for every config")
    args = parser.parse_args()
    kinds = args.kinds.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    configs = args.configs.split(",")
    for name in kinds:
        if name not in KINDS:
            sys.exit(f"unknown kind {name!r}; kinds: {', '.join(KINDS)}")
    for name in configs:
        if name not in CONFIGS:
            sys.exit(f"unknown config {name!r}; configs: {', '.join(CONFIGS)}")
    extra = args.extra.split()
    data = args.work / "data"
    rows = []
    for kind in kinds:
        for seed in seeds:
            scene = args.work / f"{kind}-{seed}"
            if not (scene / "transforms.json").exists():
                run([args.lesv, "demo-scene", "--out", scene, "--seed", str(seed)] + KINDS[kind])
            points = np.load(scene / "gt/points.npy")
            truth = np.load(scene / "gt/labels.npy")
            labels = np.load(scene / "gt/label_embeddings.npy")
            row = {"kind": kind, "seed": seed}
            for config in configs:
                report = json.loads(run(
                    [args.lesv, "fuse", scene, "--data", data, "--scene-id",
                     f"{kind}-{seed}-{config}", "--force", "--json"] + CONFIGS[config] + extra,
                    env={**os.environ, "RUST_LOG": "warn"}))
                row[config] = {"voxels": report["voxel_count"], "seconds": report["seconds"],
                               "voxel_size": report["voxel_size"]}
            size = row[configs[0]]["voxel_size"]
            started = time.perf_counter()
            centres, features = plain_fusion(scene, size)
            plain_seconds = time.perf_counter() - started
            predicted = plain_transfer(centres, features, size, points, labels)
            score, classes = miou(predicted, truth, len(labels))
            row["voxel_size"] = size
            row["plain"] = {"miou": score, "voxels": len(centres), "seconds": plain_seconds,
                            "classes": classes}
            rows.append((row, scene, points, truth, labels))
            print(f"{kind} seed {seed}: plain {100 * score:.1f} ({len(centres)} voxels of "
                  f"{size:.4f} m)", file=sys.stderr)
    server = Server(args.lesv, data)
    try:
        for row, scene, points, truth, labels in rows:
            for config in configs:
                out = args.work / "predicted.npy"
                run([args.lesv, "transfer", "--server", server.url, "--scene",
                     f"{row['kind']}-{row['seed']}-{config}", "--points", scene / "gt/points.npy",
                     "--label-embeddings", scene / "gt/label_embeddings.npy", "--out", out])
                row[config]["miou"], row[config]["classes"] = miou(np.load(out), truth, len(labels))
    finally:
        server.close()
    results = [r for r, *_ in rows]
    header = ["kind", "seed", "plain"] + configs + [f"{configs[0]} - plain"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in results:
        cells = [r["kind"], str(r["seed"]), f"{100 * r['plain']['miou']:.1f}"]
        cells += [f"{100 * r[c]['miou']:.1f}" for c in configs]
        cells.append(f"{100 * (r[configs[0]]['miou'] - r['plain']['miou']):+.1f}")
        print("| " + " | ".join(cells) + " |")
    for kind in kinds:
        mine = [r for r in results if r["kind"] == kind]
        gains = [100 * (r[configs[0]]["miou"] - r["plain"]["miou"]) for r in mine]
        seconds = {c: sum(r[c]["seconds"] for r in mine) for c in configs}
        print(f"{kind}: mean {configs[0]} - plain {np.mean(gains):+.2f} mIoU, worst "
              f"{min(gains):+.2f}; fusion seconds " +
              ", ".join(f"{c} {s:.2f}" for c, s in seconds.items()))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
