#!/usr/bin/env python3
"""Estimates the CPU time of the real perception models on this machine (docs/BENCHMARKS.md, "ONNX perception").

    python scripts/estimate_model_times.py [THREADS]

Weights cannot be downloaded here, and a model's time on a CPU depends on its shapes, not its weights: this
builds ViT encoders with CLIP ViT-B/32's and SAM ViT-B's dimensions and random weights (pre-norm blocks: LayerNorm,
QKV, multi-head attention, projection, a 4× GELU MLP), runs them through ONNX Runtime with THREADS intra-op
threads (default 2), and prints the median time of 5 runs. SAM ViT-B's encoder is timed on its real token
count (64 × 64 = 4096 at 1024²) with global attention in every block, which bounds its windowed blocks from
above (SAM attends within 14 × 14 windows in 8 of its 12 blocks).
"""

import statistics
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

OPSET = 17


def vit(tokens: int, width: int, layers: int, heads: int, name: str) -> onnx.ModelProto:
    rng = np.random.default_rng(0)
    inits, nodes = [], []

    def const(array, label):
        inits.append(numpy_helper.from_array(np.asarray(array, dtype=np.float32 if np.asarray(array).dtype.kind == "f" else np.int64), label))
        return label

    head_dim = width // heads
    split_shape = const(np.array([1, tokens, heads, head_dim], dtype=np.int64), "split_shape")
    merge_shape = const(np.array([1, tokens, width], dtype=np.int64), "merge_shape")
    scale = const(np.array(1.0 / np.sqrt(head_dim), dtype=np.float32), "scale")
    sqrt_half = const(np.array(1.0 / np.sqrt(2.0), dtype=np.float32), "sqrt_half")
    one = const(np.array(1.0, dtype=np.float32), "one")
    half = const(np.array(0.5, dtype=np.float32), "half")
    x = "tokens"
    for i in range(layers):
        p = f"l{i}_"
        w = lambda shape, tag: const(rng.normal(scale=0.02, size=shape).astype(np.float32), p + tag)
        gamma, beta = const(np.ones(width, np.float32), p + "g1"), const(np.zeros(width, np.float32), p + "b1")
        nodes.append(helper.make_node("LayerNormalization", [x, gamma, beta], [p + "n1"], axis=-1))
        for t in "qkv":
            nodes.append(helper.make_node("MatMul", [p + "n1", w((width, width), "w" + t)], [p + t]))
            nodes.append(helper.make_node("Reshape", [p + t, split_shape], [p + t + "s"]))
        nodes.append(helper.make_node("Transpose", [p + "qs"], [p + "qt"], perm=[0, 2, 1, 3]))
        nodes.append(helper.make_node("Transpose", [p + "ks"], [p + "kt"], perm=[0, 2, 3, 1]))
        nodes.append(helper.make_node("Transpose", [p + "vs"], [p + "vt"], perm=[0, 2, 1, 3]))
        nodes.append(helper.make_node("MatMul", [p + "qt", p + "kt"], [p + "att"]))
        nodes.append(helper.make_node("Mul", [p + "att", scale], [p + "atts"]))
        nodes.append(helper.make_node("Softmax", [p + "atts"], [p + "attp"], axis=-1))
        nodes.append(helper.make_node("MatMul", [p + "attp", p + "vt"], [p + "o"]))
        nodes.append(helper.make_node("Transpose", [p + "o"], [p + "ot"], perm=[0, 2, 1, 3]))
        nodes.append(helper.make_node("Reshape", [p + "ot", merge_shape], [p + "om"]))
        nodes.append(helper.make_node("MatMul", [p + "om", w((width, width), "wo")], [p + "proj"]))
        nodes.append(helper.make_node("Add", [x, p + "proj"], [p + "r1"]))
        gamma2, beta2 = const(np.ones(width, np.float32), p + "g2"), const(np.zeros(width, np.float32), p + "b2")
        nodes.append(helper.make_node("LayerNormalization", [p + "r1", gamma2, beta2], [p + "n2"], axis=-1))
        nodes.append(helper.make_node("MatMul", [p + "n2", w((width, 4 * width), "w1")], [p + "h"]))
        # GELU as x · ½(1 + erf(x/√2)): opset 17 has no Gelu operator.
        nodes.append(helper.make_node("Mul", [p + "h", sqrt_half], [p + "hs"]))
        nodes.append(helper.make_node("Erf", [p + "hs"], [p + "he"]))
        nodes.append(helper.make_node("Add", [p + "he", one], [p + "h1"]))
        nodes.append(helper.make_node("Mul", [p + "h", p + "h1"], [p + "hg"]))
        nodes.append(helper.make_node("Mul", [p + "hg", half], [p + "gelu"]))
        nodes.append(helper.make_node("MatMul", [p + "gelu", w((4 * width, width), "w2")], [p + "mlp"]))
        nodes.append(helper.make_node("Add", [p + "r1", p + "mlp"], [p + "out"]))
        x = p + "out"
    nodes.append(helper.make_node("Identity", [x], ["features"]))
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info("tokens", TensorProto.FLOAT, [1, tokens, width])],
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, tokens, width])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    return model


def median_ms(model: onnx.ModelProto, threads: int, runs: int = 5) -> float:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    shape = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    x = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    session.run(None, {"tokens": x})
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        session.run(None, {"tokens": x})
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def main() -> int:
    threads = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    cases = [
        # CLIP ViT-B/32's image tower: 7 × 7 patches + the class token, width 768, 12 blocks, 12 heads.
        ("CLIP ViT-B/32 image tower (50 tokens × 768, 12 blocks)", vit(50, 768, 12, 12, "clip_b32_image")),
        # CLIP's text tower: 77 tokens, width 512, 12 blocks, 8 heads.
        ("CLIP text tower (77 tokens × 512, 12 blocks)", vit(77, 512, 12, 8, "clip_text")),
        # SAM ViT-B's encoder at 1024²: 16-pixel patches, 4096 tokens, width 768, 12 blocks (global attention
        # throughout: an upper bound on its windowed blocks).
        ("SAM ViT-B encoder (4096 tokens × 768, 12 blocks, global attention)", vit(4096, 768, 12, 12, "sam_b_encoder")),
    ]
    print(f"ONNX Runtime {ort.__version__}, {threads} intra-op threads")
    for label, model in cases:
        print(f"{label}: {median_ms(model, threads):.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
