// Job page: live progress, the metrics, the trajectory and per-frame plots (uPlot), the frame viewer,
// cancel and delete. Everything comes from /v1 (and the dashboard's frame list and depth view).
"use strict";
(function () {
  const { api, problem, fixed, setState, setProgress, final } = window.egomotion;
  const root = document.getElementById("job");
  const id = root.dataset.jobId;
  let state = root.dataset.state;
  let frames = JSON.parse(document.getElementById("frames-data").textContent);
  let motionByFrame = new Map(); // motion rows keyed by frame t (the row of pair t -> t+1)
  const plots = [];

  // ---- frame viewer ---------------------------------------------------------------------------------
  const viewer = document.querySelector("[data-frame-viewer]");
  const slider = viewer.querySelector("[data-frame-slider]");
  const label = viewer.querySelector("[data-frame-label]");
  const overlay = viewer.querySelector("[data-overlay]");
  const depth = viewer.querySelector("[data-depth]");
  const numbers = viewer.querySelector("[data-frame-numbers]");

  function showFrame(position) {
    if (!frames.length) return;
    position = Math.max(0, Math.min(frames.length - 1, position));
    slider.value = String(position);
    const t = frames[position];
    viewer.dataset.frame = String(t);
    label.textContent = `frame ${t} (${position + 1} of ${frames.length})`;
    slider.setAttribute("aria-valuetext", `frame ${t}`);
    overlay.src = `/v1/jobs/${id}/inliers/${t}.png`;
    overlay.alt = `inlier overlay of frame ${t}`;
    depth.src = `/ui/jobs/${id}/depth/${t}.png`;
    depth.alt = `depth map of frame ${t}`;
    showNumbers(t);
  }

  function showNumbers(t) {
    const row = motionByFrame.get(t);
    numbers.replaceChildren();
    const add = (term, value) => {
      const dt = document.createElement("dt"); dt.textContent = term;
      const dd = document.createElement("dd"); dd.textContent = value;
      numbers.append(dt, dd);
    };
    if (!row) { add("pair", `${t} → ${t + 1}`); add("numbers", state === "succeeded" ? "none for this frame" : "when the job has succeeded"); return; }
    add("pair", `${t} → ${row.frame}`);
    add("status", row.status + (row.reason ? ` (${row.reason})` : ""));
    add("inlier ratio", fixed(row.inlier_ratio, 3));
    add("speed", `${fixed(Math.hypot(row.tx, row.ty, row.tz), 3)} m/frame`);
    add("yaw rate", `${fixed(row.wy * 180 / Math.PI, 3)} deg/frame`);
    add("translation", `${fixed(row.tx, 3)}, ${fixed(row.ty, 3)}, ${fixed(row.tz, 3)} m`);
    const stages = Object.entries(row.timings_ms || {}).map(([k, v]) => `${k} ${v.toFixed(1)}`).join(", ");
    if (stages) add("stage times (ms)", stages);
  }

  slider.addEventListener("input", () => showFrame(Number(slider.value)));
  viewer.querySelectorAll("[data-step]").forEach((b) =>
    b.addEventListener("click", () => showFrame(Number(slider.value) + Number(b.dataset.step))));
  viewer.addEventListener("keydown", (event) => {
    if (event.target === slider) return; // the range input moves itself (and fires "input")
    const moves = { ArrowLeft: -1, ArrowDown: -1, ArrowRight: 1, ArrowUp: 1, PageDown: -10, PageUp: 10 };
    if (event.key in moves) showFrame(Number(slider.value) + moves[event.key]);
    else if (event.key === "Home") showFrame(0);
    else if (event.key === "End") showFrame(frames.length - 1);
    else return;
    event.preventDefault();
  });

  async function refreshFrames() {
    const known = frames.length;
    const answer = await (await api(`/ui/jobs/${id}/frames`)).json();
    frames = answer.frames;
    slider.max = String(Math.max(frames.length - 1, 0));
    slider.disabled = !frames.length;
    if (!known && frames.length) showFrame(0);
    else if (frames.length) label.textContent = `frame ${frames[Number(slider.value)]} (${Number(slider.value) + 1} of ${frames.length})`;
  }

  // ---- plots ----------------------------------------------------------------------------------------
  function width(el) { return Math.max(el.clientWidth, 200); }

  function linePlot(el, frameXs, series, yLabel) {
    const opts = {
      width: width(el), height: 180, scales: { x: { time: false } },
      axes: [{ label: "frame" }, { label: yLabel, size: 60 }],
      series: [{ label: "frame" }, ...series.map((s) => ({ label: s.label, stroke: s.colour, width: 1.5,
        value: (u, v) => (v == null ? "—" : v.toFixed(3)) }))],
      cursor: { drag: { x: true, y: false } },
    };
    const plot = new uPlot(opts, [frameXs, ...series.map((s) => s.values)], el);
    el.dataset.points = String(frameXs.length);
    plot.over.addEventListener("click", () => {
      const idx = plot.cursor.idx;
      if (idx == null) return;
      const position = frames.indexOf(frameXs[idx] - 1); // the row of frame t+1 is the pair t -> t+1
      if (position >= 0) { showFrame(position); viewer.scrollIntoView({ behavior: "smooth", block: "start" }); }
    });
    plots.push([el, plot]);
  }

  function parsePoses(text) {
    return text.trim().split("\n").filter(Boolean).map((line) => line.trim().split(/\s+/).map(Number))
      .map((p) => [p[3], p[11]]); // camera-0 position: x right, z forward (top view)
  }

  function equalRanges(points, el) {
    const xs = points.map((p) => p[0]), zs = points.map((p) => p[1]);
    const [x0, x1, z0, z1] = [Math.min(...xs), Math.max(...xs), Math.min(...zs), Math.max(...zs)];
    const aspect = width(el) / 360;
    let half = Math.max((x1 - x0) / aspect, z1 - z0, 1) / 2 * 1.08;
    const cx = (x0 + x1) / 2, cz = (z0 + z1) / 2;
    return { x: [cx - half * aspect, cx + half * aspect], z: [cz - half, cz + half] };
  }

  function trajectoryPlot(est, gt) {
    const el = document.querySelector('[data-plot="trajectory"]');
    const readout = document.querySelector('[data-readout="trajectory"]');
    const all = gt ? est.concat(gt) : est;
    const ranges = equalRanges(all, el);
    const facet = (points) => [points.map((p) => p[0]), points.map((p) => p[1])];
    const series = [{}, { label: "estimate", stroke: "#1f5fbf", width: 2, facets: [{ scale: "x", auto: false }, { scale: "z", auto: false }] }];
    const data = [null, facet(est)];
    if (gt) {
      series.push({ label: "ground truth", stroke: "#222222", width: 1.5, dash: [6, 4], facets: [{ scale: "x", auto: false }, { scale: "z", auto: false }] });
      data.push(facet(gt));
    }
    const nearest = (u) => {
      const { left, top } = u.cursor;
      if (left == null || left < 0) return null;
      let best = null;
      est.forEach((p, i) => {
        const dx = u.valToPos(p[0], "x") - left, dz = u.valToPos(p[1], "z") - top;
        const d = dx * dx + dz * dz;
        if (!best || d < best.d) best = { i, d };
      });
      return best && best.d < 900 ? best.i : null; // within 30 px
    };
    const marker = document.createElement("div"); // the hovered frame's estimate
    marker.className = "hover-marker";
    marker.hidden = true;
    const plot = new uPlot({
      mode: 2, width: width(el), height: 360, legend: { show: true, live: false },
      scales: { x: { time: false, auto: false, range: () => ranges.x }, z: { auto: false, range: () => ranges.z } },
      axes: [{ scale: "x", label: "x (m)" }, { scale: "z", label: "z (m)", size: 60 }],
      series,
      cursor: { drag: { x: true, y: true, uni: 20 }, points: { show: false } },
      hooks: {
        setScale: [(u, key) => { if (key === "x" && u.scales.x.min != null) el.dataset.xRange = `${u.scales.x.min},${u.scales.x.max}`; }],
        setCursor: [(u) => {
          const i = nearest(u);
          marker.hidden = i == null;
          if (i == null) return;
          marker.style.left = `${u.valToPos(est[i][0], "x")}px`;
          marker.style.top = `${u.valToPos(est[i][1], "z")}px`;
          const g = gt && gt[i] ? ` · ground truth x ${gt[i][0].toFixed(2)}, z ${gt[i][1].toFixed(2)} m` : "";
          readout.textContent = `frame ${i}: estimate x ${est[i][0].toFixed(2)}, z ${est[i][1].toFixed(2)} m${g}`;
        }],
      },
    }, data, el);
    plot.over.append(marker);
    el.dataset.points = String(est.length);
    el.dataset.gtPoints = String(gt ? gt.length : 0);
    const reset = () => { plot.setScale("x", { min: ranges.x[0], max: ranges.x[1] }); plot.setScale("z", { min: ranges.z[0], max: ranges.z[1] }); };
    document.querySelector("[data-reset-zoom]").addEventListener("click", reset);
    plot.over.addEventListener("dblclick", reset);
    plots.push([el, plot]);
  }

  async function fillResults() {
    const [motion, poses, truth] = await Promise.all([
      api(`/v1/jobs/${id}/motion?format=json`), api(`/v1/jobs/${id}/poses`), api(`/v1/jobs/${id}/ground-truth`)]);
    if (!motion.ok || !poses.ok) return;
    const rows = await motion.json();
    motionByFrame = new Map(rows.map((r) => [r.frame - 1, r]));
    const xs = rows.map((r) => r.frame);
    linePlot(document.querySelector('[data-plot="inlier_ratio"]'), xs,
      [{ label: "inlier ratio", colour: "#1b7a2b", values: rows.map((r) => r.inlier_ratio) }], "ratio");
    linePlot(document.querySelector('[data-plot="speed"]'), xs,
      [{ label: "|t|", colour: "#1f5fbf", values: rows.map((r) => Math.hypot(r.tx, r.ty, r.tz)) }], "m/frame");
    linePlot(document.querySelector('[data-plot="yaw_rate"]'), xs,
      [{ label: "yaw (w_y)", colour: "#a33b00", values: rows.map((r) => r.wy * 180 / Math.PI) }], "deg/frame");
    const stages = [...new Set(rows.flatMap((r) => Object.keys(r.timings_ms || {})))].filter((s) => s !== "total");
    const palette = ["#1f5fbf", "#a33b00", "#1b7a2b", "#6b3fa0", "#8a6d00", "#00707a", "#b0006e", "#444444"];
    linePlot(document.querySelector('[data-plot="timings"]'), xs, stages.map((s, k) => ({
      label: s, colour: palette[k % palette.length], values: rows.map((r) => (r.timings_ms || {})[s] ?? null) })), "ms");
    trajectoryPlot(parsePoses(await poses.text()), truth.ok ? parsePoses(await truth.text()) : null);
    if (frames.length) showFrame(Number(slider.value));
  }

  async function fillMetrics() {
    const response = await api(`/v1/jobs/${id}/metrics`);
    const note = document.querySelector("[data-metrics-note]");
    if (!response.ok) { note.textContent = "No ground truth came with this sequence: no metrics."; return; }
    const metrics = await response.json();
    document.querySelectorAll("[data-metric]").forEach((cell) => {
      const value = metrics[cell.dataset.key];
      cell.dataset.value = JSON.stringify(value ?? null);
      cell.textContent = fixed(value, Number(cell.dataset.decimals));
    });
    note.textContent = "";
    document.querySelector('[data-download="metrics"]').hidden = false;
  }

  window.addEventListener("resize", () => plots.forEach(([el, plot]) => plot.setSize({ width: width(el), height: plot.height })));

  // ---- state, live --------------------------------------------------------------------------------------
  function showActions() {
    const running = !final.includes(state);
    document.querySelector('[data-action="cancel"]').hidden = !running;
    document.querySelector('[data-action="delete"]').hidden = running;
    document.querySelector("[data-downloads]").hidden = state !== "succeeded";
  }

  async function onFinished() {
    const job = await (await api(`/v1/jobs/${id}`)).json();
    if (job.error) { const e = document.querySelector('[data-field="error"]'); e.textContent = job.error; e.hidden = false; }
    await refreshFrames();
    if (state === "succeeded") {
      document.querySelector("[data-metrics-note]").textContent = "";
      await Promise.all([fillMetrics(), fillResults()]);
    }
  }

  if (!final.includes(state)) {
    let lastRefresh = 0;
    const source = new EventSource(`/v1/jobs/${id}/events`);
    const onEvent = (message) => {
      const event = JSON.parse(message.data);
      state = event.state;
      root.dataset.state = state;
      setState(document, state);
      setProgress(document, event.frames_done, event.frames_total);
      showActions();
      if (message.type === "done") { source.close(); onFinished(); return; }
      if (Date.now() - lastRefresh > 700) { lastRefresh = Date.now(); refreshFrames(); } // the viewer grows
    };
    source.addEventListener("progress", onEvent);
    source.addEventListener("done", onEvent);
  } else if (state === "succeeded") {
    fillResults();
  }
  if (frames.length) showFrame(0);

  // ---- cancel, delete -------------------------------------------------------------------------------
  async function act(kind) {
    const question = kind === "cancel" ? `Cancel job ${id.slice(0, 8)}? A running job stops at its next frame.`
      : `Delete job ${id.slice(0, 8)} with its inputs and results? This cannot be undone.`;
    if (!window.confirm(question)) return;
    const response = await api(`/v1/jobs/${id}${kind === "delete" ? "?purge=true" : ""}`, { method: "DELETE" });
    if (kind === "delete" && response.status === 204) { window.location.assign("/ui/jobs"); return; }
    if (!response.ok) {
      const p = await problem(response);
      const e = document.querySelector('[data-field="error"]');
      e.textContent = `${kind} refused: ${p.detail || p.title}`;
      e.hidden = false;
      return;
    }
    const job = await response.json();
    state = job.state;
    setState(document, state);
    showActions();
  }
  document.querySelector('[data-action="cancel"]').addEventListener("click", () => act("cancel"));
  document.querySelector('[data-action="delete"]').addEventListener("click", () => act("delete"));
})();
