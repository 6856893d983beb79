#!/usr/bin/env python3
"""Builds a tiny, random, SigLIP-shaped text tower for tests and the demo.

Writes into OUT_DIR (default .tools/models/tiny-text):
  text.onnx        2 pre-LN transformer layers (4 heads, width 64, GELU-tanh MLP), final
                   LayerNorm, last-token pooling and a linear head, input `input_ids`
                   int64 (batch, 64), output `pooler_output` float32 (batch, 64) -- the
                   same names and shapes as an HF SiglipTextModel export.
  tokenizer.json   a Unigram/Metaspace tokenizer over a small vocabulary (special tokens
                   <pad>=0, </s>=1, <unk>=2; whole words; single letters as fallback).
  text_tower.json  the tower description the Rust `text` module reads.
  reference.json   ids and embeddings computed here with Python onnxruntime, which the
                   Rust parity test compares against.

Deterministic in --seed. Weights are random except the head's bias, which is chosen so
that the class names of the synthetic room come out well separated (random transformers
map all short texts to nearly the same vector; a real tower is trained not to).

Needs: numpy, onnx, onnxruntime, tokenizers (scripts/setup-tools installs pinned versions).
"""
import argparse
import json
import os
import string

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from tinyonnx import Graph

MAX_LEN = 64
WIDTH = 64
HEADS = 4
MLP = 128
LAYERS = 2
EMBED_DIM = 64
PAD_ID, EOS_ID, UNK_ID = 0, 1, 2

# Words the tests and the demo use; anything else falls back to single letters.
WORDS = """floor wall ceiling table cabinet sofa lamp trash bin ball mug book globe
object things stuff texture a an the of photo in on red green blue car chair coffee
bear nose door window plant bed desk shelf""".split()

# Class names of the synthetic room (crates/synthetic/src/lib.rs CLASS_NAMES).
CLASS_NAMES = ["floor", "wall", "ceiling", "table", "cabinet", "sofa", "lamp",
               "trash bin", "ball", "mug", "book", "globe"]

REFERENCE_TEXTS = CLASS_NAMES + ["Red Chair!", "a photo of a mug.", "  coffee   MUG ",
                                 "zebra crossing", "object", "things", "stuff", "texture"]


def canonicalize(text):
    """SigLIP2 canonicalisation, as text_tower.json asks: lowercase, drop ASCII
    punctuation, collapse whitespace. Must match crates/models/src/text/mod.rs."""
    text = text.lower()
    text = "".join(ch for ch in text if ch not in string.punctuation)
    return " ".join(text.split())


def build_tokenizer(path):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    vocab += [("\u2581" + w, -5.0) for w in WORDS]
    letters = string.ascii_lowercase + string.digits
    vocab += [("\u2581" + ch, -9.0) for ch in letters]
    vocab += [(ch, -10.0) for ch in letters]
    vocab += [("\u2581", -12.0)]
    tok = Tokenizer(models.Unigram(vocab, unk_id=UNK_ID, byte_fallback=False))
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.save(path)
    return tok, len(vocab)


def token_ids(tok, text):
    """canonicalise -> tokenize -> truncate leaving room for </s> -> append </s> -> pad."""
    ids = tok.encode(canonicalize(text), add_special_tokens=False).ids[: MAX_LEN - 1]
    ids.append(EOS_ID)
    return ids + [PAD_ID] * (MAX_LEN - len(ids))


