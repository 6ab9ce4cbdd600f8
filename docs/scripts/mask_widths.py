#!/usr/bin/env python3
"""Widths of one log's mask from the trained model against its true mask, in slices along the
log, on one frame of a recording with truth (`loggrip-edge sim export`).

The model is run with ONNX Runtime as the edge runs it (models/README.md: letterboxed input,
`sigmoid(coefficients . prototypes) > 0.5` sampled bilinearly at each frame pixel's centre,
inside the instance's box); the instance that overlaps the log most is compared. Widths are the
2nd to 98th percentile across the true mask's main axis, in pixels, in eight slices from the
log's one end in the image to its other, and where the model's upper and lower edges lie against
the true ones (how far down the image; upper and lower across the log's main axis).

Reproduces the figures of docs/evaluation.md ("A mask pixel that sees past the log", "Masks
grown 12 pixels across a log"):

    loggrip-edge sim export --scenario unorganized --frames 80 --out /tmp/unorg80
    python3 docs/scripts/mask_widths.py /tmp/unorg80 79 11

Needs numpy, pillow and onnxruntime (pip).
"""
import argparse
import pathlib

import numpy as np
import onnxruntime as ort
from PIL import Image

MODEL = pathlib.Path(__file__).resolve().parents[2] / "models" / "logseg-v1.onnx"


def model_masks(rgb, model, min_score=0.4):
    """Yields (score, mask) for each candidate over `min_score`, without the edge's
    suppression: the caller compares the candidate that overlaps the log most."""
    height, width = rgb.shape[:2]
    session = ort.InferenceSession(str(model))
    inp = session.get_inputs()[0]
    _, _, in_h, in_w = inp.shape
    scale = min(in_w / width, in_h / height)
    new_w, new_h = round(width * scale), round(height * scale)
    off_x, off_y = (in_w - new_w) // 2, (in_h - new_h) // 2
    letterboxed = np.full((in_h, in_w, 3), 114 / 255, np.float32)
    resized = Image.fromarray(rgb).resize((new_w, new_h), Image.BILINEAR)
    letterboxed[off_y : off_y + new_h, off_x : off_x + new_w] = np.asarray(resized) / 255
    out0, out1 = session.run(None, {inp.name: letterboxed.transpose(2, 0, 1)[None]})
    out0, protos = out0[0], out1[0]
    classes = out0.shape[0] - 4 - 32
    scores = out0[4 : 4 + classes].max(0)
    # Frame pixel centres on the prototype grid (a quarter of the input's resolution).
    pu = ((np.arange(width) + 0.5) * scale + off_x) / 4 - 0.5
    pv = ((np.arange(height) + 0.5) * scale + off_y) / 4 - 0.5
    ph, pw = protos.shape[1:]
    u0 = np.clip(np.floor(pu).astype(int), 0, pw - 2)
    v0 = np.clip(np.floor(pv).astype(int), 0, ph - 2)
    fu = np.clip(pu - u0, 0, 1)[None]
    fv = np.clip(pv - v0, 0, 1)[:, None]
    for i in np.nonzero(scores > min_score)[0]:
        cx, cy, bw, bh = out0[:4, i]
        logit = np.tensordot(out0[4 + classes :, i], protos, 1)
        sampled = (
            logit[v0][:, u0] * (1 - fv) * (1 - fu)
            + logit[v0][:, u0 + 1] * (1 - fv) * fu
            + logit[v0 + 1][:, u0] * fv * (1 - fu)
            + logit[v0 + 1][:, u0 + 1] * fv * fu
        )
        x0, x1 = (cx - bw / 2 - off_x) / scale, (cx + bw / 2 - off_x) / scale
        y0, y1 = (cy - bh / 2 - off_y) / scale, (cy + bh / 2 - off_y) / scale
        in_box = np.zeros((height, width), bool)
        in_box[max(0, int(y0)) : int(y1) + 1, max(0, int(x0)) : int(x1) + 1] = True
        yield float(scores[i]), (sampled > 0) & in_box


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=pathlib.Path)
    parser.add_argument("frame", type=int)
    parser.add_argument("log", type=int, help="the log's id in logs.json / the truth masks")
    parser.add_argument("--model", type=pathlib.Path, default=MODEL)
    args = parser.parse_args()
    name = f"{args.frame:06d}.png"
    rgb = np.asarray(Image.open(args.recording / "rgb" / name).convert("RGB"))
    truth = np.asarray(Image.open(args.recording / "mask" / name)).astype(np.int64) == args.log
    if truth.sum() < 100:
        raise SystemExit(f"log {args.log} covers {truth.sum()} pixels of frame {args.frame}")
    best = max(
        model_masks(rgb, args.model),
        key=lambda sm: (sm[1] & truth).sum() / max(1, (sm[1] | truth).sum()),
    )
    score, mask = best
    both = (mask & truth).sum()
    print(
        f"frame {args.frame}, log {args.log}: model mask {mask.sum()} px (score {score:.2f}), "
        f"true {truth.sum()} px, recall {both / truth.sum():.3f}, "
        f"precision {both / max(1, mask.sum()):.3f}"
    )
    ys, xs = np.nonzero(truth)
    points = np.stack([xs, ys], 1).astype(float)
    centre = points.mean(0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    along_axis, across_axis = vt[0], vt[1]
    # Across the log pointing down the image, so its low side is the log's upper edge.
    if across_axis[1] < 0:
        across_axis = -across_axis

    def coordinates(m):
        ys, xs = np.nonzero(m)
        q = np.stack([xs, ys], 1).astype(float) - centre
        return q @ along_axis, q @ across_axis

    true_along, true_across = coordinates(truth)
    model_along, model_across = coordinates(mask)
    edges = np.linspace(true_along.min(), true_along.max(), 9)
    ends = [centre + along_axis * edges[0], centre + along_axis * edges[-1]]
    print(f"slices from image point {ends[0].round()} to {ends[1].round()} (u, v)")
    for k in range(8):
        sides = []
        for along, across in ((true_along, true_across), (model_along, model_across)):
            sel = (along >= edges[k]) & (along < edges[k + 1])
            sides.append(np.percentile(across[sel], [2, 98]) if sel.sum() > 20 else None)
        if sides[0] is None or sides[1] is None:
            print(f"slice {k}: too few pixels")
            continue
        (true_up, true_down), (model_up, model_down) = sides
        width = true_down - true_up, model_down - model_up
        print(
            f"slice {k}: true width {width[0]:5.1f} px, model {width[1]:5.1f} px, "
            f"difference {width[1] - width[0]:+5.1f} px; the model's upper edge "
            f"{model_up - true_up:+5.1f} px, lower edge {model_down - true_down:+5.1f} px "
            "(+: down the image)"
        )


if __name__ == "__main__":
    main()
