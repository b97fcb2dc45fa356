"""Action heads, registered by name: ``make_head(name, ...)`` with name one of ``HEADS`` (``vla-adapter heads``)."""

from vla_adapter.heads import diffusion, flow_inn, groot, l1, maniflow, meanflow, pi  # noqa: F401  (registers the heads)
from vla_adapter.heads.base import (
    HEADS,
    ActionHead,
    BackboneFeatures,
    HeadConfig,
    head_config,
    make_head,
    register_head,
)
from vla_adapter.heads.diffusion import DiffusionHead, DiffusionHeadConfig
from vla_adapter.heads.flow import FlowHeadConfig, FlowMatchingHead
from vla_adapter.heads.flow_inn import FlowINNHead, FlowINNHeadConfig
from vla_adapter.heads.groot import GrootHead, GrootHeadConfig
from vla_adapter.heads.inn import AdditiveCouplingINN
from vla_adapter.heads.l1 import L1Head, L1HeadConfig
from vla_adapter.heads.maniflow import ManiFlowHead, ManiFlowHeadConfig
from vla_adapter.heads.meanflow import MeanFlowHead, MeanFlowHeadConfig
from vla_adapter.heads.pi import PiHead, PiHeadConfig

__all__ = [
    "HEADS",
    "ActionHead",
    "AdditiveCouplingINN",
    "BackboneFeatures",
    "DiffusionHead",
    "DiffusionHeadConfig",
    "FlowHeadConfig",
    "FlowINNHead",
    "FlowINNHeadConfig",
    "FlowMatchingHead",
    "GrootHead",
    "GrootHeadConfig",
    "HeadConfig",
    "L1Head",
    "L1HeadConfig",
    "ManiFlowHead",
    "ManiFlowHeadConfig",
    "MeanFlowHead",
    "MeanFlowHeadConfig",
    "PiHead",
    "PiHeadConfig",
    "head_config",
    "make_head",
    "register_head",
]
