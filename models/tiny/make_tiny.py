#!/usr/bin/env python3
"""Builds the tiny fixed YOLO-seg model and the golden outputs the edge's decoder tests use.

    python3 models/tiny/make_tiny.py        # needs numpy, pillow, onnx, onnxruntime

Writes, next to this file:
- tiny-yoloseg.onnx: input [1, 3, 64, 96]; output0 [1, 4 + 2 + 32, 8] (two classes);
  output1 [1, 32, 16, 24]. Fixed weights (seeded): the prototypes are a 1x1 convolution of the
  4x4-average-pooled image; the boxes, scores and coefficients are constants nudged by the
  image's mean colour. Overlapping boxes of one class and of two classes, scores on both sides
  of 0.4, boxes cut by the image border: every branch of the decoder.
- wrong-layout.onnx: a model with one output (the loader must refuse it).
- frame.png: the 120x70 RGB test frame (letterboxed into 96x64 with 4 rows of padding).
- golden.json, output0.f32, output1.f32: ONNX Runtime's outputs for the frame (little-endian
  float32) and the instances this script's reference decoder finds in them (the edge's decoder
  is written independently in Rust and must agree).

The reference decoder below follows models/README.md: letterbox (bilinear, grey 114 padding),
best class, score >= 0.4, the best 300, class-aware NMS at IoU 0.5 (of the boxes: "instances"; of
the masks on the prototype grid, cells with centres inside the box: "instances_mask_suppression"), mask = sigmoid(coefficients x prototypes)
> 0.5 inside the box, sampled bilinearly at each frame pixel's centre.
"""

import json
import pathlib

import numpy as np
import onnx
import onnxruntime
from onnx import TensorProto, helper, numpy_helper
from PIL import Image

HERE = pathlib.Path(__file__).resolve().parent
IN_W, IN_H = 96, 64
FRAME_W, FRAME_H = 120, 70
CLASSES = 2
N = 8
COEF = 32
PW, PH = IN_W // 4, IN_H // 4


def tensor(name, array):
    return numpy_helper.from_array(np.asarray(array, dtype=np.float32), name)


