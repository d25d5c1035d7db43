// The stacklsh viewer: the latest labelled cloud of each sensor, drawn with three.js (vendored,
// vendor/three.min.js), coloured by class. GET /v1/view/events says when a cloud arrives; the
// page fetches a sensor's latest (GET /v1/view/scan) only once it has drawn the last one, so it
// skips clouds rather than fall behind. A token (STACKLSH_API_TOKEN) is asked for once, when the
// gateway answers 401, and kept for the tab's session.
import {
  BufferAttribute, BufferGeometry, LinearSRGBColorSpace, NoToneMapping, OrbitControls, OrthographicCamera,
  PerspectiveCamera, Points, PointsMaterial, Scene, Vector3, WebGLRenderer,
} from "./vendor/three.min.js";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "stacklsh-token";
const FILE_TYPES = { las: "application/vnd.las", laz: "application/vnd.laszip", ply: "application/x-ply" };

// -- the token ------------------------------------------------------------------------------------
let asking = null;

function askToken(message) {
  if (!asking) {
    asking = new Promise((resolve) => {
      const dialog = $("token-dialog");
      $("token-message").textContent = message;
      $("token-input").value = "";
      $("token-form").onsubmit = (event) => {
        event.preventDefault();
        sessionStorage.setItem(TOKEN_KEY, $("token-input").value.trim());
        dialog.close();
        asking = null;
        resolve();
      };
      dialog.showModal();
    });
  }
  return asking;
}

// fetch with the token once there is one; a 401 asks for it (again, if the one kept was refused)
async function api(path, options = {}) {
  for (;;) {
    const token = sessionStorage.getItem(TOKEN_KEY);
    const headers = { ...(options.headers || {}), ...(token ? { Authorization: `Bearer ${token}` } : {}) };
    const response = await fetch(path, { ...options, headers });
    if (response.status !== 401) return response;
    await askToken(token ? "The gateway refused that token: enter its token (STACKLSH_API_TOKEN)."
                         : "This gateway needs its token (STACKLSH_API_TOKEN).");
  }
}

async function problem(response) {
  try {
    return (await response.json()).detail.message;
  } catch {
    return response.statusText;
  }
}

// -- drawing --------------------------------------------------------------------------------------
const canvas = $("view");
const renderer = new WebGLRenderer({ canvas, antialias: false, alpha: true, preserveDrawingBuffer: true });
renderer.outputColorSpace = LinearSRGBColorSpace; // colours drawn as given: a class's pixels are its colour
renderer.toneMapping = NoToneMapping;
renderer.setClearColor(0x000000, 0);
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new Scene();
const material = new PointsMaterial({ size: Number($("size").value), vertexColors: true, sizeAttenuation: false });
const cloud = new Points(new BufferGeometry(), material);
cloud.frustumCulled = false;
scene.add(cloud);
const perspective = new PerspectiveCamera(50, 1, 0.05, 1e5);
perspective.up.set(0, 0, 1); // clouds are z up
const top = new OrthographicCamera(-1, 1, 1, -1, -1e5, 1e5);
let camera = perspective;
let controls = null;

function useCamera(next) {
  camera = next;
  if (controls) controls.dispose();
  controls = new OrbitControls(camera, canvas);
  controls.enableRotate = camera === perspective; // the top view pans and zooms
  controls.screenSpacePanning = true;
  controls.addEventListener("change", draw);
  $("view-3d").setAttribute("aria-pressed", String(camera === perspective));
  $("view-top").setAttribute("aria-pressed", String(camera === top));
  fit();
}

function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (!w || !h) return;
  renderer.setSize(w, h, false);
  perspective.aspect = w / h;
  perspective.updateProjectionMatrix();
  fitTop();
  draw();
}

