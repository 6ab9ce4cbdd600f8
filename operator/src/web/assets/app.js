// The loggrip station's teleop page (docs/operator.md). Plain JavaScript, no libraries.
//
// Live state comes from the station's server-sent events (`/api/events?machine=site/machine`,
// one `update` with the fleet and the chosen machine's view per change); commands go to
// `POST /api/machines/{site}/{machine}/commands` and every result is shown.
//
// Test hook: `/?machine=S/M&autotest=approve-first` clicks the Approve button of the first
// proposal the edge judges graspable, once this station controls the machine in semi-auto
// (the same button and code path as a person's click), and reports in #autotest.
"use strict";

const params = new URLSearchParams(location.search);
const autotest = params.get("autotest");
let selected = params.get("machine"); // "site/machine"
let source = null; // EventSource
let lastMachine = null; // latest machine view
let selectedTrack = null;
let shownDetections = null; // the detections drawn on the canvas (clicks are tested on them)
let image = null; // latest camera picture (HTMLImageElement)
let imageFrame = null; // its frame id
let imageDetections = null; // the detections of that frame, when the station still had them
let imageLoading = false;
const autotestState = { done: false, tries: 0, pending: false };

const $ = (id) => document.getElementById(id);

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v;
    else if (k.startsWith("data-")) e.setAttribute(k, v);
    else if (k === "onclick") e.addEventListener("click", v);
    else e[k] = v;
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function apiPath(id) {
  const [site, machine] = id.split("/");
  return `/api/machines/${encodeURIComponent(site)}/${encodeURIComponent(machine)}`;
}

function age(s) {
  if (s === null || s === undefined) return "never";
  if (s < 1) return "now";
  if (s < 120) return `${Math.round(s)} s ago`;
  return `${Math.round(s / 60)} min ago`;
}

// ---- live updates -------------------------------------------------------------------------

function connect() {
  if (source) source.close();
  const q = selected ? `?machine=${encodeURIComponent(selected)}` : "";
  source = new EventSource(`/api/events${q}`);
  source.addEventListener("open", () => setConn(true));
  source.addEventListener("error", () => setConn(false));
  source.addEventListener("update", (ev) => {
    setConn(true);
    update(JSON.parse(ev.data));
  });
}

function update(data) {
  renderFleet(data.fleet);
  if (!selected && data.fleet.machines.length > 0) {
    select(data.fleet.machines[0].id);
    return;
  }
  renderMachine(data.machine);
}

function setConn(ok) {
  const c = $("conn");
  c.textContent = ok ? "live" : "reconnecting";
  c.className = `conn ${ok ? "good" : "bad"}`;
}

function select(id) {
  if (id === selected) return;
  selected = id;
  selectedTrack = null;
  image = null;
  imageFrame = null;
  imageDetections = null;
  const url = new URL(location.href);
  url.searchParams.set("machine", id);
  history.replaceState(null, "", url);
  connect();
}

// ---- fleet --------------------------------------------------------------------------------

function renderFleet(fleet) {
  $("operator").textContent = `operator ${fleet.operator}`;
  const body = $("fleet").querySelector("tbody");
  body.replaceChildren();
  $("fleet-empty").hidden = fleet.machines.length > 0;
  for (const m of fleet.machines) {
    const dot = el("span", { class: `dot ${m.online ? (m.stale ? "stale" : "on") : ""}` });
    dot.title = m.online ? (m.stale ? "online, no recent status" : "online") : "offline";
    const control = m.you_control ? "you" : (m.controller || "nobody");
    const row = el("tr", { class: m.id === selected ? "selected" : "", onclick: () => select(m.id) },
      el("td", {}, dot),
      el("td", {}, m.id),
      el("td", {}, m.mode || "-"),
      el("td", {}, control),
      el("td", {}, m.online ? age(m.last_status_age_s) : "offline"),
      el("td", {}, m.logs_loaded));
    body.append(row);
  }
}

// ---- one machine --------------------------------------------------------------------------

