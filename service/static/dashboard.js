// sofastslam live dashboard: plain SVG, no library. One Server-Sent Events stream (/v1/stream) pushes a
// frame per changed robot (this file); evaluation jobs use the REST routes and /v1/evaluations/{id}/events
// (evaluations.js, loaded after this file: it uses el() and fmt()). See docs/dashboard.md.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const robots = new Map(); // id -> {row, card, svg, g: {...}, track: [], truth: [], bounds}
window.dashboardStats = {frames: 0, firstFrameAt: null, lastFrameAt: null, perRobot: {}};

function el(tag, attrs = {}, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function svg(tag, attrs = {}) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}
function fmt(v, digits = 4) {
  if (v === null || v === undefined) return "–";
  if (typeof v !== "number") return String(v);
  if (Number.isInteger(v)) return String(v);
  return Number(v.toPrecision(digits)).toString();
}
const deg = (rad) => rad * 180 / Math.PI;

// ------------------------------------------------------------------ robots
const COLUMNS = ["state", "estimator", "particles", "controls", "observations", "received", "pending",
                 "rejected", "dropped", "late", "n_eff", "rmse", "crosscheck"];

function robotEntry(id) {
  let r = robots.get(id);
  if (r) return r;
  const row = el("tr", {"data-robot": id});
  row.appendChild(el("td", {}, id));
  const cells = {};
  for (const c of COLUMNS) { cells[c] = el("td", {"data-col": c}); row.appendChild(cells[c]); }
  document.querySelector("#robots tbody").appendChild(row);

  const card = el("div", {"class": "robot-card", "id": `card-${id}`});
  card.appendChild(el("h3", {}, `robot ${id}`));
  const s = svg("svg", {"class": "map", "id": `map-${id}`, "data-robot": id, "viewBox": "-10 -10 20 20",
                        "preserveAspectRatio": "xMidYMid meet"});
  const world = svg("g", {"transform": "scale(1,-1)"}); // world y up
  const g = {};
  for (const name of ["truthTrack", "trueLandmarks", "track", "landmarks", "pose", "poseEllipse"]) {
    g[name] = svg("g", {"class": `layer-${name}`});
    world.appendChild(g[name]);
  }
  s.appendChild(world);
  g.trackLine = svg("polyline", {"class": "track", "vector-effect": "non-scaling-stroke", "points": ""});
  g.track.appendChild(g.trackLine);
  g.truthLine = svg("polyline", {"class": "truth-track", "vector-effect": "non-scaling-stroke", "points": ""});
  g.truthTrack.appendChild(g.truthLine);
  card.appendChild(s);
  const legend = el("div", {"class": "legend"});
  legend.textContent = "blue: estimated track, pose and its 2σ ellipse · red: landmarks with 2σ ellipses · " +
                       "dashed black: true track · black circles: true landmarks";
  card.appendChild(legend);
  const poseText = el("div", {"class": "legend pose-text", "id": `pose-${id}`});
  card.appendChild(poseText);
  const cc = el("div", {"class": "crosscheck", "id": `crosscheck-${id}`});
  card.appendChild(cc);
  document.getElementById("maps").appendChild(card);
  r = {row, cells, card, svg: s, g, poseText, cc, ccFrame: null, ccAt: 0, track: [], truth: [], bounds: null};
  robots.set(id, r);
  document.getElementById("no-robots").hidden = true;
  return r;
}

function grow(r, x, y) {
  const b = r.bounds;
  if (!b) r.bounds = {x0: x, x1: x, y0: y, y1: y};
  else { b.x0 = Math.min(b.x0, x); b.x1 = Math.max(b.x1, x); b.y0 = Math.min(b.y0, y); b.y1 = Math.max(b.y1, y); }
}

function fitView(r) {
  const b = r.bounds;
  if (!b) return 0;
  const size = Math.max(b.x1 - b.x0, b.y1 - b.y0, 10) * 1.12;
  const cx = (b.x0 + b.x1) / 2, cy = (b.y0 + b.y1) / 2;
  // the world group flips y, so the view spans -cy - size/2 .. -cy + size/2 in SVG coordinates
  r.svg.setAttribute("viewBox", `${(cx - size / 2).toFixed(2)} ${(-cy - size / 2).toFixed(2)} ${size.toFixed(2)} ${size.toFixed(2)}`);
  return size;
}

function applyTrack(points, delta) {
  if (!delta) return points;
  if (delta.reset) points.length = 0;
  for (const p of delta.points) points.push(p);
  return points;
}

