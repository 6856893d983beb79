#!/usr/bin/env python3
"""Exports a Depth Anything (V2) checkpoint into a LESV depth tower directory.

    python deploy/models/export_depth_anything.py depth-anything/Depth-Anything-V2-Large-hf models/depth-anything-v2-l
    lesv fuse SCENE --depth-model models/depth-anything-v2-l ...

Writes OUT_DIR/depth.onnx (input `pixel_values` float32 (1, 3, H, W), H and W any
multiples of the patch size; output `predicted_depth` float32 (1, H, W)), depth_tower.json
(the processor's size, multiple, mean and std, and whether the output is relative inverse
depth or metric depth) and reference.json (a probe image and the PyTorch model's output on
it, prepared as LESV prepares images: the Rust tests compare against it).

LESV resizes bilinearly where the Hugging Face processor resizes bicubically; the size
rule (`keep_aspect_ratio`, `ensure_multiple_of`) is the processor's. The script checks:
  1. onnxruntime equals PyTorch at two input sizes (the H and W axes stay dynamic);
  2. LESV's preparation (replayed here in numpy) gives the processor's size, and an output
     close to the processor's own path (correlation printed; a prior cares about shape).
It stops with an error rather than write a tower that disagrees with the checkpoint.

Needs (with internet, or the checkpoint in the HF cache or a local directory):
    pip install torch transformers onnx onnxscript onnxruntime numpy pillow
Checked with transformers 5.23.0, torch 2.15.0, onnxruntime 1.31.1.
"""
import argparse
import json
import os
import sys

import numpy as np


def lesv_size(width, height, size, multiple):
    """The Rust `DepthTower::working_size`: the scale nearer 1, sides to the multiple."""
    to_w, to_h = size / width, size / height
    scale = to_w if abs(1 - to_w) < abs(1 - to_h) else to_h
    return (max(1, round(width * scale / multiple)) * multiple,
            max(1, round(height * scale / multiple)) * multiple)


def lesv_pixels(image, width, height, mean, std):
    """The Rust `onnx::planar_rgb`: bilinear, half-pixel centres, then (x - mean) / std."""
    h, w, _ = image.shape
    src = image.astype(np.float32) / 255.0
    fy = np.clip((np.arange(height) + 0.5) * h / height - 0.5, 0, h - 1)
    fx = np.clip((np.arange(width) + 0.5) * w / width - 0.5, 0, w - 1)
    y0, x0 = np.floor(fy).astype(int), np.floor(fx).astype(int)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    ty, tx = (fy - y0)[:, None, None], (fx - x0)[None, :, None]
    top = src[y0][:, x0] * (1 - tx) + src[y0][:, x1] * tx
    bottom = src[y1][:, x0] * (1 - tx) + src[y1][:, x1] * tx
    out = (top * (1 - ty) + bottom * ty - np.array(mean, np.float32)) / np.array(std, np.float32)
    return out.transpose(2, 0, 1)[None].astype(np.float32)


def probe_image(width, height, seed=0):
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width]
    image = np.stack([127 + 110 * np.sin(xs / (9 + 4 * c) + ys / (7 + 3 * c) + c) for c in range(3)], -1)
    return np.clip(image + rng.normal(0, 8, image.shape), 0, 255).astype(np.uint8)


