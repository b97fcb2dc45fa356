"""Action chunks: for each frame the next H actions, with a padding mask at episode ends.

    ds = ChunkedDataset(LeRobotDataset(root), horizon=8)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, collate_fn=collate)
    batch = next(iter(loader))   # exactly what VLAPolicy.forward takes:
    # observation.images.<camera> uint8 (B, H_img, W_img, 3), observation.state (B, S), task [B str],
    # action (B, H, A), action_is_pad (B, H) bool

Frame t of an episode of length T gets actions t .. t + H - 1; steps past the end repeat the last
action (as LeRobot does) and are marked ``action_is_pad = True``, so every loss masks them.
"""

from __future__ import annotations

import numpy as np
import torch

from vla_adapter.data.lerobot import ACTION, STATE, TASK, LeRobotDataset

OBJECT_STATE = "observation.environment_state"  # the privileged object state the scripted generator records


def state_keys(append_object_state: bool) -> list[str]:
    """The keys concatenated, in order, into the policy's ``observation.state``: the robot state, then (when
    appended) the object state. Training (``ChunkedDataset(state_keys=...)``) and evaluation
    (``evaluate.policy_observation``) both build the state from this one list."""
    return [STATE, OBJECT_STATE] if append_object_state else [STATE]


def chunk_indices(start: int, end: int, row: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the next ``horizon`` actions of frame ``row`` in the episode [start, end), and the pad mask."""
    idx = row + np.arange(horizon)  # (H,)
    pad = idx >= end
    return np.minimum(idx, end - 1), pad


class ChunkedDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        dataset: LeRobotDataset,
        horizon: int,
        image_keys: list[str] | None = None,
        state_keys: list[str] | None = None,
    ):
        """``state_keys``: numeric keys concatenated, in order, into ``observation.state`` (default: the state
        alone); e.g. ``["observation.state", "observation.environment_state"]`` appends the privileged object
        state the scripted generator records."""
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.ds, self.horizon = dataset, horizon
        arrays = {**({STATE: dataset.state} if dataset.state is not None else {}), **dataset.extra}
        keys = ([STATE] if dataset.state is not None else []) if state_keys is None else list(state_keys)
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise KeyError(f"state key(s) {missing} not in the dataset; it has {sorted(arrays)}")
        self.state = np.concatenate([arrays[k] for k in keys], axis=1) if keys else None  # (N, S)
        self.image_keys = list(dataset.map.cameras) if image_keys is None else list(image_keys)
        missing = [k for k in self.image_keys if k not in dataset.map.cameras]
        if missing:
            raise KeyError(f"camera(s) {missing} not in the dataset; it has {sorted(dataset.map.cameras)}")
        ends = np.empty(len(dataset), dtype=np.int64)  # (N,) end row of each frame's episode
        for start, end in dataset.episode_bounds.values():
            ends[start:end] = end
        self.ends = ends

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, row: int) -> dict:
        idx, pad = chunk_indices(0, int(self.ends[row]), row, self.horizon)
        out = {k: torch.from_numpy(np.ascontiguousarray(self.ds.image(row, k))) for k in self.image_keys}  # (H, W, 3)
        if self.state is not None:
            out[STATE] = torch.from_numpy(self.state[row])  # (S,)
        out[TASK] = self.ds.task(row)
        out[ACTION] = torch.from_numpy(self.ds.action[idx])  # (H, A)
        out["action_is_pad"] = torch.from_numpy(pad)  # (H,)
        return out


def collate(items: list[dict]) -> dict:
    """Stacks tensors along a new batch dim; ``task`` stays a list of strings."""
    return {k: [it[k] for it in items] if k == TASK else torch.stack([it[k] for it in items]) for k in items[0]}
