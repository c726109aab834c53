"""Errors raised by the world sources.

Foreign exceptions (``xml.etree.ElementTree.ParseError``, ``OSError``, a failed ``pip``) are
converted at the boundary, so a caller sees one of these with a message that names the file
and the element, attribute or line at fault::

    WorldError                          anything a world source cannot turn into a World
     ├── WorldNotFoundError             the input file does not exist (also a FileNotFoundError)
     ├── NetFormatError                 a SUMO .net.xml that is not well-formed or lacks a field (also a ValueError)
     └── FetchError                     the SUMO wheel could not be downloaded or lacks the network
"""

from __future__ import annotations


class WorldError(Exception):
    """Base class: a world source could not produce a World."""


class WorldNotFoundError(WorldError, FileNotFoundError):
    """The network file named does not exist."""


class NetFormatError(WorldError, ValueError):
    """A network file that is corrupt, truncated, or missing a required attribute."""


class FetchError(WorldError):
    """Fetching a network from the package registry failed."""
