"""``make eval``: the heads compared by inference step count, from a clean checkout, on this machine's CPUs.

    vla-adapter eval-matrix --preset full     # make eval: Meta-World + libero_object (7 heads: 117 min on 2 cores)
    vla-adapter eval-matrix --preset quick    # make eval-quick: a small Meta-World matrix (7 heads: 22 min, 1 worker)
    vla-adapter eval-matrix --preset multimodal  # make eval-multimodal: reach-around-v3, two-strategy demos + control

For each suite of the preset: generate (or reuse) the scripted demonstrations, train (or reuse, or resume)
one checkpoint per head with the suite's recipe preset, evaluate each checkpoint at every step count (a head
whose steps change nothing, l1, at its one) on held-out starts (init states / positions from
``first_episode`` on, past those the demonstrations used, or a suite's ``eval_seed``: the positions of another
Meta-World benchmark seed), then write into ``--out``:

- ``summary.md`` / ``summary.csv``: success with its 95% Wilson interval, latency per chunk, backbone share,
  per (suite, head, steps), and what the intervals allow one to say (the comparisons the paper makes);
- ``success_vs_steps.png``, ``latency_vs_steps.png``;
- ``paper_tables.md``: the paper's published tables, labelled as not measured here;
- ``<suite>/<head>/episodes.jsonl`` (one line per episode; a rerun continues), ``matrix.json`` (the
  config, versions, wall times), ``logs/`` (each job's output);
- for a suite evaluated on a detour task (reach-around-v3): the sides its episodes took, in the summary, and
  ``<suite>/modes.png`` (each head's chunks sampled with several noises from one observation).

Checkpoints go to ``--runs`` (default ``outputs/eval_matrix``); a finished one is reused, an interrupted one
resumed, one trained with other settings refused (delete it, or pass another ``--runs``). Jobs run in
``--workers`` processes of one thread each (training and evaluating at once).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from vla_adapter import files
from vla_adapter.recipes import METAWORLD_TASKS
from vla_adapter.results import default_steps, head_steps, registered_heads, reported_heads, write_results


@dataclass
class SuiteSpec:
    """One suite of the matrix: how its checkpoints are trained and how they are evaluated."""

    name: str  # folder name in the results
    recipe: str  # recipes preset ('default' = libero_object, 'metaworld')
    overrides: dict = field(default_factory=dict)  # key=value overrides of the recipe (recipes.apply_override)
    eval_suite: str = "libero_object"  # the evaluator's suite
    tasks: list | None = None  # the evaluator's task ids (None = all)
    episodes_per_task: int = 1
    first_episode: int = 25  # held out: the generator used starts 0.. (a few per task)
    eval_seed: int | None = None  # the evaluator's seed (heads' noise, Meta-World's MT1 positions); None: the matrix's
    max_steps: int | None = None  # per episode (None = the suite's own limit; tests shorten it)


@dataclass
class MatrixConfig:
    suites: list[SuiteSpec]
    heads: tuple = field(default_factory=registered_heads)
    steps: tuple = (1, 2, 4, 10)
    workers: int = 2
    seed: int = 0
    run_suites: tuple | None = None  # names of the suites to train and evaluate (None = all); the summary keeps all


def check_suites(cfg: MatrixConfig, names: list[str]) -> tuple:
    """Suite names of ``cfg``, in the order given; one-line error for an unknown or repeated one."""
    known = [s.name for s in cfg.suites]
    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in known]
    if not names or bad or len(set(names)) != len(names):
        raise ValueError(f"--suites wants distinct suites of this preset ({', '.join(known)}), got {','.join(names)!r}")
    return tuple(names)


def preset(name: str) -> MatrixConfig:
    if name == "full":  # >= 50 held-out episodes in every cell: 13 of each Meta-World task, 5 of each LIBERO task
        return MatrixConfig(
            suites=[
                SuiteSpec("metaworld", "metaworld", {}, eval_suite="metaworld:" + ",".join(METAWORLD_TASKS),
                          episodes_per_task=13),
                SuiteSpec("libero_object", "default", {}, eval_suite="libero_object", episodes_per_task=5),
            ]
        )  # fmt: skip
    if name == "quick":
        tasks = ["reach-v3", "drawer-close-v3"]
        return MatrixConfig(
            suites=[
                SuiteSpec(
                    "metaworld", "metaworld",
                    {"data.suite": "metaworld:" + ",".join(tasks), "data.episodes_per_task": 5,
                     "train.max_steps": 1000, "train.save_every": 500},
                    eval_suite="metaworld:" + ",".join(tasks), episodes_per_task=2,
                )
            ]
        )  # fmt: skip
    if name == "multimodal":  # make eval-multimodal: a task where averaging the demonstrated strategies fails
        data = {"data.suite": "metaworld:reach-around-v3", "train.max_steps": 3000}
        # 50 episodes per cell, all held out: the 50 positions of another MT1 seed than the demonstrations'
        held_out = dict(eval_suite="metaworld:reach-around-v3", episodes_per_task=50, first_episode=0, eval_seed=1)
        return MatrixConfig(
            suites=[
                # 20 starts, each shown passing the column on the left and on the right: a head must pick a side
                SuiteSpec("reach_around", "metaworld",
                          {**data, "data.episodes_per_task": 40, "data.multimodal": True}, **held_out),
                # the control: the same 20 starts, always on the left, so a failure above is the modes', not
                # the task's
                SuiteSpec("reach_around_left", "metaworld", {**data, "data.episodes_per_task": 20}, **held_out),
            ]
        )  # fmt: skip
    raise ValueError(f"unknown eval-matrix preset {name!r}; presets: full, quick, multimodal")


def check_heads(heads: list[str]) -> tuple:
    """Registered head names, in the order given; one-line error for an unknown or repeated one."""
    from vla_adapter.heads import HEADS as REGISTERED
    from vla_adapter.heads import head_config

    heads = [h.strip() for h in heads if h.strip()]
    if not heads or len(set(heads)) != len(heads):
        raise ValueError(f"--heads wants distinct registered head names, got {','.join(heads)!r}")
    for h in heads:
        if h not in REGISTERED:
            head_config(h)  # raises the registry's one-line error (unknown head, the known ones)
    return tuple(heads)


# ---------------------------------------------------------------- jobs (each in its own worker process)
def recipe_config(spec: SuiteSpec, head: str, runs: Path, seed: int):
    from vla_adapter.recipes import apply_override
    from vla_adapter.recipes import preset as recipe_preset

    cfg = recipe_preset(spec.recipe, head)
    for key, value in spec.overrides.items():
        apply_override(cfg, key, value)
    apply_override(cfg, "train.output_dir", str(runs / f"{spec.name}_{head}"))
    if not cfg.train.feature_cache_dir:  # one cache per backbone and data set for every head (keyed, safe to share)
        apply_override(cfg, "train.feature_cache_dir", str(runs / "feature_cache"))
    apply_override(cfg, "train.seed", seed)
    apply_override(cfg, "policy.seed", seed)
    return cfg


SETTINGS_FILE = "matrix_settings.json"  # beside checkpoints/: the recipe settings the run was started with


def run_settings(cfg) -> dict:
    """What must match for a run folder to be reused or resumed (the whole recipe, less the resume flags and
    where the feature cache lives: a cache is found by its key, so its folder changes no result)."""
    return _comparable(dataclasses.asdict(cfg))


def _comparable(settings: dict) -> dict:
    for name in ("resume", "overwrite", "feature_cache_dir"):  # also out of files written before it was dropped
        settings["train"].pop(name, None)
    return json.loads(json.dumps(settings))  # tuples -> lists, as read back from the file


def check_run_folder(cfg) -> None:
    """One-line refusal when a run folder holds a run of other settings (before any heavy work)."""
    path = Path(cfg.train.output_dir) / SETTINGS_FILE
    if path.is_file() and _comparable(files.read_json(path)) != run_settings(cfg):
        raise ValueError(
            f"{cfg.train.output_dir} holds a run trained with other settings (see {path}); delete it, or pass "
            "another --runs folder"
        )


def _in_log(log: Path):
    """Redirects this process's stdout/stderr (file descriptors too, for C libraries) into ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "a", buffering=1)
    sys.stdout.flush(), sys.stderr.flush()
    os.dup2(f.fileno(), 1), os.dup2(f.fileno(), 2)
    sys.stdout = sys.stderr = f
    return f


