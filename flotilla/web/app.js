// Flotilla's live mission page: plain JavaScript, no build step, no external assets.
// It reads the daemon's REST API and follows the chain's percepts over Server-Sent Events
// (GET /chains/{id}/events?from=0 replays the chain, then stays live).
"use strict";

const $ = (sel) => document.querySelector(sel);
const el = (tag, attrs = {}, ...children) => {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("data-")) node.setAttribute(k, v);
    else if (k === "onclick") node.addEventListener("click", v);
    else node[k] = v;
  }
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
};
const svg = (tag, attrs = {}, text) => {
  const node = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
};
const short = (hash) => (hash ? hash.slice(0, 12) + "…" : "");
// A list of names, the first few of a long one and how many more (a fleet of hundreds).
const names = (list, shown = 5, noun = "robots") => (list.length <= shown ? list.join(", ")
  : `${list.length} ${noun}: ${list.slice(0, shown).join(", ")} … (${list.length - shown} more)`);
const milli = (v) => (v / 1000).toString();

const page = {
  chain: null, source: null, detail: null, allocation: null, fleet: [], history: [],
  blocks: new Map(), feed: [], refreshTimer: null, selectedBlock: null,
  me: null, // the robot whose daemon serves this page (read-only), if it is a robot's
  robot: null, // the robot whose detail is open
  filter: "", // the robots table shows the robots that match it
  unreachableSince: null, // when the daemon stopped answering (the page shows how it was)
  kind: null, // "organisation" or "robot": what this daemon is
  token: sessionStorage.getItem("flotilla-token"), // the API token, kept in this tab only
  waitingKey: "", waitingSince: 0, // whom final waits for, and since when (alerts)
  view: { zoom: 1, dx: 0, dy: 0 }, // the map's zoom and pan (world units)
  mapScale: 1, // pixels a world unit, as last drawn
  trails: new Map(), // robot -> the positions this page saw it at, oldest first
};

// Each robot's trail: a point whenever its position changes (the last 200 kept).
function recordTrails() {
  for (const r of page.fleet) {
    if (!r.position) continue;
    const trail = page.trails.get(r.name) || [];
    const last = trail[trail.length - 1];
    if (!last || last[0] !== r.position[0] || last[1] !== r.position[1]) trail.push(r.position);
    if (trail.length > 200) trail.shift();
    page.trails.set(r.name, trail);
  }
}

function setUpMap() {
  const map = $("#map");
  const zoom = (factor) => { page.view.zoom = Math.min(64, Math.max(1 / 8, page.view.zoom * factor)); renderMap(); };
  $("#zoom-in").addEventListener("click", () => zoom(1.5));
  $("#zoom-out").addEventListener("click", () => zoom(1 / 1.5));
  $("#zoom-reset").addEventListener("click", () => { page.view = { zoom: 1, dx: 0, dy: 0 }; renderMap(); });
  map.addEventListener("wheel", (e) => { e.preventDefault(); zoom(e.deltaY < 0 ? 1.25 : 0.8); }, { passive: false });
  let drag = null;
  map.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY }; map.setPointerCapture(e.pointerId); });
  map.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const ctm = map.getScreenCTM(); // client pixels per SVG unit
    const k = (ctm ? ctm.a : 1) * page.mapScale;
    page.view.dx -= (e.clientX - drag.x) / k;
    page.view.dy += (e.clientY - drag.y) / k;
    drag = { x: e.clientX, y: e.clientY };
    if (!page.mapFrame) page.mapFrame = requestAnimationFrame(() => { page.mapFrame = null; renderMap(); });
  });
  const end = () => {
    drag = null;
    if (page.mapFrame) { cancelAnimationFrame(page.mapFrame); page.mapFrame = null; renderMap(); }
  };
  map.addEventListener("pointerup", end);
  map.addEventListener("pointercancel", end);
}

// The daemon does not answer: say so, grey what is shown, and show no robot as online.
function setUnreachable(down) {
  if (down && page.unreachableSince === null) page.unreachableSince = new Date();
  if (!down) page.unreachableSince = null;
  document.body.classList.toggle("stale", down);
  const banner = $("#unreachable");
  banner.hidden = !down;
  if (down) {
    banner.textContent = `The daemon does not answer (since ${page.unreachableSince.toLocaleTimeString()}): ` +
      "what is shown is how it was then; the page reconnects by itself.";
    $("#live").textContent = "○ unreachable";
    for (const r of page.fleet) r.online = false;
    renderFleet(); renderMap();
    if (page.allocation) { $("#status").textContent = `${page.allocation.status}?`; $("#status").className = "badge idle"; }
  }
}

async function checkReachable() {
  try { await getJSON("/health"); setUnreachable(false); return true; } catch (err) { setUnreachable(true); return false; }
}

