#!/usr/bin/env python3
"""Exports the text tower of a SigLIP / SigLIP2 checkpoint into a LESV model directory.

    python deploy/models/export_siglip_text.py google/siglip2-giant-opt-patch16-384 models/siglip2-g
    python deploy/models/export_siglip_text.py google/siglip-so400m-patch14-384 models/siglip-so400m

Writes OUT_DIR/text.onnx (inputs `input_ids` int64 (batch, 64) and, when the checkpoint's
tokenizer produces one, `attention_mask`; output `pooler_output` float32 (batch, D): HF's
last-token pooling through the text head), tokenizer.json (converted from SentencePiece
when the checkpoint ships only `spiece.model`, as SigLIP v1 does), text_tower.json
(everything that decides the ids: canonicalisation, special tokens, padding and
truncation sides) and hf_reference.json (probe texts with Hugging Face's embeddings).

Then it checks itself along independent paths, each with a fresh tokenizer (a tokenizer
keeps padding/truncation state between calls, which once hid a padding-side bug):
  1. a SentencePiece conversion gives the slow tokenizer's ids on every probe;
  2. LESV's id rules, replayed here on the written tokenizer.json, give the ids of the
     checkpoint's tokenizer called as the model card says (padding="max_length");
  3. onnxruntime on those ids matches PyTorch;
  4. the final word: the Rust encoder (`lesv encode --text-model OUT_DIR`) against
     `get_text_features` on the processor's ids, cosine >= 0.9999 for every probe
     (long, punctuated, mixed-case and space-padded texts among them).
It stops with an error rather than write a tower that disagrees with the checkpoint.

Needs (with internet, or the checkpoint in the HF cache or a local directory):
    pip install torch transformers sentencepiece protobuf onnx onnxscript onnxruntime numpy
and a built `lesv` (cargo build --release; --lesv PATH to name another).
Checked with transformers 5.23.0, torch 2.15.0, tokenizers 0.23.3, onnxruntime 1.31.1.
"""
import argparse
import glob
import json
import os
import re
import shutil
import string
import subprocess
import sys
import tempfile

import numpy as np

PROBES = [
    "a photo of a red car.", "Coffee mug", "  bear   NOSE!  ", "the trash bin, by the door",
    "Mixed CASE, with (punctuation) & numbers 42!", "tabs\tand  double  spaces",
    "a very long description " * 12, "what's this? it's a chair.",
]
MIN_COSINE = 0.9999


def canonicalize(text, spec):
    """Same rules as crates/models/src/text/spec.rs `canonicalize`."""
    if spec["strip_punctuation"]:
        text = "".join(ch for ch in text if ch not in string.punctuation)
    if spec["lowercase"]:
        text = text.lower()
    if spec["collapse_whitespace"]:
        text = " ".join(text.split())
    return text


def fresh_tokenizer(checkpoint):
    from transformers import AutoTokenizer
    return AutoTokenizer.from_pretrained(checkpoint)


def convert_sentencepiece(slow):
    """A `tokenizers` Tokenizer equal to a SentencePiece-backed slow tokenizer (SigLIP v1's
    SiglipTokenizer has no fast version): transformers' SentencePiece converter for the
    model, normaliser and pre-tokeniser, and the slow tokenizer's `X </s>` template."""
    from tokenizers import processors
    from transformers.convert_slow_tokenizer import SpmConverter

    class SiglipConverter(SpmConverter):
        def post_processor(self):
            eos = str(self.original_tokenizer.eos_token)
            eos_id = self.original_tokenizer.convert_tokens_to_ids(eos)
            return processors.TemplateProcessing(
                single=["$A", eos], pair=["$A", eos, "$B", eos], special_tokens=[(eos, eos_id)])

    return SiglipConverter(slow).converted()


def backend_tokenizer(checkpoint):
    """The checkpoint's tokenizer as a standalone `tokenizers` Tokenizer (a copy: nothing
    shared with any other tokenizer object), and whether it was converted."""
    from tokenizers import Tokenizer
    tok = fresh_tokenizer(checkpoint)
    if getattr(tok, "is_fast", False):
        backend, converted = Tokenizer.from_str(tok.backend_tokenizer.to_str()), False
    elif hasattr(tok, "sp_model") or hasattr(tok, "vocab_file"):
        backend, converted = convert_sentencepiece(tok), True
    else:
        raise SystemExit(f"{type(tok).__name__} is neither a fast tokenizer nor SentencePiece-backed; "
                         "LESV cannot read it")
    backend.no_padding()
    backend.no_truncation()
    return backend, converted