def evaluation_seed(spec: SuiteSpec, seed: int) -> int:
    """The seed ``spec`` is evaluated with: its own ``eval_seed``, else the matrix's."""
    return seed if spec.eval_seed is None else spec.eval_seed


def check_held_out(spec: SuiteSpec, dataset, recipe) -> None:
    """One line, before any training, when a demonstration started where the evaluation will (LIBERO init
    states, Meta-World positions mod 50 of the same benchmark seed): the matrix's episodes must be held out."""
    from vla_adapter.recipes import describe_data

    data = describe_data(dataset, recipe)
    seed = evaluation_seed(spec, recipe.policy.seed)
    if spec.eval_suite.startswith("metaworld:") and data.get("generator_seed", 0) != seed:
        return  # other MT1 positions altogether
    wrap = 50 if spec.eval_suite.startswith("metaworld:") else None
    starts = {i % wrap if wrap else i for i in range(spec.first_episode, spec.first_episode + spec.episodes_per_task)}
    for task, used in data.get("train_starts", {}).items():
        if starts & set(used):
            raise ValueError(f"{spec.name}: the demonstrations of {task} used starts {sorted(starts & set(used))}, "
                             f"which the evaluation (from {spec.first_episode}) would reuse: not held out")  # fmt: skip


def check_result_folders(cfg: MatrixConfig, out: Path) -> None:
    """One line, before any training, when a head's folder in ``out`` (the summary reports every one it finds)
    holds episodes evaluated with another seed or step limit than this preset's suite: an older preset's
    results would be mixed into the tables, or its evaluation refused after hours of training."""
    from vla_adapter.evaluate import SETTINGS_FILE as EVAL_SETTINGS
    from vla_adapter.evaluate import settings_diff

    for s in cfg.suites:
        want = {"seed": evaluation_seed(s, cfg.seed), "max_steps": s.max_steps}
        for path in sorted((out / s.name).glob(f"*/{EVAL_SETTINGS}")):
            diff = settings_diff(files.read_json(path), want)
            if diff:
                raise ValueError(f"{path.parent} holds episodes of other settings ({diff}): pass another --out, "
                                 "or move it away")  # fmt: skip


