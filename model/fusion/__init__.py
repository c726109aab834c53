"""NMP fusion modules: positional embeddings, C2P attention, ConvGRU, moving average, and the stage composing them."""

from nmp.model.fusion.c2p import C2PAttention
from nmp.model.fusion.convgru import ConvGRU, ConvGRUOutput
from nmp.model.fusion.moving_average import MovingAverageFusion
from nmp.model.fusion.positional import PositionalEmbedding
from nmp.model.fusion.prior_fusion import PRIOR_LIMIT, FusionMode, FusionOutput, PriorFusion
from nmp.model.fusion.prior_gate import PriorGate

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
