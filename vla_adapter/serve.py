"""``vla-adapter serve``: a checkpoint behind openpi's websocket protocol, so robots and simulator loops written
for openpi's published client (``openpi_client.websocket_client_policy.WebsocketClientPolicy``) work unchanged.

    vla-adapter serve --checkpoint outputs/libero_flow_inn/checkpoints/step_003000 --port 8000

The protocol, as openpi's ``serve_policy.py`` speaks it:

- on connect the server sends one binary message, the metadata (msgpack): head, steps, horizon, action dim,
  image keys, state dim, the policy's config and what it was trained on;
- each binary message from the client is one unbatched observation (msgpack; numpy arrays as
  ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": list}``); the reply is
  ``{"actions": (H, A) float32 in robot units, "policy_timing": {...}, "server_timing": {...}}`` (ms);
- a request that cannot be served gets a text message saying what was wrong (openpi's client raises it as an
  error) and the connection stays open.

Observations use the dataset's keys (``observation.images.<cam>`` uint8 (H, W, 3), ``observation.state``,
``task``) or openpi's LIBERO example's (``observation/image``, ``observation/wrist_image``,
``observation/state``, ``prompt``). A policy trained with the privileged object state appended (the embedded
default) also needs ``observation.environment_state``, or the whole state in ``observation.state``. An optional
``num_steps`` in a request overrides the server's step count for that request (``vla-adapter eval
--policy-server`` sweeps step counts that way).

``RemotePolicy`` is the other end for our own evaluator: the policy contract (``select_action``, ``reset``,
``config``) over a socket.
"""

from __future__ import annotations

import collections
import contextlib
import signal
import threading
import time
import traceback

import numpy as np

# openpi's LIBERO example client -> the dataset's keys
OPENPI_KEYS = {
    "observation/image": "observation.images.image",
    "observation/wrist_image": "observation.images.wrist_image",
    "observation/state": "observation.state",
    "prompt": "task",
}
ENVIRONMENT_STATE = "observation.environment_state"


def _require_extra() -> None:
    try:
        import msgpack  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as e:
        raise ModuleNotFoundError(
            f"serving needs websockets and msgpack ({e}): pip install 'vla_adapter[serve]'"
        ) from None


# ---------------------------------------------------------------- msgpack with numpy arrays
def _pack_default(obj):
    # IMPORTANT: byte-string keys, as openpi's msgpack_numpy writes them: its client only recognises those
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OVc":
            raise ValueError(f"cannot send an array of dtype {obj.dtype}")
        obj = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _unpack_hook(obj: dict):
    def get(name: str):
        return obj[name.encode()] if name.encode() in obj else obj[name]

    if b"__ndarray__" in obj or "__ndarray__" in obj:
        return np.frombuffer(get("data"), dtype=np.dtype(get("dtype"))).reshape(get("shape")).copy()  # writable
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        return np.dtype(get("dtype")).type(get("data"))
    return obj


def packb(obj) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes):
    import msgpack

    return msgpack.unpackb(data, object_hook=_unpack_hook, strict_map_key=False)


# ---------------------------------------------------------------- requests
def request_batch(obs, config) -> dict:
    """One unbatched request -> the policy's batch of one; ValueError naming the first thing wrong."""
    import torch

    if not isinstance(obs, dict):
        raise ValueError(f"an observation must be a map of keys to values, got {type(obs).__name__}")
    obs = {(k.decode() if isinstance(k, bytes) else k): v for k, v in obs.items()}
    obs = {OPENPI_KEYS.get(k, k): v for k, v in obs.items()}
    batch = {}
    for key in config.image_keys:
        img = obs.get(key)
        if not isinstance(img, np.ndarray) or img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
            got = f"shape {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ValueError(f"{key} must be an (H, W, 3) uint8 image, got {got}")
        if img.shape[-1] != 3:  # (3, H, W)
            img = img.transpose(1, 2, 0)
        if img.dtype != np.uint8:
            if not np.issubdtype(img.dtype, np.floating) or not np.isfinite(img).all():
                raise ValueError(f"{key} must be uint8 (or float in [0, 1]), got {img.dtype}")
            img = (np.clip(img, 0.0, 1.0) * 255).round().astype(np.uint8)
        batch[key] = torch.from_numpy(np.ascontiguousarray(img))[None]  # (1, H, W, 3)
    task = obs.get(config.task_key)
    if isinstance(task, bytes):
        task = task.decode()
    if not isinstance(task, str):
        raise ValueError(f"{config.task_key!r} (or 'prompt') must be the instruction string, got {type(task).__name__}")
    batch[config.task_key] = [task]
    if config.state_dim:
        parts = [obs.get(config.state_key)] + ([obs[ENVIRONMENT_STATE]] if ENVIRONMENT_STATE in obs else [])
        if parts[0] is None:
            raise ValueError(f"{config.state_key!r} (or 'observation/state') is missing: the policy reads a state")
        state = np.concatenate([np.asarray(p, dtype=np.float32).reshape(-1) for p in parts])
        if state.shape != (config.state_dim,):
            hint = (
                f" (robot state + {ENVIRONMENT_STATE}: it was trained with the privileged object state)"
                if ENVIRONMENT_STATE not in obs and state.size < config.state_dim
                else ""
            )
            raise ValueError(f"the state must have {config.state_dim} entries{hint}, got {state.size}")
        if not np.isfinite(state).all():
            raise ValueError("the state contains NaN or inf")
        batch[config.state_key] = torch.from_numpy(state)[None]  # (1, S)
    return batch


