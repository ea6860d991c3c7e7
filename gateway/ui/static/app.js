// hdlr-gateway cabin UI: everything arrives over one WebSocket (no polling); plain DOM and canvas.
"use strict";

const SOURCES = { kinematic: "#4da3ff", slam: "#ffb000", marker: "#c77dff", fused: "#5fd37a", truth: "#ffffff" };
const POSE_KEYS = { kinematic: "tcp/kinematic", slam: "tcp/slam", marker: "tcp/marker", fused: "tcp/fused", truth: "sim/truth/tcp" };
const deg = (r) => (r * 180) / Math.PI;
const $ = (id) => document.getElementById(id);

const hdlr = {
  ws: null,
  selected: null,
  view: null,
  gateways: [],
  fusion: [], // {t (s, relative to receipt), weights, variances}
  fusionRoot: null,
  nextId: 1,
  pending: new Map(),
  updates: 0,
  jpegUrl: null,
  gotoFilledFor: null,
  renderPending: false,

  connect() {
    const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
    ws.binaryType = "blob";
    this.ws = ws;
    ws.onopen = () => {
      $("conn").textContent = "connected";
      if (this.selected) ws.send(JSON.stringify({ select: this.selected }));
    };
    ws.onclose = () => {
      $("conn").textContent = "connection to the UI server lost, reconnecting…";
      setTimeout(() => this.connect(), 500);
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data !== "string") return this.onJpeg(ev.data);
      const msg = JSON.parse(ev.data);
      if (msg.type === "state") this.onState(msg);
      else if (msg.type === "reply") this.onReply(msg);
    };
  },

  select(root) {
    this.selected = root;
    this.fusion = [];
    this.gotoFilledFor = null;
    if (this.ws && this.ws.readyState === 1) this.ws.send(JSON.stringify({ select: root }));
  },

  // Send a command to the selected gateway; resolves with the server's reply.  The server
  // forwards it as a Zenoh query under its own user: access control decides, not this page.
  command(name, payload) {
    const id = this.nextId++;
    const root = this.selected;
    return new Promise((resolve) => {
      this.pending.set(id, resolve);
      this.ws.send(JSON.stringify({ command: name, payload: payload === undefined ? null : payload, root, id }));
    });
  },

  onReply(msg) {
    $("reply").textContent = `${msg.command}: ${msg.ok ? "ok" : "refused"}\n${JSON.stringify(msg.answer, null, 1)}`;
    const resolve = this.pending.get(msg.id);
    if (resolve) {
      this.pending.delete(msg.id);
      resolve(msg);
    }
  },

  onJpeg(blob) {
    if (this.jpegUrl) URL.revokeObjectURL(this.jpegUrl);
    this.jpegUrl = URL.createObjectURL(blob);
    $("camera").src = this.jpegUrl;
  },

  onState(msg) {
    this.updates++;
    this.gateways = msg.gateways;
    if (msg.selected !== this.selected) {
      this.selected = msg.selected;
      this.fusion = [];
      this.gotoFilledFor = null;
    }
    this.view = msg.view;
    const now = performance.now() / 1000;
    if (msg.view) {
      for (const h of msg.view.fusion_history) this.fusion.push({ ...h, t: now + h.t });
      while (this.fusion.length && now - this.fusion[0].t > 60) this.fusion.shift();
    }
    document.body.dataset.updates = String(this.updates);
    // one render per animation frame however many messages arrived: a slow machine drops
    // frames, never falls behind the stream
    if (!this.renderPending) {
      this.renderPending = true;
      requestAnimationFrame(() => {
        this.renderPending = false;
        this.render(performance.now() / 1000);
      });
    }
  },

  render(now) {
    renderSite(this.gateways, this.selected);
    const v = this.view;
    const latest = (v && v.latest) || {};
    renderMode(v, latest);
    renderJoints(latest);
    renderBoom(latest);
    renderHealth(latest.health);
    renderFusion(this.fusion, latest.fusion, now);
    renderTarget(latest.target, v);
    renderPositioning(latest.health, latest.joints, v);
    renderControls(v, latest);
  },
};
window.hdlr = hdlr;

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, val] of Object.entries(attrs || {})) {
    if (k === "class") e.className = val;
    else if (k.startsWith("data-")) e.setAttribute(k, val);
    else e[k] = val;
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

let siteShown = "";
function renderSite(gateways, selected) {
  // rebuilt only when what it shows changed: a row (and its button) stays put to be clicked
  const key = JSON.stringify([selected, gateways.map((g) => [g.root, g.alive, g.mode, g.controller])]);
  if (key === siteShown) return;
  siteShown = key;
  const body = $("site").tBodies[0];
  body.replaceChildren(
    ...gateways.map((g) => {
      const tr = el(
        "tr",
        { class: (g.alive ? "" : "gone ") + (g.root === selected ? "selected" : ""), "data-root": g.root, "data-alive": String(g.alive) },
        el("td", {}, g.machine),
        el("td", {}, g.boom),
        el("td", { class: `m-${g.mode || "NONE"} site-mode` }, g.alive ? g.mode || "…" : "GONE"),
        el("td", {}, g.alive ? g.controller || "" : ""),
        el("td", {}, g.root === selected ? "●" : el("button", { onclick: () => hdlr.select(g.root) }, "show")),
      );
      return tr;
    }),
  );
}

function renderMode(v, latest) {
  const banner = $("mode-banner");
  let mode = "NO DATA";
  let reasons = [];
  if (!v) mode = "NO GATEWAY";
  else if (!v.alive) mode = "GATEWAY GONE";
  else if (v.mode) {
    mode = v.mode;
    reasons = (latest.health && latest.health.halt_reasons) || [];
  }
  $("machine-name").textContent = v ? `${v.machine} / ${v.boom}` : "—";
  $("mode").textContent = mode;
  banner.className = `mode-${["FUSED", "SLAM_ONLY", "MARKER_ONLY", "HALT"].includes(mode) ? mode : "NONE"}`;
  $("halt-reasons").replaceChildren(...(mode === "HALT" ? reasons : []).map((r) => el("li", {}, r)));
}

function renderJoints(latest) {
  const j = latest.joints;
  const body = $("joints").tBodies[0];
  if (!j) return body.replaceChildren();
  const kin = latest.info && latest.info.kinematics;
  body.replaceChildren(
    ...j.names.map((name, i) => {
      const prismatic = kin && kin.joints[i] && kin.joints[i].type === "prismatic";
      const value = prismatic ? `${j.positions[i].toFixed(4)} m` : `${deg(j.positions[i]).toFixed(2)}°`;
      return el(
        "tr",
        { "data-joint": name },
        el("td", {}, name),
        el("td", { class: "num joint-value" }, value),
        el("td", { class: "num" }, `${(j.valves[i] * 100).toFixed(0)}%`),
        el("td", {}, j.valid[i] ? "" : "INVALID"),
      );
    }),
  );
  const rows = Object.entries(POSE_KEYS)
    .filter(([, key]) => latest[key])
    .map(([src, key]) => {
      const m = latest[key];
      const p = m.position.map((x) => x.toFixed(3)).join(", ");
      return el("div", { "data-source": src }, el("span", { style: `color:${SOURCES[src]}` }, "● "), `${src}: [${p}] m ${m.valid === false ? "(unavailable)" : ""}`);
    });
  $("tcp").replaceChildren(...rows);
}

// -- boom drawing: forward kinematics of the configured standard DH chain --------------------
function matMul(A, B) {
  const C = new Array(16).fill(0);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) for (let k = 0; k < 4; k++) C[r * 4 + c] += A[r * 4 + k] * B[k * 4 + c];
  return C;
}
function poseMatrix(p) {
  const [w, x, y, z] = p.quaternion;
  const [px, py, pz] = p.position;
  return [
    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), px,
    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), py,
    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), pz,
    0, 0, 0, 1,
  ];
}
function dh(j, q) {
  const prism = j.type === "prismatic";
  const th = prism ? j.theta : j.theta + j.offset + q;
  const d = prism ? j.d + j.offset + q : j.d;
  const ct = Math.cos(th), st = Math.sin(th), ca = Math.cos(j.alpha), sa = Math.sin(j.alpha);
  return [ct, -st * ca, st * sa, j.a * ct, st, ct * ca, -ct * sa, j.a * st, 0, sa, ca, d, 0, 0, 0, 1];
}
function chainPoints(kin, q) {
  let T = poseMatrix(kin.T_base_root);
  const pts = [[0, 0, 0], [T[3], T[7], T[11]]];
  kin.joints.forEach((j, i) => {
    T = matMul(T, dh(j, q[i]));
    pts.push([T[3], T[7], T[11]]);
  });
  T = matMul(T, poseMatrix(kin.T_last_tcp));
  pts.push([T[3], T[7], T[11]]);
  return pts;
}

