// The job page: state, images, orthographic views with the measured primitives, archetype,
// editable parameters, downloads, and the 3D preview of the GLB (three.js, vendored).
import * as THREE from "three";
import { GLTFLoader } from "/static/vendor/three/GLTFLoader.js";
import { OrbitControls } from "/static/vendor/three/OrbitControls.js";

const root = document.getElementById("job");
const id = +root.dataset.id;
let current = null, catalog = null, viewerLoaded = null;

function figure(src, caption, overlays) {
  const f = document.createElement("figure");
  f.innerHTML = `<a href="${src}" target="_blank"><img src="${src}" alt="${esc(caption)}" loading="lazy"></a><figcaption>${esc(caption)}</figcaption>`;
  if (overlays && overlays.length) {
    const img = f.querySelector("img");
    img.addEventListener("load", () => {
      const ns = "http://www.w3.org/2000/svg", svg = document.createElementNS(ns, "svg");
      svg.setAttribute("viewBox", `0 0 ${img.naturalWidth} ${img.naturalHeight}`);
      svg.innerHTML = overlays.map(o => overlay(o)).join(""); f.appendChild(svg);
    });
  }
  return f;
}
function overlay(o) {  // a measured primitive in view pixels: line, rect, circle, polyline
  const st = `stroke="#ff3d7f" stroke-width="2" fill="none"`;
  const label = o.label ? `<text x="${o.x ?? o.x0 ?? o.cx ?? 0}" y="${(o.y ?? o.y0 ?? o.cy ?? 0) - 4}" fill="#ff3d7f" font-size="14">${esc(o.label)}</text>` : "";
  if (o.type === "line") return `<line x1="${o.x0}" y1="${o.y0}" x2="${o.x1}" y2="${o.y1}" ${st}/>` + label;
  if (o.type === "rect") return `<rect x="${o.x}" y="${o.y}" width="${o.w}" height="${o.h}" ${st}/>` + label;
  if (o.type === "circle") return `<circle cx="${o.cx}" cy="${o.cy}" r="${o.r}" ${st}/>` + label;
  if (o.type === "polyline") return `<polyline points="${o.points.map(p => p.join(",")).join(" ")}" ${st}/>` + label;
  return "";
}
const file = rel => `/api/v1/jobs/${id}/files/${rel}`;

