"""Compare every TensorBoard scalar of two training runs at every iteration (perf/* timings aside).

    python benchmarks/compare_logs.py RUN_A RUN_B

Prints one JSON line: the tags and iterations compared, and every difference found. Exit code 1 when
the runs differ, so a refactoring that was meant to change nothing can be checked in one command.
"""

from __future__ import annotations

import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def scalars(run_dir: str) -> dict[str, dict[int, float]]:
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag.lstrip("/"): {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


def compare(a: str, b: str) -> dict:
    left, right = scalars(a), scalars(b)
    tags = sorted(t for t in set(left) | set(right) if not t.startswith("perf/"))
    differences = []
    values = 0
    for tag in tags:
        if tag not in left or tag not in right:
            differences.append({"tag": tag, "only_in": a if tag in left else b})
            continue
        if left[tag].keys() != right[tag].keys():
            differences.append({"tag": tag, "iterations": [sorted(left[tag]), sorted(right[tag])]})
            continue
        for step, value in left[tag].items():
            values += 1
            other = right[tag][step]
            if value != other and not (value != value and other != other):  # NaN equals NaN here
                differences.append({"tag": tag, "iteration": step, "values": [value, other]})
    iterations = max((max(v) + 1 for v in left.values() if v), default=0)
    return {"tags": len(tags), "iterations": iterations, "values_compared": values,
            "identical": not differences, "differences": differences[:20], "num_differences": len(differences)}


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python benchmarks/compare_logs.py RUN_A RUN_B")
    result = compare(sys.argv[1], sys.argv[2])
    print(json.dumps(result))
    sys.exit(0 if result["identical"] else 1)
