// sofastslam live dashboard, evaluations: the upload form, the jobs with their progress
// (/v1/evaluations/{id}/events), and a succeeded job's report (a summary like `sofastslam evaluate`'s,
// every scalar field, the plots). Loaded after dashboard.js (el, fmt, deg). See docs/dashboard.md.
"use strict";

const jobRows = new Map(); // job id -> tr
const jobStreams = new Map(); // job id -> EventSource

function jobRow(job) {
  let tr = jobRows.get(job.id);
  if (!tr) {
    tr = el("tr", {"data-job": job.id});
    for (const c of ["id", "source", "created", "status", "progress", "message", "actions"]) tr.appendChild(el("td", {"data-col": c}));
    const body = document.querySelector("#jobs tbody");
    body.insertBefore(tr, body.firstChild);
    jobRows.set(job.id, tr);
  }
  const cell = (c) => tr.querySelector(`[data-col="${c}"]`);
  cell("id").textContent = job.id.slice(0, 8);
  cell("id").title = job.id;
  cell("source").textContent = job.source;
  cell("created").textContent = (job.created_at || "").replace("T", " ").slice(0, 19);
  cell("status").textContent = job.status;
  tr.dataset.status = job.status;
  const prog = el("progress", {"max": "1", "value": String(job.progress)});
  cell("progress").replaceChildren(prog, document.createTextNode(` ${Math.round(job.progress * 100)} %`));
  cell("message").textContent = job.error || job.message || "";
  const actions = cell("actions");
  actions.replaceChildren();
  if (job.status === "succeeded") {
    const show = el("button", {"type": "button", "class": "show-report"}, "report");
    show.onclick = () => showReport(job);
    actions.appendChild(show);
  }
  const del = el("button", {"type": "button", "class": "delete-job"},
                 ["queued", "running"].includes(job.status) ? "cancel" : "delete");
  del.onclick = () => deleteJob(job.id);
  actions.appendChild(del);
  return tr;
}

function authHeaders() {
  const t = document.getElementById("upload-token").value.trim();
  return t ? {"Authorization": `Bearer ${t}`} : {};
}

async function deleteJob(id) {
  const r = await fetch(`/v1/evaluations/${id}`, {method: "DELETE", headers: authHeaders()});
  const body = await r.json().catch(() => ({}));
  if (r.status === 200 && ["succeeded", "failed", "cancelled"].includes(body.status) && !jobStreams.has(id)) {
    const tr = jobRows.get(id);
    if (tr && tr.dataset.status === body.status) { tr.remove(); jobRows.delete(id); return; }
  }
  if (r.ok) { jobRow(body); follow(id); } else { document.getElementById("upload-error").textContent = body.detail || r.statusText; }
}

function follow(id) {
  if (jobStreams.has(id)) return;
  const es = new EventSource(`/v1/evaluations/${id}/events`);
  jobStreams.set(id, es);
  const done = (ev) => {
    const job = JSON.parse(ev.data);
    jobRow(job);
    es.close();
    jobStreams.delete(id);
    if (job.status === "succeeded") showReport(job);
  };
  es.addEventListener("progress", (ev) => jobRow(JSON.parse(ev.data)));
  for (const k of ["succeeded", "failed", "cancelled"]) es.addEventListener(k, done);
  es.onerror = () => { es.close(); jobStreams.delete(id); };
}

function flatten(report) {
  const rows = [];
  for (const [k, v] of Object.entries(report)) {
    if (typeof v === "number" || typeof v === "string" || typeof v === "boolean") rows.push([k, v]);
    else if (v && typeof v === "object" && !Array.isArray(v)) {
      for (const [k2, v2] of Object.entries(v)) {
        if (typeof v2 === "number" || typeof v2 === "string" || typeof v2 === "boolean") rows.push([`${k}.${k2}`, v2]);
      }
    }
  }
  return rows.slice(0, 80);
}

// the summary of `sofastslam evaluate` (clients/score_report.py): the estimates against truth and each other
const TRUTH_ROWS = [["filter", "filter_vs_truth"], ["batch smoother (GTSAM)", "reference_vs_truth"],
                    ["causal iSAM2 (GTSAM)", "causal_reference_vs_truth"], ["dead reckoning", "dead_reckoning_vs_truth"]];
const TRUTH_COLS = [["position_rmse_m", "pos RMSE (m)"], ["heading_rmse_rad", "heading RMSE (deg)", true],
                    ["final_position_error_m", "final error (m)"], ["ate_aligned_rmse_m", "aligned ATE (m)"],
                    ["landmark_rmse_m", "map RMSE (m)"], ["nees_pose_mean", "pose NEES"]];

