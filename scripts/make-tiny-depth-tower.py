#!/usr/bin/env python3
"""Builds a tiny, random, Depth Anything V2-shaped depth tower for tests and the demo.

Writes into OUT_DIR (default .tools/models/tiny-depth):
  depth.onnx         patchify (14x14 conv, width 16), a GELU 1x1 mixing layer, a head to
                     one channel, Softplus (positive, as Depth Anything's ReLU head), and a
                     bilinear resize back to the input size. Input `pixel_values` float32
                     (1, 3, H, W), ImageNet-normalised RGB, H and W multiples of 14;
                     output `predicted_depth` float32 (1, H, W): relative inverse depth.
  depth_tower.json   the description the Rust `depth` module reads (Depth Anything V2's
                     processor settings, at a small input size).
  reference.json     an input image and the Rust side's expected output on it: resized
                     and normalised here with numpy as the Rust side does, then run by
                     Python onnxruntime (the Rust parity test compares against it).

Deterministic in --seed. Needs numpy, onnx, onnxruntime (scripts/setup-tools).
"""
import argparse
import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper

from tinyonnx import Graph

# LESV's own preparation of an image, replayed in numpy (one copy, beside the export).
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "deploy", "models"))
from export_depth_anything import lesv_pixels, lesv_size  # noqa: E402

PATCH = 14
WIDTH = 16
INPUT_SIZE = 56  # the processor's size (Depth Anything V2: 518)
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def build_model(rng):
    g = Graph(rng)
    conv_w = g.weight("patch_w", (WIDTH, 3, PATCH, PATCH), 1.0 / np.sqrt(3 * PATCH * PATCH))
    conv_b = g.weight("patch_b", (WIDTH,), 0.05)
    x = g.op("Conv", ["pixel_values", conv_w, conv_b], kernel_shape=[PATCH, PATCH], strides=[PATCH, PATCH])
    mix_w = g.weight("mix_w", (WIDTH, WIDTH, 1, 1), 1.0 / np.sqrt(WIDTH))
    mix_b = g.weight("mix_b", (WIDTH,), 0.05)
    x = g.op("Gelu", [g.op("Conv", [x, mix_w, mix_b], kernel_shape=[1, 1])])
    head_w = g.weight("head_w", (1, WIDTH, 1, 1), 1.0 / np.sqrt(WIDTH))
    head_b = g.weight("head_b", (1,), value=np.array([0.5]))
    x = g.op("Softplus", [g.op("Conv", [x, head_w, head_b], kernel_shape=[1, 1])])
    # Back to the input's size, as Depth Anything's head interpolates to it.
    spatial = g.op("Shape", ["pixel_values"], start=2)
    size = g.op("Concat", [g.const_i64("ones", [1, 1]), spatial], axis=0)
    x = g.op("Resize", [x, "", "", size], mode="linear")
    g.nodes.append(helper.make_node("Squeeze", [x, g.const_i64("axis", [1])], ["predicted_depth"]))
    return g


def make(out_dir, seed):
    import onnxruntime as ort
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(seed + 2000)
    g = build_model(rng)
    graph = helper.make_graph(
        g.nodes, "tiny_depth_anything",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, "height", "width"])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT, [1, "height", "width"])],
        g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)],
                              producer_name="lesv make-tiny-depth-tower")
    model.ir_version = 9
    onnx.checker.check_model(model)
    path = os.path.join(out_dir, "depth.onnx")
    onnx.save(model, path)

    # The reference: a 40 x 30 image, scaled by 56/40 (nearer 1 than 56/30) to 56 x 42.
    height, width = 30, 40
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.stack([127 + 120 * np.sin(xs / (4 + 2 * c) + ys / (3 + c) + c) for c in range(3)], -1)
    image = np.clip(image + rng.normal(0, 10, image.shape), 0, 255).astype(np.uint8)
    work_w, work_h = lesv_size(width, height, INPUT_SIZE, PATCH)
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    pixels = lesv_pixels(image, work_w, work_h, MEAN, STD)
    out = session.run(["predicted_depth"], {"pixel_values": pixels})[0][0]
    spec = {
        "input_size": INPUT_SIZE,
        "resolution_step": PATCH,
        "mean": MEAN,
        "std": STD,
        "input": "pixel_values",
        "output": "predicted_depth",
        "output_kind": "disparity",
    }
    with open(os.path.join(out_dir, "depth_tower.json"), "w") as f:
        json.dump(spec, f, indent=2)
    with open(os.path.join(out_dir, "reference.json"), "w") as f:
        json.dump({"onnxruntime": ort.__version__, "width": width, "height": height,
                   "image_rgb": image.reshape(-1).tolist(), "shape": list(out.shape),
                   "disparity": out.reshape(-1).tolist()}, f)
    print(f"wrote {out_dir}: onnx {os.path.getsize(path) // 1024} KiB, output {out.shape}, "
          f"range {out.min():.3f} to {out.max():.3f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default=".tools/models/tiny-depth")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    make(args.out_dir, args.seed)
