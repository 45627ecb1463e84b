"use strict";
// Shared by every page: the live event stream (with its own reconnect watchdog), JSON
// requests, the pairing token, and safe text output. Nothing here ever builds HTML from data:
// every value reaches the page through textContent or an attribute.

const Affecta = (() => {
  let heartbeatS = 10;

  function setText(id, value) {
    const el = document.getElementById(id);
    if (el) el.textContent = value === null || value === undefined ? "–" : String(value);
  }

  async function getJSON(path) {
    const response = await fetch(path, { cache: "no-store", headers: { Accept: "application/json" } });
    let body = null;
    try { body = await response.json(); } catch (_) { body = null; }
    return { ok: response.ok, status: response.status, body };
  }

  async function postJSON(path, data, token) {
    const headers = { "Content-Type": "application/json", Accept: "application/json" };
    if (token) headers["X-Affecta-Token"] = token;
    let response;
    try {
      response = await fetch(path, { method: "POST", headers, body: JSON.stringify(data), cache: "no-store" });
    } catch (_) {
      return { ok: false, status: 0, body: { error: "the robot cannot be reached; try again" } };
    }
    let body = null;
    try { body = await response.json(); } catch (_) { body = { error: "the robot sent no answer" }; }
    return { ok: response.ok, status: response.status, body };
  }

  // The pairing token. ?token= in the address (the robot prints that link) is taken once and
  // removed from the address; from then on the token is what this tab holds, which the code
  // form and the robot's own screen (a new code after a restart) may replace. Reading the
  // address on every vote would pin the tab to the first code for good.
  let heldToken = "";
  (function adoptTokenFromAddress() {
    const params = new URLSearchParams(window.location.search);
    const fromUrl = params.get("token");
    if (!fromUrl) return;
    setToken(fromUrl);
    params.delete("token");
    const rest = params.toString();
    try {
      history.replaceState(null, "", window.location.pathname + (rest ? "?" + rest : "") + window.location.hash);
    } catch (_) { /* an old browser keeps the address as it is */ }
  })();

  function token() {
    try { return sessionStorage.getItem("affecta-token") || heldToken; } catch (_) { return heldToken; }
  }

  function setToken(value) {
    heldToken = value;
    try { sessionStorage.setItem("affecta-token", value); } catch (_) { /* private mode */ }
  }

  // Follow the robot. EventSource retries a dropped connection by itself, but gives up for
  // good on an HTTP error (a restarting server can answer 503, a full one 429 or 503 with
  // Retry-After), and never notices a link that died silently; so a watchdog replaces the
  // stream when it closed or went quiet for three heartbeats, waiting 1, 2, 4 ... up to 15 s
  // between attempts that fail (a page cannot read Retry-After, and a refused page must not
  // ask twice a second). The server sends the latest event of each kind first, so a new
  // stream catches up at once.
  function follow(onEvent, onStatus) {
    let source = null;
    let lastSeen = Date.now();
    let attempts = 0;
    let retryAt = 0;

    function open() {
      if (source) source.close();
      onStatus("connecting");
      source = new EventSource("/events");
      source.onopen = () => { attempts = 0; lastSeen = Date.now(); onStatus("live"); };
      source.onmessage = (e) => {
        lastSeen = Date.now();
        let message;
        try { message = JSON.parse(e.data); } catch (_) { return; }
        if (message && typeof message.kind === "string") onEvent(message);
      };
      source.addEventListener("ping", () => { lastSeen = Date.now(); });
      source.onerror = () => {
        if (source.readyState === EventSource.CLOSED) onStatus("offline");
        else onStatus("reconnecting");
      };
    }

    setInterval(() => {
      const now = Date.now();
      const closed = source.readyState === EventSource.CLOSED;
      const quiet = now - lastSeen > 3000 * heartbeatS + 1000;
      if ((closed || quiet) && now >= retryAt) {
        attempts += 1;
        const wait = Math.min(15000, 1000 * 2 ** (attempts - 1));
        retryAt = now + wait;
        lastSeen = now + wait;  // (a new stream gets that long before it counts as quiet)
        open();
      }
    }, 500);
    open();
    return { reconnect: open, close: () => source && source.close() };
  }

  function setHeartbeat(seconds) {
    if (typeof seconds === "number" && seconds > 0) heartbeatS = seconds;
  }

  function showConnection(status) {
    document.body.dataset.connection = status;
    setText("connection", status === "live" ? "live" : status);
  }

  return { setText, getJSON, postJSON, token, setToken, follow, setHeartbeat, showConnection };
})();
