// cvfd dashboard: renders /api/stream's farm snapshots; actions go to /api/action.
// No framework, no external asset: the page works on a farm without internet.
"use strict";

const SLOT_STATES = ["empty", "planted", "harvested", "needs_attention", "unknown", "skipped"];
const ui = { loggedIn: false, actionsEnabled: false, selected: {}, evidenceShown: {}, farm: null };

function esc(v) {
  return String(v ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}
function ago(t) {
  if (typeof t !== "number") return "";
  const s = Math.max(0, Date.now() / 1000 - t);
  if (s < 90) return `${Math.round(s)} s`;
  if (s < 5400) return `${Math.round(s / 60)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}
function clock(t) {
  return typeof t === "number" ? new Date(t * 1000).toLocaleTimeString() : "";
}
function day(t) {
  return typeof t === "number" ? new Date(t * 1000).toLocaleString() : "";
}
function key(slot) { return Array.isArray(slot) ? `${slot[0]},${slot[1]}` : ""; }
function cssId(prefix) { return "ws-" + prefix.replace(/[^A-Za-z0-9_-]/g, "_"); }

function say(text, isError) {
  const m = document.getElementById("message");
  m.textContent = text;
  m.className = "message" + (isError ? " error" : "");
  m.hidden = !text;
}

async function api(path, body) {
  const init = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, init);
  let doc = {};
  try { doc = await r.json(); } catch (e) { doc = { error: { code: "http", message: `HTTP ${r.status}` } }; }
  return { status: r.status, doc };
}

async function act(prefix, command, payload) {
  const { status, doc } = await api("/api/action", { workstation: prefix, command, payload: payload || {} });
  if (status === 200) say(`${prefix}: ${command} accepted${doc.note ? ": " + doc.note : ""}`, false);
  else say(`${prefix}: ${command} refused (${doc.error?.code}): ${doc.error?.message}`, true);
}

// --- session ---------------------------------------------------------------------------
async function refreshSession() {
  const { doc } = await api("/api/session");
  ui.loggedIn = !!doc.logged_in;
  ui.actionsEnabled = !!doc.actions_enabled;
  document.getElementById("session-text").textContent = ui.loggedIn ? "logged in" : ui.actionsEnabled ? "read-only (log in to act)" : "read-only dashboard";
  document.getElementById("token").hidden = ui.loggedIn || !ui.actionsEnabled;
  document.getElementById("login-button").hidden = ui.loggedIn || !ui.actionsEnabled;
  document.getElementById("logout-button").hidden = !ui.loggedIn;
  if (ui.farm) render(ui.farm);
}
document.getElementById("login").addEventListener("submit", async (e) => {
  e.preventDefault();
  const token = document.getElementById("token").value;
  const { status, doc } = await api("/api/login", { token });
  say(status === 200 ? "logged in" : `login refused: ${doc.error?.message}`, status !== 200);
  document.getElementById("token").value = "";
  refreshSession();
});
document.getElementById("logout-button").addEventListener("click", async () => { await api("/api/logout", {}); refreshSession(); });

// --- rendering -------------------------------------------------------------------------
function panelSvg(ws) {
  const pv = ws.panel_view;
  if (!pv) return `<p class="empty">No panel yet.</p>`;
  const rows = Math.max(1, ...pv.tubes.map((t) => t.slots.length));
  const W = 70, H = 46, pad = 22;
  const width = pad * 2 + W * pv.tubes.length, height = pad * 2 + H * rows;
  let s = `<svg width="${width}" height="${height}" role="img" aria-label="panel ${esc(pv.panel_id)}">`;
  pv.tubes.forEach((tube, i) => {
    const x = pad + i * W + W / 2;
    s += `<rect x="${x - 16}" y="${pad - 10}" width="32" height="${H * rows + 10}" rx="16" fill="#e7e9e4" stroke="#b9bfb7"/>`;
    s += `<text x="${x}" y="${height - 4}" font-size="11" text-anchor="middle" fill="#66706a">tube ${tube.tube}</text>`;
    tube.slots.forEach((slot) => {
      const y = pad + (rows - 1 - slot.slot[1]) * H + H / 2;  // slot 0 is the lowest
      const k = key(slot.slot);
      const sel = ui.selected[ws.prefix] === k ? " selected" : "";
      const last = slot.last ? `; last ${slot.last.kind} ${slot.last.verdict || slot.last.status}` : "";
      s += `<circle class="slot s-${esc(slot.state)}${slot.current ? " current" : ""}${sel}" data-slot="${k}" data-state="${esc(slot.state)}" cx="${x}" cy="${y}" r="13">` +
        `<title>slot ${k}: ${esc(slot.state)}${esc(last)}</title></circle>`;
    });
  });
  s += "</svg>";
  const legend = SLOT_STATES.map((st) => `<span><i class="s-${st}"></i>${st.replace("_", " ")}</span>`).join("");
  return `<div class="muted">panel <b>${esc(pv.panel_id)}</b> (${esc(pv.spec)})</div>${s}<div class="legend">${legend}</div>`;
}

function findSlot(ws, k) {
  for (const t of ws.panel_view?.tubes || []) for (const s of t.slots) if (key(s.slot) === k) return s;
  return null;
}

function detailHtml(ws) {
  const k = ui.selected[ws.prefix];
  const slot = k ? findSlot(ws, k) : null;
  if (!slot) return `<p class="empty">Click a slot to see its last outcome and pictures.</p>`;
  const t = slot.last;
  let h = `<div><b>slot ${k}</b>: <span data-testid="slot-state">${esc(slot.state)}</span>${slot.note ? ` — ${esc(slot.note)}` : ""}</div>`;
  if (t) {
    h += `<div>last task #${t.task_id}: ${esc(t.kind)} <b>${esc(t.verdict || t.status)}</b> (${esc(t.status)})` +
      `${t.reason ? ` — ${esc(t.reason)}` : ""}, ${clock(t.finished_at)}` +
      `${t.metrics?.cycle_s ? `, cycle ${t.metrics.cycle_s.toFixed(1)} s` : ""}</div>`;
    h += `<div class="evidence" data-task="${t.task_id}" data-testid="evidence">${t.evidence ? "loading pictures…" : "no pictures kept"}</div>`;
  }
  if (slot.state === "needs_attention" || slot.state === "unknown") {
    const dis = ui.loggedIn ? "" : " disabled";
    h += `<div>After mending it, the slot is now: ` +
      ["empty", "planted", "harvested"].map((st) => `<button data-clear="${st}"${dis}>${st}</button>`).join(" ") + `</div>`;
  }
  return h;
}