def train_job(spec: SuiteSpec, head: str, runs: str, seed: int, log: str) -> dict:
    """Trains (or reuses / resumes) one checkpoint; returns its policy folder and the wall time."""
    _in_log(Path(log))
    import torch

    torch.set_num_threads(1)
    from vla_adapter import checkpoint as ckpt
    from vla_adapter.recipes import apply_override, run

    cfg = recipe_config(spec, head, Path(runs), seed)
    check_run_folder(cfg)
    settings = Path(cfg.train.output_dir) / SETTINGS_FILE
    settings.parent.mkdir(parents=True, exist_ok=True)
    settings.write_text(json.dumps(run_settings(cfg), indent=2) + "\n")
    root = Path(cfg.train.output_dir) / "checkpoints"
    latest = ckpt.latest_checkpoint(root) if root.is_dir() else None
    if latest is not None:
        apply_override(cfg, "train.resume", True)  # finished: returns at once; interrupted: continues
    finished = (latest is not None and ckpt.damage(latest) is None
                and files.read_json(latest / "state.json").get("step", 0) >= cfg.train.max_steps)  # fmt: skip
    t0 = time.perf_counter()
    last = run(cfg)
    return {"checkpoint": str(Path(last) / "policy"), "train_s": round(time.perf_counter() - t0, 1), "reused": finished}


def eval_job(spec: SuiteSpec, head: str, checkpoint: str, steps: tuple, seed: int, out: str, log: str) -> dict:
    _in_log(Path(log))
    import torch

    torch.set_num_threads(1)
    from vla_adapter.evaluate import EvalConfig, evaluate, read_episodes

    data = recipe_config(spec, head, Path("."), seed).data
    t0 = time.perf_counter()
    cfg = EvalConfig(
        tasks=spec.tasks, episodes_per_task=spec.episodes_per_task, steps=list(steps), out_dir=out,
        seed=evaluation_seed(spec, seed),
        first_episode=spec.first_episode, max_steps=spec.max_steps, resolution=data.resolution,
        fast_render=data.fast_render,
    )  # fmt: skip
    before = read_episodes(out)
    recs = evaluate(checkpoint, spec.eval_suite, cfg)  # a retried episode's record replaces the old one
    reused = bool(before) and recs == before
    return {"episodes": len(recs), "eval_s": round(time.perf_counter() - t0, 1), "reused": reused}