def build_model(rng):
    # Prototypes: 4x4 average pool, then a 1x1 convolution 3 -> 32 with a bias.
    proto_w = rng.normal(0.0, 2.0, size=(COEF, 3, 1, 1))
    proto_b = rng.normal(0.0, 0.5, size=(COEF,))
    # Candidates: constants (rows = cx, cy, w, h, class scores, coefficients), plus
    # the mean colour [1, 3] times a small matrix.
    base = np.zeros((4 + CLASSES + COEF, N), dtype=np.float32)
    boxes = [  # cx, cy, w, h (input pixels), class, score
        (30, 30, 24, 16, 0, 0.90),
        (32, 31, 24, 18, 0, 0.80),  # overlaps the first, same class: suppressed
        (33, 30, 22, 16, 1, 0.70),  # overlaps the first, other class: kept
        (70, 40, 30, 14, 0, 0.60),
        (72, 20, 16, 10, 1, 0.35),  # below 0.4
        (5, 50, 20, 12, 0, 0.55),  # cut by the left border
        (50, 6, 30, 10, 1, 0.45),  # in the top padding rows, partly
        (85, 55, 20, 30, 0, 0.50),  # cut by the bottom of the image
    ]
    for i, (cx, cy, w, h, cls, score) in enumerate(boxes):
        base[0:4, i] = (cx, cy, w, h)
        base[4 + cls, i] = score
        base[4 + (1 - cls), i] = score * 0.3
        base[4 + CLASSES :, i] = rng.normal(0.0, 1.0, size=COEF)
    nudge = rng.normal(0.0, 0.02, size=(3, base.size)).astype(np.float32)
    nudge[:, :] *= np.tile(
        np.concatenate([np.full(4, 10.0), np.full(CLASSES, 0.1), np.full(COEF, 1.0)])[:, None],
        (1, N),
    ).reshape(1, -1)
    nodes = [
        helper.make_node("AveragePool", ["images"], ["pooled"], kernel_shape=[4, 4], strides=[4, 4]),
        helper.make_node("Conv", ["pooled", "proto_w", "proto_b"], ["output1"]),
        helper.make_node("GlobalAveragePool", ["images"], ["mean4"]),
        helper.make_node("Flatten", ["mean4"], ["mean"], axis=1),
        helper.make_node("MatMul", ["mean", "nudge"], ["nudged"]),
        helper.make_node("Reshape", ["nudged", "shape0"], ["nudged3"]),
        helper.make_node("Add", ["nudged3", "base"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny-yoloseg",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, IN_H, IN_W])],
        [
            helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + CLASSES + COEF, N]),
            helper.make_tensor_value_info("output1", TensorProto.FLOAT, [1, COEF, PH, PW]),
        ],
        [
            tensor("proto_w", proto_w),
            tensor("proto_b", proto_b),
            tensor("nudge", nudge),
            tensor("base", base[None]),
            numpy_helper.from_array(np.array([1, 4 + CLASSES + COEF, N], dtype=np.int64), "shape0"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def wrong_layout_model():
    graph = helper.make_graph(
        [helper.make_node("Relu", ["images"], ["output0"])],
        "wrong-layout",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, IN_H, IN_W])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 3, IN_H, IN_W])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def frame_image(rng):
    v, u = np.mgrid[0:FRAME_H, 0:FRAME_W].astype(np.float32)
    rgb = np.stack(
        [
            128 + 100 * np.sin(u / 9.0),
            128 + 90 * np.cos(v / 7.0),
            128 + 60 * np.sin((u + v) / 13.0),
        ],
        axis=-1,
    )
    rgb += rng.normal(0.0, 6.0, size=rgb.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def letterbox(rgb):
    f32 = np.float32
    scale = f32(min(f32(IN_W) / f32(FRAME_W), f32(IN_H) / f32(FRAME_H)))
    new_w, new_h = f32(FRAME_W) * scale, f32(FRAME_H) * scale
    pad_x = np.floor((f32(IN_W) - new_w) / f32(2))
    pad_y = np.floor((f32(IN_H) - new_h) / f32(2))
    out = np.full((3, IN_H, IN_W), f32(114.0) / f32(255.0), dtype=np.float32)
    x1 = min(int(np.round(pad_x + f32(FRAME_W) * scale)), IN_W)
    y1 = min(int(np.round(pad_y + f32(FRAME_H) * scale)), IN_H)
    src = rgb.astype(np.float32)
    for y in range(int(pad_y), y1):
        sy = np.clip((f32(y) + f32(0.5) - pad_y) / scale - f32(0.5), 0, FRAME_H - 1)
        t = int(np.floor(sy))
        b = min(t + 1, FRAME_H - 1)
        fy = f32(sy - t)
        for x in range(int(pad_x), x1):
            sx = np.clip((f32(x) + f32(0.5) - pad_x) / scale - f32(0.5), 0, FRAME_W - 1)
            l = int(np.floor(sx))
            r = min(l + 1, FRAME_W - 1)
            fx = f32(sx - l)
            top = src[t, l] + (src[t, r] - src[t, l]) * fx
            bottom = src[b, l] + (src[b, r] - src[b, l]) * fx
            out[:, y, x] = (top + (bottom - top) * fy) / f32(255.0)
    return out, float(scale), float(pad_x), float(pad_y)


def iou(a, b):
    w = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    h = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def grid_mask(box, coef, protos):
    """The candidate's mask on the prototype grid: cells with centres inside the box, logit > 0."""
    logits = (coef[None, :] @ protos).reshape(PH, PW)
    cx = (np.arange(PW, dtype=np.float32) + np.float32(0.5)) * np.float32(IN_W) / np.float32(PW)
    cy = (np.arange(PH, dtype=np.float32) + np.float32(0.5)) * np.float32(IN_H) / np.float32(PH)
    inside = (cx[None, :] >= box[0]) & (cx[None, :] < box[2]) & (cy[:, None] >= box[1]) & (cy[:, None] < box[3])
    return (logits > 0) & inside


def decode(out0, out1, scale, pad_x, pad_y, suppression="box"):
    rows = out0[0]
    found = []
    for i in range(rows.shape[1]):
        scores = rows[4 : 4 + CLASSES, i]
        cls = int(np.argmax(scores))
        score = float(scores[cls])
        if score < 0.4:
            continue
        cx, cy, w, h = (float(x) for x in rows[0:4, i])
        found.append((score, cls, [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], rows[4 + CLASSES :, i]))
    found.sort(key=lambda d: -d[0])
    found = found[:300]
    protos = out1[0].reshape(COEF, -1)
    kept = []
    if suppression == "box":
        for d in found:
            if any(k[1] == d[1] and iou(k[2], d[2]) > 0.5 for k in kept):
                continue
            kept.append(d)
    else:
        masks = []
        for d in found:
            m = grid_mask(d[2], d[3], protos)
            area = int(m.sum())
            if area == 0:
                continue
            if any(k[1] == d[1] and (m & km).sum() / (area + km.sum() - (m & km).sum()) > 0.5 for k, km in zip(kept, masks)):
                continue
            kept.append(d)
            masks.append(m)
    instances = []
    for score, cls, box, coef in kept:
        logits = (coef[None, :] @ protos).reshape(PH, PW)
        u0 = max(int(np.floor((box[0] - pad_x) / scale)), 0)
        v0 = max(int(np.floor((box[1] - pad_y) / scale)), 0)
        u1 = min(max(int(np.ceil((box[2] - pad_x) / scale)), 0), FRAME_W)
        v1 = min(max(int(np.ceil((box[3] - pad_y) / scale)), 0), FRAME_H)
        pixels = []
        for v in range(v0, v1):
            y = np.clip(((v + 0.5) * scale + pad_y) * PH / IN_H - 0.5, 0, PH - 1)
            t = int(np.floor(y))
            b = min(t + 1, PH - 1)
            fy = y - t
            for u in range(u0, u1):
                x = np.clip(((u + 0.5) * scale + pad_x) * PW / IN_W - 0.5, 0, PW - 1)
                l = int(np.floor(x))
                r = min(l + 1, PW - 1)
                fx = x - l
                top = logits[t, l] + (logits[t, r] - logits[t, l]) * fx
                bottom = logits[b, l] + (logits[b, r] - logits[b, l]) * fx
                if top + (bottom - top) * fy > 0.0:
                    pixels.append(v * FRAME_W + u)
        if pixels:
            instances.append({"class": cls, "score": score, "box_in": box, "pixels": pixels})
    return instances


def main():
    rng = np.random.default_rng(20261215)
    model = build_model(rng)
    onnx.save(model, HERE / "tiny-yoloseg.onnx")
    onnx.save(wrong_layout_model(), HERE / "wrong-layout.onnx")
    rgb = frame_image(rng)
    Image.fromarray(rgb, "RGB").save(HERE / "frame.png")
    x, scale, pad_x, pad_y = letterbox(rgb)
    session = onnxruntime.InferenceSession(
        str(HERE / "tiny-yoloseg.onnx"), providers=["CPUExecutionProvider"]
    )
    out0, out1 = session.run(["output0", "output1"], {"images": x[None]})
    out0.astype("<f4").tofile(HERE / "output0.f32")
    out1.astype("<f4").tofile(HERE / "output1.f32")
    instances = decode(out0, out1, scale, pad_x, pad_y)
    by_mask = decode(out0, out1, scale, pad_x, pad_y, suppression="mask")
    golden = {
        "onnxruntime": onnxruntime.__version__,
        "frame": [FRAME_W, FRAME_H],
        "input": [IN_W, IN_H],
        "letterbox": {"scale": scale, "pad_x": pad_x, "pad_y": pad_y},
        "output0_shape": list(out0.shape),
        "output1_shape": list(out1.shape),
        "input_checksum": float(x.astype(np.float64).sum()),
        "instances": instances,
        "instances_mask_suppression": by_mask,
    }
    (HERE / "golden.json").write_text(json.dumps(golden, indent=1) + "\n")
    for name, found in [("box", instances), ("mask", by_mask)]:
        print(f"{name} suppression: {len(found)} instances:", [(d["class"], round(d["score"], 3), len(d["pixels"])) for d in found])


if __name__ == "__main__":
    main()