function fitTop() {
  const box = cloud.geometry.boundingBox;
  if (!box) return;
  const aspect = canvas.clientWidth / Math.max(canvas.clientHeight, 1);
  const size = box.getSize(new Vector3()), centre = box.getCenter(new Vector3());
  const halfW = Math.max(size.x / 2, (size.y / 2) * aspect, 0.5) * 1.05;
  Object.assign(top, { left: -halfW, right: halfW, top: halfW / aspect, bottom: -halfW / aspect, zoom: 1 });
  top.position.set(centre.x, centre.y, box.max.z + 10);
  top.up.set(0, 1, 0);
  top.lookAt(centre.x, centre.y, centre.z);
  top.updateProjectionMatrix();
  if (controls && camera === top) controls.target.copy(centre);
}

function fit() {
  const box = cloud.geometry.boundingBox;
  if (!box || box.isEmpty()) return draw();
  const centre = box.getCenter(new Vector3());
  if (camera === perspective) {
    // from the side of the cloud's longer horizontal axis, 30 degrees up: the whole box in view
    const size = box.getSize(new Vector3());
    const along = Math.max(size.x, size.y), across = Math.min(size.x, size.y);
    const elevation = Math.PI / 6, vfov = (perspective.fov * Math.PI) / 180;
    const hfov = 2 * Math.atan(Math.tan(vfov / 2) * perspective.aspect);
    const high = across * Math.sin(elevation) + size.z * Math.cos(elevation);
    const distance = Math.max(along / 2 / Math.tan(hfov / 2), high / 2 / Math.tan(vfov / 2), 1) * 1.05 + across / 2;
    const side = size.x >= size.y ? new Vector3(0, -1, 0) : new Vector3(1, 0, 0);
    const direction = side.multiplyScalar(Math.cos(elevation)).add(new Vector3(0, 0, Math.sin(elevation)));
    perspective.position.copy(centre).addScaledVector(direction, distance);
    perspective.lookAt(centre);
    controls.target.copy(centre);
  } else {
    fitTop();
  }
  controls.update();
  draw();
}

function draw() {
  renderer.render(scene, camera);
}

// -- what the gateway shows ---------------------------------------------------------------------
let state = null; // GET /v1/view
let selected = null; // the sensor shown
let shownId = -1; // the id of the cloud drawn
let busy = false;
let fitNext = true;

function colourTable() {
  const table = new Uint8Array(256 * 3);
  const grey = state.unlabelled_colour;
  for (let i = 0; i < 256; i++) {
    const hex = i < state.classes.length ? state.classes[i].colour : grey;
    for (let c = 0; c < 3; c++) table[i * 3 + c] = parseInt(hex.slice(1 + 2 * c, 3 + 2 * c), 16);
  }
  return table;
}

function parseFrame(buffer) {
  const length = new DataView(buffer).getUint32(0, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length)));
  const at = 4 + length, k = head.shown;
  return { head, xyz: new Float32Array(buffer, at, 3 * k), labels: new Uint8Array(buffer, at + 12 * k, k) };
}

function showFrame({ head, xyz, labels }) {
  const table = colourTable(), colours = new Uint8Array(3 * labels.length);
  for (let i = 0; i < labels.length; i++) {
    const c = 3 * labels[i];
    colours[3 * i] = table[c];
    colours[3 * i + 1] = table[c + 1];
    colours[3 * i + 2] = table[c + 2];
  }
  const geometry = new BufferGeometry();
  geometry.setAttribute("position", new BufferAttribute(xyz, 3));
  geometry.setAttribute("color", new BufferAttribute(colours, 3, true));
  geometry.computeBoundingBox();
  geometry.computeBoundingSphere();
  cloud.geometry.dispose();
  cloud.geometry = geometry;
  shownId = head.id;
  legend(head);
  if (fitNext) {
    fitNext = false;
    fit();
  } else {
    draw();
  }
  document.body.dataset.shownSensor = head.sensor;
  document.body.dataset.shownId = String(head.id);
}