async function getJSON(url) {
  const response = await fetch(url, { cache: "no-store" });
  if (!response.ok) throw new Error(`${url}: ${response.status}`);
  return response.json();
}

// --- acting from the page: every action is a request to this daemon's API with its
// token (asked once, kept in this tab's sessionStorage), answered by a transaction.

function setToken(token) {
  page.token = token || null;
  if (page.token) sessionStorage.setItem("flotilla-token", page.token);
  else sessionStorage.removeItem("flotilla-token");
  const state = $("#token-state");
  state.textContent = page.token ? "token kept in this tab: actions enabled" : "without the token this page only shows";
  $("#token-forget").hidden = !page.token;
  $("#token").value = "";
  $("#org-actions").hidden = !(page.token && page.kind === "organisation");
  if (page.allocation) { renderTasks(); renderRobot(); }
}

function report(text, ok) {
  const out = $("#action-result");
  out.textContent = text;
  out.className = ok ? "ok" : "bad";
}

function reasonOf(data, status) {
  const detail = data && data.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) return detail.map((d) => `${(d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ");
  return `HTTP ${status}`;
}

async function send(method, url, body) {
  if (!page.token) throw new Error("give this daemon's API token first");
  const headers = { Authorization: `Bearer ${page.token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(url, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await response.json(); } catch (err) { data = null; }
  if (response.status === 401) { setToken(null); throw new Error("the daemon refused the token (401): give it again"); }
  if (!response.ok) throw new Error(`refused (${response.status}): ${reasonOf(data, response.status)}`);
  return data;
}

async function act(what, method, url, body) {
  try {
    const data = await send(method, url, body);
    const n = (data && data.tx_ids) ? data.tx_ids.length : 0;
    const warnings = (data && data.warnings) || [];
    report(`${what}: ${n} transaction${n === 1 ? "" : "s"} sent` + (warnings.length ? ` · warning: ${warnings.join("; ")}` : ""), true);
    scheduleRefresh();
    return data;
  } catch (err) { report(`${what}: ${err.message}`, false); return null; }
}

// A mission file as POST /chains/{id}/mission takes it: JSON, or one term a line
// (blank lines and # comments left out, as the CLI reads a .terms file).
function missionBody(name, text) {
  if (name.endsWith(".json")) return JSON.parse(text);
  const terms = text.split(/\r?\n/).map((l) => l.trim()).filter((l) => l && !l.startsWith("#"));
  return { terms };
}

function setUpActions() {
  $("#token-form").addEventListener("submit", (e) => { e.preventDefault(); setToken($("#token").value.trim()); });
  $("#token-forget").addEventListener("click", () => setToken(null));
  $("#mission-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const file = $("#mission-file").files[0];
    if (!file) { report("post mission: choose a file first", false); return; }
    let body;
    try { body = missionBody(file.name, await file.text()); } catch (err) { report(`post mission: ${file.name} is not JSON: ${err.message}`, false); return; }
    if (await act(`post mission ${file.name}`, "POST", `/chains/${page.chain}/mission`, body)) $("#mission-file").value = "";
  });
  $("#task-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const form = new FormData(e.target);
    const task = { id: form.get("id").trim(), type: "AT", region: form.get("region"), role: form.get("role") };
    if (form.get("name").trim()) task.name = form.get("name").trim();
    if (await act(`post task ${task.id}`, "POST", `/chains/${page.chain}/tasks`, { tasks: [task] })) e.target.reset();
  });
  setToken(page.token);
}

function renderTaskForm() {
  if (!page.detail) return;
  for (const [field, names] of [["region", Object.keys(page.detail.regions)], ["role", Object.keys(page.detail.roles)]]) {
    const select = $(`#task-form select[name=${field}]`);
    const now = [...select.options].map((o) => o.value).join("\n");
    if (now === names.join("\n")) continue;
    const kept = select.value;
    select.replaceChildren(...names.map((n) => el("option", { value: n }, n)));
    if (names.includes(kept)) select.value = kept;
  }
}

async function start() {
  const health = await getJSON("/health");
  $("#peer").textContent = `${health.name} · ${health.kind}`;
  document.title = `Flotilla — ${health.name}`;
  page.kind = health.kind;
  if (health.kind === "robot") {
    page.me = health.name;
    const note = $("#readonly");
    note.hidden = false;
    note.textContent = `View from robot ${health.name}: the tasks it holds are marked "own"; ` +
      `without its API token nothing on this page writes, with it you report them done or failed.`;
  }
  setUpActions();
  setUpMap();
  $("#chain-select").addEventListener("change", (e) => selectChain(e.target.value));
  $("#fleet-filter").addEventListener("input", (e) => { page.filter = e.target.value.trim().toLowerCase(); renderFleet(); });
  await loadChains();
  setInterval(refreshFleet, 3000); // online/offline comes from Zenoh liveliness, not the chain
}

