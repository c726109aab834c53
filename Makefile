# The two commands of the README:  `make demo` (the main job)  and  `make test` (the tests; CI runs it).
# Both create the virtual environment on first use, from pyproject.toml alone.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# The official nuScenes devkit in its own venv (it pins numpy<2): the round-trip tests load exports with it.
NUSCENES_STAMP := .venv-nuscenes/.stamp

.PHONY: demo demo-change viewer serve test fleet lint clean paper paper-tables release reproduce reproduce-tiny test-packages viewer-assets viewer-assets-if-possible

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The web map's Leaflet (docs/api.md "The web map"), fetched at install time from the npm registry, checked against
# its pinned integrity, into server/viewer/vendor/ (gitignored; package data when present). Nothing at run time.
LEAFLET_VERSION   := 1.9.4
LEAFLET_INTEGRITY := sha512-nxS1ynzJOmOlHp+iL3FyWqK89GtNL8U8rvlMOsQdTTssxZwCXh8N2NB3GDQOL+YR3XnWyZAxwQixURb+FA74PA==
LEAFLET           := server/viewer/vendor/leaflet
LEAFLET_STAMP     := $(LEAFLET)/.leaflet-$(LEAFLET_VERSION)

viewer-assets: $(LEAFLET_STAMP)

# demo and serve run without it (the web map answers 503 saying how to install it); make test and make viewer need it.
viewer-assets-if-possible:
	@$(MAKE) -s --no-print-directory $(LEAFLET_STAMP) || echo "(the web map stays off without Leaflet: make viewer-assets)"

