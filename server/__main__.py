"""``python -m server --store DIR --host H --port P``: same as ``nmp-server``."""

from server.cli import main

raise SystemExit(main())
