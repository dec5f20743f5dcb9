#!/usr/bin/env python3
"""Prints the upstream CLIP tokenizer's ids for a JSON list of strings read from stdin, as JSON
{"encode": [[ids], ...], "tokenize": [[context_length ids], ...]}; tests/clip_tokenizer.rs compares
dgsg::onnx::tokenizer with it.

The tokenizer is open_clip's own tokenizer.py (4.3.0, extracted from the open_clip_torch wheel by
scripts/setup.sh into $DGSG_TOOLS/clip/ next to bpe_simple_vocab_16e6.txt.gz, which DGSG_CLIP_VOCAB names;
without DGSG_CLIP_VOCAB, ~/.cache/dgsg/tools/clip/ or $DGSG_TOOLS/clip/), imported by path so that the
reference is upstream code, not a copy of ours. It imports torch at top level only for type annotations and
tensor output; when torch is not installed a stub module stands in, and the padding that
SimpleTokenizer.__call__ does with torch.full is redone below with lists, line for line.

Cleaning is SimpleTokenizer's default, clean='lower': ftfy.fix_text, html.unescape twice, whitespace
collapse and strip, lower case -- what OpenAI's CLIP does. ('whitespace' would keep the case, 'canonicalize'
would also drop punctuation; neither is what the released CLIP models were trained with.)

Usage: clip_reference_tokens.py [context_length]   (default 77)
"""
import importlib.util
import json
import os
import sys
import types


def stub_torch():
    """Just enough of torch for tokenizer.py's module-level annotations and isinstance checks."""
    try:
        import torch  # noqa: F401
        return
    except ImportError:
        pass
    torch = types.ModuleType("torch")

    class Tensor:  # never instantiated: no real tensor can reach the stub
        pass

    torch.Tensor = Tensor
    torch.LongTensor = Tensor
    torch.long = "long"
    torch.bool = "bool"
    sys.modules["torch"] = torch


def load_open_clip_tokenizer(clip_dir):
    path = os.path.join(clip_dir, "tokenizer.py")
    if not os.path.isfile(path):
        sys.exit(f"clip_reference_tokens.py: {path} is missing (scripts/setup.sh extracts it)")
    stub_torch()
    spec = importlib.util.spec_from_file_location("open_clip_tokenizer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main():
    context_length = int(sys.argv[1]) if len(sys.argv) > 1 else 77
    tools_dir = os.environ.get("DGSG_TOOLS", os.path.expanduser("~/.cache/dgsg/tools"))
    bpe_path = os.environ.get("DGSG_CLIP_VOCAB", os.path.join(tools_dir, "clip", "bpe_simple_vocab_16e6.txt.gz"))
    module = load_open_clip_tokenizer(os.path.dirname(os.path.abspath(bpe_path)))
    tokenizer = module.SimpleTokenizer(bpe_path)  # clean='lower', OpenAI CLIP's cleaning

    texts = json.load(sys.stdin)
    encoded = [tokenizer.encode(text) for text in texts]
    # SimpleTokenizer.__call__ without torch: add SOT/EOT, truncate keeping EOT last, pad with 0.
    tokenized = []
    for text in texts:
        tokens = tokenizer.encode(text, add_special_tokens=True)
        if len(tokens) > context_length:
            tokens = tokens[:context_length]
            tokens[-1] = tokenizer.eot_token_id
        tokenized.append(tokens + [0] * (context_length - len(tokens)))
    json.dump({"encode": encoded, "tokenize": tokenized}, sys.stdout)


if __name__ == "__main__":
    main()
