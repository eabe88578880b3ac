// The stereonav web console (issue 18, 1). Reads the service's event stream
// (/v1/console/events: `robots` every second, `view` when a robot has a new picture),
// fetches the pictures and each robot's calibration history, and draws the history.
// Every request carries the operator token when one is given (the URL's #token=...,
// kept for the tab's session, or typed in when the service asks for one).
"use strict";

const TOKEN_KEY = "stereonav-token";
/// A robot whose last frame is older than this is stale, seconds.
const STALE_S = 2.0;
/// How often each robot's calibration history is read again, milliseconds.
const CALIBRATION_EVERY_MS = 2000;
/// Wait before reconnecting a lost event stream, milliseconds.
const RECONNECT_MS = 2000;
/// How often the picture of a robot streaming to another replica is asked for (this
/// replica relays it from its owner; no event announces it), milliseconds.
const RELAYED_EVERY_MS = 400;

const state = {
  token: "",
  cards: new Map(),
  connected: false,
};

function takeToken() {
  const hash = new URLSearchParams(location.hash.slice(1));
  const fromUrl = hash.get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
    history.replaceState(null, "", location.pathname + location.search);
  }
  state.token = sessionStorage.getItem(TOKEN_KEY) || "";
}

function authHeaders() {
  return state.token ? { Authorization: "Bearer " + state.token } : {};
}

function setStatus(text, cls) {
  const el = document.getElementById("status");
  el.textContent = text;
  el.className = cls || "";
}

/// Shows the token form (the service answered 401 or 403).
function askToken(status) {
  setStatus(status === 403 ? "this token may not watch (operator role needed)"
                           : "the service asks for a token", "down");
  document.getElementById("login").hidden = false;
}

function onLogin(event) {
  event.preventDefault();
  const input = document.getElementById("token");
  state.token = input.value.trim();
  input.value = "";
  sessionStorage.setItem(TOKEN_KEY, state.token);
  document.getElementById("login").hidden = true;
  listen();
}

/// The robot's card, made on first sight.
function card(id) {
  let c = state.cards.get(id);
  if (c) {
    return c;
  }
  const el = document.createElement("article");
  el.dataset.robot = id;
  const title = document.createElement("h2");
  title.textContent = id;
  const meta = document.createElement("div");
  meta.className = "meta";
  meta.textContent = "waiting for a picture";
  const remote = document.createElement("div");
  remote.className = "remote";
  remote.hidden = true;
  const img = document.createElement("img");
  img.alt = "live view of " + id;
  const warnings = document.createElement("ul");
  warnings.className = "warnings";
  const plot = document.createElement("canvas");
  plot.width = 640;
  plot.height = 210;
  plot.setAttribute("aria-label", "calibration history of " + id);
  el.append(title, meta, remote, img, warnings, plot);
  document.getElementById("views").append(el);
  c = { id, el, meta, remote, img, warnings, plot, url: null, fetching: false,
        wanted: null, shown: 0, calibrationAt: 0 };
  state.cards.set(id, c);
  return c;
}

function cell(row, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) {
    td.className = cls;
  }
  row.append(td);
}

function fixed(x, digits) {
  return typeof x === "number" ? x.toFixed(digits) : "–";
}

/// Health in a word: whether frames arrive and the calibration holds.
function health(r) {
  if (r.frames === undefined) {
    return ["on another replica", "warn"];
  }
  if (r.last_frame_age_s === null || r.last_frame_age_s === undefined) {
    return ["no frames yet", "warn"];
  }
  if (r.last_frame_age_s > STALE_S) {
    return ["stale", "bad"];
  }
  const c = state.cards.get(r.robot_id);
  if (c && c.warningCount > 0) {
    return ["warnings", "warn"];
  }
  if (r.calibration && !r.calibration.accepted && !r.calibration.confirmed) {
    return ["calibrating", "warn"];
  }
  return ["ok", "ok"];
}

