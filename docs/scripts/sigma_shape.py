#!/usr/bin/env python3
"""Offline look at the shape of the fused method's errors against its sigmas.

Usage: python3 docs/scripts/sigma_shape.py WORLD.jsonl... [--scales 1,0.9,0.8]

Reads `loggrip-edge eval --estimates` lines (each file one world, so the logs of different
files are different logs) and, over the proposable fused candidates (machine frame):

- per axis, the shares within one and within two sigmas, each true log one draw, with the
  sigmas scaled by each of `--scales`: a normal error gives 68.3 / 95.4 %, so errors with
  heavier tails give more within one and fewer within two, and no single scale serves both
  (logs are keyed by `true_log`, the world frame's match, where `loggrip-edge calibration`
  keys the machine frame's, so the two may differ by a log);
- the errors of the ends the model saw (`machine_end_error_m`): their RMS and the median of
  their size, which for a normal error is 0.674 of the RMS.

docs/evaluation.md ("Calibration") quotes its output.
"""
import collections
import json
import math
import statistics
import sys

# machine_error is (axial, radial, vertical); sigma is (radial, axial, vertical).
AXES = (("radial", 1, 0), ("axial", 0, 1), ("vertical", 2, 2))


def load(paths):
    per_log = collections.defaultdict(list)
    seen_end_errors = []
    for path in paths:
        try:
            f = open(path)
        except OSError as e:
            sys.exit(f"{path}: cannot read it ({e.strerror})")
        with f:
            for number, line in enumerate(f, 1):
                try:
                    d = json.loads(line)
                except json.JSONDecodeError as e:
                    sys.exit(f"{path}:{number}: not a JSON line ({e})")
                if d.get("method") != "fused" or not d.get("proposable"):
                    continue
                if d.get("machine_error") is None or not d.get("sigma"):
                    continue
                per_log[(path, d["true_log"])].append((d["machine_error"], d["sigma"]))
                ends = d.get("machine_end_error_m")
                if ends is not None:
                    for seen, error in zip(d.get("ends_seen", []), ends):
                        if seen:
                            seen_end_errors.append(error)
    return per_log, seen_end_errors


def share_by_log(per_log, error_index, sigma_index, k):
    shares = [
        sum(abs(error[error_index]) <= k * sigma[sigma_index] for error, sigma in rows)
        / len(rows)
        for rows in per_log.values()
    ]
    return 100.0 * sum(shares) / len(shares)


def main(argv):
    scales = [1.0, 0.9, 0.8]
    if "--scales" in argv:
        at = argv.index("--scales")
        try:
            scales = [float(x) for x in argv[at + 1].split(",")]
        except (IndexError, ValueError):
            sys.exit("--scales takes a comma-separated list of numbers, such as 1,0.9")
        del argv[at : at + 2]
    if not argv:
        sys.exit(__doc__)
    per_log, seen_end_errors = load(argv)
    if not per_log:
        sys.exit("no proposable fused candidates with errors in these files")
    estimates = sum(len(rows) for rows in per_log.values())
    print(f"{estimates} proposable estimates of {len(per_log)} logs; within one / two sigma by log")
    for name, error_index, sigma_index in AXES:
        cells = [
            f"x{scale:g}: {share_by_log(per_log, error_index, sigma_index, scale):.1f}"
            f" / {share_by_log(per_log, error_index, sigma_index, 2 * scale):.1f} %"
            for scale in scales
        ]
        print(f"  {name:8} " + "   ".join(cells))
    if seen_end_errors:
        rms = math.sqrt(sum(e * e for e in seen_end_errors) / len(seen_end_errors))
        median = statistics.median(abs(e) for e in seen_end_errors)
        print(
            f"seen ends: {len(seen_end_errors)}, RMS {rms:.3f} m, median size {median:.3f} m"
            f" ({median / rms:.2f} of the RMS; 0.67 for a normal error)"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