function renderMachine(m) {
  lastMachine = m;
  if (!m) {
    $("m-title").textContent = selected ? `${selected}: not heard yet` : "No machine selected";
    $("m-status").textContent = "";
    drawView();
    return;
  }
  $("m-title").textContent = m.id;
  const bits = [
    m.online ? "online" : "OFFLINE",
    `mode ${m.mode || "?"}`,
    `health ${m.health || "?"}${m.issues.length ? ` (${m.issues.join("; ")})` : ""}`,
    `control: ${m.you_control ? `you (${m.controller || "granted"})` : (m.controller || "nobody")}`,
    m.frame_rate_hz !== null ? `${m.frame_rate_hz.toFixed(1)} fps` : null,
    m.source ? `source ${m.source}` : null,
    `status ${age(m.last_status_age_s)}`,
    `${m.logs_loaded} logs loaded, ${m.grips_failed} grips failed`,
  ].filter(Boolean);
  $("m-status").textContent = bits.join(" · ");
  for (const b of document.querySelectorAll("#controls button")) {
    b.disabled = !m.online && b.dataset.cmd !== "estop";
  }
  renderCandidates(m);
  renderLog("commands", m.commands.map((c) => ({
    cls: c.outcome,
    text: `${new Date(c.at_unix_ms).toLocaleTimeString()} ${c.origin} ${c.text}: ${resultText(c)}`,
  })));
  renderLog("events", m.events.map((e) => ({ cls: "", text: `${age(e.age_s)} ${e.text}` })));
  loadCamera(m);
  drawView();
  runAutotest(m);
}

function resultText(c) {
  switch (c.outcome) {
    case "accepted": return `accepted (mode ${c.mode})`;
    case "rejected": return `rejected: ${c.detail}`;
    case "no_reply": return `no reply: ${c.detail}`;
    default: return `failed: ${c.detail}`;
  }
}

function renderLog(id, items) {
  const list = $(id);
  const atBottom = list.scrollTop + list.clientHeight >= list.scrollHeight - 4;
  list.replaceChildren(...items.map((i) => el("li", { class: i.cls }, i.text)));
  if (atBottom) list.scrollTop = list.scrollHeight;
}

const CONDITIONS = [
  ["a_left_arm", "A"], ["b_right_arm", "B"], ["c_opening", "C"], ["d_height", "D"],
  ["e_sweep", "E"], ["f_roll", "F"], ["g_yaw", "G"],
];

function renderCandidates(m) {
  const body = $("candidates").querySelector("tbody");
  body.replaceChildren();
  const c = m.candidates;
  if (!c) {
    $("cand-note").textContent = "(none received)";
    return;
  }
  const choices = m.choices || { selected_track: null, rejected_tracks: [] };
  const chosen = [];
  if (choices.selected_track !== null) chosen.push(`selected T${choices.selected_track}`);
  if (choices.rejected_tracks.length) chosen.push(`rejected ${choices.rejected_tracks.map((t) => `T${t}`).join(" ")}`);
  $("cand-note").textContent = `frame ${c.frame_id}, ${age(c.age_s)}${chosen.length ? `; ${chosen.join(", ")}` : ""}`;
  const list = [...c.candidates].sort((a, b) => (b.id === c.proposed) - (a.id === c.proposed));
  for (const k of list) {
    const proposed = k.id === c.proposed;
    const rejected = k.track_ids.some((t) => choices.rejected_tracks.includes(t));
    const held = CONDITIONS.map(([f, l]) => (k.grasp.conditions[f] ? l : "·")).join("");
    const p = k.grasp.probability;
    body.append(el("tr", { class: proposed ? "proposed" : rejected ? "rejected" : "" },
      el("td", {}, `C${k.id}${proposed ? " ★" : ""}${rejected ? " (rejected)" : ""}`),
      el("td", {}, k.track_ids.map((t) => `T${t}${t === choices.selected_track ? " (selected)" : ""}`).join("+")),
      el("td", { class: `verdict-${k.grasp.verdict}` }, k.grasp.verdict),
      el("td", {}, p === null || p === undefined ? "-" : p.toFixed(2)),
      el("td", {}, `${k.range_m.toFixed(2)} m`),
      el("td", {}, held),
      el("td", {}, `${k.ttl_ms} ms`),
      el("td", {},
        el("button", { class: "approve", "data-approve": String(k.id),
          onclick: () => command({ action: "approve", candidate: k.id }, `Approve C${k.id}`) }, "Approve"),
        " ",
        el("button", { class: "reject", "data-reject": String(k.id),
          onclick: () => command({ action: "reject", candidate: k.id }, `Reject C${k.id}`) }, "Reject"))));
  }
  if (list.length === 0) {
    body.append(el("tr", {}, el("td", { colSpan: 8, class: "muted" }, "no candidates in this frame")));
  }
}

// ---- commands -----------------------------------------------------------------------------