function ellipse(parent, cls, x, y, a, b, angle) {
  parent.appendChild(svg("ellipse", {"class": cls, "rx": Math.max(a, 1e-3).toFixed(3), "ry": Math.max(b, 1e-3).toFixed(3),
    "transform": `translate(${x.toFixed(3)},${y.toFixed(3)}) rotate(${deg(angle).toFixed(2)})`,
    "vector-effect": "non-scaling-stroke"}));
}

function onRobot(f) {
  const r = robotEntry(f.id);
  const st = f.status;
  const stats = window.dashboardStats;
  const now = performance.now();
  stats.frames += 1;
  if (stats.firstFrameAt === null) stats.firstFrameAt = now;
  stats.lastFrameAt = now;
  stats.perRobot[f.id] = (stats.perRobot[f.id] || 0) + 1;

  const c = r.cells;
  c.state.textContent = st.state + (st.closed ? " (closed)" : "");
  c.state.className = `state-${st.state}`;
  c.state.title = st.state_reason || "";
  c.estimator.textContent = st.estimator + (st.default_config ? " (default config)" : "");
  for (const k of ["particles", "controls", "observations", "received", "pending", "rejected", "dropped", "late"]) {
    c[k].textContent = fmt(st[k]);
  }
  c.n_eff.textContent = fmt(f.n_eff, 3);
  c.rmse.textContent = f.rmse_m === null ? (f.has_truth ? "waiting" : "no truth") : `${fmt(f.rmse_m, 3)} (${f.rmse_epochs} epochs)`;
  renderCrosscheck(r, f);

  applyTrack(r.track, f.track);
  applyTrack(r.truth, f.truth_track);
  for (const [x, y] of r.track) grow(r, x, y);
  for (const [x, y] of r.truth) grow(r, x, y);
  for (const lm of f.landmarks) grow(r, lm.x, lm.y);
  for (const lm of f.true_landmarks) grow(r, lm.x, lm.y);
  if (f.pose) grow(r, f.pose.x, f.pose.y);
  const size = fitView(r);

  r.g.trackLine.setAttribute("points", r.track.map((p) => `${p[0]},${p[1]}`).join(" "));
  r.g.truthLine.setAttribute("points", r.truth.map((p) => `${p[0]},${p[1]}`).join(" "));
  r.g.landmarks.replaceChildren();
  for (const lm of f.landmarks) {
    ellipse(r.g.landmarks, "landmark-ellipse", lm.x, lm.y, lm.a, lm.b, lm.angle);
    r.g.landmarks.appendChild(svg("circle", {"class": "landmark", "cx": lm.x, "cy": lm.y, "r": (size * 0.004).toFixed(3),
                                             "data-id": lm.id}));
  }
  r.g.trueLandmarks.replaceChildren();
  for (const lm of f.true_landmarks) {
    r.g.trueLandmarks.appendChild(svg("circle", {"class": "true-landmark", "cx": lm.x, "cy": lm.y,
      "r": (size * 0.008).toFixed(3), "vector-effect": "non-scaling-stroke", "data-id": lm.id}));
  }
  r.g.pose.replaceChildren();
  r.g.poseEllipse.replaceChildren();
  if (f.pose) {
    const p = f.pose, s = size * 0.015;
    if (p.ellipse) ellipse(r.g.poseEllipse, "pose-ellipse", p.x, p.y, p.ellipse.a, p.ellipse.b, p.ellipse.angle);
    const marker = svg("path", {"class": "pose", "id": `pose-marker-${f.id}`,
      "d": `M ${s} 0 L ${-s * 0.6} ${s * 0.5} L ${-s * 0.6} ${-s * 0.5} Z`, "vector-effect": "non-scaling-stroke",
      "transform": `translate(${p.x.toFixed(3)},${p.y.toFixed(3)}) rotate(${deg(p.theta).toFixed(2)})`,
      "data-x": p.x, "data-y": p.y, "data-theta": p.theta, "data-update": p.update_index});
    r.g.pose.appendChild(marker);
    r.svg.setAttribute("data-update", String(p.update_index));
    r.poseText.textContent = `pose x ${fmt(p.x)} m, y ${fmt(p.y)} m, heading ${fmt(deg(p.theta), 4)}°` +
      (p.ellipse ? `; 2σ ellipse ${fmt(p.ellipse.a, 3)} × ${fmt(p.ellipse.b, 3)} m` : "") + ` (update ${p.update_index})`;
  }
}

// ------------------------------------------------------------------ GTSAM cross-check (docs/dashboard.md)
const CC_COLUMNS = [["position_rmse_m", "position RMSE (m)", 3], ["heading_rmse_deg", "heading RMSE (deg)", 3],
                    ["final_position_error_m", "final position error (m)", 3], ["landmark_rmse_m", "landmark RMSE (m)", 3],
                    ["landmarks_matched", "landmarks matched", 0], ["nees_mean", "mean NEES (3 dof)", 3], ["poses", "poses", 0]];

