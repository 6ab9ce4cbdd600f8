"""Training and test data for logseg: simulator scenes with wide variation, rendered by
`loggrip-edge sim export`, cached as arrays at 640x360.

    python3 models/train/data.py --out /tmp/logseg-data [--train-scenes 160] [--test-scenes 30]
        [--extra-train-scenes 80] [--train-frames-per-scene 12]

Each scene is a scenario file (docs/simulator.md, "Scenario files") drawn from a seeded RNG:
one of the three field layouts (sparse row, dense pile, unorganized random logs, with their log
count, spacing and sizes varied), camera height, tilt and side, sun direction and strength,
ground relief and surface (soil or forest floor), road or none, standing tree count. A scene
gives a few frames spread over its whole drive (12 for training, 8 for testing). Training
scenes use seeds from 1000 and 5000, held-out test scenes seeds from 900000 (other placements, sizes, textures and light), and the three
field scenarios themselves are exported as their own sets (`sparse`, `dense`, `unorganized`,
frames spread over each drive).

Output: one `.npz` per set (`rgb` uint8 [n, 360, 640, 3], `mask` uint16 [n, 360, 640], 0 =
background, k = log k) and `scenes/` with the scenario files.
"""

import argparse
import pathlib
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image

CACHE_W, CACHE_H = 640, 360


def scene_toml(rng, name, seed, frames):
    base = rng.choice(["sparse", "dense", "unorganized"], p=[0.35, 0.3, 0.35])
    lines = [
        f'base = "{base}"',
        f'name = "{name}"',
        f"seed = {seed}",
        f"frames = {frames}",
        "",
        "[camera]",
        f"tilt_rad = {rng.uniform(0.18, 0.62):.3f}",
        f"height_m = {rng.uniform(1.7, 3.2):.2f}",
        f'side = "{rng.choice(["left", "right"])}"',
        f"sway_rad = {rng.uniform(0.0, 0.04):.3f}",
        "",
        "[sun]",
        f"azimuth_rad = {rng.uniform(0, 6.283):.3f}",
        f"elevation_rad = {rng.uniform(0.12, 1.2):.3f}",
        f"strength = {rng.uniform(0.4, 3.0):.2f}",
        "",
        "[ground]",
        f"amplitude_m = {rng.choice([0.0, rng.uniform(0.02, 0.25)]):.3f}",
        f'surface = "{rng.choice(["soil", "forest"])}"',
        "",
        "[trees]",
        f"count = {int(rng.integers(0, 90))}",
        "",
        "[log_sizes]",
        f"large_diameter_m = [{rng.uniform(0.12, 0.2):.3f}, {rng.uniform(0.28, 0.48):.3f}]",
    ]
    if base == "sparse":
        lines += [
            "",
            "[logs]",
            'kind = "row"',
            f"count = {int(rng.integers(3, 9))}",
            "centre = [0.0, 0.0]",
            f"axis_yaw_rad = {rng.uniform(-0.3, 0.3):.3f}",
            f"spacing_m = {rng.uniform(0.5, 1.6):.2f}",
            f"jitter_m = {rng.uniform(0.0, 0.3):.2f}",
            f"jitter_yaw_rad = {rng.uniform(0.0, 0.35):.2f}",
        ]
    elif base == "unorganized":
        lines += [
            "",
            "[logs]",
            'kind = "random"',
            f"count = {int(rng.integers(6, 28))}",
            "min = [-8.0, -6.5]",
            "max = [8.0, 6.5]",
            f"min_gap_m = {rng.uniform(0.1, 0.6):.2f}",
        ]
    if rng.random() < 0.35:
        y = rng.uniform(-12.0, -5.0)
        lines += [
            "",
            "[road]",
            f"from = [-40.0, {y:.2f}]",
            f"to = [40.0, {y + rng.uniform(-2, 2):.2f}]",
            f"width_m = {rng.uniform(3.0, 6.0):.2f}",
        ]
    return "\n".join(lines) + "\n"


def export(binary, scenario, out, frames, seed=None):
    cmd = [binary, "sim", "export", "--scenario", str(scenario), "--out", str(out), "--quiet"]
    cmd += ["--frames", str(frames)]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def load_recording(directory):
    rgbs, masks = [], []
    rgb_list = [l.split()[1] for l in (directory / "rgb.txt").read_text().splitlines() if l and not l.startswith("#")]
    mask_list = [l.split()[1] for l in (directory / "mask.txt").read_text().splitlines() if l and not l.startswith("#")]
    for r, m in zip(rgb_list, mask_list):
        rgb = Image.open(directory / r).convert("RGB").resize((CACHE_W, CACHE_H), Image.BILINEAR)
        mask = Image.open(directory / m).resize((CACHE_W, CACHE_H), Image.NEAREST)
        rgbs.append(np.asarray(rgb, dtype=np.uint8))
        masks.append(np.asarray(mask, dtype=np.uint16))
    return rgbs, masks


def field_scenario(base, frames):
    """A field scenario with its frames spread over the whole drive."""
    return f'base = "{base}"\nname = "{base}-spread"\nframes = {frames}\n'


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--binary", default="target/release/loggrip-edge")
    ap.add_argument("--train-scenes", type=int, default=160)
    ap.add_argument("--test-scenes", type=int, default=30)
    ap.add_argument(
        "--extra-train-scenes",
        type=int,
        default=80,
        help="training scenes drawn after the test scenes (seeds from 5000), so the test set stays the same",
    )
    ap.add_argument("--frames-per-scene", type=int, default=8, help="frames of a test scene")
    ap.add_argument("--train-frames-per-scene", type=int, default=12)
    ap.add_argument("--field-frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    scenes = args.out / "scenes"
    scenes.mkdir(exist_ok=True)
    rng = np.random.default_rng(args.seed)
    # The order of the draws fixes each scene: training scenes, then the test scenes, then the
    # extra training scenes (the test set does not change with --extra-train-scenes).
    tf, vf = args.train_frames_per_scene, args.frames_per_scene
    draws = [("train", f"train-{i:04d}", 1000 + i, tf) for i in range(args.train_scenes)]
    draws += [("test", f"test-{i:04d}", 900000 + i, vf) for i in range(args.test_scenes)]
    draws += [("train", f"train-x{i:04d}", 5000 + i, tf) for i in range(args.extra_train_scenes)]
    frames = {"train": ([], []), "test": ([], [])}
    for k, (set_name, name, seed, n) in enumerate(draws):
        path = scenes / f"{name}.toml"
        path.write_text(scene_toml(rng, name, seed, n))
        with tempfile.TemporaryDirectory() as tmp:
            export(args.binary, path, tmp, n)
            r, m = load_recording(pathlib.Path(tmp))
        frames[set_name][0].extend(r)
        frames[set_name][1].extend(m)
        print(f"\rscene {k + 1}/{len(draws)} ({set_name})", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    for set_name, (rgbs, masks) in frames.items():
        np.savez(args.out / f"{set_name}.npz", rgb=np.stack(rgbs), mask=np.stack(masks))
        print(f"{set_name}: {len(rgbs)} frames", file=sys.stderr)
    for base in ["sparse", "dense", "unorganized"]:
        path = scenes / f"field-{base}.toml"
        path.write_text(field_scenario(base, args.field_frames))
        with tempfile.TemporaryDirectory() as tmp:
            export(args.binary, path, tmp, args.field_frames)
            r, m = load_recording(pathlib.Path(tmp))
        np.savez(args.out / f"{base}.npz", rgb=np.stack(r), mask=np.stack(m))
        print(f"{base}: {len(r)} frames", file=sys.stderr)


if __name__ == "__main__":
    main()
