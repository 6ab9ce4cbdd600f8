"""Trains logseg, a small YOLO-seg-style instance segmentation network for logs, from scratch on
simulator renders (models/train/data.py), exports it to ONNX in the layout of models/README.md,
and reports COCO-style mask metrics.

    python3 models/train/train.py --data /tmp/logseg-data --out models/logseg-v1.onnx \
        [--minutes 50] [--seed 1]

The network (about 1.3 M parameters, input 640x384: a 1280x720 frame at half size): a strided
convolutional backbone to 1/64, a top-down neck back to 1/8, per cell of the 1/8 grid (80x48 =
3840 candidates) a box (distances to its four sides), a log score and 32 mask coefficients; 32
mask prototypes at 1/4 (160x96) from the 1/8 features and the 1/4 backbone stage.

Training runs on 384x256 crops of pictures scaled by 0.45-1.15 (the network is fully
convolutional; scaled down, whole near logs fit a crop; scaled up, logs are cut by its border),
80 % of a batch frames that show logs. A cell is positive for the log that covers most of it (at
least a quarter, and every log gets its best cell). Losses: quality focal loss on the scores
(a positive's target is 0.5 + 0.5 IoU of its box, so the best-placed candidate ranks first),
GIoU + L1 on the boxes with every log weighted the same, mask BCE inside the true box for at
most 8 positives a log. Augmentation: flips, scale and crop, brightness, contrast, colour
balance, blur, sensor noise. Evaluation decodes as the edge does, with mask suppression.
Deterministic for a seed on one thread count, up to the CPU's float order.
"""

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# The exported input: the 640x360 cache letterboxed with 12 grey rows above and below (a
# 1280x720 frame scaled by 1/2).
IN_W, IN_H = 640, 384
PIC_H = 360
# Training runs on crops of the input-scale picture (the network is fully convolutional).
CROP_W, CROP_H = 384, 256
STRIDE = 8
COEF = 32
PAD = 114.0 / 255.0
# Mask NMS: at most this many candidates (best first) are compared.
NMS_CANDIDATES = 300


def cbs(cin, cout, k=3, s=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout), nn.SiLU()
    )


