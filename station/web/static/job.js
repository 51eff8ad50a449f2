// The job page: state, why it needs review, images, orthographic views with the measured
// primitives, archetype and candidates, editable parameters, downloads, and the 3D preview of
// the GLB (three.js, vendored): the textured model where the texture stage made one, else the grey one.
import * as THREE from "three";
import { GLTFLoader } from "/static/vendor/three/GLTFLoader.js";
import { OrbitControls } from "/static/vendor/three/OrbitControls.js";

const root = document.getElementById("job");
const id = +root.dataset.id;
const $ = sel => document.getElementById(sel);
let current = null, catalog = null, viewerKey = null, formArchetype = null, paramsKey = null;

const FINAL = ["done", "needs_review", "failed", "rejected"];
const REVIEWABLE = ["done", "needs_review", "rejected"];
const MODELS = ["step", "glb", "obj", "stl"];
// the textured model's files (station.report.TEXTURE_OUTPUTS) and their links' labels
const TEXTURED = [["textured_glb", "textured GLB"], ["usdz", "USDZ"], ["textured_obj", "textured OBJ"],
  ["mtl", "MTL"], ["textured_png", "OBJ texture"], ["texture", "texture PNG"],
  ["cage_usd", "SubD cage USD"], ["cage_obj", "SubD cage OBJ"]];
const num = v => (typeof v === "number" && isFinite(v));
const fmt = v => num(v) ? String(+v.toFixed(3)) : esc(v ?? "");

// ---------------------------------------------------------------- views and their overlays
function figure(src, caption, overlays) {
  const f = document.createElement("figure");
  f.innerHTML = `<a class="frame" href="${src}" target="_blank"><img src="${src}" alt="${esc(caption)}"></a><figcaption>${esc(caption)}</figcaption>`;
  if (overlays && overlays.length) {
    const img = f.querySelector("img");
    const draw = () => {
      // the overlay is drawn in the view's own pixels: its viewBox is the image's pixel size and
      // it covers the <img> exactly (the frame is as large as the image)
      const ns = "http://www.w3.org/2000/svg", svg = document.createElementNS(ns, "svg");
      const w = img.naturalWidth, h = img.naturalHeight;
      svg.setAttribute("viewBox", `0 0 ${w} ${h}`); svg.setAttribute("preserveAspectRatio", "none");
      svg.classList.add("overlay");
      const fs = Math.max(10, Math.round(Math.max(w, h) / 28));
      svg.innerHTML = overlays.map(o => overlay(o, fs)).join("");
      f.querySelector(".frame").appendChild(svg);
    };
    if (img.complete && img.naturalWidth) draw(); else img.addEventListener("load", draw, { once: true });
  }
  return f;
}
function overlay(o, fs) {  // a measured primitive in view pixels: line, rect, circle, polyline
  const st = `stroke="#ff3d7f" stroke-width="2" vector-effect="non-scaling-stroke" fill="none"`;
  const label = o.label ? `<text x="${o.x ?? o.x0 ?? o.cx ?? 0}" y="${(o.y ?? o.y0 ?? o.cy ?? 0) - 4}" fill="#ff3d7f" font-size="${fs}">${esc(o.label)}</text>` : "";
  if (o.type === "line") return `<line data-label="${esc(o.label || "")}" x1="${o.x0}" y1="${o.y0}" x2="${o.x1}" y2="${o.y1}" ${st}/>` + label;
  if (o.type === "rect") return `<rect x="${o.x}" y="${o.y}" width="${o.w}" height="${o.h}" ${st}/>` + label;
  if (o.type === "circle") return `<circle cx="${o.cx}" cy="${o.cy}" r="${o.r}" ${st}/>` + label;
  if (o.type === "polyline") return `<polyline points="${o.points.map(p => p.join(",")).join(" ")}" ${st}/>` + label;
  return "";
}
const file = rel => `/api/v1/jobs/${id}/files/${rel}`;
const hasModel = rep => MODELS.some(k => (rep.outputs || {})[k]);