async function command(body, label) {
  if (!selected) return { ok: false };
  const r = $("result");
  r.className = "result pending";
  r.textContent = `${label}: sent…`;
  let status = 0;
  let reply = null;
  try {
    const res = await fetch(`${apiPath(selected)}/commands`, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    status = res.status;
    reply = await res.json();
  } catch (e) {
    r.className = "result error";
    r.textContent = `${label}: the station did not answer (${e})`;
    return { ok: false, status };
  }
  if (status === 200) {
    r.className = "result accepted";
    r.textContent = `${label}: accepted by ${reply.machine} (command ${reply.seq}; mode now ${reply.mode})`;
  } else {
    r.className = status === 409 ? "result rejected" : "result error";
    r.textContent = `${label}: ${status} ${reply.error}: ${reply.detail}`;
  }
  return { ok: status === 200, status, reply };
}

for (const b of document.querySelectorAll("#controls button")) {
  b.addEventListener("click", () => {
    const body = { action: b.dataset.cmd };
    if (b.dataset.mode) body.mode = b.dataset.mode;
    command(body, b.textContent);
  });
}

// ---- camera view with mask and candidate overlays -----------------------------------------

function loadCamera(m) {
  const cam = m.camera;
  if (!cam || cam.frame_id === imageFrame || imageLoading) return;
  imageLoading = true;
  // In the document, so that the first picture delays the page's load event.
  const img = document.createElement("img");
  $("images").replaceChildren(img);
  const want = cam.frame_id;
  const dets = m.camera_detections;
  img.onload = () => {
    image = img;
    imageFrame = want;
    imageDetections = dets;
    imageLoading = false;
    drawView();
  };
  img.onerror = () => { imageLoading = false; };
  img.src = `${apiPath(m.id)}/camera.jpg?frame=${want}`;
}

const VERDICT_COLOR = { Graspable: [46, 204, 113], OnTheBorder: [240, 180, 41], Outside: [229, 72, 77] };
const PLAIN_COLOR = [74, 163, 255];

/// The source image size the detections refer to.
function sourceSize(m) {
  if (m && m.detections) return [m.detections.image_width, m.detections.image_height];
  if (m && m.camera) return [m.camera.source_width, m.camera.source_height];
  return [1280, 720];
}

/// For each track: the candidate on it that matters most (the proposal, else the first).
function trackCandidates(m) {
  const out = new Map();
  if (!m || !m.candidates) return out;
  for (const k of m.candidates.candidates) {
    const proposed = k.id === m.candidates.proposed;
    for (const t of k.track_ids) {
      if (!out.has(t) || proposed) out.set(t, { cand: k, proposed });
    }
  }
  return out;
}

/// A log's mask as a small canvas of its box, filled where the mask is.
function maskCanvas(log, rgb, alpha) {
  const b = log.bbox;
  const w = b.u_max - b.u_min + 1;
  const h = b.v_max - b.v_min + 1;
  const c = document.createElement("canvas");
  c.width = w;
  c.height = h;
  const ctx = c.getContext("2d");
  const data = ctx.createImageData(w, h);
  let pos = 0;
  log.mask.runs.forEach((run, i) => {
    if (i % 2 === 1) {
      for (let p = pos; p < pos + run && p < w * h; p++) {
        data.data[p * 4] = rgb[0];
        data.data[p * 4 + 1] = rgb[1];
        data.data[p * 4 + 2] = rgb[2];
        data.data[p * 4 + 3] = alpha;
      }
    }
    pos += run;
  });
  ctx.putImageData(data, 0, 0);
  return c;
}

/// Whether source pixel (u, v) is inside the log's mask.
function maskHas(log, u, v) {
  const b = log.bbox;
  if (u < b.u_min || u > b.u_max || v < b.v_min || v > b.v_max) return false;
  const w = b.u_max - b.u_min + 1;
  const local = (v - b.v_min) * w + (u - b.u_min);
  let pos = 0;
  for (let i = 0; i < log.mask.runs.length; i++) {
    pos += log.mask.runs[i];
    if (local < pos) return i % 2 === 1;
  }
  return false;
}

function drawView() {
  const canvas = $("camera");
  const m = lastMachine;
  const [sw, sh] = sourceSize(m);
  const width = Math.min(880, Math.max(320, canvas.parentElement.clientWidth || 880));
  const height = Math.round((width * sh) / sw);
  if (canvas.width !== width || canvas.height !== height) {
    canvas.width = width;
    canvas.height = height;
  }
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#0c0e10";
  ctx.fillRect(0, 0, width, height);
  const note = [];
  // On a picture, the masks of the picture's own frame; on the blank canvas, the latest.
  let dets = m ? m.detections : null;
  if (image && m && m.camera) {
    ctx.drawImage(image, 0, 0, width, height);
    note.push(`camera frame ${imageFrame} (${m.camera.width}×${m.camera.height} of ${m.camera.source_width}×${m.camera.source_height}, ${age(m.camera.age_s)})`);
    if (imageDetections && imageDetections.frame_id === imageFrame) dets = imageDetections;
  } else {
    note.push("no camera picture from this machine: masks on a blank canvas of the image size");
  }
  shownDetections = dets;
  if (!dets) {
    note.push("no detections yet");
    $("camera-note").textContent = note.join("; ");
    return;
  }
  const sx = width / sw;
  const sy = height / sh;
  const byTrack = trackCandidates(m);
  ctx.font = "12px sans-serif";
  for (const log of dets.logs) {
    const tc = byTrack.get(log.track_id);
    const rgb = tc ? VERDICT_COLOR[tc.cand.grasp.verdict] : PLAIN_COLOR;
    const alpha = tc && tc.proposed ? 150 : 90;
    const b = log.bbox;
    const x = b.u_min * sx;
    const y = b.v_min * sy;
    const w = (b.u_max - b.u_min + 1) * sx;
    const h = (b.v_max - b.v_min + 1) * sy;
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(maskCanvas(log, rgb, alpha), x, y, w, h);
    ctx.lineWidth = tc && tc.proposed ? 3 : 1;
    ctx.strokeStyle = `rgb(${rgb.join(",")})`;
    ctx.setLineDash(log.track_id === selectedTrack ? [6, 4] : []);
    if (log.track_id === selectedTrack) ctx.strokeStyle = "#ffffff";
    ctx.strokeRect(x, y, w, h);
    ctx.setLineDash([]);
    const label = `T${log.track_id} ${log.score.toFixed(2)}${tc ? ` C${tc.cand.id}${tc.proposed ? " ★ proposed" : ""}` : ""}`;
    const ty = y > 16 ? y - 4 : y + h + 14;
    ctx.fillStyle = "rgba(0,0,0,0.6)";
    ctx.fillRect(x, ty - 12, ctx.measureText(label).width + 6, 15);
    ctx.fillStyle = "#ffffff";
    ctx.fillText(label, x + 3, ty);
  }
  note.push(`masks of frame ${dets.frame_id}: ${dets.logs.length} log(s); click a log to select it`);
  $("camera-note").textContent = note.join("; ");
}

$("camera").addEventListener("click", (ev) => {
  const m = lastMachine;
  const dets = shownDetections;
  if (!m || !dets) return;
  const canvas = $("camera");
  const rect = canvas.getBoundingClientRect();
  const [sw, sh] = sourceSize(m);
  const u = Math.floor(((ev.clientX - rect.left) / rect.width) * sw);
  const v = Math.floor(((ev.clientY - rect.top) / rect.height) * sh);
  const hit = dets.logs.find((log) => maskHas(log, u, v))
    || dets.logs.find((log) => maskHas({ ...log, mask: { runs: [0, 1e12] } }, u, v));
  if (!hit) {
    $("result").className = "result muted";
    $("result").textContent = `no log at pixel (${u}, ${v})`;
    return;
  }
  selectedTrack = hit.track_id;
  drawView();
  command({ action: "select", track: hit.track_id }, `Select T${hit.track_id}`);
});

window.addEventListener("resize", drawView);

// ---- test hook ----------------------------------------------------------------------------

function runAutotest(m) {
  if (autotest !== "approve-first" || autotestState.done || autotestState.pending) return;
  const report = (text) => { $("autotest").textContent = `autotest: ${text}`; document.title = `autotest: ${text}`; };
  if (!m.you_control || m.mode !== "SemiAuto") { report("waiting for control in semi-auto"); return; }
  const c = m.candidates;
  const proposal = c && c.candidates.find((k) => k.id === c.proposed && k.grasp.verdict === "Graspable");
  if (!proposal) { report("waiting for a graspable proposal"); return; }
  const button = document.querySelector(`button[data-approve="${proposal.id}"]`);
  if (!button) { report(`no Approve button for C${proposal.id}`); return; }
  autotestState.pending = true;
  autotestState.tries += 1;
  // The button's own handler sends the command; watch the result it shows.
  const before = $("result").textContent;
  button.click();
  const wait = setInterval(() => {
    const r = $("result");
    if (r.textContent === before || r.classList.contains("pending")) return;
    clearInterval(wait);
    autotestState.pending = false;
    if (r.classList.contains("accepted")) {
      autotestState.done = true;
      report(`approved C${proposal.id}`);
    } else {
      report(`try ${autotestState.tries}: ${r.textContent}`);
      if (autotestState.tries >= 20) autotestState.done = true;
    }
  }, 50);
}

// The state the station embedded in the page: drawn at once, then live updates take over.
const initial = JSON.parse($("initial-state").textContent);
drawView();
if (initial) update(initial);
connect();