async function loadChains() {
  const chains = (await getJSON("/chains")).filter((c) => c.joined);
  const select = $("#chain-select");
  const known = new Set([...select.options].map((o) => o.value));
  for (const c of chains) {
    if (!known.has(c.chain_id)) {
      select.append(el("option", { value: c.chain_id }, `${c.name} (${c.chain_id.slice(-8)})${c.private ? " · copy" : ""}`));
    }
  }
  $("#empty").hidden = chains.length > 0;
  if (!chains.length) { setTimeout(loadChains, 1500); return; }
  const wanted = new URLSearchParams(location.search).get("chain");
  const pick = chains.find((c) => c.chain_id === wanted) || chains[chains.length - 1];
  if (page.chain === null) { select.value = pick.chain_id; selectChain(pick.chain_id); }
  setTimeout(loadChains, 5000); // new chains appear in the picker on their own
}

function selectChain(id) {
  if (page.source) page.source.close();
  Object.assign(page, { chain: id, detail: null, allocation: null, history: [], blocks: new Map(), feed: [], selectedBlock: null });
  $("#block-panel").hidden = true;
  renderFeed(); renderBlocks();
  const url = new URL(location.href); url.searchParams.set("chain", id); history.replaceState(null, "", url);
  const source = new EventSource(`/chains/${encodeURIComponent(id)}/events?from=0`);
  page.source = source;
  source.addEventListener("open", () => { setUnreachable(false); $("#live").textContent = "● live"; scheduleRefresh(); });
  source.addEventListener("error", () => { $("#live").textContent = "○ reconnecting"; checkReachable(); });
  source.addEventListener("transaction", (e) => {
    page.feed.push(JSON.parse(e.data));
    if (page.feed.length > 300) page.feed.shift();
    renderFeedSoon();
  });
  source.addEventListener("block", (e) => {
    const b = JSON.parse(e.data);
    page.blocks.set(b.height, b);
    // The header follows the chain panel at once (the allocation follows the refresh).
    if (page.detail) $("#height").textContent = `height ${b.height} · head ${short(b.hash)} · ${page.detail.strategy}`;
    scheduleRefresh();
  });
  scheduleRefresh();
}

function scheduleRefresh() {
  if (page.refreshTimer) return;
  page.refreshTimer = setTimeout(async () => {
    page.refreshTimer = null;
    const id = page.chain;
    try {
      const [detail, allocation, hist, lifecycle] = await Promise.all([
        getJSON(`/chains/${id}`), getJSON(`/chains/${id}/allocation`), getJSON(`/chains/${id}/history`),
        getJSON(`/chains/${id}/lifecycle`),
      ]);
      if (id !== page.chain) return;
      Object.assign(page, { detail, allocation, history: hist, lifecycle });
      await refreshFleet();
      renderAll();
    } catch (err) { console.warn(err); }
  }, 80);
}

let feedTimer = null;
function renderFeedSoon() { if (!feedTimer) feedTimer = setTimeout(() => { feedTimer = null; renderFeed(); }, 60); }

async function refreshFleet() {
  try {
    page.fleet = await getJSON("/fleet");
    recordTrails();
    if (page.unreachableSince !== null) setUnreachable(false);
    renderFleet(); renderMap(); renderAlerts(); renderHeard();
  } catch (err) { console.warn(err); checkReachable(); } // (an error is not yet absence)
}

function renderAll() {
  const a = page.allocation;
  const status = $("#status");
  status.textContent = a.status;
  status.className = `badge ${a.status}`;
  $("#height").textContent = `height ${a.height} · head ${short(a.head_hash)} · ${page.detail.strategy}`;
  $("#value").textContent = a.status === "final" ? `value of the allocation: ${a.value}` : "";
  const waiting = a.waiting_for || [];
  $("#waiting").textContent = a.status === "bidding" && waiting.length ? `waiting for ${names(waiting)}` : "";
  $("#waiting").title = "robots that have not agreed to the latest change: final waits for them (a stopped one until it is reported lost)";
  renderFleet(); renderTasks(); renderMap(); renderHistory(); renderBlocks(); renderFeed(); renderRobot();
  renderTaskForm(); renderAlerts();
}

// What needs an operator's attention, from what this daemon knows: robots offline or lost
// (with when they went and when their last status came), paused, tasks no robot plays
// (and why), and final held up by named robots.
const ago = (ms) => `${Math.max(0, Math.round((Date.now() - ms) / 1000))} s ago`;
const clock = (ms) => new Date(ms).toLocaleTimeString();

function heard(robot) {
  return robot && robot.status_ms ? `last status ${ago(robot.status_ms)}` : "no status heard";
}

