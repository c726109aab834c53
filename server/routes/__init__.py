"""HTTP routes, thin: parse, delegate to :mod:`server.tile_service` / the store, shape the response."""