function drawView(canvas, pts, marks, project, extent) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  ctx.clearRect(0, 0, W, H);
  const all = pts.map(project).concat(marks.map((m) => project(m.p)));
  let [x0, x1, y0, y1] = extent(all);
  const s = Math.min((W - 30) / (x1 - x0 || 1), (H - 30) / (y1 - y0 || 1));
  const tx = (x) => 15 + (x - x0) * s + ((W - 30) - (x1 - x0) * s) / 2;
  const ty = (y) => H - 15 - (y - y0) * s - ((H - 30) - (y1 - y0) * s) / 2;
  ctx.strokeStyle = "#333";
  ctx.beginPath();
  ctx.moveTo(tx(x0), ty(0));
  ctx.lineTo(tx(x1), ty(0));
  ctx.stroke();
  ctx.strokeStyle = "#c8d0d8";
  ctx.lineWidth = 5;
  ctx.lineJoin = "round";
  ctx.beginPath();
  pts.map(project).forEach(([x, y], i) => (i ? ctx.lineTo(tx(x), ty(y)) : ctx.moveTo(tx(x), ty(y))));
  ctx.stroke();
  ctx.lineWidth = 1;
  ctx.fillStyle = "#8899aa";
  for (const [x, y] of pts.map(project)) {
    ctx.beginPath();
    ctx.arc(tx(x), ty(y), 3.5, 0, 2 * Math.PI);
    ctx.fill();
  }
  for (const m of marks) {
    const [x, y] = project(m.p);
    ctx.strokeStyle = SOURCES[m.src];
    ctx.lineWidth = m.src === "fused" ? 3 : 2;
    ctx.beginPath();
    ctx.arc(tx(x), ty(y), m.src === "truth" ? 4 : 7, 0, 2 * Math.PI);
    ctx.stroke();
  }
  ctx.lineWidth = 1;
}

