#!/usr/bin/env python3
"""Writes small random-weight SigLIP, SigLIP2 and Depth Anything checkpoints in Hugging
Face's own layout, for testing deploy/models/export_siglip_text.py and
export_depth_anything.py against the real architectures.

    python scripts/make-hf-checkpoints.py OUT_DIR [--only NAME]

OUT_DIR/siglip   SiglipModel (v1, the RADIOv2.5 space) with a SentencePiece tokenizer
                 saved by transformers' own SiglipTokenizer: spiece.model, no
                 tokenizer.json, as google/siglip-so400m-patch14-384 ships it.
OUT_DIR/siglip2  Siglip2Model with a Gemma-style BPE tokenizer (tokenizer.json; it pads
                 on the left), as google/siglip2-* ship it.
OUT_DIR/depth-anything  DepthAnythingForDepthEstimation (a DINOv2 backbone, DPT neck and
                 relative-depth head, as depth-anything/Depth-Anything-V2-*-hf) with the
                 DPT image processor those checkpoints ship (keep_aspect_ratio,
                 ensure_multiple_of 14), at size 70 instead of 518.

Nothing is downloaded: the configs are written here, the weights are random (seeded),
and the tokenizers are trained on a tiny corpus. Only the sizes differ from the real
models; every layer, tokenizer rule and pooling step is transformers' own code.

Needs: torch, transformers (5.x; checked with 5.23), sentencepiece, tokenizers, protobuf.
"""
import argparse
import json
import os
import tempfile

CORPUS = [
    "a photo of a red car", "a coffee mug on the table", "the bear nose", "trash bin by the door",
    "a chair and a sofa", "a globe on the shelf", "potted plant near the window", "the floor",
    "a wall with a painting", "a lamp", "books on a bookshelf", "a white ceiling", "the kitchen sink",
    "toilet", "bathtub", "a bed with pillows", "a desk with a monitor", "keyboard and mouse",
    "a rowing machine", "stairs and a railing", "a wooden beam", "curtains", "a refrigerator",
    "counter top", "a cabinet", "the door", "a picture frame", "a television", "an oven",
    "Mixed Case Words, punctuation! and numbers 123", "what is this? it is a thing.",
]


def text_config(vocab_size, **extra):
    return dict(vocab_size=vocab_size, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                num_attention_heads=4, max_position_embeddings=64, **extra)


def vision_config():
    return dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                image_size=32, patch_size=16)


def spread_weights(model, seed):
    """Default init leaves every text nearly the same embedding; wider random weights make
    texts (and a wrong token at the pooled position) tell apart."""
    import torch
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() >= 2:
                p.copy_(torch.randn(p.shape, generator=generator) / (p.shape[-1] ** 0.5))


def siglip(out):
    import sentencepiece as spm
    import torch
    from transformers import SiglipConfig, SiglipModel, SiglipTokenizer

    with tempfile.TemporaryDirectory() as tmp:
        corpus = os.path.join(tmp, "corpus.txt")
        with open(corpus, "w") as f:
            f.write("\n".join(CORPUS * 4))
        prefix = os.path.join(tmp, "spiece")
        # As SigLIP's own: unigram, <pad> 0, </s> 1 (HF pads with </s>), <unk> 2; no <s>.
        spm.SentencePieceTrainer.train(
            input=corpus, model_prefix=prefix, vocab_size=160, model_type="unigram",
            pad_id=0, eos_id=1, unk_id=2, bos_id=-1, pad_piece="<pad>", eos_piece="</s>",
            unk_piece="<unk>", character_coverage=1.0, hard_vocab_limit=False,
            minloglevel=2)
        tokenizer = SiglipTokenizer(vocab_file=prefix + ".model", model_max_length=64)
        tokenizer.save_pretrained(out)
    torch.manual_seed(0)
    config = SiglipConfig(text_config=text_config(tokenizer.vocab_size, pad_token_id=1, eos_token_id=1,
                                                  bos_token_id=None),
                          vision_config=vision_config())
    model = SiglipModel(config).eval()
    spread_weights(model, 1)
    model.save_pretrained(out)
    return tokenizer


def siglip2(out):
    import torch
    from tokenizers import Tokenizer, models, trainers
    from transformers import Siglip2Config, Siglip2Model, Siglip2Tokenizer

    specials = ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>"]
    bpe = Tokenizer(models.BPE(unk_token="<unk>"))
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=specials, show_progress=False)
    # Trained on text as the Gemma tokenizer sees it: spaces as ▁, split after each.
    words = [w + "\u2581" for line in CORPUS for w in line.lower().replace(" ", "\u2581").split("\u2581")]
    bpe.train_from_iterator(words * 4, trainer)
    state = json.loads(bpe.to_str())["model"]
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in state["merges"]]
    tokenizer = Siglip2Tokenizer(vocab=state["vocab"], merges=merges, model_max_length=64)
    tokenizer.save_pretrained(out)
    torch.manual_seed(0)
    config = Siglip2Config(
        text_config=text_config(len(tokenizer), pad_token_id=tokenizer.pad_token_id,
                                eos_token_id=tokenizer.eos_token_id, bos_token_id=tokenizer.bos_token_id),
        vision_config={**vision_config(), "num_patches": 4})
    model = Siglip2Model(config).eval()
    spread_weights(model, 2)
    model.save_pretrained(out)
    return tokenizer


def depth_anything(out):
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, DPTImageProcessor

    torch.manual_seed(0)
    config = DepthAnythingConfig(
        backbone_config={"model_type": "dinov2", "image_size": 70, "patch_size": 14, "hidden_size": 32,
                         "num_hidden_layers": 4, "num_attention_heads": 2, "intermediate_size": 64,
                         "out_indices": [1, 2, 3, 4], "reshape_hidden_states": False},
        reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
        head_hidden_size=8, depth_estimation_type="relative")
    model = DepthAnythingForDepthEstimation(config).eval()
    spread_weights(model, 3)
    model.save_pretrained(out)
    processor = DPTImageProcessor(
        size={"height": 70, "width": 70}, keep_aspect_ratio=True, ensure_multiple_of=14,
        resample=3, do_pad=False, image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225])
    processor.save_pretrained(out)
    return processor


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--only", choices=["siglip", "siglip2", "depth-anything"], help="write only this one")
    args = parser.parse_args()
    import transformers
    transformers.logging.set_verbosity_error()
    transformers.utils.logging.disable_progress_bar()
    for name, make in [("siglip", siglip), ("siglip2", siglip2), ("depth-anything", depth_anything)]:
        if args.only and name != args.only:
            continue
        out = os.path.join(args.out_dir, name)
        os.makedirs(out, exist_ok=True)
        made = make(out)
        size = f", vocab {len(made)}" if hasattr(made, "__len__") else ""
        print(f"wrote {out}: {type(made).__name__}{size}, files {sorted(os.listdir(out))}")


if __name__ == "__main__":
    main()