async function loadEvidence(card, ws) {
  const box = card.querySelector(".evidence");
  if (!box) return;
  const task = box.dataset.task;
  if (ui.evidenceShown[ws.prefix] === task && box.dataset.loaded) return;
  ui.evidenceShown[ws.prefix] = task;
  const { status, doc } = await api(`/api/evidence?ws=${encodeURIComponent(ws.prefix)}&task=${task}`);
  if (status !== 200) { box.textContent = `pictures unavailable: ${doc.error?.message}`; return; }
  box.dataset.loaded = "1";
  box.innerHTML = doc.images.map((im) => `<img alt="${esc(im.role)}" title="${esc(im.role)}: ${esc(im.file)}" src="data:${im.media_type};base64,${im.data_base64}">`).join("") ||
    "no pictures kept";
}

function historyHtml(ws) {
  if (!ws.history?.length) return `<p class="empty">No task yet.</p>`;
  const rows = ws.history.map((t) => {
    const cls = t.status === "succeeded" ? "ok" : t.status === "failed" || t.status === "unknown" ? "bad" : "";
    return `<tr><td>${clock(t.finished_at || t.started_at)}</td><td>${esc(t.panel_id)}</td><td>${key(t.slot)}</td><td>${esc(t.kind)}</td>` +
      `<td class="${cls}">${esc(t.verdict || t.status)}</td><td>${t.metrics?.cycle_s ? t.metrics.cycle_s.toFixed(1) + " s" : ""}</td>` +
      `<td>${t.metrics?.motion_s ? t.metrics.motion_s.toFixed(1) + " s" : ""}</td></tr>`;
  }).join("");
  return `<table data-testid="history"><tr><th>time</th><th>panel</th><th>slot</th><th>task</th><th>outcome</th><th>cycle</th><th>motion</th></tr>${rows}</table>`;
}

function demosHtml(ws) {
  if (!ws.demonstrations) return `<p class="empty">…</p>`;
  if (!ws.demonstrations.length) return `<p class="empty">None taught yet.</p>`;
  const dis = ui.loggedIn && ws.state === "idle" ? "" : " disabled";
  return `<table data-testid="demonstrations"><tr><th>#</th><th>task</th><th>taught</th><th></th></tr>` +
    ws.demonstrations.map((d) => `<tr><td>${d.demonstration_id}</td><td>${esc(d.kind)}</td><td>${day(d.created_at)}</td>` +
      `<td>${d.active ? "<b>active</b>" : `<button data-activate="${d.demonstration_id}"${dis}>activate</button>`}</td></tr>`).join("") + "</table>";
}

function headHtml(ws) {
  const p = ws.progress;
  const total = p?.total || 0, done = p?.done || 0;
  const bar = total ? `<span class="bar"><span style="width:${(100 * done / total).toFixed(0)}%"></span></span> ${done}/${total}${p.skipped ? ` (${p.skipped} skipped)` : ""}` : "";
  const job = ws.panel ? `${esc(ws.job)} of panel <b>${esc(ws.panel)}</b>${ws.slot ? `, slot ${key(ws.slot)}` : ""}` : "";
  const tp = ws.throughput;
  const today = tp ? `today ${tp.today_succeeded} done of ${tp.today_finished}, ${tp.last_hour_succeeded} in the last hour` : "";
  return `<h2>${esc(ws.prefix)}</h2><span class="badge ${esc(ws.health)}" data-testid="health">${esc(ws.health)}</span>` +
    `<span class="state" data-testid="state">${esc(ws.state || "?")}</span><span class="muted">for ${ago(ws.since)}</span>` +
    `<span>${job}</span><span data-testid="progress">${bar}</span><span class="muted" data-testid="throughput">${today}</span>` +
    (ws.last_error ? `<span class="muted">last error: ${esc(ws.last_error)}</span>` : "");
}

