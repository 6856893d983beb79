// The LESV viewer: a scene's voxels as coloured squares on a 2D canvas (painter's order,
// far to near; no WebGL, so it draws the same in any browser, headless ones included),
// orbited with the mouse; a text query colours the voxels scoring above the threshold
// by score; the side panel shows the server's rendered heatmap for this view or a frame.
// URL parameters preload it: ?scene=ID&text=sofa&threshold=0.7&frame=K&mode=M&token=T.
"use strict";

const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
const canvas = $("view");
const ctx = canvas.getContext("2d");
const FOV = Math.PI / 3;

const state = {
  scene: null,
  voxels: null, // { n, centres, sizes, colours }
  scores: null, // Float32Array, the same voxels, or null
  range: [0, 1],
  threshold: parseFloat(params.get("threshold") || "0.7"),
  cameras: [],
  up: [0, 0, 1],
  target: [0, 0, 0],
  yaw: 0.8,
  pitch: 0.9,
  distance: 5,
};

function withToken(path) {
  const token = params.get("token");
  if (!token) return path;
  return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
}

async function api(path) {
  const response = await fetch(withToken(path));
  if (!response.ok) {
    let message = response.statusText;
    try { message = (await response.json()).error; } catch (_) { /* not JSON */ }
    throw new Error(message);
  }
  return response;
}

function status(text, error) {
  const el = $("status");
  el.textContent = text;
  el.className = error ? "error" : "";
}

// Vectors.
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const unit = (a) => mul(a, 1 / (Math.hypot(a[0], a[1], a[2]) || 1));

// The orbit camera: eye, and the camera's right, up and forward axes.
function view() {
  const u = unit(state.up);
  const seed = Math.abs(u[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  const e1 = unit(cross(u, seed));
  const e2 = cross(u, e1);
  const c = Math.cos(state.pitch);
  const offset = add(add(mul(e1, c * Math.cos(state.yaw)), mul(e2, c * Math.sin(state.yaw))), mul(u, Math.sin(state.pitch)));
  const eye = add(state.target, mul(offset, state.distance));
  const forward = unit(sub(state.target, eye));
  const right = unit(cross(forward, u));
  const up = cross(right, forward);
  return { eye, right, up, forward };
}

// LESV's ramp (lesv_render::ramp): dark blue -> cyan -> yellow -> red.
const STOPS = [[20, 30, 140], [0, 200, 220], [250, 220, 0], [220, 20, 20]];
function ramp(t) {
  const x = Math.min(Math.max(t, 0), 1) * 3;
  const i = Math.min(Math.floor(x), 2);
  const f = x - i;
  return STOPS[i].map((a, c) => Math.round(a + (STOPS[i + 1][c] - a) * f));
}

function draw() {
  const { width: w, height: h } = canvas;
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, w, h);
  const v = state.voxels;
  if (!v) return;
  const cam = view();
  const f = 0.5 * h / Math.tan(FOV / 2);
  const depth = new Float32Array(v.n);
  const order = [];
  for (let i = 0; i < v.n; i++) {
    const p = sub([v.centres[3 * i], v.centres[3 * i + 1], v.centres[3 * i + 2]], cam.eye);
    const z = dot(p, cam.forward);
    if (z > 0.05) {
      depth[i] = z;
      order.push(i);
    }
  }
  order.sort((a, b) => depth[b] - depth[a]);
  const [lo, hi] = state.range;
  const span = hi > lo ? hi - lo : 1;
  for (const i of order) {
    const p = sub([v.centres[3 * i], v.centres[3 * i + 1], v.centres[3 * i + 2]], cam.eye);
    const z = depth[i];
    const x = w / 2 + f * dot(p, cam.right) / z;
    const y = h / 2 - f * dot(p, cam.up) / z;
    const s = Math.max(1, 1.15 * f * v.sizes[i] / z);
    let rgb = [v.colours[4 * i], v.colours[4 * i + 1], v.colours[4 * i + 2]];
    if (state.scores) {
      const t = (state.scores[i] - lo) / span;
      rgb = t >= state.threshold ? ramp(t) : rgb.map((c) => Math.round(c * 0.35));
    }
    ctx.fillStyle = `rgb(${rgb[0]},${rgb[1]},${rgb[2]})`;
    ctx.fillRect(Math.round(x - s / 2), Math.round(y - s / 2), Math.ceil(s), Math.ceil(s));
  }
}

async function loadScene(id) {
  state.scene = id;
  state.scores = null;
  status(`loading ${id}…`);
  const body = await (await api(`/api/voxels?scene=${encodeURIComponent(id)}`)).arrayBuffer();
  const n = new DataView(body).getUint32(0, true);
  state.voxels = {
    n,
    centres: new Float32Array(body, 4, 3 * n),
    sizes: new Float32Array(body, 4 + 12 * n, n),
    colours: new Uint8Array(body, 4 + 16 * n, 4 * n),
  };
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < n; i++) {
    for (let a = 0; a < 3; a++) {
      lo[a] = Math.min(lo[a], state.voxels.centres[3 * i + a]);
      hi[a] = Math.max(hi[a], state.voxels.centres[3 * i + a]);
    }
  }
  state.target = mul(add(lo, hi), 0.5);
  state.distance = 0.9 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) || 5;
  state.cameras = (await (await api(`/api/cameras?scene=${encodeURIComponent(id)}`)).json()).cameras;
  // The scene's up: the mean of its cameras' +Y (transforms.json's OpenGL axes), else +Z.
  if (state.cameras.length) {
    state.up = unit(state.cameras.reduce((acc, c) => add(acc, [c.pose[1], c.pose[5], c.pose[9]]), [0, 0, 0]));
  }
  const frame = $("frame");
  frame.length = 1;
  state.cameras.forEach((c, k) => frame.add(new Option(`frame ${k} (${c.name})`, String(k))));
  status(`${id}: ${n} voxels shown`);
  draw();
}

