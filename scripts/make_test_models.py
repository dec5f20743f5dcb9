#!/usr/bin/env python3
"""Writes the tiny ONNX models that the tests run the ONNX backends with.

    python scripts/make_test_models.py OUT_DIR

The `onnx` coarse localizer's models (tests/reloc_onnx.rs) go to OUT_DIR, the perception set of
`perception.backend = "onnx"` (tests/onnx_perception.rs) to OUT_DIR/perception (see perception_models below).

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


# ---------------------------------------------------------------------------------------------------------
# The perception set: stand-ins with the real models' interfaces (docs/MODELS.md), small enough to build and
# run in a test, each output a known function of its input so the test can check the plumbing exactly.
#
#   detector.onnx          YOLO-World, vocabulary baked in: images [1, 3, 640, 640] → output0 [1, 4 + 3, 6],
#                          fixed candidate boxes and scores; class names in the `names` metadata
#   detector_text.onnx     YOLO-World taking text embeddings: + text_embeddings [1, C, 16]; class scores
#                          sigmoid(10 · t_c · f_n) of fixed unit box features f_n, so the best class of a box
#                          depends on the prompts fed
#   sam_encoder.onnx       image [1, 3, 256, 256] → image_embeddings [1, 8, 16, 16] (pooling + 1×1 conv)
#   sam_decoder.onnx       SAM's decoder inputs → masks [1, 1, H, W] at orig_im_size: logits +8 inside the
#                          prompted box, −8 outside; iou_predictions [1, 1]
#   clip_image.onnx        pixel_values [B, 3, 224, 224] → image_embeds [B, 16] = mean colour · W + b
#   clip_text.onnx         input_ids, attention_mask int64 [B, 77] → text_embeds [B, 16] = Σ masked rows of
#                          a fixed table [49408, 16] (row 0, the padding id, is zero)
#   bad_*.onnx, garbage.onnx   one broken contract each (listed in perception.json with what must be named)
# ---------------------------------------------------------------------------------------------------------

VOCAB = 49408  # CLIP's BPE vocabulary: 256 bytes ×2, 48894 merges, start and end of text
DIM = 16
CLASSES = ["chair", "table", "lamp"]
DET_SIZE = 640
# Candidates in the detector's input pixels: centre x, y, width, height, best class, score. For a 320×240
# frame the letterbox scales by 2 and pads 80 rows above and below; the kept boxes' edges then fall on whole
# frame pixels, half a pixel from any pixel centre, so the masks the test expects do not hang on rounding.
CANDIDATES = [
    (200.0, 300.0, 160.0, 200.0, 0, 0.90),  # kept
    (205.0, 305.0, 160.0, 200.0, 1, 0.60),  # IoU 0.89 with the first: suppressed (class-agnostic)
    (450.0, 330.0, 180.0, 140.0, 1, 0.80),  # kept
    (332.0, 170.0, 92.0, 92.0, 2, 0.30),    # kept (above 0.25)
    (500.0, 500.0, 60.0, 60.0, 0, 0.10),    # below the threshold
    (320.0, 30.0, 60.0, 30.0, 2, 0.95),     # wholly in the letterbox padding: no frame pixel
]
SAM_SIDE = 256
SAM_CHANNELS = 8
CLIP_SIDE = 224


def finish(graph, metadata=None) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dgsg make_test_models.py")
    model.ir_version = IR_VERSION
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model, full_check=True)
    return model


def tied_to(input_name: str, nodes: list, tag: str) -> str:
    """A zero scalar computed from the input, so that the graph reads it (0 · mean)."""
    nodes.append(helper.make_node("ReduceMean", [input_name], [f"{tag}_mean"], keepdims=0))
    nodes.append(helper.make_node("Mul", [f"{tag}_mean", "zero"], [f"{tag}_zero"]))
    return f"{tag}_zero"


def zero_initializer():
    return numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero")


def candidate_table(classes: int) -> np.ndarray:
    """[1, 4 + classes, N]: boxes, then the score of each box's class, 0.01 for the others."""
    table = np.full((1, 4 + classes, len(CANDIDATES)), 0.01, dtype=np.float32)
    for n, (cx, cy, w, h, c, score) in enumerate(CANDIDATES):
        table[0, :4, n] = [cx, cy, w, h]
        if c < classes:
            table[0, 4 + c, n] = score
    return table


