// PRFusion operator console: plain ES module, no build step, no request to any other host.
// It talks to API v1 of the server that served it, with the key kept in this tab's sessionStorage.

const KEY_STORAGE = "prfusion.apiKey";
const WRITE_ROLES = new Set(["operator", "admin"]);
const IMAGE_EXT = new Set(["png", "jpg", "jpeg"]);
const POINTS_EXT = new Set(["bin", "npy", "pcd", "ply"]);
const HEALTH_EVERY_MS = 5000;
const PAGE = 1000;

const $ = (id) => document.getElementById(id);

const state = {
  key: null,
  role: null,
  info: null,
  sections: [],
  section: null,
  places: [],
  selected: null,
  hits: [],
  lastStats: null,
  healthTimer: null,
  enrolRuns: new Map(),
};

// ---------------------------------------------------------------------------- API

class ApiError extends Error {
  constructor(status, title, detail, type) {
    super(detail || title || `HTTP ${status}`);
    this.status = status;
    this.title = title;
    this.detail = detail;
    this.type = type;
  }
  describe() {
    return `${this.status} ${this.title || ""}: ${this.detail || ""}`.trim();
  }
}

async function api(path, { method = "GET", body = undefined, raw = false } = {}) {
  const headers = {};
  if (state.key) headers.Authorization = `Bearer ${state.key}`;
  let response;
  try {
    response = await fetch(path, { method, body, headers });
  } catch (err) {
    throw new ApiError(0, "network error", `the server did not answer (${err.message})`, "network");
  }
  if (!response.ok) {
    let problem = {};
    try {
      problem = await response.json();
    } catch {
      problem = {};
    }
    const detail = typeof problem.detail === "string" ? problem.detail : JSON.stringify(problem.detail ?? "");
    const error = new ApiError(response.status, problem.title || response.statusText, detail, problem.type);
    if (response.status === 401 && state.role) signOut(`Signed out: ${error.describe()}`);
    throw error;
  }
  if (raw) return response;
  if (response.status === 204) return null;
  return response.json();
}

const canWrite = () => WRITE_ROLES.has(state.role);

// ---------------------------------------------------------------------------- sign-in

async function signIn(key, { quiet = false } = {}) {
  state.key = key;
  try {
    const who = await api("/v1/whoami");
    state.role = who.role;
  } catch (err) {
    state.key = null;
    sessionStorage.removeItem(KEY_STORAGE);
    if (!quiet) {
      const what = err.status === 401 || err.status === 403 ? "This key was refused" : "Could not sign in";
      showSignInError(`${what} (${err.describe()}).`);
    }
    return;
  }
  sessionStorage.setItem(KEY_STORAGE, key);
  $("signin").hidden = true;
  $("signin-error").hidden = true;
  $("app").hidden = false;
  $("sign-out").hidden = false;
  const badge = $("role-badge");
  badge.textContent = `role: ${state.role}`;
  badge.hidden = false;
  for (const el of document.querySelectorAll(".operator")) el.hidden = !canWrite();
  map.resize();
  await refreshHealth();
  await refreshSections();
  clearInterval(state.healthTimer);
  state.healthTimer = setInterval(refreshHealth, HEALTH_EVERY_MS);
}

function showSignInError(text) {
  const box = $("signin-error");
  box.textContent = text;
  box.hidden = false;
}

function signOut(message = "") {
  sessionStorage.removeItem(KEY_STORAGE);
  clearInterval(state.healthTimer);
  Object.assign(state, { key: null, role: null, info: null, sections: [], section: null, places: [], hits: [] });
  state.selected = null;
  thumbs.clear();
  $("app").hidden = true;
  $("sign-out").hidden = true;
  $("role-badge").hidden = true;
  $("signin").hidden = false;
  $("api-key").value = "";
  for (const id of ["sections-list", "query-results", "enrol-errors", "health"]) $(id).replaceChildren();
  map.setPlaces([]);
  if (message) showSignInError(message);
}

// ---------------------------------------------------------------------------- thumbnails

const thumbs = {
  urls: new Map(),
  get(placeId) {
    if (!this.urls.has(placeId)) {
      const url = api(`/v1/places/${encodeURIComponent(placeId)}/thumbnail`, { raw: true })
        .then((r) => r.blob())
        .then((b) => URL.createObjectURL(b));
      url.catch(() => this.urls.delete(placeId));
      this.urls.set(placeId, url);
    }
    return this.urls.get(placeId);
  },
  forget(placeId) {
    const url = this.urls.get(placeId);
    this.urls.delete(placeId);
    url?.then((u) => URL.revokeObjectURL(u)).catch(() => {});
  },
  clear() {
    for (const id of [...this.urls.keys()]) this.forget(id);
  },
};