async function query(text) {
  if (!text) {
    state.scores = null;
    draw();
    return;
  }
  const mode = params.get("mode") || "normalized";
  const response = await api(`/api/scores?scene=${encodeURIComponent(state.scene)}&text=${encodeURIComponent(text)}&mode=${mode}`);
  state.scores = new Float32Array(await response.arrayBuffer());
  state.range = [parseFloat(response.headers.get("x-lesv-min")), parseFloat(response.headers.get("x-lesv-max"))];
  status(`"${text}": scores ${state.range[0].toFixed(3)} to ${state.range[1].toFixed(3)} (${mode})`);
  draw();
}

// The heatmap of the chosen frame, or of this view (its camera as transforms.json's).
function renderHeatmap() {
  const text = $("text").value.trim();
  if (!text) return Promise.resolve();
  const scene = encodeURIComponent(state.scene);
  let url = `/api/render?scene=${scene}&text=${encodeURIComponent(text)}`;
  const frame = $("frame").value;
  if (frame !== "") {
    url += `&frame=${frame}&width=320&height=240`;
  } else {
    const cam = view();
    const back = mul(cam.forward, -1);
    const pose = [
      cam.right[0], cam.up[0], back[0], cam.eye[0],
      cam.right[1], cam.up[1], back[1], cam.eye[1],
      cam.right[2], cam.up[2], back[2], cam.eye[2],
      0, 0, 0, 1,
    ];
    const f = 0.5 * 240 / Math.tan(FOV / 2);
    url += `&width=320&height=240&fl_x=${f}&fl_y=${f}&cx=160&cy=120&pose=${pose.join(",")}`;
  }
  return new Promise((resolve) => {
    const img = $("heat");
    img.onload = () => resolve();
    img.onerror = () => { status("the heatmap could not be rendered", true); resolve(); };
    img.src = withToken(url);
  });
}

function wire() {
  $("threshold").value = String(state.threshold);
  $("thresholdValue").textContent = state.threshold.toFixed(2);
  $("threshold").addEventListener("input", (e) => {
    state.threshold = parseFloat(e.target.value);
    $("thresholdValue").textContent = state.threshold.toFixed(2);
    draw();
  });
  $("query").addEventListener("submit", (e) => {
    e.preventDefault();
    query($("text").value.trim()).then(renderHeatmap).catch((err) => status(err.message, true));
  });
  $("renderButton").addEventListener("click", () => renderHeatmap());
  $("scene").addEventListener("change", (e) => loadScene(e.target.value).catch((err) => status(err.message, true)));
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    state.yaw -= (e.clientX - drag[0]) * 0.01;
    state.pitch = Math.min(1.5, Math.max(-1.5, state.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.distance *= Math.exp(e.deltaY * 0.001);
    draw();
  }, { passive: false });
}

async function start() {
  wire();
  const listed = await (await api("/api/scenes")).json();
  const select = $("scene");
  for (const s of listed.scenes) select.add(new Option(`${s.id} (${s.voxels} voxels)`, s.id));
  if (!listed.scenes.length) {
    status("this server has no scenes yet");
    return;
  }
  const wanted = params.get("scene");
  const id = listed.scenes.some((s) => s.id === wanted) ? wanted : listed.scenes[0].id;
  select.value = id;
  await loadScene(id);
  const text = params.get("text");
  if (text) {
    $("text").value = text;
    if (params.get("frame")) $("frame").value = params.get("frame");
    await query(text);
    await renderHeatmap();
  }
  document.title = "LESV viewer: ready";
}

start().catch((err) => status(err.message, true));
