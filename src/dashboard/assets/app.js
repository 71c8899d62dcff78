// dashpose back office: live progress from the API's /jobs/{id}/events stream (server-sent
// events: `progress` carries a job object, `end` closes), and the epipolar toggle of the pair
// page. Plain JS, no framework, nothing loaded from elsewhere.
"use strict";

function applyProgress(root, job) {
  const status = root.querySelector(".status");
  if (status) {
    status.textContent = job.status;
    status.className = "status status-" + job.status;
  }
  const bar = root.querySelector(".bar > span");
  const pct = job.progress.total > 0 ? (100 * job.progress.done) / job.progress.total : 0;
  if (bar) bar.style.width = pct.toFixed(1) + "%";
  const text = root.querySelector(".progress-text");
  if (text) text.textContent = job.progress.done + "/" + job.progress.total;
  const error = root.querySelector(".error-text");
  if (error && job.error) error.textContent = job.error;
}

// Follows one job; calls onEnd once its stream is over (the job is final or gone).
function follow(id, onProgress, onEnd) {
  const source = new EventSource("/jobs/" + encodeURIComponent(id) + "/events");
  let ended = false;
  const end = () => { if (!ended) { ended = true; source.close(); onEnd(); } };
  source.addEventListener("progress", (e) => {
    try { onProgress(JSON.parse(e.data)); } catch (_) { /* keep-alive or partial event */ }
  });
  source.addEventListener("end", end);
  source.onerror = end;
}

function jobsPage() {
  const open = [...document.querySelectorAll("tr.job[data-final='false']")];
  const note = document.getElementById("live-note");
  if (note) note.textContent = open.length ? "live: following " + open.length + " unfinished job(s)" : "";
  let left = open.length;
  for (const row of open) {
    follow(row.dataset.job, (job) => applyProgress(row, job), () => {
      row.dataset.final = "true";
      left -= 1;
      // Durations and failure reasons come from the server: reload once everything has settled.
      if (left === 0) setTimeout(() => location.reload(), 500);
    });
  }
}

function jobPage() {
  const body = document.body;
  if (body.dataset.final !== "false") return;
  const facts = document.querySelector("dl.facts");
  follow(body.dataset.job, (job) => applyProgress(facts, job), () => setTimeout(() => location.reload(), 300));
}

function pairPage() {
  const toggle = document.getElementById("epipolar-toggle");
  const img = document.getElementById("matches");
  if (!toggle || !img) return;
  toggle.addEventListener("change", () => {
    img.src = toggle.dataset.src + (toggle.checked ? "?epipolar=1" : "");
  });
}

// A login form shown in place of a page brings the browser back to that page afterwards.
function loginPage() {
  const next = document.getElementById("login-next");
  if (next && location.pathname !== "/dashboard/login") next.value = location.pathname + location.search;
}

document.addEventListener("DOMContentLoaded", () => {
  const page = document.body.dataset.page;
  if (page === "login") loginPage();
  else if (page === "jobs") jobsPage();
  else if (page === "job") jobPage();
  else if (page === "pair") pairPage();
});
