// The queue page: capture by SKU (Enter captures), live job states over server-sent events.
"use strict";
const rows = new Map();
const tbody = document.querySelector("#jobs tbody");
function fmtTime(j) { const t = j.timings_s || {}; const s = Object.values(t).reduce((a, b) => a + (+b || 0), 0); return s ? s.toFixed(1) + " s" : ""; }
function renderJob(j) {
  let tr = rows.get(j.id);
  if (!tr) {
    tr = document.createElement("tr"); tr.dataset.id = j.id;
    tr.addEventListener("click", () => { location.href = "/jobs/" + j.id; });
    const first = tbody.firstChild, newer = [...rows.keys()].filter(k => k > j.id);
    if (!newer.length) tbody.insertBefore(tr, first); else tbody.appendChild(tr);
    rows.set(j.id, tr);
  }
  tr.innerHTML = `<td><a href="/jobs/${j.id}">${j.id}</a></td><td>${esc(j.sku)}</td><td>${esc(j.name)}</td>` +
    `<td><span class="state ${esc(j.state)}" data-state="${esc(j.state)}">${esc(j.state)}</span></td><td>${esc(j.stage || j.next_stage || "")}</td>` +
    `<td>${esc(j.archetype || "")}</td><td>${fmtTime(j)}</td><td class="error">${esc(j.error || "")}</td>`;
}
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