function thumbnailInto(img, note, placeId) {
  img.hidden = true;
  if (note) note.hidden = true;
  thumbs.get(placeId).then(
    (url) => {
      img.src = url;
      img.hidden = false;
    },
    (err) => {
      if (note) {
        note.textContent = err.status === 404 ? err.detail : `no thumbnail: ${err.describe()}`;
        note.hidden = false;
      }
    },
  );
}

// ---------------------------------------------------------------------------- sections and places

async function refreshSections({ keep = true } = {}) {
  let answer;
  try {
    answer = await api("/v1/sections");
  } catch (err) {
    if (err.status === 503) {
      $("sections-empty").textContent = `The service is still loading (${err.detail}); retrying.`;
      $("sections-empty").hidden = false;
      setTimeout(() => state.role && refreshSections({ keep }), 2000);
    }
    return;
  }
  state.sections = answer.sections;
  const list = $("sections-list");
  list.replaceChildren(
    ...state.sections.map((s) => {
      const li = document.createElement("li");
      li.dataset.section = s.section;
      const name = document.createElement("span");
      name.textContent = s.section;
      const count = document.createElement("span");
      count.className = "count";
      count.textContent = String(s.places);
      li.append(name, count);
      li.addEventListener("click", () => selectSection(s.section));
      return li;
    }),
  );
  $("sections-empty").textContent = "No places enrolled yet.";
  $("sections-empty").hidden = state.sections.length > 0;
  const names = state.sections.map((s) => s.section);
  const target = keep && names.includes(state.section) ? state.section : names[0] ?? null;
  await selectSection(target);
}

async function loadPlaces(section) {
  const places = [];
  let after = null;
  for (;;) {
    const params = new URLSearchParams({ section, limit: String(PAGE) });
    if (after) params.set("after", after);
    const page = await api(`/v1/places?${params}`);
    places.push(...page.places);
    if (!page.next) return places;
    after = page.next;
  }
}

async function selectSection(section) {
  const changed = section !== state.section;
  state.section = section;
  for (const li of $("sections-list").children) li.classList.toggle("selected", li.dataset.section === section);
  $("map-title").textContent = section ? `Map: ${section}` : "Map";
  $("delete-section").disabled = !section;
  if (!section) {
    state.places = [];
    map.setPlaces([]);
    $("map-count").textContent = "";
    showPlace(null);
    return;
  }
  const places = await loadPlaces(section);
  if (state.section !== section) return; // another section was chosen meanwhile
  state.places = places;
  map.setPlaces(places, { fit: changed || map.empty });
  if (changed) map.setHits([]);
  $("map-count").textContent = `${places.length} places`;
  if (state.selected && !places.some((p) => p.place_id === state.selected.place_id)) showPlace(null);
}

function showPlace(place) {
  state.selected = place;
  map.setSelected(place?.place_id ?? null);
  const panel = $("place-panel");
  panel.hidden = !place;
  if (!place) return;
  const fields = [
    ["place_id", place.place_id],
    ["section", place.section],
    ["x, y, z", `${fmt(place.x)}, ${fmt(place.y)}, ${fmt(place.z)} m`],
    ["yaw", `${fmt(place.yaw)} rad`],
    ["rig", place.rig_id ?? "default"],
    ["timestamp", place.timestamp ?? "-"],
    ["tags", Object.entries(place.tags || {}).map(([k, v]) => `${k}=${v}`).join(", ") || "-"],
    ["seq", place.seq],
    ["enrolled", new Date(place.created_at * 1000).toISOString()],
    ["frame sha256", `${place.frame_sha256.slice(0, 16)}…`],
  ];
  fillKv($("place-record"), fields);
  thumbnailInto($("place-thumb"), $("place-thumb-note"), place.place_id);
  $("delete-place").hidden = !canWrite();
}

async function pickPlace(placeId) {
  const known = state.places.find((p) => p.place_id === placeId);
  if (known) return showPlace(known);
  try {
    showPlace(await api(`/v1/places/${encodeURIComponent(placeId)}`));
  } catch (err) {
    showPlace(null);
  }
}

// ---------------------------------------------------------------------------- delete

function confirmDialog(text, okLabel) {
  const dialog = $("confirm");
  $("confirm-text").textContent = text;
  $("confirm-ok").textContent = okLabel;
  return new Promise((resolve) => {
    dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), { once: true });
    dialog.showModal();
  });
}