function renderAlerts() {
  const d = page.detail, a = page.allocation;
  if (!d || !a) return;
  const out = []; // [level, subject, text, key, what a group of them is]
  const robots = d.members.filter((m) => m.kind === "robot").map((m) => m.name);
  for (const name of robots) {
    const r = page.fleet.find((x) => x.name === name);
    const since = r && r.since_ms ? ` since ${clock(r.since_ms)}` : "";
    if (a.lost.includes(name)) out.push(["bad", name, `is lost${since}: the allocation goes on without it (${heard(r)})`, "lost", "are lost: the allocation goes on without them"]);
    else if (r && !r.online) out.push(["bad", name, `is offline${since} (${heard(r)})`, "offline", "are offline"]);
    if ((d.paused || []).includes(name)) out.push(["warn", name, "is paused: it takes no task until resumed", "paused", "are paused: they take no task until resumed"]);
  }
  const reasons = new Map(); // by role: the same for every task of it
  const reasonFor = (t) => { if (!reasons.has(t.role)) reasons.set(t.role, reasonUnallocated(t)); return reasons.get(t.role); };
  const walk = (t) => {
    if (t.type !== "AT") { (t.subtasks || []).forEach(walk); return; }
    const s = a.tasks[t.id] || {};
    if (s.status !== "unallocated" && a.status === "final") return;
    const reason = reasonFor(t);
    const what = `${a.status === "final" ? "unallocated" : "has no robot"}: ${reason}`;
    if (a.status === "final" || reason.startsWith("no robot")) out.push(["warn", t.id, what, what, what.replace(/^has /, "have ")]);
  };
  d.tasks.forEach(walk);
  const waiting = a.status === "bidding" ? (a.waiting_for || []) : [];
  const key = waiting.join(",");
  if (key !== page.waitingKey) { page.waitingKey = key; page.waitingSince = Date.now(); }
  if (waiting.length && Date.now() - page.waitingSince > 10000) {
    out.push(["warn", "final", `waits for ${names(waiting)} (since ${clock(page.waitingSince)})`, "final", ""]);
  }
  // What more than five robots or tasks share (offline, lost, the same reason) is one line.
  const shared = new Map();
  for (const item of out) {
    if (!shared.has(item[3])) shared.set(item[3], []);
    shared.get(item[3]).push(item);
  }
  const lines = [];
  for (const items of shared.values()) {
    if (items.length > 5) {
      const subjects = items.map(([, subject]) => subject);
      const noun = robots.includes(subjects[0]) ? "robots" : "tasks";
      lines.push([items[0][0], `${items.length} ${noun}`, `${names(subjects, 5, noun)} ${items[0][4]}`]);
    } else {
      for (const [level, subject, text] of items) lines.push([level, subject, `${subject} ${text}`]);
    }
  }
  const cap = 25;
  if (lines.length > cap) lines.splice(cap, lines.length - cap, ["warn", "more", `… and ${lines.length - cap} more`]);
  const list = $("#alerts");
  list.replaceChildren(...lines.map(([level, about, text]) => el("li", { class: level, "data-about": about }, text)));
  if (!lines.length) list.append(el("li", { class: "muted" }, "nothing needs attention"));
  $("#alert-count").textContent = lines.length ? String(lines.length) : "";
}

function playable(robot) {
  if (!page.detail || !robot.capabilities) return [];
  const caps = new Set(robot.capabilities);
  return Object.entries(page.detail.roles).filter(([, need]) => need.every((c) => caps.has(c))).map(([r]) => r);
}

function holdings(name) {
  const a = page.allocation;
  return a ? Object.entries(a.assignments).filter(([, r]) => r === name).map(([leaf]) => leaf) : [];
}

// Why an atomic task is left out of a final allocation, as far as this page can tell.
function reasonUnallocated(t) {
  const need = page.detail.roles[t.role] || [];
  const members = new Set(page.detail.members.map((m) => m.name));
  const attested = Object.fromEntries(page.detail.members.filter((m) => m.capabilities).map((m) => [m.name, m.capabilities]));
  const robots = page.fleet.filter((r) => members.has(r.name) && (r.capabilities || attested[r.name]));
  const has = (r, c) => (!r.capabilities || r.capabilities.includes(c)) && (!attested[r.name] || attested[r.name].includes(c));
  const able = robots.filter((r) => need.every((c) => has(r, c)));
  const silent = page.detail.members.filter((m) => m.kind === "robot").length - robots.length;
  if (!able.length && silent > 0) return `no robot is known to play ${t.role} (needs ${need.join(", ")}; ${silent} told nothing)`;
  if (!able.length) return `no robot can play ${t.role} (needs ${need.join(", ")})`;
  const full = able.filter((r) => r.max_tasks !== null && holdings(r.name).length >= r.max_tasks);
  if (full.length === able.length) return `every robot that can play ${t.role} is at its capacity (${able.map((r) => r.name).join(", ")})`;
  return "worth more to no robot than what it holds";
}

