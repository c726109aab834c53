"""Pluggable BEV encoders ``F_enc``; importing this package registers the built-in ones."""

from nmp.model.encoders.base import BevEncoder, available_encoders, build_encoder, check_camera_inputs, register_encoder
from nmp.model.encoders.geometric import GeometricEncoder
from nmp.model.encoders.lss import LSSEncoder

__all__ = [
    "BevEncoder",
    "GeometricEncoder",
    "LSSEncoder",
    "available_encoders",
    "build_encoder",
    "check_camera_inputs",
    "register_encoder",
]
