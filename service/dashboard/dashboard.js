// The warpshade dashboard: polls the public HTTP API every POLL_MS and draws the jobs (state,
// a progress bar of their frames by state, cancel/pause/resume/retry), and for the selected
// job its frame grid, the last rendered frame's preview, its errors and a frame's log.
//
// Every request goes to /v1 relative to this page, with `Authorization: Bearer <token>` when
// a token was saved (localStorage). Everything the API returns is shown as text, never as
// HTML: job names, errors and logs come from users and scenes.
"use strict";

const POLL_MS = 1000;
const TOKEN_KEY = "warpshade.token";
const JOBS_LISTED = 200;
// The order states are drawn in: a progress bar fills left to right in this order.
const FRAME_STATES = ["succeeded", "running", "failed", "canceled", "queued"];
const ACTIONS = ["cancel", "pause", "resume", "retry"];

const view = {
  selected: null,      // id of the job in the detail panel (also in location.hash: #job=N)
  chosenFrame: null,   // frame clicked in the grid; null: follow the last rendered frame
  rows: new Map(),     // job id -> its <tr>
  cells: new Map(),    // frame -> its grid cell, for the selected job
  cellsJob: null,      // the job the cells were built for
  previewKey: null,    // what the preview image shows: "job:frame:finished_at"
  previewUrl: null,    // its object URL (the image is fetched with the token, then shown)
  logKey: null,        // what the log shows: "job:frame:state:attempt:progress"
  started: 0,          // refreshes started and drawn: an answer older than the one drawn
  drawn: 0,            // is dropped, so a slow poll never undoes a button's effect
};

const $ = (id) => document.getElementById(id);

// -- the API ---------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

async function api(method, path, { json, body, as = "json" } = {}) {
  const headers = {};
  const token = localStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = `Bearer ${token}`;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (body !== undefined) {
    headers["Content-Type"] = "application/octet-stream";
  }
  const response = await fetch(path, { method, headers, body, cache: "no-store" });
  if (!response.ok) {
    throw new ApiError(response.status, await errorDetail(response));
  }
  if (as === "json") return response.json();
  if (as === "text") return response.text();
  return response.blob();
}

// The API's errors are {"detail": "field: reason"}; anything else (a proxy's page) is
// reported by its status line.
async function errorDetail(response) {
  const fallback = `HTTP ${response.status} ${response.statusText}`.trim();
  const type = response.headers.get("Content-Type") || "";
  if (!type.includes("json")) return fallback;
  const answer = await response.json();
  return typeof answer.detail === "string" ? answer.detail : fallback;
}

// -- polling ---------------------------------------------------------------------------------

async function poll() {
  try {
    await refresh();
  } catch (error) {
    showProblem(error);
  }
  setTimeout(poll, POLL_MS);
}

async function refresh() {
  const seq = ++view.started;
  const [listed, workers] = await Promise.all([
    api("GET", `v1/jobs?limit=${JOBS_LISTED}`), api("GET", "v1/workers")]);
  let job = null;
  let frames = null;
  if (view.selected !== null) {
    try {
      [job, frames] = await Promise.all([
        api("GET", `v1/jobs/${view.selected}`), api("GET", `v1/jobs/${view.selected}/frames`)]);
    } catch (error) {
      if (!(error instanceof ApiError && error.status === 404)) throw error;
      select(null);  // the job is gone (another data folder behind the same address)
    }
  }
  if (seq < view.drawn) return;
  view.drawn = seq;
  drawJobs(listed.jobs);
  drawWorkers(workers.workers);
  if (job !== null && job.id === view.selected) {  // not one clicked away from meanwhile
    drawDetail(job, frames.frames);
    await Promise.all([drawPreview(job, frames.frames), drawLog(job, frames.frames)]);
  }
  showStatus(`live · updated ${clock(Date.now() / 1000)}`);
  $("token-form").classList.remove("needed");
}

function showStatus(text, problem = false) {
  const status = $("status");
  status.textContent = text;
  status.classList.toggle("problem", problem);
}

function showProblem(error) {
  if (error instanceof ApiError && error.status === 401) {
    const form = $("token-form");
    if (!form.classList.contains("needed")) $("token").focus();  // once, not at every poll
    form.classList.add("needed");
    showStatus(`${error.message}: enter the server's token`, true);
  } else if (error instanceof TypeError) {  // fetch's network failure
    showStatus(`no answer from the server (${error.message})`, true);
  } else {
    showStatus(error.message, true);
  }
}

// -- the job list ------------------------------------------------------------------------------