def detector(classes: int, output_shape=None, name="detector") -> onnx.ModelProto:
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, DET_SIZE, DET_SIZE])
    table = candidate_table(classes)
    shape = output_shape or list(table.shape)
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, shape)
    nodes = []
    zero = tied_to("images", nodes, "img")
    nodes.append(helper.make_node("Add", ["table", zero], ["sum"]))
    nodes.append(helper.make_node("Reshape", ["sum", "shape"], ["output0"]))
    inits = [zero_initializer(), numpy_helper.from_array(table, "table"), numpy_helper.from_array(np.array(shape, dtype=np.int64), "shape")]
    names = "{" + ", ".join(f"{i}: '{c}'" for i, c in enumerate(CLASSES[:classes] + [f"extra{i}" for i in range(classes - len(CLASSES))])) + "}"
    return finish(helper.make_graph(nodes, name, [images], [out], initializer=inits), {"names": names})


def box_features() -> np.ndarray:
    rng = np.random.default_rng(7)
    f = rng.normal(size=(len(CANDIDATES), DIM)).astype(np.float32)
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def detector_text() -> onnx.ModelProto:
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, DET_SIZE, DET_SIZE])
    text = helper.make_tensor_value_info("text_embeddings", TensorProto.FLOAT, [1, "classes", DIM])
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, "channels", len(CANDIDATES)])
    boxes = candidate_table(0)[:, :4, :]
    nodes = []
    zero = tied_to("images", nodes, "img")
    nodes += [
        helper.make_node("Add", ["boxes", zero], ["boxes_tied"]),
        helper.make_node("MatMul", ["text_embeddings", "features_t"], ["similarity"]),  # [1, C, N]
        helper.make_node("Mul", ["similarity", "ten"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["scores"]),
        helper.make_node("Concat", ["boxes_tied", "scores"], ["output0"], axis=1),
    ]
    inits = [
        zero_initializer(),
        numpy_helper.from_array(boxes, "boxes"),
        numpy_helper.from_array(box_features().T.copy(), "features_t"),
        numpy_helper.from_array(np.array(10.0, dtype=np.float32), "ten"),
    ]
    return finish(helper.make_graph(nodes, "detector_text", [images, text], [out], initializer=inits))


def sam_encoder(height=SAM_SIDE, width=SAM_SIDE) -> onnx.ModelProto:
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, height, width])
    out = helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, SAM_CHANNELS, height // 16, width // 16])
    rng = np.random.default_rng(3)
    weight = rng.normal(size=(SAM_CHANNELS, 3, 1, 1)).astype(np.float32)
    nodes = [
        helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[16, 16], strides=[16, 16]),
        helper.make_node("Conv", ["pooled", "weight"], ["image_embeddings"], kernel_shape=[1, 1]),
    ]
    return finish(helper.make_graph(nodes, "sam_encoder", [image], [out], initializer=[numpy_helper.from_array(weight, "weight")]))


