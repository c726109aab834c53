"""NMP fusion modules: positional embeddings, C2P attention, ConvGRU, moving average, and the stage composing them."""

from model.fusion.c2p import C2PAttention
from model.fusion.convgru import ConvGRU, ConvGRUOutput
from model.fusion.moving_average import MovingAverageFusion
from model.fusion.positional import PositionalEmbedding
from model.fusion.prior_fusion import PRIOR_LIMIT, FusionMode, FusionOutput, PriorFusion
from model.fusion.prior_gate import PriorGate

__all__ = [
    "PRIOR_LIMIT",
    "C2PAttention",
    "ConvGRU",
    "ConvGRUOutput",
    "FusionMode",
    "FusionOutput",
    "MovingAverageFusion",
    "PositionalEmbedding",
    "PriorFusion",
    "PriorGate",
]
