"""How well can a YOLO-seg mask be at all? The ceiling that the layout's 1/4-resolution
prototypes put on mask IoU, for each input size, on the held-out frames of data.py.

    python3 models/train/ceiling.py --data /tmp/logseg-data [--frames 120]

A YOLO-seg mask is sigmoid(coefficients . prototypes) on a grid of a quarter of the input's
size, upsampled bilinearly and cut to the box. The best such mask a network could produce for a
log is, at most, the true mask averaged over each grid cell (as a logit), upsampled the same way
and cut to the true box. This script measures that best mask's IoU with the true mask for every
held-out log the evaluation counts (64 pixels or more at 640x360), and prints the share of logs
it matches at IoU 0.5, 0.75 and 0.9: no model in that layout at that input size can recall more.

The cached frames are 640x360, so the 1280x768 row is the cache's masks on a grid of 1/2 of
them (the same 320x180 grid a 1280x720 frame would have at 1/4): an approximation, since the
true masks at 1280x720 are finer than the cache's.
"""

import argparse
import pathlib

import numpy as np
import torch
import torch.nn.functional as F

# Input size -> grid step on the 640x360 cache (the prototypes are at 1/4 of the input).
SIZES = {"320x192": 8, "640x384": 4, "1280x768 (approx.)": 2}
MIN_AREA = 64


def best_mask_ious(mask, frames, step):
    ious = []
    for i in frames:
        m = torch.from_numpy(mask[i].astype(np.int64))
        for k in torch.unique(m):
            if k == 0:
                continue
            g = (m == k).float()
            if g.sum() < MIN_AREA:
                continue
            # Pad to a multiple of the grid step (the letterbox adds rows).
            ph, pw = (-g.shape[0]) % step, (-g.shape[1]) % step
            gp = F.pad(g, (0, pw, 0, ph))
            cell = F.avg_pool2d(gp[None, None], step)
            logit = torch.logit(cell.clamp(1e-3, 1 - 1e-3))
            up = F.interpolate(logit, size=gp.shape, mode="bilinear", align_corners=False)[0, 0]
            up = up[: g.shape[0], : g.shape[1]]
            ys, xs = torch.nonzero(g, as_tuple=True)
            box = torch.zeros_like(g, dtype=torch.bool)
            box[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1] = True
            pred = (up > 0) & box
            truth = g > 0
            ious.append(float((pred & truth).sum()) / float((pred | truth).sum()))
    return np.array(ious)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=pathlib.Path, required=True)
    ap.add_argument("--set", default="test", help="test, sparse, dense or unorganized")
    ap.add_argument("--frames", type=int, default=None, help="every other frame up to this many (default: all)")
    args = ap.parse_args()
    d = np.load(args.data / f"{args.set}.npz")
    mask = d["mask"]
    n = len(mask) if args.frames is None else min(args.frames, len(mask))
    frames = range(0, n)
    print(f"{args.set}: {n} frames; the best mask a 1/4 prototype grid allows, per log")
    print(f"{'input':<20} {'logs':>5} {'IoU>=0.5':>9} {'IoU>=0.75':>10} {'IoU>=0.9':>9} {'mean IoU':>9}")
    for name, step in SIZES.items():
        ious = best_mask_ious(mask, frames, step)
        print(
            f"{name:<20} {len(ious):>5} {100 * (ious >= 0.5).mean():>8.1f}% {100 * (ious >= 0.75).mean():>9.1f}% "
            f"{100 * (ious >= 0.9).mean():>8.1f}% {ious.mean():>9.3f}"
        )


if __name__ == "__main__":
    main()