function drawJobs(jobs) {
  const body = document.querySelector("#jobs tbody");
  const seen = new Set();
  for (const job of jobs) {
    seen.add(job.id);
    let row = view.rows.get(job.id);
    if (row === undefined) {
      row = newJobRow(job.id);
      view.rows.set(job.id, row);
    }
    updateJobRow(row, job);
    body.appendChild(row);  // moves an existing row into list order
  }
  for (const [id, row] of view.rows) {
    if (!seen.has(id)) {
      row.remove();
      view.rows.delete(id);
    }
  }
  $("no-jobs").hidden = jobs.length > 0;
}

function newJobRow(id) {
  const row = element("tr", { "data-job": id });
  const name = element("td", { class: "name" }, element("span", { class: "title" }),
                       element("span", { class: "scene" }));
  const frames = element("td", { class: "frames" }, element("div", { class: "bar" }),
                         element("div", { class: "bar-text" }));
  const actions = element("td", { class: "actions" });
  for (const action of ACTIONS) {
    actions.appendChild(element("button", {
      type: "button", "data-action": action, "aria-label": `${action} job ${id}` }, action));
  }
  row.append(element("td", { class: "id" }, String(id)), name,
             element("td", { class: "state" }, element("span", { class: "badge" })), frames,
             actions);
  row.addEventListener("click", (event) => {
    const button = event.target.closest("button[data-action]");
    if (button) {
      act(id, button.dataset.action);
    } else {
      select(id);
    }
  });
  return row;
}

function updateJobRow(row, job) {
  row.classList.toggle("selected", job.id === view.selected);
  row.dataset.state = job.state;
  row.querySelector(".title").textContent = job.name;
  const scene = row.querySelector(".scene");
  scene.textContent = `${sceneLabel(job.scene)} · ${ago(job.created_at)}`;
  scene.title = job.scene;
  setBadge(row.querySelector(".badge"), job.state);
  drawBar(row.querySelector(".bar"), job.frames);
  row.querySelector(".bar-text").textContent = barText(job.frames);
  const allowed = allowedActions(job);
  for (const button of row.querySelectorAll("button[data-action]")) {
    button.disabled = !allowed.has(button.dataset.action);
  }
}

// What the store accepts for a job in this state (a canceled job cannot be paused; cancel and
// pause only matter while frames are left to run; retry re-queues failed and canceled ones).
function allowedActions(job) {
  const allowed = new Set();
  if (["queued", "running", "paused"].includes(job.state)) allowed.add("cancel");
  if (["queued", "running"].includes(job.state)) allowed.add("pause");
  if (job.state === "paused") allowed.add("resume");
  if (job.frames.failed + job.frames.canceled > 0) allowed.add("retry");
  return allowed;
}

function drawBar(bar, counts) {
  const parts = FRAME_STATES.filter((s) => s !== "queued" && counts[s] > 0);
  bar.replaceChildren(...parts.map((state) => {
    const part = element("span", { class: state, title: `${counts[state]} ${state}` });
    part.style.width = `${(100 * counts[state]) / counts.total}%`;  // CSSOM: allowed by the CSP
    return part;
  }));
}

function barText(counts) {
  const done = `${counts.succeeded}/${counts.total} frames`;
  const others = ["running", "queued", "failed", "canceled"]
    .filter((s) => counts[s] > 0).map((s) => `${counts[s]} ${s}`);
  return [done, ...others].join(" · ");
}

async function act(jobId, action) {
  try {
    await api("POST", `v1/jobs/${jobId}/${action}`, { json: {} });
    await refresh();
  } catch (error) {
    showProblem(error);
  }
}

function drawWorkers(workers) {
  const states = {};
  for (const w of workers) states[w.state] = (states[w.state] || 0) + 1;
  const parts = Object.entries(states).map(([state, n]) => `${n} ${state}`);
  $("workers").textContent =
    `${workers.length} worker${workers.length === 1 ? "" : "s"}` +
    (parts.length ? `: ${parts.join(", ")}` : "");
}

// -- the selected job ----------------------------------------------------------------------

function select(jobId) {
  if (jobId === view.selected) return;
  view.selected = jobId;
  view.chosenFrame = null;
  view.logKey = null;
  history.replaceState(null, "", jobId === null ? location.pathname : `#job=${jobId}`);
  $("detail").hidden = jobId === null;
  for (const [id, row] of view.rows) row.classList.toggle("selected", id === jobId);
  if (jobId !== null) refresh().catch(showProblem);
}

