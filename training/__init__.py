"""Training and evaluation of the NMP model on simulated multi-traversal data (paper §4).

Stage 1 trains a base model (encoder + decoder) on single frames; stage 2 freezes the encoder
and trains PE + C2P + ConvGRU + decoder on chronological sequences with an in-memory global
prior (contract geometry, float16 tiles); evaluation compares baseline and +NMP from the same
frozen encoder.  ``nmp-train`` and ``nmp-eval`` are the command lines; configs are TOML files.
``nmp-train paper`` makes the paper's tables (the registry in ``training/tables/``) under the config's results
folder only; ``nmp-train release`` is the one step that copies checkpoints into ``model/checkpoints/``.

Data flows one way: this package reads datasets and uses ``model`` and ``contract``; nothing
in ``model``, ``client`` or ``server`` imports it.
"""

from nmp.training.config import ConfigError, ExperimentConfig, load_config

__all__ = ["ConfigError", "ExperimentConfig", "load_config"]
