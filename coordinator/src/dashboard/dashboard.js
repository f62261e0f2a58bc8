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
      stateCell(j.state), progress(j), tasks, elapsed, eta, cancelButton(j)];
  });
  const workers = s.workers.map((w) => [w.id, `${w.host} ${w.address}`, w.threads,
    w.alive ? "alive" : "gone", w.running.join(", ") || "idle",
    `${w.tasks_completed} done, ${w.tasks_failed} failed`,
    `${seconds(s.now_unix_ms - w.last_heartbeat_unix_ms)} ago`]);
  app.replaceChildren(
    el("h2", { text: "Jobs" }),
    jobs.length ? table(["job", "name", "mode", "state", "frames", "tasks", "elapsed", "ETA", ""], jobs)
      : el("p", { class: "muted", text: "No jobs yet." }),
    el("h2", { text: "Workers" }),
    workers.length ? table(["worker", "host", "threads", "state", "current task", "tasks", "last heartbeat"], workers)
      : el("p", { class: "muted", text: "No workers have registered." }));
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
    el("p", {}, stateCell(j.state), " ", progress(j), ` · ${j.mode} · elapsed ${elapsed} · ETA ${eta} · worker CPU ${s.worker_cpu_seconds.toFixed(1)} s `,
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
