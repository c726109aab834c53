"""The vector map and what reads it, below everything that does: the simulator, evaluation, interop, the client.

* :mod:`nmp.maps.world` — :class:`World`: the vector map and road graph (``world.json``);
* :mod:`nmp.maps.gt` — the GT rasteriser (HDMapNet protocol) on the BEV grid;
* :mod:`nmp.maps.raster` — the spatial index and polyline/polygon drawing it uses;
* :mod:`nmp.maps.vectors` — :class:`MapElement` and GeoJSON in and out;
* :mod:`nmp.maps.vector_gt` — the world's map elements seen from a pose;
* :mod:`nmp.maps.polyline`, :mod:`nmp.maps.surface` — polyline helpers and road surfaces from lines.
"""
