// The operator's page: one run at a time on this station; several pages may watch the same run.
"use strict";
const token = new URLSearchParams(location.search).get("token");
const withToken = (url) => token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : url;
const $ = (id) => document.getElementById(id);
let runId = null, source = null, lastState = null, home = false;

async function api(path, options = {}) {
  const headers = Object.assign({"Content-Type": "application/json"}, options.headers || {});
  if (token) headers.Authorization = "Bearer " + token;
  const response = await fetch(path, Object.assign({}, options, {headers}));
  const body = await response.json().catch(() => ({}));
  if (!response.ok) throw new Error(body.error || response.statusText);
  return body;
}

function show(name) {
  for (const s of document.querySelectorAll(".screen")) s.hidden = s.id !== "screen-" + name;
}

function clock(seconds) {
  seconds = Math.max(0, Math.round(seconds || 0));
  const h = Math.floor(seconds / 3600), m = Math.floor((seconds % 3600) / 60), s = seconds % 60;
  return (h ? h + ":" + String(m).padStart(2, "0") : m) + ":" + String(s).padStart(2, "0");
}

// ------------------------------------------------------------------ start screen
async function loadStart() {
  home = true;
  runId = null;
  $("run-id").textContent = "";
  $("log").innerHTML = "";
  show("start");
  const [procedures, recent] = await Promise.all([api("/api/procedures"), api("/api/runs")]);
  const box = $("procedures");
  box.innerHTML = "";
  const remembered = localStorage.getItem("benchctl.procedure");
  procedures.filter((p) => !p.error).forEach((p, i) => {
    const label = document.createElement("label");
    label.className = "choice";
    const checked = remembered ? p.path === remembered : i === 0;
    label.innerHTML = `<input type="radio" name="procedure" value="${p.path}" ${checked ? "checked" : ""}>
      <span>${p.name}<small>${p.mountings} mountings, ${clock(p.bench_time_s)} bench time</small></span>`;
    box.appendChild(label);
  });
  if (!box.querySelector("input:checked") && box.querySelector("input")) box.querySelector("input").checked = true;
  $("operator").value = localStorage.getItem("benchctl.operator") || "";
  const body = $("recent").querySelector("tbody");
  body.innerHTML = "";
  for (const r of recent) {
    const tr = document.createElement("tr");
    const verdict = r.verdict || (r.status === "complete" ? "-" : (r.status || "").toUpperCase());
    tr.innerHTML = `<td>${(r.created || "").replace("T", " ").slice(0, 19)}</td><td>${r.dut || ""}</td>
      <td>${r.procedure || ""}</td><td class="v-${r.verdict || ""}">${verdict}</td>
      <td>${r.report ? `<a href="${withToken(r.report)}" target="_blank">report</a>` : ""}</td>`;
    body.appendChild(tr);
  }
  $("dut").value = "";
  $("dut").focus();
}

$("start-form").addEventListener("submit", async (event) => {
  // a keyboard-wedge scanner types the serial and presses Enter: that submits the form
  event.preventDefault();
  const checked = document.querySelector("input[name=procedure]:checked");
  const dut = $("dut").value.trim();
  $("start-error").textContent = "";
  if (!checked) { $("start-error").textContent = "Choose a procedure."; return; }
  if (!dut) { $("start-error").textContent = "Enter or scan the DUT serial."; $("dut").focus(); return; }
  localStorage.setItem("benchctl.procedure", checked.value);
  localStorage.setItem("benchctl.operator", $("operator").value.trim());
  $("start").disabled = true;
  try {
    const run = await api("/api/runs", {method: "POST", body: JSON.stringify(
      {procedure: checked.value, dut, operator: $("operator").value.trim()})});
    attach(run.id);
  } catch (error) {
    $("start-error").textContent = error.message;
  } finally {
    $("start").disabled = false;
  }
});

// ------------------------------------------------------------------ a run
function attach(id) {
  home = false;
  runId = id;
  $("run-id").textContent = id;
  $("log").innerHTML = "";
  if (source) source.close();
  show("motion");
  source = new EventSource(withToken(`/api/runs/${encodeURIComponent(id)}/events?state=1`));
  source.addEventListener("state", (e) => render(JSON.parse(e.data)));
  source.onmessage = (e) => logEvent(JSON.parse(e.data));
  source.addEventListener("end", async () => {
    source.close();
    source = null;
    render(await api(`/api/runs/${encodeURIComponent(id)}?live=1`));
  });
}

