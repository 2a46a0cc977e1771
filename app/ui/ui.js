/* singlelink operator map: stations, vehicles, trajectories and uncertainty in W.
 *
 * Plain JavaScript and SVG, nothing loaded from outside the service. Data:
 *   GET v1/stations                              stations (coverage circles)
 *   GET v1/events/poses (SSE, read with fetch)   every vehicle's pose as it changes, when served;
 *   GET v1/poses (cursor pages)                  every vehicle's pose, one request per update,
 *   GET v1/vehicles + v1/vehicles/{id}/pose      else, polled per vehicle;
 *   GET v1/sessions/{id}/trajectory              the world trajectory, incrementally
 *                                                (changed_after_seq), a few at a time;
 *   GET v1/sessions/{id}/anchors, .../transform  the side panel of the selected vehicle.
 * Every GET is conditional (If-None-Match with the ETag last seen; a 304 reuses the body).
 * URLs are relative to the page (served at /ui), so the service may sit behind a path prefix.
 */
"use strict";

(() => {
  const CHI2_95_2D = 5.991; // chi-square, 2 degrees of freedom, 95 %
  const DEV_KEY = "singlelink-dev-key";
  const KEY_STORE = "singlelink.apiKey";
  const COVERAGE_STORE = "singlelink.defaultCoverage";
  const params = new URLSearchParams(location.search);
  const POLL_MS = Math.max(200, Number(params.get("poll_ms")) || 1000);
  const STATIONS_MS = 30000;
  const TRAJECTORY_MIN_MS = Math.max(200, Number(params.get("trajectory_ms")) || 2000);
  const TRAJECTORY_PARALLEL = 4;
  const VEHICLE_POLL_PARALLEL = 6;
  const STREAM_RETRY_404_MS = 60000;
  const SVG_NS = "http://www.w3.org/2000/svg";

  // ------------------------------------------------------------------ state
  const state = {
    apiKey: localStorage.getItem(KEY_STORE) || DEV_KEY,
    defaultCoverage: Number(localStorage.getItem(COVERAGE_STORE)) || 30,
    generation: 0, // bumped when the key changes: loops of an older generation stop
    stations: new Map(), // id -> station JSON
    vehicles: new Map(), // id -> vehicle record (see vehicle())
    selected: null,
    view: { k: 1, cx: 0, cy: 0, auto: true }, // pixels per metre, centre in W
    mode: "starting",
    fleet: null, // null: unknown, true: GET v1/poses exists, false: 404
    streamRetryAt: 0,
    lastEventId: null,
    retryMs: 1000,
    abort: null,
    etags: new Map(), // url -> [etag, body]
    lastUpdate: null,
  };

  const $ = (id) => document.getElementById(id);
  const svg = $("map");
  const world = $("world");
  const layers = {
    coverage: $("layer-coverage"),
    ambiguity: $("layer-ambiguity"),
    trails: $("layer-trails"),
    ellipses: $("layer-ellipses"),
    anchors: $("layer-anchors"),
    stations: $("layer-stations"),
    vehicles: $("layer-vehicles"),
  };

  function el(tag, attrs, parent) {
    const node = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (parent) parent.appendChild(node);
    return node;
  }

  function html(tag, attrs, text) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
  const fmt = (v, digits = 2) => (v === null || v === undefined || !isFinite(v) ? "—" : Number(v).toFixed(digits));
  const deg = (rad) => (rad * 180) / Math.PI;

  // ------------------------------------------------------------------ HTTP
  class HttpError extends Error {
    constructor(status, detail) {
      super(`${status}: ${detail}`);
      this.status = status;
    }
  }

  function headers(extra) {
    return Object.assign({ "X-API-Key": state.apiKey, Accept: "application/json" }, extra || {});
  }

  /** GET a JSON resource, conditionally when its ETag is known. Returns the body, or null
   * for a 404 when ``allow404``; throws HttpError otherwise. */
  async function getJSON(url, { allow404 = false, signal } = {}) {
    const cached = state.etags.get(url);
    const extra = cached ? { "If-None-Match": cached[0] } : {};
    const res = await fetch(url, { headers: headers(extra), cache: "no-store", signal });
    if (res.status === 304 && cached) return cached[1];
    if (res.status === 404 && allow404) return null;
    if (!res.ok) {
      let detail = res.statusText;
      try {
        detail = (await res.json()).detail || detail;
      } catch (_) {
        /* not a problem document */
      }
      if (res.status === 401) showError(`API key rejected: ${detail}`);
      throw new HttpError(res.status, detail);
    }
    const body = await res.json();
    const etag = res.headers.get("ETag");
    if (etag) {
      state.etags.set(url, [etag, body]);
      if (state.etags.size > 2000) state.etags.delete(state.etags.keys().next().value);
    }
    return body;
  }

  /** Every item of a cursor-paginated list (``next_cursor``), page by page. */
  async function getAll(url, key) {
    const items = [];
    let cursor = null;
    do {
      const sep = url.includes("?") ? "&" : "?";
      const body = await getJSON(cursor ? `${url}${sep}cursor=${encodeURIComponent(cursor)}` : url);
      items.push(...(body[key] || []));
      cursor = body.next_cursor;
    } while (cursor);
    return items;
  }

  function showError(text) {
    const node = $("error");
    node.textContent = text || "";
    node.hidden = !text;
  }

  function setMode(mode) {
    if (state.mode === mode) return;
    state.mode = mode;
    $("mode").textContent = {
      stream: "live (event stream)",
      "poll-fleet": "polling all poses",
      "poll-vehicles": "polling each vehicle",
      starting: "starting",
      error: "no connection",
    }[mode] || mode;
    $("mode").dataset.mode = mode;
  }

  function touched() {
    state.lastUpdate = Date.now();
  }

  // ------------------------------------------------------------------ geometry
  /** Semi-axes (m) and orientation (rad) of the 95 % ellipse of a 2x2 covariance. */
  function ellipse95(cov) {
    const a = cov[0][0];
    const b = (cov[0][1] + cov[1][0]) / 2;
    const c = cov[1][1];
    if (![a, b, c].every(isFinite)) return null;
    const mean = (a + c) / 2;
    const radius = Math.hypot((a - c) / 2, b);
    const l1 = Math.max(mean + radius, 0);
    const l2 = Math.max(mean - radius, 0);
    return {
      rx: Math.sqrt(CHI2_95_2D * l1),
      ry: Math.sqrt(CHI2_95_2D * l2),
      angle: 0.5 * Math.atan2(2 * b, a - c),
    };
  }

  function worldTransform() {
    const { k, cx, cy } = state.view;
    const w = svg.clientWidth || 800;
    const h = svg.clientHeight || 600;
    // x right, y up: p_screen = (k (x - cx) + w/2, -k (y - cy) + h/2)
    return `matrix(${k} 0 0 ${-k} ${w / 2 - k * cx} ${h / 2 + k * cy})`;
  }

  function toWorld(px, py) {
    const { k, cx, cy } = state.view;
    const w = svg.clientWidth || 800;
    const h = svg.clientHeight || 600;
    return [(px - w / 2) / k + cx, -(py - h / 2) / k + cy];
  }

  /** Markers and labels keep their size in pixels: scaled by 1/k inside the world group. */
  function markerTransform(x, y) {
    return `translate(${x.toFixed(3)} ${y.toFixed(3)}) scale(${(1 / state.view.k).toPrecision(6)})`;
  }

  function fit() {
    let xmin = Infinity;
    let ymin = Infinity;
    let xmax = -Infinity;
    let ymax = -Infinity;
    const add = (x, y, r = 0) => {
      xmin = Math.min(xmin, x - r);
      xmax = Math.max(xmax, x + r);
      ymin = Math.min(ymin, y - r);
      ymax = Math.max(ymax, y + r);
    };
    for (const s of state.stations.values()) if (s.placed) add(s.px, s.py, coverageOf(s));
    for (const v of state.vehicles.values()) {
      if (v.pose && v.pose.pose) add(v.pose.pose[0], v.pose.pose[1], 2);
      if (v.trailBounds) {
        add(v.trailBounds[0], v.trailBounds[1]);
        add(v.trailBounds[2], v.trailBounds[3]);
      }
    }
    if (!isFinite(xmin)) return;
    const w = svg.clientWidth || 800;
    const h = svg.clientHeight || 600;
    const spanX = Math.max(xmax - xmin, 1);
    const spanY = Math.max(ymax - ymin, 1);
    state.view.k = Math.min((w - 40) / spanX, (h - 40) / spanY);
    state.view.cx = (xmin + xmax) / 2;
    state.view.cy = (ymin + ymax) / 2;
    applyView();
  }

  function applyView() {
    world.setAttribute("transform", worldTransform());
    for (const s of state.stations.values()) {
      if (s.mark) s.mark.setAttribute("transform", markerTransform(s.px, s.py));
    }
    for (const v of state.vehicles.values()) placeMarker(v);
    for (const node of layers.anchors.children) {
      node.setAttribute("transform", markerTransform(Number(node.dataset.x), Number(node.dataset.y)));
    }
    drawScale();
  }

  function drawScale() {
    const target = 100 / state.view.k; // metres in ~100 px
    const pow = 10 ** Math.floor(Math.log10(target));
    const step = [1, 2, 5, 10].map((m) => m * pow).find((m) => m >= target * 0.6) || pow;
    $("scale-bar").style.width = `${step * state.view.k}px`;
    $("scale-text").textContent = step >= 1000 ? `${step / 1000} km` : `${+step.toPrecision(3)} m`;
  }

  // ------------------------------------------------------------------ stations
  function coverageOf(s) {
    return s.coverage_radius !== null && s.coverage_radius !== undefined ? s.coverage_radius : state.defaultCoverage;
  }

  async function refreshStations() {
    const stations = await getAll("v1/stations", "stations");
    const seen = new Set();
    for (const s of stations) {
      seen.add(s.station_id);
      const old = state.stations.get(s.station_id);
      const rec = old || { station_id: s.station_id };
      Object.assign(rec, s);
      placeStation(rec);
      if (!old) {
        rec.circle = el("circle", { class: "coverage", "data-testid": `coverage-${s.station_id}` }, layers.coverage);
        rec.mark = el("g", { class: "station", "data-testid": `station-${s.station_id}` }, layers.stations);
        el("rect", { class: "station-mark", x: -5, y: -5, width: 10, height: 10, transform: "rotate(45)" }, rec.mark);
        const label = el("text", { class: "label", x: 8, y: -8, transform: "scale(1 -1)" }, rec.mark);
        label.textContent = s.station_id;
        el("title", {}, rec.mark).textContent = s.station_id;
        rec.row = html("tr", { "data-testid": `station-row-${s.station_id}` });
        $("station-rows").appendChild(rec.row);
        state.stations.set(s.station_id, rec);
      }
      drawStation(rec);
    }
    for (const [id, rec] of state.stations) {
      if (!seen.has(id)) {
        rec.circle.remove();
        rec.mark.remove();
        rec.row.remove();
        state.stations.delete(id);
      }
    }
    $("station-count").textContent = String(state.stations.size);
    if (state.view.auto) fit();
  }

  // Where a station is drawn: where sessions take it (its survey, or the fleet's estimate of
  // it), else its survey, else the fleet's estimate; an unsurveyed station not yet located has
  // no place and is listed only.
  function placeStation(rec) {
    const fleet = rec.fleet && rec.fleet.x !== null && rec.fleet.x !== undefined ? rec.fleet : null;
    let where = null;
    if (rec.used_as) where = [rec.used_as.x, rec.used_as.y, rec.used_as.source];
    else if (rec.x !== null && rec.x !== undefined) where = [rec.x, rec.y, "survey"];
    else if (fleet) where = [fleet.x, fleet.y, `fleet, ${fleet.status}`];
    rec.placed = where !== null;
    rec.px = where ? where[0] : 0;
    rec.py = where ? where[1] : 0;
    rec.source = where ? where[2] : "unsurveyed";
  }

  function drawStation(rec) {
    const r = coverageOf(rec);
    rec.mark.style.display = rec.placed ? "" : "none";
    rec.circle.style.display = rec.placed ? "" : "none";
    rec.mark.dataset.source = rec.source;
    rec.circle.setAttribute("cx", rec.px);
    rec.circle.setAttribute("cy", rec.py);
    rec.circle.setAttribute("r", r);
    rec.circle.dataset.radius = String(r);
    rec.circle.dataset.default = String(rec.coverage_radius === null || rec.coverage_radius === undefined);
    rec.mark.dataset.x = String(rec.px);
    rec.mark.dataset.y = String(rec.py);
    rec.mark.setAttribute("transform", markerTransform(rec.px, rec.py));
    rec.mark.querySelector("title").textContent = `${rec.station_id}: (${fmt(rec.px)}, ${fmt(rec.py)}) m (${rec.source}), coverage ${fmt(r, 1)} m`;
    rec.row.replaceChildren(
      html("td", {}, rec.station_id),
      html("td", {}, rec.placed ? fmt(rec.px) : "unsurveyed"),
      html("td", {}, rec.placed ? fmt(rec.py) : "—"),
      html("td", {}, rec.coverage_radius === null || rec.coverage_radius === undefined ? `${fmt(r, 1)} (default)` : fmt(r, 1)),
    );
  }

  // ------------------------------------------------------------------ vehicles
  function vehicle(id) {
    let v = state.vehicles.get(id);
    if (v) return v;
    v = {
      id,
      pose: null,
      receivedAt: 0,
      sessionId: null,
      trail: new Map(), // t -> [x, y]
      trailSeq: null, // the estimate's log_seq the trail reflects
      trailFetchedAt: 0,
      trailQueued: false,
      dirty: true,
      trailDirty: false,
      trailBounds: null, // [xmin, ymin, xmax, ymax] of the trail
    };
    v.marker = el("g", { class: "vehicle", "data-testid": `vehicle-${id}`, "data-vehicle": id }, layers.vehicles);
    el("circle", { class: "hit", r: 13 }, v.marker); // an easier target than the arrow
    v.heading = el("g", {}, v.marker);
    el("path", { class: "body", d: "M 11 0 L -7 7 L -3.5 0 L -7 -7 Z" }, v.heading);
    const label = el("text", { class: "label", x: 9, y: -9, transform: "scale(1 -1)" }, v.marker);
    label.textContent = id;
    v.title = el("title", {}, v.marker);
    v.ellipse = el("ellipse", { class: "ellipse", "data-testid": `ellipse-${id}` }, layers.ellipses);
    v.ambiguity = el("circle", { class: "ambiguity", "data-testid": `ambiguity-${id}` }, layers.ambiguity);
    v.path = el("path", { class: "trail", "data-testid": `trajectory-${id}`, "data-points": "0" }, layers.trails);
    v.row = html("tr", { "data-testid": `vehicle-row-${id}`, "data-vehicle": id });
    v.cells = ["td", "td", "td", "td"].map((t) => v.row.appendChild(html(t)));
    v.cells[0].textContent = id;
    v.cells[2].dataset.testid = `age-${id}`;
    insertRow(v);
    state.vehicles.set(id, v);
    $("vehicle-count").textContent = String(state.vehicles.size);
    return v;
  }

  function insertRow(v) {
    const rows = $("vehicle-rows");
    const after = [...rows.children].find((r) => r.dataset.vehicle > v.id);
    rows.insertBefore(v.row, after || null);
  }

  function statusOf(pose) {
    if (!pose) return "no_fix";
    return pose.alarm ? "alarm" : pose.status || "no_fix";
  }

  /** A pose JSON (per-vehicle pose, an item of v1/poses or an SSE event) arrived. */
  function updatePose(pose) {
    if (!pose || !pose.vehicle_id) return;
    const v = vehicle(pose.vehicle_id);
    const old = v.pose;
    if (old === pose) return; // a 304: the body (and its age_s) as received before
    if (old && old.session_id === pose.session_id && (pose.log_seq || 0) < (old.log_seq || 0)) return;
    v.pose = pose;
    v.receivedAt = Date.now();
    if (v.sessionId !== pose.session_id) {
      v.sessionId = pose.session_id;
      v.trail = new Map();
      v.trailSeq = null;
      v.trailDirty = true;
    }
    v.dirty = true;
    touched();
    maybeQueueTrail(v);
    if (state.selected === v.id) refreshPanelSoon();
    scheduleRender();
  }

  function placeMarker(v) {
    const p = v.pose && v.pose.pose;
    if (!p) return;
    v.marker.setAttribute("transform", markerTransform(p[0], p[1]));
  }

  function drawVehicle(v) {
    const pose = v.pose || {};
    const status = statusOf(v.pose);
    for (const node of [v.marker, v.ellipse, v.path, v.row]) node.dataset.status = status;
    v.row.classList.toggle("selected", state.selected === v.id);
    v.marker.classList.toggle("selected", state.selected === v.id);
    const p = pose.pose;
    if (p) {
      v.marker.removeAttribute("display");
      v.marker.dataset.x = p[0].toFixed(3);
      v.marker.dataset.y = p[1].toFixed(3);
      v.marker.dataset.phi = p[2].toFixed(4);
      v.heading.setAttribute("transform", `rotate(${deg(p[2]).toFixed(2)})`);
      placeMarker(v);
    } else {
      v.marker.setAttribute("display", "none");
      delete v.marker.dataset.x;
      delete v.marker.dataset.y;
    }
    const e = p && pose.covariance ? ellipse95(pose.covariance) : null;
    if (e) {
      v.ellipse.removeAttribute("display");
      v.ellipse.setAttribute("rx", e.rx.toPrecision(4));
      v.ellipse.setAttribute("ry", e.ry.toPrecision(4));
      v.ellipse.setAttribute("transform", `translate(${p[0].toFixed(3)} ${p[1].toFixed(3)}) rotate(${deg(e.angle).toFixed(2)})`);
    } else {
      v.ellipse.setAttribute("display", "none");
    }
    const amb = pose.ambiguity;
    if (amb && pose.status === "ambiguous") {
      v.ambiguity.removeAttribute("display");
      v.ambiguity.setAttribute("cx", amb.center_w[0]);
      v.ambiguity.setAttribute("cy", amb.center_w[1]);
      v.ambiguity.setAttribute("r", amb.radius);
    } else {
      v.ambiguity.setAttribute("display", "none");
    }
    const badge = html("span", { class: `badge ${status}` }, status === "alarm" ? "alarm" : status.replace("_", " "));
    v.cells[1].replaceChildren(badge);
    v.cells[3].textContent = fmt(pose.protection_level, 2);
    v.title.textContent = `${v.id}: ${status}` + (p ? ` at (${fmt(p[0])}, ${fmt(p[1])}) m` : "");
    drawAge(v);
  }

  function ageOf(v) {
    if (!v.pose || v.pose.age_s === null || v.pose.age_s === undefined) return null;
    return v.pose.age_s + (Date.now() - v.receivedAt) / 1000;
  }

  function formatAge(age) {
    if (age === null) return "—";
    if (age < 60) return `${age.toFixed(1)} s`;
    if (age < 3600) return `${(age / 60).toFixed(1)} min`;
    return `${(age / 3600).toFixed(1)} h`;
  }

  function drawAge(v) {
    const age = ageOf(v);
    v.cells[2].textContent = formatAge(age);
    v.cells[2].dataset.age = age === null ? "" : age.toFixed(1);
  }

  function drawTrail(v) {
    const times = [...v.trail.keys()].sort((a, b) => a - b);
    const parts = [];
    const b = [Infinity, Infinity, -Infinity, -Infinity];
    for (let i = 0; i < times.length; i++) {
      const q = v.trail.get(times[i]);
      parts.push(`${i ? "L" : "M"}${q[0].toFixed(2)} ${q[1].toFixed(2)}`);
      b[0] = Math.min(b[0], q[0]);
      b[1] = Math.min(b[1], q[1]);
      b[2] = Math.max(b[2], q[0]);
      b[3] = Math.max(b[3], q[1]);
    }
    v.trailBounds = times.length ? b : null;
    v.path.setAttribute("d", parts.join(""));
    v.path.dataset.points = String(times.length);
  }

  let renderPending = false;
  function scheduleRender() {
    if (renderPending) return;
    renderPending = true;
    requestAnimationFrame(render);
  }

  function render() {
    renderPending = false;
    let changed = false;
    for (const v of state.vehicles.values()) {
      if (v.dirty) {
        drawVehicle(v);
        v.dirty = false;
        changed = true;
      }
      if (v.trailDirty) {
        drawTrail(v);
        v.trailDirty = false;
        changed = true;
      }
    }
    if (changed && state.view.auto) fit();
    $("updated").textContent = state.lastUpdate ? `updated ${new Date(state.lastUpdate).toLocaleTimeString()}` : "no data yet";
  }

  // ------------------------------------------------------------------ trajectories
  const trailQueue = [];
  let trailsRunning = 0;

  function maybeQueueTrail(v) {
    const pose = v.pose;
    if (!pose || !pose.session_id || v.trailQueued) return;
    if (pose.status !== "resolved" && v.trailSeq === null) return; // world rows once resolved
    if (v.trailSeq !== null && (pose.log_seq || 0) <= v.trailSeq) return;
    v.trailQueued = true;
    const wait = Math.max(0, v.trailFetchedAt + TRAJECTORY_MIN_MS - Date.now());
    setTimeout(() => {
      trailQueue.push(v);
      pumpTrails();
    }, wait);
  }

  function pumpTrails() {
    while (trailsRunning < TRAJECTORY_PARALLEL && trailQueue.length) {
      const v = trailQueue.shift();
      trailsRunning++;
      const generation = state.generation;
      fetchTrail(v, generation)
        .catch((err) => console.warn("trajectory", v.id, err))
        .finally(() => {
          trailsRunning--;
          v.trailQueued = false;
          v.trailFetchedAt = Date.now();
          if (generation === state.generation) maybeQueueTrail(v);
          pumpTrails();
        });
    }
  }

  async function fetchTrail(v, generation) {
    const session = v.sessionId;
    const base = `v1/sessions/${encodeURIComponent(session)}/trajectory?frame=world`;
    const since = v.trailSeq !== null ? `&changed_after_seq=${v.trailSeq}` : "";
    let cursor = null;
    let seq = null;
    do {
      const url = base + since + (cursor ? `&cursor=${encodeURIComponent(cursor)}` : "");
      const page = await getJSON(url, { allow404: true });
      if (!page || generation !== state.generation || v.sessionId !== session) return;
      seq = seq === null ? page.log_seq : Math.min(seq, page.log_seq);
      page.times.forEach((t, i) => v.trail.set(t, page.poses[i]));
      cursor = page.next_cursor;
    } while (cursor);
    v.trailSeq = seq;
    v.trailDirty = true;
    scheduleRender();
  }

  // ------------------------------------------------------------------ side panel
  let panelTimer = null;
  let panelFetchedAt = 0;

  function select(id) {
    const previous = state.selected && state.vehicles.get(state.selected);
    state.selected = id;
    if (previous) previous.dirty = true;
    const v = id && state.vehicles.get(id);
    if (v) v.dirty = true;
    $("panel").hidden = !v;
    layers.anchors.replaceChildren();
    if (v) {
      $("panel-vehicle").textContent = v.id;
      drawPanelPose(v);
      panelFetchedAt = 0;
      refreshPanel();
    }
    scheduleRender();
  }

  function refreshPanelSoon() {
    const v = state.vehicles.get(state.selected);
    if (v) drawPanelPose(v);
    if (panelTimer) return;
    panelTimer = setTimeout(() => {
      panelTimer = null;
      refreshPanel();
    }, Math.max(0, panelFetchedAt + 2000 - Date.now()));
  }

  function dl(node, pairs) {
    node.replaceChildren();
    for (const [k, v, testid] of pairs) {
      node.appendChild(html("dt", {}, k));
      node.appendChild(html("dd", testid ? { "data-testid": testid } : {}, v));
    }
  }

  function drawPanelPose(v) {
    const pose = v.pose || {};
    const p = pose.pose;
    const e = p && pose.covariance ? ellipse95(pose.covariance) : null;
    dl($("panel-pose"), [
      ["status", statusOf(v.pose), "panel-status"],
      ["session", pose.session_id || "—", "panel-session"],
      ["t", `${fmt(pose.t, 2)} s`],
      ["pose in W", p ? `(${fmt(p[0])}, ${fmt(p[1])}) m, ${fmt(deg(p[2]), 1)}°` : "—"],
      ["95 % ellipse", e ? `${fmt(e.rx)} × ${fmt(e.ry)} m at ${fmt(deg(e.angle), 0)}°` : "—"],
      ["protection level", pose.protection_level !== null && pose.protection_level !== undefined ? `${fmt(pose.protection_level)} m` : "—"],
      ["coverage", pose.coverage ? `${pose.coverage}${pose.since_range_s !== null && pose.since_range_s !== undefined ? `, ${fmt(pose.since_range_s, 1)} s since a range` : ""}` : "—"],
      ["ambiguity", pose.ambiguity ? `circle of ${fmt(pose.ambiguity.radius)} m about ${pose.ambiguity.station_id}` : "—"],
      ["integrity alarm", pose.alarm ? "yes" : pose.alarm === false ? "no" : "—"],
      ["estimate age", formatAge(ageOf(v))],
      ["log entries", `${pose.log_seq ?? "—"} estimated of ${pose.latest_log_seq ?? "—"}`],
    ]);
  }

  async function refreshPanel() {
    const v = state.vehicles.get(state.selected);
    if (!v || !v.sessionId) return;
    panelFetchedAt = Date.now();
    const sid = encodeURIComponent(v.sessionId);
    const [anchors, transform] = await Promise.all([
      getJSON(`v1/sessions/${sid}/anchors`, { allow404: true }),
      getJSON(`v1/sessions/${sid}/transform`, { allow404: true }),
    ]).catch((err) => {
      console.warn("panel", err);
      return [null, null];
    });
    if (state.selected !== v.id) return;
    drawPanelPose(v);
    const tf = transform && transform.status !== "no_fix" && transform.rotation !== null ? transform : null;
    const cov = tf && tf.covariance;
    const sd = (i) => (cov ? Math.sqrt(Math.max(cov[i][i], 0)) : null);
    dl($("panel-transform"), [
      ["status", transform ? transform.status : "—", "transform-status"],
      ["rotation", tf ? `${fmt(deg(tf.rotation), 3)}° ± ${fmt(sd(2) === null ? null : deg(sd(2)), 3)}°` : "—", "transform-rotation"],
      ["translation", tf && tf.translation ? `(${fmt(tf.translation[0], 3)}, ${fmt(tf.translation[1], 3)}) m ± (${fmt(sd(0), 3)}, ${fmt(sd(1), 3)})` : "—", "transform-translation"],
      ["stations", transform && transform.stations.length ? transform.stations.join(", ") : "—"],
    ]);
    const rows = [];
    layers.anchors.replaceChildren();
    for (const a of (anchors && anchors.anchors) || []) {
      let delta = null;
      const pn = a.position_n;
      if (pn && tf && tf.translation) {
        const c = Math.cos(tf.rotation);
        const s = Math.sin(tf.rotation);
        const xw = c * pn[0] - s * pn[1] + tf.translation[0];
        const yw = s * pn[0] + c * pn[1] + tf.translation[1];
        const station = state.stations.get(a.station_id);
        if (station && station.placed) delta = Math.hypot(xw - station.px, yw - station.py);
        const mark = el("g", { class: "anchor-mark", "data-testid": `anchor-mark-${a.station_id}`, "data-x": xw, "data-y": yw }, layers.anchors);
        el("path", { d: "M -6 -6 L 6 6 M -6 6 L 6 -6" }, mark);
        el("title", {}, mark).textContent = `anchor of ${a.station_id} mapped to W`;
        mark.setAttribute("transform", markerTransform(xw, yw));
      }
      const sigma = a.covariance_n ? Math.sqrt(Math.max(a.covariance_n[0][0] + a.covariance_n[1][1], 0)) : null;
      const tr = html("tr", { "data-testid": `anchor-row-${a.station_id}` });
      for (const text of [a.station_id, a.status, fmt(pn && pn[0]), fmt(pn && pn[1]), fmt(sigma, 3), String(a.ranges), fmt(delta, 2)]) {
        tr.appendChild(html("td", {}, text));
      }
      rows.push(tr);
    }
    $("panel-anchors").replaceChildren(...rows);
  }

  // ------------------------------------------------------------------ server-sent events
  /** An incremental text/event-stream parser (the WHATWG rules: fields, comments, CR/LF/CRLF,
   * multi-line data, ``id`` and ``retry``). ``onEvent({type, data, id})`` per dispatched event. */
  class SSEParser {
    constructor(onEvent, onRetry) {
      this.onEvent = onEvent;
      this.onRetry = onRetry;
      this.buffer = "";
      this.reset();
      this.lastEventId = null;
    }

    reset() {
      this.type = "";
      this.data = [];
      this.hasData = false;
    }

    push(text) {
      this.buffer += text;
      let start = 0;
      for (;;) {
        const cr = this.buffer.indexOf("\r", start);
        const lf = this.buffer.indexOf("\n", start);
        if (cr < 0 && lf < 0) break;
        let end;
        let next;
        if (cr >= 0 && (lf < 0 || cr < lf)) {
          if (cr === this.buffer.length - 1) break; // a CR at the end: wait for a possible LF
          end = cr;
          next = this.buffer[cr + 1] === "\n" ? cr + 2 : cr + 1;
        } else {
          end = lf;
          next = lf + 1;
        }
        this.line(this.buffer.slice(start, end));
        start = next;
      }
      this.buffer = this.buffer.slice(start);
    }

    line(line) {
      if (line === "") {
        if (this.hasData) {
          this.onEvent({ type: this.type || "message", data: this.data.join("\n"), id: this.lastEventId });
        }
        this.reset();
        return;
      }
      if (line[0] === ":") return; // a comment (keep-alive)
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      let value = colon < 0 ? "" : line.slice(colon + 1);
      if (value[0] === " ") value = value.slice(1);
      if (field === "data") {
        this.data.push(value);
        this.hasData = true;
      } else if (field === "event") {
        this.type = value;
      } else if (field === "id") {
        if (!value.includes("\0")) this.lastEventId = value;
      } else if (field === "retry") {
        if (/^\d+$/.test(value) && this.onRetry) this.onRetry(Number(value));
      }
    }
  }

  /** Read ``v1/events/poses`` until it ends. Returns "missing" on a 404, "ended" otherwise. */
  async function runStream(generation) {
    const controller = new AbortController();
    state.abort = controller;
    const extra = { Accept: "text/event-stream" };
    if (state.lastEventId !== null) extra["Last-Event-ID"] = state.lastEventId;
    const res = await fetch("v1/events/poses", { headers: headers(extra), cache: "no-store", signal: controller.signal });
    if (res.status === 404) return "missing";
    if (res.status >= 400 && res.status < 500 && res.status !== 401 && state.lastEventId !== null) {
      state.lastEventId = null; // an id the server does not take: start afresh from a snapshot
      return "ended";
    }
    if (!res.ok || !res.body) {
      if (res.status === 401) showError("API key rejected");
      throw new HttpError(res.status, res.statusText);
    }
    setMode("stream");
    showError("");
    state.retryMs = 1000;
    const parser = new SSEParser(
      (event) => {
        if (event.id !== null) state.lastEventId = event.id;
        if (event.type !== "pose") return;
        try {
          updatePose(JSON.parse(event.data));
        } catch (err) {
          console.warn("bad pose event", err);
        }
      },
      (ms) => {
        state.retryMs = ms;
      },
    );
    parser.lastEventId = state.lastEventId;
    const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
    let first = true;
    try {
      for (;;) {
        const { value, done } = await reader.read();
        if (done || generation !== state.generation) break;
        parser.push(value);
        if (first && state.lastEventId === null) {
          // subscribed: one snapshot now covers what was stored before the stream began
          pollFleet().catch((err) => console.warn("snapshot", err));
        }
        first = false;
      }
    } finally {
      reader.cancel().catch(() => {});
    }
    return "ended";
  }

  // ------------------------------------------------------------------ fleet polling
  function itemsOf(body) {
    if (Array.isArray(body)) return body;
    for (const key of ["poses", "items", "data"]) if (Array.isArray(body[key])) return body[key];
    return [];
  }

  /** Every vehicle's pose from ``v1/poses`` (all pages). False when the API has no such path. */
  async function pollFleet() {
    let cursor = null;
    do {
      const body = await getJSON(`v1/poses${cursor ? `?cursor=${encodeURIComponent(cursor)}` : ""}`, { allow404: true });
      if (body === null) return false;
      for (const pose of itemsOf(body)) updatePose(pose);
      cursor = body.next_cursor;
    } while (cursor);
    return true;
  }

  async function pollVehicles(generation) {
    const vehicles = await getAll("v1/vehicles", "vehicles");
    const ids = vehicles.filter((v) => v.sessions > 0).map((v) => v.vehicle_id);
    let next = 0;
    const worker = async () => {
      while (next < ids.length && generation === state.generation) {
        const id = ids[next++];
        const pose = await getJSON(`v1/vehicles/${encodeURIComponent(id)}/pose`, { allow404: true });
        if (pose) updatePose(pose);
      }
    };
    await Promise.all(Array.from({ length: VEHICLE_POLL_PARALLEL }, worker));
  }

  async function loop(generation) {
    while (generation === state.generation) {
      try {
        if (state.fleet !== false) state.fleet = await pollFleet();
        if (state.fleet === false) {
          await pollVehicles(generation);
          setMode("poll-vehicles");
        } else if (Date.now() >= state.streamRetryAt) {
          const how = await runStream(generation);
          if (how === "missing") {
            state.streamRetryAt = Date.now() + STREAM_RETRY_404_MS;
            setMode("poll-fleet");
          } else {
            await sleep(state.retryMs); // the stream ended: resume from Last-Event-ID
            continue;
          }
        } else {
          setMode("poll-fleet");
        }
        showError("");
      } catch (err) {
        if (err.name === "AbortError" || generation !== state.generation) return;
        if (!(err instanceof HttpError && err.status === 401)) showError(`${err.message || err}`);
        setMode("error");
        state.retryMs = Math.min(state.retryMs * 2, 15000);
        await sleep(state.retryMs);
        continue;
      }
      await sleep(POLL_MS);
    }
  }

  async function stationsLoop(generation) {
    while (generation === state.generation) {
      try {
        await refreshStations();
      } catch (err) {
        if (generation !== state.generation) return;
        console.warn("stations", err);
      }
      await sleep(state.stations.size ? STATIONS_MS : POLL_MS);
    }
  }

  function start() {
    state.generation += 1;
    if (state.abort) state.abort.abort();
    state.etags.clear();
    state.fleet = null;
    state.streamRetryAt = 0;
    setMode("starting");
    showError("");
    const generation = state.generation;
    stationsLoop(generation);
    loop(generation);
  }

  // ------------------------------------------------------------------ interaction
  function wireUp() {
    $("api-key").value = state.apiKey;
    $("coverage").value = String(state.defaultCoverage);
    $("settings").addEventListener("submit", (event) => {
      event.preventDefault();
      const key = $("api-key").value.trim() || DEV_KEY;
      const coverage = Number($("coverage").value);
      if (isFinite(coverage) && coverage > 0 && coverage !== state.defaultCoverage) {
        state.defaultCoverage = coverage;
        localStorage.setItem(COVERAGE_STORE, String(coverage));
        for (const s of state.stations.values()) drawStation(s);
      }
      if (key !== state.apiKey) {
        state.apiKey = key;
        localStorage.setItem(KEY_STORE, key);
        start();
      }
    });
    $("fit").addEventListener("click", () => {
      state.view.auto = true;
      fit();
    });
    $("panel-close").addEventListener("click", () => select(null));
    $("vehicle-rows").addEventListener("click", (event) => {
      const row = event.target.closest("tr[data-vehicle]");
      if (row) select(row.dataset.vehicle);
    });

    let drag = null;
    svg.addEventListener("pointerdown", (event) => {
      const marker = event.target.closest(".vehicle");
      if (marker) {
        select(marker.dataset.vehicle);
        return;
      }
      drag = { x: event.clientX, y: event.clientY, cx: state.view.cx, cy: state.view.cy, moved: false };
      svg.setPointerCapture(event.pointerId);
      svg.classList.add("dragging");
    });
    svg.addEventListener("pointermove", (event) => {
      if (!drag) return;
      const dx = event.clientX - drag.x;
      const dy = event.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
      if (!drag.moved) return;
      state.view.auto = false;
      state.view.cx = drag.cx - dx / state.view.k;
      state.view.cy = drag.cy + dy / state.view.k;
      applyView();
    });
    const endDrag = () => {
      drag = null;
      svg.classList.remove("dragging");
    };
    svg.addEventListener("pointerup", endDrag);
    svg.addEventListener("pointercancel", endDrag);
    svg.addEventListener(
      "wheel",
      (event) => {
        event.preventDefault();
        const rect = svg.getBoundingClientRect();
        const [wx, wy] = toWorld(event.clientX - rect.left, event.clientY - rect.top);
        const factor = Math.exp(-event.deltaY * 0.0015);
        state.view.auto = false;
        state.view.k = Math.min(Math.max(state.view.k * factor, 1e-4), 1e4);
        // keep the point under the cursor in place
        const [nx, ny] = toWorld(event.clientX - rect.left, event.clientY - rect.top);
        state.view.cx += wx - nx;
        state.view.cy += wy - ny;
        applyView();
      },
      { passive: false },
    );
    window.addEventListener("resize", () => (state.view.auto ? fit() : applyView()));
    setInterval(() => {
      for (const v of state.vehicles.values()) drawAge(v);
      const v = state.vehicles.get(state.selected);
      if (v) drawPanelPose(v);
    }, 1000);
  }

  // for tests and the console: the parser and the ellipse, no state
  window.singlelinkUI = { SSEParser, ellipse95, state };

  wireUp();
  applyView();
  start();
})();
