#!/usr/bin/env python3
"""Merge `joyra eval` results files of disjoint task lists (e.g. two halves run side by side)
into the figures of the table's "Avg." column: the mean of the tasks' success and score, and
the medians over every trial of the closest / starting / first-close distance to a grasp
site, and the share of trials with a grasp.

    python3 docs/tools/eval_merge.py runs/R/eval-easy-1/results.json runs/R/eval-easy-2/results.json

On one whole run's file it gives that run's own "Avg." figures back.
"""
import json
import statistics
import sys


def main(paths):
    tasks = []
    for p in paths:
        with open(p) as f:
            tasks += json.load(f)["tasks"]
    if not tasks:
        sys.exit("no tasks in " + ", ".join(paths))
    trials = [t for task in tasks for t in task["trials"]]

    def med(values):
        return statistics.median(values) if values else float("nan")

    closest = med([t["closest_grasp_cm"] for t in trials])
    start = med([t["start_grasp_cm"] for t in trials])
    first = med([t["first_close_grasp_cm"] for t in trials if t.get("first_close_grasp_cm") is not None])
    grasp = 100 * sum(1 for t in trials if t["grasps"] > 0) / len(trials)
    for task in tasks:
        print(f"{task['task']}: success {100 * task['success_rate']:.0f} %, score {100 * task['mean_score']:.0f} %")
    n = len(tasks)
    print(f"avg success {100 * sum(t['success_rate'] for t in tasks) / n:.1f} %, "
          f"avg score {100 * sum(t['mean_score'] for t in tasks) / n:.1f} %")
    print(f"closest {closest:.1f} / start {start:.1f} cm, first close {first:.1f} cm, trials with a grasp {grasp:.1f} %")


if __name__ == "__main__":
    main(sys.argv[1:])
