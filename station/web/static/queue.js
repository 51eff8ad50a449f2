// The queue page: capture by SKU (Enter captures), live job states over server-sent events.
"use strict";
const rows = new Map();
const tbody = document.querySelector("#jobs tbody");
const STAGES = (document.getElementById("jobs").dataset.stages || "").split(",").filter(Boolean);
const ACTIVE = ["capturing", "reconstructing", "classifying", "measuring", "modeling"];
const running = j => j.state === "queued" || ACTIVE.includes(j.state);
function duration(s) {
  if (!(s >= 0)) return "";
  if (s < 60) return `${s.toFixed(1)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(Math.floor(s % 60)).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor(s % 3600 / 60)).padStart(2, "0")} min`;
}
function fmtTime(j) {  // a running job: elapsed since it was created; a finished one: created to finished
  const c = Date.parse(j.created_at || "");
  const end = running(j) ? Date.now() : Date.parse(j.finished_at || "");
  return isNaN(c) || isNaN(end) ? "" : duration(Math.max(0, (end - c) / 1000));
}
function stageOf(j) {  // what the job runs, waits for, or failed at
  if (j.state === "queued") return { text: j.next_stage || "", title: j.next_stage ? `waiting for ${j.next_stage}` : "" };
  if (ACTIVE.includes(j.state)) return { text: j.stage || j.next_stage || "", title: "running" };
  if (j.state === "failed") return { text: j.failed_stage || j.stage || "", title: "failed here" };
  return { text: "", title: "" };
}
function progress(j) {  // stages done of all
  const n = STAGES.length;
  if (!n) return "";
  const done = j.next_stage && STAGES.includes(j.next_stage) ? STAGES.indexOf(j.next_stage) : (j.next_stage ? 0 : n);
  return `<progress max="${n}" value="${done}" class="${esc(j.state)}" title="${done} of ${n} stages done"></progress>` +
    ` <span class="muted small">${done}/${n}</span>`;
}
function renderJob(j) {
  let tr = rows.get(j.id);
  if (!tr) {
    tr = document.createElement("tr"); tr.dataset.id = j.id;
    tr.addEventListener("click", () => { location.href = "/jobs/" + j.id; });
    const first = tbody.firstChild, newer = [...rows.keys()].filter(k => k > j.id);
    if (!newer.length) tbody.insertBefore(tr, first); else tbody.appendChild(tr);
    rows.set(j.id, tr);
  }
  tr.job = j;
  const stage = stageOf(j), reason = relPaths(j.error || "");
  tr.innerHTML = `<td><a href="/jobs/${j.id}">${j.id}</a></td>` +
    `<td class="sku"><span class="trunc" title="${esc(j.sku)}">${esc(j.sku)}</span></td>` +
    `<td class="name"><span class="trunc" title="${esc(j.name)}">${esc(j.name)}</span></td>` +
    `<td><span class="state ${esc(j.state)}" data-state="${esc(j.state)}">${esc(j.state)}</span></td>` +
    `<td class="stage" title="${esc(stage.title)}">${esc(stage.text)}</td><td class="progress">${progress(j)}</td>` +
    `<td>${esc(j.archetype || "")}</td><td class="time">${fmtTime(j)}</td>` +
    `<td class="error reason" title="${esc(reason)}">${esc(reason)}</td>`;
}
setInterval(() => rows.forEach(tr => { if (tr.job && running(tr.job)) tr.querySelector(".time").textContent = fmtTime(tr.job); }), 1000);
function renderCounts(c) {
  document.getElementById("counts").textContent = Object.entries(c || {}).filter(([, n]) => n).map(([k, n]) => `${k} ${n}`).join(" · ");
}
async function loadJobs() {
  const list = await api("GET", "/jobs?limit=200");
  list.jobs.slice().reverse().forEach(renderJob); renderCounts(list.counts);
}
async function loadDevices() {
  try {
    const d = await api("GET", "/devices");
    const ul = document.getElementById("devices");
    const item = x => `<li title="${esc(x.error || JSON.stringify(x.state))}" data-device="${esc(x.name)}" data-ok="${x.ok ? 1 : 0}">` +
      `<span class="dot ${x.ok ? "ok" : ""}"></span>${esc(x.name.replace(/^camera /, ""))}${x.error ? ` <span class="error">${esc(x.error)}</span>` : ""}</li>`;
    const other = d.devices.filter(x => x.kind !== "camera"), cams = d.devices.filter(x => x.kind === "camera");
    const bad = cams.filter(x => !x.ok).length;
    ul.innerHTML = d.devices.length ? other.map(item).join("") +
      `<li class="muted">cameras: ${cams.length - bad} of ${cams.length} ok</li><li><ul class="cams">${cams.map(item).join("")}</ul></li>`
      : `<li class="muted">no report yet</li>`;
  } catch (e) {}
}
async function loadWorklist() {
  const w = await api("GET", "/skus/worklist");
  document.getElementById("worklist").innerHTML = w.worklist.map(x => `<li><a href="#" data-sku="${esc(x.sku)}" data-name="${esc(x.name)}">${esc(x.sku)}</a> ${esc(x.name)}</li>`).join("");
}
document.getElementById("worklist").addEventListener("click", ev => {
  const a = ev.target.closest("a[data-sku]"); if (!a) return; ev.preventDefault();
  document.getElementById("sku").value = a.dataset.sku; document.getElementById("name").value = a.dataset.name;
  document.getElementById("sku").focus();
});
document.getElementById("capture-form").addEventListener("submit", async ev => {
  ev.preventDefault();
  const sku = document.getElementById("sku"), name = document.getElementById("name"), msg = document.getElementById("capture-msg");
  try {
    const j = await api("POST", "/captures", { sku: sku.value.trim(), name: name.value.trim() });
    renderJob(j); msg.textContent = `job ${j.id} queued for ${j.sku}`; sku.value = ""; name.value = ""; loadWorklist();
  } catch (e) { msg.textContent = e.message; toast(e.message); }
  sku.focus();
});
document.getElementById("csv-form").addEventListener("submit", async ev => {
  ev.preventDefault(); const f = document.getElementById("csv").files[0]; if (!f) return;
  const fd = new FormData(); fd.append("file", f);
  try { const r = await api("POST", "/skus/import", fd, true); toast(`${r.imported} SKUs imported`); loadWorklist(); } catch (e) { toast(e.message); }
});
document.getElementById("upload-form").addEventListener("submit", async ev => {
  ev.preventDefault(); const f = document.getElementById("archive").files[0]; if (!f) return;
  const fd = new FormData(); fd.append("file", f); fd.append("sku", document.getElementById("upload-sku").value.trim());
  try { const j = await api("POST", "/uploads", fd, true); renderJob(j); toast(`job ${j.id} uploaded`); } catch (e) { toast(e.message); }
});
let lastTs = 0;
function listen() {
  const es = new EventSource("/api/v1/events" + (lastTs ? `?since=${lastTs}` : ""));
  es.addEventListener("job", ev => { const j = JSON.parse(ev.data); lastTs = Math.max(lastTs, j.updated_ts); renderJob(j); if (j.state === "capturing" || j.stage === "capture") loadDevices(); });
  es.addEventListener("station", ev => { const s = JSON.parse(ev.data); showEstop(s.estop); renderCounts(s.counts); });
}
loadJobs().then(() => { lastTs = Date.now() / 1000 - 1; listen(); });
loadDevices(); loadWorklist(); setInterval(loadDevices, 5000);