function legend(head) {
  const rows = state.classes.map((c, i) => [c.colour, c.name, head.counts[i] || 0]);
  if (head.unlabelled) rows.push([state.unlabelled_colour, "not labelled", head.unlabelled]);
  $("legend").tBodies[0].replaceChildren(...rows.map(([colour, name, count]) => {
    const tr = document.createElement("tr");
    tr.dataset.class = name;
    tr.innerHTML = `<td><span class="swatch"></span></td><td class="name"></td><td class="num count"></td>`;
    tr.querySelector(".swatch").style.background = colour;
    tr.querySelector(".name").textContent = name;
    tr.querySelector(".count").textContent = count.toLocaleString("en");
    tr.querySelector(".count").dataset.value = String(count);
    return tr;
  }));
  const shown = head.shown < head.points ? `, ${head.shown.toLocaleString("en")} drawn` : "";
  $("frame-info").textContent = `${head.frame} #${head.seq}: ${head.points.toLocaleString("en")} points${shown}, model v${head.model_version}`;
}

// fetch the selected sensor's latest cloud, unless it is drawn or a fetch is on its way; once
// drawn (the next animation frame), look again: clouds that came meanwhile are skipped
async function pull(force = false) {
  if (busy || !selected || !state) return; // the first state (classes, colours) comes before any cloud
  const entry = state && state.sensors.find((s) => s.sensor === selected);
  if (!force && (!entry || entry.id <= shownId)) return;
  busy = true;
  try {
    const response = await api(`/v1/view/scan?sensor=${encodeURIComponent(selected)}`);
    if (response.ok) {
      const frame = parseFrame(await response.arrayBuffer());
      if (frame.head.sensor === selected) showFrame(frame);
    }
  } catch (error) {
    $("status").textContent = `cannot fetch the cloud: ${error}`;
  } finally {
    await new Promise((resolve) => requestAnimationFrame(resolve));
    busy = false;
  }
  pull();
}

function select(sensor) {
  if (sensor === selected) return;
  selected = sensor;
  shownId = -1;
  fitNext = true;
  $("sensor").value = sensor;
  pull(true);
}

function onState(next) {
  state = next;
  const picker = $("sensor");
  const options = next.sensors.map((s) => [s.sensor, s.source === "file" ? `${s.sensor} (file)` : s.sensor]);
  if (picker.dataset.options !== JSON.stringify(options)) {
    picker.dataset.options = JSON.stringify(options);
    picker.replaceChildren(...options.map(([value, text]) => new Option(text, value)));
    if (selected) picker.value = selected;
  }
  if (!selected && next.sensors.length) {
    const latest = next.sensors.reduce((a, b) => (b.id > a.id ? b : a));
    select(latest.sensor);
  }
  const l = next.latency;
  $("m-latency").textContent = l.scans ? `p50 ${l.p50_ms.toFixed(1)} ms, p99 ${l.p99_ms.toFixed(1)} ms (${l.scans} scans)` : "no scan labelled";
  const count = next.sensors.length;
  $("status").textContent = next.live ? `live: ${count} sensor${count === 1 ? "" : "s"}` : "not following the bus (view setting off)";
  pull();
}

// GET /v1/view/events, read as a stream (EventSource cannot send the token); reconnects
async function listen() {
  for (;;) {
    try {
      const response = await api("/v1/view/events", { headers: { Accept: "text/event-stream" } });
      if (!response.ok) throw new Error(`${response.status} ${await problem(response)}`);
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let text = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        text += value;
        let end;
        while ((end = text.indexOf("\n\n")) >= 0) {
          const data = text.slice(0, end).split("\n").filter((line) => line.startsWith("data:")).map((line) => line.slice(5).trim()).join("\n");
          text = text.slice(end + 2);
          if (data) onState(JSON.parse(data));
        }
      }
      $("status").textContent = "reconnecting ...";
    } catch (error) {
      $("status").textContent = `reconnecting (${error.message}) ...`;
    }
    await new Promise((resolve) => setTimeout(resolve, 1000));
  }
}

// -- the model panel ------------------------------------------------------------------------------
async function pollModel() {
  for (;;) {
    try {
      const response = await api("/v1/model");
      if (response.ok) showModel(await response.json());
    } catch {
      // the gateway is away: the next poll tries again
    }
    await new Promise((resolve) => setTimeout(resolve, 2000));
  }
}

