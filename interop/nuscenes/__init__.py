"""nuScenes v1.0 both ways: :func:`import_nuscenes` (dataroot → dataset folders), :func:`export_nuscenes`.

Modules: ``tables`` (the v1.0 tables, validated), ``mapexp`` (map expansion ↔ vector map),
``splits`` (original, geography and custom splits), ``importer``, ``exporter``, ``devkit`` (the
official devkit in its own venv), ``devkit_check`` (runs inside it), ``cli`` (``nmp-nuscenes``).
"""

from nmp.interop.nuscenes.exporter import export_nuscenes
from nmp.interop.nuscenes.importer import import_nuscenes
from nmp.interop.nuscenes.tables import NuScenesFormatError

__all__ = ["NuScenesFormatError", "export_nuscenes", "import_nuscenes"]
