#!/usr/bin/env python3
"""Checks deploy/models/export_radio.py on a timm VisionTransformer standing in for RADIO.

    python scripts/check-radio-export.py OUT_DIR [--lesv PATH] [--onnxruntime LIB]

RADIO's model code comes from its own repository (torch hub), never from a package
registry, so the real model cannot be built here. What can be checked with real parts:
the export's SCRA patch on a real timm ViT block, the adaptor head applied to every
spatial token, the ONNX export at two input sizes (the script's own check), and that
LESV loads the written image_tower.json and extracts features with it (`lesv extract`).

What a stand-in cannot cover, and so is not checked: RADIO's CPE patch generator and
input conditioner, its adaptor MLP's exact architecture and weights, and the hub's
`radio_model` entry point itself (its output type and `preferred_resolution`).

Needs: torch, timm, onnx, onnxruntime, numpy (scripts/setup-tools --hf).
"""
import argparse
import copy
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from types import SimpleNamespace

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def export_module():
    spec = importlib.util.spec_from_file_location(
        "export_radio", os.path.join(REPO, "deploy", "models", "export_radio.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def standin_radio(seed):
    """A RADIO-shaped model: a timm ViT (class token, dynamic image size) behind RADIO's
    interface: RGB in [0, 1] normalised inside, `.features` without prefix tokens,
    `adaptors[name].head_mlp`, `patch_size`, `min_resolution_step`, `preferred_resolution`."""
    import torch
    from timm.models.vision_transformer import VisionTransformer

    torch.manual_seed(seed)
    vit = VisionTransformer(img_size=64, patch_size=16, embed_dim=64, depth=2, num_heads=4,
                            num_classes=0, dynamic_img_size=True, global_pool="")

    class Adaptor(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.head_mlp = torch.nn.Sequential(torch.nn.Linear(64, 96), torch.nn.GELU(),
                                                torch.nn.Linear(96, 32))

    class StandinRadio(torch.nn.Module):
        patch_size = 16
        min_resolution_step = 16
        preferred_resolution = (64, 80)

        def __init__(self):
            super().__init__()
            self.model = vit
            self.adaptors = torch.nn.ModuleDict({"siglip": Adaptor()})
            self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
            self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

        def forward(self, x):
            tokens = self.model.forward_features((x - self.mean) / self.std)
            prefix = self.model.num_prefix_tokens
            return SimpleNamespace(summary=tokens[:, 0], features=tokens[:, prefix:])

    radio = StandinRadio().eval()
    # Default init leaves attention nearly uniform; wider weights make SCRA's effect visible.
    generator = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        for p in radio.parameters():
            if p.dim() >= 2:
                p.copy_(torch.randn(p.shape, generator=generator) / (p.shape[-1] ** 0.5))
    return radio


def scra_reference(attn, x, scaling):
    """SCRA from its definition, in numpy, from the block's own weights: attention, then
    the output's per-head cosine self-similarity (x scaling, negative pairs masked) re-
    attending over the values, through the block's projection."""
    w_qkv, b_qkv = attn.qkv.weight.detach().numpy(), attn.qkv.bias.detach().numpy()
    w_o, b_o = attn.proj.weight.detach().numpy(), attn.proj.bias.detach().numpy()
    h = attn.num_heads
    n, c = x.shape
    d = c // h
    qkv = (x @ w_qkv.T + b_qkv).reshape(n, 3, h, d)
    q, k, v = (qkv[:, i].transpose(1, 0, 2) for i in range(3))  # (h, n, d)

    def softmax(a):
        a = a - a.max(-1, keepdims=True)
        e = np.exp(a)
        return e / e.sum(-1, keepdims=True)

    out = softmax(q @ k.transpose(0, 2, 1) / np.sqrt(d)) @ v
    out = out.transpose(1, 0, 2).reshape(n, c) @ w_o.T + b_o
    t = out.reshape(n, h, d).transpose(1, 0, 2)
    t = t / np.linalg.norm(t, axis=-1, keepdims=True)
    sim = (t @ t.transpose(0, 2, 1)) * scaling
    sim = np.where(sim < 0, -np.inf, sim)
    out = softmax(sim) @ v
    return out.transpose(1, 0, 2).reshape(n, c) @ w_o.T + b_o


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--lesv", help="lesv binary for the extraction check (default: skip it)")
    parser.add_argument("--onnxruntime", help="libonnxruntime.so for lesv")
    args = parser.parse_args()

    import torch
    import warnings
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    export_radio = export_module()
    scaling = 10.0

    # 1. SCRA: the patched block equals the definition, and differs from plain attention.
    radio = standin_radio(0)
    plain_attn = copy.deepcopy(radio.model.blocks[-1].attn)
    tower = export_radio.make_tower(radio, "siglip", True, scaling)
    patched = radio.model.blocks[-1].attn
    assert patched.qkv is plain_attn.qkv or torch.equal(patched.qkv.weight, plain_attn.qkv.weight)
    x = torch.randn(1, 21, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got = patched(x)[0].numpy()
        plain = plain_attn(x)[0].numpy()
    want = scra_reference(plain_attn, x[0].numpy(), scaling)
    err = float(np.abs(got - want).max())
    assert err < 1e-4, f"SCRA differs from its definition by {err}"
    change = float(np.abs(got - plain).max() / np.abs(plain).max())
    assert change > 0.05, f"SCRA changed nothing ({change})"
    print(f"scra: equals its definition (max difference {err:.1e})")

    # 2. The head on every spatial token of the (unpatched) backbone.
    radio = standin_radio(0)
    backbone = copy.deepcopy(radio)
    head = copy.deepcopy(radio.adaptors["siglip"].head_mlp)
    plain_tower = export_radio.make_tower(radio, "siglip", False, scaling)
    image = torch.rand(2, 3, 64, 80, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        got = plain_tower(image).numpy()
        tokens = backbone.model.forward_features((image - backbone.mean) / backbone.std)[:, 1:]
        want = head(tokens).numpy()
    assert got.shape == (2, (64 // 16) * (80 // 16), 32), got.shape
    err = float(np.abs(got - want).max())
    assert err < 1e-5, f"the tower is not the head on every spatial token ({err})"
    print(f"head: applied to each of {got.shape[1]} spatial tokens (max difference {err:.1e})")

    # 3. The export itself, SCRA on: ONNX at two sizes checked by the script.
    spec = export_radio.export(tower, tower.model, args.out_dir,
                               embedding_space="lesv-standin-siglip", scra=True, max_batch=2,
                               describe="timm ViT stand-in, ")
    assert spec["scra"] and spec["embedding_dim"] == 32 and spec["patch_size"] == 16

    # 4. LESV loads the description and extracts features with the graph.
    if args.lesv:
        with tempfile.TemporaryDirectory() as tmp:
            scene = os.path.join(tmp, "scene")
            env = {**os.environ, "RUST_LOG": "warn"}
            subprocess.run([args.lesv, "demo-scene", "--out", scene, "--no-features", "--frames", "2",
                            "--width", "96", "--height", "72"], check=True, capture_output=True, env=env)
            cmd = [args.lesv, "extract", scene, "--image-model", args.out_dir, "--json"]
            if args.onnxruntime:
                cmd += ["--onnxruntime", args.onnxruntime]
            run = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if run.returncode != 0:
                raise SystemExit(f"lesv extract with the exported tower failed:\n{run.stderr}")
            report = json.loads(run.stdout)
            if report["extracted"] != 2 or not report["scra"]:
                raise SystemExit(f"lesv extract did not extract both frames with SCRA: {report}")
            print(f"lesv extract: {report['extracted']} frames, maps {report['map_size']}, "
                  f"space {report['embedding_space']}")


if __name__ == "__main__":
    sys.exit(main())
