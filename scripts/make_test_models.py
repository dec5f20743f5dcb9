#!/usr/bin/env python3
"""Writes the tiny ONNX models that tests/reloc_onnx.rs runs the `onnx` coarse localizer with.

    python scripts/make_test_models.py OUT_DIR

A "colour-coded scene" scene-coordinate regressor: the test renders a room whose colour at each surface point
p is A⁻¹(p − b), so the model world = A·rgb + b (a 1×1 convolution) recovers the point from its colour. An
8×8 average pool before it gives the stride-8 output of ACE's contract (docs/ACE.md); averaging colours is
averaging points, since the map is affine. Written to OUT_DIR:

  scene.onnx            input [1, 3, H, W] with dynamic H and W, output [1, 3, H/8, W/8]
  scene_160x120.onnx    the same with the input fixed at 120 × 160 (the localizer resizes the frame)
  malformed.onnx        output [1, 4, H/8, W/8]: a fourth output channel, which the contract refuses
  scene.json            A (row-major 3×3), b, the stride and the file names, which the test reads

Needs the onnx package (scripts/setup.sh installs onnx==1.23.2 into its venv; the test runs $DGSG_PYTHON).
"""

import json
import pathlib
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

# The room of the test is x ∈ [−2, 2], y ∈ [−2.5, 2.5], z ∈ [0, 2.6] metres (Z up, the floor at z = 0).
# A and b map the unit colour cube onto a parallelepiped that holds it, every corner of the room landing in
# [0.03, 0.97] per channel (3 % of margin, so the colour of a point on the walls never clips). The off-diagonal
# terms mix the channels, so that the model is not three independent ramps (a wrong channel order or a
# transposed A in the test would fail).
A = np.array(
    [
        [4.515, 0.261, 0.000],
        [0.000, 5.530, 0.213],
        [0.210, 0.000, 2.975],
    ],
    dtype=np.float32,
)
B = np.array([-2.388, -2.872, -0.293], dtype=np.float32)
STRIDE = 8
# Opset 17: what docs/ACE.md asks of a real export; AveragePool and Conv have been stable since long before.
OPSET = 17
# IR version 8 is the lowest that opset 17 allows, which every ONNX Runtime since 1.12 reads.
IR_VERSION = 8


def scene_model(matrix: np.ndarray, bias: np.ndarray, height, width, name: str) -> onnx.ModelProto:
    """AveragePool(8, stride 8) then a 1×1 Conv with weights `matrix` (out × in) and `bias`."""
    channels_out = matrix.shape[0]
    out_h = height // STRIDE if isinstance(height, int) else f"{height}_over_{STRIDE}"
    out_w = width // STRIDE if isinstance(width, int) else f"{width}_over_{STRIDE}"
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, height, width])
    coordinates = helper.make_tensor_value_info("scene_coordinates", TensorProto.FLOAT, [1, channels_out, out_h, out_w])
    weight = numpy_helper.from_array(matrix.reshape(channels_out, 3, 1, 1).astype(np.float32), "weight")
    offset = numpy_helper.from_array(bias.astype(np.float32), "bias")
    pool = helper.make_node(
        "AveragePool", ["image"], ["pooled"], kernel_shape=[STRIDE, STRIDE], strides=[STRIDE, STRIDE]
    )
    conv = helper.make_node("Conv", ["pooled", "weight", "bias"], ["scene_coordinates"], kernel_shape=[1, 1])
    graph = helper.make_graph([pool, conv], name, [image], [coordinates], initializer=[weight, offset])
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dgsg make_test_models.py"
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def main() -> int:
    if len(sys.argv) != 2:
        print(f"usage: {sys.argv[0]} OUT_DIR", file=sys.stderr)
        return 2
    out = pathlib.Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "scene": "scene.onnx",
        "scene_fixed": "scene_160x120.onnx",
        "malformed": "malformed.onnx",
    }
    onnx.save(scene_model(A, B, "height", "width", "colour_coded_scene"), out / files["scene"])
    onnx.save(scene_model(A, B, 120, 160, "colour_coded_scene_160x120"), out / files["scene_fixed"])
    # A fourth output channel (a confidence, say) that the contract does not allow.
    four = np.vstack([A, np.ones((1, 3), dtype=np.float32)])
    onnx.save(scene_model(four, np.append(B, 0.0), "height", "width", "four_channels"), out / files["malformed"])
    (out / "scene.json").write_text(
        json.dumps(
            {"A": A.tolist(), "b": B.tolist(), "stride": STRIDE, "models": files},
            indent=2,
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
