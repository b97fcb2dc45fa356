"""Results: episode records summarised into success rates with Wilson intervals, tables, comparisons in words,
and plots; driven by the matrix config and the head registry.

    rows = summarize("eval/flow_inn"); write_tables(rows, "eval/flow_inn")   # one evaluation folder
    write_results(preset("full"), Path("eval/results"))                     # make eval's summary, from its episodes

``evaluate.py`` writes the episodes (``read_episodes`` reads them), ``matrix.py`` runs the jobs; everything that
turns episodes into what a reader sees is here.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vla_adapter.evaluate import EPISODES_FILE, read_episodes

if TYPE_CHECKING:
    from vla_adapter.matrix import MatrixConfig

HEADS = (
    "pi",
    "groot",
    "flow_inn",
    "maniflow",
    "meanflow",
    "diffusion",
    "l1",
)  # the tables' order; every registered head is in the matrix


def registered_heads() -> tuple:
    """Every registered head: those of ``HEADS`` in its order, then any other (a user's) by name."""
    from vla_adapter.heads import HEADS as REGISTERED

    return tuple(h for h in HEADS if h in REGISTERED) + tuple(sorted(set(REGISTERED) - set(HEADS)))


def default_steps(head: str) -> int | None:
    """The step count a head runs at unless told otherwise (its config's ``num_steps``: pi 10, groot 4, ...);
    None for a name not registered in this process."""
    from vla_adapter.heads import HEADS as REGISTERED

    if head not in REGISTERED:
        return None
    fields = {f.name: f.default for f in dataclasses.fields(REGISTERED[head].config_class)}
    return int(fields["num_steps"])


def head_steps(head: str, steps: tuple) -> tuple:
    """The step counts ``head`` is evaluated at: all of ``steps``, or only its default where steps change
    nothing (l1 decodes its chunk in one pass)."""
    from vla_adapter.heads import HEADS as REGISTERED

    cls = REGISTERED.get(head)
    return tuple(steps) if cls is None or cls.steps_matter else (default_steps(head),)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of a success rate (sensible at 0 and n successes, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))  # p inside, despite rounding


def summarize(out_dir: str | Path) -> list[dict]:
    """One row per (suite, head, num_steps): episodes, successes, success rate with its 95% Wilson interval,
    errors, mean and p95 policy latency per chunk (ms), and the backbone's share of that latency (the rest is
    the head's sampling loop and the normalizer)."""
    groups: dict[tuple, list[dict]] = {}
    for rec in read_episodes(out_dir):
        groups.setdefault((rec["suite"], rec["head"], rec["num_steps"]), []).append(rec)
    rows = []
    for (suite, head, n), recs in sorted(groups.items()):
        k = sum(bool(r["success"]) for r in recs)
        lo, hi = wilson_interval(k, len(recs))
        ms = [m for r in recs for m in r.get("policy_ms_per_chunk") or []]
        backbone = [m for r in recs for m in r.get("backbone_ms_per_chunk") or []]
        share = float(np.sum(backbone) / np.sum(ms)) if ms and len(backbone) == len(ms) else None
        rows.append({
            "suite": suite, "head": head, "num_steps": n, "episodes": len(recs), "successes": k,
            "success_rate": k / len(recs), "ci95_low": lo, "ci95_high": hi,
            "errors": sum(r.get("error") is not None for r in recs),
            "latency_ms_mean": float(np.mean(ms)) if ms else None,
            "latency_ms_p95": float(np.percentile(ms, 95)) if ms else None,
            "backbone_share": share,
        })  # fmt: skip
    return rows


