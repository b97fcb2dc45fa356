"""make eval's matrix: the table writer and its comparisons, the plots, and a tiny end-to-end run that trains
a real checkpoint of every registered head, evaluates them in Meta-World (l1 at one step count only) in two
worker processes, then reuses everything."""

import dataclasses
import json
import subprocess
from pathlib import Path

import pytest

from vla_adapter.evaluate import EPISODES_FILE
from vla_adapter.matrix import MatrixConfig, SuiteSpec, check_heads, check_suites, preset, run_matrix, write_manifest
from vla_adapter.results import compare, head_steps, sides_taken, write_results

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _records(head: str, num_steps: int, successes: int, n: int, ms: float) -> list[dict]:
    return [
        {"checkpoint": f"ck/{head}", "suite": "metaworld:reach-v3", "task": "reach-v3", "episode": i, "seed": 0,
         "head": head, "num_steps": num_steps, "success": i < successes, "env_steps": 10, "error": None,
         "policy_ms_per_chunk": [ms, ms], "backbone_ms_per_chunk": [ms / 4, ms / 4]}
        for i in range(n)
    ]  # fmt: skip


def test_tables_comparisons_and_plots(tmp_path):
    cfg = MatrixConfig(suites=[SuiteSpec("mw", "metaworld", eval_suite="metaworld:reach-v3")], steps=(1, 10))
    table = {"flow_inn": [(1, 19, 5.0), (10, 19, 20.0)], "pi": [(1, 9, 4.0), (10, 1, 20.0), (2, 0, 8.0), (4, 20, 12.0)],
             "groot": [(1, 12, 6.0), (10, 10, 30.0)], "l1": [(1, 15, 4.5)]}  # fmt: skip
    for head, cells in table.items():
        folder = tmp_path / "mw" / head
        folder.mkdir(parents=True)
        lines = [json.dumps(r) for n, k, ms in cells for r in _records(head, n, k, 20, ms)]
        (folder / EPISODES_FILE).write_text("\n".join(lines) + "\n")
    rows = write_results(cfg, tmp_path)
    assert len(rows) == 9 and {r["suite"] for r in rows} == {"mw"}
    md = (tmp_path / "summary.md").read_text()
    assert "| mw | flow_inn | 1 | 20 | 95.0% [" in md and "| 25% |" in md  # backbone share 1/4
    # flow_inn@1 19/20 vs pi@10 1/20: separated; the 4 groot@4 is absent (no row): no line for it
    assert "flow_inn@1 95% (19/20) vs pi@10 5% (1/20): higher, and the 95% intervals do not overlap" in md
    assert "latency per chunk 0.25x" in md
    assert "groot@4" not in md
    assert "pi@1 45% (9/20) vs pi@10 5% (1/20): higher" in md
    # l1 (one pass, its steps change nothing) against flow_inn@1, and no "l1@1 vs l1@1"
    assert "flow_inn@1 95% (19/20) vs l1@1 75% (15/20): not distinguishable" in md and "- mw: l1@1" not in md
    assert "| mw task | pi@1 | pi@10 | groot@1 | groot@10 | flow_inn@1 | flow_inn@10 | l1@1 |" in md
    assert "| reach-v3 | 9/20 | 1/20 | 12/20 | 10/20 | 19/20 | 19/20 | 15/20 |" in md
    assert (tmp_path / "summary.csv").read_text().splitlines()[0].startswith("suite,head,num_steps")
    for name in ("success_vs_steps.png", "latency_vs_steps.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    assert "NOT measured by vla_adapter" in (tmp_path / "paper_tables.md").read_text()

    # a subset run (make eval HEADS=l1) rewrites the summary with the other heads' results kept, in the
    # registry's order whichever heads ran
    subset = write_results(dataclasses.replace(cfg, heads=("l1",)), tmp_path)
    assert (
        len(subset) == 9
        and "| reach-v3 | 9/20 | 1/20 | 12/20 | 10/20 | 19/20 | 19/20 | 15/20 |"
        in (tmp_path / "summary.md").read_text()
    )
    assert list(dict.fromkeys(r["head"] for r in subset)) == ["pi", "groot", "flow_inn", "l1"]

    rows = [{**r, "num_steps": 4} if r["head"] == "groot" and r["num_steps"] == 10 else r for r in rows]
    lines = compare(rows)
    assert any("flow_inn@1 95% (19/20) vs groot@4 50% (10/20): higher, and" in line for line in lines)
    overlap = [r for r in rows if r["head"] != "flow_inn"] + [
        {**r, "successes": 11, "success_rate": 0.55, "ci95_low": 0.34, "ci95_high": 0.74}
        for r in rows
        if r["head"] == "flow_inn"
    ]
    assert any("vs groot@4 50% (10/20): not distinguishable" in line for line in compare(overlap))


def test_presets_and_bad_preset():
    full, quick = preset("full"), preset("quick")
    assert [s.name for s in full.suites] == ["metaworld", "libero_object"] and full.steps == (1, 2, 4, 10)
    assert quick.heads == full.heads == ("pi", "groot", "flow_inn", "maniflow", "meanflow", "diffusion", "l1")
    assert all(s.first_episode >= 10 for s in full.suites)
    assert head_steps("pi", full.steps) == (1, 2, 4, 10) and head_steps("l1", full.steps) == (1,)
    with pytest.raises(ValueError, match="unknown eval-matrix preset 'ful'"):
        preset("ful")
    assert check_heads(["l1", " pi"]) == ("l1", "pi")
    with pytest.raises(ValueError, match="unknown head 'p1'"):
        check_heads(["p1"])
    with pytest.raises(ValueError, match="distinct"):
        check_heads(["pi", "pi"])


@pytest.mark.slow
def test_tiny_matrix_end_to_end_and_reuse(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # results record checkpoints relative to the working folder
    overrides = {
        "data.suite": "metaworld:reach-v3", "data.episodes_per_task": 1, "data.resolution": 32,
        "data.cache_dir": str(tmp_path / "data"), "train.max_steps": 2, "train.batch_size": 2,
        "train.save_every": 2, "train.warmup_steps": 1, "policy.image_size": 32,
    }  # fmt: skip
    spec = SuiteSpec("mw", "metaworld", overrides, eval_suite="metaworld:reach-v3", episodes_per_task=1,
                     first_episode=3, max_steps=6)  # fmt: skip
    cfg = MatrixConfig(suites=[spec], steps=(1, 2), workers=2)
    out, runs = tmp_path / "results", "runs"
    rows = run_matrix(cfg, out, runs=runs, progress=False)
    assert sorted((r["head"], r["num_steps"]) for r in rows) == sorted(
        [(h, n) for h in ("pi", "groot", "flow_inn", "maniflow", "meanflow", "diffusion") for n in (1, 2)] + [("l1", 1)]
    )
    assert all(r["episodes"] == 1 and r["errors"] == 0 and r["latency_ms_mean"] > 0 for r in rows)
    assert all(0 < r["backbone_share"] < 1 for r in rows)
    recs = [json.loads(x) for x in (out / "mw" / "pi" / EPISODES_FILE).read_text().splitlines()]
    assert [r["episode"] for r in recs] == [3, 3] and all(r["env_steps"] == 6 for r in recs)
    assert not recs[0]["checkpoint"].startswith("/")  # inside the working folder: recorded relative
    manifest = json.loads((out / "matrix.json").read_text())
    assert set(manifest["jobs"]) == {f"mw/{h}" for h in cfg.heads} and "mw/maniflow" in manifest["jobs"]
    assert manifest["wall_s"]["total"] > 0
    assert (out / "logs" / "train_mw_groot.log").read_text().count("final loss") == 1
    assert (out / "success_vs_steps.png").read_bytes()[:8] == PNG_MAGIC

    # a rerun reuses the finished checkpoints and episodes: nothing is trained or evaluated again, and the manifest
    # keeps the times of the run that did the work (not the seconds it took to find it done)
    run_matrix(cfg, out, runs=runs, progress=False)
    assert len((out / "mw" / "pi" / EPISODES_FILE).read_text().splitlines()) == 2
    again = json.loads((out / "matrix.json").read_text())
    assert again["reused"] == sorted(f"{kind}/mw/{h}" for kind in ("train", "eval") for h in cfg.heads)
    assert again["jobs"] == manifest["jobs"] and len(again["earlier_runs"]) == 1
    assert {k: v for k, v in again["wall_s"].items() if k.startswith(("train/", "eval/"))} == {
        k: v for k, v in manifest["wall_s"].items() if k.startswith(("train/", "eval/"))}  # fmt: skip
    log = (out / "logs" / "train_mw_groot.log").read_text()
    assert log.count("final loss") == 1 and log.count("already trained to step 2") == 1
    assert "failed" not in capsys.readouterr().out

    # the same run folders with other settings: refused in one line before anything runs
    other = MatrixConfig(suites=[dataclasses.replace(spec, overrides={**overrides, "train.max_steps": 3})])
    with pytest.raises(ValueError, match="runs/mw_pi holds a run trained with other settings"):
        run_matrix(other, tmp_path / "other", runs=runs, progress=False)
    assert not (tmp_path / "other" / "mw").exists()


def test_cli_refuses_bad_settings_in_one_line(capsys, tmp_path):
    from vla_adapter.cli import main as cli_main

    assert cli_main(["eval-matrix", "--preset", "ful", "--out", str(tmp_path / "o")]) == 2
    assert "unknown eval-matrix preset 'ful'" in capsys.readouterr().err
    assert cli_main(["eval-matrix", "--preset", "quick", "--workers", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written before the settings are known to be good


def test_make_eval_passes_heads_to_the_matrix():
    """``make eval HEADS=pi,l1`` (the README's subset) must reach ``--heads``; without HEADS no flag."""
    root = Path(__file__).resolve().parents[1]

    def dry(*args):
        out = subprocess.run(["make", "-n", *args], cwd=root, capture_output=True, text=True, check=True).stdout
        return [" ".join(line.split()) for line in out.splitlines() if "eval-matrix" in line]

    assert dry("eval", "HEADS=pi,l1") == [".venv/bin/vla-adapter eval-matrix --preset full --heads pi,l1"]
    assert dry("eval", "SUITES=metaworld")[0].endswith("--preset full --suites metaworld")
    assert "--heads" not in dry("eval")[0] and "--heads meanflow" in dry("eval-quick", "HEADS=meanflow")[0]


def test_a_subset_run_keeps_the_other_suites_jobs_in_the_manifest(tmp_path):
    """``--suites metaworld`` after a full run: matrix.json keeps libero_object's jobs and times, and says when
    the earlier run finished; a full run replaces everything."""
    full = preset("full")
    assert check_suites(full, ["metaworld"]) == ("metaworld",)
    with pytest.raises(ValueError, match="distinct suites of this preset"):
        check_suites(full, ["meta-world"])
    write_manifest(full, tmp_path, tmp_path / "runs", {("libero_object", "pi"): {"train_s": 5.0}},
                   {"train/libero_object/pi": 5.0, "total": 9.0})  # fmt: skip
    subset = dataclasses.replace(full, run_suites=("metaworld",))
    write_manifest(subset, tmp_path, tmp_path / "runs", {("metaworld", "pi"): {"train_s": 7.0}},
                   {"train/metaworld/pi": 7.0, "total": 8.0})  # fmt: skip
    m = json.loads((tmp_path / "matrix.json").read_text())
    assert set(m["jobs"]) == {"libero_object/pi", "metaworld/pi"}
    assert m["wall_s"] == {"train/libero_object/pi": 5.0, "train/metaworld/pi": 7.0, "total": 8.0}
    assert [r["total_s"] for r in m["earlier_runs"]] == [9.0]
    write_manifest(full, tmp_path, tmp_path / "runs", {("metaworld", "l1"): {"train_s": 1.0}}, {"total": 2.0})
    m = json.loads((tmp_path / "matrix.json").read_text())
    assert set(m["jobs"]) == {"metaworld/l1"} and m["earlier_runs"] == []


def test_a_rerun_keeps_the_times_of_the_jobs_it_reused_and_no_old_error(tmp_path):
    """A job the rerun found done keeps the earlier run's time (its other kind, rerun now, gets the new one and no
    old error); a job that failed now keeps no old time."""
    full = preset("full")
    write_manifest(
        full,
        tmp_path,
        tmp_path / "runs",
        {
            ("metaworld", "pi"): {"train_s": 5.0, "eval_error": "RuntimeError: x"},
            ("metaworld", "l1"): {"train_s": 2.0, "episodes": 4, "eval_s": 3.0},
        },
        {"train/metaworld/pi": 5.0, "train/metaworld/l1": 2.0, "eval/metaworld/l1": 3.0, "total": 9.0},
    )
    write_manifest(
        full,
        tmp_path,
        tmp_path / "runs",
        {
            ("metaworld", "pi"): {"checkpoint": "c", "episodes": 4, "eval_s": 6.0},
            ("metaworld", "l1"): {"checkpoint": "d", "eval_error": "RuntimeError: y"},
        },
        {"eval/metaworld/pi": 6.0, "total": 7.0},
        reused=["train/metaworld/pi", "train/metaworld/l1"],
    )
    m = json.loads((tmp_path / "matrix.json").read_text())
    assert m["jobs"]["metaworld/pi"] == {"train_s": 5.0, "checkpoint": "c", "episodes": 4, "eval_s": 6.0}
    assert m["jobs"]["metaworld/l1"] == {"train_s": 2.0, "checkpoint": "d", "eval_error": "RuntimeError: y"}
    assert m["wall_s"] == {"train/metaworld/pi": 5.0, "train/metaworld/l1": 2.0, "eval/metaworld/pi": 6.0, "total": 7.0}
    assert m["reused"] == ["train/metaworld/l1", "train/metaworld/pi"] and len(m["earlier_runs"]) == 1


@pytest.mark.slow
def test_a_detour_suite_reports_the_sides_taken(tmp_path, monkeypatch):
    """The multimodal preset's suites train on reach-around-v3 demonstrations of both sides; the summary counts
    the sides each head's episodes took (a 2-step l1 checkpoint here: the machinery, not the numbers)."""
    monkeypatch.chdir(tmp_path)
    mm = preset("multimodal")
    assert [s.name for s in mm.suites] == ["reach_around", "reach_around_left"]
    assert mm.suites[0].overrides["data.multimodal"] is True and "data.multimodal" not in mm.suites[1].overrides
    overrides = {
        **mm.suites[0].overrides, "data.episodes_per_task": 2, "data.resolution": 32, "data.noise": 0.0,
        "data.cache_dir": str(tmp_path / "data"), "train.max_steps": 2, "train.batch_size": 2,
        "train.save_every": 2, "train.warmup_steps": 1, "policy.image_size": 32,
    }  # fmt: skip
    spec = dataclasses.replace(mm.suites[0], overrides=overrides, episodes_per_task=2, max_steps=40)
    out = tmp_path / "results"
    run_matrix(MatrixConfig(suites=[spec], heads=("l1",), workers=1), out, runs="runs", progress=False)
    recs = [json.loads(x) for x in (out / "reach_around" / "l1" / EPISODES_FILE).read_text().splitlines()]
    assert len(recs) == 2 and all(r["side"] in ("left", "right", None) for r in recs)
    assert [(r["seed"], r["episode"]) for r in recs] == [(1, 0), (1, 1)]  # MT1 seed 1's positions, from 0
    summary = (out / "summary.md").read_text()
    assert "## Sides taken (detour tasks)" in summary and "| reach_around | l1@1 |" in summary
    assert (out / "reach_around" / "modes.png").read_bytes()[:8] == PNG_MAGIC


def test_held_out_meta_world_starts_and_another_benchmark_seed(tmp_path):
    """A Meta-World suite evaluated where its demonstrations started is refused before training; evaluated on
    another MT1 seed's positions (``eval_seed``, the multimodal preset: 50 of them) it shares none."""
    from types import SimpleNamespace

    from vla_adapter.data.generate import generate
    from vla_adapter.data.lerobot import LeRobotDataset
    from vla_adapter.matrix import check_held_out, evaluation_seed, recipe_config

    generate("metaworld:reach-v3", 2, tmp_path / "d", resolution=0, progress=False)  # positions 0, 1 of seed 0
    dataset = SimpleNamespace(ds=LeRobotDataset(tmp_path / "d"), image_keys=[])
    # positions 0, 1, 2 (mod 50) of the demonstrations' seed
    spec = SuiteSpec("mw", "metaworld", {"data.suite": "metaworld:reach-v3"}, eval_suite="metaworld:reach-v3",
                     episodes_per_task=3, first_episode=50)  # fmt: skip
    recipe = recipe_config(spec, "l1", tmp_path, 0)
    with pytest.raises(ValueError, match=r"mw: the demonstrations of reach-v3 used starts \[0, 1\]"):
        check_held_out(spec, dataset, recipe)
    check_held_out(dataclasses.replace(spec, first_episode=2), dataset, recipe)
    other = dataclasses.replace(spec, eval_seed=1)
    check_held_out(other, dataset, recipe)
    assert evaluation_seed(other, 0) == 1 and evaluation_seed(spec, 7) == 7
    for s in preset("multimodal").suites:
        assert (s.episodes_per_task, s.first_episode, evaluation_seed(s, 0)) == (50, 0, 1)


def test_results_of_another_seed_in_the_output_folder_are_refused_before_training(tmp_path):
    """The summary reports every head folder it finds: one evaluated with another seed (an older preset's) is
    refused in one line before any data or training, whichever heads this run trains."""
    spec = preset("multimodal").suites[0]
    old = tmp_path / "out" / spec.name / "pi"
    old.mkdir(parents=True)
    (old / "eval_settings.json").write_text(json.dumps({"seed": 0, "max_steps": None}))
    cfg = MatrixConfig(suites=[spec], heads=("l1",))
    with pytest.raises(ValueError, match=r"reach_around/pi holds episodes of other settings \(seed 0 here, 1 now\)"):
        run_matrix(cfg, tmp_path / "out", runs=tmp_path / "runs", progress=False)
    assert not (tmp_path / "runs").exists() and sorted(p.name for p in (tmp_path / "out").rglob("*")) == [
        "eval_settings.json", "pi", "reach_around"]  # fmt: skip
    (old / "eval_settings.json").write_text(json.dumps({"seed": 1, "max_steps": None}))
    from vla_adapter.matrix import check_result_folders

    check_result_folders(cfg, tmp_path / "out")  # the same settings: reused


def test_the_sides_table_says_whether_one_step_enters_the_column_more_than_the_default(tmp_path):
    """Entering the column is what averaging the sides does: the table gives each cell's entry rate with its
    Wilson interval, and each head at 1 step against its default (pi@10 here) in words."""

    def episodes(entered: int, n: int, steps: int) -> list[dict]:
        return [{"suite": "metaworld:reach-around-v3", "task": "reach-around-v3", "episode": 25 + i, "seed": 0,
                 "num_steps": steps, "success": i >= entered, "entered": i < entered,
                 "side": None if i < entered else "left"} for i in range(n)]  # fmt: skip

    cfg = MatrixConfig(suites=[SuiteSpec("reach_around", "metaworld", {}, eval_suite="metaworld:reach-around-v3")],
                       heads=("pi",))  # fmt: skip
    folder = tmp_path / "reach_around" / "pi"
    folder.mkdir(parents=True)
    recs = episodes(12, 25, 1) + episodes(1, 25, 10)
    (folder / EPISODES_FILE).write_text("".join(json.dumps(r) + "\n" for r in recs))
    table = sides_taken(cfg, tmp_path)
    assert "| reach_around | pi@1 | 13 | 0 | 12 | 30-67% | 0 | 25 |" in table  # Wilson 12/25: [30.0, 66.5]
    assert "| reach_around | pi@10 | 24 | 0 | 1 | 1-20% | 0 | 25 |" in table  # 1/25: [0.7, 19.5]
    assert "pi@1 entered the column in 12/25 episodes, pi@10 in 1/25: the 95% intervals do not overlap" in table
    recs = episodes(3, 25, 1) + episodes(1, 25, 10)
    (folder / EPISODES_FILE).write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert "pi@1 entered the column in 3/25 episodes, pi@10 in 1/25: not distinguishable" in sides_taken(cfg, tmp_path)
    cfg.heads = ("flow_inn",)  # a one-step head: against its most steps
    (tmp_path / "reach_around" / "pi").rename(tmp_path / "reach_around" / "flow_inn")
    assert "flow_inn@1 entered the column in 3/25 episodes, flow_inn@10 in 1/25: not" in sides_taken(cfg, tmp_path)


def test_the_sides_table_compares_every_head_at_one_step_with_pi_and_flow_inn_at_one_step(tmp_path):
    """Which heads keep the sides apart at one step: each head@1's entries against pi@1's (the mean-chunk estimate)
    and against flow_inn@1's, with the direction when the intervals separate them."""
    cfg = MatrixConfig(suites=[SuiteSpec("reach_around", "metaworld", {}, eval_suite="metaworld:reach-around-v3")],
                       heads=("pi", "groot", "flow_inn", "meanflow"))  # fmt: skip
    for head, entered in [("pi", 12), ("groot", 24), ("flow_inn", 9), ("meanflow", 2)]:
        folder = tmp_path / "reach_around" / head
        folder.mkdir(parents=True)
        recs = [{"suite": "metaworld:reach-around-v3", "task": "reach-around-v3", "episode": i, "seed": 1,
                 "num_steps": 1, "success": i >= entered, "entered": i < entered,
                 "side": None if i < entered else "right"} for i in range(25)]  # fmt: skip
        (folder / EPISODES_FILE).write_text("".join(json.dumps(r) + "\n" for r in recs))
    table = sides_taken(cfg, tmp_path)
    # Wilson 2/25: [2.2, 25.0], 9/25: [20.2, 55.5], 12/25: [30.0, 66.5], 24/25: [80.5, 99.3]
    assert ("meanflow@1 entered the column in 2/25 episodes, pi@1 in 12/25: lower, and the 95% intervals do not "
            "overlap") in table  # fmt: skip
    assert "flow_inn@1 entered the column in 9/25 episodes, pi@1 in 12/25: not distinguishable" in table
    assert "groot@1 entered the column in 24/25 episodes, pi@1 in 12/25: higher, and the 95% intervals" in table
    assert "meanflow@1 entered the column in 2/25 episodes, flow_inn@1 in 9/25: not distinguishable" in table
    assert "pi@1 entered the column in 12/25 episodes, flow_inn@1" not in table  # each pair once