def build_model(rng, vocab_size):
    g = Graph(rng)
    tok_emb = g.weight("token_embedding", (vocab_size, WIDTH), 1.0)
    pos_emb = g.weight("position_embedding", (MAX_LEN, WIDTH), 0.3)
    x = g.op("Add", [g.op("Gather", [tok_emb, "input_ids"], axis=0), pos_emb])
    head_dim = WIDTH // HEADS
    split = g.const_i64("split_shape", [0, 0, HEADS, head_dim])
    merge = g.const_i64("merge_shape", [0, 0, WIDTH])
    scale = g.weight("scale", (), value=1.0 / np.sqrt(head_dim))
    for _ in range(LAYERS):
        h = g.layer_norm(x, WIDTH)
        q, k, v = (g.op("Transpose", [g.op("Reshape", [g.linear(h, WIDTH, WIDTH, 0.35), split])],
                        perm=[0, 2, 1, 3]) for _ in range(3))
        scores = g.op("Mul", [g.op("MatMul", [q, g.op("Transpose", [k], perm=[0, 1, 3, 2])]), scale])
        attn = g.op("MatMul", [g.op("Softmax", [scores], axis=-1), v])
        attn = g.op("Reshape", [g.op("Transpose", [attn], perm=[0, 2, 1, 3]), merge])
        x = g.op("Add", [x, g.linear(attn, WIDTH, WIDTH, 0.15)])
        h = g.layer_norm(x, WIDTH)
        h = g.op("Gelu", [g.linear(h, WIDTH, MLP, 0.15)], approximate="tanh")
        x = g.op("Add", [x, g.linear(h, MLP, WIDTH, 0.1)])
    x = g.layer_norm(x, WIDTH)
    last = g.const_i64("last_index", MAX_LEN - 1)
    pooled = g.op("Gather", [x, last], axis=1)
    head_w = g.weight("head_w", (WIDTH, EMBED_DIM), 1.0 / np.sqrt(WIDTH))
    head_b = "head_b"  # filled in after the class names are seen (see module doc)
    out = g.op("Add", [g.op("MatMul", [pooled, head_w]), head_b])
    g.nodes.append(helper.make_node("Identity", [out], ["pooler_output"]))
    return g, head_w


def make(out_dir, seed):
    import onnxruntime as ort
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(seed)
    tok, vocab_size = build_tokenizer(os.path.join(out_dir, "tokenizer.json"))
    g, head_w_name = build_model(rng, vocab_size)

    def save(head_b):
        inits = g.inits + [numpy_helper.from_array(head_b.astype(np.float32), "head_b")]
        graph = helper.make_graph(
            g.nodes, "tiny_siglip_text",
            [helper.make_tensor_value_info("input_ids", TensorProto.INT64, ["batch", MAX_LEN])],
            [helper.make_tensor_value_info("pooler_output", TensorProto.FLOAT, ["batch", EMBED_DIM])],
            inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)],
                                  producer_name="lesv make-tiny-text-tower")
        model.ir_version = 9
        onnx.checker.check_model(model)
        onnx.save(model, os.path.join(out_dir, "text.onnx"))

    def run(texts):
        session = ort.InferenceSession(os.path.join(out_dir, "text.onnx"),
                                       providers=["CPUExecutionProvider"])
        ids = np.array([token_ids(tok, t) for t in texts], dtype=np.int64)
        return ids, session.run(["pooler_output"], {"input_ids": ids})[0]

    # Pass 1 with a zero bias, then centre the class names' outputs with the bias.
    save(np.zeros(EMBED_DIM))
    _, raw = run(CLASS_NAMES)
    save(-raw.mean(axis=0))
    ids, emb = run(REFERENCE_TEXTS)
    unit = emb / np.linalg.norm(emb, axis=1, keepdims=True)
    classes = unit[: len(CLASS_NAMES)]
    cos = classes @ classes.T
    off_diagonal = cos[~np.eye(len(CLASS_NAMES), dtype=bool)]

    tower = {
        "embedding_space": f"lesv-tiny-siglip-seed{seed}",
        "embedding_dim": EMBED_DIM,
        "max_length": MAX_LEN,
        "pad_id": PAD_ID,
        "eos_id": EOS_ID,
        "append_eos": True,
        "lowercase": True,
        "strip_punctuation": True,
        "input_ids": "input_ids",
        "attention_mask": None,
        "output": "pooler_output",
        "pooling": "none",
        "normalize": True,
        "logit_scale": 10.0,
        "logit_bias": -5.0,
        "templates": [],
    }
    with open(os.path.join(out_dir, "text_tower.json"), "w") as f:
        json.dump(tower, f, indent=2)
    with open(os.path.join(out_dir, "reference.json"), "w") as f:
        json.dump({"onnxruntime": ort.__version__, "texts": REFERENCE_TEXTS,
                   "ids": ids.tolist(), "embeddings": emb.tolist(),
                   "class_cosine_max": float(off_diagonal.max())}, f)
    print(f"wrote {out_dir}: vocab {vocab_size}, onnx "
          f"{os.path.getsize(os.path.join(out_dir, 'text.onnx')) // 1024} KiB, "
          f"class-name cosine max {off_diagonal.max():.3f} mean {off_diagonal.mean():.3f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", default=".tools/models/tiny-text")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    make(args.out_dir, args.seed)
