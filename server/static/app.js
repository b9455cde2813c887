// The periscope web page: submit a job, follow it, show its result, list recent jobs.
// Plain JavaScript against the /v1 API; no build step.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { files: [], current: null, timer: null };

function authHeaders() {
  const key = $("api-key").value.trim();
  if (key) sessionStorage.setItem("periscope-api-key", key);
  return key ? { Authorization: "Bearer " + key } : {};
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try {
      const body = await response.json();
      message = body.message + " [" + body.code + "]";
    } catch (e) { /* not JSON */ }
    throw new Error(message);
  }
  return response;
}

// Images need the key too: fetch them and show them from blobs.
async function showImage(img, path) {
  const response = await api(path);
  const blob = await response.blob();
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(blob);
}

// Downloads need the key too: fetch the file, then save it from a blob.
async function download(event) {
  event.preventDefault();
  const link = event.currentTarget;
  try {
    const blob = await (await api(link.getAttribute("href"))).blob();
    const save = document.createElement("a");
    save.href = URL.createObjectURL(blob);
    save.download = link.dataset.name;
    save.click();
    setTimeout(() => URL.revokeObjectURL(save.href), 10000);
  } catch (e) {
    $("job-error").textContent = e.message;
  }
}

async function loadPresets() {
  try {
    const body = await (await api("/v1/presets")).json();
    $("preset").replaceChildren(...body.presets.map((p) => {
      const option = document.createElement("option");
      option.value = p.name;
      option.textContent = `${p.name} (wall ${p.wall_shape.join("×")}, scene ${p.scene_shape.join("×")})`;
      return option;
    }));
  } catch (e) {
    $("form-error").textContent = "Cannot list presets: " + e.message;
  }
}

function setCaptures(files) {
  state.files = Array.from(files);
  $("capture-list").replaceChildren(...state.files.map((f) => {
    const li = document.createElement("li");
    li.textContent = `${f.name} (${(f.size / 1024).toFixed(1)} KiB)`;
    return li;
  }));
}

function setupDropZone() {
  const zone = $("drop-zone");
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    setCaptures(e.dataTransfer.files);
  });
  $("captures").addEventListener("change", (e) => setCaptures(e.target.files));
}

async function submitJob(event) {
  event.preventDefault();
  $("form-error").textContent = "";
  if (!state.files.length) {
    $("form-error").textContent = "Choose or drop at least one capture file.";
    return;
  }
  const form = new FormData();
  for (const f of state.files) form.append("captures", f, f.name);
  for (const f of $("flat-field").files) form.append("flat_field", f, f.name);
  const kind = document.querySelector("input[name=setup-kind]:checked").value;
  if (kind === "file") {
    const setup = $("setup-file").files[0];
    if (!setup) {
      $("form-error").textContent = "Choose a setup TOML file, or pick a preset.";
      return;
    }
    form.append("setup", setup, setup.name);
    for (const m of $("meshes").files) form.append("meshes", m, m.name);
  } else {
    form.append("preset", $("preset").value);
  }
  if ($("occluder").value.trim()) form.append("occluder", $("occluder").value.trim());
  if ($("lambda").value.trim()) form.append("lambda", $("lambda").value.trim());
  if ($("difference-scale").value.trim()) form.append("difference_scale", $("difference-scale").value.trim());
  if ($("ensemble").checked) form.append("ensemble", "true");
  $("submit").disabled = true;
  try {
    const job = await (await api("/v1/jobs", { method: "POST", body: form })).json();
    follow(job.id);
    refreshJobs();
  } catch (e) {
    $("form-error").textContent = e.message;
  } finally {
    $("submit").disabled = false;
  }
}

function follow(id) {
  clearTimeout(state.timer);
  state.current = id;
  $("job-panel").hidden = false;
  $("job-result").hidden = true;
  $("job-error").textContent = "";
  showWarnings([]);
  $("job-id").textContent = id;
  poll();
}

async function poll() {
  const id = state.current;
  let job;
  try {
    job = await (await api(`/v1/jobs/${id}`)).json();
  } catch (e) {
    $("job-error").textContent = e.message;
    return;
  }
  if (id !== state.current) return;
  $("job-state").textContent = job.state;
  $("job-state").className = "state-" + job.state;
  $("job-stage").textContent = job.progress.stage ? `(${job.progress.stage})` : "";
  $("job-progress").value = job.progress.percent;
  if (job.state === "succeeded") {
    await showResult(job);
    refreshJobs();
  } else if (job.state === "failed" || job.state === "cancelled") {
    $("job-error").textContent = job.error ? `${job.error.message} [${job.error.code}]` : job.state;
    refreshJobs();
  } else {
    state.timer = setTimeout(poll, 500);
  }
}

async function showResult(job) {
  const base = `/v1/jobs/${job.id}`;
  $("occluder-position").textContent = job.occluder_position.map((v) => v.toFixed(4)).join(", ");
  const sigma = job.occluder_sigma_cm;
  $("occluder-sigma").textContent = sigma ? `(σ ${sigma.map((v) => v.toFixed(2)).join(", ")} cm)` : "";
  showWarnings(job.warnings || []);
  $("link-result").href = base + "/result";
  $("link-npy").href = base + "/scene.npy";
  $("link-report").href = base + "/report.png";
  $("job-result").hidden = false;
  await Promise.all([
    showImage($("measurement-img"), base + "/measurement.png"),
    showImage($("scene-img"), base + "/scene.png"),
    showImage($("report-img"), base + "/report.png"),
  ]);
}

// Whatever the job warns of (an uncertain position, a saturated capture), one item each.
function showWarnings(warnings) {
  $("job-warnings").replaceChildren(...warnings.map((text) => {
    const li = document.createElement("li");
    li.textContent = "Warning: " + text;
    return li;
  }));
  $("job-warnings").hidden = warnings.length === 0;
}

async function refreshJobs() {
  let body;
  try {
    body = await (await api("/v1/jobs?limit=10")).json();
  } catch (e) {
    return;
  }
  $("jobs-body").replaceChildren(...body.jobs.map((job) => {
    const tr = document.createElement("tr");
    tr.className = "job-row";
    tr.dataset.id = job.id;
    const cells = [
      new Date(job.created_at).toLocaleString(),
      job.setup,
      job.captures.join(", "),
      job.state,
      job.occluder_position ? job.occluder_position.map((v) => v.toFixed(3)).join(", ") : "",
    ];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    tr.children[3].className = "state-" + job.state;
    tr.addEventListener("click", () => follow(job.id));
    return tr;
  }));
}

document.addEventListener("DOMContentLoaded", () => {
  $("api-key").value = sessionStorage.getItem("periscope-api-key") || "";
  setupDropZone();
  $("job-form").addEventListener("submit", submitJob);
  for (const id of ["link-result", "link-npy", "link-report"]) $(id).addEventListener("click", download);
  $("setup-file").addEventListener("change", () => {
    document.querySelector("input[name=setup-kind][value=file]").checked = true;
  });
  loadPresets();
  refreshJobs();
});