# ---------------------------------------------------------------- the matrix
def run_matrix(cfg: MatrixConfig, out: str | Path, runs: str | Path = "outputs/eval_matrix", progress: bool = True):
    """Everything above; returns the summary rows."""
    import multiprocessing

    from tqdm import tqdm

    from vla_adapter.recipes import load_data

    out, runs = Path(out), Path(runs)
    start = time.perf_counter()
    # Bad settings fail here, in one line, before anything heavy (overrides, suites, task ids, run folders).
    active = [s for s in cfg.suites if cfg.run_suites is None or s.name in cfg.run_suites]
    configs = {(s.name, h): recipe_config(s, h, runs, cfg.seed) for s in active for h in cfg.heads}
    from vla_adapter.envs import parse_suite

    for s in active:
        parse_suite(s.eval_suite, s.tasks)
    for c in configs.values():
        check_run_folder(c)
    check_result_folders(cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    for s in active:  # the demonstrations first, once per suite (the generator uses every core itself)
        t0 = time.perf_counter()
        print(f"[matrix] data for {s.name} ...", flush=True)
        check_held_out(s, *load_data(configs[(s.name, cfg.heads[0])])[:1], configs[(s.name, cfg.heads[0])])
        timings[f"data/{s.name}"] = round(time.perf_counter() - t0, 1)

    threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # the workers: one thread each, inherited at spawn
    ctx = multiprocessing.get_context("spawn")
    bar = tqdm(total=2 * len(configs), desc="eval matrix", unit="job", disable=not progress)
    results: dict = {}
    reused: list[str] = []  # jobs that found their work done: the manifest keeps the times of the run that did it
    # Our own queue, not the pool's: a finished training's evaluation goes first, so results of the first
    # suite come while the next one trains.
    queue = [("train", s, h) for s in active for h in cfg.heads]
    try:
        with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx, max_tasks_per_child=1) as pool:
            pending: dict = {}
            while queue or pending:
                while queue and len(pending) < cfg.workers:
                    kind, s, h = job = queue.pop(0)
                    log = str(out / "logs" / f"{kind}_{s.name}_{h}.log")
                    if kind == "train":
                        fut = pool.submit(train_job, s, h, str(runs), cfg.seed, log)
                    else:
                        ckpt = results[(s.name, h)]["checkpoint"]
                        steps = head_steps(h, cfg.steps)
                        fut = pool.submit(eval_job, s, h, ckpt, steps, cfg.seed, str(out / s.name / h), log)
                    pending[fut] = job
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    kind, s, h = pending.pop(fut)
                    try:
                        res = fut.result()
                    except Exception as e:  # noqa: BLE001 - reported with its log, the other jobs go on
                        log = out / "logs" / f"{kind}_{s.name}_{h}.log"
                        print(f"[matrix] {kind} {s.name}/{h} failed: {type(e).__name__}: {e} (log: {log})", flush=True)
                        results.setdefault((s.name, h), {})[f"{kind}_error"] = f"{type(e).__name__}: {e}"
                        bar.update(2 if kind == "train" else 1)
                        continue
                    if res.pop("reused", False):
                        reused.append(f"{kind}/{s.name}/{h}")
                        res.pop(f"{kind}_s")
                    else:
                        timings[f"{kind}/{s.name}/{h}"] = res[f"{kind}_s"]
                    results.setdefault((s.name, h), {}).update(res)
                    if kind == "train":
                        queue.insert(0, ("eval", s, h))
                    bar.update(1)
                    bar.set_postfix_str(f"{kind} {s.name}/{h} done")
    finally:
        if threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = threads
    bar.close()
    timings["total"] = round(time.perf_counter() - start, 1)
    rows = write_results(cfg, out)
    write_manifest(cfg, out, runs, results, timings, reused)
    try:
        plot_detour_modes(cfg, out)
    except Exception as e:  # noqa: BLE001 - a figure; the results above are written
        print(f"[matrix] modes.png not written: {type(e).__name__}: {e}", flush=True)
    failed = [f"{k[0]}/{k[1]}" for k, v in results.items() if any(x.endswith("_error") for x in v)]
    if failed:
        print(f"[matrix] failed jobs: {', '.join(failed)} (see {out / 'logs'})", flush=True)
    print(f"[matrix] {timings['total'] / 60:.1f} min in all; results in {out}", flush=True)
    return rows