function card(ws) {
  const id = cssId(ws.prefix);
  let c = document.getElementById(id);
  if (!c) {
    c = document.createElement("section");
    c.id = id;
    c.className = "ws";
    c.dataset.prefix = ws.prefix;
    // The action buttons are made once and never re-rendered: a click must not land on
    // a button the next snapshot replaces.
    const buttons = ["pause", "resume", "abort"].map((a) => `<button data-action="${a}" disabled>${a}</button>`).join("");
    c.innerHTML = `<div class="top"><div class="ws-head"></div><span class="actions">${buttons}</span></div><div class="grid"><div class="panel"></div><div><div class="detail"></div>` +
      `<div class="cols"><div><h3>tasks</h3><div class="history"></div></div><div><h3>demonstrations</h3><div class="demos"></div>` +
      `<h3>events</h3><ul class="events"></ul></div></div></div></div>`;
    c.addEventListener("click", (e) => onClick(e, ws.prefix));
    document.getElementById("farm").appendChild(c);
  }
  return c;
}

function onClick(e, prefix) {
  const t = e.target.closest("[data-slot],[data-action],[data-activate],[data-clear]");
  if (!t) return;
  if (t.dataset.slot) { ui.selected[prefix] = t.dataset.slot; ui.evidenceShown[prefix] = null; render(ui.farm); return; }
  if (t.dataset.action) act(prefix, t.dataset.action);
  if (t.dataset.activate) act(prefix, "demonstration_activate", { demonstration_id: Number(t.dataset.activate) });
  if (t.dataset.clear) {
    const ws = ui.farm.workstations.find((w) => w.prefix === prefix);
    const [tube, slot] = ui.selected[prefix].split(",").map(Number);
    act(prefix, "slot_clear", { panel_id: ws.panel_view.panel_id, slot: [tube, slot], state: t.dataset.clear, note: "cleared from the dashboard" });
  }
}

// Only what changed is replaced: an element under the farmer's pointer stays put.
function setHtml(el, html) {
  if (el.dataset.html !== html) { el.dataset.html = html; el.innerHTML = html; }
}

function render(farm) {
  ui.farm = farm;
  const farmEl = document.getElementById("farm");
  if (farm.workstations.length) document.getElementById("no-workstation")?.remove();
  const alerts = [];
  for (const ws of farm.workstations) {
    const c = card(ws);
    c.classList.toggle("gone", ws.health === "GONE");
    c.querySelector(".ws-head").innerHTML = headHtml(ws);
    for (const b of c.querySelectorAll(".actions [data-action]")) b.disabled = !ui.loggedIn || ws.health === "GONE";
    setHtml(c.querySelector(".panel"), panelSvg(ws));
    const detail = c.querySelector(".detail");
    const before = detail.querySelector(".evidence");
    const html = detailHtml(ws);
    if (detail.dataset.html !== html) {  // keep loaded pictures while nothing changed
      detail.dataset.html = html;
      detail.innerHTML = html;
      if (before?.dataset.loaded && detail.querySelector(".evidence")?.dataset.task === before.dataset.task) {
        detail.querySelector(".evidence").replaceWith(before);
      } else {
        loadEvidence(c, ws);
      }
    }
    setHtml(c.querySelector(".history"), historyHtml(ws));
    setHtml(c.querySelector(".demos"), demosHtml(ws));
    setHtml(c.querySelector(".events"), ws.events.map((e) => `<li>${clock(e.time)} ${esc(e.text)}</li>`).join(""));
    if (ws.health === "GONE") alerts.push(`${ws.prefix}: lost (its daemon left the bus ${ws.age_s ? ago(Date.now() / 1000 - ws.age_s) + " ago" : ""})`);
    for (const a of ws.alerts) alerts.push(`${ws.prefix}: ${a}`);
    if (ws.estop_reason) alerts.push(`${ws.prefix}: e-stopped (${ws.estop_reason})`);
    if (ws.needs_attention) alerts.push(`${ws.prefix}: ${ws.needs_attention} slot(s) need attention`);
  }
  document.getElementById("alerts").innerHTML = alerts.map((a) => `<div class="alert" data-testid="alert">${esc(a)}</div>`).join("");
}

// --- the live feed -------------------------------------------------------------------------
function connect() {
  const feed = document.getElementById("feed");
  const source = new EventSource("/api/stream");
  source.onopen = () => { feed.textContent = "live"; feed.className = "feed live"; };
  source.onmessage = (e) => { render(JSON.parse(e.data)); feed.textContent = `live ${clock(Date.now() / 1000)}`; };
  source.onerror = () => { feed.textContent = "dashboard unreachable: retrying"; feed.className = "feed lost"; };
}
refreshSession();
connect();
