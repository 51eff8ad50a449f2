// Shared helpers of the dashboard pages: API calls, messages, the e-stop and device panels.
"use strict";
async function api(method, path, body, isForm) {
  const opts = { method, headers: {} , credentials: "same-origin" };
  if (body !== undefined) {
    if (isForm) opts.body = body; else { opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
  }
  const r = await fetch("/api/v1" + path, opts);
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) { const msg = (data && data.detail) || r.statusText; throw new Error(`${r.status}: ${msg}`); }
  return data;
}
function toast(msg) {
  const t = document.getElementById("toast"); t.textContent = msg; t.style.display = "block";
  clearTimeout(toast._t); toast._t = setTimeout(() => { t.style.display = "none"; }, 5000);
}
// A path into a job folder (<data dir>/jobs/<6 digits>/...) relative to it, as the server writes reasons.
const JOB_PATH = /(?<![\w.~\/])\/(?:[^\s'"()\[\]{}<>,;:\/]+\/)*?jobs\/\d{6}(?=[\/\s'"()\[\]{}<>,;:]|\.(?:\s|$)|$)((?:\/[^\s'"()\[\]{}<>,;:]*)?)/g;
function relPaths(s) {
  return String(s ?? "").replace(JOB_PATH, (m, rest) => {
    rest = rest.replace(/^\/+|\/+$/g, "").replace(/^\.[^\/]+\.tmp-[^\/]*(\/|$)/, "");   // a stage's run folder in it
    const t = rest.replace(/\.+$/, "");
    return (t || "the job folder") + rest.slice(t.length);
  });
}
function esc(s) { return String(s ?? "").replace(/[&<>"']/g, c => ({"&":"&amp;","<":"&lt;",">":"&gt;",'"':"&quot;","'":"&#39;"}[c])); }
function showEstop(estop) {
  const s = document.getElementById("estop-state"), clear = document.getElementById("estop-clear");
  if (estop) { s.textContent = "E-STOP ENGAGED"; s.className = "tag estop"; clear.hidden = false; }
  else { s.textContent = ""; s.className = "tag"; s.hidden = true; clear.hidden = true; return; }
  s.hidden = false;
}
document.getElementById("estop").addEventListener("click", async () => {
  try { const r = await api("POST", "/rig/estop", { reason: "dashboard" }); showEstop(r.estop); toast("e-stop engaged: lights off, captures refused"); }
  catch (e) { toast(e.message); }
});
document.getElementById("estop-clear").addEventListener("click", async () => {
  try { await api("DELETE", "/rig/estop"); showEstop(null); toast("e-stop cleared"); } catch (e) { toast(e.message); }
});
api("GET", "/health").then(h => showEstop(h.estop)).catch(() => {});