function renderBoom(latest) {
  const kin = latest.info && latest.info.kinematics;
  const j = latest.joints;
  const legend = Object.entries(SOURCES)
    .filter(([src]) => latest[POSE_KEYS[src]])
    .map(([src, c]) => `<span style="color:${c}">●</span> ${src}`)
    .join(" ");
  $("boom-legend").innerHTML = legend;
  if (!kin || !j) return;
  const pts = chainPoints(kin, j.positions);
  const marks = Object.entries(POSE_KEYS)
    .filter(([, key]) => latest[key] && latest[key].valid !== false)
    .map(([src, key]) => ({ src, p: latest[key].position }));
  const q0 = kin.joints[0].type === "revolute" ? j.positions[0] + kin.joints[0].theta + kin.joints[0].offset : 0;
  const c = Math.cos(q0), s = Math.sin(q0);
  const reach = pts.reduce((m, p) => Math.max(m, Math.hypot(p[0], p[1], p[2])), 1);
  const side = (p) => [p[0] * c + p[1] * s, p[2]];
  const top = (p) => [p[0], p[1]];
  drawView($("side"), pts, marks, side, () => [-0.3 * reach, 1.1 * reach, -0.4 * reach, 0.9 * reach]);
  drawView($("top"), pts, marks, top, () => [-1.1 * reach, 1.1 * reach, -1.1 * reach, 1.1 * reach]);
}

