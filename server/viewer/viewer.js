// The web map of the tile service: the documented REST endpoints (docs/api.md), drawn with Leaflet in the map
// frame (CRS.Simple scaled to metres: x east, y north).  Layers: coverage, freshness (age of the head), commits
// per tile, last writer (tile rectangles, one legend each), and an export's decoded raster and vectors.
// The token lives in memory and sessionStorage and travels only in the Authorization header, never in a URL.
"use strict";

(() => {
  const API = "/v1";
  const TOKEN_KEY = "nmp-viewer-token";
  const COMMIT_PAGE = 1000; // the commit log's largest page
  const MAX_COMMIT_PAGES = 200; // past 200 000 commits the aggregate layers say they are partial
  const HISTORY_PAGE = 50;

  const MODES = {
    coverage: { title: "Coverage", legend: coverageLegend, colour: () => "#9e9ac8" },
    freshness: { title: "Freshness (age of the head)", legend: freshnessLegend, colour: (t) => bucketColour(FRESHNESS, ageS(t)) },
    commits: { title: "Commits per tile", legend: commitsLegend, colour: (t) => bucketColour(COMMITS, t.commits) },
    writer: { title: "Last writer", legend: writerLegend, colour: (t) => writerColour(t.writer) },
  };
  // The tile layers keep clear of the class colours (orange, sky blue, bluish green: contract/palette.py), which
  // the decoded map draws on top: sequential ColorBrewer RdPu (freshness) and Purples (commits), light = old / few.
  const FRESHNESS = [
    { below: 3600, label: "< 1 hour", colour: "#7a0177" },
    { below: 86400, label: "< 1 day", colour: "#c51b8a" },
    { below: 7 * 86400, label: "< 1 week", colour: "#f768a1" },
    { below: 30 * 86400, label: "< 30 days", colour: "#fbb4b9" },
    { below: Infinity, label: "older", colour: "#feebe2" },
  ];
  const COMMITS = [
    { below: 2, label: "1", colour: "#f2f0f7" },
    { below: 4, label: "2–3", colour: "#cbc9e2" },
    { below: 8, label: "4–7", colour: "#9e9ac8" },
    { below: 16, label: "8–15", colour: "#756bb1" },
    { below: Infinity, label: "16 or more", colour: "#54278f" },
  ];
  // Paul Tol's muted scheme less its cyan, green, sand and teal (the classes' hues); past the sixth, grey.
  const WRITER_COLOURS = ["#cc6677", "#332288", "#882255", "#aa4499", "#999933", "#661100"];
  const OTHER_WRITERS = "#bbbbbb";

  const state = {
    token: sessionStorage.getItem(TOKEN_KEY),
    config: { export: false },
    palette: null,
    exportMeta: null,
    map: null,
    mapId: null,
    grid: null, // {tileM}
    tiles: new Map(), // "tx,ty" → {tx, ty, etag, commits, writer, time}
    writers: [],
    partial: false,
    mode: "coverage",
    rects: null,
    legend: null,
    layersControl: null,
    overlays: {}, // the export's layers: raster, vectors
    vectorsNote: null,
    history: null,
  };
  const $ = (id) => document.getElementById(id);

  class AuthError extends Error {}

  // One element, its text and children; text is never parsed as HTML (writer ids come from tokens).
  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (k === "text") node.textContent = v;
      else if (k === "style") node.style.cssText = v;
      else node.setAttribute(k, v);
    }
    for (const child of children) node.append(child);
    return node;
  }

  function escapeHtml(text) {
    return String(text).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
  }

  function headers() {
    return state.token ? { Authorization: "Bearer " + state.token } : {};
  }

  async function request(path) {
    const response = await fetch(path, { headers: headers(), cache: "no-store", credentials: "omit" });
    if (response.status === 401 || response.status === 403) {
      const body = await response.json().catch(() => ({}));
      throw new AuthError(body.detail || `the server answered ${response.status}`);
    }
    return response;
  }

  async function getJson(path) {
    const response = await request(path);
    if (!response.ok) {
      const body = await response.json().catch(() => ({}));
      throw new Error(`${path}: ${response.status} ${body.error || ""} ${body.detail || ""}`.trim());
    }
    return response.json();
  }

  const enc = encodeURIComponent;
  const mapPath = (id) => `${API}/maps/${enc(id)}`;

  function setStatus(text) {
    $("status").textContent = text;
  }

  function ageS(tile) {
    return tile.time ? (Date.now() - Date.parse(tile.time)) / 1000 : Infinity;
  }

  function bucketColour(buckets, value) {
    return buckets.find((b) => value < b.below).colour;
  }

  function writerColour(writer) {
    const i = state.writers.indexOf(writer);
    return i >= 0 && i < WRITER_COLOURS.length ? WRITER_COLOURS[i] : OTHER_WRITERS;
  }

  // ---- the legend: one per tile layer, plus the classes while an export layer is shown ----------------------

  function swatchRow(colour, label) {
    return el("div", { class: "row" }, el("span", { class: "swatch", style: `background:${colour}` }), label);
  }

  function coverageLegend() {
    return [swatchRow(MODES.coverage.colour(), `stored tile (${state.tiles.size})`)];
  }

  function freshnessLegend() {
    return FRESHNESS.map((b) => swatchRow(b.colour, b.label));
  }

  function commitsLegend() {
    return COMMITS.map((b) => swatchRow(b.colour, b.label));
  }

  function writerLegend() {
    const rows = state.writers.slice(0, WRITER_COLOURS.length).map((w, i) => swatchRow(WRITER_COLOURS[i], w));
    if (state.writers.length > WRITER_COLOURS.length) rows.push(swatchRow(OTHER_WRITERS, "other writers"));
    return rows;
  }

  function classLegend() {
    if (!state.palette) return [];
    const rows = state.palette.classes.map((c) => swatchRow(state.palette.colours[c], c));
    return [el("h4", { text: "Decoded map" }), ...rows];
  }

  function renderLegend() {
    const box = state.legend.getContainer();
    box.replaceChildren(el("h4", { text: MODES[state.mode].title }), ...MODES[state.mode].legend());
    if (state.partial) box.append(el("div", { class: "note", text: "from the first commits of a long log only" }));
    const shown = Object.values(state.overlays).some((layer) => state.map.hasLayer(layer));
    if (shown) box.append(...classLegend());
    if (shown && state.vectorsNote) box.append(el("div", { class: "note", text: state.vectorsNote }));
  }

  // ---- the map ------------------------------------------------------------------------------------------------

  // CRS.Simple with 1 unit = 1 metre, scaled so that an export's z/x/y PNG tiles are Leaflet's own tile grid:
  // tile (x, y) at zoom z covers x in [x L, (x+1) L) and y in [-(y+1) L, -y L), L = 256 px * metres per pixel.
  function crs(metresPerPixelAtZoom0) {
    const k = 1 / metresPerPixelAtZoom0;
    return L.extend({}, L.CRS.Simple, { transformation: new L.Transformation(k, 0, -k, 0) });
  }

  function createMap() {
    const meta = state.exportMeta;
    const zoom0 = meta ? meta.metres_per_pixel_at_maxzoom * 2 ** meta.maxzoom : 2.4;
    const map = L.map("map", {
      crs: crs(zoom0),
      minZoom: -6,
      maxZoom: meta ? meta.maxzoom + 2 : 6,
      preferCanvas: true,
      attributionControl: false,
    });
    map.setView([0, 0], 0);
    // The decoded map lies above the tile rectangles and lets clicks through to them.
    const pane = map.createPane("export");
    pane.style.zIndex = 450;
    pane.style.pointerEvents = "none";
    state.map = map;
    state.rects = L.featureGroup().addTo(map);
    const bases = {};
    for (const [mode, spec] of Object.entries(MODES)) {
      bases[spec.title] = L.layerGroup();
      bases[spec.title].nmpMode = mode;
    }
    bases[MODES.coverage.title].addTo(map);
    state.layersControl = L.control.layers(bases, {}, { collapsed: false, position: "topright" }).addTo(map);
    map.on("baselayerchange", (e) => {
      state.mode = e.layer.nmpMode;
      restyle();
    });
    map.on("overlayadd overlayremove", renderLegend);
    state.legend = L.control({ position: "bottomright" });
    state.legend.onAdd = () => el("div", { class: "legend", id: "legend" });
    state.legend.addTo(map);
    L.control.scale({ metric: true, imperial: false }).addTo(map);
    if (meta) addExportLayers(meta);
  }

  function restyle() {
    const colour = MODES[state.mode].colour;
    state.rects.eachLayer((rect) => {
      const c = colour(rect.nmpTile);
      rect.setStyle({ color: c, fillColor: c });
    });
    renderLegend();
  }

  // ---- the export: the decoded raster (PNG tiles fetched with the token) and the vectors -----------------------

  const ExportTiles = L.GridLayer.extend({
    createTile(coords, done) {
      const tile = document.createElement("canvas");
      tile.width = tile.height = this.getTileSize().x;
      request(`export/tiles/${coords.z}/${coords.x}/${coords.y}.png`)
        .then((r) => (r.status === 200 ? r.blob().then(createImageBitmap) : null))
        .then((bitmap) => {
          if (bitmap) {
            const ctx = tile.getContext("2d");
            ctx.imageSmoothingEnabled = false;
            ctx.drawImage(bitmap, 0, 0, tile.width, tile.height);
          }
          done(null, tile);
        })
        .catch((err) => done(err, tile));
      return tile;
    },
  });

  function addExportLayers(meta) {
    const [x0, y0, x1, y1] = meta.bounds_m;
    const raster = new ExportTiles({
      tileSize: meta.tile_size,
      minNativeZoom: meta.minzoom,
      maxNativeZoom: meta.maxzoom,
      bounds: L.latLngBounds([y0, x0], [y1, x1]),
      className: "nmp-export-raster",
      pane: "export",
    });
    raster.on("load", () => (document.body.dataset.raster = "drawn")); // every visible PNG tile in place
    state.overlays.raster = raster;
    showExportFor(state.mapId || meta.name);
    raster.nmpName = `decoded map (${escapeHtml(meta.name)})`; // Leaflet's layer control takes HTML
    // A georeferenced export's map.geojson is in WGS84; its map-frame copy is what this page's frame can draw.
    getJson("export/map.geojson")
      .then((doc) => (doc.reference_frame === "map" ? doc : getJson("export/map-frame.geojson").catch(() => null)))
      .then((doc) => {
        if (!doc) {
          state.vectorsNote = "vectors in WGS84 only (an older export): export again to draw them, or open map.geojson in a GIS";
          renderLegend();
          return;
        }
        const colours = state.palette.colours;
        const vectors = L.geoJSON(doc, {
          style: (f) => ({ color: colours[f.properties.class], weight: 2, fillOpacity: 0.35 }),
          interactive: false,
          pane: "export",
        });
        state.overlays.vectors = vectors;
        vectors.nmpName = `vectors (${doc.features.length})`;
        showExportFor(state.mapId || meta.name);
        renderLegend();
      }, showError);
  }

  // An export is of one map: its layers are offered while that map is shown.
  function showExportFor(mapId) {
    const ours = state.exportMeta && state.exportMeta.name === mapId;
    for (const layer of [state.overlays.raster, state.overlays.vectors]) {
      if (!layer) continue;
      if (ours && !layer.nmpListed) {
        state.layersControl.addOverlay(layer, layer.nmpName);
        layer.addTo(state.map);
      } else if (!ours && layer.nmpListed) {
        state.map.removeLayer(layer);
        state.layersControl.removeLayer(layer);
      }
      layer.nmpListed = ours;
    }
  }

  // ---- data: the map's tiles and its commit log ----------------------------------------------------------------

  async function loadMap(mapId) {
    state.mapId = mapId;
    setStatus(`loading ${mapId}…`);
    showExportFor(mapId);
    const info = await getJson(mapPath(mapId));
    state.grid = { tileM: info.config.resolution_m * info.config.tile_cells };
    const listing = await getJson(`${mapPath(mapId)}/tiles`);
    const tiles = new Map();
    for (const t of listing.tiles) tiles.set(`${t.tx},${t.ty}`, { tx: t.tx, ty: t.ty, etag: t.etag, commits: 0, writer: null, time: null });
    const perWriter = new Map();
    let after = 0;
    let pages = 0;
    state.partial = false;
    for (;;) {
      const log = await getJson(`${mapPath(mapId)}/commits?limit=${COMMIT_PAGE}&after=${after}`);
      for (const c of log.commits) {
        const tile = tiles.get(`${c.tx},${c.ty}`);
        if (!tile) continue;
        tile.commits += 1;
        tile.writer = c.writer;
        tile.time = c.time;
      }
      pages += 1;
      if (log.next_after === null || log.next_after === undefined) break;
      if (pages >= MAX_COMMIT_PAGES) {
        state.partial = true;
        break;
      }
      after = log.next_after;
    }
    for (const t of tiles.values()) if (t.writer !== null) perWriter.set(t.writer, (perWriter.get(t.writer) || 0) + 1);
    state.writers = [...perWriter.entries()].sort((a, b) => b[1] - a[1] || (a[0] < b[0] ? -1 : 1)).map((e) => e[0]);
    state.tiles = tiles;
    drawTiles();
    setStatus(`${mapId}: ${tiles.size} tiles, ${[...tiles.values()].reduce((n, t) => n + t.commits, 0)} commits`);
  }

  function tileBounds(tx, ty) {
    const s = state.grid.tileM;
    return L.latLngBounds([ty * s, tx * s], [(ty + 1) * s, (tx + 1) * s]);
  }

  function drawTiles() {
    state.rects.clearLayers();
    for (const t of state.tiles.values()) {
      const rect = L.rectangle(tileBounds(t.tx, t.ty), { weight: 1, opacity: 0.9, fillOpacity: 0.55 });
      rect.nmpTile = t;
      rect.on("click", () => showTile(t).catch(showError));
      state.rects.addLayer(rect);
    }
    restyle();
    if (state.tiles.size) state.map.fitBounds(state.rects.getBounds(), { padding: [20, 20], animate: false });
    $("hint").hidden = state.tiles.size === 0;
  }

  // ---- the side panel: one tile's facts and its commit history -------------------------------------------------

  async function showTile(tile) {
    const s = state.grid.tileM;
    $("tile").hidden = false;
    $("hint").hidden = true;
    $("tile-title").textContent = `Tile (${tile.tx}, ${tile.ty})`;
    const facts = [
      ["extent", `x ${tile.tx * s} … ${(tile.tx + 1) * s} m, y ${tile.ty * s} … ${(tile.ty + 1) * s} m`],
      ["head", tile.etag],
      ["commits", String(tile.commits)],
      ["last writer", tile.writer || "—"],
      ["last write", tile.time || "—"],
    ];
    const cx = (tile.tx + 0.5) * s;
    const cy = (tile.ty + 0.5) * s;
    const heads = await getJson(`${mapPath(state.mapId)}/heads?bbox=${cx},${cy},${cx},${cy}`);
    const head = heads.tiles.find((h) => h.tx === tile.tx && h.ty === tile.ty);
    if (head) facts.push(["sha256", head.sha256]);
    $("tile-facts").replaceChildren(...facts.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
    $("tile-commits").tBodies[0].replaceChildren();
    state.history = { tile, after: 0 };
    await moreHistory();
  }

  async function moreHistory() {
    const { tile, after } = state.history;
    const q = `tx=${tile.tx}&ty=${tile.ty}&limit=${HISTORY_PAGE}&after=${after}`;
    const log = await getJson(`${mapPath(state.mapId)}/commits?${q}`);
    const rows = log.commits.map((c) =>
      el(
        "tr",
        {},
        el("td", { text: String(c.seq) }),
        el("td", { text: c.time.replace("T", " ").replace(/\.\d+Z$/, "") }),
        el("td", { text: c.writer }),
        el("td", { class: "etag", text: c.etag }),
        el("td", { text: c.observations || "" }),
      ),
    );
    $("tile-commits").tBodies[0].append(...rows);
    state.history.after = log.next_after;
    $("tile-more").hidden = log.next_after === null || log.next_after === undefined;
  }

  // ---- the token and the start ----------------------------------------------------------------------------------

  function showError(err) {
    if (err instanceof AuthError) {
      forget();
      $("token-error").textContent = `token refused: ${err.message}`;
      $("token-error").hidden = false;
      return;
    }
    setStatus(`error: ${err.message}`);
  }

  function forget() {
    state.token = null;
    sessionStorage.removeItem(TOKEN_KEY);
    $("token-form").hidden = false;
    $("forget").hidden = true;
    setStatus("not connected");
  }

  async function connect() {
    const maps = await getJson(`${API}/maps`);
    $("token-form").hidden = true;
    $("token-error").hidden = true;
    $("forget").hidden = false;
    if (state.config.export && !state.exportMeta) state.exportMeta = await getJson("export/tiles.json");
    if (!state.map) createMap();
    const select = $("map-select");
    const ids = maps.maps.map((m) => (typeof m === "string" ? m : m.map_id));
    select.replaceChildren(...ids.map((id) => el("option", { value: id, text: id })));
    select.disabled = ids.length === 0;
    if (!ids.length) {
      setStatus("the store holds no map yet");
      renderLegend();
      return;
    }
    const preferred = state.exportMeta && ids.includes(state.exportMeta.name) ? state.exportMeta.name : ids[0];
    select.value = preferred;
    await loadMap(preferred);
  }

  async function start() {
    [state.config, state.palette] = await Promise.all([getJson("config.json"), getJson("palette.json")]);
    $("token-form").addEventListener("submit", (e) => {
      e.preventDefault();
      const value = $("token").value.trim();
      $("token").value = "";
      state.token = value || null; // none: a server whose reads are open
      if (value) sessionStorage.setItem(TOKEN_KEY, value);
      connect().then(markReady, showError);
    });
    $("forget").addEventListener("click", forget);
    $("tile-more").addEventListener("click", () => moreHistory().catch(showError));
    $("map-select").addEventListener("change", (e) => loadMap(e.target.value).then(markReady, showError));
    if (state.token) await connect().then(markReady, showError);
  }

  // For people and tests alike: the page says when its layers are drawn.
  function markReady() {
    document.body.dataset.ready = state.mapId || "none";
  }

  window.nmpViewer = {
    state,
    // Where a map-frame point (metres) is in the window's pixels: the browser test reads pixels there.
    screenPoint(x, y) {
      const p = state.map.latLngToContainerPoint([y, x]);
      const box = $("map").getBoundingClientRect();
      return { x: Math.round(p.x + box.left), y: Math.round(p.y + box.top) };
    },
  };

  start().catch(showError);
})();