function logEvent(entry) {
  const quiet = ["segment_start", "rate_reached", "imu_streaming", "answer"];
  if (quiet.includes(entry.event)) return;
  const li = document.createElement("li");
  li.className = "lvl-" + (entry.level || "info");
  const skip = ["wall", "event", "level", "message", "checks", "residuals", "_mono"];
  const fields = Object.entries(entry).filter(([k, v]) => !skip.includes(k) && v !== null && typeof v !== "object")
    .map(([k, v]) => `${k}=${typeof v === "number" ? +v.toPrecision(6) : v}`).join(", ");
  li.textContent = `${entry.event}: ${entry.message || fields}`;
  const log = $("log");
  log.prepend(li);
  while (log.children.length > 8) log.lastChild.remove();
}

let shownPrompt = null;
function render(state) {
  if (home || state.id !== runId) return;
  lastState = state;
  const p = state.prompt;
  if (p && p.kind === "mounting") {
    const key = `${p.mounting}/${p.text}`;
    if (shownPrompt !== key) {
      shownPrompt = key;
      $("prompt-title").textContent = `Mounting ${p.mounting} of ${p.total}: ${p.axis || p.name}`;
      $("prompt-text").textContent = p.text;
      $("prompt-drawing").innerHTML = p.drawing || "";
      $("confirm").disabled = false;
    }
    show("prompt");
    return;
  }
  shownPrompt = null;
  if (state.status === "running") {
    show("motion");
    const pr = state.progress || {};
    const pct = Math.round(100 * (pr.fraction || 0));
    $("motion-step").textContent = state.step || "Starting…";
    $("progress-bar").style.width = pct + "%";
    $("progress-text").textContent = pct + " %";
    $("bench-left").textContent = clock(pr.bench_left_s);
    $("rate").textContent = pr.rate_rad_s == null ? "–" : pr.rate_rad_s.toFixed(3) + " rad/s";
    if (state.live) drawLive(state.live);
    return;
  }
  if (state.status === "complete") {
    show("verdict");
    const v = state.verdict || "NO VERDICT";
    $("verdict").textContent = v;
    $("verdict").className = "verdict verdict-" + v;
    $("verdict-dut").textContent = `DUT ${state.dut || "?"}, ${state.procedure}`;
    const failed = (state.checks || []).filter((c) => c.verdict !== "PASS");
    $("failed-checks").innerHTML = failed.length ? failed.map((c) =>
      `<p class="failed">${c.verdict}: ${c.name} = ${c.value.toPrecision(4)} (limit ${c.limit.toPrecision(4)})</p>`).join("")
      : `<p class="passed">All ${(state.checks || []).length} checks passed.</p>`;
    $("checks").querySelector("tbody").innerHTML = (state.checks || []).map((c) =>
      `<tr><td>${c.name}</td><td>${c.value.toPrecision(4)}</td><td>${c.limit.toPrecision(4)}</td>
       <td class="v-${c.verdict}">${c.verdict}</td></tr>`).join("");
    const link = $("report-link");
    if (state.report) { link.href = withToken(state.report); link.hidden = false; } else { link.hidden = true; }
    return;
  }
  // aborted or failed
  show("ended");
  $("ended-title").textContent = state.status === "aborted" ? "ABORTED" : "FAILED";
  $("ended-title").className = "verdict verdict-" + state.status.toUpperCase();
  $("ended-message").textContent = state.message || "";
  const t = state.table;
  $("ended-table").textContent = !t ? "" : t.at_rest ? "Table at rest, motor disabled."
    : `Table: rate ${t.rate_rad_s.toFixed(3)} rad/s, ${t.enabled ? "ENABLED" : "disabled"}.`;
  $("ended-resume").textContent = `benchctl run --resume ${state.run_dir || ""}`;
}

