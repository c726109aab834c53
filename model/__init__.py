"""The Neural Map Prior model: pluggable BEV encoders, prior fusion (PE, C2P, ConvGRU, moving average), decoder.

Data flows ``contract ← model ← client``: this package imports only the contract and torch.
"""

from nmp.model.checkpoints import (
    CheckpointError,
    CheckpointMeta,
    LoadedModel,
    default_model,
    load_checkpoint,
    model_digest,
    save_checkpoint,
)
from nmp.model.decoder import MapDecoder
from nmp.model.encoders import (
    BevEncoder,
    GeometricEncoder,
    LSSEncoder,
    available_encoders,
    build_encoder,
    register_encoder,
)
from nmp.model.fusion import (
    PRIOR_LIMIT,
    C2PAttention,
    ConvGRU,
    FusionOutput,
    MovingAverageFusion,
    PositionalEmbedding,
    PriorFusion,
)
from nmp.model.losses import MapLoss
from nmp.model.nmp import PRESETS, NMPConfig, NMPModel, NMPOutput

__all__ = [
    "PRESETS",
    "PRIOR_LIMIT",
    "BevEncoder",
    "C2PAttention",
    "CheckpointError",
    "CheckpointMeta",
    "ConvGRU",
    "FusionOutput",
    "GeometricEncoder",
    "LSSEncoder",
    "LoadedModel",
    "MapDecoder",
    "MapLoss",
    "MovingAverageFusion",
    "NMPConfig",
    "NMPModel",
    "NMPOutput",
    "PositionalEmbedding",
    "PriorFusion",
    "available_encoders",
    "build_encoder",
    "default_model",
    "load_checkpoint",
    "model_digest",
    "register_encoder",
    "save_checkpoint",
]
