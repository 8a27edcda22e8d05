"""A run's picture from its results JSON: success with 95 % Wilson intervals, and the training-loss curves.

    python benchmarks/figures.py docs/learning_results.json      # writes docs/learning_results.png

Reads either kind of results: learning.py's (`policies`, success per task), transfer.py's (`rows`, one task).
learning.py and transfer.py call it at the end of a run, writing results.png beside results.json.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate: honest at small n and at 0 or n successes."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def render(results: dict, png: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")  # no display: a file only
    import matplotlib.pyplot as plt

    rows = results.get("policies") or results["rows"]
    groups = (
        [f"task {t}" for t in results["tasks"]]
        if "policies" in results
        else [f"task {results['settings']['task']}"]
    )
    curves = {name: r["loss_curve"] for name, r in rows.items() if r.get("loss_curve")}
    fig, axes = plt.subplots(1, 2 if curves else 1, figsize=(13 if curves else 7, 4.2), squeeze=False)
    bars = axes[0][0]
    width = 0.8 / len(rows)
    for i, (name, r) in enumerate(rows.items()):
        if "per_task" in r:  # per task, then overall
            counts = [r["per_task"][g.split()[1]] for g in groups]
            counts.append([sum(s for s, _ in counts), sum(n for _, n in counts)])
        else:
            counts = [[r["successes"], r["episodes"]]]
        rates = [s / n for s, n in counts]
        low, high = zip(*(wilson(s, n) for s, n in counts), strict=True)
        x = [g + (i - (len(rows) - 1) / 2) * width for g in range(len(counts))]
        errors = [
            [r - lo for r, lo in zip(rates, low, strict=True)],
            [hi - r for r, hi in zip(rates, high, strict=True)],
        ]
        bars.bar(x, rates, width, yerr=errors, capsize=3, label=name)
        for xi, (s, n) in zip(x, counts, strict=True):
            bars.text(xi, 0.01, f"{s}/{n}", ha="center", va="bottom", fontsize=7, rotation=90)
    labels = [*groups, "overall"] if "policies" in results else groups
    bars.set_xticks(range(len(labels)), labels)
    bars.set_ylim(0, 1)
    bars.set_ylabel("success rate (95 % Wilson interval)")
    bars.legend(fontsize=8)
    if curves:
        loss = axes[0][1]
        for name, curve in curves.items():
            steps, values = zip(*curve, strict=True)
            loss.plot(steps, values, label=name)
        loss.set_yscale("log")
        loss.set_xlabel("training step")
        loss.set_ylabel("lerobot-train loss (mean per log interval)")
        if "policies" in results:  # several policies, each with its own loss
            loss.set_title("each policy's own loss: compare shapes, not values", fontsize=9)
        loss.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


if __name__ == "__main__":
    path = Path(sys.argv[1])
    print(render(json.loads(path.read_text()), path.with_suffix(".png"), path.stem))
