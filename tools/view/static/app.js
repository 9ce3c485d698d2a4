// tca view: polls /api/state about once a second and draws central's state.
// Vanilla JS and SVG, no libraries. Every value from central is escaped before use.
"use strict";

const $ = (id) => document.getElementById(id);
const SVGNS = "http://www.w3.org/2000/svg";
const ROW = 26;                       // px, the same as --row in style.css
const POLL_MS = 1000;
const LOG_KEEP = 3000;
const FINAL = new Set(["achieved", "failed", "killed"]);
const CLASS_COLORS = {
  query: "#2f6fdf", inform: "#00a0b0", broadcast: "#00897b", goal: "#8e44ad", command: "#e67e22",
  monitor: "#7f8c8d", failure: "#c62828", decision: "#b8860b",
};
const IV_COLORS = { handling: "#2f6fdf", planning: "#8e44ad", achievement: "#2e9d5a" };

const S = {
  logAfter: 0, log: [], startedAt: null, html: {}, now: Date.now() / 1000,
  treeEls: new Map(), collapsed: loadCollapsed(), lastTrees: null, selectedNode: null, historyKey: null, historyVersion: null,
  goalNames: null, messages: [], classes: new Set(), facts: [], polling: false, historyPts: null,
};

// -- helpers ------------------------------------------------------------------------------------
function loadCollapsed() {                 // node id -> true (collapsed) / false (expanded), chosen by the person
  try { return new Map(JSON.parse(sessionStorage.getItem("tca-view-collapsed") || "[]")); } catch (e) { return new Map(); }
}
function saveCollapsed() {
  try { sessionStorage.setItem("tca-view-collapsed", JSON.stringify([...S.collapsed].slice(-2000))); } catch (e) { /* private mode */ }
}
function esc(v) {
  return String(v ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}
function setHtml(el, html) {               // replace only when it changed: keeps focus and clicks
  if (typeof el === "string") el = $(el);
  if (S.html[el.id || el.dataset.key] !== html) {
    el.innerHTML = html;
    S.html[el.id || el.dataset.key] = html;
  }
}
function clock(t) {
  if (t == null) return "–";
  const d = new Date(t * 1000);
  return d.toLocaleTimeString([], { hour12: false }) + "." + String(d.getMilliseconds()).padStart(3, "0");
}
function short(v, n = 80) {
  const s = typeof v === "string" ? v : JSON.stringify(v);
  return s.length > n ? s.slice(0, n - 1) + "…" : s;
}
function fmtNum(x) {
  if (x == null || !isFinite(x)) return String(x);
  const a = Math.abs(x);
  if (a !== 0 && (a >= 1e6 || a < 1e-3)) return x.toExponential(2);
  return String(Math.round(x * 1000) / 1000);
}
function niceStep(range, n) {
  const raw = range / Math.max(1, n);
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}
async function api(path, body) {
  const opt = body === undefined ? {} :
    { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, opt);
  let doc;
  try { doc = await r.json(); } catch (e) { doc = { ok: false, message: r.status + " " + r.statusText }; }
  return { ok: r.ok, status: r.status, doc };
}
function result(id, cls, html) {
  const el = $(id);
  el.className = "result" + (cls ? " " + cls : "");
  el.innerHTML = html;
}
function errorHtml(doc) {
  let h = `<p><b>${esc(doc.kind === "inconsistent" ? "Rejected" : "Refused")}</b>: ${esc(doc.message || "failed")}</p>`;
  if (doc.explanation && doc.explanation.length) {
    h = doc.explanation.map((l, i) => `<p class="${i ? "" : "headline"}">${i ? "" : "<b>"}${esc(l)}${i ? "" : "</b>"}</p>`).join("") +
      `<p class="muted mono">${esc(doc.message)}</p>`;
  }
  return h;
}

// -- the poll -----------------------------------------------------------------------------------
async function tick() {
  const params = new URLSearchParams({
    log_after: S.logAfter, pattern: $("facts-pattern").value.trim() || "**",
    timepoints: $("facts-timepoints").checked ? "1" : "0",
  });
  try {
    const { doc } = await api("/api/state?" + params);
    render(doc);
  } catch (e) {
    setStatus("bad", "viewer server unreachable");
  }
}
async function loop() {
  if (S.polling) return;
  S.polling = true;
  try { await tick(); } finally { S.polling = false; }
}
function refreshSoon() { setTimeout(loop, 50); }

function setStatus(cls, text) {
  const el = $("status");
  el.className = "status " + cls;
  el.textContent = text;
}

function render(doc) {
  S.now = doc.now || Date.now() / 1000;
  const errs = doc.errors || {};
  if (!doc.ok) {
    setStatus("bad", "central unreachable");
    $("central-info").textContent = errs.central || "central does not answer";
    return;
  }
  const c = doc.central || {};
  const st = (doc.snapshot || {}).stats || {};
  setStatus("ok", "live");
  $("central-info").textContent =
    `central ${c.listen || doc.address} · pid ${c.pid ?? "?"} · up since ${clock(c.started_at)} · ` +
    `${st.received ?? 0} received, ${st.forwarded ?? 0} forwarded, ${st.errors ?? 0} errors · log ${c.db || "?"}`;
  if (S.startedAt !== null && c.started_at !== S.startedAt) { S.log = []; S.logAfter = 0; }  // central restarted
  S.startedAt = c.started_at;
  if (doc.snapshot) { renderModules(doc.snapshot); renderGoalChoices(doc.snapshot.messages || []); }
  if (doc.questions) renderQuestions(doc.questions);
  if (doc.trees) renderTrees(doc.trees);
  if (doc.constraints) renderConstraints(doc.constraints);
  if (doc.facts) renderFacts(doc.facts);
  if (doc.log) addLog(doc.log);
  renderLog();
  const partErr = Object.entries(errs).map(([k, v]) => `${k}: ${v}`).join("; ");
  if (partErr) setStatus("wait", "partly: " + partErr);
  if (S.selectedNode !== null) showExplain(S.selectedNode, false);
  document.body.dataset.ready = "1";
}

// -- modules ------------------------------------------------------------------------------------
function renderModules(snap) {
  const mods = snap.modules || [];
  if (!mods.length) { setHtml("modules", `<p class="muted">no modules connected</p>`); return; }
  const html = mods.map((m) => {
    const res = (m.resources || []).map((r) => {
      const pct = r.capacity ? Math.min(100, 100 * r.in_use / r.capacity) : 0;
      return `<div class="res" data-resource="${esc(r.name)}"><span>resource <b>${esc(r.name)}</b></span>` +
        `<span>${r.in_use}/${r.capacity} in use${r.queued ? ` · <span class="pill q">${r.queued} queued</span>` : ""}</span>` +
        `<span class="bar" title="${r.handled} handled"><span style="width:${pct}%"></span></span>` +
        `${r.reserved_by ? `<span class="muted">reserved by ${esc(r.reserved_by)}</span>` : ""}</div>`;
    }).join("");
    const handles = (m.handles || []).map((h) => `<span class="pill">${esc(h)}</span>`).join("") || `<span class="muted">handles nothing</span>`;
    return `<div class="module" data-module="${esc(m.name)}"><div class="head"><span class="name">${esc(m.name)}</span>` +
      `<span class="muted">${esc(m.lang)} · pid ${esc(m.pid)} · ${m.in_flight} in flight · since ${clock(m.connected_at)}</span></div>` +
      `<div class="handles">${handles}</div>${res}</div>`;
  }).join("");
  setHtml("modules", html);
}

function renderGoalChoices(messages) {
  S.messages = messages;
  const goals = messages.filter((m) => (m.class === "goal" || m.class === "command") && (m.handlers || []).length);
  goals.sort((a, b) => (a.class === b.class ? a.name.localeCompare(b.name) : a.class === "goal" ? -1 : 1));
  const key = goals.map((m) => m.class + ":" + m.name).join(",");
  if (key === S.goalNames) return;
  S.goalNames = key;
  const sel = $("goal-name");
  const cur = sel.value;
  sel.innerHTML = goals.length ? goals.map((m) => `<option value="${esc(m.name)}">${esc(m.name)}${m.class === "command" ? " (command)" : ""}</option>`).join("")
    : `<option value="">no goal handlers</option>`;
  if (goals.some((m) => m.name === cur)) sel.value = cur;
  showGoalFormat();
}
function showGoalFormat() {
  const m = S.messages.find((x) => x.name === $("goal-name").value);
  $("goal-format").textContent = m ? (m.format ? "format " + m.format : "no data") : "";
}

// -- questions ----------------------------------------------------------------------------------
function renderQuestions(qs) {
  const open = qs.filter((q) => q.state === "open");
  const recent = qs.filter((q) => q.state !== "open" && (S.now - (q.asked_at || 0)) < 600).slice(-5);
  $("questions-card").hidden = !open.length && !recent.length;
  const html = open.map((q) => {
    const ctl = (q.choices && q.choices.length)
      ? q.choices.map((c) => `<button type="button" data-qid="${esc(q.id)}" data-choice="${esc(c)}">${esc(c)}</button>`).join("")
      : `<input class="answer-text" data-qid="${esc(q.id)}" size="30" placeholder="your answer">` +
        `<button type="button" data-qid="${esc(q.id)}" data-answer="1">Answer</button>`;
    return `<div class="question open" data-qid="${esc(q.id)}"><span class="who">${esc(q.from)} asks (${esc(q.id)}, ${clock(q.asked_at)}):</span>` +
      `<span class="text">${esc(q.question)}</span>${ctl}</div>`;
  }).join("") + recent.map((q) =>
    `<div class="question answered" data-qid="${esc(q.id)}"><span class="who">${esc(q.from)} asked:</span><span>${esc(q.question)}</span>` +
    `<span>→ ${q.state === "answered" ? `“${esc(q.answer)}” by ${esc(q.by)}` : esc(q.state)}</span></div>`).join("");
  setHtml("questions", html);
}
async function sendAnswer(qid, text) {
  const { ok, doc } = await api("/api/answer", { id: qid, text });
  const card = $("questions");
  if (!ok) {
    const div = document.createElement("div");
    div.className = "result bad";
    div.innerHTML = errorHtml(doc);
    card.prepend(div);
    S.html.questions = null;
    setTimeout(() => div.remove(), 6000);
  }
  refreshSoon();
}

// -- task trees ---------------------------------------------------------------------------------
// A node with children can be collapsed: ended trees (achieved, failed, killed roots) start
// collapsed, live ones expanded; what the person chose is kept in S.collapsed across polls.
function isCollapsed(node, isRoot) {
  const key = String(node.id);
  if (S.collapsed.has(key)) return S.collapsed.get(key);
  return isRoot && FINAL.has(node.state);
}
function countNodes(node) {
  let k = 0;
  for (const c of node.children || []) k += 1 + countNodes(c);
  return k;
}
function flatten(node, depth, out) {
  const kids = node.children || [];
  const folded = kids.length > 0 && isCollapsed(node, depth === 0);
  out.push({ n: node, depth, kids: kids.length, folded, hidden: folded ? countNodes(node) : 0 });
  if (!folded) for (const c of kids) flatten(c, depth + 1, out);
  return out;
}
function toggleHtml(n, kids, folded, hidden) {
  if (!kids) return `<span class="toggle-gap"></span>`;
  const what = folded ? `expand ${n.label} (${hidden} nodes hidden)` : `collapse ${n.label}`;
  return `<button type="button" class="toggle" data-toggle="${esc(n.id)}" aria-expanded="${folded ? "false" : "true"}" ` +
    `aria-label="${esc(what)}" title="${esc(what)}">${folded ? "▸" : "▾"}</button>`;
}
function toggleNode(id) {
  const root = (S.lastTrees || []).find((t) => String(t.id) === id);
  const node = root || findNode(S.lastTrees || [], id);
  if (!node) return;
  S.collapsed.set(id, !isCollapsed(node, Boolean(root)));
  saveCollapsed();
  if (S.lastTrees) renderTrees(S.lastTrees);
  const b = document.querySelector(`button[data-toggle="${CSS.escape(id)}"]`);
  if (b) b.focus();                          // keyboard users stay on the toggle they pressed
}
function findNode(nodes, id) {
  for (const n of nodes) {
    if (String(n.id) === id) return n;
    const f = findNode(n.children || [], id);
    if (f) return f;
  }
  return null;
}
function setAllTrees(folded) {
  for (const t of S.lastTrees || []) {
    for (const { n, kids } of flattenAll(t, [])) if (kids) S.collapsed.set(String(n.id), folded);
  }
  saveCollapsed();
  if (S.lastTrees) renderTrees(S.lastTrees);
}
function flattenAll(node, out) {
  out.push({ n: node, kids: (node.children || []).length });
  for (const c of node.children || []) flattenAll(c, out);
  return out;
}
function treeSpan(rows) {
  let t0 = Infinity, t1 = -Infinity, open = false;
  for (const { n } of rows) {
    t0 = Math.min(t0, n.created);
    t1 = Math.max(t1, n.created);
    for (const iv of Object.values(n.intervals || {})) {
      if (iv[0] != null) { t0 = Math.min(t0, iv[0]); t1 = Math.max(t1, iv[0]); }
      if (iv[1] != null) t1 = Math.max(t1, iv[1]);
    }
    if (!FINAL.has(n.state)) open = true;   // only live nodes run on until now
  }
  const known = t1;                     // the last time point the tree has
  if (open) t1 = Math.max(t1, S.now);
  if (!(t1 > t0)) t1 = t0 + 0.001;
  return [t0, t1, Math.max(known, t0)];
}
function nodeRow({ n, depth, kids, folded, hidden }) {
  const st = n.state;
  const live = !FINAL.has(st);
  const why = n.failure ? `<span class="why fail" title="${esc(n.failure.reason)}">${esc(n.failure.reason)}</span>`
    : n.waiting_on ? `<span class="why" title="${esc(n.waiting_on)}">${esc(n.waiting_on)}</span>` : "";
  const btns = live ? (st === "suspended"
    ? `<button type="button" class="small ghost" data-op="resume" data-node="${n.id}">resume</button>`
    : `<button type="button" class="small ghost" data-op="suspend" data-node="${n.id}">suspend</button>`) +
    ` <button type="button" class="small danger" data-op="kill" data-node="${n.id}">kill</button>` : "";
  return `<tr data-node="${n.id}" data-label="${esc(n.label)}" data-state="${esc(st)}"${kids ? ` data-collapsed="${folded ? "1" : "0"}"` : ""}>` +
    `<td><span class="indent" style="width:${depth * 16}px"></span>${depth ? "└ " : ""}${toggleHtml(n, kids, folded, hidden)}<span class="node-label" data-node="${n.id}">${esc(n.label)}</span> <span class="muted">${esc(n.name)}</span>` +
    `${folded ? ` <span class="muted folded">+${hidden} nodes</span>` : ""}</td>` +
    `<td><span class="state ${esc(st)}">${esc(st)}</span></td>` +
    `<td class="muted">${esc(n.class)} → ${esc(n.module || "?")}</td><td>${btns}</td><td>${why}</td></tr>`;
}
function renderTrees(trees) {
  S.lastTrees = trees;
  const showEnded = $("trees-ended").checked;
  const shown = trees.filter((t) => showEnded || !FINAL.has(t.state));
  const box = $("trees");
  if (!shown.length) {
    S.treeEls.clear();
    setHtml(box, `<p class="muted">${trees.length ? "no live task trees" : "no task trees yet"}: add a goal above</p>`);
    return;
  }
  if (box.querySelector("p.muted")) { box.innerHTML = ""; S.html.trees = null; }
  const keep = new Set();
  let prev = null;
  for (const t of shown) {
    keep.add(t.id);
    let el = S.treeEls.get(t.id);
    if (!el) {
      const div = document.createElement("div");
      div.className = "tree";
      div.dataset.root = t.id;
      const tab = document.createElement("div");
      tab.dataset.key = "tree-tab-" + t.id;
      const tl = document.createElement("div");
      tl.className = "tl";
      div.append(tab, tl);
      el = { div, tab, tl };
      delete S.html[tab.dataset.key];
      S.treeEls.set(t.id, el);
    }
    if (prev ? prev.nextSibling !== el.div : box.firstChild !== el.div) {
      if (prev) prev.after(el.div); else box.prepend(el.div);
    }
    prev = el.div;
    const rows = flatten(t, 0, []);
    setHtml(el.tab, `<table class="nodes"><tr><th>node</th><th>state</th><th>handled by</th><th>control (subtree)</th><th>why</th></tr>` +
      rows.map(nodeRow).join("") + `</table>`);
    drawTimeline(el.tl, rows);
  }
  for (const [id, el] of S.treeEls) {
    if (!keep.has(id)) { el.div.remove(); S.treeEls.delete(id); }
  }
}
function svg(tag, attrs, text) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function drawTimeline(box, rows) {
  const W = Math.max(240, box.clientWidth || 400), H = ROW * (rows.length + 1);
  const [t0, t1, known] = treeSpan(rows);
  const pad = 8, x = (t) => pad + (W - 2 * pad) * (t - t0) / (t1 - t0);
  const s = svg("svg", { width: W, height: H, viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": "node intervals" });
  const step = niceStep(t1 - t0, Math.max(2, Math.floor(W / 90)));
  for (let v = 0; v <= (t1 - t0) + 1e-9; v += step) {
    const px = x(t0 + v);
    s.append(svg("line", { x1: px, x2: px, y1: ROW - 6, y2: H, class: "grid" }));
    s.append(svg("text", { x: px + 2, y: ROW - 9 }, `${fmtNum(v)} s`));
  }
  s.append(svg("line", { x1: 0, x2: W, y1: ROW - 0.5, y2: ROW - 0.5, class: "axis" }));
  rows.forEach(({ n }, i) => {
    const y = ROW * (i + 1);
    s.append(svg("line", { x1: 0, x2: W, y1: y + ROW - 0.5, y2: y + ROW - 0.5, class: "grid" }));
    ["handling", "planning", "achievement"].forEach((iv, k) => {
      const [a, b] = (n.intervals || {})[iv] || [null, null];
      if (a == null) return;
      const end = b != null ? b : FINAL.has(n.state) ? known : S.now;   // a killed node's interval never closed
      const xa = x(a), w = Math.max(2, x(Math.max(end, a)) - xa);
      const r = svg("rect", { x: xa, y: y + 4 + k * 6.5, width: w, height: 5, rx: 1, fill: IV_COLORS[iv],
        "fill-opacity": b == null ? 0.45 : 0.95, "data-iv": iv });
      const until = b != null ? fmtNum(b - t0) + " s" : FINAL.has(n.state) ? `never ended (${n.state})` : "now (open)";
      r.append(svg("title", {}, `${n.label} ${iv}: ${fmtNum(a - t0)} s → ${until}`));
      s.append(r);
    });
  });
  box.replaceChildren(s);
}

async function nodeOp(op, node) {
  const { ok, doc } = await api("/api/node", { op, node });
  if (!ok) result("goal-result", "bad", errorHtml(doc));
  else result("goal-result", "ok", `<p>${esc(op)} ${esc(doc.label)} (${esc(doc.name)}): now ${esc(doc.state)}</p>`);
  refreshSoon();
}
async function showExplain(node, scroll) {
  const { ok, doc } = await api("/api/explain?node=" + encodeURIComponent(node));
  const box = $("explain");
  box.hidden = false;
  if (!ok) { setHtml(box, `<p class="muted">${esc(doc.message)}</p>`); return; }
  const n = doc.node || {};
  const hist = (doc.history || []).map((h) => `<tr><td class="mono">+${fmtNum(h.time - n.created)} s</td><td>${esc(h.what)}</td></tr>`).join("");
  setHtml(box, `<h3>Why is ${esc(n.label)} (${esc(n.class)} ${esc(n.name)}) ${esc(n.state)}?` +
    ` <button type="button" class="small ghost" id="explain-close">close</button></h3>` +
    `<ol>${(doc.explanation || []).map((l) => `<li>${esc(l)}</li>`).join("")}</ol>` +
    (hist ? `<table>${hist}</table>` : ""));
  if (scroll) box.scrollIntoView({ block: "nearest" });
}

// -- blackboard ---------------------------------------------------------------------------------
function renderConstraints(cs) {
  const showTask = $("constraints-task").checked;
  const task = cs.filter((c) => c.owner === "central");       // the task layer's ordering of intervals
  const shown = showTask ? cs : cs.filter((c) => c.owner !== "central");
  $("constraints-task-count").textContent = task.length ? `(${task.length})` : "";
  if (!shown.length) { setHtml("constraints", `<p class="muted">no constraints${task.length && !showTask ? " but the task layer's" : ""}</p>`); return; }
  setHtml("constraints", `<table><tr><th>id</th><th>expression</th><th>kind</th><th>weight</th><th>owner</th><th></th></tr>` +
    shown.map((c) => `<tr data-cid="${esc(c.id)}" class="${c.owner === "central" ? "muted" : ""}"><td class="mono">${esc(c.id)}</td><td class="mono">${esc(c.expr)}</td>` +
      `<td>${esc(c.kind)}</td><td>${c.hard ? "hard" : "soft " + esc(c.weight)}</td><td>${esc(c.owner)}</td>` +
      `<td>${c.owner === "central" ? "" : `<button type="button" class="small danger" data-retract="${esc(c.id)}">retract</button>`}</td></tr>`).join("") + `</table>`);
}
function renderFacts(doc) {
  S.facts = doc.facts || [];
  $("facts-info").textContent = `${doc.total} fact(s) match ${doc.pattern}` +
    (doc.hidden_timepoints ? ` · ${doc.hidden_timepoints} time point(s) hidden` : "") +
    (doc.total > S.facts.length ? ` · showing ${S.facts.length}` : "");
  const nums = [];
  const rows = S.facts.map((f) => {
    const numeric = typeof f.value === "number" || typeof f.value === "boolean";
    if (typeof f.value === "number") nums.push(f.key);
    const v = numeric ? `<span class="num" data-key="${esc(f.key)}" title="plot its history">${esc(JSON.stringify(f.value))}</span>`
      : esc(short(f.value, 120));
    return `<tr data-key="${esc(f.key)}"><td class="mono">${esc(f.key)}</td><td class="val mono" title="${esc(short(f.value, 2000))}">${v}</td>` +
      `<td>v${esc(f.version)}</td><td>${esc(f.writer)}</td><td class="muted">${clock(f.ts)}</td></tr>`;
  }).join("");
  setHtml("facts", rows ? `<table><tr><th>key</th><th>value</th><th>version</th><th>writer</th><th>time</th></tr>${rows}</table>`
    : `<p class="muted">no facts match</p>`);
  setHtml("numeric-keys", nums.map((k) => `<option value="${esc(k)}"></option>`).join(""));
  if (!S.historyKey && nums.length && !$("history-key").value) {     // show something at once
    $("history-key").value = nums[0];
    loadHistory(nums[0]);
  } else if (S.historyKey) {
    const f = S.facts.find((x) => x.key === S.historyKey);
    if (f && f.version !== S.historyVersion) loadHistory(S.historyKey);
    else if (S.historyPts && S.historyPts.key === S.historyKey && S.historyPts.pts.length) {
      drawHistory(S.historyKey, S.historyPts.pts, S.historyPts.total);   // the last value holds until now
    }
  }
}
async function loadHistory(key) {
  S.historyKey = key;
  const { ok, doc } = await api("/api/history?key=" + encodeURIComponent(key));
  if (!ok) { S.historyVersion = null; setHtml("history", `<p class="muted">${esc(doc.message)}</p>`); return; }
  const pts = doc.filter((f) => !f.deleted && (typeof f.value === "number" || typeof f.value === "boolean"))
    .map((f) => [f.ts, Number(f.value)]);
  S.historyVersion = doc.length ? doc[doc.length - 1].version : null;
  S.historyPts = { key, pts, total: doc.length };
  drawHistory(key, pts, doc.length);
}
function drawHistory(key, pts, total) {
  const box = $("history");
  S.html.history = null;
  if (!pts.length) { box.innerHTML = `<p class="muted">${esc(key)}: no numeric values in its ${total} version(s)</p>`; return; }
  const W = Math.max(320, box.clientWidth || 500), H = 230, L = 52, R = 12, T = 22, B = 28;
  let t0 = pts[0][0], t1 = Math.max(pts[pts.length - 1][0], S.now);
  if (!(t1 > t0)) t1 = t0 + 1;
  let lo = Math.min(...pts.map((p) => p[1])), hi = Math.max(...pts.map((p) => p[1]));
  if (hi === lo) { lo -= 1; hi += 1; }
  const m = (hi - lo) * 0.08; lo -= m; hi += m;
  const x = (t) => L + (W - L - R) * (t - t0) / (t1 - t0), y = (v) => T + (H - T - B) * (hi - v) / (hi - lo);
  const s = svg("svg", { width: W, height: H, viewBox: `0 0 ${W} ${H}`, id: "history-plot", role: "img", "aria-label": "history of " + key });
  const ys = niceStep(hi - lo, 4);
  for (let v = Math.ceil(lo / ys) * ys; v <= hi; v += ys) {
    s.append(svg("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), class: "grid" }));
    s.append(svg("text", { x: L - 4, y: y(v) + 3, "text-anchor": "end" }, fmtNum(v)));
  }
  const xs = niceStep(t1 - t0, Math.max(2, Math.floor((W - L) / 90)));
  for (let v = 0; v <= t1 - t0 + 1e-9; v += xs) {
    s.append(svg("line", { x1: x(t0 + v), x2: x(t0 + v), y1: T, y2: H - B, class: "grid" }));
    s.append(svg("text", { x: x(t0 + v), y: H - B + 14, "text-anchor": "middle" }, `+${fmtNum(v)} s`));
  }
  s.append(svg("line", { x1: L, x2: L, y1: T, y2: H - B, class: "axis" }));
  s.append(svg("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" }));
  let d = `M${x(pts[0][0])},${y(pts[0][1])}`;
  for (let i = 1; i < pts.length; i++) d += ` H${x(pts[i][0])} V${y(pts[i][1])}`;   // a fact holds until the next write
  d += ` H${x(t1)}`;
  s.append(svg("path", { d, fill: "none", stroke: "#2f6fdf", "stroke-width": 1.6 }));
  for (const [t, v] of pts) {
    const c = svg("circle", { cx: x(t), cy: y(v), r: 2.8, fill: "#2f6fdf" });
    c.append(svg("title", {}, `${clock(t)}: ${v}`));
    s.append(c);
  }
  s.append(svg("text", { x: L, y: 12, "font-weight": 600 }, `${key} since ${clock(t0)} (${pts.length} value(s))`));
  box.replaceChildren(s);
}

function solvedValues(values) {
  const keys = Object.keys(values).filter((k) => !/^(start|end)\(/.test(k)).sort();
  const tp = Object.keys(values).length - keys.length;
  if (!keys.length && !tp) return "";
  return `<p class="muted mono">solution: ${esc(keys.map((k) => `${k} = ${fmtNum(values[k])}`).join(", ") || "–")}` +
    `${tp ? ` (and ${tp} time point(s))` : ""}</p>`;
}

// -- message log --------------------------------------------------------------------------------
function addLog(doc) {
  if (!doc.available) { $("log-info").textContent = doc.why || "log unavailable"; return; }
  for (const r of doc.records || []) {
    S.log.push(r);
    S.logAfter = Math.max(S.logAfter, r.seq);
    if (!S.classes.has(r.class)) {
      S.classes.add(r.class);
      const o = document.createElement("option");
      o.value = o.textContent = r.class;
      $("log-class").append(o);
    }
  }
  if (S.log.length > LOG_KEEP) S.log.splice(0, S.log.length - LOG_KEEP);
  setHtml("log-legend", [...S.classes].sort().map((c) => `<span><span class="cls" style="background:${CLASS_COLORS[c] || "#999"}"></span>${esc(c)}</span>`).join("") +
    `<span><span class="cls" style="background:#fff;border:2px solid #c62828"></span>error outcome</span>`);
}
function logFiltered() {
  const cls = $("log-class").value, mod = $("log-module").value.trim(), name = $("log-name").value.trim();
  const outc = $("log-outcome").value, win = Number($("log-window").value);
  return S.log.filter((r) => (!cls || r.class === cls) && (!mod || r.sender === mod || r.handler === mod) &&
    (!name || r.name.includes(name)) && (!outc || (outc === "ok" ? r.outcome === "ok" : r.outcome !== "ok")) &&
    (!win || r.ts >= S.now - win));
}
function renderLog() {
  const recs = logFiltered();
  $("log-info").textContent = `${recs.length} of ${S.log.length} loaded record(s)`;
  drawLogTimeline(recs);
  const last = recs.slice(-150).reverse();
  setHtml("log", last.length ? `<table><tr><th>time</th><th>class</th><th>message</th><th>sender → handler</th><th>outcome</th>` +
    `<th>latency</th><th>bytes</th><th>node</th><th>error</th></tr>` + last.map((r) =>
      `<tr class="${r.outcome === "ok" ? "" : "err"}" data-seq="${r.seq}"><td class="mono">${clock(r.ts)}</td>` +
      `<td><span class="cls" style="background:${CLASS_COLORS[r.class] || "#999"}"></span>${esc(r.class)}</td>` +
      `<td class="mono">${esc(r.name)}</td><td>${esc(r.sender)} → ${esc(r.handler || "–")}</td><td>${esc(r.outcome)}</td>` +
      `<td>${r.latency_ms == null ? "–" : fmtNum(r.latency_ms) + " ms"}</td><td>${esc(r.size)}</td><td>${r.parent || ""}</td>` +
      `<td class="muted">${esc(r.error && r.outcome !== "ok" ? short(r.error, 100) : "")}</td></tr>`).join("") + `</table>`
    : `<p class="muted">no messages match</p>`);
}
function drawLogTimeline(recs) {
  const box = $("log-timeline");
  if (!recs.length) { box.replaceChildren(); return; }
  const lanes = [...new Set(recs.map((r) => r.handler || r.sender))].sort();
  const W = Math.max(400, box.clientWidth || 800), LH = 18, L = 120, T = 18, H = T + LH * lanes.length + 4;
  const win = Number($("log-window").value);
  let t0 = win ? S.now - win : recs[0].ts, t1 = Math.max(S.now, recs[recs.length - 1].ts);
  if (!(t1 > t0)) t1 = t0 + 1;
  const x = (t) => L + (W - L - 8) * (t - t0) / (t1 - t0);
  const s = svg("svg", { width: W, height: H, viewBox: `0 0 ${W} ${H}`, id: "log-plot", role: "img", "aria-label": "message timeline" });
  const step = niceStep(t1 - t0, Math.max(2, Math.floor((W - L) / 110)));
  for (let v = Math.ceil(t0 / step) * step; v <= t1; v += step) {
    s.append(svg("line", { x1: x(v), x2: x(v), y1: T - 4, y2: H, class: "grid" }));
    s.append(svg("text", { x: x(v) + 2, y: T - 6 }, clock(v).slice(0, step < 1 ? 12 : 8)));
  }
  lanes.forEach((ln, i) => {
    s.append(svg("text", { x: L - 6, y: T + LH * i + 12, "text-anchor": "end" }, short(ln, 20)));
    s.append(svg("line", { x1: L, x2: W, y1: T + LH * (i + 1), y2: T + LH * (i + 1), class: "grid" }));
  });
  const laneOf = new Map(lanes.map((l, i) => [l, i]));
  for (const r of recs) {
    const i = laneOf.get(r.handler || r.sender);
    const w = Math.max(3, (x(r.ts + (r.latency_ms || 0) / 1000) - x(r.ts)));
    const bad = r.outcome !== "ok";
    const e = svg("rect", { x: x(r.ts), y: T + LH * i + 4, width: w, height: LH - 8, rx: 2,
      fill: CLASS_COLORS[r.class] || "#999", "fill-opacity": 0.85,
      stroke: bad ? "#c62828" : "none", "stroke-width": bad ? 2 : 0 });
    e.append(svg("title", {}, `${clock(r.ts)} ${r.class} ${r.name}: ${r.sender} → ${r.handler || "–"}, ${r.outcome}` +
      (r.latency_ms != null ? `, ${fmtNum(r.latency_ms)} ms` : "") + (bad && r.error ? ` (${r.error})` : "")));
    s.append(e);
  }
  box.replaceChildren(s);
}

// -- wiring -------------------------------------------------------------------------------------
function wire() {
  $("goal-name").addEventListener("change", showGoalFormat);
  $("goal-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const { ok, doc } = await api("/api/goal", { name: $("goal-name").value, data: $("goal-data").value, label: $("goal-label").value });
    if (ok) { result("goal-result", "ok", `<p>added ${esc(doc.class)} ${esc(doc.name)}: node ${esc(doc.node)}</p>`); $("goal-label").value = ""; }
    else result("goal-result", "bad", errorHtml(doc));
    refreshSoon();
  });
  $("trees").addEventListener("click", (ev) => {
    const tg = ev.target.closest("button[data-toggle]");
    if (tg) { toggleNode(tg.dataset.toggle); return; }
    const b = ev.target.closest("button[data-op]");
    if (b) { b.disabled = true; nodeOp(b.dataset.op, b.dataset.node); return; }
    const l = ev.target.closest(".node-label");
    if (l) { S.selectedNode = l.dataset.node; showExplain(S.selectedNode, true); }
  });
  $("explain").addEventListener("click", (ev) => {
    if (ev.target.id === "explain-close") { S.selectedNode = null; $("explain").hidden = true; }
  });
  $("trees-ended").addEventListener("change", refreshSoon);
  $("trees-collapse").addEventListener("click", () => setAllTrees(true));
  $("trees-expand").addEventListener("click", () => setAllTrees(false));
  $("constraints-task").addEventListener("change", () => { S.html.constraints = null; refreshSoon(); });
  $("constraint-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const expr = $("constraint-expr").value;
    const { ok, doc } = await api("/api/constrain", { expr, soft: $("constraint-soft").value, id: $("constraint-id").value });
    if (ok) { result("constraint-result", "ok", `<p>added constraint <b>${esc(doc.id)}</b>: <code>${esc(expr)}</code></p>`); $("constraint-id").value = ""; }
    else result("constraint-result", "bad", errorHtml(doc));
    refreshSoon();
  });
  $("constraints").addEventListener("click", async (ev) => {
    const b = ev.target.closest("button[data-retract]");
    if (!b) return;
    const { ok, doc } = await api("/api/retract", { id: b.dataset.retract });
    result("constraint-result", ok ? "ok" : "bad", ok ? `<p>retracted ${esc(b.dataset.retract)}</p>` : errorHtml(doc));
    refreshSoon();
  });
  $("solve").addEventListener("click", async () => {
    result("solve-result", "", "<p>solving…</p>");
    const { ok, doc } = await api("/api/solve");
    if (!ok) { result("solve-result", "bad", errorHtml(doc)); return; }
    const v = doc.violations || [];
    result("solve-result", v.length ? "bad" : "ok", `<p>status <b>${esc(doc.status)}</b>, objective ${fmtNum(doc.objective)}</p>` +
      (v.length ? `<table id="violations"><tr><th>soft constraint</th><th>expression</th><th>weight</th><th>violated by</th></tr>` +
        v.map((x) => `<tr><td class="mono">${esc(x.id)}</td><td class="mono">${esc(x.expr)}</td><td>${esc(x.weight)}</td><td>${fmtNum(x.amount)}</td></tr>`).join("") + `</table>`
        : `<p>no soft constraint is violated</p>`) +
      solvedValues(doc.values || {}));
  });
  $("facts-form").addEventListener("submit", (ev) => { ev.preventDefault(); refreshSoon(); });
  $("facts-timepoints").addEventListener("change", refreshSoon);
  $("facts").addEventListener("click", (ev) => {
    const n = ev.target.closest(".num");
    if (n) { $("history-key").value = n.dataset.key; loadHistory(n.dataset.key); }
  });
  $("set-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const { ok, doc } = await api("/api/set", { key: $("set-key").value, value: $("set-value").value });
    result("set-result", ok ? "ok" : "bad", ok ? `<p>${esc(doc.key)} = ${esc(JSON.stringify(doc.value))} (v${esc(doc.version)})</p>` : errorHtml(doc));
    refreshSoon();
  });
  $("history-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const k = $("history-key").value.trim();
    if (k) loadHistory(k);
  });
  for (const id of ["log-class", "log-outcome", "log-window"]) $(id).addEventListener("change", renderLog);
  for (const id of ["log-module", "log-name"]) $(id).addEventListener("input", renderLog);
  $("log-form").addEventListener("submit", (ev) => ev.preventDefault());
  $("questions").addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-qid]");
    if (!b) return;
    if (b.dataset.choice !== undefined) { sendAnswer(b.dataset.qid, b.dataset.choice); return; }
    const inp = [...document.querySelectorAll("input.answer-text")].find((i) => i.dataset.qid === b.dataset.qid);
    if (inp && inp.value.trim()) sendAnswer(b.dataset.qid, inp.value);
  });
  $("questions").addEventListener("keydown", (ev) => {
    if (ev.key === "Enter" && ev.target.matches("input.answer-text") && ev.target.value.trim()) sendAnswer(ev.target.dataset.qid, ev.target.value);
  });
}

wire();
loop();
setInterval(loop, POLL_MS);
