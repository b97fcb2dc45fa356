"""Action heads, registered by name: ``make_head("pi" | "groot" | "flow_inn" | "l1", ...)``."""

from vla_adapter.heads import flow_inn, groot, l1, pi  # noqa: F401  (registers the heads)
from vla_adapter.heads.base import (
    HEADS,
    ActionHead,
    BackboneFeatures,
    HeadConfig,
    head_config,
    make_head,
    register_head,
)
from vla_adapter.heads.flow import FlowHeadConfig, FlowMatchingHead
from vla_adapter.heads.flow_inn import FlowINNHead, FlowINNHeadConfig
from vla_adapter.heads.groot import GrootHead, GrootHeadConfig
from vla_adapter.heads.inn import AdditiveCouplingINN
from vla_adapter.heads.l1 import L1Head, L1HeadConfig
from vla_adapter.heads.pi import PiHead, PiHeadConfig

__all__ = [
    "HEADS",
    "ActionHead",
    "AdditiveCouplingINN",
    "BackboneFeatures",
    "FlowHeadConfig",
    "FlowINNHead",
    "FlowINNHeadConfig",
    "FlowMatchingHead",
    "GrootHead",
    "GrootHeadConfig",
    "HeadConfig",
    "L1Head",
    "L1HeadConfig",
    "PiHead",
    "PiHeadConfig",
    "head_config",
    "make_head",
    "register_head",
]