def write_tables(rows: list[dict], out_dir: str | Path) -> tuple[Path, Path]:
    """``out_dir/summary.md`` and ``out_dir/summary.csv`` from ``summarize``'s rows."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "summary.csv", out / "summary.md"
    fields = list(rows[0]) if rows else ["suite", "head", "num_steps", "episodes", "successes", "success_rate"]
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)

    def ms(v) -> str:
        return "-" if v is None else f"{v:.1f}"

    def pct(v) -> str:
        return "-" if v is None else f"{100 * v:.0f}%"

    lines = [
        "| suite | head | steps | episodes | success (95% CI) | errors | latency/chunk mean ms | p95 ms "
        "| backbone share |",
        "|---|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        rate = f"{100 * r['success_rate']:.1f}% [{100 * r['ci95_low']:.1f}, {100 * r['ci95_high']:.1f}]"
        lines.append(
            f"| {r['suite']} | {r['head']} | {r['num_steps']} | {r['episodes']} | {rate} | {r['errors']} | "
            f"{ms(r['latency_ms_mean'])} | {ms(r['latency_ms_p95'])} | {pct(r.get('backbone_share'))} |"
        )
    md_path.write_text("\n".join(lines) + "\n")
    return md_path, csv_path


def interval_verdict(a: tuple, b: tuple, a_higher: bool | None = None) -> str:
    """What two 95% intervals ``(low, high)`` allow one to say, in the summaries' words; ``a_higher`` (whether
    a's rate is the higher) adds the direction when they separate."""
    if not (a[0] > b[1] or b[0] > a[1]):
        return "not distinguishable: the 95% intervals overlap"
    direction = "" if a_higher is None else f"{'higher' if a_higher else 'lower'}, and "
    return direction + "the 95% intervals do not overlap"


def compare(rows: list[dict]) -> list[str]:
    """The paper's comparisons, in words: flow_inn at 1 step against every other head at its default step
    count (pi 10, groot 4, l1 1), and each head whose steps matter at 1 step against itself at its default,
    saying whether the 95% intervals separate them."""
    by = {(r["suite"], r["head"], r["num_steps"]): r for r in rows}
    lines = []
    present = {r["head"] for r in rows}
    others = [h for h in HEADS if h in present and h != "flow_inn"] + sorted(present - set(HEADS))
    reference = {h: n for h in others if (n := default_steps(h)) is not None}
    pairs = [(("flow_inn", 1), (h, n)) for h, n in reference.items()]
    pairs += [((h, 1), (h, n)) for h, n in reference.items() if n != 1]
    for suite in sorted({r["suite"] for r in rows}):
        for (ha, na), (hb, nb) in pairs:
            a, b = by.get((suite, ha, na)), by.get((suite, hb, nb))
            if a is None or b is None:
                continue
            sa, sb = a["success_rate"], b["success_rate"]
            verdict = interval_verdict((a["ci95_low"], a["ci95_high"]), (b["ci95_low"], b["ci95_high"]), sa > sb)
            lat = ""
            if a.get("latency_ms_mean") and b.get("latency_ms_mean"):
                lat = f"; latency per chunk {a['latency_ms_mean'] / b['latency_ms_mean']:.2f}x"
            lines.append(
                f"- {suite}: {ha}@{na} {100 * sa:.0f}% ({a['successes']}/{a['episodes']}) vs {hb}@{nb} "
                f"{100 * sb:.0f}% ({b['successes']}/{b['episodes']}): {verdict}{lat}"
            )
    return lines


def reported_heads(cfg: MatrixConfig, out: Path) -> tuple:
    """The heads the summary covers: the config's and any other with episodes already in ``out`` (so
    ``--heads l1`` updates l1's cells and keeps the rest of the table), in the registry's order whichever
    subset ran (heads not registered in this process last, by name)."""
    found = {p.parent.name for s in cfg.suites for p in (out / s.name).glob(f"*/{EPISODES_FILE}")}
    wanted = set(cfg.heads) | found
    return tuple(h for h in HEADS if h in wanted) + tuple(sorted(wanted - set(HEADS)))


def collect_rows(cfg: MatrixConfig, out: Path) -> list[dict]:
    rows = []
    for s in cfg.suites:
        for h in reported_heads(cfg, out):
            for r in summarize(out / s.name / h):
                rows.append({**r, "suite": s.name})
    return rows