function renderHealth(h) {
  const body = $("drivers").tBodies[0];
  if (!h) {
    body.replaceChildren();
    $("processes").textContent = "";
    $("loop").textContent = "";
    return;
  }
  body.replaceChildren(
    ...Object.entries(h.drivers).map(([name, d]) =>
      el(
        "tr",
        { "data-driver": name },
        el("td", {}, name),
        el("td", { class: `st-${d.state}` }, d.state),
        el("td", {}, d.detail),
        el("td", { class: "num" }, d.last_sample_age_ms == null ? "—" : `${d.last_sample_age_ms.toFixed(0)} ms`),
        el("td", { class: "num" }, d.errors),
        el("td", {}, Object.entries(d.counters).map(([k, n]) => `${k} ${n}`).join(", ")),
      ),
    ),
  );
  $("processes").textContent =
    "processes: " +
    Object.entries(h.processes)
      .map(([n, p]) => `${n} ${p.alive ? "up" : "DOWN"}${p.restarts ? ` (${p.restarts} restarts)` : ""}${p.pid ? ` pid ${p.pid}` : ""}`)
      .join(" · ");
  const l = h.loop;
  const f = (x) => (x == null ? "—" : x.toFixed(0));
  $("loop").textContent =
    `loop ${l.rate_hz} Hz: lateness p50 ${f(l.lateness_us.p50)} µs, p99 ${f(l.lateness_us.p99)} µs, max ${f(l.lateness_us.max)} µs; ` +
    `compute p50 ${f(l.compute_us.p50)} µs, p99 ${f(l.compute_us.p99)} µs; overruns ${l.overruns}; ` +
    `SCHED_FIFO ${l.sched_fifo ? "yes" : "no"}, memory locked ${l.memory_locked ? "yes" : "no"}; controller ${h.controller}` +
    (h.selected_source ? `, selected ${h.selected_source}` : "");
}

function renderFusion(history, fusion, now) {
  const canvas = $("fusion-plot");
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, mid = H * 0.5;
  ctx.clearRect(0, 0, W, H);
  ctx.fillStyle = "#888";
  ctx.font = "11px sans-serif";
  ctx.fillText("weight (position, mean of x y z) 0…1", 4, 12);
  ctx.fillText("variance (position, log10 m²)", 4, mid + 12);
  ctx.strokeStyle = "#333";
  ctx.beginPath();
  ctx.moveTo(0, mid);
  ctx.lineTo(W, mid);
  ctx.stroke();
  if (!history.length) return;
  const sources = Object.keys(history[history.length - 1].weights || {});
  const x = (t) => W - ((now - t) / 60) * W;
  const mean3 = (a) => (a && a.length >= 3 && a[0] != null && a[1] != null && a[2] != null ? (a[0] + a[1] + a[2]) / 3 : null);
  let lo = Infinity, hi = -Infinity;
  for (const h of history)
    for (const s of sources) {
      const v = mean3(h.variances[s]);
      if (v != null && v > 0) {
        lo = Math.min(lo, Math.log10(v));
        hi = Math.max(hi, Math.log10(v));
      }
    }
  if (hi - lo < 1) [lo, hi] = [lo - 0.5, hi + 0.5];
  for (const s of sources) {
    ctx.strokeStyle = SOURCES[s] || "#ccc";
    for (const [part, value, y0, y1] of [
      ["w", (h) => mean3(h.weights[s]), mid - 4, 18],
      ["v", (h) => { const v = mean3(h.variances[s]); return v != null && v > 0 ? (Math.log10(v) - lo) / (hi - lo) : null; }, H - 4, mid + 18],
    ]) {
      ctx.beginPath();
      let pen = false;
      for (const h of history) {
        const v = value(h);
        if (v == null) { pen = false; continue; }
        const px = x(h.t), py = y0 + (y1 - y0) * v;
        if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
        pen = true;
      }
      ctx.stroke();
    }
  }
  if (fusion)
    $("fusion-text").textContent =
      `state ${fusion.state}, contributing ${fusion.contributing.join(", ") || "none"}; ` +
      sources.map((s) => `${s} w ${(mean3(fusion.weights[s]) ?? 0).toFixed(2)}`).join(", ");
}

