#!/usr/bin/env python3
"""Exports a RADIO image tower with its SigLIP adaptor head into a LESV model directory.

    python deploy/models/export_radio.py c-radio_v3-g --adaptor siglip2-g models/c-radio-v3-g
    python deploy/models/export_radio.py radio_v2.5-g --adaptor siglip models/radio-v2.5-g
    python deploy/models/export_radio.py c-radio_v3-g --adaptor siglip2-g --no-scra models/plain

Writes OUT_DIR/image.onnx and OUT_DIR/image_tower.json:
  image.onnx   input  `pixel_values` float32 (batch, 3, H, W), RGB in [0, 1], H and W any
               multiples of the model's resolution step (RADIO normalises inside);
               output `features` float32 (batch, H/p * W/p, D): the backbone's spatial
               tokens through the adaptor's summary head (`head_mlp`), one per patch,
               row-major -- the language-aligned dense features RayFronts and RADSeg use.
  image_tower.json  embedding space id (that of the matching text tower, see README.md
               here), D, patch size, native input size, resolution step, names, and
               whether SCRA is in the graph.

SCRA (RADSeg's self-correlating recursive attention) replaces the attention of the last
ViT block at export time unless --no-scra: the block's attention output re-attends over
its values through its own per-head cosine self-similarity (scaled by --scra-scaling,
negative pairs masked). SCGA and the sliding windows run in LESV, not in the graph.

The script checks itself before writing image_tower.json: onnxruntime's output on a probe
image must match PyTorch's (cosine > 0.999 per token) at the native size and at a second,
non-square size (the graph must take any multiple of the step).

The export uses torch's dynamo exporter (torch.onnx.export(dynamo=True), opset 18: timm's
position-embedding resampling is antialiased bicubic, which opset 17 cannot express).
scripts/check-radio-export.py tests everything here but the hub model itself on a timm
VisionTransformer stand-in (tests/real_towers.rs runs it).

Needs (on a machine with internet, or with the checkpoint in the torch hub cache):
    pip install torch torchvision timm einops onnx onnxscript onnxruntime numpy
"""
import argparse
import json
import math
import os

import numpy as np

# Adaptor -> the text tower whose space its head maps into (deploy/models/README.md).
SPACES = {
    "siglip2-g": "siglip2-giant-opt-patch16-384",
    "siglip": "siglip-so400m-patch14-384",
}