def per_task(cfg: MatrixConfig, out: Path) -> str:
    """A Markdown table per suite: successes / episodes of each task, one column per head@steps (shows which
    tasks every head solves or none does, and where they differ)."""
    parts = []
    for s in cfg.suites:
        cells: dict[tuple, list[bool]] = {}
        heads = reported_heads(cfg, out)
        for h in heads:
            for r in read_episodes(out / s.name / h):
                cells.setdefault((str(r["task"]), f"{h}@{r['num_steps']}"), []).append(bool(r["success"]))
        if not cells:
            continue
        with_episodes = {c for _, c in cells}  # a head not evaluated (yet) gets no columns
        cols = [c for h in heads for n in head_steps(h, cfg.steps) if (c := f"{h}@{n}") in with_episodes]
        tasks = sorted({t for t, _ in cells}, key=lambda t: (len(t), t))
        lines = [f"| {s.name} task | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
        for t in tasks:
            row = [f"{sum(v)}/{len(v)}" if (v := cells.get((t, c))) else "-" for c in cols]
            lines.append(f"| {t} | " + " | ".join(row) + " |")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def _entries_line(suite: str, a: str, cell_a: tuple, b: str, cell_b: tuple, direction: bool = False) -> str:
    """One verdict on two cells' entries into the column, each ``(entered, episodes, interval)``."""
    (ea, na, ia), (eb, nb, ib) = cell_a, cell_b
    verdict = interval_verdict(ia, ib, ea / na > eb / nb if direction else None)
    return f"- {suite}: {a} entered the column in {ea}/{na} episodes, {b} in {eb}/{nb}: {verdict}"


def sides_taken(cfg: MatrixConfig, out: Path) -> str:
    """Detour tasks (reach-around-v3): per head@steps, the episodes that succeeded passing the column on the left /
    on the right, that entered it, and that failed otherwise (time out). A head that keeps the demonstrated modes
    apart passes on both sides (when both were demonstrated) and never enters; one that averages them goes
    straight through. Then, in words, each head's 1-step entries against its default's (a one-step head: its most
    steps'), and against pi@1's and flow_inn@1's. '' when no episode records a side."""
    lines, verdicts, one_step = [], [], []
    for s in cfg.suites:
        at_one = {}  # head -> its 1-step (entered, episodes, interval)
        for h in reported_heads(cfg, out):
            cells: dict[int, list] = {}
            for r in read_episodes(out / s.name / h):
                if "side" in r:
                    cells.setdefault(r["num_steps"], []).append(r)
            entries = {}  # steps -> (entered, episodes, interval)
            for n, rs in sorted(cells.items()):
                won = [r for r in rs if r["success"]]
                left = sum(1 for r in won if r["side"] == "left")
                entered = sum(1 for r in rs if r.get("entered"))
                lo, hi = wilson_interval(entered, len(rs))
                entries[n] = (entered, len(rs), (lo, hi))
                other = len(rs) - len(won) - entered
                lines.append(f"| {s.name} | {h}@{n} | {left} | {len(won) - left} | {entered} | "
                             f"{100 * lo:.0f}-{100 * hi:.0f}% | {other} | {len(rs)} |")  # fmt: skip
            n_ref = default_steps(h)
            if n_ref == 1 and entries:  # a one-step head: against its most steps
                n_ref = max(entries)
            if n_ref not in (None, 1) and 1 in entries and n_ref in entries:  # averaging shows at 1 step
                verdicts.append(_entries_line(s.name, f"{h}@1", entries[1], f"{h}@{n_ref}", entries[n_ref]))
            if 1 in entries:
                at_one[h] = entries[1]
        for ref in ("pi", "flow_inn"):  # plain flow matching's one Euler step (the mean chunk), and the paper's head
            if ref not in at_one:
                continue
            for h, cell in at_one.items():
                if h != ref and not (ref == "flow_inn" and h == "pi"):
                    one_step.append(_entries_line(s.name, f"{h}@1", cell, f"{ref}@1", at_one[ref], direction=True))
    if not lines:
        return ""
    head = ("\n## Sides taken (detour tasks)\n\n| suite | head@steps | succeeded on the left | on the right | "
            "entered the column | entered, 95% interval | other failures | episodes |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|\n")  # fmt: skip
    tail = ("\nEntering the column is what averaging the two sides does; each head at 1 step against its default (a "
             "one-step head: against its most steps):\n\n"
            + "\n".join(verdicts) + "\n") if verdicts else ""  # fmt: skip
    if one_step:
        tail += ("\nWhich heads keep the sides apart at one step: each head@1 against pi@1 (plain flow matching's "
                 "one Euler step, an estimate of the mean chunk), then against flow_inn@1:\n\n"
                 + "\n".join(one_step) + "\n")  # fmt: skip
    return head + "\n".join(lines) + "\n" + tail


def plot(rows: list[dict], out: Path, heads: tuple = HEADS) -> list[Path]:
    """success_vs_steps.png (with the 95% intervals) and latency_vs_steps.png, one panel per suite, a line per
    head of ``heads`` (the matrix config's); a head evaluated at one step count only is a dashed level."""
    from vla_adapter.envs import rendering_defaults

    rendering_defaults()  # MPLCONFIGDIR inside the project
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = sorted({r["suite"] for r in rows})
    paths = []
    for name, key, ylabel in [
        ("success_vs_steps.png", "success_rate", "success rate (95% CI)"),
        ("latency_vs_steps.png", "latency_ms_mean", "policy latency per chunk (ms)"),
    ]:
        fig, axes = plt.subplots(1, len(suites), figsize=(5 * len(suites), 3.8), squeeze=False)
        for ax, suite in zip(axes[0], suites, strict=True):
            for head in heads:
                rs = [r for r in rows if r["suite"] == suite and r["head"] == head and r.get(key) is not None]
                rs.sort(key=lambda r: r["num_steps"])
                if not rs:
                    continue
                x = [r["num_steps"] for r in rs]
                y = [r[key] for r in rs]
                if key == "success_rate":
                    err = [[r[key] - r["ci95_low"] for r in rs], [r["ci95_high"] - r[key] for r in rs]]
                    color = ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=head)[0].get_color()
                    ax.set_ylim(-0.05, 1.05)
                else:
                    color = ax.plot(x, y, marker="o", label=head)[0].get_color()
                if len(rs) == 1:  # a one-pass head (l1): the same at any step count, drawn across
                    ax.axhline(y[0], color=color, linestyle="--", linewidth=0.8)
            ax.set_xscale("log")
            ax.set_xticks([1, 2, 4, 10], labels=["1", "2", "4", "10"])
            ax.set_xlabel("inference steps")
            ax.set_ylabel(ylabel)
            ax.set_title(suite)
            ax.grid(alpha=0.3)
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        paths.append(out / name)
    return paths