def _num_steps(obs, default: int | None) -> int | None:
    n = obs.get("num_steps", obs.get(b"num_steps")) if isinstance(obs, dict) else None
    if n is None:
        return default
    if isinstance(n, np.generic):
        n = n.item()
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"num_steps must be a positive integer, got {n!r}")
    return n


# ---------------------------------------------------------------- the server
class PolicyServer:
    """Serves one policy; connections are handled one thread each, inference one request at a time."""

    def __init__(self, policy, num_steps: int | None = None, host: str = "0.0.0.0", port: int = 8000,
                 metadata: dict | None = None):  # fmt: skip
        _require_extra()
        from websockets.sync.server import serve

        self.policy, self.num_steps = policy.eval(), num_steps
        self.metadata = {**policy_metadata(policy, num_steps), **(metadata or {})}
        self._lock = threading.Lock()
        self._server = serve(self._handle, host, port, compression=None, max_size=None)
        self.port = self._server.socket.getsockname()[1]  # port 0 = any free port

    def infer(self, obs) -> dict:
        """One request -> the reply (ValueError on a malformed observation)."""
        import torch

        batch = request_batch(obs, self.policy.config)
        steps = _num_steps(obs, self.num_steps)
        split: dict = {}
        with self._lock, torch.no_grad():
            t0 = time.perf_counter()
            chunk = self.policy.predict_action_chunk(batch, num_steps=steps, timing=split)  # (1, H, A) robot units
            infer_ms = (time.perf_counter() - t0) * 1e3
        timing = {"infer_ms": infer_ms, **{k: float(v) for k, v in split.items()}}
        return {"actions": chunk[0].float().cpu().numpy(), "policy_timing": timing}

    def _handle(self, conn) -> None:
        from websockets.exceptions import ConnectionClosed

        conn.send(packb(self.metadata))
        prev_total_ms = None
        while True:
            try:
                message = conn.recv()
            except ConnectionClosed:
                return
            t0 = time.perf_counter()
            try:
                if isinstance(message, str):
                    raise ValueError("send observations as binary msgpack messages, not text")
                reply = self.infer(unpackb(message))
            except ValueError as e:  # the client's mistake: said, and the connection stays open
                conn.send(f"error: {e}")
                continue
            except Exception:  # noqa: BLE001 - the server's failure: the traceback goes to the client, as openpi's
                conn.send(traceback.format_exc())
                continue
            reply["server_timing"] = {"infer_ms": (time.perf_counter() - t0) * 1e3}
            if prev_total_ms is not None:
                reply["server_timing"]["prev_total_ms"] = prev_total_ms
            conn.send(packb(reply))
            prev_total_ms = (time.perf_counter() - t0) * 1e3

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def shutdown(self) -> None:
        """Stops accepting, closes open connections (code 1001) and waits for their handlers."""
        self._server.shutdown()


def policy_metadata(policy, num_steps: int | None) -> dict:
    """What a client learns on connect (openpi's clients read it with ``get_server_metadata()``)."""
    from vla_adapter import __version__

    cfg = policy.config
    return {
        "server": f"vla_adapter {__version__}",
        "head": cfg.head,
        "num_steps": num_steps if num_steps is not None else policy.head.config.num_steps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "action_dim": cfg.action_dim,
        "state_dim": cfg.state_dim,
        "image_keys": list(cfg.image_keys),
        "policy_config": cfg.to_dict(),
        "training_data": dict(getattr(policy, "training_data", {}) or {}),
    }