function matches(robot) {
  if (!page.filter) return true;
  const words = [robot.name, ...(robot.capabilities || []), ...playable(robot), ...holdings(robot.name)];
  return page.filter.split(/\s+/).every((w) => words.some((x) => x.toLowerCase().includes(w)));
}

function renderFleet() {
  const body = $("#fleet tbody");
  body.replaceChildren();
  const members = page.detail ? new Set(page.detail.members.map((m) => m.name)) : null;
  const robots = page.fleet.filter((r) => !members || members.has(r.name));
  const shown = robots.filter(matches);
  $("#fleet-count").textContent = page.filter ? `${shown.length} of ${robots.length}` : `${robots.length}`;
  for (const robot of shown) {
    const mine = robot.name === page.me ? "mine " : "";
    body.append(el("tr", { "data-robot": robot.name, class: `${mine}clickable${page.robot === robot.name ? " selected" : ""}`, onclick: () => showRobot(robot.name) },
      el("td", {}, el("span", { class: `dot ${robot.online ? "on" : ""}`, title: robot.online ? "online" : "offline" })),
      el("td", { class: "holder" }, robot.name, page.detail && (page.detail.paused || []).includes(robot.name) ? el("span", { class: "paused-tag" }, " paused") : ""),
      el("td", {}, (robot.capabilities || ["?"]).join(", ")),
      el("td", {}, playable(robot).join(", ") || "–"),
      el("td", {}, robot.max_tasks ?? "?"),
      el("td", { class: "holds" }, holdings(robot.name).join(", ") || "–")));
  }
}

// One robot: what it can do, what it holds and what it said on the chain (its bids).
function showRobot(name) {
  page.robot = name;
  renderFleet();
  renderRobot();
  $("#robot-panel").scrollIntoView({ block: "nearest" });
}

// Why a robot holds what it holds: on a market chain its bid against the runner-up's, as
// the bids stood when the task was assigned (its lifecycle keeps them); otherwise what the
// task is worth to it in the allocation chosen.
function whyItWon(name, held) {
  const a = page.allocation;
  if (!a || !held.length) return "–";
  const market = page.detail && page.detail.strategy === "market";
  return held.map((leaf) => {
    const book = ((page.lifecycle || {})[leaf] || {}).bids || {};
    if (!market || !(name in book)) return `${leaf}: worth ${a.values[leaf] ?? "?"} to it in the allocation chosen`;
    const others = Object.entries(book).filter(([r]) => r !== name).sort((x, y) => y[1] - x[1] || (x[0] < y[0] ? -1 : 1));
    const runner = others.length ? ` against ${others[0][0]}'s ${others[0][1] / 1000}` : ", the only bid";
    return `${leaf}: its bid ${book[name] / 1000}${runner}`;
  }).join("; ");
}

function heardFact(robot) {
  return heard(robot) + (robot.since_ms ? ` · ${robot.online ? "online" : "offline"} since ${clock(robot.since_ms)}` : "");
}

// The open robot's heartbeat, as the fleet refreshes (the rest of its detail stays put).
function renderHeard() {
  const dd = $("#robot-detail dd[data-fact='heard']");
  const robot = page.robot !== null && page.fleet.find((r) => r.name === page.robot);
  if (dd && robot) dd.textContent = heardFact(robot);
}

function renderRobot() {
  const name = page.robot;
  if (name === null) return;
  const robot = page.fleet.find((r) => r.name === name);
  $("#robot-panel").hidden = false;
  const box = $("#robot-detail");
  if (!robot) { box.replaceChildren(el("p", { class: "muted" }, `${name} is not in this daemon's fleet`)); return; }
  const held = holdings(name);
  const member = page.detail && page.detail.members.find((m) => m.name === name);
  const lost = page.allocation && page.allocation.lost.includes(name);
  const paused = page.detail && (page.detail.paused || []).includes(name);
  const online = robot.online ? "online" : lost ? "offline (lost: the allocation goes on without it)" : "offline";
  const facts = [
    ["status", paused ? `${online} · paused: it takes no task and bids no more until resumed` : online],
    ["capabilities", (robot.capabilities || ["not published"]).join(", ")],
    ["attested", member && member.capabilities ? member.capabilities.join(", ") : "–"],
    ["roles", playable(robot).join(", ") || "–"],
    ["capacity used", `${held.length} of ${robot.max_tasks ?? "?"}`],
    ["position", robot.position ? robot.position.join(", ") : "–"],
    ["heard", heardFact(robot)],
    ["holds", held.join(", ") || "–"],
    ["why it won", whyItWon(name, held)],
    ["key", robot.key ? short(robot.key) : "–"],
  ];
  const said = page.feed.filter((tx) => tx.sender === name).slice(-40).reverse();
  const actions = [];
  if (page.token && member && (page.kind === "organisation" || name === page.me)) {
    actions.push(paused
      ? el("button", { class: "act", "data-action": "resume", onclick: () => pauseRobot(name, false) }, "resume")
      : el("button", { class: "act", "data-action": "pause", onclick: () => pauseRobot(name, true) }, "pause"));
  }
  if (page.token && page.kind === "organisation" && member) {
    actions.push(el("button", { class: "act", "data-action": "remove", onclick: () => removeRobot(name) }, "remove from this chain"));
  }
  box.replaceChildren(
    el("p", {}, el("b", {}, name), robot.name === page.me ? " (this daemon)" : "", ...actions),
    el("dl", {}, ...facts.flatMap(([k, v]) => [el("dt", {}, k), el("dd", { "data-fact": k }, v)])),
    el("p", { class: "muted" }, `its last ${said.length} transactions on this chain:`),
    el("ol", { class: "mono said", reversed: true }, ...said.map((tx) => el("li", { "data-kind": tx.payload.kind }, `#${tx.height} ${tx.term || tx.payload.kind}`))));
}