async function deleteSelectedPlace() {
  const place = state.selected;
  if (!place) return;
  const ok = await confirmDialog(
    `Delete place ${place.place_id} of section ${place.section}? Its descriptor, metadata and thumbnail are removed.`,
    `Delete ${place.place_id}`,
  );
  if (!ok) return;
  try {
    await api(`/v1/places/${encodeURIComponent(place.place_id)}`, { method: "DELETE" });
  } catch (err) {
    alertError(`Could not delete ${place.place_id}: ${err.describe()}`);
    return;
  }
  thumbs.forget(place.place_id);
  state.hits = state.hits.filter((h) => h.place_id !== place.place_id);
  map.setHits(state.hits);
  showPlace(null);
  await refreshSections();
  refreshHealth();
}

async function deleteSection() {
  const section = state.section;
  if (!section) return;
  const count = state.sections.find((s) => s.section === section)?.places ?? state.places.length;
  const ok = await confirmDialog(
    `Delete section ${section} and all its ${count} places? Their descriptors, metadata and thumbnails are removed.`,
    `Delete ${section}`,
  );
  if (!ok) return;
  try {
    await api(`/v1/sections/${encodeURIComponent(section)}`, { method: "DELETE" });
  } catch (err) {
    alertError(`Could not delete section ${section}: ${err.describe()}`);
    return;
  }
  for (const p of state.places) thumbs.forget(p.place_id);
  state.hits = [];
  map.setHits([]);
  showPlace(null);
  await refreshSections({ keep: false });
  refreshHealth();
}

function alertError(text) {
  const box = $("query-error");
  box.textContent = text;
  box.hidden = false;
}

// ---------------------------------------------------------------------------- health

async function refreshHealth() {
  if (!state.role) return;
  const rows = [];
  try {
    const [info, stats] = await Promise.all([api("/v1/info"), api("/v1/stats")]);
    state.info = info;
    const now = performance.now();
    let rate = "-";
    if (state.lastStats) {
      const seconds = (now - state.lastStats.at) / 1000;
      rate = `${((stats.queries.count - state.lastStats.count) / seconds).toFixed(2)}`;
    }
    state.lastStats = { at: now, count: stats.queries.count };
    const q = stats.queries;
    const thumbsOn = info.thumbnails?.enabled;
    rows.push(
      ["status", "ready"],
      ["model", info.model],
      ["descriptor", `${info.descriptor_dim} floats`],
      ["places", String(info.places)],
      ["index", `${info.index_backend ?? "?"} / ${info.index_type ?? "?"}`],
      ["thumbnails", thumbsOn ? `on (${info.thumbnails.count})` : "off"],
      ["storage", info.storage_bytes?.total != null ? bytes(info.storage_bytes.total) : "-"],
      ["queries", `${q.count} (${q.errors} errors)`],
      ["queries/s", `${rate} now · ${q.per_second_since_start.toFixed(3)} since start`],
      ["latency", q.p50_ms == null ? "-" : `p50 ${ms(q.p50_ms)} · p95 ${ms(q.p95_ms)} · mean ${ms(q.mean_ms)}`],
      ["enrolments", `${stats.enrolments.count} requests`],
      ["uptime", `${Math.round(stats.uptime_s)} s`],
    );
  } catch (err) {
    rows.push(["status", err.status === 503 ? `not ready: ${err.detail}` : err.describe()]);
  }
  fillKv($("health"), rows);
}

// ---------------------------------------------------------------------------- query

function classify(file) {
  const ext = file.name.split(".").pop().toLowerCase();
  if (IMAGE_EXT.has(ext)) return "image";
  if (POINTS_EXT.has(ext)) return "points";
  return null;
}

const queryFiles = { image: null, points: null };

async function runQuery(event) {
  event.preventDefault();
  const errorBox = $("query-error");
  errorBox.hidden = true;
  const image = $("query-image").files[0] ?? queryFiles.image;
  const points = $("query-points").files[0] ?? queryFiles.points;
  if (!image && !points) {
    errorBox.textContent = "Choose an image, a point cloud, or both.";
    errorBox.hidden = false;
    return;
  }
  const meta = { k: Number($("query-k").value) || 5 };
  if ($("query-in-section").checked && state.section) meta.section = state.section;
  const form = new FormData();
  if (image) form.append("image", image, image.name);
  if (points) form.append("points", points, points.name);
  form.append("meta", JSON.stringify(meta));
  $("query-submit").disabled = true;
  let answer;
  try {
    answer = await api("/v1/query", { method: "POST", body: form });
  } catch (err) {
    errorBox.textContent = `The server refused the query: ${err.describe()}`;
    errorBox.hidden = false;
    return;
  } finally {
    $("query-submit").disabled = false;
  }
  const t = answer.timing_ms;
  $("query-timing").textContent =
    `server time ${ms(t.total)} (decode ${ms(t.decode)}, descriptor ${ms(t.descriptor)}, search ${ms(t.search)})` +
    ` · ${answer.results.length} matches · local fusion ${answer.lfm ? "on" : "off"}`;
  state.hits = answer.results;
  const top = answer.results[0];
  if (top && top.section !== state.section) await selectSection(top.section);
  map.setHits(state.hits);
  showMatches(image, answer.results);
  refreshHealth();
}