function onRobots(list) {
  const body = document.querySelector("#robots tbody");
  const rows = [];
  for (const r of list.robots || []) {
    const row = document.createElement("tr");
    row.dataset.robot = r.robot_id;
    const [word, cls] = health(r);
    cell(row, r.robot_id);
    cell(row, word, "health " + cls);
    cell(row, fixed(r.rate_hz, 1));
    cell(row, r.frames === undefined ? "–" : String(r.frames));
    cell(row, r.dropped_frames === undefined ? "–" : String(r.dropped_frames));
    cell(row, r.errors === undefined ? "–" : String(r.errors));
    cell(row, fixed(r.last_frame_age_s, 1));
    cell(row, r.owner || list.replica_id || "here");
    rows.push(row);
    const c = card(r.robot_id);
    const elsewhere = r.frames === undefined && r.owner;
    c.remote.hidden = !elsewhere;
    c.remote.textContent = elsewhere ? "streams to replica " + r.owner + " (picture relayed)" : "";
    c.relayed = Boolean(elsewhere && r.streaming);
    if (r.frames !== undefined && Date.now() - c.calibrationAt > CALIBRATION_EVERY_MS) {
      c.calibrationAt = Date.now();
      loadCalibration(c);
    }
  }
  body.replaceChildren(...rows);
}

function onView(n) {
  const c = card(n.robot_id);
  c.warningCount = (n.warnings || []).length;
  c.warnings.replaceChildren(...(n.warnings || []).map((w) => {
    const li = document.createElement("li");
    li.textContent = w.kind + ": " + w.message;
    return li;
  }));
  c.meta.textContent = "frame " + n.sequence + " · path " + (n.path_status || "none") +
    " · " + n.clusters + (n.clusters === 1 ? " cluster" : " clusters");
  c.wanted = n.sequence;
  loadPicture(c);
}

/// Fetches the robot's newest picture, one request at a time.
async function loadPicture(c) {
  if (c.fetching || c.wanted === null || c.wanted <= c.shown) {
    return;
  }
  c.fetching = true;
  const wanted = c.wanted;
  const sequence = await fetchPicture(c);
  c.shown = Math.max(c.shown, wanted, sequence || 0);
  c.fetching = false;
  if (c.wanted > c.shown) {
    loadPicture(c);
  }
}

/// Shows the robot's picture if it is newer than the one shown; its sequence, or null.
async function fetchPicture(c) {
  try {
    const r = await fetch("/v1/robots/" + encodeURIComponent(c.id) + "/view.png",
                          { headers: authHeaders(), cache: "no-store" });
    if (!r.ok) {
      // 404: no picture yet (a relayed one starts with the first request).
      return null;
    }
    const sequence = Number(r.headers.get("x-stereonav-sequence"));
    const blob = await r.blob();
    if (sequence > 0 && sequence <= c.shown) {
      return sequence;
    }
    const old = c.url;
    c.url = URL.createObjectURL(blob);
    c.img.src = c.url;
    c.img.dataset.sequence = String(sequence);
    if (old) {
      URL.revokeObjectURL(old);
    }
    return sequence;
  } catch (e) {
    setStatus("picture of " + c.id + " not loaded: " + e.message, "down");
    return null;
  }
}

/// The pictures of robots that stream to other replicas, asked for in turn.
async function pollRelayed() {
  for (const c of state.cards.values()) {
    if (c.relayed && !c.fetching) {
      c.fetching = true;
      const sequence = await fetchPicture(c);
      if (sequence) {
        c.shown = Math.max(c.shown, sequence);
        c.meta.textContent = "frame " + sequence + " (relayed by this replica)";
      }
      c.fetching = false;
    }
  }
  setTimeout(pollRelayed, RELAYED_EVERY_MS);
}

async function loadCalibration(c) {
  try {
    const r = await fetch("/v1/robots/" + encodeURIComponent(c.id) + "/calibration",
                          { headers: authHeaders(), cache: "no-store" });
    if (r.ok) {
      drawCalibration(c.plot, await r.json());
    }
  } catch (e) {
    setStatus("calibration of " + c.id + " not loaded: " + e.message, "down");
  }
}