class LogSeg(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = cbs(3, 16, 3, 2)  # 1/2
        self.s2 = nn.Sequential(cbs(16, 32, 3, 2), cbs(32, 32))  # 1/4
        self.s3 = nn.Sequential(cbs(32, 64, 3, 2), cbs(64, 64))  # 1/8
        self.s4 = nn.Sequential(cbs(64, 96, 3, 2), cbs(96, 96))  # 1/16
        self.s5 = nn.Sequential(cbs(96, 128, 3, 2), cbs(128, 128))  # 1/32
        self.s6 = nn.Sequential(cbs(128, 160, 3, 2), cbs(160, 160))  # 1/64: a whole near log in view
        self.n5 = nn.Sequential(cbs(288, 128, 1), cbs(128, 128))
        self.n4 = nn.Sequential(cbs(224, 96, 1), cbs(96, 96))
        self.n3 = nn.Sequential(cbs(160, 64, 1), cbs(64, 64))
        self.box = nn.Sequential(cbs(64, 64), nn.Conv2d(64, 4, 1))
        self.cls = nn.Sequential(cbs(64, 64), nn.Conv2d(64, 1, 1))
        self.coef = nn.Conv2d(64, COEF, 1)
        self.proto = nn.Sequential(cbs(96, 48, 1), cbs(48, 48), nn.Conv2d(48, COEF, 1))
        nn.init.constant_(self.cls[1].bias, -4.0)

    def features(self, x):
        x2 = self.s2(self.stem(x))
        x3 = self.s3(x2)
        x4 = self.s4(x3)
        x5 = self.s5(x4)
        x6 = self.s6(x5)
        up = lambda t: F.interpolate(t, scale_factor=2.0, mode="nearest")  # noqa: E731
        p5 = self.n5(torch.cat([up(x6), x5], 1))
        p4 = self.n4(torch.cat([up(p5), x4], 1))
        p3 = self.n3(torch.cat([up(p4), x3], 1))
        protos = self.proto(torch.cat([up(p3), x2], 1))
        return self.box(p3), self.cls(p3), self.coef(p3), protos

    def forward(self, x):
        return self.features(x)


def ltrb(box_raw):
    return F.softplus(box_raw) * (4.0 * STRIDE)


def grid(gh, gw):
    gy, gx = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
    return (gx.float() + 0.5) * STRIDE, (gy.float() + 0.5) * STRIDE


class Exported(nn.Module):
    """The YOLO-seg layout: output0 [1, 4 + 1 + 32, N] (cx, cy, w, h, score, coefficients),
    output1 [1, 32, H/4, W/4]."""

    def __init__(self, net):
        super().__init__()
        self.net = net
        cx, cy = grid(IN_H // STRIDE, IN_W // STRIDE)
        self.register_buffer("cx", cx.reshape(1, 1, -1))
        self.register_buffer("cy", cy.reshape(1, 1, -1))

    def forward(self, images):
        box_raw, cls, coef, protos = self.net(images)
        d = ltrb(box_raw).flatten(2)
        l, t, r, b = d[:, 0:1], d[:, 1:2], d[:, 2:3], d[:, 3:4]
        cx = self.cx + (r - l) / 2
        cy = self.cy + (b - t) / 2
        out0 = torch.cat([cx, cy, l + r, t + b, torch.sigmoid(cls.flatten(2)), coef.flatten(2)], 1)
        return out0, protos


# ---- data -----------------------------------------------------------------------------------


def letterbox_batch(rgb, mask):
    """uint8 [B, 360, 640, 3] / uint16 [B, 360, 640] -> float [B, 3, IN_H, IN_W] / long ids: the
    picture scaled to IN_W wide (at 640, as it is), grey rows above and below."""
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0
    m = torch.from_numpy(mask.astype(np.int64))
    pic_h = round(PIC_H * IN_W / 640)
    if IN_W != 640:
        x = F.interpolate(x, size=(pic_h, IN_W), mode="bilinear", align_corners=False, antialias=True)
        m = F.interpolate(m[:, None].float(), size=(pic_h, IN_W), mode="nearest")[:, 0].long()
    top = (IN_H - pic_h) // 2
    x = F.pad(x, (0, 0, top, IN_H - pic_h - top), value=PAD)
    m = F.pad(m, (0, 0, top, IN_H - pic_h - top), value=0)
    return x, m


def crop_batch(rgb, mask, gen):
    """Training samples: each picture flipped or not, scaled by 0.45-1.15 (the input's scale is
    1), and cropped to (or, when smaller, placed at random in) a CROP_W x CROP_H grey canvas;
    then photometric jitter, blur and sensor noise on the picture. Scaling down shows whole
    logs of every size, scaling up and cropping shows logs cut by the border."""
    b = len(rgb)
    x = torch.full((b, 3, CROP_H, CROP_W), PAD)
    m = torch.zeros((b, CROP_H, CROP_W), dtype=torch.long)
    valid = torch.zeros((b, 1, CROP_H, CROP_W))
    u = lambda lo, hi: float(torch.empty(1).uniform_(lo, hi, generator=gen))  # noqa: E731
    pick = lambda n: int(torch.randint(0, n + 1, (1,), generator=gen))  # noqa: E731
    for i in range(b):
        xi = torch.from_numpy(rgb[i]).permute(2, 0, 1).float()[None] / 255.0
        mi = torch.from_numpy(mask[i].astype(np.int64)).float()[None, None]
        if u(0, 1) < 0.5:
            xi, mi = xi.flip(3), mi.flip(3)
        s = u(0.45, 1.15)
        h, w = round(PIC_H * s), round(IN_W * s)
        xi = F.interpolate(xi, size=(h, w), mode="bilinear", align_corners=False, antialias=s < 1)
        mi = F.interpolate(mi, size=(h, w), mode="nearest")
        # Source window and destination offset along each axis.
        sx, dx, cw = (pick(w - CROP_W), 0, CROP_W) if w >= CROP_W else (0, pick(CROP_W - w), w)
        sy, dy, ch = (pick(h - CROP_H), 0, CROP_H) if h >= CROP_H else (0, pick(CROP_H - h), h)
        x[i, :, dy : dy + ch, dx : dx + cw] = xi[0, :, sy : sy + ch, sx : sx + cw]
        m[i, dy : dy + ch, dx : dx + cw] = mi[0, 0, sy : sy + ch, sx : sx + cw].long()
        valid[i, :, dy : dy + ch, dx : dx + cw] = 1
    r = lambda lo, hi, *shape: torch.empty(*shape).uniform_(lo, hi, generator=gen)  # noqa: E731
    gain = r(0.55, 1.5, b, 1, 1, 1)
    balance = r(0.85, 1.15, b, 3, 1, 1)
    contrast = r(0.7, 1.3, b, 1, 1, 1)
    mean = (x * valid).sum(dim=(1, 2, 3), keepdim=True) / (3 * valid.sum(dim=(1, 2, 3), keepdim=True))
    x = ((x - mean) * contrast + mean) * gain * balance
    if torch.rand(1, generator=gen) < 0.3:
        x = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, 1)
    x = x + torch.randn(x.shape, generator=gen) * r(0.0, 0.04, b, 1, 1, 1)
    x = x.clamp(0, 1) * valid + PAD * (1 - valid)
    return x, m


def targets(m):
    """Per 1/8 cell: the log id it is positive for (0 = none) and per id its box."""
    b, gh, gw = m.shape[0], m.shape[1] // STRIDE, m.shape[2] // STRIDE
    assign = torch.zeros(b, gh, gw, dtype=torch.long)
    boxes = []
    for i in range(b):
        ids = torch.unique(m[i])
        ids = ids[ids > 0]
        bx = {}
        if len(ids) == 0:
            boxes.append(bx)
            continue
        onehot = (m[i][None] == ids[:, None, None]).float()
        cover = F.avg_pool2d(onehot[:, None], STRIDE)[:, 0]  # [K, GH, GW]
        best, arg = cover.max(0)
        cell = torch.where(best >= 0.25, ids[arg], torch.zeros_like(arg))
        for k, idv in enumerate(ids.tolist()):
            ys, xs = torch.nonzero(onehot[k], as_tuple=True)
            if len(xs) < 16:
                cell[cell == idv] = 0
                continue
            flat = int(cover[k].flatten().argmax())
            cell.view(-1)[flat] = idv
            bx[idv] = torch.tensor([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=torch.float32)
        assign[i] = cell
        boxes.append(bx)
    return assign, boxes


def giou(a, b):
    ix = (torch.min(a[:, 2], b[:, 2]) - torch.max(a[:, 0], b[:, 0])).clamp(min=0)
    iy = (torch.min(a[:, 3], b[:, 3]) - torch.max(a[:, 1], b[:, 1])).clamp(min=0)
    inter = ix * iy
    area = lambda r: (r[:, 2] - r[:, 0]).clamp(min=0) * (r[:, 3] - r[:, 1]).clamp(min=0)  # noqa: E731
    union = area(a) + area(b) - inter + 1e-6
    cw = torch.max(a[:, 2], b[:, 2]) - torch.min(a[:, 0], b[:, 0])
    ch = torch.max(a[:, 3], b[:, 3]) - torch.min(a[:, 1], b[:, 1])
    hull = cw * ch + 1e-6
    return inter / union - (hull - union) / hull


def loss_fn(net, x, m):
    box_raw, cls, coef, protos = net(x)
    gx, gy = grid(box_raw.shape[2], box_raw.shape[3])
    ph, pw = protos.shape[2], protos.shape[3]
    assign, boxes = targets(m)
    pos = assign > 0
    npos = max(int(pos.sum()), 1)
    logit = cls[:, 0]
    tgt = pos.float()
    l_box = x.new_zeros(())
    l_mask = x.new_zeros(())
    if pos.any():
        d = ltrb(box_raw).permute(0, 2, 3, 1)  # [B, GH, GW, 4]
        bi, yi, xi = torch.nonzero(pos, as_tuple=True)
        cx, cy = gx[yi, xi], gy[yi, xi]
        dd = d[bi, yi, xi]
        pred = torch.stack([cx - dd[:, 0], cy - dd[:, 1], cx + dd[:, 2], cy + dd[:, 3]], 1)
        ids = assign[bi, yi, xi]
        tb = torch.stack([boxes[int(b)][int(k)] for b, k in zip(bi, ids)])
        g = giou(pred, tb)
        # Every log weighs the same in the box loss, however many cells it covers.
        key = bi * 65536 + ids
        _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
        w = 1.0 / counts[inverse].float()
        w = w / w.sum()
        l_box = ((1 - g) * w).sum() + 0.02 * ((pred - tb).abs().mean(1) * w).sum()
        # The score of a positive learns the quality of its box (quality focal loss): the
        # best-placed candidate of a log ranks first.
        with torch.no_grad():
            quality = (0.5 + 0.5 * g.clamp(min=0)).clamp(max=1)
        tgt = tgt.clone()
        tgt[bi, yi, xi] = quality
        # Masks at 1/4: coefficients x prototypes, BCE inside the true box; at most 8
        # positives a log and 384 a batch, so thin and small logs are learnt as well as big ones.
        order = torch.randperm(len(bi))
        rank = torch.zeros(len(bi), dtype=torch.long)
        seen = {}
        for j in order.tolist():
            k = int(key[j])
            rank[j] = seen.get(k, 0)
            seen[k] = rank[j] + 1
        pick = order[(rank[order] < 8)][:384]
        bi, yi, xi, ids, tb = bi[pick], yi[pick], xi[pick], ids[pick], tb[pick]
        m4 = F.interpolate(m[:, None].float(), size=(ph, pw), mode="nearest")[:, 0].long()
        c = coef.permute(0, 2, 3, 1)[bi, yi, xi]  # [P, 32]
        pr = protos[bi]  # [P, 32, PH, PW]
        logits = torch.einsum("pc,pchw->phw", c, pr)
        target = (m4[bi] == ids[:, None, None]).float()
        ys = torch.arange(ph).float()[None, :, None] * 4 + 2
        xs = torch.arange(pw).float()[None, None, :] * 4 + 2
        inside = (
            (xs >= tb[:, 0, None, None]) & (xs < tb[:, 2, None, None])
            & (ys >= tb[:, 1, None, None]) & (ys < tb[:, 3, None, None])
        ).float()
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        l_mask = ((bce * inside).sum((1, 2)) / inside.sum((1, 2)).clamp(min=1)).mean()
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, tgt, reduction="none")
    l_cls = ((tgt - p).abs() ** 2 * ce).sum() / npos
    return l_cls + 2.0 * l_box + 2.0 * l_mask, (l_cls.item(), l_box.item(), l_mask.item())


# ---- evaluation -----------------------------------------------------------------------------


def predict(exported, x, score_min=0.01, iou_nms=0.5, max_det=100, nms="mask"):
    """Instances per image: list of (score, bool mask [IN_H, IN_W]) after NMS, as the edge
    decodes (edge/src/segment/onnx.rs): the best NMS_CANDIDATES candidates above `score_min`,
    greedy NMS best first, by the IoU of the masks on the prototype grid (logit > 0 at the
    centres of the cells inside the box; a candidate with an empty mask there is dropped) or
    of the boxes; each kept mask upsampled bilinearly and cut to its box."""
    out0, protos = exported(x)
    results = []
    ph, pw = protos.shape[2], protos.shape[3]
    ys = torch.arange(IN_H).float()[:, None] + 0.5
    xs = torch.arange(IN_W).float()[None, :] + 0.5
    pys = ((torch.arange(ph).float() + 0.5) * IN_H / ph)[:, None]
    pxs = ((torch.arange(pw).float() + 0.5) * IN_W / pw)[None, :]
    for i in range(x.shape[0]):
        o = out0[i]
        score = o[4]
        keep = score >= score_min
        if not keep.any():
            results.append([])
            continue
        o = o[:, keep]
        o = o[:, torch.argsort(o[4], descending=True)[:NMS_CANDIDATES]]
        s = o[4]
        cx, cy, w, h = o[0], o[1], o[2], o[3]
        b = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
        if nms == "mask":
            logit = torch.einsum("ck,chw->khw", o[5:], protos[i])
            inside = (
                (pxs[None] >= b[:, 0, None, None]) & (pxs[None] < b[:, 2, None, None])
                & (pys[None] >= b[:, 1, None, None]) & (pys[None] < b[:, 3, None, None])
            )
            mk = ((logit > 0) & inside).flatten(1).float()
            inter = mk @ mk.T
            area = mk.sum(1)
            overlap = inter / (area[:, None] + area[None, :] - inter).clamp(min=1)
        else:
            area = torch.ones(len(s))
            ix = (torch.min(b[:, None, 2], b[None, :, 2]) - torch.max(b[:, None, 0], b[None, :, 0])).clamp(min=0)
            iy = (torch.min(b[:, None, 3], b[None, :, 3]) - torch.max(b[:, None, 1], b[None, :, 1])).clamp(min=0)
            box_area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
            inter = ix * iy
            overlap = inter / (box_area[:, None] + box_area[None, :] - inter).clamp(min=1e-6)
        kept = []
        for j in range(len(s)):
            if len(kept) == max_det:
                break
            if area[j] == 0 or any(float(overlap[j, k]) > iou_nms for k in kept):
                continue
            kept.append(j)
        inst = []
        for j in kept:
            logits = torch.einsum("c,chw->hw", o[5:, j], protos[i])[None, None]
            up = F.interpolate(logits, size=(IN_H, IN_W), mode="bilinear", align_corners=False)[0, 0]
            bx = b[j]
            inside = (xs >= bx[0]) & (xs < bx[2]) & (ys >= bx[1]) & (ys < bx[3])
            mk = (up > 0) & inside
            if mk.any():
                inst.append((float(s[j]), mk))
        results.append(inst)
    return results


def mask_metrics(exported, rgb, mask, min_area=16, batch=8, iou_nms=0.5, nms="mask"):
    """COCO-style mask AP50, mAP@[.5:.95] (101-point interpolation) and recall at IoU 0.5, at the
    model's resolution (640x360 of picture). Logs under `min_area` pixels at 320x180 (4x that
    at 640x360) are ignored: neither a miss nor, when a prediction matches them, a false
    positive (the same logs as the evaluation of the first model at 320x192)."""
    thresholds = np.arange(0.5, 0.96, 0.05)
    records = {t: [] for t in thresholds}  # (score, is_tp)
    n_gt = 0
    for s in range(0, len(rgb), batch):
        x, m = letterbox_batch(rgb[s : s + batch], mask[s : s + batch])
        with torch.no_grad():
            preds = predict(exported, x, iou_nms=iou_nms, nms=nms)
        for i, inst in enumerate(preds):
            ids = torch.unique(m[i])
            ids = ids[ids > 0]
            gts = [(m[i] == k) for k in ids]
            small = [int(g.sum()) < min_area * (IN_W / 320) ** 2 for g in gts]
            n_gt += sum(1 for sm in small if not sm)
            ious = np.zeros((len(inst), len(gts)))
            for a, (_, pm) in enumerate(inst):
                for g, gm in enumerate(gts):
                    inter = int((pm & gm).sum())
                    if inter:
                        ious[a, g] = inter / int((pm | gm).sum())
            for t in thresholds:
                used = set()
                for a, (score, _) in enumerate(inst):
                    best, arg = 0.0, -1
                    for g in range(len(gts)):
                        if g not in used and ious[a, g] >= t and ious[a, g] > best:
                            best, arg = ious[a, g], g
                    if arg < 0:
                        records[t].append((score, 0))
                    elif small[arg]:
                        used.add(arg)
                    else:
                        used.add(arg)
                        records[t].append((score, 1))
    aps, recall50 = [], 0.0
    for t in thresholds:
        rec = sorted(records[t], key=lambda r: -r[0])
        tp = np.cumsum([r[1] for r in rec]) if rec else np.zeros(0)
        fp = np.cumsum([1 - r[1] for r in rec]) if rec else np.zeros(0)
        recall = tp / max(n_gt, 1)
        precision = tp / np.maximum(tp + fp, 1)
        for k in range(len(precision) - 2, -1, -1):
            precision[k] = max(precision[k], precision[k + 1])
        ap = 0.0
        for r in np.linspace(0, 1, 101):
            idx = np.searchsorted(recall, r, side="left")
            ap += precision[idx] if idx < len(precision) else 0.0
        aps.append(ap / 101)
        if abs(t - 0.5) < 1e-9:
            recall50 = float(recall[-1]) if len(recall) else 0.0
    return {
        "AP50": 100 * aps[0],
        "mAP": 100 * float(np.mean(aps)),
        "recall50": 100 * recall50,
        "logs": n_gt,
        "frames": len(rgb),
    }


# ---- main -----------------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=pathlib.Path, required=True)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("models/logseg-v1.onnx"))
    ap.add_argument("--minutes", type=float, default=50.0, help="training time budget")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--eval-only",
        action="store_true",
        help="no training, no export: evaluate the checkpoint beside --out (OUT.pt) and print the metrics",
    )
    ap.add_argument("--eval-nms-iou", type=float, default=0.5, help="NMS IoU of the evaluation")
    ap.add_argument(
        "--eval-nms", choices=["mask", "box"], default="mask", help="NMS by mask IoU (the edge's default) or box IoU"
    )
    ap.add_argument("--eval-min-area", type=int, default=16, help="logs smaller (pixels at 320x180) are ignored")
    ap.add_argument("--eval-frames", type=int, default=None, help="evaluate the first N frames of each set")
    ap.add_argument(
        "--export-at",
        default=None,
        metavar="WxH",
        help="with --eval-only: export the checkpoint's weights at another input size to --export-to, then stop",
    )
    ap.add_argument("--export-to", type=pathlib.Path, default=None)
    ap.add_argument(
        "--eval-at",
        default=None,
        metavar="WxH",
        help="with --eval-only: run the checkpoint's weights at another input size (e.g. 320x192)",
    )
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    train = np.load(args.data / "train.npz")
    # Only training reads the training frames (3 GB).
    rgb, mask = (train["rgb"], train["mask"]) if not (args.eval_only or args.export_at) else ([], [])
    net = LogSeg()
    ckpt = args.out.with_suffix(".pt")
    params = sum(p.numel() for p in net.parameters())
    print(f"logseg: {params / 1e6:.2f} M parameters, {len(rgb)} training frames", file=sys.stderr)
    log = {"parameters": params, "train_frames": int(len(rgb)), "seed": args.seed}
    if not args.eval_only:
        opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=5e-4)
        # Most frames of a drive show no log; a batch takes 80 % frames with logs.
        has_log = mask.reshape(len(mask), -1).max(1) > 0
        with_logs, without = np.flatnonzero(has_log), np.flatnonzero(~has_log)
        n_with = min(len(with_logs), round(0.8 * args.batch)) if len(without) else args.batch
        print(f"{len(with_logs)} frames with logs, {len(without)} without", file=sys.stderr)
        budget_s = args.minutes * 60
        start = time.time()
        step, epoch = 0, 0
        rng = np.random.default_rng(args.seed)
        net.train()
        done = False
        while not done:
            order = rng.permutation(with_logs)
            for s in range(0, len(order) - n_with + 1, n_with):
                elapsed = time.time() - start
                if elapsed > budget_s:
                    done = True
                    break
                frac = elapsed / budget_s
                lr = args.lr * (min(1.0, step / 100) * 0.5 * (1 + math.cos(math.pi * frac)))
                for g in opt.param_groups:
                    g["lr"] = lr
                idx = order[s : s + n_with]
                if n_with < args.batch:
                    idx = np.concatenate([idx, rng.choice(without, args.batch - n_with, replace=False)])
                idx = np.sort(idx)
                x, m = crop_batch(rgb[idx], mask[idx], gen)
                loss, parts = loss_fn(net, x, m)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                opt.step()
                step += 1
                if step % 20 == 0:
                    print(
                        f"\rstep {step} epoch {epoch} {elapsed / 60:.1f}/{args.minutes:.0f} min "
                        f"loss {float(loss.detach()):.3f} (cls {parts[0]:.3f} box {parts[1]:.3f} mask {parts[2]:.3f}) lr {lr:.2e}",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
            epoch += 1
        print(file=sys.stderr)
        log.update({"steps": step, "epochs": epoch, "train_minutes": (time.time() - start) / 60})
        torch.save(net.state_dict(), ckpt)
    else:
        net.load_state_dict(torch.load(ckpt))
    net.eval()
    if args.export_at:
        # The network is fully convolutional: only the candidate grid changes with the size.
        set_input_size(args.export_at)
        export(Exported(net).eval(), args.export_to)
        return
    if args.eval_at:
        set_input_size(args.eval_at)
    exported = Exported(net).eval()
    if not args.eval_only:
        export(exported, args.out)
    metrics = {}
    for name in ["test", "sparse", "dense", "unorganized"]:
        f = args.data / f"{name}.npz"
        if f.exists():
            d = np.load(f)
            n = args.eval_frames or len(d["rgb"])
            metrics[name] = mask_metrics(
                exported,
                d["rgb"][:n],
                d["mask"][:n],
                min_area=args.eval_min_area,
                iou_nms=args.eval_nms_iou,
                nms=args.eval_nms,
            )
            print(f"{name}: {json.dumps(metrics[name])}", file=sys.stderr)
    if args.eval_only:
        print(json.dumps(metrics, indent=1))
        return
    log["metrics"] = metrics
    args.out.with_suffix(".metrics.json").write_text(json.dumps(log, indent=1) + "\n")


def set_input_size(text):
    """The input size of the export or evaluation (the network is fully convolutional: only the
    candidate grid changes); W and H multiples of 64."""
    global IN_W, IN_H
    IN_W, IN_H = (int(v) for v in text.lower().split("x"))
    if IN_W % 64 or IN_H % 64:
        sys.exit(f"input size {text}: W and H must be multiples of 64")


def export(exported, path):
    torch.onnx.export(
        exported,
        (torch.zeros(1, 3, IN_H, IN_W),),
        str(path),
        input_names=["images"],
        output_names=["output0", "output1"],
        opset_version=17,
        dynamo=False,
    )
    print(f"exported {path} ({path.stat().st_size / 1e6:.2f} MB, input {IN_W}x{IN_H})", file=sys.stderr)


if __name__ == "__main__":
    main()
