#!/usr/bin/env python3
"""Builds a tiny, random, RADIO-shaped image tower for tests and the demo.

Writes into OUT_DIR (default .tools/models/tiny-image):
  image.onnx         patchify (8x8 conv, width 32), one pre-LN transformer block (4 heads,
                     GELU MLP) whose attention is the SCRA variant (self-correlating
                     recursive attention, as export_radio.py patches into RADIO's last
                     block), a final LayerNorm, and a summary-style MLP head applied to
                     every spatial token. Input `pixel_values` float32 (batch, 3, H, W),
                     RGB in [0, 1], H and W any multiples of 8 (normalisation is inside the
                     graph, as in RADIO); output `features` float32 (batch, H/8 * W/8, 64).
                     No position embedding, so every resolution is native.
  image_tower.json   the tower description the Rust `features` module reads; its
                     embedding space is the tiny text tower's (same seed), so volumes fused
                     from these features answer that tower's text queries.
  reference.json     an input image, the graph's output on it computed here with Python
                     onnxruntime (the Rust parity test compares against it), and the SCGA
                     of those tokens computed with numpy (the Rust SCGA test's reference).

Deterministic in --seed. Needs numpy, onnx, onnxruntime (scripts/setup-tools).
"""
import argparse
import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper

from tinyonnx import Graph

