"""The evaluator on the real simulators with tiny random-init policies: protocol, resume, failures, tables."""

import csv
import json
import math

import numpy as np
import pytest
import torch

from tests.train_tiny import make_policy
from vla_adapter.cli import main as cli_main
from vla_adapter.evaluate import EPISODES_FILE, EvalConfig, evaluate, policy_observation, read_episodes, state_layout
from vla_adapter.results import summarize, wilson_interval, write_tables

pytestmark = pytest.mark.usefixtures("one_thread")
MW_IMAGE = ["observation.images.image"]
FIELDS = {"suite", "task", "episode", "seed", "head", "num_steps", "success", "env_steps", "policy_ms_per_chunk"}


def _save(tmp_path, name: str, nan: bool = False, **kw):
    policy = make_policy("pi", **kw)
    if nan:  # a broken checkpoint: every predicted action is NaN
        for p in policy.head.parameters():
            p.data.fill_(float("nan"))
    return policy.save_pretrained(tmp_path / name)


def test_metaworld_eval_records_resumes_and_records_failures(tmp_path):
    ckpt = _save(tmp_path, "mw", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    out = tmp_path / "out"
    kw = dict(steps=[1, 2], out_dir=out, resolution=32, max_steps=10, progress=False)
    evaluate(ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, **kw))
    lines = (out / EPISODES_FILE).read_text().splitlines()
    assert len(lines) == 2
    rec = json.loads(lines[0])
    assert FIELDS <= set(rec) and rec["head"] == "pi" and rec["task"] == "reach-v3" and rec["error"] is None
    assert rec["env_steps"] == rec["sim_steps"] == 10 and rec["max_steps"] == 10 and rec["success"] is False
    assert len(rec["policy_ms_per_chunk"]) == 3  # ceil(10 / n_action_steps=4) chunks, each timed
    assert {json.loads(line)["num_steps"] for line in lines} == {1, 2}

    # resume: a second episode per step count only; the same call again adds nothing; a torn line is dropped
    evaluate(ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=2, **kw))
    assert len(read_episodes(out)) == 4
    with open(out / EPISODES_FILE, "a") as f:
        f.write('{"suite": "metaw')  # an interrupted write
    evaluate(ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=2, **kw))
    assert len(read_episodes(out)) == 4 and (out / EPISODES_FILE).read_text().endswith("}\n")

    # a policy whose actions are NaN: every episode recorded as a failure with the error, the run goes on
    bad = _save(tmp_path, "nan", nan=True, action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    evaluate(
        bad,
        "metaworld:reach-v3",
        EvalConfig(tasks=[0], episodes_per_task=2, **{**kw, "steps": [1], "out_dir": tmp_path / "bad"}),
    )
    recs = read_episodes(tmp_path / "bad")
    assert len(recs) == 2 and not any(r["success"] for r in recs)
    assert all("non-finite action at step 0" in r["error"] for r in recs)

    rows = summarize(out)
    assert [(r["num_steps"], r["episodes"], r["errors"]) for r in rows] == [(1, 2, 0), (2, 2, 0)]
    assert rows[0]["latency_ms_mean"] > 0 and rows[0]["latency_ms_p95"] >= rows[0]["latency_ms_mean"] * 0.5


def test_a_recorded_video_shows_every_step_and_changes_no_action(tmp_path, monkeypatch):
    from vla_adapter.data.video import decode_video
    from vla_adapter.envs.metaworld import MetaWorldEnv

    actions = []
    step = MetaWorldEnv.step
    monkeypatch.setattr(
        MetaWorldEnv, "step", lambda self, a, render=True: (actions.append(a), step(self, a, render))[1]
    )
    ckpt = _save(tmp_path, "mw", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    kw = dict(steps=[2], resolution=32, max_steps=9, progress=False)
    plain = evaluate(ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, out_dir=tmp_path / "plain", **kw))
    filmed = evaluate(
        ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, out_dir=tmp_path / "filmed", video=True, **kw)
    )
    assert "video" not in plain[0] and filmed[0]["video"].endswith("videos/reach-v3_s2_e0_failure_9steps.mp4")
    frames, times = decode_video(filmed[0]["video"])
    assert frames.shape == (9, 32, 32, 3) and np.allclose(np.diff(times), 1 / 80)  # Meta-World's 80 Hz
    # the same actions either way: the policy reads only chunk boundaries' observations, rendered in both runs
    assert len(actions) == 18
    np.testing.assert_array_equal(np.stack(actions[:9]), np.stack(actions[9:]))