function render(j) {
  current = j;
  const st = document.getElementById("j-state"); st.textContent = j.state; st.className = "state " + j.state; st.dataset.state = j.state;
  document.getElementById("j-error").textContent = j.error ? `${j.error}${j.failed_device ? ` (device: ${j.failed_device})` : ""}` : "";
  const rep = j.report || {};
  const finished = j.state === "done" || j.state === "needs_review";
  document.getElementById("approve").disabled = !finished || j.review === "approved";
  document.getElementById("reject").disabled = !finished || j.review === "rejected";
  document.getElementById("retry").disabled = j.state !== "failed";
  document.getElementById("rerun").disabled = !(finished || j.state === "failed");
  const t = Object.assign({}, (rep.timings_s || {}), j.timings_s || {});
  document.getElementById("timings").innerHTML = "<tr>" + Object.keys(t).map(k => `<th>${esc(k)}</th>`).join("") + "</tr><tr>" +
    Object.values(t).map(v => `<td>${(+v).toFixed(2)} s</td>`).join("") + "</tr>";
  const outs = rep.outputs || {};
  document.getElementById("downloads").innerHTML = ["step", "glb", "obj", "stl"].filter(k => outs[k])
    .map(k => `<a href="/api/v1/jobs/${id}/outputs/${k}">${k.toUpperCase()}</a>`).concat(
      [`<a href="/api/v1/jobs/${id}/outputs/zip">job zip</a>`]).join(" · ");
  const conf = rep.confidence || {};
  document.getElementById("archetype").textContent = rep.catalogable === false ? "not catalogable" :
    (rep.archetype ? `${rep.archetype}${Object.keys(conf).length ? "  (" + Object.entries(conf).map(([k, v]) => `${k} ${(+v).toFixed(2)}`).join(", ") + ")" : ""}` : "-");
  document.getElementById("candidates").innerHTML = (rep.candidates || []).slice(0, 5)
    .map(c => `<tr><td>${esc(c.code ?? c.archetype ?? "not catalogable")}</td><td>${esc(c.name ?? "")}</td><td>${(+(c.score ?? c.p ?? c.confidence ?? 0)).toFixed(2)}</td></tr>`).join("");
  renderParams(rep);
  const views = document.getElementById("views"); views.innerHTML = "";
  const ov = rep.overlays || ((rep.stages || {}).measure || {}).results?.overlays || {};
  (j.files.views || []).forEach(v => { const n = v.replace(/^views\/color_|\.png$/g, ""); views.appendChild(figure(file(v), n, ov[n])); });
  if (!(j.files.views || []).length) views.innerHTML = `<p class="muted">no views yet</p>`;
  const dev = j.files.deviation || [];
  document.getElementById("deviation-card").hidden = !dev.length;
  const dv = document.getElementById("deviation"); dv.innerHTML = ""; dev.forEach(v => dv.appendChild(figure(file(v), v)));
  const imgs = document.getElementById("images");
  if (imgs.childElementCount !== (j.files.images || []).length) {
    imgs.innerHTML = ""; (j.files.images || []).forEach(v => imgs.appendChild(figure(file(v), v.replace(/^capture\/images\//, ""))));
  }
  if (outs.glb && viewerLoaded !== outs.glb) { viewerLoaded = outs.glb; loadGlb(`/api/v1/jobs/${id}/outputs/glb?ts=${j.updated_ts}`); }
  else if (!outs.glb) document.getElementById("viewer-msg").textContent = "no model yet";
}
function renderParams(rep) {
  const body = document.querySelector("#params tbody"), params = rep.parameters || {};
  const arch = (catalog || []).find(a => a.code === rep.archetype);
  const schema = (arch ? arch.params.slice() : []);
  Object.keys(params).filter(n => !schema.some(p => p.name === n)).forEach(n => schema.push({ name: n, unit: "mm" }));
  document.getElementById("ov-archetype").placeholder = rep.archetype || "code";
  body.innerHTML = schema.map(p => `<tr><td>${esc(p.name)}</td><td><input type="number" step="any" name="${esc(p.name)}" value="${params[p.name] ?? ""}"` +
    `${p.min !== undefined ? ` min="${p.min}" max="${p.max}"` : ""}></td><td>${esc(p.unit || "")}</td><td>${p.min !== undefined ? `${p.min} – ${p.max}` : ""}</td></tr>`).join("");
}
async function refresh() { render(await api("GET", `/jobs/${id}`)); }
async function act(method, path, body) { try { render(Object.assign(current, await api(method, path, body))); await refresh(); } catch (e) { toast(e.message); } }
document.getElementById("approve").onclick = () => act("POST", `/jobs/${id}/review`, { decision: "approve" });
document.getElementById("reject").onclick = () => act("POST", `/jobs/${id}/review`, { decision: "reject" });
document.getElementById("retry").onclick = () => act("POST", `/jobs/${id}/retry`);
document.getElementById("rerun").onclick = () => act("POST", `/jobs/${id}/rerun`, { stage: document.getElementById("rerun-stage").value });
document.getElementById("params-form").addEventListener("submit", ev => {
  ev.preventDefault();
  const parameters = {}; document.querySelectorAll("#params input").forEach(i => { if (i.value !== "") parameters[i.name] = +i.value; });
  const a = document.getElementById("ov-archetype").value.trim();
  act("POST", `/jobs/${id}/override`, { archetype: a || null, parameters });
});

// ---------------------------------------------------------------- 3D preview
const canvas = document.getElementById("viewer-canvas");
let renderer = null, scene, camera, controls;
function initViewer() {
  try { renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true }); }
  catch (e) { document.getElementById("viewer-msg").textContent = "3D preview needs WebGL: " + e.message; return false; }
  scene = new THREE.Scene(); scene.background = new THREE.Color(0x20242c);
  camera = new THREE.PerspectiveCamera(40, 1, 0.001, 100);
  controls = new OrbitControls(camera, canvas);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444455, 2.2));
  const d = new THREE.DirectionalLight(0xffffff, 2.0); d.position.set(1, 2, 1.5); scene.add(d);
  scene.add(new THREE.GridHelper(0.4, 8, 0x556070, 0x3a4250));
  const loop = () => {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) { renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); }
    controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop);
  };
  loop(); return true;
}
function loadGlb(url) {
  if (!renderer && !initViewer()) return;
  const msg = document.getElementById("viewer-msg"); msg.textContent = "loading model...";
  new GLTFLoader().load(url, gltf => {
    scene.children.filter(c => c.userData.model).forEach(c => scene.remove(c));
    const m = gltf.scene; m.userData.model = true;
    m.traverse(o => {
      if (!o.isMesh) return;
      if (!o.geometry.attributes.normal) o.geometry.computeVertexNormals();
      if (!o.material || !o.material.map) o.material = new THREE.MeshStandardMaterial({ color: 0xc9d3e0, metalness: 0.05, roughness: 0.55 });
    });
    scene.add(m);
    const box = new THREE.Box3().setFromObject(m), size = box.getSize(new THREE.Vector3()).length(), c = box.getCenter(new THREE.Vector3());
    controls.target.copy(c); camera.position.copy(c).add(new THREE.Vector3(0.9, 0.7, 1.3).multiplyScalar(size));
    camera.near = size / 100; camera.far = size * 100; camera.updateProjectionMatrix();
    msg.textContent = ""; canvas.dataset.loaded = "1";
  }, undefined, err => { msg.textContent = "could not load the model: " + err; });
}

api("GET", "/catalog").then(c => { catalog = c.archetypes; if (current) renderParams(current.report || {}); }).catch(() => {});
refresh();
const es = new EventSource(`/api/v1/events`);
es.addEventListener("job", ev => { const j = JSON.parse(ev.data); if (j.id === id) refresh(); });
es.addEventListener("station", ev => showEstop(JSON.parse(ev.data).estop));