def serve(checkpoint: str, host: str = "0.0.0.0", port: int = 8000, num_steps: int | None = None,
          device: str = "cpu", trust_remote_code: bool = False, ready=print) -> None:  # fmt: skip
    """Loads the checkpoint and serves it until SIGINT or SIGTERM (then closes connections and returns)."""
    from vla_adapter.bench import check_device
    from vla_adapter.evaluate import checkpoint_digest
    from vla_adapter.policy import VLAPolicy

    if num_steps is not None and num_steps < 1:
        raise ValueError(f"--num-steps must be >= 1, got {num_steps}")
    _require_extra()
    check_device(device)
    from vla_adapter.hub import resolve_checkpoint

    checkpoint = resolve_checkpoint(checkpoint)  # a folder, or a hub id's cached snapshot
    policy = VLAPolicy.from_pretrained(checkpoint, device=device, trust_remote_code=trust_remote_code)
    server = PolicyServer(policy, num_steps, host, port, metadata={"checkpoint_sha256": checkpoint_digest(checkpoint)})
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    thread = threading.Thread(target=server.serve_forever, name="vla-adapter-serve", daemon=True)
    thread.start()
    ready(f"serving {policy.config.head} ({server.metadata['num_steps']} steps) on ws://{host}:{server.port}")
    try:
        while not stop.wait(0.2) and thread.is_alive():
            pass
    finally:
        server.shutdown()
        thread.join(timeout=10)
        for s, handler in previous.items():
            signal.signal(s, handler)
    ready("server stopped")


# ---------------------------------------------------------------- the client our evaluator uses
class RemotePolicy:
    """The policy contract over a socket: ``select_action(batch, num_steps)`` -> (1, A), ``reset()``, ``config``
    (the served policy's), ``training_data``. ``timing``, when given, gets the server's split of its inference
    time; a ``generator`` cannot cross the socket (openpi's protocol has no seed): the server draws its own noise."""

    def __init__(self, uri: str, timeout: float = 30.0):
        _require_extra()
        from websockets.sync.client import connect

        from vla_adapter.config import PolicyConfig

        if not uri.startswith(("ws://", "wss://")):
            raise ValueError(f"--policy-server must be a ws:// or wss:// address, got {uri!r}")
        self._stack = contextlib.ExitStack()  # the connection as a context (websockets >= 17.1 warns otherwise)
        try:
            self._ws = self._stack.enter_context(connect(uri, compression=None, max_size=None, open_timeout=timeout))
        except OSError as e:
            raise ConnectionError(f"no policy server at {uri} ({e})") from None
        self.metadata = unpackb(self._ws.recv(timeout=timeout))
        self.uri = uri
        self.config = PolicyConfig.from_dict(self.metadata["policy_config"], where=f"{uri} metadata")
        self.training_data = self.metadata.get("training_data", {})
        self._queue: collections.deque = collections.deque()

    def predict_action_chunk(
        self, batch: dict, num_steps: int | None = None, generator=None, timing: dict | None = None
    ) -> np.ndarray:
        """(1, H, A) for a batch of one, as ``VLAPolicy.predict_action_chunk`` returns it."""
        obs = {k: (v[0].numpy() if hasattr(v, "numpy") else v[0]) for k, v in batch.items()}
        if num_steps is not None:
            obs["num_steps"] = int(num_steps)
        self._ws.send(packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(f"policy server {self.uri}: {reply.strip()}")
        reply = unpackb(reply)
        if timing is not None:
            timing.update(reply.get("policy_timing", {}))
        return np.asarray(reply["actions"], dtype=np.float32)[None]

    def select_action(self, batch: dict, num_steps: int | None = None, generator=None, timing: dict | None = None):
        import torch

        if not self._queue:
            chunk = self.predict_action_chunk(batch, num_steps, timing=timing)[0, : self.config.n_action_steps]
            self._queue.extend(torch.from_numpy(a.copy())[None] for a in chunk)
        return self._queue.popleft()

    def reset(self) -> None:
        self._queue.clear()

    def eval(self) -> RemotePolicy:
        return self

    def close(self) -> None:
        self._stack.close()
