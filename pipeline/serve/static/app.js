// citygeo serve's page: the map's footprints as SVG (projected locally, no tiles), a query form, the answer.
"use strict";
const SVG = "http://www.w3.org/2000/svg";
const state = { map: null, proj: null, drawn: false, answer: null };
window.citygeo = state;  // for scripts and the browser test

const $ = (id) => document.getElementById(id);

function projection(ext) {  // WGS84 -> local metres (equirectangular about the centre), y up -> SVG y down
  const [w, s, e, n] = ext;
  const lat0 = (s + n) / 2, lon0 = (w + e) / 2, k = 111320, c = Math.cos(lat0 * Math.PI / 180);
  const fwd = (lon, lat) => [(lon - lon0) * k * c, -(lat - lat0) * k];
  const inv = (x, y) => [x / (k * c) + lon0, -y / k + lat0];
  return { fwd, inv };
}

function el(tag, attrs, parent) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function ringPath(ring, fwd) {
  return ring.map(([lon, lat], i) => { const [x, y] = fwd(lon, lat); return `${i ? "L" : "M"}${x.toFixed(2)},${y.toFixed(2)}`; }).join("") + "Z";
}

function drawFootprints(fc) {
  const g = $("footprints");
  g.replaceChildren();
  for (const f of fc.features) {
    const geom = f.geometry;
    if (!geom) continue;
    const polys = geom.type === "Polygon" ? [geom.coordinates] : geom.type === "MultiPolygon" ? geom.coordinates : [];
    const d = polys.map((p) => p.map((r) => ringPath(r, state.proj.fwd)).join("")).join("");
    el("path", { d, "fill-rule": "evenodd" }, g);
  }
  const [w, s, e, n] = state.map.extent_wsen;
  const [x0, y1] = state.proj.fwd(w, s), [x1, y0] = state.proj.fwd(e, n);
  const pad = 0.04 * Math.max(x1 - x0, y1 - y0);
  $("map").setAttribute("viewBox", `${x0 - pad} ${y0 - pad} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
  el("rect", { x: x0, y: y0, width: x1 - x0, height: y1 - y0, fill: "none", stroke: "#555", "stroke-dasharray": "4 3",
               "vector-effect": "non-scaling-stroke" }, g);
}

function cone(x, y, headingDeg, fovDeg, range) {  // a sector from (x, y) along the heading (clockwise from north)
  const pts = [];
  for (let i = 0; i <= 16; i++) {
    const a = (headingDeg - fovDeg / 2 + fovDeg * i / 16) * Math.PI / 180;
    pts.push(`${(x + range * Math.sin(a)).toFixed(2)},${(y - range * Math.cos(a)).toFixed(2)}`);
  }
  return `M${x},${y}L${pts.join("L")}Z`;
}

function drawAnswer(a) {
  const g = $("answer"), alt = $("alternatives");
  g.replaceChildren();
  alt.replaceChildren();
  const size = Math.max(...state.map.extent.slice(2).map((v, i) => v - state.map.extent[i]));
  const r = Math.max(1.0, size / 120);
  for (const [i, o] of (a.alternatives || []).entries()) {
    if (o.lat == null) continue;
    const [x, y] = state.proj.fwd(o.lon, o.lat);
    const c = el("circle", { cx: x, cy: y, r: r * 0.8, fill: "#888", class: "alternative" }, alt);
    el("title", {}, c).textContent = `alternative ${i + 1}: score ${o.score.toFixed(3)}`;
  }
  if (a.lat == null) { state.drawn = false; return; }
  const [x, y] = state.proj.fwd(a.lon, a.lat);
  const fov = a.fov_deg || state.map.camera.fov_deg;
  el("path", { id: "cone", d: cone(x, y, a.heading_deg, fov, 50), fill: a.localized ? "rgba(220,40,40,.25)" : "rgba(230,150,0,.25)",
               stroke: a.localized ? "#c22" : "#d80", "vector-effect": "non-scaling-stroke" }, g);
  const dot = el("circle", { id: "answer-point", cx: x, cy: y, r, fill: a.localized ? "#c22" : "#d80", stroke: "#fff",
                             "vector-effect": "non-scaling-stroke" }, g);
  el("title", {}, dot).textContent = `answer: confidence ${a.confidence == null ? "—" : a.confidence.toFixed(2)}`;
  state.drawn = true;
}

function drawPrior() {
  const g = $("prior");
  g.replaceChildren();
  const lat = parseFloat($("lat").value), lon = parseFloat($("lon").value), rad = parseFloat($("radius_m").value || "30");
  if (!isFinite(lat) || !isFinite(lon)) return;
  const [x, y] = state.proj.fwd(lon, lat);
  el("circle", { cx: x, cy: y, r: rad, fill: "rgba(120,60,200,.08)", stroke: "#74c", "stroke-dasharray": "3 2",
                 "vector-effect": "non-scaling-stroke" }, g);
}

function table(a) {
  const rows = [["confidence", a.confidence == null ? "—" : a.confidence.toFixed(2)], ["localized", a.localized ? "yes" : `no${a.reason ? " (" + a.reason + ")" : ""}`],
                ["lat, lon", a.lat == null ? "—" : `${a.lat.toFixed(6)}, ${a.lon.toFixed(6)}`],
                ["heading", a.heading_deg == null ? "—" : `${a.heading_deg.toFixed(0)}°`],
                ["x, y", a.x == null ? "—" : `${a.x.toFixed(1)}, ${a.y.toFixed(1)} (${a.crs})`],
                ["alternatives", String((a.alternatives || []).length)], ["time", `${a.ms} ms`]];
  $("answer-table").replaceChildren(...rows.map(([k, v]) => { const tr = document.createElement("tr"); tr.innerHTML = "<td></td><td></td>"; tr.cells[0].textContent = k; tr.cells[1].textContent = v; return tr; }));
}

async function locate(ev) {
  if (ev) ev.preventDefault();
  const fd = new FormData();
  for (const id of ["labels", "edges", "faces"]) { const f = $(id).files[0]; if (f) fd.append(id, f); }
  if ($("labels").files[0]) fd.append("label_set", $("label_set").value);
  for (const id of ["fov", "fov_range", "lat", "lon", "radius_m"]) { const v = $(id).value.trim(); if (v) fd.append(id, v); }
  if ($("roll").checked) fd.append("roll", "true");
  fd.append("render", "true");
  const shown = $("labels").files[0] || $("edges").files[0];
  if (shown) $("query-img").src = URL.createObjectURL(shown);
  $("status").className = "";
  $("status").textContent = "locating…";
  state.drawn = false;
  const t0 = performance.now();
  const res = await fetch("/locate", { method: "POST", body: fd });
  const body = await res.json();
  if (!res.ok) {
    $("status").className = "error";
    $("status").textContent = `${res.status}: ${body.error}`;
    return;
  }
  state.answer = body;
  $("render-img").src = body.render_png ? `data:image/png;base64,${body.render_png}` : "";
  drawAnswer(body);
  table(body);
  $("status").textContent = `answered in ${((performance.now() - t0) / 1000).toFixed(2)} s: confidence ${body.confidence == null ? "—" : body.confidence.toFixed(2)}`;
}

function setupDrop() {
  const over = (on) => (e) => { e.preventDefault(); $("drop").classList.toggle("over", on); };
  document.addEventListener("dragover", over(true));
  document.addEventListener("dragleave", over(false));
  document.addEventListener("drop", (e) => {
    over(false)(e);
    const f = e.dataTransfer.files[0];
    if (!f) return;
    const dt = new DataTransfer();
    dt.items.add(f);
    $("labels").files = dt.files;
    locate();
  });
  $("map").addEventListener("click", (e) => {
    const svg = $("map"), pt = svg.createSVGPoint();
    pt.x = e.clientX; pt.y = e.clientY;
    const p = pt.matrixTransform(svg.getScreenCTM().inverse());
    const [lon, lat] = state.proj.inv(p.x, p.y);
    $("lat").value = lat.toFixed(6); $("lon").value = lon.toFixed(6);
    if (!$("radius_m").value) $("radius_m").value = "30";
    drawPrior();
  });
}

async function start() {
  const res = await fetch("/map");
  if (!res.ok) { $("map-name").textContent = `the map is not ready (${res.status})`; setTimeout(start, 2000); return; }
  state.map = await res.json();
  state.proj = projection(state.map.extent_wsen);
  drawFootprints(state.map.footprints);
  $("map-name").textContent = `${state.map.kind} ${state.map.path}: ${state.map.footprints.features.length} buildings, ${state.map.crs}, camera ${state.map.camera.width}x${state.map.camera.height} at ${state.map.camera.fov_deg}°`;
  document.body.dataset.ready = "true";
}

$("query").addEventListener("submit", locate);
for (const id of ["lat", "lon", "radius_m"]) $(id).addEventListener("change", drawPrior);
setupDrop();
start();
