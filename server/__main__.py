"""``python -m nmp.server --store DIR --host H --port P``: same as ``nmp-server``."""

from nmp.server.cli import main

raise SystemExit(main())
