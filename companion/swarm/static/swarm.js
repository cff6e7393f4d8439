// The ground-station page: polls api/status (a SwarmStatus, companion/swarm/status.py)
// about twice a second and redraws the header, the map, the UAV table, the federation
// panel and the learning curve. Plain browser JavaScript: no build step, no library.
//
// What tests read (tests/companion/pagehelpers.py): every UAV marker is an element with
// data-uav="<id>", data-east, data-north and data-state; #episode, #round-id and
// #model-version hold their numbers in data-value; <body data-updates> counts the
// documents drawn and <body data-connection> is connecting, live, retrying or finished.
"use strict";

(() => {
  const SVG_NS = "http://www.w3.org/2000/svg";
  const POLL_MS = 500;
  const MAX_BACKOFF_MS = 5000;
  const FETCH_TIMEOUT_MS = 4000;
  const GAS_BINS = 16;
  // Viridis, sampled: perceptually even and readable by colour-blind eyes.
  const GAS_COLOURS = ["#440154", "#3b528b", "#21918c", "#5ec962", "#fde725"];
  const NO_GAS = "#b8bcc4";

  // One look per UavState (companion/swarm/status.py): shape and colour both differ, so
  // the states stay apart in print and for colour-blind eyes.
  const STATES = {
    starting: { shape: "ring", colour: "#a7adb7" },
    waiting: { shape: "circle", colour: "#a0a6ae" },
    searching: { shape: "circle", colour: "#1f77b4" },
    arrived: { shape: "diamond", colour: "#2ca02c" },
    holding: { shape: "square", colour: "#e0a800" },
    landed: { shape: "square", colour: "#7b6651" },
    crashed: { shape: "cross", colour: "#d62728" },
    overridden: { shape: "triangle", colour: "#ff7f0e" },
    lost: { shape: "dashed-ring", colour: "#6f6f6f" },
    restarting: { shape: "ring", colour: "#9467bd" },
    stopped: { shape: "square", colour: "#222222" },
  };
  const UNKNOWN_STATE = { shape: "circle", colour: "#000000" };

  // -- small DOM helpers ----------------------------------------------------------------

  function svg(name, attrs = {}, parent = null) {
    const node = document.createElementNS(SVG_NS, name);
    for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
    if (parent) parent.appendChild(node);
    return node;
  }

  function html(name, text = null, parent = null) {
    const node = document.createElement(name);
    if (text !== null) node.textContent = text;
    if (parent) parent.appendChild(node);
    return node;
  }

  function byId(id) {
    return document.getElementById(id);
  }

  /** Show `text` in #id and keep the raw value in its data-value ("" when none). */
  function show(id, text, value = text) {
    const node = byId(id);
    node.textContent = text;
    node.dataset.value = value === null || value === undefined ? "" : String(value);
  }

  function fixed(x, digits) {
    return x === null || x === undefined ? "–" : Number(x).toFixed(digits);
  }

  function count(x) {
    return x === null || x === undefined ? "–" : String(x);
  }

  function clock(seconds) {
    const s = Math.max(0, Math.floor(seconds));
    const h = Math.floor(s / 3600);
    const m = Math.floor((s % 3600) / 60);
    const rest = String(s % 60).padStart(2, "0");
    return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${rest}` : `${m}:${rest}`;
  }

  function clear(node) {
    while (node.firstChild) node.removeChild(node.firstChild);
  }

  // -- glyphs -------------------------------------------------------------------------

  function starPath(r) {
    const points = [];
    for (let i = 0; i < 10; i += 1) {
      const radius = i % 2 === 0 ? r : r * 0.45;
      const angle = -Math.PI / 2 + (i * Math.PI) / 5;
      points.push(`${(radius * Math.cos(angle)).toFixed(3)},${(radius * Math.sin(angle)).toFixed(3)}`);
    }
    return `M${points.join("L")}Z`;
  }

  /** The marker of a UAV in `state`, radius `r` (user units), centred on 0,0. */
  function marker(state, r, parent) {
    const look = STATES[state] || UNKNOWN_STATE;
    const solid = { class: "marker", fill: look.colour, stroke: "#ffffff", "stroke-width": 1.4 };
    const hollow = { class: "marker", fill: "#ffffff", stroke: look.colour, "stroke-width": 2.4 };
    switch (look.shape) {
      case "ring":
        return svg("circle", { ...hollow, r: r * 0.85 }, parent);
      case "dashed-ring":
        return svg("circle", { ...hollow, r: r * 0.85, "stroke-dasharray": "3 2" }, parent);
      case "diamond":
        return svg("path", { ...solid, d: `M0,${-r}L${r},0L0,${r}L${-r},0Z` }, parent);
      case "square":
        return svg("rect", { ...solid, x: -0.8 * r, y: -0.8 * r, width: 1.6 * r, height: 1.6 * r }, parent);
      case "triangle":
        return svg("path", { ...solid, d: `M0,${-r}L${0.95 * r},${0.7 * r}L${-0.95 * r},${0.7 * r}Z` }, parent);
      case "cross": {
        const k = 0.8 * r;
        return svg("path", {
          class: "marker", fill: "none", stroke: look.colour, "stroke-width": 3.2,
          d: `M${-k},${-k}L${k},${k}M${k},${-k}L${-k},${k}`,
        }, parent);
      }
      default:
        return svg("circle", { ...solid, r: r * 0.8 }, parent);
    }
  }

  function glyph(state, parent) {
    const box = svg("svg", { class: "glyph", viewBox: "-6 -6 12 12" }, parent);
    marker(state, 5, box);
    return box;
  }

  function gasColour(gas, gasMax) {
    if (gas === null || gas === undefined) return NO_GAS;
    const t = Math.min(1, Math.max(0, gas / gasMax)) * (GAS_COLOURS.length - 1);
    const i = Math.min(GAS_COLOURS.length - 2, Math.floor(t));
    const mix = (a, b, f) => Math.round(a + (b - a) * f);
    const rgb = (hex) => [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
    const [lo, hi] = [rgb(GAS_COLOURS[i]), rgb(GAS_COLOURS[i + 1])];
    const c = lo.map((v, k) => mix(v, hi[k], t - i));
    return `rgb(${c[0]},${c[1]},${c[2]})`;
  }

  // -- the legends (drawn once) -----------------------------------------------------

  function drawLegends() {
    const states = byId("state-legend");
    for (const state of Object.keys(STATES)) {
      const key = html("span", null, states);
      key.className = "key";
      key.dataset.state = state;
      glyph(state, key);
      key.appendChild(document.createTextNode(state));
    }
    byId("legend-star").setAttribute("d", starPath(5));
    const scale = byId("gas-scale");
    const steps = 24;
    for (let i = 0; i < steps; i += 1) {
      svg("rect", {
        x: (120 * i) / steps, y: 0, width: 120 / steps + 0.5, height: 10,
        fill: gasColour((i + 0.5) / steps, 1),
      }, scale);
    }
  }

  // -- the header ---------------------------------------------------------------------

  function drawHeader(s) {
    show("mission", s.mission);
    // Shown counting from 1; data-value keeps the document's 0-based episode.
    show("episode", String(Math.min(s.episode + 1, Math.max(s.episodes, 1))), s.episode);
    show("episodes", String(s.episodes), s.episodes);
    const runState = byId("run-state");
    runState.textContent = s.running ? "running" : "finished";
    runState.className = `badge ${s.running ? "running" : "finished"}`;
    show("elapsed", clock(s.elapsed_s), s.elapsed_s);
  }

  // -- the map ------------------------------------------------------------------------

  let mapKey = "";
  let unit = 1; // metres per marker-size unit: a hundredth of the area's larger side

  /** The polygon `poly` ([[east, north], ...]) moved `d` metres inwards (mitred). */
  function inset(poly, d) {
    const n = poly.length;
    let twiceArea = 0;
    for (let i = 0; i < n; i += 1) {
      const [x0, y0] = poly[i];
      const [x1, y1] = poly[(i + 1) % n];
      twiceArea += x0 * y1 - x1 * y0;
    }
    const side = twiceArea > 0 ? 1 : -1; // anticlockwise: the inside is left of each edge
    const lines = poly.map(([x0, y0], i) => {
      const [x1, y1] = poly[(i + 1) % n];
      const len = Math.hypot(x1 - x0, y1 - y0) || 1;
      const [nx, ny] = [(-(y1 - y0) / len) * side, ((x1 - x0) / len) * side];
      return { px: x0 + nx * d, py: y0 + ny * d, dx: x1 - x0, dy: y1 - y0 };
    });
    return lines.map((b, i) => {
      const a = lines[(i + n - 1) % n];
      const det = a.dx * b.dy - a.dy * b.dx;
      if (Math.abs(det) < 1e-9) return [b.px, b.py];
      const t = ((b.px - a.px) * b.dy - (b.py - a.py) * b.dx) / det;
      return [a.px + t * a.dx, a.py + t * a.dy];
    });
  }

  function points(poly) {
    return poly.map(([e, n]) => `${e},${-n}`).join(" ");
  }

  function drawMapFrame(map) {
    const key = JSON.stringify(map);
    if (key === mapKey) return;
    mapKey = key;
    const [e0, e1] = map.east;
    const [n0, n1] = map.north;
    const span = Math.max(e1 - e0, n1 - n0, 1);
    const pad = span * 0.06;
    unit = span / 100;
    byId("map").setAttribute("viewBox", `${e0 - pad} ${-n1 - pad} ${e1 - e0 + 2 * pad} ${n1 - n0 + 2 * pad}`);
    const area = byId("map-area");
    const fence = byId("map-fence");
    clear(area);
    clear(fence);
    const m = map.fence_margin;
    if (map.polygon && map.polygon.length >= 3) {
      svg("polygon", { class: "area", points: points(map.polygon) }, area);
      if (m > 0) svg("polygon", { class: "fence", points: points(inset(map.polygon, m)) }, fence);
    } else {
      svg("rect", { class: "area", x: e0, y: -n1, width: e1 - e0, height: n1 - n0 }, area);
      if (m > 0 && 2 * m < e1 - e0 && 2 * m < n1 - n0) {
        svg("rect", {
          class: "fence", x: e0 + m, y: -n1 + m, width: e1 - e0 - 2 * m, height: n1 - n0 - 2 * m,
        }, fence);
      }
    }
    const towers = byId("map-towers");
    clear(towers);
    for (const t of map.towers) {
      const c = svg("circle", { class: "tower", cx: t.east, cy: -t.north, r: t.radius }, towers);
      svg("title", {}, c).textContent = `tower, radius ${fixed(t.radius, 1)} m`;
    }
    const source = byId("map-source");
    clear(source);
    if (map.source) {
      const g = svg("g", {
        id: "source", transform: `translate(${map.source.east},${-map.source.north})`,
        "data-east": map.source.east, "data-north": map.source.north,
      }, source);
      svg("circle", { class: "success-ring", r: map.success_threshold }, g);
      svg("path", { class: "source", d: starPath(2.6 * unit) }, g);
      svg("title", {}, g).textContent =
        `source; success within ${fixed(map.success_threshold, 1)} m`;
    }
  }

  function gasMaximum(uavs) {
    let top = 0;
    for (const u of uavs) {
      for (const p of u.track) if (p.gas !== null && p.gas > top) top = p.gas;
      if (u.position && u.position.gas !== null && u.position.gas > top) top = u.position.gas;
    }
    return top > 0 ? top : 1;
  }

  /** A UAV's track, as polylines: one per run of points in the same colour bin. */
  function drawTrack(u, gasMax, parent) {
    const pts = u.track.slice();
    if (u.position) pts.push(u.position);
    const bin = (p, q) => {
      const gs = [p.gas, q.gas].filter((g) => g !== null && g !== undefined);
      if (gs.length === 0) return -1;
      const g = gs.reduce((a, b) => a + b, 0) / gs.length;
      return Math.min(GAS_BINS - 1, Math.floor((g / gasMax) * GAS_BINS));
    };
    let run = null;
    const flush = () => {
      if (run === null) return;
      const colour = run.bin < 0 ? NO_GAS : gasColour((run.bin + 0.5) / GAS_BINS, 1);
      svg("polyline", {
        class: "track", "data-track": u.id, stroke: colour,
        points: run.pts.map((p) => `${p.east},${-p.north}`).join(" "),
      }, parent);
    };
    for (let i = 1; i < pts.length; i += 1) {
      const b = bin(pts[i - 1], pts[i]);
      if (run !== null && run.bin === b) {
        run.pts.push(pts[i]);
      } else {
        flush();
        run = { bin: b, pts: [pts[i - 1], pts[i]] };
      }
    }
    flush();
  }

  function drawUavs(uavs) {
    const gasMax = gasMaximum(uavs);
    show("gas-max", Number(gasMax.toPrecision(3)).toString(), gasMax);
    const tracks = byId("map-tracks");
    const layer = byId("map-uavs");
    clear(tracks);
    clear(layer);
    for (const u of uavs) drawTrack(u, gasMax, tracks);
    for (const u of uavs) {
      if (!u.position) continue;
      const p = u.position;
      const g = svg("g", {
        class: "uav", transform: `translate(${p.east},${-p.north})`,
        "data-uav": u.id, "data-east": p.east, "data-north": p.north, "data-up": p.up,
        "data-state": u.state,
      }, layer);
      marker(u.state, 1.8 * unit, g);
      const label = svg("text", {
        class: "uav-label", x: 2.2 * unit, y: -1.6 * unit, "font-size": 4 * unit,
      }, g);
      label.textContent = String(u.id);
      svg("title", {}, g).textContent =
        `UAV ${u.id}: ${u.state}, ${fixed(p.east, 1)} m east, ${fixed(p.north, 1)} m north, ` +
        `${fixed(p.up, 1)} m up`;
    }
  }

  // -- the UAV table ------------------------------------------------------------------

  function drawTable(uavs) {
    const body = byId("uav-rows");
    clear(body);
    for (const u of uavs) {
      const row = html("tr", null, body);
      row.dataset.uavRow = String(u.id);
      row.dataset.state = u.state;
      html("td", String(u.id), row);
      const state = html("td", null, row);
      glyph(u.state, state);
      state.appendChild(document.createTextNode(` ${u.state}`));
      html("td", u.mode ?? "–", row);
      const cells = [
        fixed(u.score, 2),
        u.distance_to_source === null ? "–" : `${fixed(u.distance_to_source, 1)} m`,
        count(u.episodes_done),
        count(u.restarts),
        count(u.model_version),
      ];
      for (const text of cells) html("td", text, row).className = "num";
    }
  }

  // -- the federation panel ----------------------------------------------------------

  function drawServer(server) {
    const up = byId("server-up");
    if (!server) {
      up.textContent = "no server";
      up.className = "badge quiet";
      for (const id of ["server-mode", "model-version", "round-id", "uploaded", "accepted",
        "duplicates", "rejected", "server-restarts"]) show(id, "–", null);
      show("round-status", "", null);
      show("server-url", "", null);
      return;
    }
    up.textContent = server.up ? "up" : "down";
    up.className = `badge ${server.up ? "up" : "down"}`;
    show("server-url", server.url);
    show("server-mode", server.mode ?? "–", server.mode);
    show("model-version", count(server.version), server.version);
    show("round-id", count(server.round_id), server.round_id);
    show("round-status", server.round_status ? `(${server.round_status})` : "", server.round_status);
    show("uploaded", server.uploaded.length ? server.uploaded.join(", ") : "none yet",
      server.uploaded.join(","));
    show("accepted", count(server.accepted), server.accepted);
    show("duplicates", count(server.duplicates), server.duplicates);
    show("rejected", count(server.rejected), server.rejected);
    show("server-restarts", count(server.restarts), server.restarts);
  }

  // -- the learning curve ----------------------------------------------------------

  function niceStep(range, n) {
    const raw = range / n;
    const power = 10 ** Math.floor(Math.log10(raw));
    const f = raw / power;
    return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * power;
  }

  function ticks(lo, hi, n) {
    const step = niceStep(hi - lo, n);
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(v);
    return { values: out, step };
  }

  function label(v, step) {
    const digits = Math.max(0, -Math.floor(Math.log10(step)));
    return v.toFixed(digits);
  }

  function drawCurve(curve) {
    const chart = byId("curve");
    clear(chart);
    const [W, H] = [640, 260];
    const box = { left: 52, right: W - 48, top: 12, bottom: H - 32 };
    chart.dataset.points = String(curve.length);
    if (curve.length === 0) {
      svg("text", { class: "empty", x: W / 2, y: H / 2, "text-anchor": "middle" }, chart)
        .textContent = "no episode finished yet";
      return;
    }
    let [x0, x1] = [curve[0].episode, curve[curve.length - 1].episode];
    if (x1 <= x0) [x0, x1] = [x0 - 1, x0 + 1];
    const scores = curve.map((c) => c.mean_score);
    let [y0, y1] = [Math.min(...scores), Math.max(...scores)];
    if (y1 - y0 < 1e-9) [y0, y1] = [y0 - 1, y1 + 1];
    const pad = (y1 - y0) * 0.05;
    [y0, y1] = [y0 - pad, y1 + pad];
    const X = (e) => box.left + ((e - x0) / (x1 - x0)) * (box.right - box.left);
    const Y = (v) => box.bottom - ((v - y0) / (y1 - y0)) * (box.bottom - box.top);
    const R = (rate) => box.bottom - rate * (box.bottom - box.top);
    const yt = ticks(y0, y1, 5);
    for (const v of yt.values) {
      svg("line", { class: "grid", x1: box.left, x2: box.right, y1: Y(v), y2: Y(v) }, chart);
      svg("text", { class: "tick", x: box.left - 6, y: Y(v) + 4, "text-anchor": "end" }, chart)
        .textContent = label(v, yt.step);
    }
    const xt = ticks(x0, x1, 6);
    for (const e of xt.values) {
      svg("text", { class: "tick", x: X(e), y: box.bottom + 16, "text-anchor": "middle" }, chart)
        .textContent = label(e, Math.max(1, xt.step));
    }
    svg("text", { class: "tick", x: (box.left + box.right) / 2, y: H - 2, "text-anchor": "middle" }, chart)
      .textContent = "episode";
    svg("path", { class: "axis", d: `M${box.left},${box.top}V${box.bottom}H${box.right}` }, chart);
    const rated = curve.filter((c) => c.success_rate !== null && c.success_rate !== undefined);
    if (rated.length > 0) {
      svg("path", { class: "axis", d: `M${box.right},${box.top}V${box.bottom}` }, chart);
      for (const rate of [0, 0.5, 1]) {
        svg("text", { class: "tick", x: box.right + 6, y: R(rate) + 4 }, chart)
          .textContent = `${Math.round(rate * 100)}%`;
      }
      svg("polyline", {
        id: "curve-success", class: "curve-success",
        points: rated.map((c) => `${X(c.episode).toFixed(1)},${R(c.success_rate).toFixed(1)}`).join(" "),
      }, chart);
    }
    svg("polyline", {
      id: "curve-score", class: "curve-score",
      points: curve.map((c) => `${X(c.episode).toFixed(1)},${Y(c.mean_score).toFixed(1)}`).join(" "),
    }, chart);
    if (curve.length < 40) {
      for (const c of curve) {
        svg("circle", { cx: X(c.episode), cy: Y(c.mean_score), r: 2.5, fill: "#1f77b4" }, chart);
      }
    }
  }

  // -- polling ------------------------------------------------------------------------

  function draw(s) {
    drawHeader(s);
    drawMapFrame(s.map);
    drawUavs(s.uavs);
    drawTable(s.uavs);
    drawServer(s.server);
    drawCurve(s.curve);
    document.body.dataset.updates = String(Number(document.body.dataset.updates) + 1);
  }

  function connection(state, text) {
    document.body.dataset.connection = state;
    const badge = byId("connection");
    badge.textContent = text;
    badge.className = `badge ${state}`;
  }

  async function fetchStatus() {
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), FETCH_TIMEOUT_MS);
    try {
      const response = await fetch("api/status", {
        cache: "no-store", headers: { Accept: "application/json" }, signal: abort.signal,
      });
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      return await response.json();
    } finally {
      clearTimeout(timer);
    }
  }

  let failures = 0;

  async function poll() {
    let status;
    try {
      status = await fetchStatus();
    } catch (error) {
      // The run may be restarting its server: back off, up to MAX_BACKOFF_MS, and retry.
      failures += 1;
      const delay = Math.min(MAX_BACKOFF_MS, POLL_MS * 2 ** failures);
      connection("retrying", `no answer (${error.message}); retrying in ${(delay / 1000).toFixed(1)} s`);
      setTimeout(poll, delay);
      return;
    }
    failures = 0;
    try {
      draw(status);
    } catch (error) {
      console.error("could not draw the status", error);
    }
    if (!status.running) {
      // A finished run's document no longer changes (and its server may go away).
      connection("finished", "finished: reload to look again");
      return;
    }
    connection("live", "live");
    setTimeout(poll, POLL_MS);
  }

  drawLegends();
  poll();
})();