function showMatches(image, results) {
  const box = $("query-results");
  const figures = [];
  const query = document.createElement("figure");
  query.className = "query";
  if (image) {
    const img = document.createElement("img");
    img.alt = "query image";
    img.src = URL.createObjectURL(image);
    query.append(img);
  }
  const cap = document.createElement("figcaption");
  cap.textContent = image ? `query: ${image.name}` : "query (no image)";
  query.append(cap);
  figures.push(query);
  for (const hit of results) {
    const fig = document.createElement("figure");
    fig.className = "match";
    fig.dataset.placeId = hit.place_id;
    fig.dataset.rank = String(hit.rank);
    const img = document.createElement("img");
    img.alt = `thumbnail of ${hit.place_id}`;
    const caption = document.createElement("figcaption");
    const rank = document.createElement("span");
    rank.className = "rank";
    rank.textContent = `#${hit.rank} `;
    const text = document.createElement("span");
    text.className = "match-text";
    text.textContent = `${hit.place_id} · d=${hit.distance.toFixed(4)} · ${hit.section}`;
    caption.append(rank, text);
    fig.append(img, caption);
    fig.addEventListener("click", async () => {
      if (hit.section !== state.section) {
        await selectSection(hit.section);
        map.setHits(state.hits);
      }
      pickPlace(hit.place_id);
    });
    thumbnailInto(img, null, hit.place_id);
    figures.push(fig);
  }
  box.replaceChildren(...figures);
}

function setupDrop() {
  const zone = $("query-drop");
  zone.addEventListener("dragover", (e) => {
    e.preventDefault();
    zone.classList.add("over");
  });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    const names = [];
    for (const file of e.dataTransfer.files) {
      const kind = classify(file);
      if (kind) {
        queryFiles[kind] = file;
        $(kind === "image" ? "query-image" : "query-points").value = "";
        names.push(file.name);
      }
    }
    zone.textContent = names.length ? `Dropped: ${names.join(", ")}` : "Drop a .png/.jpg and/or a .bin/.npy/.pcd/.ply";
  });
  for (const [id, kind] of [["query-image", "image"], ["query-points", "points"]]) {
    $(id).addEventListener("change", () => (queryFiles[kind] = null));
  }
}

// ---------------------------------------------------------------------------- enrol

function splitPath(file) {
  const rel = file.webkitRelativePath || file.name;
  const parts = rel.split("/");
  const name = parts.pop();
  const dot = name.lastIndexOf(".");
  return { parts, name, stem: dot > 0 ? name.slice(0, dot) : name, ext: name.slice(dot + 1).toLowerCase() };
}

function collectRuns(files) {
  const runs = new Map();
  const run = (key) => {
    if (!runs.has(key)) runs.set(key, { key, images: new Map(), points: new Map(), poses: null });
    return runs.get(key);
  };
  for (const file of files) {
    const { parts, name, stem, ext } = splitPath(file);
    const leaf = parts[parts.length - 1];
    const dir = (leaf === "images" || leaf === "points" ? parts.slice(0, -1) : parts).join("/");
    if (name === "poses.csv") run(parts.join("/")).poses = file;
    else if (IMAGE_EXT.has(ext)) run(dir).images.set(stem, file);
    else if (POINTS_EXT.has(ext)) run(dir).points.set(stem, file);
  }
  return [...runs.values()]
    .filter((r) => [...r.images.keys()].some((s) => r.points.has(s)))
    .sort((a, b) => a.key.localeCompare(b.key));
}

async function readPoses(file) {
  const lines = (await file.text()).split(/\r?\n/).filter((l) => l.trim());
  const header = lines.shift()?.split(",").map((h) => h.trim()) ?? [];
  const at = (name) => header.indexOf(name);
  if (["frame", "x", "y"].some((h) => at(h) < 0)) {
    throw new Error(`${file.name}: header must include frame,x,y (got ${header.join(",")})`);
  }
  const poses = new Map();
  for (const [i, line] of lines.entries()) {
    const cells = line.split(",").map((c) => c.trim());
    const frame = /^\d+$/.test(cells[at("frame")]) ? cells[at("frame")].padStart(6, "0") : cells[at("frame")];
    const num = (name) => (at(name) >= 0 ? Number(cells[at(name)]) : 0);
    const pose = { x: num("x"), y: num("y"), z: num("z"), yaw: num("yaw"), t: at("timestamp") >= 0 ? cells[at("timestamp")] : null };
    if (![pose.x, pose.y, pose.z, pose.yaw].every(Number.isFinite)) {
      throw new Error(`${file.name}:${i + 2}: a number is not valid: ${line}`);
    }
    poses.set(frame, pose);
  }
  return poses;
}

