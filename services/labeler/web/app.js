// weaksight labeler page: a grid of proposals, filters, click and keyboard labelling, GP propagation.
"use strict";
const PAGE = 60;
const state = { classes: [], items: [], selected: new Set(), cursor: -1, offset: 0, total: 0, frames: false };
const $ = (id) => document.getElementById(id);

function status(text, error = false) {
  const s = $("status");
  s.textContent = text;
  s.className = error ? "error" : "";
}

// every POST carries the session token the server put in the page (it refuses cross-site requests without it)
const TOKEN = document.querySelector("meta[name='session-token']").content;

async function api(path, body) {
  const headers = { "Content-Type": "application/json", "X-Weaksight-Token": TOKEN };
  const opts = body === undefined ? {} : { method: "POST", headers, body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  const data = await r.json();
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

function query() {
  const p = new URLSearchParams({ video: $("video").value, filter: $("filter").value, label: $("label").value,
    order: $("order").value, offset: state.offset, limit: PAGE });
  return "/api/items?" + p.toString();
}

async function loadMeta() {
  const m = await api("/api/meta");
  state.classes = m.classes;
  state.frames = m.frames === "recording";  // full frames come from a recording given to the page
  $("tau").value = m.tau;
  const nav = $("classes");
  nav.innerHTML = "";
  m.classes.forEach((c, i) => {
    const b = document.createElement("button");
    b.type = "button";
    b.dataset.label = c;
    b.innerHTML = `<kbd>${(i + 1) % 10}</kbd>${c}`;
    b.addEventListener("click", () => labelSelected(c));
    nav.appendChild(b);
    const o = document.createElement("option");
    o.value = c; o.textContent = c;
    $("label").appendChild(o);
  });
  const clear = document.createElement("button");
  clear.type = "button"; clear.dataset.label = ""; clear.innerHTML = "<kbd>x</kbd>no label";
  clear.addEventListener("click", () => labelSelected(null));
  nav.appendChild(clear);
  const v = $("video");
  for (const name of m.videos) {
    const o = document.createElement("option");
    o.value = name; o.textContent = name || "(none)";
    v.appendChild(o);
  }
  $("counts").textContent = `${m.n_proposals} proposals; features: ${m.feature_model || "none yet"}; GP: ${m.last_gp_model || "none yet"}`;
}

function card(it, i) {
  const d = document.createElement("div");
  d.className = "card" + (state.selected.has(it.proposal_id) ? " selected" : "");
  d.dataset.pid = it.proposal_id;
  d.dataset.index = i;
  const src = it.label_source || "none";
  const lab = it.label ? `${it.label} <small>(${src}${it.label_confidence != null ? " " + it.label_confidence.toFixed(2) : ""})</small>` : "unlabelled";
  let gp = "";
  if (it.gp) {
    gp = `GP: ${it.gp.top} ${it.gp.confidence.toFixed(2)}` + (it.gp.reason !== "assigned" ? ` (${it.gp.reason})` : "") +
      ` H=${it.gp.entropy.toFixed(2)}`;
  }
  d.innerHTML = `<div class="thumbs"><img alt="rgb" src="/api/thumb/${it.id}/rgb.png"><img alt="depth" src="/api/thumb/${it.id}/depth.png"></div>
    <div class="lab ${src}">${lab}</div><div class="gp">${gp}</div><div class="pid" title="${it.proposal_id}">${it.proposal_id}</div>`;
  if (state.frames) {
    const b = document.createElement("button");
    b.type = "button"; b.className = "ctx"; b.textContent = "in frame"; b.title = "the proposal in its frame (or double-click the picture)";
    b.addEventListener("click", (ev) => { ev.stopPropagation(); showFrame(it); });
    d.appendChild(b);
    d.querySelector(".thumbs").addEventListener("dblclick", (ev) => { ev.stopPropagation(); showFrame(it); });
  }
  d.addEventListener("click", (ev) => select(i, ev.ctrlKey || ev.metaKey || ev.shiftKey));
  return d;
}

function showFrame(it) {
  const dlg = $("ctx"), img = $("ctximg");
  $("ctxcap").textContent = `${it.proposal_id} (loading...)`;
  img.onload = () => { $("ctxcap").textContent = `${it.proposal_id}: the mask in its frame; click or Esc to close`; };
  img.onerror = async () => {
    const r = await fetch(img.src).then((x) => x.json()).catch(() => ({ error: "could not load the frame" }));
    $("ctxcap").textContent = r.error || "could not load the frame";
  };
  img.src = `/api/frame/${it.id}.png`;
  if (!dlg.open) dlg.showModal();
}

function render() {
  const g = $("grid");
  g.innerHTML = "";
  state.items.forEach((it, i) => g.appendChild(card(it, i)));
  $("more").hidden = state.items.length >= state.total;
  g.dataset.count = state.items.length;
}

let reloadSeq = 0;  // filters change faster than a loaded server answers: only the newest answer is shown

async function reload(keepOffset = false) {
  if (!keepOffset) state.offset = 0;
  const n = Math.max(PAGE, state.items.length);
  const p = new URLSearchParams({ video: $("video").value, filter: $("filter").value, label: $("label").value,
    order: $("order").value, offset: 0, limit: keepOffset ? n : PAGE });
  const mine = ++reloadSeq;
  const r = await api("/api/items?" + p.toString());
  if (mine !== reloadSeq) return;
  state.items = r.items; state.total = r.total;
  const present = new Set(state.items.map((x) => x.proposal_id));
  for (const pid of [...state.selected]) if (!present.has(pid)) state.selected.delete(pid);
  render();
}

async function more() {
  state.offset = state.items.length;
  const r = await api(query());
  state.items = state.items.concat(r.items); state.total = r.total;
  render();
}

function select(i, add) {
  if (i < 0 || i >= state.items.length) return;
  const pid = state.items[i].proposal_id;
  if (add) { state.selected.has(pid) ? state.selected.delete(pid) : state.selected.add(pid); }
  else { state.selected = new Set([pid]); }
  state.cursor = i;
  showSelection();
}

function showSelection() {
  for (const el of document.querySelectorAll(".card")) el.classList.toggle("selected", state.selected.has(el.dataset.pid));
}

async function labelSelected(label) {
  const ids = [...state.selected];
  if (!ids.length) { status("select a proposal first", true); return; }
  try {
    const r = await api("/api/label", { ids, label, user: "web" });
    status(label ? `labelled ${r.n} as ${label}` : `removed the label of ${r.n}`);
    await reload(true);
    if ($("filter").value === "all" && state.cursor + 1 < state.items.length && ids.length === 1) select(state.cursor + 1, false);
  } catch (e) { status(e.message, true); }
}

async function undo() {
  try {
    const r = await api("/api/undo", { source: "manual" });  // a person's own last label, not a propagation
    status(`undid ${r.source} labels of ${r.proposal_ids.length}`);
    await reload(true);
  } catch (e) { status(e.message, true); }
}

async function propagate() {
  status("propagating (fitting the GPs)...");
  try {
    const r = await api("/api/propagate", { tau: $("tau").value });
    status(`GP assigned ${r.n_assigned} of ${r.n_proposals} (tau ${r.tau})`);
    await loadMetaCounts();
    await reload(true);
  } catch (e) { status(e.message, true); }
}

async function loadMetaCounts() {
  const m = await api("/api/meta");
  $("counts").textContent = `${m.n_proposals} proposals; features: ${m.feature_model || "none yet"}; GP: ${m.last_gp_model || "none yet"}`;
}

$("ctx").addEventListener("click", () => $("ctx").close());

document.addEventListener("keydown", (ev) => {
  if (ev.target.tagName === "INPUT" || ev.target.tagName === "SELECT") return;
  if ($("ctx").open) return;  // Esc closes the frame dialog; no labelling behind it
  if (/^[0-9]$/.test(ev.key)) {
    const k = ev.key === "0" ? 9 : Number(ev.key) - 1;
    if (k < state.classes.length) { labelSelected(state.classes[k]); ev.preventDefault(); }
  } else if (ev.key === "x" || ev.key === "Backspace" || ev.key === "Delete") { labelSelected(null); ev.preventDefault(); }
  else if (ev.key === "u") { undo(); ev.preventDefault(); }
  else if (ev.key === "a") { state.selected = new Set(state.items.map((x) => x.proposal_id)); showSelection(); ev.preventDefault(); }
  else if (ev.key === "ArrowRight") { select(state.cursor + 1, false); ev.preventDefault(); }
  else if (ev.key === "ArrowLeft") { select(state.cursor - 1, false); ev.preventDefault(); }
});

for (const id of ["video", "filter", "label", "order"]) $(id).addEventListener("change", () => reload().catch((e) => status(e.message, true)));
$("propagate").addEventListener("click", propagate);
$("undo").addEventListener("click", undo);
$("more").addEventListener("click", () => more().catch((e) => status(e.message, true)));

loadMeta().then(() => reload()).then(() => { document.body.dataset.ready = "1"; }).catch((e) => status(e.message, true));
