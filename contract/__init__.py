"""The contract shared by server, client, model, simulator and evaluator: geometry, wire format, REST bodies, scenes.

Data flows one way: contract ← model ← client → (HTTP) → server → storage.  This package
imports none of them.
"""

from nmp.contract.geometry import BevSpec, GridSpec, Pose, TileKey, footprint_tiles, read_prior, write_prior

__all__ = ["BevSpec", "GridSpec", "Pose", "TileKey", "footprint_tiles", "read_prior", "write_prior"]