function runName(run) {
  return run.key.split("/").filter(Boolean).pop() || "files";
}

async function onEnrolFiles(files) {
  const runs = collectRuns([...files]);
  state.enrolRuns = new Map(runs.map((r) => [r.key, r]));
  const select = $("enrol-run");
  select.replaceChildren(
    ...runs.map((r) => {
      const option = document.createElement("option");
      option.value = r.key;
      option.textContent = `${r.key || "(chosen files)"}: ${[...r.images.keys()].filter((s) => r.points.has(s)).length} pairs`;
      return option;
    }),
  );
  $("enrol-run-label").hidden = runs.length < 2;
  $("enrol-errors").replaceChildren();
  $("enrol-status").textContent = "";
  if (!runs.length) {
    $("enrol-summary").textContent = "No image + point-cloud pair found (images/000000.png beside points/000000.bin).";
    $("enrol-submit").disabled = true;
    $("enrol-positions").hidden = true;
    return;
  }
  await describeRun();
}

async function describeRun() {
  const run = state.enrolRuns.get($("enrol-run").value) ?? [...state.enrolRuns.values()][0];
  if (!run) return;
  const stems = [...run.images.keys()].filter((s) => run.points.has(s)).sort();
  const unpaired = [...run.images.keys(), ...run.points.keys()].filter((s) => !(run.images.has(s) && run.points.has(s)));
  if (!$("enrol-section").value) $("enrol-section").value = runName(run) === "files" ? "" : runName(run);
  run.stems = stems;
  run.poseTable = null;
  let note = `${stems.length} frames`;
  if (unpaired.length) note += `; ${new Set(unpaired).size} files without their pair are skipped`;
  const table = $("enrol-positions");
  if (run.poses) {
    try {
      run.poseTable = await readPoses(run.poses);
      const missing = stems.filter((s) => !run.poseTable.has(s));
      note += `; positions from ${run.poses.name}`;
      if (missing.length) note += ` (${missing.length} frames have no row and are skipped: ${missing.slice(0, 5).join(", ")})`;
    } catch (err) {
      note += `; ${err.message}`;
    }
    table.hidden = true;
  } else {
    note += "; no poses.csv: type each frame's position";
    table.tBodies[0].replaceChildren(
      ...stems.map((stem) => {
        const tr = document.createElement("tr");
        tr.dataset.stem = stem;
        const name = document.createElement("td");
        name.textContent = stem;
        tr.append(name);
        for (const field of ["x", "y", "yaw"]) {
          const td = document.createElement("td");
          const input = document.createElement("input");
          input.type = "number";
          input.step = "any";
          input.name = field;
          input.setAttribute("aria-label", `${field} of ${stem}`);
          td.append(input);
          tr.append(td);
        }
        return tr;
      }),
    );
    table.hidden = false;
  }
  $("enrol-summary").textContent = note;
  $("enrol-submit").disabled = stems.length === 0;
}

function placeIdFor(section, stem) {
  return `${section}-${stem}`.replace(/[^A-Za-z0-9._-]/g, "_").slice(0, 128);
}

function framesToSend(run, section) {
  const frames = [];
  const problems = [];
  for (const stem of run.stems) {
    let pose;
    if (run.poseTable) {
      pose = run.poseTable.get(stem);
      if (!pose) continue;
    } else {
      const row = $("enrol-positions").querySelector(`tr[data-stem="${CSS.escape(stem)}"]`);
      const value = (f) => row.querySelector(`input[name=${f}]`).value;
      pose = { x: Number(value("x")), y: Number(value("y")), z: 0, yaw: Number(value("yaw") || 0), t: null };
      if (value("x") === "" || value("y") === "" || ![pose.x, pose.y, pose.yaw].every(Number.isFinite)) {
        problems.push(`${stem}: type its x and y (metres)`);
        continue;
      }
    }
    const tags = { source: "console", run: runName(run), frame: stem };
    if (pose.t) tags.t = String(pose.t).slice(0, 256);
    frames.push({
      stem,
      image: run.images.get(stem),
      points: run.points.get(stem),
      meta: { place_id: placeIdFor(section, stem), section, x: pose.x, y: pose.y, z: pose.z, yaw: pose.yaw, tags },
    });
  }
  return { frames, problems };
}