def our_row(tokenizer_json, text, spec):
    """LESV's ids and mask for `text` (crates/models/src/text/mod.rs `ids_of_canonical`), on a
    tokenizer read fresh from the written file."""
    from tokenizers import Tokenizer
    t = Tokenizer.from_file(tokenizer_json)
    length = spec["max_length"]
    t.no_padding()
    t.enable_truncation(length - int(spec["append_eos"]), direction=spec["truncation_side"])
    ids = t.encode(canonicalize(text, spec), add_special_tokens=spec["add_special_tokens"]).ids
    if spec["append_eos"]:
        ids = ids + [spec["eos_id"]]
    pads = [spec["pad_id"]] * (length - len(ids))
    if spec["padding_side"] == "left":
        return pads + ids, [0] * len(pads) + [1] * len(ids)
    return ids + pads, [1] * len(ids) + [0] * len(pads)


def hf_text(text, spec):
    """What the model card says to give the processor: SigLIP2 was trained on lower-cased
    text (its docs: lower-case your labels); SigLIP v1's tokenizer canonicalises itself."""
    return text.lower() if spec["lowercase"] and not spec["strip_punctuation"] else text


def hf_inputs(checkpoint, texts, spec):
    tok = fresh_tokenizer(checkpoint)
    return tok([hf_text(t, spec) for t in texts], padding="max_length", max_length=spec["max_length"],
               truncation=True, return_tensors="pt")


def text_features(model, inputs):
    import torch
    with torch.no_grad():
        out = model.get_text_features(**inputs)
    out = out if isinstance(out, torch.Tensor) else out.pooler_output
    return out.numpy()


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def find_lesv(given):
    if given:
        return given
    here = os.path.dirname(os.path.abspath(__file__))
    for candidate in [shutil.which("lesv"), os.path.join(here, "..", "..", "target", "release", "lesv")]:
        if candidate and os.path.isfile(candidate):
            return os.path.abspath(candidate)
    raise SystemExit("cannot find the lesv binary for the final check: build it (cargo build --release) "
                     "or pass --lesv PATH")


