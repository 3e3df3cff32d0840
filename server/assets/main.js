// The fleetmap viewer: fetches the map, grid and statuses, redraws on every event from
// /api/v1/events (EventSource reconnects by itself; nothing polls the server).

import { Camera } from "./camera.js";
import { drawScene, ROBOT_PALETTE } from "./draw.js";
import { formatLength, scaleBar } from "./geometry.js";
import { renderFleet, renderRobots } from "./panel.js";

/** Most points kept per robot trajectory. */
const TRAJECTORY_POINTS = 4000;
/** A pose is added to a trajectory when it moved at least this far [m]. */
const TRAJECTORY_STEP_M = 0.02;
/** Robot statuses and server stats are refetched at most this often [ms]. */
const STATUS_INTERVAL_MS = 1000;
/** The map is refetched at most this often [ms]. */
const MAP_INTERVAL_MS = 150;

const $ = (id) => document.getElementById(id);
const canvas = $("map");
const ctx = canvas.getContext("2d");
const camera = new Camera();

const state = {
  map: null,
  mapEtag: null,
  grid: null, // {bitmap, bounds, version, etag}
  statuses: new Map(),
  stats: null,
  live: new Map(),
  trajectories: new Map(),
  colours: new Map(),
  hidden: new Set(),
  userMoved: false, // once the user pans or zooms, the view stops following the data
  frames: 0,
};

/** Where this tab keeps the read token (see `readToken`). */
const TOKEN_KEY = "fleetmap-read-token";

/** The read token of a server that needs one (`[http_security] read_token`): taken from the
 * page's fragment, `/#token=…` (a fragment is never sent to the server, so the token stays out
 * of its logs), removed from the address bar, and kept in this tab's sessionStorage. */
function readToken() {
  const fromFragment = new URLSearchParams(location.hash.slice(1)).get("token");
  if (fromFragment) {
    sessionStorage.setItem(TOKEN_KEY, fromFragment);
    history.replaceState(null, "", location.pathname + location.search);
  }
  return sessionStorage.getItem(TOKEN_KEY);
}
const token = readToken();

/** `fetch` of an API URL, uncached, with the read token's `Authorization` header if there is
 * one. */
function api(url, options = {}) {
  const headers = { ...(options.headers ?? {}) };
  if (token) headers.Authorization = `Bearer ${token}`;
  return fetch(url, { cache: "no-store", ...options, headers });
}

/** Shows that the server refused the viewer's token (or its lack of one). */
function showUnauthorized() {
  const stream = $("stream");
  stream.textContent = token ? "read token refused" : "this server needs a read token: open /#token=…";
  stream.className = "bad";
}

function colourOf(id) {
  if (!state.colours.has(id)) state.colours.set(id, ROBOT_PALETTE[state.colours.size % ROBOT_PALETTE.length]);
  return state.colours.get(id);
}

const layers = () => ({
  grid: $("layer-grid").checked,
  landmarks: $("layer-landmarks").checked,
  trajectories: $("layer-trajectories").checked,
  hidden: state.hidden,
});

/** `fn` run at most once at a time and at most every `intervalMs`; calls while it runs coalesce. */
function coalesced(fn, intervalMs) {
  let running = false;
  let again = false;
  let last = -Infinity;
  const run = async () => {
    if (running) {
      again = true;
      return;
    }
    running = true;
    try {
      const wait = last + intervalMs - performance.now();
      if (wait > 0) await new Promise((resolve) => setTimeout(resolve, wait));
      last = performance.now();
      await fn();
    } catch (error) {
      console.warn(error);
    } finally {
      running = false;
      if (again) {
        again = false;
        run();
      }
    }
  };
  return run;
}

// ---- data -------------------------------------------------------------------------------

async function fetchMap() {
  const headers = state.mapEtag ? { "If-None-Match": state.mapEtag } : {};
  const response = await api("/api/v1/map", { headers });
  if (response.status === 304) return;
  if (response.status === 401) {
    showUnauthorized();
    return;
  }
  if (!response.ok) throw new Error(`/api/v1/map: ${response.status}`);
  const map = await response.json();
  state.mapEtag = response.headers.get("ETag");
  for (const robot of map.robots) {
    const points = state.trajectories.get(robot.id) ?? [];
    const last = points[points.length - 1];
    const [x, y] = robot.pose;
    if (!last || Math.hypot(x - last[0], y - last[1]) >= TRAJECTORY_STEP_M) points.push([x, y]);
    if (points.length > TRAJECTORY_POINTS) points.splice(0, points.length - TRAJECTORY_POINTS);
    state.trajectories.set(robot.id, points);
  }
  state.map = map;
  try {
    await fetchGrid();
  } catch (error) {
    console.warn(error); // the landmarks and robots are still worth drawing
  }
  if (!state.userMoved) fitView();
  refreshStatuses();
  renderPanel();
  requestDraw();
}