function chunk(frames) {
  const limits = state.info?.limits ?? {};
  const maxBatch = limits.max_batch ?? 64;
  const budget = (limits.max_body_bytes ?? 32 * 1024 * 1024) * 0.9;
  const chunks = [];
  let current = [];
  let size = 0;
  for (const frame of frames) {
    const bytes = frame.image.size + frame.points.size + 2048;
    if (current.length && (current.length >= maxBatch || size + bytes > budget)) {
      chunks.push(current);
      current = [];
      size = 0;
    }
    current.push(frame);
    size += bytes;
  }
  if (current.length) chunks.push(current);
  return chunks;
}

function frameForm(frames) {
  const form = new FormData();
  for (const f of frames) {
    form.append("image", f.image, f.image.name);
    form.append("points", f.points, f.points.name);
    form.append("meta", JSON.stringify(f.meta));
  }
  return form;
}

async function runEnrol(event) {
  event.preventDefault();
  const run = state.enrolRuns.get($("enrol-run").value) ?? [...state.enrolRuns.values()][0];
  const section = $("enrol-section").value.trim();
  const errors = $("enrol-errors");
  errors.replaceChildren();
  const status = $("enrol-status");
  if (!run || !section) {
    status.textContent = "Choose files and name the section first.";
    return;
  }
  const { frames, problems } = framesToSend(run, section);
  for (const p of problems) addError(p);
  if (problems.length) {
    status.textContent = `Nothing was sent: ${problems.length} frames need a position.`;
    return;
  }
  const progress = $("enrol-progress");
  progress.max = frames.length;
  progress.value = 0;
  progress.hidden = false;
  $("enrol-submit").disabled = true;
  const replace = $("enrol-replace").checked ? "?replace=true" : "";
  const counts = { created: 0, unchanged: 0, replaced: 0 };
  let failed = 0;
  let stopped = null;
  for (const part of chunk(frames)) {
    status.textContent = `Enrolling ${progress.value + 1}–${progress.value + part.length} of ${frames.length}…`;
    try {
      const answer = await api(`/v1/places/batch${replace}`, { method: "POST", body: frameForm(part) });
      for (const p of answer.places) counts[p.status] = (counts[p.status] ?? 0) + 1;
    } catch (err) {
      if (err.status !== 422 && err.status !== 409) {
        stopped = err;
        break;
      }
      // The batch is all-or-nothing and stored nothing: send its frames one by one to find the bad ones.
      for (const frame of part) {
        try {
          const one = new FormData();
          one.append("image", frame.image, frame.image.name);
          one.append("points", frame.points, frame.points.name);
          one.append("meta", JSON.stringify(frame.meta));
          const answer = await api(`/v1/places${replace}`, { method: "POST", body: one });
          counts[answer.status] = (counts[answer.status] ?? 0) + 1;
        } catch (oneErr) {
          if (oneErr.status !== 422 && oneErr.status !== 409) {
            stopped = oneErr;
            break;
          }
          failed += 1;
          addError(`${frame.stem} (${frame.image.name} + ${frame.points.name}): ${oneErr.describe()}`);
        }
      }
      if (stopped) break;
    }
    progress.value += part.length;
  }
  const enrolled = counts.created + counts.unchanged + counts.replaced;
  let text = `Enrolled ${enrolled} of ${frames.length} frames into section ${section} (${counts.created} new, ${counts.unchanged} already there, ${counts.replaced} replaced).`;
  if (failed) text += ` ${failed} frames were refused and not enrolled (listed below).`;
  if (stopped) {
    text += ` Stopped: ${stopped.describe()}; the ${frames.length - enrolled - failed} frames after that were not enrolled.`;
  }
  status.textContent = text;
  $("enrol-submit").disabled = false;
  for (const f of frames) thumbs.forget(f.meta.place_id);
  await refreshSections({ keep: false });
  if (enrolled) await selectSection(section);
  refreshHealth();
}

function addError(text) {
  const li = document.createElement("li");
  li.textContent = text;
  $("enrol-errors").append(li);
}

// ---------------------------------------------------------------------------- map

