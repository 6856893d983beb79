#!/usr/bin/env python3
"""Exports the text tower of a SigLIP / SigLIP2 checkpoint into a LESV model directory.

    python deploy/models/export_siglip_text.py google/siglip2-giant-opt-patch16-384 models/siglip2-g
    python deploy/models/export_siglip_text.py google/siglip-so400m-patch14-384 models/siglip-so400m

Writes OUT_DIR/text.onnx (input `input_ids` int64 (batch, 64), output `pooler_output`
float32 (batch, D): HF's last-token pooling through the text head), tokenizer.json and
text_tower.json, then checks itself: the ids our rules produce (canonicalise, tokenize,
pad) must equal the HF tokenizer's, and onnxruntime's embeddings must match PyTorch's.
It stops with an error rather than write a tower that disagrees with the checkpoint.

Needs (on a machine with internet, or with the checkpoint in the HF cache):
    pip install torch transformers sentencepiece protobuf onnx onnxruntime numpy
"""
import argparse
import json
import os
import string

import numpy as np

PROBES = ["a photo of a red car.", "Coffee mug", "  bear   NOSE!  ", "the trash bin, by the door",
          "a very long description " * 12]


def canonicalize(text, lowercase, strip_punctuation):
    # Same rules as server/src/text/spec.rs `canonicalize`.
    if lowercase:
        text = text.lower()
    if strip_punctuation:
        text = "".join(ch for ch in text if ch not in string.punctuation)
    return " ".join(text.split())


def our_ids(backend, text, spec):
    # Same steps as server/src/text/mod.rs: the tokenizer truncates (keeping its special
    # tokens) to max_length, less one when we append end-of-sequence; then we pad.
    backend.enable_truncation(spec["max_length"] - int(spec["append_eos"]))
    ids = backend.encode(canonicalize(text, spec["lowercase"], spec["strip_punctuation"]),
                         add_special_tokens=True).ids
    if spec["append_eos"]:
        ids = ids + [spec["eos_id"]]
    return ids + [spec["pad_id"]] * (spec["max_length"] - len(ids))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="HF id or local path, e.g. google/siglip2-giant-opt-patch16-384")
    parser.add_argument("out_dir")
    parser.add_argument("--embedding-space", help="id recorded in text_tower.json "
                        "(default: the checkpoint's name, e.g. siglip2-giant-opt-patch16-384)")
    parser.add_argument("--max-length", type=int, default=64)
    parser.add_argument("--opset", type=int, default=17)
    args = parser.parse_args()

    import torch
    from transformers import AutoModel, AutoTokenizer

    os.makedirs(args.out_dir, exist_ok=True)
    model = AutoModel.from_pretrained(args.checkpoint, torch_dtype=torch.float32).eval()
    tokenizer = AutoTokenizer.from_pretrained(args.checkpoint, use_fast=True)
    if not getattr(tokenizer, "is_fast", False):
        raise SystemExit("no fast tokenizer for this checkpoint: upgrade transformers/tokenizers")
    backend = tokenizer.backend_tokenizer
    backend.no_padding()
    backend.no_truncation()
    backend.save(os.path.join(args.out_dir, "tokenizer.json"))

    siglip2 = "siglip2" in args.checkpoint.lower() or "gemma" in type(tokenizer).__name__.lower()
    spec = {
        "embedding_space": args.embedding_space or os.path.basename(args.checkpoint.rstrip("/")),
        "embedding_dim": int(model.config.text_config.projection_size
                             if getattr(model.config.text_config, "projection_size", None)
                             else model.config.text_config.hidden_size),
        "max_length": args.max_length,
        "pad_id": int(tokenizer.pad_token_id),
        "eos_id": int(tokenizer.eos_token_id) if tokenizer.eos_token_id is not None else None,
        "append_eos": False,  # the tokenizer's post-processor adds what the model was trained with
        # SigLIP2 was trained on lower-cased text without punctuation; SigLIP's own
        # tokenizer strips punctuation.
        "lowercase": bool(siglip2),
        "strip_punctuation": True,
        "input_ids": "input_ids",
        "attention_mask": None,
        "output": "pooler_output",
        "pooling": "none",
        "normalize": True,
        "logit_scale": float(model.logit_scale.exp().item()),
        "logit_bias": float(model.logit_bias.item()) if getattr(model, "logit_bias", None) is not None else None,
        "templates": [],
        "batch_size": 32,
    }

    # Our tokenisation rules must reproduce the HF processor's ids (with its own
    # canonicalisation applied first, as its docs ask).
    for text in PROBES:
        want = tokenizer(canonicalize(text, spec["lowercase"], spec["strip_punctuation"]),
                         padding="max_length", max_length=args.max_length, truncation=True)["input_ids"]
        got = our_ids(backend, text, spec)
        if got != want:
            raise SystemExit(f"token ids differ for {text!r}:\n ours {got}\n HF   {want}\n"
                             "adjust append_eos / pad_id / canonicalisation in this script")

    class TextTower(torch.nn.Module):
        def __init__(self, text_model):
            super().__init__()
            self.text_model = text_model

        def forward(self, input_ids):
            return self.text_model(input_ids=input_ids).pooler_output

    tower = TextTower(model.text_model).eval()
    ids = torch.tensor([our_ids(backend, t, spec) for t in PROBES], dtype=torch.int64)
    onnx_path = os.path.join(args.out_dir, "text.onnx")
    with torch.no_grad():
        reference = tower(ids).numpy()
        torch.onnx.export(tower, (ids,), onnx_path, input_names=["input_ids"],
                          output_names=["pooler_output"],
                          dynamic_axes={"input_ids": {0: "batch"}, "pooler_output": {0: "batch"}},
                          opset_version=args.opset)
    spec["embedding_dim"] = int(reference.shape[1])

    import onnxruntime as ort
    session = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    got = session.run(["pooler_output"], {"input_ids": ids.numpy()})[0]
    unit = lambda x: x / np.linalg.norm(x, axis=1, keepdims=True)
    err = float(np.abs(unit(got) - unit(reference)).max())
    if err > 1e-3:
        raise SystemExit(f"onnxruntime and PyTorch disagree by {err} on unit embeddings")

    with open(os.path.join(args.out_dir, "text_tower.json"), "w") as f:
        json.dump(spec, f, indent=2)
    print(f"wrote {args.out_dir}: D={spec['embedding_dim']}, space {spec['embedding_space']}, "
          f"onnx/pytorch max unit-embedding difference {err:.2e}")


if __name__ == "__main__":
    main()