function reportTable(id, caption, headers, rows) {
  const t = el("table", {"class": "report-table", "id": id});
  t.appendChild(el("caption", {}, caption));
  const hr = t.appendChild(el("thead")).appendChild(el("tr"));
  for (const h of headers) hr.appendChild(el("th", {}, h));
  const body = t.appendChild(el("tbody"));
  for (const row of rows) {
    const tr = body.appendChild(el("tr"));
    row.forEach((v, i) => tr.appendChild(el("td", {}, i === 0 ? v : fmt(v, 4))));
  }
  return t;
}

function reportSummary(rep) {
  const out = [];
  const seq = rep.sequence || {};
  out.push(el("p", {"class": "report-head"}, `${rep.estimator}, M = ${rep.particles} particles, seed ${rep.seed}; ` +
    `${seq.n_controls} controls, ${seq.n_epochs} observation epochs; association: ${rep.association}`));
  const truth = TRUTH_ROWS.filter(([, k]) => rep[k]);
  if (truth.length) {
    out.push(reportTable("report-truth", "against truth", ["", ...TRUTH_COLS.map((c) => c[1])],
      truth.map(([label, k]) => [label, ...TRUTH_COLS.map(([f, , isDeg]) => {
        const v = rep[k][f];
        return v === null || v === undefined ? null : (isDeg ? deg(v) : v);
      })])));
  }
  const vs = rep.filter_vs_reference || {}, fd = vs.final_pose_difference || {};
  const causal = rep.filter_vs_causal_reference || {};
  out.push(reportTable("report-vs", "against each other (the filter vs the GTSAM references over the same data)",
    ["", "path RMSE (m)", "final position difference (m)", "final heading difference (deg)", "map RMSE (m)", "final pose NEES"],
    [["filter vs batch smoother", vs.path_rmse_m, fd.position_m, fd.dtheta_rad === undefined ? null : Math.abs(deg(fd.dtheta_rad)),
      vs.landmark_rmse_m, vs.nees_final_pose],
     ["filter vs causal iSAM2", causal.position_rmse_m, null, null, null, null]]));
  const tm = rep.timing || {};
  out.push(el("p", {"class": "legend"}, `wall time: filter ${fmt(tm.filter_wall_time_s, 3)} s, batch smoother ` +
    `${fmt(tm.smoother_wall_time_s, 3)} s, causal iSAM2 ${fmt(tm.causal_reference_wall_time_s, 3)} s, ` +
    `over ${fmt(tm.log_duration_s, 4)} s of log`));
  return out;
}

async function showReport(job) {
  const box = document.getElementById("report");
  document.getElementById("report-id").textContent = job.id;
  box.dataset.job = job.id;
  const tbody = document.querySelector("#report-summary tbody");
  tbody.replaceChildren();
  const plots = document.getElementById("report-plots");
  plots.replaceChildren();
  const tables = document.getElementById("report-tables");
  tables.replaceChildren();
  box.hidden = false;
  if (job.links.report) {
    const r = await fetch(job.links.report);
    if (r.ok) {
      const rep = await r.json();
      tables.replaceChildren(...reportSummary(rep));
      for (const [k, v] of flatten(rep)) {
        const tr = el("tr");
        tr.appendChild(el("td", {}, k));
        tr.appendChild(el("td", {}, fmt(v)));
        tbody.appendChild(tr);
      }
    }
  }
  for (const [name, url] of Object.entries(job.links.plots || {})) {
    const fig = el("figure");
    fig.appendChild(el("img", {"src": url, "alt": name, "class": "plot", "data-name": name}));
    fig.appendChild(el("figcaption", {}, name));
    plots.appendChild(fig);
  }
}

async function upload(ev) {
  ev.preventDefault();
  const err = document.getElementById("upload-error");
  err.textContent = "";
  const file = document.getElementById("upload-file").files[0];
  if (!file) { err.textContent = "choose an MCAP log first"; return; }
  const q = new URLSearchParams();
  const est = document.getElementById("upload-estimator").value;
  const n = document.getElementById("upload-particles").value;
  if (est) q.set("estimator", est);
  if (n) q.set("particles", n);
  const btn = document.getElementById("upload-submit");
  btn.disabled = true;
  try {
    const r = await fetch(`/v1/evaluations${q.toString() ? "?" + q : ""}`, {
      method: "POST", body: file, headers: {"Content-Type": "application/octet-stream", ...authHeaders()}});
    const body = await r.json().catch(() => ({}));
    if (r.status !== 202) {
      err.textContent = `upload refused (${r.status}): ${typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)}`;
      return;
    }
    jobRow(body);
    follow(body.id);
  } catch (e) {
    err.textContent = `upload failed: ${e}`;
  } finally {
    btn.disabled = false;
  }
}

async function loadJobs() {
  const r = await fetch("/v1/evaluations?limit=50");
  if (!r.ok) return;
  const jobs = (await r.json()).evaluations;
  for (const job of jobs.reverse()) {
    jobRow(job);
    if (!["succeeded", "failed", "cancelled"].includes(job.status)) follow(job.id);
  }
}

document.getElementById("upload").addEventListener("submit", upload);
loadJobs();
