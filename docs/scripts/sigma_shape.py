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
  their size, which for a normal error is 0.674 of the RMS;
- along the axis, by what went wrong (`calibration_logs.what_went_wrong`: the large end taken
  for the small one, a seen end 10 cm or more off, both ends seen and right, an end unseen):
  the estimates and logs, the share within one sigma by log and the RMS of error and of sigma.

docs/evaluation.md ("The taper prior's sigma is the assortment's", "The axial sigma holds 68 %
of an error with two modes") quotes its output. The
rows are `calibration_logs.py`'s (every proposable line; `load`).
"""
import collections
import math
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from calibration_logs import load  # noqa: E402  (the same rows, one log key per file and log)

AXES = ("radial", "axial", "vertical")


def share_by_log(per_log, axis, k):
    shares = [
        sum(abs(error[axis]) <= k * sigma[axis] for error, sigma in rows) / len(rows)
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
    for path in argv:
        if not os.path.isfile(path):
            sys.exit(f"{path}: no such file")
    seen_end_errors, groups = [], []
    # Every proposable line: a candidate is proposable only from its track's third grip on.
    rows = load(argv, 1, seen_end_errors, groups)
    per_log = collections.defaultdict(list)
    for log, error, sigma in rows:
        per_log[log].append((error, sigma))
    if not per_log:
        sys.exit("no proposable fused candidates with errors in these files")
    estimates = sum(len(rows) for rows in per_log.values())
    print(f"{estimates} proposable estimates of {len(per_log)} logs; within one / two sigma by log")
    for axis, name in enumerate(AXES):
        cells = [
            f"x{scale:g}: {share_by_log(per_log, axis, scale):.1f}"
            f" / {share_by_log(per_log, axis, 2 * scale):.1f} %"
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
    print("along the axis, by what went wrong:")
    for group in ("ends right", "a seen end 10 cm off", "large end wrong", "an end unseen"):
        members = [row for row, g in zip(rows, groups) if g == group]
        if not members:
            continue
        by_log = collections.defaultdict(list)
        for log, error, sigma in members:
            by_log[log].append((error, sigma))
        within = share_by_log(by_log, 1, 1.0)
        error_rms = math.sqrt(sum(e[1] ** 2 for _, e, _ in members) / len(members))
        sigma_rms = math.sqrt(sum(s[1] ** 2 for _, _, s in members) / len(members))
        print(
            f"  {group:21} {len(members):5} of {len(by_log):3} logs: {within:.1f} % within one"
            f" sigma by log, RMS error {error_rms:.3f} m under RMS sigma {sigma_rms:.3f} m"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