def dynamic_head_forward(self, hidden_states, patch_height, patch_width):
    """transformers' DepthAnythingDepthEstimationHead.forward (5.23) without `int()` around
    the output size: `int()` of a traced size fixes the graph's output to the example's
    (found: a 42 x 70 input came out 98 x 70)."""
    import torch
    x = self.conv1(hidden_states[self.head_in_index])
    x = torch.nn.functional.interpolate(
        x, (patch_height * self.patch_size, patch_width * self.patch_size), mode="bilinear", align_corners=True)
    x = self.conv3(self.activation1(self.conv2(x)))
    return (self.activation2(x) * self.max_depth).squeeze(dim=1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a Hugging Face id or a local directory")
    parser.add_argument("out_dir")
    parser.add_argument("--opset", type=int, default=18)
    args = parser.parse_args()

    import torch
    import transformers
    from transformers import AutoImageProcessor, AutoModelForDepthEstimation
    transformers.logging.set_verbosity_error()
    processor = AutoImageProcessor.from_pretrained(args.checkpoint)
    model = AutoModelForDepthEstimation.from_pretrained(args.checkpoint).eval()
    size = processor.size
    size = int(size["height"] if isinstance(size, dict) else getattr(size, "height", size))
    multiple = int(getattr(processor, "ensure_multiple_of", 14) or 14)
    if not getattr(processor, "keep_aspect_ratio", True):
        sys.exit("export_depth_anything: the processor does not keep the aspect ratio; LESV's size rule assumes it does")
    kind = "depth" if getattr(model.config, "depth_estimation_type", "relative") == "metric" else "disparity"
    spec = {
        "input_size": int(size),
        "resolution_step": multiple,
        "mean": [float(v) for v in processor.image_mean],
        "std": [float(v) for v in processor.image_std],
        "input": "pixel_values",
        "output": "predicted_depth",
        "output_kind": kind,
    }

    class Tower(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, pixel_values):
            return self.model(pixel_values=pixel_values).predicted_depth

    tower = Tower(model).eval()
    os.makedirs(args.out_dir, exist_ok=True)
    onnx_path = os.path.join(args.out_dir, "depth.onnx")
    image = probe_image(96, 72)
    width, height = lesv_size(96, 72, size, multiple)
    pixels = lesv_pixels(image, width, height, spec["mean"], spec["std"])
    import types
    with torch.no_grad():
        original = tower(torch.from_numpy(pixels)).numpy()
        model.head.forward = types.MethodType(dynamic_head_forward, model.head)
        reference = tower(torch.from_numpy(pixels)).numpy()
    if not np.array_equal(original, reference):
        sys.exit("export_depth_anything: the patched head differs from transformers' own; "
                 "check dynamic_head_forward against this transformers version")
    with torch.no_grad():
        rows, cols = torch.export.Dim("rows", min=1, max=256), torch.export.Dim("cols", min=1, max=256)
        torch.onnx.export(tower, (torch.from_numpy(pixels),), onnx_path, input_names=["pixel_values"],
                          output_names=["predicted_depth"],
                          dynamic_shapes={"pixel_values": {2: multiple * rows, 3: multiple * cols}},
                          opset_version=args.opset, dynamo=True, verbose=False)

    import onnxruntime as ort
    session = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    for probe_w, probe_h in [(96, 72), (50, 90)]:
        w, h = lesv_size(probe_w, probe_h, size, multiple)
        x = lesv_pixels(probe_image(probe_w, probe_h, 1), w, h, spec["mean"], spec["std"])
        with torch.no_grad():
            want = tower(torch.from_numpy(x)).numpy()
        got = session.run(["predicted_depth"], {"pixel_values": x})[0]
        err = float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-6))
        print(f"onnxruntime vs torch at {w}x{h}: shape {list(got.shape)}, largest relative difference {err:.2e}")
        if got.shape != want.shape or err > 1e-3:
            sys.exit("export_depth_anything: the ONNX graph disagrees with PyTorch; nothing written beyond depth.onnx")

    from PIL import Image
    prepared = processor(images=Image.fromarray(image), return_tensors="pt")["pixel_values"]
    if tuple(prepared.shape[-2:]) != (height, width):
        sys.exit(f"export_depth_anything: the processor resizes 96x72 to {tuple(prepared.shape[-2:])[::-1]}, "
                 f"LESV to {width}x{height}")
    with torch.no_grad():
        theirs = tower(prepared).numpy().reshape(-1)
    corr = float(np.corrcoef(theirs, reference.reshape(-1))[0, 1])
    print(f"processor path vs LESV's preparation at {width}x{height}: correlation {corr:.4f}")

    with open(os.path.join(args.out_dir, "depth_tower.json"), "w") as f:
        json.dump(spec, f, indent=2)
    with open(os.path.join(args.out_dir, "reference.json"), "w") as f:
        json.dump({"width": 96, "height": 72, "image_rgb": image.reshape(-1).tolist(),
                   "shape": list(reference.shape[-2:]), "disparity": reference.reshape(-1).tolist()}, f)
    print(f"wrote {args.out_dir}: depth.onnx {os.path.getsize(onnx_path) // 1024} KiB, {kind}, "
          f"input size {size}, multiple {multiple}")


if __name__ == "__main__":
    main()