function drawDetail(job, frames) {
  $("detail").hidden = false;
  $("detail-title").textContent = `Job ${job.id} · ${job.name}`;
  setBadge($("detail-state"), job.state);
  const r = job.render;
  $("detail-summary").textContent = [
    sceneLabel(job.scene),
    r.resolution ? `${r.resolution[0]}×${r.resolution[1]}` : "stage resolution",
    `${r.spp} spp`, r.shadows ? "shadows" : null, r.camera || null,
    `priority ${job.priority}`, `created ${clock(job.created_at)}`,
    job.finished_at ? `finished ${clock(job.finished_at)}` : null,
  ].filter(Boolean).join(" · ");
  drawGrid(job, frames);
  drawErrors(job);
}

function drawGrid(job, frames) {
  const grid = $("frame-grid");
  if (view.cellsJob !== job.id) {
    view.cells.clear();
    view.cellsJob = job.id;
    grid.replaceChildren(...frames.map((f) => {
      const cell = element("div", { class: "cell", role: "listitem", "data-frame": f.frame },
                           String(f.frame));
      cell.addEventListener("click", () => chooseFrame(f.frame));
      view.cells.set(f.frame, cell);
      return cell;
    }));
  }
  const counts = Object.fromEntries(FRAME_STATES.map((s) => [s, 0]));
  for (const f of frames) {
    counts[f.state] += 1;
    const cell = view.cells.get(f.frame);
    cell.className = `cell ${f.state}${f.frame === view.chosenFrame ? " chosen" : ""}`;
    cell.dataset.state = f.state;
    cell.style.setProperty("--progress", f.progress ?? 0);
    cell.title = frameTitle(f);
  }
  $("frame-legend").replaceChildren(...FRAME_STATES.flatMap((s) => [
    element("i", { class: s }), `${counts[s]} ${s}`]));
}

function frameTitle(f) {
  const parts = [`frame ${f.frame}: ${f.state}`];
  if (f.state === "running" && f.progress !== null) parts.push(`${Math.round(f.progress * 100)}%`);
  if (f.worker) parts.push(`on ${f.worker}`);
  if (f.seconds !== null) parts.push(`${f.seconds.toFixed(2)} s`);
  if (f.attempt > 1) parts.push(`attempt ${f.attempt}`);
  if (f.error) parts.push(`\n${f.error}`);
  return parts.join(" ");
}

function chooseFrame(frame) {
  view.chosenFrame = frame;
  refresh().catch(showProblem);
}

function drawErrors(job) {
  const errors = job.errors || [];
  $("errors").replaceChildren(...errors.map((e) => {
    const item = element("li", { "data-frame": e.frame }, `frame ${e.frame}: ${e.error}`);
    item.addEventListener("click", () => chooseFrame(e.frame));
    return item;
  }));
  $("no-errors").hidden = errors.length > 0;
}

// The frame the preview shows: the clicked one if it has an image, else the last published.
function previewFrame(frames) {
  const chosen = frames.find((f) => f.frame === view.chosenFrame && f.state === "succeeded");
  if (chosen) return chosen;
  let last = null;
  for (const f of frames) {
    if (f.state === "succeeded" && (last === null || f.finished_at > last.finished_at)) last = f;
  }
  return last;
}

async function drawPreview(job, frames) {
  const frame = previewFrame(frames);
  const image = $("preview");
  const key = frame && `${job.id}:${frame.frame}:${frame.finished_at}`;
  if (key === view.previewKey) return;
  view.previewKey = key;
  if (frame === null) {
    setPreview(null);
    $("preview-title").textContent = "Last rendered frame";
    $("preview-caption").textContent = "No frame rendered yet.";
    return;
  }
  // An <img src> cannot carry the token: fetch the PNG, then show it from an object URL.
  let png;
  try {
    png = await api("GET", `v1/jobs/${job.id}/frames/${frame.frame}/preview.png`,
                    { as: "blob" });
  } catch (error) {
    view.previewKey = null;  // try again at the next poll
    throw error;
  }
  if (view.previewKey !== key) return;  // another frame was chosen meanwhile
  setPreview(URL.createObjectURL(png));
  image.dataset.frame = frame.frame;
  $("preview-title").textContent = frame.frame === view.chosenFrame
    ? `Frame ${frame.frame}` : "Last rendered frame";
  await image.decode();
  $("preview-caption").textContent = [
    `frame ${frame.frame}`, `${image.naturalWidth}×${image.naturalHeight}`,
    frame.seconds !== null ? `rendered in ${frame.seconds.toFixed(2)} s` : null,
    frame.worker ? `by ${frame.worker}` : null, clock(frame.finished_at),
  ].filter(Boolean).join(" · ");
}