$("confirm").addEventListener("click", async () => {
  $("confirm").disabled = true;
  try { await api(`/api/runs/${encodeURIComponent(runId)}/confirm`, {method: "POST", body: JSON.stringify({answer: "yes"})}); }
  catch (error) { $("confirm").disabled = false; logEvent({event: "confirm", level: "error", message: error.message}); }
});
for (const b of document.querySelectorAll(".abort")) {
  b.addEventListener("click", async () => {
    b.disabled = true;
    try { await api(`/api/runs/${encodeURIComponent(runId)}/abort`, {method: "POST"}); }
    catch (error) { logEvent({event: "abort", level: "error", message: error.message}); }
    finally { b.disabled = false; }
  });
}
for (const b of document.querySelectorAll(".next")) b.addEventListener("click", loadStart);

// ------------------------------------------------------------------ the live signals
function drawLive(points) {
  const canvas = $("live"), g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 80, R = 80, T = 16, B = 50;
  g.clearRect(0, 0, W, H);
  g.font = "18px DejaVu Sans, sans-serif";
  if (!points.length) return;
  const tEnd = points[points.length - 1][0], span = 30;
  const x = (t) => L + (W - L - R) * (t - (tEnd - span)) / span;
  const rates = points.flatMap((p) => [p[1], p[2], p[4]]).filter((v) => v != null);
  let wMax = Math.max(0.5, ...rates.map(Math.abs)) * 1.15, wMin = Math.min(0, ...rates) * 1.15;
  const fs = points.map((p) => p[3]).filter((v) => v != null);
  let fMin = fs.length ? Math.min(...fs) : 9, fMax = fs.length ? Math.max(...fs) : 10.5;
  if (fMax - fMin < 1) { const c = (fMax + fMin) / 2; fMin = c - 0.5; fMax = c + 0.5; }
  const yw = (v) => T + (H - T - B) * (1 - (v - wMin) / (wMax - wMin));
  const yf = (v) => T + (H - T - B) * (1 - (v - fMin) / (fMax - fMin));
  g.strokeStyle = "#999"; g.lineWidth = 1; g.fillStyle = "#111";
  g.strokeRect(L, T, W - L - R, H - T - B);
  for (let k = 0; k <= 6; k++) {  // time axis: -30 ... 0 s
    const t = tEnd - span + 5 * k, px = x(t);
    g.beginPath(); g.moveTo(px, H - B); g.lineTo(px, H - B + 6); g.stroke();
    g.textAlign = "center"; g.fillText(`${5 * k - 30}`, px, H - B + 24);
  }
  g.fillText("time (s, 0 = now)", L + (W - L - R) / 2, H - 6);
  for (let k = 0; k <= 4; k++) {
    const v = wMin + (wMax - wMin) * k / 4, py = yw(v);
    g.textAlign = "right"; g.fillStyle = "#111"; g.fillText(v.toFixed(2), L - 8, py + 6);
    const f = fMin + (fMax - fMin) * k / 4;
    g.textAlign = "left"; g.fillStyle = "#1f5fd6"; g.fillText(f.toFixed(2), W - R + 8, yf(f) + 6);
  }
  g.save(); g.translate(18, T + (H - T - B) / 2); g.rotate(-Math.PI / 2); g.textAlign = "center";
  g.fillStyle = "#111"; g.fillText("rate (rad/s)", 0, 0); g.restore();
  g.save(); g.translate(W - 12, T + (H - T - B) / 2); g.rotate(Math.PI / 2); g.textAlign = "center";
  g.fillStyle = "#1f5fd6"; g.fillText("|f'| (m/s²)", 0, 0); g.restore();
  const line = (idx, y, colour, width, dash) => {
    g.beginPath(); g.strokeStyle = colour; g.lineWidth = width; g.setLineDash(dash || []);
    let started = false;
    for (const p of points) {
      if (p[idx] == null || p[0] < tEnd - span) continue;
      const px = x(p[0]), py = y(p[idx]);
      if (started) g.lineTo(px, py); else { g.moveTo(px, py); started = true; }
    }
    g.stroke(); g.setLineDash([]);
  };
  line(2, yw, "#888", 3, [10, 8]);
  line(1, yw, "#111", 3);
  line(4, yw, "#c00000", 2);
  line(3, yf, "#1f5fd6", 2);
}

// ------------------------------------------------------------------ open
(async () => {
  const station = await api("/api/station");
  $("station-id").textContent = `station ${station.id}${station.simulated ? " (simulated)" : ""}`;
  if (station.current) attach(station.current); else loadStart();
})();
