"""Interoperability with the field's dataset formats (``interop.nuscenes``: nuScenes v1.0 both ways).

Nothing in ``model/``, ``sim/``, ``training/``, ``evaluation/`` or ``client/`` imports this package:
it reads and writes the project's own dataset folders (docs/simulator.md) and scene files
(docs/scene-format.md), so every consumer of those works on imported data unchanged.
"""