/** The grid image for the bounds `/api/v1/grid/meta` reports, requested as exactly that
 * region so that image and placement always agree; revalidated with its ETag. */
async function fetchGrid() {
  const response = await api("/api/v1/grid/meta");
  if (!response.ok) throw new Error(`/api/v1/grid/meta: ${response.status}`);
  const meta = await response.json();
  const info = $("grid-info");
  if (!meta.bounds_m) {
    state.grid = null;
    info.textContent = "(none yet)";
    return;
  }
  const b = meta.bounds_m;
  const same = state.grid && state.grid.version === meta.version
    && ["x0", "y0", "x1", "y1"].every((k) => state.grid.bounds[k] === b[k]);
  if (same) return;
  const url = `/api/v1/grid.png?x0=${b.x0}&y0=${b.y0}&x1=${b.x1}&y1=${b.y1}`;
  const sameRegion = state.grid && ["x0", "y0", "x1", "y1"].every((k) => state.grid.bounds[k] === b[k]);
  const headers = sameRegion && state.grid.etag ? { "If-None-Match": state.grid.etag } : {};
  const image = await api(url, { headers });
  if (image.status === 304) {
    state.grid.version = meta.version;
    return;
  }
  if (image.status === 404) {
    state.grid = null;
    return;
  }
  if (!image.ok) throw new Error(`${url}: ${image.status}`);
  const bitmap = await createImageBitmap(await image.blob());
  state.grid = { bitmap, bounds: { ...b }, version: meta.version, etag: image.headers.get("ETag") };
  info.textContent = `(${bitmap.width}×${bitmap.height} px, ${meta.resolution_m} m)`;
}

async function fetchStatuses() {
  if (!state.map) return;
  const ids = state.map.robots.map((r) => r.id);
  const [stats, ...statuses] = await Promise.all([
    api("/api/v1/stats").then((r) => (r.ok ? r.json() : null)),
    ...ids.map((id) => api(`/api/v1/robots/${encodeURIComponent(id)}`).then((r) => (r.ok ? r.json() : null))),
  ]);
  const fetched = performance.now();
  state.stats = stats;
  ids.forEach((id, i) => {
    if (statuses[i]) state.statuses.set(id, { ...statuses[i], fetched_ms: fetched });
  });
  renderPanel();
}

async function fetchHealth() {
  const health = $("health");
  try {
    const response = await api("/api/v1/health");
    const body = await response.json();
    health.textContent = body.status;
    health.className = body.status === "ok" ? "ok" : "bad";
  } catch (error) {
    health.textContent = "unreachable";
    health.className = "bad";
  }
}

const refreshMap = coalesced(fetchMap, MAP_INTERVAL_MS);
const refreshStatuses = coalesced(fetchStatuses, STATUS_INTERVAL_MS);

function subscribe() {
  const stream = $("stream");
  // EventSource cannot send headers: the event stream alone takes the token as a parameter.
  const events = new EventSource(token ? `/api/v1/events?access_token=${encodeURIComponent(token)}` : "/api/v1/events");
  events.onopen = () => {
    stream.textContent = "connected";
    stream.className = "ok";
    fetchHealth();
  };
  events.onerror = () => {
    stream.textContent = events.readyState === EventSource.CLOSED ? "closed" : "reconnecting";
    stream.className = "bad";
    fetchHealth();
    // A refused stream is closed for good (EventSource does not retry a 401): say why.
    if (events.readyState === EventSource.CLOSED) api("/api/v1/stats").then((r) => r.status === 401 && showUnauthorized());
  };
  events.onmessage = (message) => {
    const event = JSON.parse(message.data);
    if (event.type === "map") {
      $("version").textContent = String(event.version);
      refreshMap();
    } else if (event.type === "robot_joined") {
      state.live.set(event.id, true);
      refreshMap();
      renderPanel();
    } else if (event.type === "robot_left") {
      state.live.set(event.id, false);
      renderPanel();
    } else if (event.type === "alignment") {
      // The map moves the robot between its own layer and the world frame.
      refreshMap();
      refreshStatuses();
    }
  };
}