def plot_detour_modes(cfg: MatrixConfig, out: Path) -> list[Path]:
    """``<suite>/modes.png`` for each suite evaluated on a detour task: every evaluated head's chunks sampled
    with 16 noises from the first held-out observation, at 1 step and at its default (``vla_adapter.modes``)."""
    from vla_adapter.envs import parse_suite
    from vla_adapter.envs.metaworld import DETOUR_TASKS, MetaWorldEnv
    from vla_adapter.evaluate import read_episodes
    from vla_adapter.modes import chunk_paths, plot_modes
    from vla_adapter.policy import VLAPolicy

    paths = []
    for s in cfg.suites:
        kind, tasks = parse_suite(s.eval_suite, s.tasks)
        if kind != "metaworld" or not all(t in DETOUR_TASKS for t in tasks):
            continue
        env, panels = None, {}
        for h in reported_heads(cfg, out):
            recs = read_episodes(out / s.name / h)
            if not recs:
                continue
            if env is None:
                data = recipe_config(s, h, Path("."), cfg.seed).data
                env = MetaWorldEnv(tasks[0], seed=evaluation_seed(s, cfg.seed), resolution=data.resolution or None,
                                   fast_render=data.fast_render)  # fmt: skip
            policy = VLAPolicy.from_pretrained(recs[0]["checkpoint"]).eval()
            for n in sorted({1, default_steps(h)} & set(head_steps(h, cfg.steps))):
                panels[f"{h}@{n}"] = chunk_paths(policy, env, s.first_episode, n, seed=evaluation_seed(s, cfg.seed))
        if panels:
            paths.append(plot_modes(panels, env, out / s.name / "modes.png"))
            env.close()
    return paths


def write_manifest(cfg: MatrixConfig, out: Path, runs: Path, results: dict, timings: dict, reused=()) -> None:
    """matrix.json. A subset run (--heads / --suites), or one that reused finished jobs (``reused``: their
    "<train|eval>/<suite>/<head>" keys), keeps the earlier manifest's other jobs and times, and says when that
    run finished."""
    import torch

    from vla_adapter import __version__
    from vla_adapter.evaluate import portable_path

    jobs = {
        f"{s}/{h}": {k: portable_path(v) if k == "checkpoint" else v for k, v in r.items()}
        for (s, h), r in results.items()
    }
    path = out / "matrix.json"
    earlier = json.loads(path.read_text()) if path.is_file() else {}
    if earlier and (reused or cfg.run_suites is not None or set(cfg.heads) != set(registered_heads())):
        # the other cells' times stay, and a reused job's (never an old error), with when they ran
        old_jobs = earlier.get("jobs", {})
        failed = {f"{kind}/{cell}" for cell, r in jobs.items() for kind in ("train", "eval") if f"{kind}_error" in r}
        for key in reused:
            kind, cell = key.split("/", 1)
            kept = ("train_s",) if kind == "train" else ("eval_s", "episodes")
            jobs[cell] = {**{k: old_jobs[cell][k] for k in kept if k in old_jobs.get(cell, {})}, **jobs[cell]}
        jobs = {**old_jobs, **jobs}
        old = {k: v for k, v in earlier.get("wall_s", {}).items() if k != "total" and k not in {*timings, *failed}}
        runs_before = earlier.get("earlier_runs", []) + [
            {"finished": earlier.get("finished"), "total_s": earlier.get("wall_s", {}).get("total")}
        ]
        timings = {**old, **timings}
    else:
        runs_before = []
    manifest = {
        "config": dataclasses.asdict(cfg),
        "runs": portable_path(runs),
        "jobs": jobs,
        "wall_s": timings,
        "earlier_runs": runs_before,
        "reused": sorted(reused),
        "versions": {"vla_adapter": __version__, "torch": torch.__version__, "python": platform.python_version()},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(terse=True)},
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    (out / "matrix.json").write_text(json.dumps(manifest, indent=2) + "\n")