function setPreview(url) {
  const image = $("preview");
  if (view.previewUrl !== null) URL.revokeObjectURL(view.previewUrl);
  view.previewUrl = url;
  if (url === null) {
    image.removeAttribute("src");
    delete image.dataset.frame;
  } else {
    image.src = url;
  }
}

// The frame whose log is shown: the clicked one, else the first with an error, else the last
// rendered, else one running, else the first.
function logFrame(frames) {
  return frames.find((f) => f.frame === view.chosenFrame) ||
    frames.find((f) => f.error) || previewFrame(frames) ||
    frames.find((f) => f.state === "running") || frames[0];
}

async function drawLog(job, frames) {
  const frame = logFrame(frames);
  const key = `${job.id}:${frame.frame}:${frame.state}:${frame.attempt}:${frame.progress}`;
  if (key === view.logKey) return;
  const text = await api("GET", `v1/jobs/${job.id}/frames/${frame.frame}/log`, { as: "text" });
  view.logKey = key;
  $("log-title").textContent = `Log · frame ${frame.frame}`;
  $("log").dataset.frame = frame.frame;
  $("log").textContent = text;
}

// -- submitting a job ------------------------------------------------------------------------

async function submitJob(event) {
  event.preventDefault();
  const form = event.target;
  const message = $("submit-message");
  message.classList.remove("problem");
  message.textContent = "";
  const data = new FormData(form);
  const file = data.get("file");
  try {
    let scene = data.get("scene").trim();
    if (file && file.size > 0) {
      message.textContent = `uploading ${file.name}…`;
      scene = (await api("POST", `v1/scenes?filename=${encodeURIComponent(file.name)}`,
                         { body: file })).scene;
    } else if (!scene) {
      throw new ApiError(0, "scene: name a path under the server's --scene-root or choose a file");
    }
    const request = {
      scene, frames: data.get("frames").trim(), shadows: data.get("shadows") === "on",
      spp: integer(data, "spp"), priority: integer(data, "priority"),
      paused: data.get("paused") === "on",
    };
    const width = integer(data, "width");
    const height = integer(data, "height");
    if (width !== null || height !== null) request.resolution = [width, height];
    const job = await api("POST", "v1/jobs", { json: request });
    message.textContent = `job ${job.id} submitted${job.paused ? " on hold" : ""}: ` +
      `${job.frames.total} frames`;
    form.elements.file.value = "";
    select(job.id);
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) showProblem(error);
    message.classList.add("problem");
    message.textContent = error.message;
  }
}

// A number field as an integer, or null when empty; the API names the field if it is wrong.
function integer(data, name) {
  const text = String(data.get(name) ?? "").trim();
  return text === "" ? null : Number(text);
}

// -- small helpers -----------------------------------------------------------------------------

function element(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attributes)) node.setAttribute(name, value);
  node.append(...children);
  return node;
}

// An uploaded scene's id is its sha256: shown short, as git shows commits.
function sceneLabel(scene) {
  return /^[0-9a-f]{64}$/.test(scene) ? `upload ${scene.slice(0, 10)}` : scene;
}

function setBadge(badge, state) {
  badge.className = `badge ${state}`;
  badge.textContent = state;
}

// Seconds since the epoch as local hh:mm:ss.
function clock(seconds) {
  return new Date(seconds * 1000).toLocaleTimeString([], { hour12: false });
}

function ago(seconds) {
  const age = Math.max(0, Date.now() / 1000 - seconds);
  if (age < 60) return `${Math.floor(age)} s ago`;
  if (age < 3600) return `${Math.floor(age / 60)} min ago`;
  if (age < 86400) return `${Math.floor(age / 3600)} h ago`;
  return new Date(seconds * 1000).toLocaleDateString();
}

function start() {
  $("token").value = localStorage.getItem(TOKEN_KEY) || "";
  $("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    const token = $("token").value.trim();
    if (token) localStorage.setItem(TOKEN_KEY, token);
    else localStorage.removeItem(TOKEN_KEY);
    refresh().catch(showProblem);
  });
  $("submit-form").addEventListener("submit", submitJob);
  const linked = /^#job=(\d+)$/.exec(location.hash);
  if (linked) select(Number(linked[1]));
  fetch("healthz").then((r) => r.json())
    .then((health) => { $("version").textContent = `v${health.version}`; })
    .catch((error) => showProblem(error));
  poll();
}

start();