class PlaceMap {
  constructor(canvas, onPick) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.onPick = onPick;
    this.places = [];
    this.xs = new Float64Array(0);
    this.ys = new Float64Array(0);
    this.hits = [];
    this.selected = null;
    this.cx = 0;
    this.cy = 0;
    this.scale = 1;
    this.pending = false;
    this.drag = null;
    new ResizeObserver(() => this.resize()).observe(canvas);
    canvas.addEventListener("pointerdown", (e) => this.down(e));
    canvas.addEventListener("pointermove", (e) => this.move(e));
    canvas.addEventListener("pointerup", (e) => this.up(e));
    canvas.addEventListener("wheel", (e) => this.wheel(e), { passive: false });
  }

  get empty() {
    return this.places.length === 0;
  }

  setPlaces(places, { fit = true } = {}) {
    this.places = places;
    this.xs = Float64Array.from(places, (p) => p.x);
    this.ys = Float64Array.from(places, (p) => p.y);
    this.canvas.dataset.places = String(places.length);
    if (fit) this.fit();
    this.redraw();
  }

  setHits(hits) {
    this.hits = hits.filter((h) => h.section === state.section);
    this.canvas.dataset.hits = String(this.hits.length);
    this.redraw();
  }

  setSelected(placeId) {
    this.selected = placeId;
    this.redraw();
  }

  resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
    if (w !== this.canvas.width || h !== this.canvas.height) {
      this.canvas.width = w;
      this.canvas.height = h;
      if (this.needsFit) this.fit();
    }
    this.redraw();
  }

  fit() {
    const n = this.places.length;
    if (!n) {
      this.cx = this.cy = 0;
      this.scale = 1;
      return;
    }
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (let i = 0; i < n; i++) {
      x0 = Math.min(x0, this.xs[i]);
      x1 = Math.max(x1, this.xs[i]);
      y0 = Math.min(y0, this.ys[i]);
      y1 = Math.max(y1, this.ys[i]);
    }
    const { width, height } = this.canvas;
    this.needsFit = this.canvas.clientWidth < 2; // hidden: fit again once it has a size
    const pad = 40 * (window.devicePixelRatio || 1);
    this.cx = (x0 + x1) / 2;
    this.cy = (y0 + y1) / 2;
    const spanX = Math.max(x1 - x0, 1);
    const spanY = Math.max(y1 - y0, 1);
    this.scale = Math.min((width - 2 * pad) / spanX, (height - 2 * pad) / spanY);
    if (!Number.isFinite(this.scale) || this.scale <= 0) this.scale = 1;
    this.redraw();
  }

  // world (m) -> canvas pixels; y points up on the map
  toScreen(x, y) {
    return [(x - this.cx) * this.scale + this.canvas.width / 2, this.canvas.height / 2 - (y - this.cy) * this.scale];
  }

  toWorld(px, py) {
    return [(px - this.canvas.width / 2) / this.scale + this.cx, this.cy - (py - this.canvas.height / 2) / this.scale];
  }

  // the place's position in CSS pixels relative to the canvas (for automation and tests)
  cssPositionOf(placeId) {
    const place = this.places.find((p) => p.place_id === placeId);
    if (!place) return null;
    const dpr = window.devicePixelRatio || 1;
    const [x, y] = this.toScreen(place.x, place.y);
    return { x: x / dpr, y: y / dpr };
  }

  eventPoint(e) {
    const rect = this.canvas.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    return [(e.clientX - rect.left) * dpr, (e.clientY - rect.top) * dpr];
  }

  down(e) {
    this.canvas.setPointerCapture(e.pointerId);
    const [px, py] = this.eventPoint(e);
    this.drag = { px, py, cx: this.cx, cy: this.cy, moved: false };
  }

  move(e) {
    if (!this.drag) return;
    const [px, py] = this.eventPoint(e);
    const dx = px - this.drag.px;
    const dy = py - this.drag.py;
    if (Math.hypot(dx, dy) > 4) {
      this.drag.moved = true;
      this.canvas.classList.add("dragging");
    }
    if (this.drag.moved) {
      this.cx = this.drag.cx - dx / this.scale;
      this.cy = this.drag.cy + dy / this.scale;
      this.redraw();
    }
  }

  up(e) {
    const drag = this.drag;
    this.drag = null;
    this.canvas.classList.remove("dragging");
    if (!drag || drag.moved) return;
    const [px, py] = this.eventPoint(e);
    const radius = 10 * (window.devicePixelRatio || 1);
    let best = -1;
    let bestD = radius * radius;
    for (let i = 0; i < this.places.length; i++) {
      const [sx, sy] = this.toScreen(this.xs[i], this.ys[i]);
      const d = (sx - px) ** 2 + (sy - py) ** 2;
      if (d <= bestD) {
        bestD = d;
        best = i;
      }
    }
    if (best >= 0) this.onPick(this.places[best]);
  }

  wheel(e) {
    e.preventDefault();
    const [px, py] = this.eventPoint(e);
    const [wx, wy] = this.toWorld(px, py);
    const factor = Math.exp(-e.deltaY * 0.0015);
    this.scale = Math.min(Math.max(this.scale * factor, 1e-4), 1e5);
    // keep the world point under the cursor where it is
    this.cx = wx - (px - this.canvas.width / 2) / this.scale;
    this.cy = wy + (py - this.canvas.height / 2) / this.scale;
    this.redraw();
  }

  redraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.draw();
    });
  }

  draw() {
    const { ctx, canvas } = this;
    const dpr = window.devicePixelRatio || 1;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    this.drawScale(dpr);
    const size = Math.max(2, Math.min(6, Math.round(3 * dpr)));
    const half = size / 2;
    ctx.fillStyle = "#3b6ea5";
    const w = canvas.width;
    const h = canvas.height;
    // inlined toScreen: no allocation per place, so tens of thousands redraw within a frame
    const { xs, ys, scale, cx, cy } = this;
    const ox = w / 2 - half;
    const oy = h / 2 - half;
    ctx.beginPath();
    for (let i = 0; i < xs.length; i++) {
      const sx = (xs[i] - cx) * scale + ox;
      const sy = oy - (ys[i] - cy) * scale;
      if (sx < -size || sy < -size || sx > w || sy > h) continue;
      ctx.rect(sx, sy, size, size);
    }
    ctx.fill();
    ctx.font = `${Math.round(11 * dpr)}px system-ui, sans-serif`;
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    for (const hit of [...this.hits].reverse()) {
      const [sx, sy] = this.toScreen(hit.x, hit.y);
      const r = (hit.rank === 1 ? 10 : 8) * dpr;
      ctx.beginPath();
      ctx.arc(sx, sy, r, 0, 2 * Math.PI);
      ctx.fillStyle = hit.rank === 1 ? "#e63946" : "rgba(230, 57, 70, 0.75)";
      ctx.fill();
      ctx.fillStyle = "#fff";
      ctx.fillText(String(hit.rank), sx, sy + 0.5);
    }
    const selected = this.selected && this.places.find((p) => p.place_id === this.selected);
    if (selected) {
      const [sx, sy] = this.toScreen(selected.x, selected.y);
      ctx.beginPath();
      ctx.arc(sx, sy, 13 * dpr, 0, 2 * Math.PI);
      ctx.strokeStyle = "#1b1f24";
      ctx.lineWidth = 2 * dpr;
      ctx.stroke();
    }
  }

  drawScale(dpr) {
    const { ctx, canvas } = this;
    const target = 100 * dpr; // about 100 CSS px
    const metres = target / this.scale;
    const step = 10 ** Math.floor(Math.log10(metres));
    const nice = [1, 2, 5, 10].map((m) => m * step).find((m) => m >= metres / 1.5) ?? step;
    const length = nice * this.scale;
    const x = 12 * dpr;
    const y = canvas.height - 12 * dpr;
    ctx.strokeStyle = "#5b6570";
    ctx.lineWidth = 2 * dpr;
    ctx.beginPath();
    ctx.moveTo(x, y);
    ctx.lineTo(x + length, y);
    ctx.stroke();
    ctx.fillStyle = "#5b6570";
    ctx.font = `${Math.round(11 * dpr)}px system-ui, sans-serif`;
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    ctx.fillText(`${nice >= 1 ? nice : nice.toPrecision(1)} m`, x, y - 4 * dpr);
  }
}