// ---- view -------------------------------------------------------------------------------

function renderPanel() {
  const robots = state.map ? state.map.robots : [];
  renderRobots($("robots"), robots, state.statuses, state.live, colourOf, state.hidden, (id, visible) => {
    if (visible) state.hidden.delete(id); else state.hidden.add(id);
    requestDraw();
  }, performance.now());
  renderFleet($("fleet"), state.map, state.statuses, state.live, state.stats);
}

/** Fits the view to everything there is: grid, landmarks, robots. */
function fitView() {
  const xs = [];
  const ys = [];
  if (state.grid) {
    xs.push(state.grid.bounds.x0, state.grid.bounds.x1);
    ys.push(state.grid.bounds.y0, state.grid.bounds.y1);
  }
  for (const l of state.map?.landmarks ?? []) {
    xs.push(l.x);
    ys.push(l.y);
  }
  for (const r of state.map?.robots ?? []) {
    xs.push(r.pose[0]);
    ys.push(r.pose[1]);
  }
  if (xs.length === 0) return;
  camera.fit([Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)]);
  requestDraw();
}

let drawPending = false;
function requestDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(draw);
}

function draw() {
  drawPending = false;
  const scene = {
    grid: state.grid,
    landmarks: state.map?.landmarks ?? [],
    robots: state.map?.robots ?? [],
    trajectories: state.trajectories,
  };
  const drawn = drawScene(ctx, camera, scene, layers(), colourOf);
  const bar = scaleBar(camera.scale);
  $("scale-bar").style.width = `${bar.px}px`;
  $("scale-label").textContent = formatLength(bar.meters);

  // For people and for the browser test: what the last frame showed.
  state.frames += 1;
  const status = $("status");
  status.dataset.robots = String($("robots").children.length);
  status.dataset.landmarks = String(drawn.landmarks);
  status.dataset.version = String(state.map?.version ?? 0);
  status.dataset.grid = drawn.grid ? `${state.grid.bitmap.width}x${state.grid.bitmap.height}` : "none";
  status.dataset.drawn = String(state.frames);
  status.textContent =
    `version ${status.dataset.version}: ${drawn.robots} robots, ${drawn.landmarks} landmarks drawn`;
}

function resize() {
  const dpr = window.devicePixelRatio || 1;
  const { width, height } = canvas.getBoundingClientRect();
  canvas.width = Math.round(width * dpr);
  canvas.height = Math.round(height * dpr);
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  camera.resize(width, height);
  if (!state.userMoved) fitView();
  requestDraw();
}

function showCursor(event) {
  const [x, y] = camera.toWorld(event.offsetX, event.offsetY);
  $("cursor").textContent = `x ${x.toFixed(2)} m, y ${y.toFixed(2)} m`;
}

function bindInput() {
  let drag = null;
  canvas.addEventListener("pointerdown", (event) => {
    drag = { x: event.clientX, y: event.clientY };
    canvas.setPointerCapture(event.pointerId);
    canvas.classList.add("dragging");
  });
  canvas.addEventListener("pointermove", (event) => {
    showCursor(event);
    if (!drag) return;
    camera.panBy(event.clientX - drag.x, event.clientY - drag.y);
    drag = { x: event.clientX, y: event.clientY };
    state.userMoved = true;
    requestDraw();
  });
  const endDrag = () => {
    drag = null;
    canvas.classList.remove("dragging");
  };
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);
  canvas.addEventListener("wheel", (event) => {
    event.preventDefault();
    camera.zoomAt(event.offsetX, event.offsetY, Math.exp(-event.deltaY * 0.0015));
    state.userMoved = true;
    showCursor(event);
    requestDraw();
  }, { passive: false });
  $("fit").addEventListener("click", () => {
    state.userMoved = false;
    fitView();
  });
  for (const id of ["layer-grid", "layer-landmarks", "layer-trajectories"]) {
    $(id).addEventListener("change", requestDraw);
  }
  new ResizeObserver(resize).observe(canvas);
}

bindInput();
resize();
fetchHealth();
refreshMap();
subscribe();
// Message ages grow between fetches: re-render the panel (locally, no request) each second.
setInterval(renderPanel, 1000);
