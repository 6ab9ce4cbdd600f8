#!/usr/bin/env python3
"""Offline look at the fused method's sigmas per true log, from `eval --estimates` lines.

Usage: python3 docs/scripts/calibration_logs.py WORLD.jsonl... [--min-grips N]

For the proposable fused candidates of the given files (each file one world, so the logs of
different files are different logs): how many logs have only 1-4 of them and how often those
fall within one sigma, and the shares within one sigma by estimate and by log (each log one
draw) when a track's grips before its N-th are left out (default 3, what the method does:
`SCATTER_MIN_GRIPS`). The grip count of a line is its place among its track's fused lines.
docs/evaluation.md ("Calibration") quotes its output for the 21 calibration worlds.
"""
import collections
import json
import sys


def what_went_wrong(line):
    """A proposable line's group: "large end wrong", "a seen end 10 cm off" (or more, along the
    axis), "ends right" (both seen, neither off) or "an end unseen"."""
    if line.get("large_end_wrong"):
        return "large end wrong"
    seen = line.get("ends_seen") or [False, False]
    ends = line.get("machine_end_error_m") or [0.0, 0.0]
    if any(s and abs(e) > 0.1 for s, e in zip(seen, ends)):
        return "a seen end 10 cm off"
    return "ends right" if all(seen) else "an end unseen"


def load(paths, min_grips, seen_end_errors=None, groups=None):
    """Rows (log key, (radial, axial, vertical) error, sigma) of the proposable candidates;
    when `seen_end_errors` is a list, the along-axis errors of the ends their model saw
    (`machine_end_error_m` where `ends_seen`) are appended to it, and when `groups` is a list,
    each row's `what_went_wrong` (one per row, in order)."""
    rows = []
    for path in paths:
        grips = collections.Counter()
        with open(path) as f:
            for number, line in enumerate(f, 1):
                try:
                    d = json.loads(line)
                except json.JSONDecodeError as e:
                    sys.exit(f"{path}:{number}: not a JSON line ({e})")
                if d.get("method") != "fused":
                    continue
                if "track" not in d:
                    sys.exit(f"{path}:{number}: a fused line without a track")
                grips[d["track"]] += 1
                if not d.get("proposable") or d.get("machine_error") is None:
                    continue
                if grips[d["track"]] < min_grips:
                    continue
                axial, radial, vertical = d["machine_error"]
                rows.append(((path, d["true_log"]), (radial, axial, vertical), d["sigma"]))
                if groups is not None:
                    groups.append(what_went_wrong(d))
                ends = d.get("machine_end_error_m")
                if seen_end_errors is not None and ends is not None:
                    seen = d.get("ends_seen", [])
                    seen_end_errors.extend(e for s, e in zip(seen, ends) if s)
    return rows


def main(argv):
    min_grips = 3
    if "--min-grips" in argv:
        at = argv.index("--min-grips")
        min_grips = int(argv[at + 1])
        del argv[at : at + 2]
    if not argv:
        sys.exit(__doc__)
    rows = load(argv, min_grips)
    if not rows:
        sys.exit("no proposable fused candidates with truth in these files")
    per_log = collections.defaultdict(list)
    for log, error, sigma in rows:
        per_log[log].append([abs(e) <= s for e, s in zip(error, sigma)])
    def share(logs):
        return [100 * sum(sum(h[a] for h in hits) / len(hits) for hits in logs) / len(logs)
                for a in range(3)]
    by_estimate = [100 * sum(h[a] for hits in per_log.values() for h in hits) / len(rows)
                   for a in range(3)]
    few = [hits for hits in per_log.values() if len(hits) <= 4]
    print(f"{len(rows)} proposable estimates of {len(per_log)} logs (from each track's grip {min_grips} on)")
    print("within one sigma, radial / axial / vertical:")
    print("  by estimate: " + " / ".join(f"{x:.1f}" for x in by_estimate) + " %")
    print("  by log:      " + " / ".join(f"{x:.1f}" for x in share(list(per_log.values()))) + " %")
    if few:
        print(f"  the {len(few)} logs with 1-4 estimates, by log: "
              + " / ".join(f"{x:.1f}" for x in share(few)) + " %")


if __name__ == "__main__":
    main(sys.argv[1:])