def find_onnxruntime(given):
    if given:
        return given
    import onnxruntime
    libs = sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so*")))
    if not libs:
        raise SystemExit("cannot find libonnxruntime.so in the onnxruntime package; pass --onnxruntime PATH")
    return libs[-1]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="HF id or local path, e.g. google/siglip2-giant-opt-patch16-384")
    parser.add_argument("out_dir")
    parser.add_argument("--embedding-space", help="id recorded in text_tower.json "
                        "(default: the checkpoint's name, e.g. siglip2-giant-opt-patch16-384)")
    parser.add_argument("--max-length", type=int, default=64)
    parser.add_argument("--opset", type=int, default=18)
    parser.add_argument("--lesv", help="the lesv binary for the final check (default: on PATH, "
                        "then target/release/lesv)")
    parser.add_argument("--onnxruntime", help="libonnxruntime.so for that check (default: the "
                        "onnxruntime package's own)")
    args = parser.parse_args()

    import warnings
    import torch
    import transformers
    from transformers import AutoModel
    transformers.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    # The tracer's notes on Python-side branches and the exporter's on index lowering are
    # about graphs in general; check 3 below tests this one.
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")

    os.makedirs(args.out_dir, exist_ok=True)
    model = AutoModel.from_pretrained(args.checkpoint, dtype=torch.float32).eval()
    model_type = model.config.model_type
    if model_type not in ("siglip", "siglip2"):
        raise SystemExit(f"{args.checkpoint} is a {model_type!r} model, not SigLIP or SigLIP2")

    # 1. The tokenizer, standalone; a SentencePiece conversion must equal the slow one.
    tok = fresh_tokenizer(args.checkpoint)
    backend, converted = backend_tokenizer(args.checkpoint)
    tokenizer_json = os.path.join(args.out_dir, "tokenizer.json")
    backend.save(tokenizer_json)
    slow_v1 = not getattr(tok, "is_fast", False) and hasattr(tok, "canonicalize_text")
    spec = {
        "embedding_space": args.embedding_space or os.path.basename(args.checkpoint.rstrip("/")),
        "embedding_dim": 0,  # from the graph, below
        "max_length": args.max_length,
        "pad_id": int(tok.pad_token_id),
        "eos_id": int(tok.eos_token_id) if tok.eos_token_id is not None else None,
        "append_eos": False,  # the tokenizer's post-processor adds what the model was trained with
        "add_special_tokens": True,
        # SigLIP v1's tokenizer lower-cases (do_lower_case), drops string.punctuation and
        # collapses whitespace before SentencePiece; SigLIP2's model card asks for
        # lower-cased text and its tokenizer sees every space.
        "lowercase": bool(getattr(tok, "do_lower_case", False)) if slow_v1 else model_type == "siglip2",
        "strip_punctuation": slow_v1,
        "collapse_whitespace": slow_v1,
        "padding_side": tok.padding_side,
        "truncation_side": tok.truncation_side,
        "input_ids": "input_ids",
        "attention_mask": "attention_mask" if "attention_mask" in tok.model_input_names else None,
        "output": "pooler_output",
        "pooling": "none",
        "normalize": True,
        "logit_scale": float(model.logit_scale.exp().item()),
        "logit_bias": float(model.logit_bias.item()) if getattr(model, "logit_bias", None) is not None else None,
        "templates": [],
        "batch_size": 32,
    }
    if converted:
        from tokenizers import Tokenizer
        for text in PROBES:
            want = fresh_tokenizer(args.checkpoint)(text, add_special_tokens=True)["input_ids"]
            got = Tokenizer.from_file(tokenizer_json).encode(canonicalize(text, spec)).ids
            if got != want:
                raise SystemExit(f"the SentencePiece conversion gives other ids for {text!r}:\n"
                                 f" converted {got}\n slow      {want}")

    # 2. LESV's id rules must reproduce the processor's ids and mask.
    hf = hf_inputs(args.checkpoint, PROBES, spec)
    rows = [our_row(tokenizer_json, t, spec) for t in PROBES]
    for i, text in enumerate(PROBES):
        want_ids = hf["input_ids"][i].tolist()
        want_mask = hf["attention_mask"][i].tolist() if "attention_mask" in hf else None
        ids, mask = rows[i]
        if ids != want_ids or (want_mask is not None and mask != want_mask):
            raise SystemExit(f"LESV's token ids differ from the processor's for {text!r}:\n"
                             f" ours {ids}\n HF   {want_ids}\n mask ours {mask}\n mask HF   {want_mask}")

    # 3. The graph, checked against PyTorch on LESV's ids.
    with_mask = spec["attention_mask"] is not None

    class TextTower(torch.nn.Module):
        def __init__(self, text_model):
            super().__init__()
            self.text_model = text_model

        def forward(self, input_ids, attention_mask=None):
            return self.text_model(input_ids=input_ids, attention_mask=attention_mask).pooler_output

    tower = TextTower(model.text_model).eval()
    ids = torch.tensor([r[0] for r in rows], dtype=torch.int64)
    mask = torch.tensor([r[1] for r in rows], dtype=torch.int64)
    inputs = (ids, mask) if with_mask else (ids,)
    names = ["input_ids", "attention_mask"] if with_mask else ["input_ids"]
    onnx_path = os.path.join(args.out_dir, "text.onnx")
    with torch.no_grad():
        reference = tower(*inputs).numpy()
        batch = torch.export.Dim("batch")
        torch.onnx.export(tower, inputs, onnx_path, input_names=names, output_names=["pooler_output"],
                          dynamic_shapes={"input_ids": {0: batch},
                                          "attention_mask": {0: batch} if with_mask else None},
                          opset_version=args.opset, dynamo=True, verbose=False)
    spec["embedding_dim"] = int(reference.shape[1])
    import onnxruntime as ort
    session = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    feed = {"input_ids": ids.numpy(), **({"attention_mask": mask.numpy()} if with_mask else {})}
    got = session.run(["pooler_output"], feed)[0]
    # One and three texts too: the batch axis must stay dynamic (LESV runs batch_size texts).
    for rows_at_once in (slice(0, 1), slice(1, 4)):
        got[rows_at_once] = session.run(["pooler_output"], {k: v[rows_at_once] for k, v in feed.items()})[0]
    err = float(np.abs(unit(got) - unit(reference)).max())
    if err > 1e-3:
        raise SystemExit(f"onnxruntime and PyTorch disagree by {err} on unit embeddings")

    with open(os.path.join(args.out_dir, "text_tower.json"), "w") as f:
        json.dump(spec, f, indent=2)

    # 4. The final word: the Rust encoder against get_text_features on the processor's ids.
    want = unit(text_features(model, hf_inputs(args.checkpoint, PROBES, spec)))
    with open(os.path.join(args.out_dir, "hf_reference.json"), "w") as f:
        json.dump({"checkpoint": args.checkpoint, "transformers": transformers.__version__,
                   "torch": torch.__version__, "texts": PROBES, "embeddings": want.tolist()}, f)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "e.npy")
        run = subprocess.run([find_lesv(args.lesv), "encode", *PROBES, "--text-model", args.out_dir,
                              "--onnxruntime", find_onnxruntime(args.onnxruntime), "--out", out],
                             capture_output=True, text=True, env={**os.environ, "RUST_LOG": "warn"})
        if run.returncode != 0:
            raise SystemExit(f"lesv encode failed on the exported tower:\n{run.stderr}")
        rust = unit(np.load(out))
    cosines = (rust * want).sum(axis=1)
    worst = int(np.argmin(cosines))
    if cosines[worst] < MIN_COSINE:
        raise SystemExit(f"LESV's embedding of {PROBES[worst]!r} has cosine {cosines[worst]:.6f} with "
                         f"Hugging Face's (need >= {MIN_COSINE}); every probe: {np.round(cosines, 6).tolist()}")
    print(f"wrote {args.out_dir}: D={spec['embedding_dim']}, space {spec['embedding_space']}, "
          f"padding {spec['padding_side']}, tokenizer {'converted from SentencePiece' if converted else 'fast'}; "
          f"onnx/pytorch max unit difference {err:.2e}; lesv vs HF cosine min {cosines.min():.7f}")


if __name__ == "__main__":
    sys.exit(main())
