// fedserver's page (GET /ui): polls GET /v1/status every second and shows the open round,
// the counters and the last rounds (GET /v1/rounds/{id}, closed ones fetched once).
// Plain browser JavaScript: no build step, no library, nothing from another host.
//
// Bearer token: when the server has a tokens file (<body data-auth="bearer">) or answers
// 401, the page asks for a token and keeps it in sessionStorage (this tab only); it goes
// in the Authorization header, never in a URL.
//
// What tests read: #model-version and #round-id hold their numbers in data-value;
// <body data-updates> counts the status documents drawn; <body data-connection> is
// connecting, live, token (waiting for one) or retrying.
"use strict";

(() => {
  const TOKEN_KEY = "fedserver-token";
  const POLL_MS = 1000;
  const MAX_BACKOFF_MS = 8000;
  const FETCH_TIMEOUT_MS = 4000;
  const HISTORY = 8;

  class Unauthorized extends Error {}

  const closedRounds = new Map(); // round id -> its record, once it is no longer open
  let failures = 0;
  let timer = null;

  function byId(id) {
    return document.getElementById(id);
  }

  function show(id, text, value = text) {
    const node = byId(id);
    node.textContent = text;
    node.dataset.value = value === null || value === undefined ? "" : String(value);
  }

  function list(names) {
    return names && names.length ? names.join(", ") : "none";
  }

  function connection(state, text) {
    document.body.dataset.connection = state;
    const badge = byId("connection");
    badge.textContent = text;
    badge.className = `badge ${state}`;
  }

  function storedToken() {
    return sessionStorage.getItem(TOKEN_KEY);
  }

  async function api(path) {
    const headers = { Accept: "application/json" };
    const token = storedToken();
    if (token) headers.Authorization = `Bearer ${token}`;
    const abort = new AbortController();
    const stop = setTimeout(() => abort.abort(), FETCH_TIMEOUT_MS);
    try {
      const response = await fetch(path, { headers, cache: "no-store", signal: abort.signal });
      if (response.status === 401) throw new Unauthorized("token refused");
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      return await response.json();
    } finally {
      clearTimeout(stop);
    }
  }

  // -- the token ----------------------------------------------------------------------

  function askForToken(message) {
    connection("token", "needs a token");
    byId("auth-message").textContent = message;
    byId("token-form").hidden = false;
    byId("token-forget").hidden = true;
    byId("token").focus();
  }

  function useToken(event) {
    event.preventDefault();
    const field = byId("token");
    const token = field.value.trim();
    if (!token) return;
    sessionStorage.setItem(TOKEN_KEY, token);
    field.value = "";
    byId("token-form").hidden = true;
    byId("auth-message").textContent = "";
    schedule(0);
  }

  function forgetToken() {
    sessionStorage.removeItem(TOKEN_KEY);
    clearTimeout(timer);
    askForToken("Token forgotten.");
  }

  // -- drawing ------------------------------------------------------------------------

  function drawStatus(s) {
    show("mode", s.mode);
    show("strategy", s.strategy);
    show("model-version", String(s.version), s.version);
    show("checksum", s.checksum.slice(0, 16), s.checksum);
    show("clients", list(s.clients), s.clients.join(","));
    show("accepted", String(s.accepted), s.accepted);
    show("duplicates", String(s.duplicates), s.duplicates);
    show("rejected", String(s.rejected), s.rejected);
    const refused = Object.entries(s.refused).filter(([, n]) => n > 0);
    show("refused", refused.length ? refused.map(([code, n]) => `${code} ${n}`).join(", ") : "none",
      refused.map(([code, n]) => `${code}=${n}`).join(","));
    show("pending", String(s.pending), s.pending);
    const r = s.round;
    if (r === null) {
      show("round-id", s.mode === "async" ? "none (async)" : "none", null);
      for (const id of ["round-status", "round-base", "round-selected", "round-uploaded",
        "round-quorum", "round-deadline"]) show(id, "–", null);
      return;
    }
    show("round-id", String(r.round_id), r.round_id);
    show("round-status", `(${r.status})`, r.status);
    show("round-base", String(r.base_version), r.base_version);
    show("round-selected", list(r.selected), r.selected.join(","));
    show("round-uploaded", list(r.uploaded), (r.uploaded || []).join(","));
    show("round-quorum", r.quorum === null ? "–" : String(r.quorum), r.quorum);
    show("round-deadline",
      r.deadline_in_s === null ? "–" : `in ${r.deadline_in_s.toFixed(1)} s`, r.deadline_in_s);
  }

  async function drawHistory(s) {
    const body = byId("rounds");
    const current = s.round === null ? null : s.round.round_id;
    const wanted = [];
    if (current !== null) {
      for (let id = current - 1; id >= Math.max(0, current - HISTORY); id -= 1) wanted.push(id);
    }
    for (const id of wanted) {
      // Rounds open one after another from 0, so every earlier id has a closed record.
      if (!closedRounds.has(id)) closedRounds.set(id, await api(`v1/rounds/${id}`));
    }
    while (body.firstChild) body.removeChild(body.firstChild);
    for (const id of wanted) {
      const rec = closedRounds.get(id);
      const row = document.createElement("tr");
      row.dataset.round = String(id);
      row.className = rec.status;
      const cells = [rec.round_id, rec.status, rec.base_version, rec.new_version ?? "–", rec.note ?? ""];
      for (const text of cells) {
        const cell = document.createElement("td");
        cell.textContent = String(text);
        row.appendChild(cell);
      }
      body.appendChild(row);
    }
  }

  // -- polling ------------------------------------------------------------------------

  function schedule(delay) {
    clearTimeout(timer);
    timer = setTimeout(poll, delay);
  }

  async function poll() {
    if (document.body.dataset.auth === "bearer" && !storedToken()) {
      askForToken("");
      return;
    }
    try {
      const status = await api("v1/status");
      try {
        drawStatus(status);
      } catch (error) {
        console.error("could not draw the status", error);
      }
      await drawHistory(status);
    } catch (error) {
      if (error instanceof Unauthorized) {
        sessionStorage.removeItem(TOKEN_KEY);
        askForToken("The server refused that token; try another.");
        return;
      }
      failures += 1;
      const delay = Math.min(MAX_BACKOFF_MS, POLL_MS * 2 ** failures);
      connection("retrying", `no answer (${error.message}); retrying in ${(delay / 1000).toFixed(0)} s`);
      schedule(delay);
      return;
    }
    failures = 0;
    document.body.dataset.updates = String(Number(document.body.dataset.updates) + 1);
    connection("live", "live");
    byId("token-forget").hidden = !storedToken();
    schedule(POLL_MS);
  }

  byId("token-form").addEventListener("submit", useToken);
  byId("token-forget").addEventListener("click", forgetToken);
  poll();
})();