// ---------------------------------------------------------------------------- helpers

function fillKv(dl, rows) {
  dl.replaceChildren(
    ...rows.flatMap(([k, v]) => {
      const dt = document.createElement("dt");
      dt.textContent = k;
      const dd = document.createElement("dd");
      dd.textContent = String(v);
      dd.dataset.key = k;
      return [dt, dd];
    }),
  );
}

const fmt = (v) => (Number.isFinite(v) ? v.toFixed(2) : String(v));
const ms = (v) => (v == null ? "-" : `${Number(v).toFixed(1)} ms`);

function bytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 ** 2) return `${(n / 1024).toFixed(1)} KiB`;
  if (n < 1024 ** 3) return `${(n / 1024 ** 2).toFixed(1)} MiB`;
  return `${(n / 1024 ** 3).toFixed(2)} GiB`;
}

// ---------------------------------------------------------------------------- wiring

const map = new PlaceMap($("map"), (place) => showPlace(place));
window.prfusionConsole = { map, state }; // for automation (the browser tests) and the curious

$("signin-form").addEventListener("submit", (e) => {
  e.preventDefault();
  const key = $("api-key").value.trim();
  if (key) signIn(key);
});
$("sign-out").addEventListener("click", () => signOut());
$("map-fit").addEventListener("click", () => map.fit());
$("delete-place").addEventListener("click", deleteSelectedPlace);
$("delete-section").addEventListener("click", deleteSection);
$("query-form").addEventListener("submit", runQuery);
$("enrol-form").addEventListener("submit", runEnrol);
$("enrol-folder").addEventListener("change", (e) => onEnrolFiles(e.target.files));
$("enrol-files").addEventListener("change", (e) => onEnrolFiles(e.target.files));
$("enrol-run").addEventListener("change", describeRun);
setupDrop();

const saved = sessionStorage.getItem(KEY_STORAGE);
if (saved) signIn(saved, { quiet: true });