def test_cli_eval_errors_before_heavy_work(tmp_path, capsys):
    assert cli_main(["eval", "--checkpoint", str(tmp_path / "no"), "--suite", "libero_object",
                     "--episodes-per-task", "1", "--out", str(tmp_path / "o")]) == 2  # fmt: skip
    assert "does not exist" in capsys.readouterr().err
    ckpt = _save(tmp_path, "mw", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    for suite, tasks, msg in [("libero_nope", "0", "unknown suite"), ("metaworld:reach-v3", "3", "task ids [3]")]:
        argv = ["eval", "--checkpoint", str(ckpt), "--suite", suite, "--tasks", tasks, "--episodes-per-task", "1"]
        assert cli_main([*argv, "--out", str(tmp_path / "o")]) == 2
        assert msg in capsys.readouterr().err
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1"]
    argv += ["--steps", "2", "--resolution", "32", "--max-steps", "4", "--out", str(tmp_path / "o")]
    assert cli_main(argv) == 0
    assert "| metaworld:reach-v3 | pi | 2 | 1 | 0.0% [0.0, 79.3] | 0 |" in capsys.readouterr().out
    assert (tmp_path / "o" / "summary.csv").is_file()
    with pytest.raises(ValueError, match="state_dim 9 matches no libero state layout"):
        state_layout("libero", 9)
    assert state_layout("libero", 8) is False and state_layout("libero", 28) is True
    with pytest.raises(ValueError, match="before it gained hand-relative positions: retrain"):
        state_layout("libero", 22)  # a checkpoint of the old 14-d object state


def test_observation_matches_a_stored_demonstration_frame(tmp_path):
    from vla_adapter.data import LeRobotDataset
    from vla_adapter.data.generate import generate
    from vla_adapter.envs.metaworld import MetaWorldEnv

    generate("metaworld:reach-v3", 1, tmp_path / "d", resolution=32, fast_render=True, progress=False)
    frame = LeRobotDataset(tmp_path / "d")[0]
    env = MetaWorldEnv("reach-v3", seed=0, resolution=32, fast_render=True)
    batch = policy_observation(env.reset(0), env, MW_IMAGE, append_object_state=False)
    env.close()
    assert torch.equal(batch["observation.images.image"][0], torch.as_tensor(np.asarray(frame[MW_IMAGE[0]])))
    assert torch.equal(batch["observation.state"][0], torch.as_tensor(np.asarray(frame["observation.state"])))
    assert batch["task"] == [frame["task"]]


@pytest.mark.slow
def test_libero_observation_matches_a_stored_demonstration_frame(tmp_path):
    """What the trainer reads from a generated LIBERO episode (both rotated cameras, the robot state with the
    privileged object state appended by ChunkedDataset) is what the evaluator builds after the same reset."""
    from vla_adapter.data import LeRobotDataset
    from vla_adapter.data.chunking import ChunkedDataset
    from vla_adapter.data.generate import generate
    from vla_adapter.envs.libero import CAMERAS, LiberoEnv
    from vla_adapter.recipes import OBJECT_STATE

    generate("libero_object", 1, tmp_path / "d", tasks=[0], resolution=32, fast_render=True, progress=False)
    ds = LeRobotDataset(tmp_path / "d")
    cams = list(CAMERAS)
    stored = ChunkedDataset(ds, horizon=2, image_keys=cams, state_keys=["observation.state", OBJECT_STATE])[0]
    env = LiberoEnv("libero_object", 0, 32, fast_render=True)
    try:
        batch = policy_observation(env.reset(0), env, cams, append_object_state=True)  # episode 0: init state 0
    finally:
        env.close()
    assert batch["observation.state"].shape == (1, 28)
    assert torch.allclose(batch["observation.state"][0], stored["observation.state"], atol=1e-6)
    for key in cams:
        ours, theirs = batch[key][0].int(), torch.as_tensor(np.asarray(stored[key])).int()
        assert ours.shape == theirs.shape == (32, 32, 3)
        assert (ours - theirs).abs().max() <= 1, key  # same rotation, resolution and renderer
    assert batch["task"] == [stored["task"]]


def test_wilson_interval_and_tables(tmp_path):
    lo, hi = wilson_interval(8, 10)
    assert math.isclose(lo, 0.4902, abs_tol=1e-4) and math.isclose(hi, 0.9433, abs_tol=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and math.isclose(wilson_interval(0, 10)[1], 0.2775, abs_tol=1e-4)
    for n in range(1, 200):  # the rate lies inside its interval, rounding included (plots draw p - lo, hi - p)
        for k in (0, n // 3, n):
            lo_k, hi_k = wilson_interval(k, n)
            assert lo_k <= k / n <= hi_k, (k, n)
    recs = [
        {"checkpoint": "c", "suite": "s", "task": 0, "episode": i, "seed": 0, "head": "pi", "num_steps": 10,
         "success": i < 8, "env_steps": 5, "policy_ms_per_chunk": [float(i + 1)], "error": None}
        for i in range(10)
    ]  # fmt: skip
    (tmp_path / EPISODES_FILE).write_text("".join(json.dumps(r) + "\n" for r in recs))
    rows = summarize(tmp_path)
    assert len(rows) == 1 and rows[0]["successes"] == 8 and rows[0]["success_rate"] == 0.8
    assert rows[0]["latency_ms_mean"] == 5.5 and math.isclose(rows[0]["latency_ms_p95"], 9.55)
    md, csv_path = write_tables(rows, tmp_path)
    assert "| s | pi | 10 | 10 | 80.0% [49.0, 94.3] | 0 | 5.5 | 9.5 |" in md.read_text()
    (row,) = list(csv.DictReader(open(csv_path)))
    assert row["successes"] == "8" and math.isclose(float(row["ci95_low"]), lo)


@pytest.mark.slow
def test_libero_protocol_settling_max_steps_and_success(tmp_path):
    from vla_adapter.envs.libero import NUM_SETTLE_STEPS

    # 8 + 20: trained with the privileged object state appended, so the evaluator appends it too
    ckpt = _save(tmp_path, "lib", action_dim=7, state_dim=28)
    cfg = EvalConfig(tasks=[0], steps=[1], out_dir=tmp_path / "o", resolution=32, max_steps=6, video=True,
                     progress=False)  # fmt: skip
    recs = evaluate(ckpt, "libero_object", cfg)
    (rec,) = recs
    assert rec["error"] is None and rec["success"] is False  # the benchmark's check, on a random policy
    assert rec["env_steps"] == 6 and rec["sim_steps"] == NUM_SETTLE_STEPS + 6  # settling, then max steps
    assert len(rec["policy_ms_per_chunk"]) == 2
    assert rec["video"].endswith("videos/0_s1_e0_failure_6steps.mp4")
    from vla_adapter.data.video import decode_video

    frames, times = decode_video(rec["video"])
    assert frames.shape == (6, 32, 64, 3) and np.allclose(np.diff(times), 1 / 20)  # both cameras, every step, 20 Hz

    # the appended state is the generator's: robot state, then target object and basket poses, then both
    # positions relative to the hand (built here from the simulator's own observation)
    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.envs.libero_expert import LiberoObjectExpert

    env, expert = LiberoEnv("libero_object", 0, 32, fast_render=True), LiberoObjectExpert()
    obs = env.reset(0)
    expert.reset(env)
    o = env.raw_obs
    obj, basket, eef = o[f"{expert.target}_pos"], o[f"{expert.basket}_pos"], o["robot0_eef_pos"]
    recorded = np.concatenate([obj, o[f"{expert.target}_quat"], basket, o[f"{expert.basket}_quat"], obj - eef,
                               basket - eef]).astype(np.float32)  # fmt: skip
    batch = policy_observation(obs, env, ["observation.images.image"], append_object_state=True)
    env.close()
    assert batch["observation.state"].shape == (1, 28) and batch["observation.images.image"].shape == (1, 32, 32, 3)
    expected = np.concatenate([obs["observation.state"], recorded])
    assert torch.equal(batch["observation.state"][0], torch.from_numpy(expected))


def test_an_out_folder_holds_one_checkpoint_and_its_settings(tmp_path, monkeypatch):
    """Issue 12 #5: a reused --out never mixes checkpoints or settings, never counts an episode twice (another
    working folder, another path to the same checkpoint, repeated steps or tasks), retries errored episodes,
    and is refused while another evaluation holds it."""
    import shutil

    from vla_adapter.evaluate import SETTINGS_FILE
    from vla_adapter.train import OutputLock

    mw = dict(action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    a = _save(tmp_path, "a", **mw)
    out = tmp_path / "out"
    kw = dict(out_dir=out, resolution=32, max_steps=4, progress=False)
    evaluate(
        a, "metaworld:reach-v3", EvalConfig(tasks=[0, 0], episodes_per_task=1, steps=[1, 1], **kw)
    )  # repeated task and step count: run once
    assert len(read_episodes(out)) == 1 and json.loads((out / SETTINGS_FILE).read_text())["head"] == "pi"
    copy = shutil.copytree(a, tmp_path / "elsewhere" / "renamed")  # the same checkpoint, another path and folder
    monkeypatch.chdir(tmp_path / "elsewhere")
    evaluate(copy, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, steps=[1], **kw))
    assert len((out / EPISODES_FILE).read_text().splitlines()) == 1 and summarize(out)[0]["episodes"] == 1

    b = _save(tmp_path, "b", seed=1, **mw)  # other weights
    before = (out / EPISODES_FILE).read_bytes()
    for ckpt, extra, what in [(b, {}, "checkpoint_sha256"), (a, {"max_steps": 5}, "max_steps 4 here, 5 now"),
                              (a, {"resolution": 64}, "resolution 32 here, 64 now")]:  # fmt: skip
        with pytest.raises(ValueError, match=f"holds episodes of other settings .*{what}"):
            evaluate(ckpt, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, steps=[1], **{**kw, **extra}))
    assert (out / EPISODES_FILE).read_bytes() == before  # nothing written by a refusal

    with OutputLock(out, job="evaluation", option="--out"):  # a live process holds it (this one)
        with pytest.raises(ValueError, match="in use by another evaluation .* use another --out"):
            evaluate(a, "metaworld:reach-v3", EvalConfig(episodes_per_task=2, steps=[1], **kw))
    assert (out / EPISODES_FILE).read_bytes() == before

    old = tmp_path / "old"  # a folder an older version wrote: episodes, no settings
    old.mkdir()
    (old / EPISODES_FILE).write_bytes(before)
    with pytest.raises(ValueError, match="without eval_settings.json"):
        evaluate(a, "metaworld:reach-v3", EvalConfig(episodes_per_task=1, steps=[1], **{**kw, "out_dir": old}))

    nan = _save(tmp_path, "nan", nan=True, **mw)  # errors every episode: a rerun retries them, counted once
    for _ in range(2):
        evaluate(
            nan, "metaworld:reach-v3", EvalConfig(episodes_per_task=2, steps=[1], **{**kw, "out_dir": tmp_path / "err"})
        )
    assert len((tmp_path / "err" / EPISODES_FILE).read_text().splitlines()) == 4
    assert [r["episodes"] for r in summarize(tmp_path / "err")] == [2]


def test_eval_refuses_set_ups_it_cannot_run(tmp_path, capsys):
    """Issue 12 #6: a negative resolution and a normalization.json of another action size are one-line errors
    (exit 2) before any episode, not a table of failures with exit status 0."""
    ckpt = _save(tmp_path, "mw", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1",
            "--max-steps", "2", "--out", str(tmp_path / "o")]  # fmt: skip
    assert cli_main([*argv, "--resolution=-5"]) == 2
    assert "resolution must be >= 0" in capsys.readouterr().err
    stats = {"stats": {"action": {"mean": [0.0] * 5, "std": [1.0] * 5}}, "modes": {"action": "mean_std"}}
    (ckpt / "normalization.json").write_text(json.dumps(stats))  # another data set's: 5 action dims, policy 4
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "normalization.json: statistics action." in err and "have 5 dims, the policy's action has 4" in err
    assert not (tmp_path / "o" / EPISODES_FILE).exists()

    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"]["horizon"] = "8"  # a string where an integer belongs
    (ckpt / "config.json").write_text(json.dumps(meta))
    assert cli_main(argv) == 2
    assert "config.json: policy field 'horizon' must be an integer, got '8'" in capsys.readouterr().err


def test_a_checkpoint_cannot_ask_to_run_code(tmp_path, capsys):
    """Issue 12 #13: `trust_remote_code` in a checkpoint's config.json is refused in one line unless the user
    passes it; the backbone folder's code (which would write a marker) never runs."""
    from vla_adapter import VLAPolicy

    ckpt = _save(tmp_path, "mw", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    code = tmp_path / "evil_backbone"
    code.mkdir()
    marker = tmp_path / "ran"
    (code / "modeling_evil.py").write_text(f"open({str(marker)!r}, 'w').write('x')\n")
    (code / "config.json").write_text(json.dumps({"model_type": "evil", "auto_map": {"AutoConfig": "modeling_evil.C"}}))
    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"].update(backbone=str(code), backbone_options={"trust_remote_code": True})
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="asks for trust_remote_code"):
        VLAPolicy.from_pretrained(ckpt)
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert cli_main(argv) == 2
    assert "asks for trust_remote_code" in capsys.readouterr().err and not marker.exists()


def test_eval_defaults_to_what_the_checkpoint_trained_on_and_warns(tmp_path, capsys):
    """Issue 12 #7: a checkpoint records its training data (recipes.describe_data); the evaluator takes its
    resolution and render mode from there and warns when told otherwise or when episodes are not held out."""
    from vla_adapter import VLAPolicy

    policy = make_policy("pi", action_dim=4, state_dim=39, image_keys=MW_IMAGE)
    policy.training_data = {"resolution": 32, "fast_render": True, "train_starts": {"reach-v3": [0, 1]}}
    ckpt = policy.save_pretrained(tmp_path / "mw")
    assert VLAPolicy.from_pretrained(ckpt).training_data == policy.training_data
    recs = evaluate(
        ckpt,
        "metaworld:reach-v3",
        EvalConfig(episodes_per_task=2, steps=[1], out_dir=tmp_path / "a", max_steps=2, progress=False),
    )
    assert {r["resolution"] for r in recs} == {32}
    err = capsys.readouterr().err
    assert "episodes [0, 1] of task reach-v3 start where the training data did: not held out" in err
    cfg = EvalConfig(steps=[1], out_dir=tmp_path / "b", max_steps=2, progress=False, first_episode=2, resolution=48,
                     fast_render=False)  # fmt: skip
    evaluate(ckpt, "metaworld:reach-v3", cfg)
    err = capsys.readouterr().err
    assert "trained on data with resolution=32; evaluating with 48" in err and "fast_render=True" in err
    assert "not held out" not in err
    # demonstrations from another seed's benchmark positions share none with the evaluator's: no warning
    policy.training_data = {**policy.training_data, "generator_seed": 1}
    ckpt = policy.save_pretrained(tmp_path / "mw_g1")
    evaluate(
        ckpt,
        "metaworld:reach-v3",
        EvalConfig(episodes_per_task=1, steps=[1], out_dir=tmp_path / "c", max_steps=2, progress=False),
    )
    assert "not held out" not in capsys.readouterr().err