def sam_decoder(with_point_coords=True) -> onnx.ModelProto:
    side = SAM_SIDE // 16
    inputs = [
        helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, SAM_CHANNELS, side, side]),
        helper.make_tensor_value_info("point_coords", TensorProto.FLOAT, [1, "points", 2]),
        helper.make_tensor_value_info("point_labels", TensorProto.FLOAT, [1, "points"]),
        helper.make_tensor_value_info("mask_input", TensorProto.FLOAT, [1, 1, 4 * side, 4 * side]),
        helper.make_tensor_value_info("has_mask_input", TensorProto.FLOAT, [1]),
        helper.make_tensor_value_info("orig_im_size", TensorProto.FLOAT, [2]),
    ]
    if not with_point_coords:
        inputs = [i for i in inputs if i.name != "point_coords"]
    outputs = [
        helper.make_tensor_value_info("masks", TensorProto.FLOAT, [1, 1, "height", "width"]),
        helper.make_tensor_value_info("iou_predictions", TensorProto.FLOAT, [1, 1]),
    ]
    nodes = []
    zero = tied_to("image_embeddings", nodes, "emb")
    coords = "point_coords" if with_point_coords else "fixed_coords"
    nodes += [
        # The box's corners back in frame pixels: SAM's coordinates are those of the longest side at SAM_SIDE.
        helper.make_node("ReduceMax", ["orig_im_size"], ["longest"], keepdims=0),
        helper.make_node("Div", ["longest", "side"], ["to_frame"]),
        helper.make_node("Reshape", [coords, "four"], ["corners_input"]),
        helper.make_node("Mul", ["corners_input", "to_frame"], ["corners"]),
        helper.make_node("Gather", ["corners", "i0"], ["x0"], axis=0),
        helper.make_node("Gather", ["corners", "i1"], ["y0"], axis=0),
        helper.make_node("Gather", ["corners", "i2"], ["x1"], axis=0),
        helper.make_node("Gather", ["corners", "i3"], ["y1"], axis=0),
        helper.make_node("Gather", ["orig_im_size", "i0"], ["h"], axis=0),
        helper.make_node("Gather", ["orig_im_size", "i1"], ["w"], axis=0),
        # Pixel centres.
        helper.make_node("Range", ["half", "h", "one"], ["ys"]),
        helper.make_node("Range", ["half", "w", "one"], ["xs"]),
        helper.make_node("GreaterOrEqual", ["xs", "x0"], ["x_after"]),
        helper.make_node("Less", ["xs", "x1"], ["x_before"]),
        helper.make_node("And", ["x_after", "x_before"], ["in_x"]),
        helper.make_node("GreaterOrEqual", ["ys", "y0"], ["y_after"]),
        helper.make_node("Less", ["ys", "y1"], ["y_before"]),
        helper.make_node("And", ["y_after", "y_before"], ["in_y"]),
        helper.make_node("Unsqueeze", ["in_y", "axis1"], ["in_y_col"]),
        helper.make_node("Unsqueeze", ["in_x", "axis0"], ["in_x_row"]),
        helper.make_node("And", ["in_y_col", "in_x_row"], ["inside"]),
        helper.make_node("Where", ["inside", "plus", "minus"], ["logits"]),
        helper.make_node("Add", ["logits", zero], ["logits_tied"]),
        helper.make_node("Unsqueeze", ["logits_tied", "axes01"], ["masks"]),
        helper.make_node("Identity", ["iou"], ["iou_predictions"]),
    ]
    f = lambda v, n: numpy_helper.from_array(np.array(v, dtype=np.float32), n)
    i = lambda v, n: numpy_helper.from_array(np.array(v, dtype=np.int64), n)
    inits = [
        zero_initializer(), f(float(SAM_SIDE), "side"), i([4], "four"), i(0, "i0"), i(1, "i1"), i(2, "i2"), i(3, "i3"),
        f(0.5, "half"), f(1.0, "one"), i([1], "axis1"), i([0], "axis0"), i([0, 1], "axes01"), f(8.0, "plus"), f(-8.0, "minus"),
        f([[0.9]], "iou"),
    ]
    if not with_point_coords:
        inits.append(f([[[0.0, 0.0], [10.0, 10.0]]], "fixed_coords"))
    return finish(helper.make_graph(nodes, "sam_decoder", inputs, outputs, initializer=inits))


def clip_weights(dim=DIM):
    rng = np.random.default_rng(5)
    return rng.normal(size=(3, dim)).astype(np.float32), rng.normal(size=(dim,)).astype(np.float32) * 0.1


def clip_image(dim=DIM) -> onnx.ModelProto:
    pixels = helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", 3, CLIP_SIDE, CLIP_SIDE])
    out = helper.make_tensor_value_info("image_embeds", TensorProto.FLOAT, ["batch", dim])
    weight, bias = clip_weights(dim)
    nodes = [
        helper.make_node("GlobalAveragePool", ["pixel_values"], ["pooled"]),
        helper.make_node("Flatten", ["pooled"], ["mean_colour"], axis=1),
        helper.make_node("MatMul", ["mean_colour", "weight"], ["projected"]),
        helper.make_node("Add", ["projected", "bias"], ["image_embeds"]),
    ]
    inits = [numpy_helper.from_array(weight, "weight"), numpy_helper.from_array(bias, "bias")]
    return finish(helper.make_graph(nodes, "clip_image", [pixels], [out], initializer=inits))