async function pauseRobot(name, paused) {
  if (paused && !confirm(`Pause ${name}? It gives up its tasks and bids no more until resumed.`)) return;
  await act(`${paused ? "pause" : "resume"} ${name}`, "PUT", `/chains/${page.chain}/members/${encodeURIComponent(name)}/paused`, { paused });
}

async function removeRobot(name) {
  if (!confirm(`Remove ${name} from this chain? Its work goes back to the others.`)) return;
  await act(`remove ${name}`, "DELETE", `/chains/${page.chain}/members/${encodeURIComponent(name)}`);
}

async function cancelTask(id) {
  if (!confirm(`Cancel task ${id}? Its holders let go of it everywhere; its id stays taken.`)) return;
  await act(`cancel ${id}`, "DELETE", `/chains/${page.chain}/tasks/${encodeURIComponent(id)}`);
}

async function reportTask(leaf, outcome, body) {
  await act(`${leaf} ${outcome}`, "POST", `/robot/tasks/${encodeURIComponent(leaf)}/${outcome}`, body);
}

// A task's lifecycle (GET /chains/{id}/lifecycle): its stage now, since when, how long it
// waited to be assigned; every stage with its time in the tooltip.
function lifeText(life) {
  const last = life.events[life.events.length - 1];
  const pct = life.stage === "underway" && life.progress !== null ? ` ${life.progress}%` : "";
  const waited = life.waited_ms !== null ? ` · waited ${(life.waited_ms / 1000).toFixed(1)} s` : "";
  return `${life.stage}${pct} since ${clock(last.at_ms)}${waited}`;
}

function lifeTitle(life) {
  return life.events.map((e) => `${clock(e.at_ms)} #${e.height} ${e.stage}${e.robot ? " " + e.robot : ""}${e.progress != null ? " " + e.progress + "%" : ""}`).join("\n");
}

function renderTasks() {
  const list = $("#tasks");
  list.replaceChildren();
  const a = page.allocation;
  const node = (t) => {
    const s = a.tasks[t.id] || { status: "bidding", robots: [] };
    const bits = [el("span", { class: "type" }, t.type), " ", el("b", {}, t.id), " ", t.name, " "];
    if (t.type === "AT") bits.push(el("span", { class: "muted" }, `${t.role} @ ${t.region} `));
    bits.push(el("span", { class: `badge ${s.status}` }, s.done ? "done" : s.status), " ");
    bits.push(el("span", { class: "holder" }, s.robots.length ? "→ " + s.robots.join(", ") : ""));
    const mine = page.me !== null && s.robots.includes(page.me);
    const life = (page.lifecycle || {})[t.id];
    if (life) bits.push(" ", el("span", { class: "stage", "data-stage": life.stage, title: lifeTitle(life) }, lifeText(life)));
    if (mine) bits.push(" ", el("span", { class: "mine-tag" }, "own"));
    if (mine && page.token && t.type === "AT" && !s.done) {
      if ((a.assigned || {})[t.id] === page.me) { // (work starts once final)
        bits.push(el("button", { class: "act small", "data-action": "underway", onclick: () => reportTask(t.id, "progress", { percent: 0 }) }, "underway"));
      }
      bits.push(el("button", { class: "act small", "data-action": "done", onclick: () => reportTask(t.id, "done") }, "done"),
        el("button", { class: "act small", "data-action": "failed", onclick: () => reportTask(t.id, "failed") }, "failed"));
    }
    if (t.type === "AT" && s.status === "unallocated" && a.status === "final") {
      bits.push(" ", el("span", { class: "reason" }, reasonUnallocated(t)));
    }
    const item = el("li", { "data-task": t.id, class: mine ? "mine" : "" }, ...bits);
    if (t.subtasks) item.append(el("ul", {}, ...t.subtasks.map(node)));
    return item;
  };
  const someDone = (t) => (t.type === "AT" ? Boolean((a.tasks[t.id] || {}).done) : (t.subtasks || []).some(someDone));
  for (const t of page.detail.tasks) {
    const item = node(t);
    if (page.token && page.kind === "organisation" && !someDone(t)) {
      item.insertBefore(el("button", { class: "act small", "data-action": "cancel", onclick: () => cancelTask(t.id) }, "cancel"),
        item.querySelector(":scope > ul"));
    }
    list.append(item);
  }
  for (const t of page.detail.cancelled || []) {
    list.append(el("li", { "data-task": t.id, class: "cancelled" }, el("span", { class: "type" }, t.type), " ",
      el("b", {}, t.id), " ", t.name || "", " ", el("span", { class: "badge cancelled" }, "cancelled")));
  }
  if (!page.detail.tasks.length && !(page.detail.cancelled || []).length) list.append(el("li", { class: "muted" }, "no tasks posted yet"));
}