function ccAge(r) {  // wall seconds since the service first saw the check, ticking on between frames
  return r.ccFrame.age_s + (performance.now() - r.ccAt) / 1000;
}

function ccAgeText(r) {
  const a = ccAge(r);
  return a < 90 ? `${Math.round(a)} s ago` : `${fmt(a / 60, 2)} min ago`;
}

function renderCrosscheck(r, f) {
  const cell = r.cells.crosscheck;
  const x = f.crosscheck;
  if (!x) {
    r.ccFrame = null;
    cell.dataset.verdict = "";
    cell.textContent = f.crosscheck_available ? "no GTSAM cross-check yet" : "cross-check off in this service";
    r.cc.replaceChildren();
    return;
  }
  const same = r.ccFrame && r.ccFrame.check_index === x.check_index && r.ccFrame.stamp_s === x.stamp_s;
  r.ccFrame = x;
  r.ccAt = performance.now();
  const vs = x.figures.find((g) => g.key === "filter_vs_smoother");
  cell.dataset.verdict = x.verdict;
  cell.className = `verdict-${x.verdict}`;
  cell.title = x.reasons.join("; ");
  cell.textContent = x.verdict + (vs && vs.position_rmse_m !== null ? ` · ${fmt(vs.position_rmse_m, 3)} m vs smoother` : "") +
                     ` · ${ccAgeText(r)}`;
  if (same) { r.cc.querySelector(".cc-age").textContent = ccAgeText(r) + ccBehind(x); return; }
  const head = el("div", {"class": "cc-head"});
  head.appendChild(el("span", {"class": `verdict verdict-${x.verdict}`, "data-verdict": x.verdict}, x.verdict));
  head.appendChild(document.createTextNode(
    ` GTSAM cross-check #${x.check_index}: stream ${fmt(x.window_start_s, 4)}–${fmt(x.stamp_s, 4)} s ` +
    `(${x.controls} controls, ${x.epochs} epochs), took ${fmt(x.duration_s, 3)} s; `));
  head.appendChild(el("span", {"class": "cc-age"}, ccAgeText(r) + ccBehind(x)));
  const table = el("table", {"class": "cc-figures"});
  const hr = el("tr");
  hr.appendChild(el("th", {}, "comparison"));
  for (const [, label] of CC_COLUMNS) hr.appendChild(el("th", {}, label));
  table.appendChild(el("thead")).appendChild(hr);
  const body = table.appendChild(el("tbody"));
  for (const g of x.figures) {
    const tr = el("tr", {"data-key": g.key});
    tr.appendChild(el("td", {}, g.label));
    for (const [k, , digits] of CC_COLUMNS) tr.appendChild(el("td", {"data-col": k}, digits ? fmt(g[k], digits) : fmt(g[k])));
    body.appendChild(tr);
  }
  const reasons = el("div", {"class": "legend cc-reasons"}, x.reasons.length ? `why: ${x.reasons.join("; ")}` : "");
  r.cc.replaceChildren(head, table, reasons);
}

function ccBehind(x) {
  return x.behind_s === null ? "" : `, ${fmt(x.behind_s, 3)} s of stream behind the live pose`;
}

setInterval(() => {  // ages tick between frames (an idle robot sends none)
  for (const r of robots.values()) {
    if (!r.ccFrame) continue;
    const age = r.cc.querySelector(".cc-age");
    if (age) age.textContent = ccAgeText(r) + ccBehind(r.ccFrame);
    const cell = r.cells.crosscheck;
    cell.textContent = cell.textContent.replace(/ · [^·]* ago$/, ` · ${ccAgeText(r)}`);
  }
}, 1000);

function onGone(d) {
  const r = robots.get(d.id);
  if (!r) return;
  r.row.remove();
  r.card.remove();
  robots.delete(d.id);
  document.getElementById("no-robots").hidden = robots.size > 0;
}

function connectStream() {
  const conn = document.getElementById("conn");
  const es = new EventSource("/v1/stream");
  es.onopen = () => { conn.dataset.state = "live"; conn.textContent = "live"; };
  es.onerror = () => { conn.dataset.state = "error"; conn.textContent = "reconnecting"; };
  es.addEventListener("robot", (ev) => onRobot(JSON.parse(ev.data)));
  es.addEventListener("gone", (ev) => onGone(JSON.parse(ev.data)));
}

connectStream();