class ScraAttention:
    """Builds the SCRA replacement for a timm ViT block's `attn` (RADSeg, eq. for SCRA)."""

    @staticmethod
    def make(orig, scaling):
        import torch
        import torch.nn.functional as F

        class Scra(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.num_heads = orig.num_heads
                self.qkv = orig.qkv
                self.q_norm = getattr(orig, "q_norm", torch.nn.Identity())
                self.k_norm = getattr(orig, "k_norm", torch.nn.Identity())
                self.proj = orig.proj
                self.scaling = scaling

            def forward(self, x, *args, **kwargs):
                b, n, c = x.shape
                h = self.num_heads
                qkv = self.qkv(x).reshape(b, n, 3, h, c // h).permute(2, 0, 3, 1, 4)
                q, k, v = qkv[0], qkv[1], qkv[2]
                q, k = self.q_norm(q), self.k_norm(k)
                attn = (q @ k.transpose(-2, -1)) * (c // h) ** -0.5
                out = attn.softmax(dim=-1) @ v
                out = self.proj(out.transpose(1, 2).reshape(b, n, c))
                # Self-correlation of the attention output, per head.
                tokens = F.normalize(out.reshape(b, n, h, c // h).transpose(1, 2), dim=-1)
                sim = (tokens @ tokens.transpose(-2, -1)) * self.scaling
                sim = sim.masked_fill(sim < 0, float("-inf"))
                out = sim.softmax(dim=-1) @ v
                return self.proj(out.transpose(1, 2).reshape(b, n, c))

        return Scra()


def make_tower(radio, adaptor, scra, scaling):
    """The graph LESV runs: `radio`'s backbone (its last block's attention replaced by SCRA
    when `scra`) with the `adaptor`'s summary head applied to every spatial token.
    `radio` is a RADIO model from torch hub, or anything with its interface: `adaptors`
    (name -> module with `head_mlp`), `model.blocks` (timm ViT blocks), and a forward that
    takes RGB in [0, 1] and returns `.features` (B, N, C) without prefix tokens."""
    import torch

    head = radio.adaptors[adaptor].head_mlp
    radio.adaptors = None  # the backbone alone; the head is applied to every token below
    if scra:
        last = radio.model.blocks[-1]
        last.attn = ScraAttention.make(last.attn, scaling)

    class Tower(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model, self.head = radio, head

        def forward(self, pixel_values):
            spatial = self.model(pixel_values).features  # (B, N, C), [0,1] input normalised inside
            return self.head(spatial)

    return Tower().eval()


def load(version, adaptor):
    import torch

    model = torch.hub.load("NVlabs/RADIO", "radio_model", version=version, progress=True,
                           skip_validation=True, adaptor_names=[adaptor])
    return model.eval()


def export(tower, radio, out_dir, *, embedding_space, scra, input_size=None, max_batch=4, opset=18,
           describe=""):
    """Writes OUT_DIR/image.onnx and image_tower.json for `tower` (from make_tower), after
    checking onnxruntime against PyTorch at the native size and a second, non-square one."""
    import torch
    import onnxruntime as ort

    os.makedirs(out_dir, exist_ok=True)
    patch = int(radio.patch_size)
    step = int(getattr(radio, "min_resolution_step", patch))
    if input_size:
        native = list(input_size)
    else:
        preferred = radio.preferred_resolution
        native = [int(preferred[0]), int(preferred[1])]
    native = [max(step, s // step * step) for s in native]

    path = os.path.join(out_dir, "image.onnx")
    probe = torch.rand(1, 3, native[0], native[1], generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.onnx.export(tower, (probe,), path, input_names=["pixel_values"],
                          output_names=["features"], opset_version=opset, dynamo=True, verbose=False,
                          dynamic_shapes={"pixel_values": {0: torch.export.Dim.AUTO,
                                                           2: torch.export.Dim.AUTO,
                                                           3: torch.export.Dim.AUTO}})
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    dim = None
    # Native size, then a non-square one: the graph must accept any multiple of the step.
    for h, w in [native, [max(step, native[0] - 2 * step), native[1] + 4 * step]]:
        x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(h * 7919 + w))
        with torch.no_grad():
            want = tower(x).numpy()[0]
        got = session.run(["features"], {"pixel_values": x.numpy()})[0][0]
        if got.shape != want.shape or got.shape[0] != (h // patch) * (w // patch):
            raise SystemExit(f"{h}x{w}: onnx {got.shape} vs torch {want.shape}; "
                             f"expected {(h // patch) * (w // patch)} tokens")
        cos = (got * want).sum(-1) / (np.linalg.norm(got, axis=-1) * np.linalg.norm(want, axis=-1))
        if cos.min() < 0.999:
            raise SystemExit(f"{h}x{w}: onnxruntime disagrees with PyTorch (min token cosine {cos.min():.4f})")
        dim = got.shape[1]
        print(f"{h}x{w}: {got.shape[0]} tokens of {dim}, min cosine to PyTorch {cos.min():.5f}")

    spec = {
        "embedding_space": embedding_space,
        "embedding_dim": int(dim),
        "patch_size": patch,
        "input_size": native,
        "resolution_step": step,
        "normalize_in_graph": True,
        "input": "pixel_values",
        "output": "features",
        "output_layout": "tokens",
        "prefix_tokens": 0,
        "language_aligned": True,
        "scra": bool(scra),
        "max_batch": max_batch,
    }
    with open(os.path.join(out_dir, "image_tower.json"), "w") as f:
        json.dump(spec, f, indent=2)
    print(f"wrote {out_dir}: {describe}D={dim}, patch {patch}, "
          f"native {native[0]}x{native[1]}, step {step}, SCRA {'on' if spec['scra'] else 'off'}")
    if math.prod(native) > 1024 * 1024:
        print("note: a native size above 1024x1024 makes every crop slow on CPU")
    return spec


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("version", help="RADIO version, e.g. c-radio_v3-g or radio_v2.5-g")
    parser.add_argument("out_dir")
    parser.add_argument("--adaptor", required=True, choices=sorted(SPACES),
                        help="language adaptor whose summary head makes the features")
    parser.add_argument("--embedding-space", help="id in image_tower.json (default: the "
                        "adaptor's text tower, e.g. siglip2-giant-opt-patch16-384)")
    parser.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"),
                        help="native input (default: the model's preferred resolution)")
    parser.add_argument("--no-scra", action="store_true", help="keep the last block's attention")
    parser.add_argument("--scra-scaling", type=float, default=10.0)
    parser.add_argument("--max-batch", type=int, default=4)
    parser.add_argument("--opset", type=int, default=18)
    args = parser.parse_args()

    radio = load(args.version, args.adaptor)
    tower = make_tower(radio, args.adaptor, not args.no_scra, args.scra_scaling)
    export(tower, radio, args.out_dir, embedding_space=args.embedding_space or SPACES[args.adaptor],
           scra=not args.no_scra, input_size=args.input_size, max_batch=args.max_batch,
           opset=args.opset, describe=f"{args.version} + {args.adaptor}, ")


if __name__ == "__main__":
    main()