/// Pitch (°), height (m) and roll (°) over the history, one strip each; accepted
/// estimates green, rejected red.
function drawCalibration(canvas, cal) {
  const g = canvas.getContext("2d");
  const history = cal.history || [];
  g.fillStyle = "#000";
  g.fillRect(0, 0, canvas.width, canvas.height);
  g.font = "12px sans-serif";
  g.fillStyle = "#aaa";
  const now = cal.current;
  g.fillText("calibration (" + (cal.source || "?") + ")" + (now ?
    ": pitch " + fixed(now.pitch_deg, 2) + "°, height " + fixed(now.height_m, 3) +
    " m, roll " + fixed(now.roll_deg, 2) + "°, " + (now.accepted ? "accepted" : "rejected") +
    (now.reason ? " (" + now.reason + ")" : "") : ": none yet"), 6, 14);
  if (history.length === 0) {
    return;
  }
  const t0 = history[0].time_ns;
  const t1 = Math.max(history[history.length - 1].time_ns, t0 + 1);
  const strips = [["pitch °", "pitch_deg", 2], ["height m", "height_m", 3],
                  ["roll °", "roll_deg", 2]];
  const top = 22;
  const h = (canvas.height - top) / strips.length;
  const left = 70;
  const width = canvas.width - left - 8;
  strips.forEach(([name, key, digits], k) => {
    const y0 = top + k * h;
    const values = history.map((e) => e.calibration[key]).filter((v) => typeof v === "number");
    g.strokeStyle = "#333";
    g.strokeRect(left, y0 + 2, width, h - 6);
    g.fillStyle = "#aaa";
    g.fillText(name, 4, y0 + h / 2 + 4);
    if (values.length === 0) {
      return;
    }
    let lo = Math.min(...values);
    let hi = Math.max(...values);
    if (hi - lo < 1e-6) {
      lo -= 0.5;
      hi += 0.5;
    }
    g.fillText(hi.toFixed(digits), left - 44, y0 + 14);
    g.fillText(lo.toFixed(digits), left - 44, y0 + h - 6);
    const x = (t) => left + (width * (t - t0)) / (t1 - t0);
    const y = (v) => y0 + 4 + (h - 10) * (1 - (v - lo) / (hi - lo));
    g.strokeStyle = "#68f";
    g.beginPath();
    let started = false;
    for (const e of history) {
      const v = e.calibration[key];
      if (typeof v !== "number") {
        continue;
      }
      if (started) {
        g.lineTo(x(e.time_ns), y(v));
      } else {
        g.moveTo(x(e.time_ns), y(v));
        started = true;
      }
    }
    g.stroke();
    for (const e of history) {
      const v = e.calibration[key];
      if (typeof v === "number") {
        g.fillStyle = e.calibration.accepted ? "#3c3" : "#e44";
        g.fillRect(x(e.time_ns) - 1.5, y(v) - 1.5, 3, 3);
      }
    }
  });
}

/// Splits a server-sent events text stream into events.
function handleBlock(block) {
  let event = "message";
  const data = [];
  for (const line of block.split("\n")) {
    if (line === "" || line.startsWith(":")) {
      continue;
    }
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) {
      value = value.slice(1);
    }
    if (field === "event") {
      event = value;
    } else if (field === "data") {
      data.push(value);
    }
  }
  if (data.length === 0) {
    return;
  }
  let message;
  try {
    message = JSON.parse(data.join("\n"));
  } catch (e) {
    return;
  }
  if (event === "robots") {
    onRobots(message);
  } else if (event === "view") {
    onView(message);
  }
}

/// Reads the event stream (by fetch, so that it can carry the token), reconnecting when
/// it ends.
async function listen() {
  setStatus("connecting…");
  let r;
  try {
    r = await fetch("/v1/console/events", { headers: authHeaders(), cache: "no-store" });
  } catch (e) {
    setStatus("service unreachable, retrying", "down");
    setTimeout(listen, RECONNECT_MS);
    return;
  }
  if (r.status === 401 || r.status === 403) {
    askToken(r.status);
    return;
  }
  if (!r.ok || !r.body) {
    setStatus("event stream refused (" + r.status + "), retrying", "down");
    setTimeout(listen, RECONNECT_MS);
    return;
  }
  setStatus("live", "live");
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    let chunk;
    try {
      chunk = await reader.read();
    } catch (e) {
      break;
    }
    if (chunk.done) {
      break;
    }
    buffer += chunk.value.replace(/\r\n?/g, "\n");
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      handleBlock(buffer.slice(0, end));
      buffer = buffer.slice(end + 2);
    }
  }
  setStatus("event stream ended, reconnecting", "down");
  setTimeout(listen, RECONNECT_MS);
}

document.getElementById("login").addEventListener("submit", onLogin);
takeToken();
listen();
pollRelayed();