function renderMap() {
  const map = $("#map");
  map.replaceChildren();
  if (!page.detail) return;
  const regions = Object.entries(page.detail.regions);
  const robots = page.fleet.filter((r) => r.position);
  const points = [...regions.map(([, p]) => p), ...robots.map((r) => r.position)];
  if (!points.length) { map.append(svg("text", { x: 10, y: 20 }, "no regions or positions yet")); return; }
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  // One scale for both axes (a metre is as long across as up), the extent centred.
  const [W, H, left, top] = [330, 230, 50, 20];
  const fit = (x1 > x0 || y1 > y0) ? Math.min(W / Math.max(x1 - x0, 1e-9), H / Math.max(y1 - y0, 1e-9)) : 1;
  // The operator's zoom and pan, in world units (the grid and scale bar follow them).
  const view = page.view;
  const scale = fit * view.zoom;
  const cx = (x0 + x1) / 2 + view.dx, cy = (y0 + y1) / 2 + view.dy;
  page.mapScale = scale;
  const sx = (x) => left + W / 2 + (x - cx) * scale;
  const sy = (y) => top + H / 2 - (y - cy) * scale;
  map.setAttribute("data-scale", String(scale));
  // A grid at a round step, labelled on the axes, and a scale bar of one step.
  const world = Math.max(W, H) / scale;
  const step = Math.pow(10, Math.floor(Math.log10(world / 4 || 1)));
  const nice = [1, 2, 5, 10].map((m) => m * step).find((s) => world / s <= 8) || step * 10;
  const gx0 = Math.ceil((cx - W / 2 / scale) / nice) * nice, gy0 = Math.ceil((cy - H / 2 / scale) / nice) * nice;
  for (let i = 0, gx = gx0; i < 40 && sx(gx) <= left + W + 0.5; i++, gx = gx0 + i * nice) {
    map.append(svg("line", { class: "grid", x1: sx(gx), y1: top, x2: sx(gx), y2: top + H }));
    map.append(svg("text", { class: "axis", x: sx(gx) - 6, y: top + H + 12 }, +gx.toFixed(6)));
  }
  for (let i = 0, gy = gy0; i < 40 && sy(gy) >= top - 0.5; i++, gy = gy0 + i * nice) {
    map.append(svg("line", { class: "grid", x1: left, y1: sy(gy), x2: left + W, y2: sy(gy) }));
    map.append(svg("text", { class: "axis", x: 4, y: sy(gy) + 3 }, +gy.toFixed(6)));
  }
  map.append(svg("line", { class: "scalebar", x1: left + W - nice * scale, y1: top + H + 24, x2: left + W, y2: top + H + 24, "data-length": nice }));
  map.append(svg("text", { class: "axis", x: left + W - nice * scale, y: top + H + 20 }, `${+nice.toFixed(6)} units`));
  // What lies in the plot area only (zoomed in, the rest is clipped); each robot's trail
  // of the positions this page saw it at.
  const defs = svg("defs");
  const clip = svg("clipPath", { id: "plot" });
  clip.append(svg("rect", { x: left - 12, y: top - 12, width: W + 24, height: H + 24 }));
  defs.append(clip);
  map.append(defs);
  const plot = svg("g", { "clip-path": "url(#plot)" });
  map.append(plot);
  for (const [name, trail] of page.trails) {
    if (trail.length > 1) {
      plot.append(svg("polyline", { class: "trail", "data-robot": name, points: trail.map(([x, y]) => `${sx(x)},${sy(y)}`).join(" ") }));
    }
  }
  const where = Object.fromEntries(regions);
  const leaves = {};
  const walk = (t) => { if (t.type === "AT") leaves[t.id] = t; (t.subtasks || []).forEach(walk); };
  page.detail.tasks.forEach(walk);
  for (const robot of robots) {
    for (const leaf of holdings(robot.name)) {
      const region = where[leaves[leaf]?.region];
      if (region) plot.append(svg("line", { class: "link", x1: sx(robot.position[0]), y1: sy(robot.position[1]), x2: sx(region[0]), y2: sy(region[1]) }));
    }
  }
  for (const [name, [x, y]] of regions) {
    plot.append(svg("rect", { class: "region", x: sx(x) - 9, y: sy(y) - 9, width: 18, height: 18, rx: 3 }));
    plot.append(svg("text", { x: sx(x) - 9, y: sy(y) + 22 }, name));
  }
  for (const robot of robots) {
    const [x, y] = robot.position;
    plot.append(svg("circle", { class: `robot ${robot.online ? "" : "off"}`, cx: sx(x), cy: sy(y), r: 6, "data-robot": robot.name }));
    plot.append(svg("text", { x: sx(x) + 8, y: sy(y) - 8 }, robot.name));
  }
}