PAPER_TABLES = Path(__file__).resolve().parent / "paper_tables.md"


def write_results(cfg: MatrixConfig, out: Path) -> list[dict]:
    rows = collect_rows(cfg, out)
    md, _ = write_tables(rows, out)
    text = md.read_text()
    header = (
        "# Heads by inference step count (measured by `make eval` on this machine)\n\n"
        "Success rate with its 95% Wilson interval, over held-out starts; policy latency per predicted chunk "
        "(backbone + head, CPU, one thread per worker, two workers sharing the machine: compare latencies "
        "within one table only). Backbone share = the part of that latency spent in the VLM.\n\n"
    )
    setup = "\n".join(
        f"- {s.name}: recipe preset `{s.recipe}` {json.dumps(s.overrides)}; evaluated on `{s.eval_suite}`"
        f"{'' if s.tasks is None else f' tasks {s.tasks}'}, {s.episodes_per_task} episode(s) per task and step "
        f"count from start {s.first_episode}"
        f"{'' if s.eval_seed is None else f' of the benchmark seed {s.eval_seed} (demonstrations: seed {cfg.seed})'}"
        for s in cfg.suites
    )
    comparisons = compare(rows)
    body = header + text + "\n## Set-up\n\n" + setup + "\n\n## Successes per task\n\n" + per_task(cfg, out)
    body += sides_taken(cfg, out)
    body += "\n## What the intervals allow\n\n"
    body += ("\n".join(comparisons) if comparisons else "- nothing to compare yet") + "\n"
    body += "\nThe paper's own numbers (not measured here): [paper_tables.md](paper_tables.md).\n"
    md.write_text(body)
    shutil.copyfile(PAPER_TABLES, out / "paper_tables.md")
    if rows:
        plot(rows, out, reported_heads(cfg, out))
    return rows
