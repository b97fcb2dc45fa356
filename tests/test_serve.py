"""``vla-adapter serve`` against openpi's published client over a real socket, and the evaluator against it."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.train_tiny import make_policy
from vla_adapter.evaluate import read_episodes, run_episode
from vla_adapter.serve import PolicyServer, RemotePolicy, packb, unpackb

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")  # the dev extra has it
pytestmark = pytest.mark.usefixtures("one_thread")
LIBERO_CAMS = ["observation.images.image", "observation.images.wrist_image"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def served():
    """A tiny LIBERO-shaped flow_inn policy (8-d robot state + 20-d object state) served on a free port."""
    policy = make_policy("flow_inn", image_keys=LIBERO_CAMS, state_dim=28, action_dim=7).eval()
    server = PolicyServer(policy, host="127.0.0.1", port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield policy, server
    server.shutdown()
    thread.join(timeout=10)
    assert not thread.is_alive()


def _observation(rng) -> dict:
    return {
        "observation.images.image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation.images.wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=8).astype(np.float32),
        "observation.environment_state": rng.normal(size=20).astype(np.float32),
        "task": "pick up the ketchup and place it in the basket",
    }


def _direct(policy, obs: dict, seed: int) -> np.ndarray:
    batch = {k: torch.from_numpy(obs[k])[None] for k in LIBERO_CAMS}
    state = np.concatenate([obs["observation.state"], obs["observation.environment_state"]])
    batch["observation.state"], batch["task"] = torch.from_numpy(state)[None], [obs["task"]]
    torch.manual_seed(seed)
    return policy.predict_action_chunk(batch)[0].numpy()


def test_openpi_client_gets_metadata_and_the_policys_actions_in_both_key_conventions(served):
    policy, server = served
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    meta = client.get_server_metadata()
    assert (meta["head"], meta["num_steps"], meta["horizon"], meta["action_dim"], meta["state_dim"]) == (
        "flow_inn", 1, policy.config.horizon, 7, 28)  # fmt: skip
    assert meta["image_keys"] == LIBERO_CAMS

    obs = _observation(np.random.default_rng(0))
    torch.manual_seed(7)  # the server runs in this process: the same global generator draws the head's noise
    reply = client.infer(obs)
    expected = _direct(policy, obs, seed=7)
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (policy.config.horizon, 7)
    np.testing.assert_array_equal(reply["actions"], expected)
    assert reply["policy_timing"]["infer_ms"] > 0 and reply["server_timing"]["infer_ms"] > 0

    # openpi's LIBERO example keys (the robot state and the object state sent as one vector)
    openpi_obs = {
        "observation/image": obs["observation.images.image"],
        "observation/wrist_image": obs["observation.images.wrist_image"],
        "observation/state": np.concatenate([obs["observation.state"], obs["observation.environment_state"]]),
        "prompt": obs["task"],
    }
    torch.manual_seed(7)
    reply = client.infer(openpi_obs)
    np.testing.assert_array_equal(reply["actions"], expected)
    assert "prev_total_ms" in reply["server_timing"]

    # another step count for one request; a second image in (3, H, W) float [0, 1] is the same picture
    torch.manual_seed(7)
    four = client.infer({**obs, "num_steps": 4})["actions"]
    assert not np.array_equal(four, expected)
    chw = {**obs, "observation.images.wrist_image": obs["observation.images.wrist_image"].transpose(2, 0, 1) / 255.0}
    torch.manual_seed(7)
    np.testing.assert_allclose(client.infer(chw)["actions"], expected, atol=1e-5)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"observation.environment_state": None}, "28 entries (robot state + observation.environment_state"),
        ({"observation.images.image": np.zeros((64, 64), np.uint8)}, "observation.images.image must be an (H, W, 3)"),
        ({"task": None}, "must be the instruction string"),
        ({"observation.state": np.full(8, np.nan, np.float32)}, "NaN"),
        ({"num_steps": 0}, "num_steps must be a positive integer"),
    ],
)
def test_a_malformed_observation_is_a_text_error_and_the_server_goes_on(served, change, message):
    policy, server = served
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    obs = _observation(np.random.default_rng(1))
    bad = {k: v for k, v in {**obs, **change}.items() if v is not None}
    with pytest.raises(RuntimeError, match="Error in inference server") as err:
        client.infer(bad)
    assert message in str(err.value)
    assert client.infer(obs)["actions"].shape == (policy.config.horizon, 7)  # the same connection still serves
    client._ws.close()
    again = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)  # the next client
    assert again.infer(obs)["actions"].shape == (policy.config.horizon, 7)


def test_messages_round_trip_with_openpis_msgpack_convention():
    from openpi_client import msgpack_numpy

    value = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": "text", "d": [1, 2]}
    for decoded in (unpackb(msgpack_numpy.packb(value)), msgpack_numpy.unpackb(packb(value))):
        np.testing.assert_array_equal(decoded["a"], value["a"])
        assert decoded["a"].dtype == np.float32 and decoded["b"] == 3 and decoded["c"] == "text"
    with pytest.raises(ValueError, match="dtype object"):
        packb({"x": np.array([object()])})


def test_the_evaluators_loop_runs_a_served_policy_as_it_runs_the_checkpoint(tmp_path):
    """Meta-World reach, one episode of 24 steps: the actions through the server equal the local policy's."""
    from vla_adapter.envs.metaworld import MetaWorldEnv

    policy = make_policy("pi", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).eval()
    server = PolicyServer(policy, host="127.0.0.1", port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    remote = RemotePolicy(f"ws://127.0.0.1:{server.port}")
    assert remote.config == policy.config
    env = MetaWorldEnv("reach-v3", seed=0, resolution=32, fast_render=True)
    actions = {}
    try:
        for name, p in (("local", policy), ("remote", remote)):
            recorded = []
            step, env_step = env.step, env.step

            def record(action, render=True, _step=env_step, _rec=recorded):
                _rec.append(np.array(action))
                return _step(action, render=render)

            env.step = record
            torch.manual_seed(3)
            rec = run_episode(p, env, 0, num_steps=2, max_steps=24, append_object_state=False)
            env.step = step
            actions[name] = np.stack(recorded)
            assert rec["env_steps"] == 24 and len(rec["policy_ms_per_chunk"]) == 24 // policy.config.n_action_steps
        np.testing.assert_array_equal(actions["remote"], actions["local"])

        # the CLI's --policy-server mode writes episodes like a checkpoint's, with the server's identity
        from vla_adapter.cli import main as cli_main

        out = tmp_path / "served"
        argv = ["eval", "--policy-server", f"ws://127.0.0.1:{server.port}", "--suite", "metaworld:reach-v3",
                "--episodes-per-task", "1", "--steps", "1,2", "--resolution", "32", "--max-steps", "8",
                "--out", str(out)]  # fmt: skip
        assert cli_main(argv) == 0
        recs = read_episodes(out)
        assert [(r["num_steps"], r["env_steps"], r["error"]) for r in recs] == [(1, 8, None), (2, 8, None)]
        assert all(r["checkpoint"].startswith("ws://127.0.0.1:") for r in recs)
    finally:
        env.close()
        remote.close()
        server.shutdown()
        thread.join(timeout=10)


@pytest.mark.slow
def test_serve_command_serves_a_checkpoint_and_stops_cleanly_on_sigterm(tmp_path):
    ckpt = make_policy("groot", image_keys=LIBERO_CAMS, state_dim=28, action_dim=7).save_pretrained(tmp_path / "ck")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "vla_adapter.cli", "serve", "--checkpoint", str(ckpt), "--host", "127.0.0.1",
         "--port", "0", "--num-steps", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "serving" not in line and time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
        assert "serving groot (2 steps) on ws://127.0.0.1:" in line, line
        port = int(line.rsplit(":", 1)[1])
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
        meta = client.get_server_metadata()
        assert meta["num_steps"] == 2 and len(meta["checkpoint_sha256"]) == 16
        obs = _observation(np.random.default_rng(2))
        assert client.infer(obs)["actions"].shape == (meta["horizon"], 7)
        proc.send_signal(signal.SIGTERM)  # with a client still connected
        assert proc.wait(timeout=30) == 0
        assert "server stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_refuses_bad_input_in_one_line(tmp_path, capsys):
    from vla_adapter.cli import main as cli_main

    assert cli_main(["serve", "--checkpoint", str(tmp_path / "none")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["serve", "--checkpoint", str(tmp_path), "--num-steps", "0"]) == 2
    assert "--num-steps must be >= 1" in capsys.readouterr().err
    with pytest.raises(ConnectionError, match="no policy server at ws://127.0.0.1:9"):
        RemotePolicy("ws://127.0.0.1:9", timeout=5)
    with pytest.raises(ValueError, match="ws:// or wss://"):
        RemotePolicy("127.0.0.1:9")