function renderFeed() {
  const feed = $("#feed");
  feed.replaceChildren();
  for (const tx of page.feed.slice(-120).reverse()) {
    const kind = tx.payload.kind;
    let text = tx.term;
    if (kind === "agree") text = `agree (basis ${tx.payload.basis})`;
    else if (kind === "declare") text = `declare(capacity ${tx.payload.max_tasks}, ${Object.keys(tx.payload.utilities).length} utilities)`;
    else if (kind === "propose") text = `propose(${Object.entries(tx.payload.assignments).map(([l, r]) => `${l}→${r}`).join(", ")})`;
    else if (kind === "bundle") text = `bundle(${tx.payload.bundles.map((b) => `${b.units.join("+")}: ${b.value_milli / 1000}`).join("; ")})`;
    else if (kind === "offer") text = `offer(${Object.entries(tx.payload.bids).map(([r, u]) => `${r}: ${u.join("+")}`).join(", ")})`;
    else if (kind === "share") text = `share(${tx.payload.members.map((m) => m.name).join(", ")})`;
    else if (kind === "task" && !text) text = `task(${tx.payload.task.id}, ${tx.payload.task.type} of ${tx.payload.task.subtasks.length})`;
    else if (!text) text = kind;
    feed.append(el("li", { class: kind, "data-kind": kind }, `#${tx.height} ${tx.sender}: ${text}`));
  }
}

function renderHistory() {
  const body = $("#history tbody");
  body.replaceChildren();
  for (const h of [...page.history].reverse()) {
    const pairs = Object.entries(h.assignments).map(([l, r]) => `${l}→${r}`).join(", ") || "–";
    body.append(el("tr", {}, el("td", {}, h.height), el("td", {}, el("span", { class: `badge ${h.status}` }, h.status)),
      el("td", { class: "mono" }, pairs), el("td", {}, h.value)));
  }
}

function renderBlocks() {
  const body = $("#blocks tbody");
  body.replaceChildren();
  const heights = [...page.blocks.keys()].sort((a, b) => b - a).slice(0, 200);
  for (const h of heights) {
    const b = page.blocks.get(h);
    const row = el("tr", { class: `clickable ${page.selectedBlock === h ? "selected" : ""}`, "data-height": h, onclick: () => showBlock(h) },
      el("td", {}, h), el("td", { class: "mono" }, short(b.hash)), el("td", {}, b.proposer), el("td", {}, b.txs),
      el("td", { class: "muted", title: new Date(b.timestamp_ms).toLocaleString() }, new Date(b.timestamp_ms).toLocaleTimeString()));
    body.append(row);
  }
}

async function showBlock(height) {
  page.selectedBlock = height;
  renderBlocks();
  const data = await getJSON(`/chains/${page.chain}/blocks/${height}`);
  const header = data.block.header;
  const box = $("#block-detail");
  $("#block-panel").hidden = false;
  const shown = (k, v) => (k === "timestamp_ms" ? `${new Date(v).toLocaleString()} (${v})` : String(v));
  const rows = Object.entries(header).map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", { class: "mono" }, shown(k, v))));
  const signers = Object.keys(data.commit.signatures).join(", ");
  const txs = data.block.txs.map((tx) => el("tr", {},
    el("td", {}, tx.body.sender), el("td", {}, tx.body.seq), el("td", {}, tx.body.payload.kind),
    el("td", { class: "mono" }, JSON.stringify(tx.body.payload).slice(0, 160)),
    el("td", { class: "mono" }, short(tx.signature))));
  box.replaceChildren(
    el("p", {}, el("b", {}, `block ${height}`), " · hash ", el("span", { class: "mono" }, data.commit.block)),
    el("table", {}, ...rows),
    el("p", {}, el("b", {}, "signed by: "), signers, el("span", { class: "muted" }, " (commit certificate)")),
    el("table", {}, el("thead", {}, el("tr", {}, ...["sender", "seq", "kind", "payload", "signature"].map((t) => el("th", {}, t)))), ...txs));
  box.scrollIntoView({ block: "nearest" });
}

start().catch((err) => { $("#peer").textContent = `cannot reach the daemon: ${err}`; });