// ---------------------------------------------------------------- the page
function render(j) {
  current = j;
  const rep = j.report || {};
  const st = $("j-state"); st.textContent = j.state; st.className = "state " + j.state; st.dataset.state = j.state;
  $("j-error").textContent = j.error ? `${relPaths(j.error)}${j.failed_device ? ` (device: ${j.failed_device})` : ""}` : "";
  renderActions(j, rep);
  const t = Object.assign({}, (rep.timings_s || {}), j.timings_s || {});
  $("timings").innerHTML = "<tr>" + Object.keys(t).map(k => `<th>${esc(k)}</th>`).join("") + "</tr><tr>" +
    Object.values(t).map(v => `<td>${(+v).toFixed(2)} s</td>`).join("") + "</tr>";
  const outs = rep.outputs || {};
  $("downloads").innerHTML = MODELS.filter(k => outs[k])
    .map(k => `<a href="/api/v1/jobs/${id}/outputs/${k}">${k.toUpperCase()}</a>`)
    .concat(TEXTURED.filter(([k]) => outs[k]).map(([k, label]) => `<a href="/api/v1/jobs/${id}/outputs/${k}" data-kind="${k}">${label}</a>`))
    .concat(j.report ? [`<a href="/api/v1/jobs/${id}/outputs/report">report</a>`] : [])
    .concat([`<a href="/api/v1/jobs/${id}/outputs/zip">job zip</a>`]).join(" · ");
  renderReview(j, rep);
  renderArchetype(rep);
  renderParams(rep);
  const views = $("views"); views.innerHTML = "";
  const ov = rep.overlays || ((rep.stages || {}).measure || {}).results?.overlays || {};
  (j.files.views || []).forEach(v => { const n = v.replace(/^views\/color_|\.png$/g, ""); views.appendChild(figure(file(v), n, ov[n])); });
  if (!(j.files.views || []).length) views.innerHTML = `<p class="muted">no views yet</p>`;
  const dev = j.files.deviation || [];
  $("deviation-card").hidden = !dev.length;
  const dv = $("deviation"); dv.innerHTML = ""; dev.forEach(v => dv.appendChild(figure(file(v), v)));
  const imgs = $("images");
  if (imgs.childElementCount !== (j.files.images || []).length) {
    imgs.innerHTML = ""; (j.files.images || []).forEach(v => imgs.appendChild(figure(file(v), v.replace(/^capture\/images\//, ""))));
  }
  renderViewer(j, rep);
  root.dataset.rendered = String(j.updated_ts);
}

function renderActions(j, rep) {
  const final = FINAL.includes(j.state), model = hasModel(rep);
  const approve = $("approve"), reject = $("reject"), retry = $("retry"), rerun = $("rerun");
  approve.disabled = !(REVIEWABLE.includes(j.state) && model) || (j.state === "done" && j.review === "approved");
  approve.title = !REVIEWABLE.includes(j.state) ? "only a finished job can be approved" :
    !model ? (rep.catalogable === false ? "not catalogable: there is no model to approve" : "no model was built") : "";
  reject.disabled = !["done", "needs_review"].includes(j.state);
  reject.title = j.state === "rejected" ? "rejected already" : (reject.disabled ? "only a finished job can be rejected" : "");
  retry.disabled = j.state !== "failed";
  retry.title = retry.disabled ? "only a failed job can be retried" : "";
  rerun.disabled = !final;
  rerun.title = final ? "" : "wait until the job has finished or failed";
  const sel = $("rerun-stage");
  [...sel.options].forEach(o => {
    const no = o.value === "capture" && j.source !== "rig";   // an uploaded capture cannot be taken again
    o.disabled = no; o.hidden = no;
    if (no && sel.value === o.value) sel.value = [...sel.options].find(x => !x.disabled)?.value || "";
  });
  const remodel = root.dataset.remodel === "1";
  $("remodel").disabled = !remodel || !final;
  $("remodel").title = !remodel ? "no model stage" : (final ? "" : "wait until the job has finished or failed");
  const ovr = rep.overrides || null;
  const clear = $("clear-override");
  clear.hidden = !(ovr && (ovr.archetype || Object.keys(ovr.parameters || {}).length));
  clear.disabled = !remodel || !final;
}

function renderReview(j, rep) {
  const notes = (rep.review_notes || []).slice();
  if (j.state === "needs_review" && !notes.length && num(j.confidence))
    notes.push({ stage: "classify", text: `the classifier's lowest confidence, ${j.confidence.toFixed(2)}, is under the station's threshold for review` });
  if (j.review === "rejected") notes.unshift({ stage: "operator", text: "rejected by the operator" + (j.review_note ? `: ${j.review_note}` : "") });
  const card = $("review-card");
  const title = j.state === "failed" ? "Why this job failed" : j.state === "rejected" ? "Why this job was rejected" :
    j.state === "needs_review" ? "Why this job needs review" : "Notes";
  $("review-title").textContent = title;
  $("reasons").innerHTML = notes.map(n => `<li><span class="stage-tag">${esc(n.stage)}</span> ${esc(relPaths(n.text))}</li>`).join("");
  const said = new Set(notes.map(n => `${n.stage}: ${n.text}`));
  const others = (rep.warnings || []).filter(w => !said.has(w));
  const det = $("other-notes");
  det.hidden = !others.length;
  det.querySelector("summary").textContent = `${notes.length ? "other notes" : "notes"} (${others.length})`;
  det.querySelector("ul").innerHTML = others.map(w => `<li>${esc(relPaths(w))}</li>`).join("");
  card.hidden = !notes.length && !others.length;
}

function archName(code) { const a = (catalog || []).find(x => x.code === code); return a ? a.name : ""; }

function renderArchetype(rep) {
  const conf = rep.confidence || {};
  const name = rep.archetype ? (rep.choice?.name || archName(rep.archetype)) : "";
  $("archetype").textContent = rep.catalogable === false ? "not catalogable" :
    (rep.archetype ? `${rep.archetype}${name ? " · " + name : ""}${Object.keys(conf).length ? "  (" + Object.entries(conf).map(([k, v]) => `${k} ${(+v).toFixed(2)}`).join(", ") + ")" : ""}` : "-");
  $("choice").textContent = rep.choice ? `chosen: ${rep.choice.reason}` : "";
  $("candidates").querySelector("tbody").innerHTML = (rep.candidates || []).map(c => {
    const code = c.archetype ?? c.code ?? null;
    const nm = c.name ?? (code ? archName(code) : "not catalogable");
    const p = c.p ?? c.score;
    const fit = num(c.rms_mm) ? `${c.rms_mm.toFixed(3)} mm` : (c.skipped ? "not measured" : (c.error ? "unmeasurable" : ""));
    return `<tr class="${c.chosen ? "chosen" : ""}" data-code="${esc(code ?? "")}" title="${esc(c.skipped || c.error || "")}">` +
      `<td>${esc(code ?? "-")}</td><td>${esc(nm)}</td><td>${num(p) ? p.toFixed(2) : ""}</td><td>${fit}</td>` +
      `<td>${num(c.choice_p) ? c.choice_p.toFixed(2) : ""}</td><td>${c.chosen ? "✓ chosen" : ""}</td></tr>`;
  }).join("");
}

function schemaOf(code) { const a = (catalog || []).find(x => x.code === code); return a ? a.params.slice() : []; }

function renderParams(rep) {
  // the values the model was built from, each with where it came from; a value outside its
  // catalog range is shown and flagged, never refused here (the server decides)
  const body = document.querySelector("#params tbody");
  const code = formArchetype || rep.archetype;
  const own = code === rep.archetype;
  const params = own ? (rep.parameters || {}) : {};
  const src = own ? (rep.parameter_sources || {}) : {}, measured = rep.measured_parameters || {};
  const key = JSON.stringify([code, params, src, measured, rep.model_from || null, !!catalog]);
  if (key === paramsKey) return;   // the operator may be editing: only new values redraw the form
  paramsKey = key;
  const schema = schemaOf(code);
  Object.keys(params).filter(n => !schema.some(p => p.name === n)).forEach(n => schema.push({ name: n, unit: "mm" }));
  $("ov-archetype").placeholder = rep.archetype || "code";
  body.innerHTML = schema.map(p => {
    const v = params[p.name], ranged = num(p.min) && num(p.max);
    const out = ranged && num(v) && (v < p.min || v > p.max);
    const notes = [];
    if (out) notes.push(`outside ${fmt(p.min)}–${fmt(p.max)} ${esc(p.unit || "")}`.trim());
    if (src[p.name] === "operator") notes.push(`set by the operator${num(measured[p.name]) ? `; measured ${fmt(measured[p.name])}` : ""}`);
    if (src[p.name] === "adjusted") notes.push(`brought into range for the model${num(measured[p.name]) ? `; measured ${fmt(measured[p.name])}` : ""}`);
    const cls = [out ? "out-of-range" : "", src[p.name] ? "src-" + src[p.name] : ""].join(" ").trim();
    return `<tr data-param="${esc(p.name)}" class="${cls}"><td>${esc(p.name)}</td>` +
      `<td><input type="text" inputmode="decimal" name="${esc(p.name)}" value="${num(v) ? fmt(v) : ""}" data-orig="${num(v) ? fmt(v) : ""}"` +
      `${!own && num(p.default) ? ` placeholder="${fmt(p.default)}"` : ""} class="${cls}" aria-invalid="${out}"></td>` +
      `<td>${esc(p.unit || "")}</td><td>${ranged ? `${fmt(p.min)} – ${fmt(p.max)}` : ""}</td>` +
      `<td class="note">${notes.join("; ")}</td></tr>`;
  }).join("");
  $("params-note").textContent = own && rep.model_from === "profile"
    ? "the model is revolved from the measured profile; saving parameters builds it from the archetype instead" :
    (!own && code ? `parameters of ${code}: leave a value empty to have it measured` : "");
}

async function refresh() { render(await api("GET", `/jobs/${id}`)); }
async function act(method, path, body) {
  $("params-msg").textContent = "";
  try { render(Object.assign(current, await api(method, path, body))); await refresh(); return true; }
  catch (e) { toast(e.message); return e; }
}
$("approve").addEventListener("click", () => act("POST", `/jobs/${id}/review`, { decision: "approve" }));
$("reject").addEventListener("click", () => act("POST", `/jobs/${id}/review`, { decision: "reject" }));
$("retry").addEventListener("click", () => act("POST", `/jobs/${id}/retry`));
$("rerun").addEventListener("click", () => act("POST", `/jobs/${id}/rerun`, { stage: $("rerun-stage").value }));
$("clear-override").addEventListener("click", () => act("DELETE", `/jobs/${id}/override`));
$("ov-archetype").addEventListener("input", () => {
  const a = $("ov-archetype").value.trim();
  const next = (catalog || []).some(x => x.code === a) ? a : null;
  if (next !== formArchetype) { formArchetype = next; renderParams((current || {}).report || {}); }
});
$("params-form").addEventListener("submit", async ev => {
  ev.preventDefault();
  // the values the operator changed (or, for another archetype, filled in): the others stay measured
  const parameters = {};
  for (const i of document.querySelectorAll("#params input")) {
    const s = i.value.trim();
    if (s === "" || s === i.dataset.orig) continue;
    parameters[i.name] = s.match(/^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$/) ? +s : s;   // the server refuses what is not a number
  }
  const a = $("ov-archetype").value.trim();
  const r = await act("POST", `/jobs/${id}/override`, { archetype: a || null, parameters });
  if (r === true) { $("ov-archetype").value = ""; formArchetype = null; }
  else $("params-msg").textContent = r.message;
});

// ---------------------------------------------------------------- 3D preview
const canvas = $("viewer-canvas");
let renderer = null, scene, camera, controls, loadToken = 0;
function initViewer() {
  try { renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true }); }
  catch (e) { $("viewer-msg").textContent = "3D preview needs WebGL: " + e.message; return false; }
  scene = new THREE.Scene(); scene.background = new THREE.Color(0x20242c);
  camera = new THREE.PerspectiveCamera(40, 1, 0.001, 100);
  controls = new OrbitControls(camera, canvas);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444455, 2.2));
  const d = new THREE.DirectionalLight(0xffffff, 2.0); d.position.set(1, 2, 1.5); scene.add(d);
  scene.add(new THREE.GridHelper(0.4, 8, 0x556070, 0x3a4250));   // 50 mm squares
  const loop = () => {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) { renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); }
    controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop);
  };
  loop(); return true;
}
function clearModel() {
  loadToken++;
  if (scene) scene.children.filter(c => c.userData.model).forEach(c => scene.remove(c));
  canvas.dataset.loaded = ""; canvas.dataset.version = ""; canvas.dataset.kind = "";
  $("viewer-dims").hidden = true; $("viewer-dims").textContent = "";
}
function renderViewer(j, rep) {
  const outs = FINAL.includes(j.state) ? (rep.outputs || {}) : {};   // a job running again builds a new one
  const kind = outs.textured_glb ? "textured_glb" : outs.glb ? "glb" : null;   // the textured model, else the grey one
  const glb = kind ? outs[kind] : null;
  const msg = $("viewer-msg");
  if (!glb) {
    if (viewerKey !== null) { clearModel(); viewerKey = null; }
    msg.textContent = !FINAL.includes(j.state) ? "building the model..." :
      rep.catalogable === false ? "no model: the product is not catalogable" :
      j.state === "failed" ? `no model: the job failed${j.failed_stage ? ` at ${j.failed_stage}` : ""}` : "no model was built";
    return;
  }
  // a new model after a re-model has the same path: the version makes it a new URL
  const version = j.finished_at || rep.written_at || String(j.updated_ts);
  const key = `${glb}@${version}`;
  if (key === viewerKey) return;
  viewerKey = key;
  loadGlb(`/api/v1/jobs/${id}/outputs/${kind}?v=${encodeURIComponent(version)}`, version, kind);
}
function loadGlb(url, version, kind) {
  if (!renderer && !initViewer()) return;
  const token = ++loadToken;
  const msg = $("viewer-msg"); msg.textContent = "loading model...";
  new GLTFLoader().load(url, gltf => {
    if (token !== loadToken) return;
    scene.children.filter(c => c.userData.model).forEach(c => scene.remove(c));
    const m = gltf.scene; m.userData.model = true;
    m.traverse(o => {
      if (!o.isMesh) return;
      if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
      if (!o.material || !o.material.map) o.material = new THREE.MeshStandardMaterial({ color: 0xc9d3e0, metalness: 0.05, roughness: 0.55 });
    });
    scene.add(m);
    const box = new THREE.Box3().setFromObject(m), ext = box.getSize(new THREE.Vector3()), size = ext.length(), c = box.getCenter(new THREE.Vector3());
    controls.target.copy(c); camera.position.copy(c).add(new THREE.Vector3(0.9, 0.7, 1.3).multiplyScalar(size));
    camera.near = size / 100; camera.far = size * 100; camera.updateProjectionMatrix();
    // glTF: metres, Y up; the product's width is X, its depth Z, its height Y
    const mm = v => (v * 1000).toFixed(1);
    const dims = $("viewer-dims");
    dims.textContent = `${mm(ext.x)} × ${mm(ext.z)} × ${mm(ext.y)} mm (width × depth × height) · grid 50 mm`;
    dims.dataset.mm = [ext.x, ext.z, ext.y].map(v => (v * 1000).toFixed(3)).join(",");
    dims.hidden = false;
    msg.textContent = ""; canvas.dataset.loaded = "1"; canvas.dataset.version = version; canvas.dataset.kind = kind;
  }, undefined, err => { if (token === loadToken) msg.textContent = "could not load the model: " + err; });
}

api("GET", "/catalog").then(c => { catalog = c.archetypes; if (current) { renderArchetype(current.report || {}); renderParams(current.report || {}); } }).catch(() => {});
refresh();
const es = new EventSource(`/api/v1/events`);
es.addEventListener("job", ev => { const j = JSON.parse(ev.data); if (j.id === id) refresh(); });
es.addEventListener("station", ev => showEstop(JSON.parse(ev.data).estop));