$(LEAFLET_STAMP):
	@command -v npm >/dev/null || { echo "the web map needs npm to fetch leaflet@$(LEAFLET_VERSION) (apt-get install -y npm)"; exit 1; }
	rm -rf $(LEAFLET) $(LEAFLET).part && mkdir -p $(LEAFLET).part
	cd $(LEAFLET).part && npm pack --silent leaflet@$(LEAFLET_VERSION) >/dev/null
	@got=$$($(PYTHON) -c "import base64, hashlib, sys; print('sha512-' + base64.b64encode(hashlib.sha512(open(sys.argv[1], 'rb').read()).digest()).decode())" $(LEAFLET).part/leaflet-$(LEAFLET_VERSION).tgz); \
	  [ "$$got" = "$(LEAFLET_INTEGRITY)" ] || { echo "leaflet-$(LEAFLET_VERSION).tgz: integrity $$got, pinned $(LEAFLET_INTEGRITY)"; exit 1; }
	tar -xzf $(LEAFLET).part/leaflet-$(LEAFLET_VERSION).tgz -C $(LEAFLET).part package/dist package/LICENSE
	mkdir -p $(LEAFLET)/images
	cp $(LEAFLET).part/package/dist/leaflet.js $(LEAFLET).part/package/dist/leaflet.css $(LEAFLET).part/package/LICENSE $(LEAFLET)/
	cp $(LEAFLET).part/package/dist/images/*.png $(LEAFLET)/images/
	rm -rf $(LEAFLET).part
	touch $@

# Replay the example drive twice through the embedded tile server: the second run reads the prior the first wrote.
demo: $(STAMP) viewer-assets-if-possible
	$(BIN)/nmp-client replay examples/straight-road/scene.json --out out/demo/run-1
	$(BIN)/nmp-client replay examples/straight-road/scene.json --out out/demo/run-2
	$(BIN)/python -c "import json; [print(r, json.load(open(f'out/demo/{r}/summary.json'))['prior']) for r in ('run-1', 'run-2')]"
	@echo "the web map of this store: make viewer  (then http://127.0.0.1:$(VIEWER_PORT)/viewer/ with the token it prints)"

# The web map of the demo's store (docs/api.md "The web map"): nmp-server over .nmp/store (with out/map as the decoded
# map where `nmp-client export-map` wrote it), then its URL and a read token (the key is the server's). Ctrl-C stops it.
VIEWER_PORT ?= 8000
VIEWER_STORE ?= .nmp/store
viewer: $(STAMP) $(LEAFLET_STAMP)
	@$(BIN)/nmp-server --store $(VIEWER_STORE) --port $(VIEWER_PORT) $$([ -f out/map/tiles/tiles.json ] && echo --viewer-export out/map) & \
	server=$$!; trap 'kill $$server' INT TERM; \
	for i in $$(seq 300); do [ -f $(VIEWER_STORE)/_nmp_auth/signing-key.pem ] && break; sleep 0.1; done; \
	echo "web map: http://127.0.0.1:$(VIEWER_PORT)/viewer/   token (read scope, 12 h):"; \
	$(BIN)/nmp-server token issue --store $(VIEWER_STORE) --subject operator --scope read --ttl 12h; \
	wait $$server

# A road that changes (docs/changing-world.md): one drive before a crossing is removed, then three after, through
# one embedded store; each summary's metrics_changed_cells scores the cells that changed (agreement: % seen as new).
demo-change: $(STAMP)
	rm -rf out/demo-change
	$(BIN)/nmp-client replay examples/crossing-removed/before/scene.json --store out/demo-change/store --out out/demo-change/before
	for k in 1 2 3; do $(BIN)/nmp-client replay examples/crossing-removed/after/scene.json --store out/demo-change/store --out out/demo-change/after-$$k || exit 1; done
	$(BIN)/python -c "import json; [print(r, {k: round(v, 2) for k, v in json.load(open(f'out/demo-change/{r}/summary.json'))['metrics_changed_cells'].items()}) for r in ('before', 'after-1', 'after-2', 'after-3')]"

# The single-machine deployment (docs/storage.md, "The single-machine front"): nmp-server behind its nginx front, which sends
# tile versions from the store's disk; NMP_SERVER_* settings apply to the app (e.g. NMP_SERVER_STORE=/data/nmp).
serve: $(STAMP) viewer-assets-if-possible
	$(BIN)/python deploy/front.py --port $${NMP_FRONT_PORT:-8080}

$(NUSCENES_STAMP): interop/nuscenes/devkit-requirements.txt $(STAMP)
	$(BIN)/python -m nmp.interop.nuscenes.devkit .venv-nuscenes

# Debian packages some tests need: PostgreSQL (the scale-out tests start their own on 127.0.0.1,
# tests/scaleout_fixtures.py), nginx (`nginx -t` of deploy/nginx.conf), docker-compose (`config` of docker-compose.yml;
# no engine is needed) and chromium (the web map's browser test, tests/server/test_viewer_browser.py). Installed here
# when missing and we can (root, apt-get); else a hint, and those tests skip (under CI=true they fail). The S3 server,
# SeaweedFS, comes with the dev extra.
test-packages: $(STAMP)
	@missing=""; \
	$(BIN)/python -c 'from tests.support.services import postgres_bindir; postgres_bindir()' 2>/dev/null || missing="$$missing postgresql"; \
	command -v nginx >/dev/null || [ -x /usr/sbin/nginx ] || missing="$$missing nginx"; \
	command -v docker-compose >/dev/null || missing="$$missing docker-compose"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	if [ -z "$$missing" ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing for the tests: apt-get install -y$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	else echo "some tests need:$$missing (sudo apt-get install -y$$missing)"; fi

# Three workers on the two cores: most of the long tests wait (outages, SIGKILLs, timeouts) rather than compute.
# One file per worker at a time (--dist loadfile), so a module's or a session's servers and fixtures start once per worker.
TEST_WORKERS ?= 3
test: $(STAMP) $(NUSCENES_STAMP) $(LEAFLET_STAMP) test-packages lint
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

fleet: $(STAMP)
	$(BIN)/nmp-client fleet examples/straight-road/scene.json --vehicles 8 --out out/fleet

# The paper's tables on our data (docs/training.md): results/paper/<table>/ and results/paper/summary.md, nothing
# outside results/paper and out/paper. Resumable: finished datasets, runs, evaluations and current tables are skipped
# (commit results/paper as each table lands, and a fresh machine continues from there).
paper: $(STAMP)
	$(BIN)/nmp-train paper --config configs/paper.toml

# One table of the registry (training/tables/): make paper-table1, make paper-change, ...; make paper-tables lists them.
paper-%: $(STAMP)
	$(BIN)/nmp-train paper --config configs/paper.toml --table $*

paper-tables: $(STAMP)
	@$(BIN)/python -c "from nmp.training.tables import names; print(*names())"

# The product's checkpoints: copy the chosen runs of a finished `make paper` into model/checkpoints/ and write
# their MODEL_CARD.md (the only target of the lab that writes there).
release: $(STAMP)
	$(BIN)/nmp-train release --config configs/paper.toml

reproduce: paper

# The same pipeline at CI size (a few minutes), into out/train-tiny/.
reproduce-tiny: $(STAMP)
	$(BIN)/nmp-train all --config configs/tiny.toml

# import-linter scans real folders, so nmp/ is laid out as links to the folders pyproject.toml maps into it.
LINT_TREE := $(VENV)/lint-tree
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	rm -rf $(LINT_TREE) && mkdir -p $(LINT_TREE)/nmp
	for d in $$($(BIN)/python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['tool']['setuptools']['package-dir'].values())"); do \
	  ln -s $(CURDIR)/$$d $(LINT_TREE)/nmp/$$d; done
	cd $(LINT_TREE) && PYTHONPATH=$(CURDIR)/$(LINT_TREE) $(CURDIR)/$(BIN)/lint-imports --config $(CURDIR)/pyproject.toml

clean:
	rm -rf out .nmp