PATCH = 8
NATIVE = 64
WIDTH = 32
HEADS = 4
MLP = 64
HEAD_HIDDEN = 64
EMBED_DIM = 64  # the tiny text tower's width
SCRA_SCALING = 10.0
SCGA_SCALING = 10.0
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def attention_heads(g, x):
    """(B, N, WIDTH) -> (B, HEADS, N, WIDTH/HEADS)."""
    split = g.const_i64("split_shape", [0, 0, HEADS, WIDTH // HEADS])
    return g.op("Transpose", [g.op("Reshape", [x, split])], perm=[0, 2, 1, 3])


def merge_heads(g, x):
    merge = g.const_i64("merge_shape", [0, 0, WIDTH])
    return g.op("Reshape", [g.op("Transpose", [x], perm=[0, 2, 1, 3]), merge])


def build_model(rng, scra):
    g = Graph(rng)
    mean = g.weight("mean", (1, 3, 1, 1), value=np.array(MEAN).reshape(1, 3, 1, 1))
    std = g.weight("std", (1, 3, 1, 1), value=np.array(STD).reshape(1, 3, 1, 1))
    x = g.op("Div", [g.op("Sub", ["pixel_values", mean]), std])
    conv_w = g.weight("patch_w", (WIDTH, 3, PATCH, PATCH), 1.0 / np.sqrt(3 * PATCH * PATCH))
    conv_b = g.weight("patch_b", (WIDTH,), 0.02)
    x = g.op("Conv", [x, conv_w, conv_b], kernel_shape=[PATCH, PATCH], strides=[PATCH, PATCH])
    x = g.op("Reshape", [x, g.const_i64("flat_shape", [0, WIDTH, -1])])
    x = g.op("Transpose", [x], perm=[0, 2, 1])  # (B, N, WIDTH)

    head_dim = WIDTH // HEADS
    scale = g.weight("scale", (), value=1.0 / np.sqrt(head_dim))
    h = g.layer_norm(x, WIDTH)
    q, k, v = (attention_heads(g, g.linear(h, WIDTH, WIDTH, 0.35)) for _ in range(3))
    scores = g.op("Mul", [g.op("MatMul", [q, g.op("Transpose", [k], perm=[0, 1, 3, 2])]), scale])
    attn = merge_heads(g, g.op("MatMul", [g.op("Softmax", [scores], axis=-1), v]))
    proj_w = g.weight("proj_w", (WIDTH, WIDTH), 0.3)
    proj_b = g.weight("proj_b", (WIDTH,), 0.02)
    attn = g.op("Add", [g.op("MatMul", [attn, proj_w]), proj_b])
    if scra:
        # RADSeg's SCRA: the attention output's own per-head cosine self-similarity
        # (scaled, negative pairs masked) re-attends over v, through the same projection.
        tokens = g.op("LpNormalization", [attention_heads(g, attn)], axis=-1, p=2)
        sim = g.op("Mul", [g.op("MatMul", [tokens, g.op("Transpose", [tokens], perm=[0, 1, 3, 2])]),
                           g.weight("scra_scaling", (), value=SCRA_SCALING)])
        zero = g.weight("zero", (), value=0.0)
        minus_inf = g.weight("minus_inf", (), value=-np.inf)
        sim = g.op("Where", [g.op("Less", [sim, zero]), minus_inf, sim])
        attn = merge_heads(g, g.op("MatMul", [g.op("Softmax", [sim], axis=-1), v]))
        attn = g.op("Add", [g.op("MatMul", [attn, proj_w]), proj_b])
    x = g.op("Add", [x, attn])
    h = g.layer_norm(x, WIDTH)
    h = g.op("Gelu", [g.linear(h, WIDTH, MLP, 0.25)])
    x = g.op("Add", [x, g.linear(h, MLP, WIDTH, 0.2)])
    x = g.layer_norm(x, WIDTH)
    # The language head, applied to every spatial token (RayFronts/RADSeg use RADIO's
    # summary adaptor MLP this way).
    h = g.op("Gelu", [g.linear(x, WIDTH, HEAD_HIDDEN, 1.0 / np.sqrt(WIDTH))])
    out = g.linear(h, HEAD_HIDDEN, EMBED_DIM, 1.0 / np.sqrt(HEAD_HIDDEN))
    g.nodes.append(helper.make_node("Identity", [out], ["features"]))
    return g


def scga(tokens, scaling):
    """RADSeg's self-correlating global aggregation over (N, D) tokens."""
    unit = tokens / np.linalg.norm(tokens, axis=-1, keepdims=True)
    sim = unit @ unit.T
    sim = (sim - sim.mean()) * scaling
    sim = np.where(sim < 0, -np.inf, sim)
    sim = np.exp(sim - sim.max(axis=-1, keepdims=True))
    sim = sim / sim.sum(axis=-1, keepdims=True)
    return sim @ tokens


def make(out_dir, seed, scra):
    import onnxruntime as ort
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(seed + 1000)
    g = build_model(rng, scra)
    graph = helper.make_graph(
        g.nodes, "tiny_radio",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", 3, "height", "width"])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", "tokens", EMBED_DIM])],
        g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)],
                              producer_name="lesv make-tiny-image-tower")
    model.ir_version = 9
    onnx.checker.check_model(model)
    path = os.path.join(out_dir, "image.onnx")
    onnx.save(model, path)

    # The reference: a smooth random image 48 x 64 (not a multiple of the native size).
    height, width = 48, 64
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.stack([127 + 120 * np.sin(xs / (7 + 3 * c) + ys / (5 + 2 * c) + c) for c in range(3)], -1)
    image = np.clip(image + rng.normal(0, 10, image.shape), 0, 255).astype(np.uint8)
    pixels = (image.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    tokens = session.run(["features"], {"pixel_values": pixels})[0][0]
    aggregated = scga(tokens.astype(np.float64), SCGA_SCALING)

    tower = {
        "embedding_space": f"lesv-tiny-siglip-seed{seed}",
        "embedding_dim": EMBED_DIM,
        "patch_size": PATCH,
        "input_size": [NATIVE, NATIVE],
        "resolution_step": PATCH,
        "normalize_in_graph": True,
        "input": "pixel_values",
        "output": "features",
        "output_layout": "tokens",
        "prefix_tokens": 0,
        "language_aligned": True,
        "scra": scra,
        "max_batch": 8,
    }
    with open(os.path.join(out_dir, "image_tower.json"), "w") as f:
        json.dump(tower, f, indent=2)
    with open(os.path.join(out_dir, "reference.json"), "w") as f:
        json.dump({"onnxruntime": ort.__version__, "height": height, "width": width,
                   "image_rgb": image.reshape(-1).tolist(),
                   "tokens_shape": list(tokens.shape), "tokens": tokens.reshape(-1).tolist(),
                   "scga_scaling": SCGA_SCALING,
                   "scga": aggregated.reshape(-1).tolist()}, f)
    unit = tokens / np.linalg.norm(tokens, axis=-1, keepdims=True)
    cos = unit @ unit.T
    print(f"wrote {out_dir}: onnx {os.path.getsize(path) // 1024} KiB, scra {scra}, "
          f"token cosine mean {cos.mean():.3f} min {cos.min():.3f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default=".tools/models/tiny-image")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-scra", action="store_true", help="plain attention in the block")
    args = parser.parse_args()
    make(args.out_dir, args.seed, not args.no_scra)
