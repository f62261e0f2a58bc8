// The Glimpse dashboard: one script for the jobs page (/) and a job's page (/jobs/ID), both
// rendered from the coordinator's JSON as it arrives over server-sent events. Every element is
// built with textContent: names and log lines are shown as text, never parsed as markup.
"use strict";

// The submit token, if the user opened the page with #token=… (kept for the tab only, and
// taken out of the address bar). Without it the page offers no cancel button; the server
// refuses a cancel without it anyway.
(function keepToken() {
  const m = location.hash.match(/^#token=(.+)$/);
  if (m) {
    sessionStorage.setItem("glimpse-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);
  }
})();
const token = sessionStorage.getItem("glimpse-token");

function el(tag, props, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(props || {})) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

function table(headers, rows) {
  return el("table", {},
    el("thead", {}, el("tr", {}, ...headers.map((h) => el("th", { text: h })))),
    el("tbody", {}, ...rows.map((r) => el("tr", {}, ...r.map((c) => el("td", {}, c))))));
}

function seconds(ms) {
  if (ms === null || ms === undefined || !isFinite(ms)) return "–";
  const s = Math.max(0, Math.round(ms / 1000));
  return s >= 3600 ? `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`
    : s >= 60 ? `${Math.floor(s / 60)} min ${s % 60} s` : `${s} s`;
}

// Worker CPU time, from seconds.
function cpu(s) {
  return s >= 3600 ? `${(s / 3600).toFixed(1)} h` : s >= 60 ? `${(s / 60).toFixed(1)} min` : `${s.toFixed(1)} s`;
}

function progress(job) {
  const pct = job.frames ? (100 * job.frames_done) / job.frames : 0;
  return el("span", {}, el("span", { class: "bar" }, el("span", { style: `width:${pct}%` })),
    ` ${job.frames_done}/${job.frames}`);
}

function timing(job, now) {
  const end = job.finished_unix_ms > 0 ? job.finished_unix_ms : now;
  const elapsed = end - job.submitted_unix_ms;
  let eta = "–";
  if (job.state === "running" && job.frames_done > 0 && job.frames_done < job.frames) {
    eta = seconds((elapsed * (job.frames - job.frames_done)) / job.frames_done);
  }
  return [seconds(elapsed), eta];
}

function cancelButton(job) {
  if (!token || job.state === "succeeded" || job.state === "failed" || job.state === "cancelled") {
    return null;
  }
  return el("button", {
    class: "cancel",
    onclick: async () => {
      const r = await fetch(`/api/jobs/${encodeURIComponent(job.id)}/cancel`, {
        method: "POST", headers: { Authorization: `Bearer ${token}` },
      });
      if (!r.ok) alert(`cancel refused: ${await r.text()}`);
    },
  }, "cancel");
}

function stateCell(state) {
  return el("span", { class: `state ${state}`, text: state });
}

function renderFarm(app, s) {
  const jobs = s.jobs.map((j) => {
    const [elapsed, eta] = timing(j, s.now_unix_ms);
    const tasks = j.stages.map((st) => `${st.stage} ${st.done}/${st.total}` +
      (st.running ? ` (${st.running} running)` : "") + (st.failed ? ` (${st.failed} failed)` : "")).join(", ");
    return [el("a", { href: `/jobs/${encodeURIComponent(j.id)}`, text: j.id }), j.name, j.mode,
      stateCell(j.state), progress(j), tasks, elapsed, eta, cpu(j.worker_cpu_seconds), cancelButton(j)];
  });
  const workers = s.workers.map((w) => [w.id, `${w.host} ${w.address}`, w.threads,
    w.alive ? "alive" : "gone", w.running.join(", ") || "idle",
    `${w.tasks_completed} done, ${w.tasks_failed} failed`,
    `${seconds(s.now_unix_ms - w.last_heartbeat_unix_ms)} ago`,
    el("span", { class: w.blocklisted.length ? "blocklisted" : "muted",
      text: w.blocklisted.map((b) => `${b.kind} in ${b.job_id}`).join(", ") || "no" })]);
  app.replaceChildren(
    el("h2", { text: "Jobs" }),
    jobs.length ? table(["job", "name", "mode", "state", "frames", "tasks", "elapsed", "ETA", "worker CPU", ""], jobs)
      : el("p", { class: "muted", text: "No jobs yet." }),
    el("h2", { text: "Workers" }),
    workers.length ? table(["worker", "host", "threads", "state", "current task", "tasks", "last heartbeat", "blocklisted"], workers)
      : el("p", { class: "muted", text: "No workers have registered." }));
}


// ---- Charts (SVG) drawn from the plan report as it stands -------------------------------------

const SVG = "http://www.w3.org/2000/svg";
const PALETTE = ["#0072b2", "#e69f00", "#009e73", "#cc79a7", "#56b4e9", "#d55e00", "#f0e442"];

function svg(tag, attrs, text) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}

// A chart frame: axes from (x0..x1, y0..y1) to a W×H plot; returns the <svg> and the maps.
function chartFrame(title, xLabel, yLabel, x0, x1, y0, y1, xFormat) {
  const W = 560, H = 220, L = 56, B = 36, T = 24, R = 12;
  const root = svg("svg", { width: W, height: H, viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img" });
  root.append(svg("title", {}, title));
  const px = (x) => L + ((x - x0) / (x1 - x0 || 1)) * (W - L - R);
  const py = (y) => H - B - ((y - y0) / (y1 - y0 || 1)) * (H - B - T);
  root.append(svg("text", { x: L, y: 14, "font-size": 12, "font-weight": 600 }, title));
  root.append(svg("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, stroke: "#667085" }));
  root.append(svg("line", { x1: L, y1: T, x2: L, y2: H - B, stroke: "#667085" }));
  for (let i = 0; i <= 4; i++) {
    const y = y0 + ((y1 - y0) * i) / 4;
    root.append(svg("text", { x: L - 4, y: py(y) + 4, "font-size": 10, "text-anchor": "end" }, y.toFixed(y1 < 10 ? 1 : 0)));
    const x = x0 + ((x1 - x0) * i) / 4;
    root.append(svg("text", { x: px(x), y: H - B + 14, "font-size": 10, "text-anchor": "middle" },
      xFormat ? xFormat(x) : Math.round(x)));
  }
  root.append(svg("text", { x: (L + W - R) / 2, y: H - 4, "font-size": 11, "text-anchor": "middle" }, xLabel));
  root.append(svg("text", { x: 12, y: (T + H - B) / 2, "font-size": 11, "text-anchor": "middle",
    transform: `rotate(-90 12 ${(T + H - B) / 2})` }, yLabel));
  return { root, px, py };
}

function threshold(c, y, label, x1) {
  c.root.append(svg("line", { x1: c.px(0), x2: c.px(x1), y1: c.py(y), y2: c.py(y), stroke: "#c81e1e", "stroke-dasharray": "4 3" }));
  c.root.append(svg("text", { x: c.px(x1) - 4, y: c.py(y) - 4, "font-size": 10, fill: "#c81e1e", "text-anchor": "end" }, label));
}

const num = (v) => (typeof v === "number" && isFinite(v) ? v : null);

// Walkthrough: the split tree as it grows (each segment's d_AQM over its frames, by split
// depth, against the threshold) and the pixels ray traced per frame by reason.
function walkthroughCharts(report) {
  const out = [];
  const frames = num(report?.config?.frames) ?? (report?.frames?.length || 0);
  const thr = num(report?.config?.split_threshold_pct);
  const segments = (report?.segments || []).filter((s) => num(s.k0) !== null && num(s.k1) !== null && num(s.d_global) !== null);
  if (segments.length) {
    const top = Math.max(thr ?? 0, ...segments.map((s) => s.d_global)) * 1.1 || 1;
    const c = chartFrame("Split tree: d_AQM per segment", "frame", "d_AQM, % over 1 JND", 0, Math.max(frames - 1, 1), 0, top);
    for (const s of segments) {
      const colour = PALETTE[(s.depth || 0) % PALETTE.length];
      c.root.append(svg("line", { x1: c.px(s.k0), x2: c.px(s.k1), y1: c.py(s.d_global), y2: c.py(s.d_global), stroke: colour, "stroke-width": 3 }));
      for (const k of [s.k0, s.k1]) c.root.append(svg("circle", { cx: c.px(k), cy: c.py(s.d_global), r: 2.5, fill: colour }));
    }
    if (thr !== null) threshold(c, thr, `split threshold ${thr} %`, Math.max(frames - 1, 1));
    out.push(el("div", { id: "split-tree" }, c.root));
  }
  const reasons = [["slow_motion", "slow motion", "#e69f00"], ["specular", "specular", "#0072b2"],
    ["holes", "holes", "#d55e00"], ["keyframe", "keyframe", "#787878"]];
  const per = (report?.frames || []).filter((f) => num(f.frame) !== null && f.ray_traced_pct);
  if (per.length) {
    const totals = per.map((f) => reasons.reduce((a, [k]) => a + (num(f.ray_traced_pct[k]) ?? 0), 0));
    const top = Math.max(1, ...totals) * 1.1;
    const c = chartFrame("Ray traced per frame, by reason", "frame", "% of pixels", 0, Math.max(frames - 1, 1), 0, top);
    const w = Math.max(1, (c.px(1) - c.px(0)) * 0.8);
    for (const f of per) {
      let base = 0;
      for (const [k, , colour] of reasons) {
        const v = num(f.ray_traced_pct[k]) ?? 0;
        if (v > 0) c.root.append(svg("rect", { x: c.px(f.frame) - w / 2, y: c.py(base + v), width: w, height: c.py(base) - c.py(base + v), fill: colour }));
        base += v;
      }
    }
    reasons.forEach(([, label, colour], i) => c.root.append(svg("text", { x: 70 + i * 110, y: 30, "font-size": 10, fill: colour }, label)));
    out.push(el("div", { id: "ray-traced" }, c.root));
  }
  return out;
}

// Dynamic: d_AQM per photon doubling for every segment against the threshold, and the
// photons traced per frame.
function dynamicCharts(report) {
  const out = [];
  const thr = num(report?.d_thr_pct);
  const curves = (report?.segments || []).map((s) => (s.d_aqm_curve || []).filter((p) => num(p.n_frame) > 0 && num(p.d_aqm_pct) !== null));
  const points = curves.flat();
  if (points.length) {
    const lx = points.map((p) => Math.log2(p.n_frame));
    const x0 = Math.min(...lx), x1 = Math.max(...lx, x0 + 1);
    const top = Math.max(thr ?? 0, ...points.map((p) => p.d_aqm_pct)) * 1.1 || 1;
    const c = chartFrame("d_AQM per photon doubling", "photons per frame", "d_AQM, %", x0, x1, 0, top, (x) => Math.round(2 ** x));
    curves.forEach((curve, i) => {
      const colour = PALETTE[i % PALETTE.length];
      const d = curve.map((p, j) => `${j ? "L" : "M"}${c.px(Math.log2(p.n_frame))},${c.py(p.d_aqm_pct)}`).join(" ");
      if (d) c.root.append(svg("path", { d, fill: "none", stroke: colour, "stroke-width": 1.5 }));
      for (const p of curve) c.root.append(svg("circle", { cx: c.px(Math.log2(p.n_frame)), cy: c.py(p.d_aqm_pct), r: 2.5, fill: colour }));
    });
    if (thr !== null) {
      c.root.append(svg("line", { x1: c.px(x0), x2: c.px(x1), y1: c.py(thr), y2: c.py(thr), stroke: "#c81e1e", "stroke-dasharray": "4 3" }));
    }
    out.push(el("div", { id: "photon-budget" }, c.root));
  }
  const perFrame = (report?.photons?.per_frame || []).map((n) => num(n) ?? 0);
  if (perFrame.length) {
    const top = Math.max(1, ...perFrame) * 1.1;
    const c = chartFrame("Photons per frame", "frame", "photons", 0, Math.max(perFrame.length - 1, 1), 0, top);
    const w = Math.max(1, (c.px(1) - c.px(0)) * 0.8);
    perFrame.forEach((n, f) => c.root.append(svg("rect", { x: c.px(f) - w / 2, y: c.py(n), width: w, height: c.py(0) - c.py(n), fill: "#0072b2" })));
    out.push(el("div", { id: "photons-per-frame" }, c.root));
  }
  return out;
}

function reportCharts(mode, report) {
  if (!report || typeof report !== "object") return [];
  try {
    return mode === "walkthrough" ? walkthroughCharts(report) : mode === "dynamic" ? dynamicCharts(report) : [];
  } catch (e) {
    // A report of another shape draws no chart rather than breaking the page.
    return [el("p", { class: "muted", text: `charts unavailable: ${e}` })];
  }
}

let player = null;

function renderJob(app, s) {
  const j = s.job;
  document.getElementById("title").textContent = `${j.id} ${j.name}`;
  const [elapsed, eta] = timing(j, s.now_unix_ms);
  const frameUrl = (f) => `/api/jobs/${encodeURIComponent(j.id)}/frames/${f}`;
  const ready = j.frames_ready.map((r, f) => (r ? f : -1)).filter((f) => f >= 0);
  const thumbs = el("div", { class: "thumbs", id: "thumbs" },
    ...ready.map((f) => el("figure", {}, el("img", { src: frameUrl(f), alt: `frame ${f}` }), `${f}`)));
  const sections = [
    el("p", {}, stateCell(j.state), " ", progress(j), ` · ${j.mode} · elapsed ${elapsed} · ETA ${eta} · worker CPU ${cpu(j.worker_cpu_seconds)} `,
      cancelButton(j), j.reason ? el("div", { class: "muted", text: j.reason }) : null,
      j.waiting ? el("div", { class: "muted", text: j.waiting }) : null),
  ];
  if (j.state === "succeeded" && ready.length > 0) {
    const img = el("img", { id: "player", src: frameUrl(0), alt: "animation" });
    sections.push(el("h2", { text: "Animation" }), el("div", { class: "player" }, img));
    if (player) clearInterval(player);
    let f = 0;
    player = setInterval(() => { f = (f + 1) % ready.length; img.src = frameUrl(ready[f]); }, 1000 / 12);
  }
  sections.push(
    el("h2", { text: `Frames (${ready.length} of ${j.frames} done)` }), thumbs,
    ...(() => {
      const charts = reportCharts(j.mode, s.report);
      return charts.length ? [el("h2", { text: "Plan" }), el("div", { class: "charts" }, ...charts)] : [];
    })(),
    el("h2", { text: "Stages" }),
    table(["stage", "done", "total", "running", "failed"], j.stages.map((st) => [st.stage, st.done, st.total, st.running, st.failed])),
    el("h2", { text: `Tasks (${s.tasks.length})` }),
    table(["task", "kind", "stage", "state", "attempt", "worker", "CPU s", "wall s", "error"],
      s.tasks.map((t) => [t.id, t.kind, t.stage, t.state, t.attempt, t.worker_id, t.cpu_seconds.toFixed(2), t.wall_seconds.toFixed(2), t.error])),
    el("h2", { text: "Log" }),
    el("pre", { id: "log", text: s.log.map((l) => `${new Date(l.unix_ms).toISOString()} ${l.level} ${l.worker_id} ${l.message}`).join("\n") }),
    el("h2", { text: "Plan report" }),
    el("pre", { id: "report", text: JSON.stringify(s.report, null, 2) }));
  if (j.state !== "succeeded" && player) { clearInterval(player); player = null; }
  app.replaceChildren(...sections);
  // A finished job changes no more: stop listening (the page keeps its last state).
  return ["succeeded", "failed", "cancelled"].includes(j.state);
}

function connect(url, render) {
  const live = document.getElementById("live");
  const app = document.getElementById("app");
  const source = new EventSource(url);
  source.addEventListener("state", (e) => {
    live.textContent = "live";
    live.className = "live";
    if (render(app, JSON.parse(e.data))) {
      source.close();
      live.textContent = "finished";
    }
  });
  source.onerror = () => { live.textContent = "reconnecting…"; live.className = "live off"; };
}

// The live stream opens once the page has loaded, so the page counts as loaded while it
// streams (headless browsers and tools wait for the load).
window.addEventListener("load", () => {
  const m = location.pathname.match(/^\/jobs\/(.+)$/);
  if (m) {
    connect(`/api/jobs/${encodeURIComponent(decodeURIComponent(m[1]))}/events`, renderJob);
  } else {
    document.getElementById("title").textContent = "jobs and workers";
    connect("/api/events", renderFarm);
  }
});