function renderTarget(t, v) {
  if (!t) {
    $("target").textContent = "target: no marker view";
    return;
  }
  const o = t.offset;
  $("target").textContent =
    o && o.position
      ? `tool → OOI offset [${o.position.map((x) => x.toFixed(3)).join(", ")}] m, distance ${o.distance_m.toFixed(3)} m (camera frame)`
      : `target: tool ${t.tool && t.tool.valid ? "seen" : "not seen"}, OOI ${t.ooi.filter((m) => m.valid).length}/${t.ooi.length} seen`;
}

function renderPositioning(h, joints, v) {
  const p = h && h.joint_goto;
  if (!p || !p.active) {
    $("progress-text").textContent = h ? `controller ${h.controller}: no positioning running` : "—";
    $("progress").value = 0;
    return;
  }
  const rest = Math.max(...p.error.map(Math.abs));
  const start = v && v.goto_started ? Math.max(...v.goto_started.map((q, i) => Math.abs(p.target[i] - q))) : null;
  const frac = start && start > p.tolerance ? Math.min(1, Math.max(0, 1 - (rest - p.tolerance) / (start - p.tolerance))) : rest <= p.tolerance ? 1 : 0;
  $("progress").value = frac;
  $("progress-text").textContent = `joint_goto: largest joint error ${deg(rest).toFixed(2)}° (tolerance ${deg(p.tolerance).toFixed(2)}°)${start ? `, ${(frac * 100).toFixed(0)}% of the way` : ""}`;
}

function renderControls(v, latest) {
  const allowed = Boolean(v && v.alive && v.can_command);
  $("controls").hidden = !allowed;
  if (!allowed) return;
  const info = latest.info;
  const cmds = (info && info.commands) || [];
  const hasRec = cmds.includes("recording/start");
  $("btn-rec-start").disabled = !hasRec;
  $("btn-rec-stop").disabled = !hasRec;
  $("rec-note").textContent = hasRec ? "" : "(this gateway has no recording commands)";
  if (info && latest.joints && hdlr.gotoFilledFor !== v.root) {
    hdlr.gotoFilledFor = v.root;
    $("goto-joints").replaceChildren(
      ...info.joints.map((n, i) => {
        const q = latest.joints.positions[i];
        const prismatic = info.kinematics.joints[i].type === "prismatic";
        const value = prismatic ? q.toFixed(3) : deg(q).toFixed(1);
        return el("label", {}, ` ${n} `, el("input", { type: "number", step: "0.5", value, "data-joint": n }));
      }),
    );
  }
}

function wireControls() {
  for (const b of document.querySelectorAll("button[data-command]"))
    b.addEventListener("click", () => hdlr.command(b.dataset.command, b.dataset.payload ? JSON.parse(b.dataset.payload) : null));
  $("btn-cal-start").addEventListener("click", () => hdlr.command("calibration/start", { source: $("cal-source").value }));
  $("btn-goto").addEventListener("click", () => {
    const kin = hdlr.view && hdlr.view.latest.info && hdlr.view.latest.info.kinematics;
    const joints = [...document.querySelectorAll("#goto-joints input")].map((inp, i) => {
      const value = Number(inp.value);
      return kin && kin.joints[i].type === "prismatic" ? value : (value * Math.PI) / 180;
    });
    hdlr.command("positioning/goto", { joints });
  });
  $("btn-goto-here").addEventListener("click", () => (hdlr.gotoFilledFor = null));
}

wireControls();
hdlr.connect();
