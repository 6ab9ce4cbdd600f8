#!/usr/bin/env python3
"""Half widths of a log's silhouette as the fused method measures them (2nd to 98th
percentile across the line of sight), with and without the ground band, for a cylinder of
radius r resting on flat ground along x, seen from a camera `height` up and `distance` away.

Reproduces the figures of the unit test
`a_silhouette_clipped_by_the_ground_band_gives_the_whole_radius` (edge/src/grip/fused.rs)
and of docs/evaluation.md: python3 docs/scripts/silhouette_clip.py
"""
import numpy as np


def half_widths(height, distance, r, bands=(0.0, 0.06)):
    cam = np.array([0.0, -distance, height])
    centre = np.array([0.0, 0.0, r])
    sight = centre - cam
    across = np.cross([1.0, 0.0, 0.0], sight)
    across /= np.linalg.norm(across)
    t, h = [], []
    for theta in np.linspace(0.0, 2.0 * np.pi, 20000):
        n = np.array([0.0, np.cos(theta), np.sin(theta)])
        p = centre + r * n
        if n.dot(cam - p) > 0.0:  # faces the camera
            t.append((p - centre).dot(across))
            h.append(p[2])
    order = np.argsort(t)
    t, h = np.array(t)[order], np.array(h)[order]
    # Pixels cover the silhouette evenly across its width.
    tu = np.linspace(t.min(), t.max(), 5000)
    hu = np.interp(tu, t, h)
    out = []
    for band in bands:
        kept = tu[hu > band]
        lo, hi = np.quantile(kept, [0.02, 0.98])
        out.append((hi - lo) / 2.0)
    return out


if __name__ == "__main__":
    for height, distance, r in [(2.5, 5, 0.16), (2.5, 6, 0.16), (2.5, 8, 0.16), (2.5, 6, 0.10)]:
        whole, banded = half_widths(height, distance, r)
        print(
            f"{height} m up, {distance} m away, r {r}: half width {whole:.4f} m without the band, "
            f"{banded:.4f} m with the 6 cm band ({whole - banded:.4f} m less)"
        )
