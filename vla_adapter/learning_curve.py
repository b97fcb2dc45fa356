"""Success against training step: every saved checkpoint of one run, evaluated on the same episodes.

    vla-adapter eval --checkpoint outputs/libero_flow_inn/checkpoints --suite libero_object \
        --episodes-per-task 5 --first-episode 25 --steps 1 --out outputs/curve

``--checkpoint`` naming a run's ``checkpoints/`` folder (or the run folder) evaluates each ``step-N/policy``
into ``<out>/step-N/`` (each resumable, as a single evaluation is) and writes ``<out>/learning_curve.md``,
``.csv`` and ``.png``: success with its 95% Wilson interval per training step and inference step count.
"""

from __future__ import annotations

import csv
from pathlib import Path


def run_checkpoints(path: str | Path) -> list[tuple[int, Path]]:
    """(training step, policy folder) of every ``step-N/policy`` under a run or its ``checkpoints/``; [] if none."""
    root = Path(path)
    if (root / "checkpoints").is_dir():
        root = root / "checkpoints"
    found = []
    for d in root.glob("step-*"):
        if (d / "policy").is_dir() and d.name[5:].isdigit():
            found.append((int(d.name[5:]), d / "policy"))
    return sorted(found)


def write_curve(rows: list[dict], out_dir: str | Path) -> tuple[Path, Path, Path]:
    """rows: summarize() rows with a ``train_step`` each -> learning_curve.md / .csv / .png in ``out_dir``."""
    out = Path(out_dir)
    rows = sorted(rows, key=lambda r: (r["suite"], r["num_steps"], r["train_step"]))
    csv_path = out / "learning_curve.csv"
    fields = ["suite", "head", "num_steps", "train_step", "episodes", "successes", "success_rate", "ci95_low",
              "ci95_high"]  # fmt: skip
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        "# Success against training step",
        "",
        "| suite | head | inference steps | training step | success | 95% interval | episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['suite']} | {r['head']} | {r['num_steps']} | {r['train_step']} | "
            f"{100 * r['success_rate']:.0f}% ({r['successes']}/{r['episodes']}) | "
            f"[{100 * r['ci95_low']:.0f}, {100 * r['ci95_high']:.0f}] | {r['episodes']} |"
        )
    md = out / "learning_curve.md"
    md.write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in sorted({(r["suite"], r["head"], r["num_steps"]) for r in rows}):
        pts = [r for r in rows if (r["suite"], r["head"], r["num_steps"]) == key]
        x = [r["train_step"] for r in pts]
        y = [100 * r["success_rate"] for r in pts]
        low = [v - 100 * p["ci95_low"] for v, p in zip(y, pts, strict=True)]
        high = [100 * p["ci95_high"] - v for v, p in zip(y, pts, strict=True)]
        err = [low, high]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{key[1]}@{key[2]} {key[0]}")
    ax.set(xlabel="training step", ylabel="success (%)", ylim=(-2, 102), title="success against training step")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = out / "learning_curve.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return md, csv_path, png
