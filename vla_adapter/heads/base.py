"""The head interface: features in, action chunks out.

A head never sees the backbone, only :class:`BackboneFeatures` (and the robot state). That is what
makes heads pluggable behind any VLM. Every head is registered by name and built by :func:`make_head`.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from vla_adapter.fields import checked, non_negative, positive, validate


@dataclass
class BackboneFeatures:
    """Hidden states of K tapped backbone layers, at the same token positions in every layer."""

    hidden: torch.Tensor  # (B, K, L, D)
    mask: torch.Tensor  # (B, L) bool, True where a position is a real token

    def __post_init__(self):
        if self.hidden.dim() != 4:
            raise ValueError(f"BackboneFeatures.hidden must be (B, K, L, D), got shape {tuple(self.hidden.shape)}")
        b, _, length, _ = self.hidden.shape
        if tuple(self.mask.shape) != (b, length):
            raise ValueError(f"BackboneFeatures.mask must be (B, L) = {(b, length)}, got {tuple(self.mask.shape)}")
        if self.mask.dtype != torch.bool:
            self.mask = self.mask.bool()

    def pooled(self, tap: int = -1) -> torch.Tensor:
        """Masked mean over real positions of one tap: (B, D)."""
        h = self.hidden[:, tap]  # (B, L, D)
        m = self.mask.unsqueeze(-1).to(h.dtype)  # (B, L, 1)
        return (h * m).sum(1) / m.sum(1).clamp_min(1.0)


@dataclass
class HeadConfig:
    """Fields every head has. Subclasses add their own, one comment each, validated in __post_init__."""

    action_dim: int = checked(rule="> 0", ok=positive)  # A: real action dims per step
    horizon: int = checked(rule="> 0", ok=positive)  # H: actions per chunk
    feature_dim: int = checked(rule="> 0", ok=positive)  # D: width of the backbone hidden states
    state_dim: int = checked(0, ">= 0", non_negative)  # S: robot state dims (0 = the head takes no state)
    num_taps: int = checked(3, "> 0", positive)  # K: backbone layers the features hold

    def __post_init__(self):
        validate(self)  # every field rule of the subclass too (Literal choices, checked fields)


class ActionHead(nn.Module):
    """Base class: exactly two methods, ``compute_loss`` and ``sample_actions``."""

    config_class: ClassVar[type[HeadConfig]] = HeadConfig
    name: ClassVar[str] = ""
    steps_matter: ClassVar[bool] = True  # False: one pass whatever num_steps is (l1); benchmarks time it once

    def __init__(self, config: HeadConfig):
        super().__init__()
        self.config = config

    def compute_loss(
        self,
        features: BackboneFeatures,
        actions: torch.Tensor,  # (B, H, A), normalized
        state: torch.Tensor | None = None,  # (B, S), normalized
        action_mask: torch.Tensor | None = None,  # (B, H) or (B, H, A) bool, True = real
        noise: torch.Tensor | None = None,  # (B, H, A): the training noise, drawn by the head when None
        time: torch.Tensor | None = None,  # (B,): the training times, drawn by the head when None
    ) -> dict[str, torch.Tensor]:
        """``{"loss": scalar, ...its parts}``."""
        raise NotImplementedError

    def sample_actions(
        self,
        features: BackboneFeatures,
        state: torch.Tensor | None = None,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,  # (B, H, A)
        generator: torch.Generator | None = None,  # draws the noise where none is given (None: the global RNG)
    ) -> torch.Tensor:  # (B, H, A), normalized
        raise NotImplementedError

    def training_draws(self, x1: torch.Tensor, noise, time, time_shape: tuple = (), what: str = ""):
        """``noise`` and ``time`` as given, or from ``draw_noise_and_time`` where None; one-line error unless
        they are (B, H, A) and (B, *time_shape) (``what`` names the time's parts in that message)."""
        b = x1.shape[0]
        if noise is None or time is None:
            drawn_noise, drawn_time = self.draw_noise_and_time(b, x1.device)
            noise = drawn_noise if noise is None else noise
            time = drawn_time if time is None else time
        want = (b, *time_shape)
        if tuple(noise.shape) != tuple(x1.shape) or tuple(time.shape) != want:
            raise ValueError(
                f"noise must be {tuple(x1.shape)} and time {want}{what}, got {tuple(noise.shape)} and "
                f"{tuple(time.shape)}"
            )
        return noise, time

    # ---- input checks shared by every head (cheap, before any heavy work) ----
    def check_inputs(self, features: BackboneFeatures, state, actions=None) -> None:
        cfg = self.config
        if features.hidden.shape[1] != cfg.num_taps or features.hidden.shape[-1] != cfg.feature_dim:
            raise ValueError(
                f"{self.name} head expects features (B, K={cfg.num_taps}, L, D={cfg.feature_dim}), "
                f"got {tuple(features.hidden.shape)}"
            )
        b = features.hidden.shape[0]
        if cfg.state_dim > 0:
            if state is None:
                raise ValueError(f"{self.name} head was built with state_dim={cfg.state_dim} but got no state")
            if tuple(state.shape) != (b, cfg.state_dim):
                raise ValueError(f"state must be (B, S) = {(b, cfg.state_dim)}, got {tuple(state.shape)}")
            if not torch.isfinite(state).all():
                raise ValueError("state contains NaN or inf")
        if actions is not None:
            if tuple(actions.shape) != (b, cfg.horizon, cfg.action_dim):
                raise ValueError(
                    f"actions must be (B, H, A) = {(b, cfg.horizon, cfg.action_dim)}, got {tuple(actions.shape)}"
                )
            if not torch.isfinite(actions).all():
                raise ValueError("actions contain NaN or inf")


HEADS: dict[str, type[ActionHead]] = {}


def register_head(name: str):
    def wrap(cls: type[ActionHead]) -> type[ActionHead]:
        if name in HEADS:
            raise ValueError(f"head {name!r} is already registered")
        cls.name = name
        HEADS[name] = cls
        return cls

    return wrap


def make_head(name: str, *, action_dim: int, horizon: int, feature_dim: int, state_dim: int = 0, **options):
    """Build a registered head: ``make_head("flow_inn", action_dim=7, horizon=8, feature_dim=128)``."""
    config = head_config(name, action_dim=action_dim, horizon=horizon, feature_dim=feature_dim, state_dim=state_dim,
                         **options)  # fmt: skip
    return HEADS[name](config)


def head_config(name: str, **fields) -> HeadConfig:
    """The validated config of a registered head (cheap: use it to check options before heavy work)."""
    if name not in HEADS:
        close = difflib.get_close_matches(name, list(HEADS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown head {name!r}{hint}; known heads: {', '.join(sorted(HEADS))}")
    cls = HEADS[name]
    known = {f.name for f in dataclasses.fields(cls.config_class)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for head {name!r}; options: {sorted(known)}")
    return cls.config_class(**fields)


def expand_action_mask(action_mask: torch.Tensor | None, actions: torch.Tensor) -> torch.Tensor:
    """(B, H) or (B, H, A) bool mask -> (B, H, A) float; None -> all ones."""
    if action_mask is None:
        return torch.ones_like(actions)
    m = action_mask.bool()
    if m.dim() == 2:
        m = m.unsqueeze(-1)
    if m.shape[:2] != actions.shape[:2] or m.shape[-1] not in (1, actions.shape[-1]):
        raise ValueError(
            f"action_mask must be (B, H) or (B, H, A) for actions {tuple(actions.shape)}, "
            f"got {tuple(action_mask.shape)}"
        )
    return m.expand_as(actions).to(actions.dtype)
