#!/usr/bin/env python3
"""Which true log each fused proposal's model lies on, by its axis rather than its grip.

Usage: python3 docs/scripts/proposals_on_logs.py WORLD.jsonl LOGS.json [--min-error M]

WORLD.jsonl: `loggrip-edge eval --source sim:S --seed N --estimates WORLD.jsonl` lines.
LOGS.json: the same world's truth, from `loggrip-edge sim export --scenario S --seed N
--frames 1 --out DIR` (DIR/logs.json; the logs do not move before they are gripped).

The evaluation scores an estimate against the true log whose grip point is nearest. For each
fused proposal whose scored error across or up exceeds `--min-error` (default 0.1 m) this
prints the log it was scored against and the log whose axis passes nearest its model's axis
point (`grip_axis`): how far from that axis (m), and how far along that log from its centre of
gravity (m). A proposal near one log's axis but far from its centre of gravity was scored
against the wrong log; one near no axis is a fit across logs. docs/evaluation.md ("The taper
prior's sigma is the assortment's") quotes its output.
"""
import json
import math
import sys


def centre_of_gravity(log):
    """The frustum's centroid (world, m) and the unit axis from its small end to its large."""
    small, large = log["small_end"], log["large_end"]
    r1, r2 = 0.5 * log["small_diameter_m"], 0.5 * log["large_diameter_m"]
    from_small = (r1 * r1 + 2 * r1 * r2 + 3 * r2 * r2) / (4 * (r1 * r1 + r1 * r2 + r2 * r2))
    length = math.dist(small, large)
    axis = [(b - a) / length for a, b in zip(small, large)]
    return [a + from_small * (b - a) for a, b in zip(small, large)], axis


def on_log(point, log):
    """(distance from the log's axis line, signed distance along it from its centre of
    gravity), metres."""
    cog, axis = centre_of_gravity(log)
    offset = [p - c for p, c in zip(point, cog)]
    along = sum(o * a for o, a in zip(offset, axis))
    across = math.sqrt(max(sum(o * o for o in offset) - along * along, 0.0))
    return across, along


def main(argv):
    min_error = 0.1
    if "--min-error" in argv:
        at = argv.index("--min-error")
        try:
            min_error = float(argv[at + 1])
        except (IndexError, ValueError):
            sys.exit("--min-error takes a number of metres")
        del argv[at : at + 2]
    if len(argv) != 2:
        sys.exit(__doc__)
    estimates_path, logs_path = argv
    try:
        with open(logs_path) as f:
            truth = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        sys.exit(f"{logs_path}: not a logs.json ({e})")
    logs = truth["logs"] if isinstance(truth, dict) else truth
    try:
        f = open(estimates_path)
    except OSError as e:
        sys.exit(f"{estimates_path}: cannot read it ({e.strerror})")
    shown = 0
    with f:
        for number, line in enumerate(f, 1):
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                sys.exit(f"{estimates_path}:{number}: not a JSON line ({e})")
            if d.get("method") != "fused" or not d.get("proposed"):
                continue
            error = d.get("machine_error")
            if error is None or max(abs(error[1]), abs(error[2])) <= min_error:
                continue
            point = d["grip_axis"]
            nearest = min(logs, key=lambda log: on_log(point, log)[0])
            across, along = on_log(point, nearest)
            print(
                f"frame {d['frame']} track {d['track']}: scored against log {d['true_log']}"
                f" ({error[1]:+.3f} across, {error[2]:+.3f} up); its axis point"
                f" {across:.3f} m from log {nearest['id']}'s axis, {along:+.3f} m along it"
                f" from its centre of gravity"
            )
            shown += 1
    if shown == 0:
        print(f"no fused proposal more than {min_error} m off across or up")


if __name__ == "__main__":
    main(sys.argv[1:])