def token_table(rows=VOCAB) -> np.ndarray:
    rng = np.random.default_rng(9)
    table = rng.normal(size=(rows, DIM)).astype(np.float32)
    table[0] = 0.0
    return table


def clip_text(rows=VOCAB, ids_type=TensorProto.INT64) -> onnx.ModelProto:
    ids = helper.make_tensor_value_info("input_ids", ids_type, ["batch", 77])
    mask = helper.make_tensor_value_info("attention_mask", ids_type, ["batch", 77])
    out = helper.make_tensor_value_info("text_embeds", TensorProto.FLOAT, ["batch", DIM])
    nodes = [
        # Gather needs integer indices; a float input (the broken contract) is cast first.
        helper.make_node("Cast", ["input_ids"], ["ids"], to=TensorProto.INT64),
        helper.make_node("Gather", ["table", "ids"], ["rows"], axis=0),  # [B, 77, D]
        helper.make_node("Cast", ["attention_mask"], ["mask_float"], to=TensorProto.FLOAT),
        helper.make_node("Unsqueeze", ["mask_float", "last"], ["mask_column"]),
        helper.make_node("Mul", ["rows", "mask_column"], ["masked"]),
        helper.make_node("ReduceSum", ["masked", "tokens_axis"], ["text_embeds"], keepdims=0),
    ]
    inits = [
        numpy_helper.from_array(token_table(rows), "table"),
        numpy_helper.from_array(np.array([-1], dtype=np.int64), "last"),
        numpy_helper.from_array(np.array([1], dtype=np.int64), "tokens_axis"),
    ]
    return finish(helper.make_graph(nodes, "clip_text", [ids, mask], [out], initializer=inits))


def perception_models(out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    onnx.save(detector(len(CLASSES)), out / "detector.onnx")
    onnx.save(detector_text(), out / "detector_text.onnx")
    onnx.save(sam_encoder(), out / "sam_encoder.onnx")
    onnx.save(sam_decoder(), out / "sam_decoder.onnx")
    onnx.save(clip_image(), out / "clip_image.onnx")
    onnx.save(clip_text(), out / "clip_text.onnx")
    # One broken contract each: the key it goes in, and what the error must name.
    bad = {
        "bad_detector_rank.onnx": (detector(len(CLASSES), output_shape=[1, (4 + len(CLASSES)) * len(CANDIDATES)]), "detector.model", "output0"),
        "bad_detector_classes.onnx": (detector(5), "detector.model", "output0"),
        "bad_encoder_shape.onnx": (sam_encoder(SAM_SIDE, SAM_SIDE // 2), "segmenter.encoder", "image"),
        "bad_decoder_inputs.onnx": (sam_decoder(with_point_coords=False), "segmenter.decoder", "point_coords"),
        "bad_text_vocab.onnx": (clip_text(rows=1000), "clip.text", "input_ids"),
        "bad_text_dtype.onnx": (clip_text(ids_type=TensorProto.FLOAT), "clip.text", "input_ids"),
        "bad_image_dim.onnx": (clip_image(dim=8), "clip.image", "8-dimensional"),
    }
    expectations = []
    for name, (model, key, names) in bad.items():
        if name == "bad_detector_classes.onnx":
            # Five classes in the output, three in the metadata: the names must not match the output.
            del model.metadata_props[:]
            entry = model.metadata_props.add()
            entry.key, entry.value = "names", "{0: 'chair', 1: 'table', 2: 'lamp'}"
        onnx.save(model, out / name)
        expectations.append({"file": name, "key": key, "names": names})
    (out / "garbage.onnx").write_bytes(bytes(range(256)) * 8)
    expectations.append({"file": "garbage.onnx", "key": "detector.model", "names": "garbage.onnx"})
    weight, bias = clip_weights()
    (out / "perception.json").write_text(
        json.dumps(
            {
                "classes": CLASSES,
                "detector_size": DET_SIZE,
                "candidates": CANDIDATES,
                "box_features": box_features().tolist(),
                "sam_side": SAM_SIDE,
                "clip_side": CLIP_SIDE,
                "clip_weight": weight.tolist(),
                "clip_bias": bias.tolist(),
                "token_table_seed": 9,
                "malformed": expectations,
            },
            indent=2,
        )
        + "\n"
    )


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
    perception_models(out / "perception")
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