function showModel(info) {
  const n = (x) => (x == null ? "-" : Number(x).toLocaleString("en"));
  $("m-version").textContent = `${info.version}${info.ready ? "" : " (not ready)"}${info.features ? `, ${info.features} b=${info.bits}` : ""}`;
  $("m-codes").textContent = n(info.codes_populated);
  $("m-learned").textContent = `${n(info.points_learned)}${info.points_acknowledged != null ? ` (training log: ${n(info.points_acknowledged)})` : ""}`;
  const lags = Object.values(info.learners || {});
  $("m-lag").textContent = lags.length
    ? `${n(Math.max(...lags.map((l) => l.points_behind)))} points, ${Math.max(...lags.map((l) => l.seconds_behind)).toFixed(1)} s`
    : "no training log answered";
  const colours = state ? state.classes.map((c) => c.colour) : [];
  $("class-table").tBodies[0].replaceChildren(...info.class_table.classes.map((c, i) => {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td><span class="swatch"></span></td><td class="num"></td><td></td><td></td><td></td>`;
    tr.querySelector(".swatch").style.background = colours[i] || "transparent";
    const cells = tr.querySelectorAll("td");
    cells[1].textContent = String(i);
    cells[2].textContent = c.name;
    cells[3].textContent = c.reads.join(", ");
    cells[4].textContent = c.writes == null ? "-" : String(c.writes);
    return tr;
  }));
}

// -- files ----------------------------------------------------------------------------------------
async function classifyFile(file) {
  const type = FILE_TYPES[file.name.split(".").pop().toLowerCase()];
  const status = $("file-status");
  if (!type) {
    status.textContent = `${file.name}: not a .las, .laz or .ply file`;
    return;
  }
  const name = `file-${file.name.replace(/[^A-Za-z0-9_.-]/g, "_")}`.slice(0, 64);
  status.textContent = `classifying ${file.name} ...`;
  const query = `show=${encodeURIComponent(name)}&frame=${encodeURIComponent(file.name.slice(0, 256))}`;
  const response = await api(`/v1/classify?${query}`, { method: "POST", body: file, headers: { "Content-Type": type, Accept: type } });
  if (!response.ok) {
    status.textContent = `${file.name}: refused (${response.status}): ${await problem(response)}`;
    return;
  }
  const link = $("download");
  if (link.href) URL.revokeObjectURL(link.href);
  link.href = URL.createObjectURL(await response.blob());
  link.download = file.name.replace(/(\.[^.]*)?$/, (ext) => `.classified${ext || ".ply"}`);
  link.textContent = `download ${link.download}`;
  link.hidden = false;
  const note = response.headers.get("X-Stacklsh-Note");
  status.textContent = `${file.name}: labelled by model v${response.headers.get("X-Stacklsh-Model-Version")} in ` +
    `${Number(response.headers.get("X-Stacklsh-Latency-Ms")).toFixed(0)} ms${note ? `; ${note}` : ""}`;
  document.body.dataset.classified = file.name;
  selected = null;
  select(name);
}

const drop = $("drop");
drop.addEventListener("dragover", (event) => {
  event.preventDefault();
  drop.classList.add("over");
});
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (event) => {
  event.preventDefault();
  drop.classList.remove("over");
  if (event.dataTransfer.files.length) classifyFile(event.dataTransfer.files[0]);
});
$("file").addEventListener("change", (event) => {
  if (event.target.files.length) classifyFile(event.target.files[0]);
  event.target.value = "";
});

// -- controls -------------------------------------------------------------------------------------
$("sensor").addEventListener("change", (event) => select(event.target.value));
$("size").addEventListener("input", (event) => {
  material.size = Number(event.target.value);
  $("size-value").textContent = event.target.value;
  draw();
});
$("view-3d").addEventListener("click", () => useCamera(perspective));
$("view-top").addEventListener("click", () => useCamera(top));
$("fit").addEventListener("click", fit);
new ResizeObserver(resize).observe(canvas);

useCamera(perspective);
resize();
listen();
pollModel();
