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

  // ---- frame viewer ---------------------------------------------------------------------------------
  // The slider moves at once; the images and the labels change together once both images of the frame are in,
  // with a loading sign meanwhile. One frame loads at a time: keys pressed meanwhile only move the frame wanted
  // next, so a burst of presses costs two loads (the first frame and the last), not one per press.
  const viewer = document.querySelector("[data-frame-viewer]");
  const slider = viewer.querySelector("[data-frame-slider]");
  const label = viewer.querySelector("[data-frame-label]");
  const loading = viewer.querySelector("[data-frame-loading]");
  const images = viewer.querySelector(".viewer-images");
  const numbers = viewer.querySelector("[data-frame-numbers]");
  let wanted = null; // the slider position whose frame is to be shown next
  let inFlight = false;

  function countText(position) {
    const running = !final.includes(state);
    return `${position + 1} of ${frames.length}${running ? " so far" : ""}`;
  }

  function want(position) {
    if (!frames.length) return;
    position = Math.max(0, Math.min(frames.length - 1, position));
    slider.value = String(position);
    slider.setAttribute("aria-valuetext", `frame ${frames[position]}`);
    wanted = position;
    if (String(frames[position]) === viewer.dataset.frame && !inFlight) { wanted = null; return; }
    loading.textContent = `loading frame ${frames[position]}…`;
    loading.hidden = false;
    images.classList.add("is-loading");
    viewer.setAttribute("aria-busy", "true");
    if (!inFlight) loadWanted();
  }

  /** An <img> with ``url`` loaded and decoded, or null when it could not be loaded. */
  function loadImage(url) {
    const image = new Image();
    image.src = url;
    return image.decode().then(() => image, () => null);
  }

  function place(slot, image, alt) {
    const old = viewer.querySelector(`[${slot}]`);
    const shown = image || new Image();
    shown.setAttribute(slot, "");
    shown.alt = image ? alt : `${alt}: could not be loaded`;
    old.replaceWith(shown);
  }

  async function loadWanted() {
    inFlight = true;
    while (wanted != null) {
      const position = wanted;
      const t = frames[position];
      const [overlay, depth] = await Promise.all([
        loadImage(`/v1/jobs/${id}/inliers/${t}.png`), loadImage(`/ui/jobs/${id}/depth/${t}.png`)]);
      if (wanted === position) wanted = null;
      place("data-overlay", overlay, `inlier overlay of frame ${t}`);
      place("data-depth", depth, `depth map of frame ${t}`);
      viewer.dataset.frame = String(t);
      label.textContent = `frame ${t} (${countText(position)})`;
      showNumbers(t);
      if (!overlay || !depth) loading.textContent = `frame ${t}: an image could not be loaded`;
    }
    inFlight = false;
    if (!loading.textContent.includes("could not")) loading.hidden = true;
    images.classList.remove("is-loading");
    viewer.removeAttribute("aria-busy");
  }

  function showNumbers(t) {
    const row = motionByFrame.get(t);
    numbers.replaceChildren();
    const add = (term, value) => {
      const dt = document.createElement("dt"); dt.textContent = term;
      const dd = document.createElement("dd"); dd.textContent = value;
      numbers.append(dt, dd);
    };
    if (!row) {
      add("pair", `${t} → ${t + 1}`);
      add("numbers", final.includes(state) ? "none for this frame" : "not estimated yet");
      return;
    }
    add("pair", `${t} → ${row.frame}`);
    add("status", row.status + (row.reason ? ` (${row.reason})` : ""));
    add("inlier ratio", fixed(row.inlier_ratio, 3));
    add("speed", `${fixed(Math.hypot(row.tx, row.ty, row.tz), 3)} m/frame`);
    add("yaw rate", `${fixed(row.wy * 180 / Math.PI, 3)} deg/frame`);
    add("translation", `${fixed(row.tx, 3)}, ${fixed(row.ty, 3)}, ${fixed(row.tz, 3)} m`);
    const stages = Object.entries(row.timings_ms || {}).map(([k, v]) => `${k} ${v.toFixed(1)}`).join(", ");
    if (stages) add("stage times (ms)", stages);
  }

  /** The viewer over a new list of frames (a running job's grows), keeping the frame it shows. */
  function setFrames(list) {
    const known = frames.length;
    frames = list;
    slider.max = String(Math.max(frames.length - 1, 0));
    slider.disabled = !frames.length;
    viewer.dataset.count = String(frames.length);
    if (!frames.length) return;
    if (!known) { want(0); return; }
    const position = frames.indexOf(Number(viewer.dataset.frame));
    if (position >= 0 && wanted == null) label.textContent = `frame ${frames[position]} (${countText(position)})`;
  }

  slider.addEventListener("input", () => want(Number(slider.value)));
  viewer.querySelectorAll("[data-step]").forEach((b) =>
    b.addEventListener("click", () => want(Number(slider.value) + Number(b.dataset.step))));
  viewer.addEventListener("keydown", (event) => {
    if (event.target === slider) return; // the range input moves itself (and fires "input")
    const moves = { ArrowLeft: -1, ArrowDown: -1, ArrowRight: 1, ArrowUp: 1, PageDown: -10, PageUp: 10 };
    if (event.key in moves) want(Number(slider.value) + moves[event.key]);
    else if (event.key === "Home") want(0);
    else if (event.key === "End") want(frames.length - 1);
    else return;
    event.preventDefault();
  });

  // ---- plots ----------------------------------------------------------------------------------------
  const TRAJECTORY_HEIGHT = 360;
  const MIN_SPAN_M = 4; // the smallest span of an axis: a car standing still is not zoomed to its noise
  const MIN_FILL = 1 / 3; // an axis the path fills less of (at equal scale) is stretched ...
  const MAX_STRETCH = 10; // ... by at most this much
  function width(el) { return Math.max(el.clientWidth, 200); }

  function linePlot(el, frameXs, series, yLabel) {
    const opts = {
      width: width(el), height: 180, scales: { x: { time: false } },
      axes: [{ label: "frame" }, { label: yLabel, size: 60 }],
      series: [{ label: "frame" }, ...series.map((s) => ({ label: s.label, stroke: s.colour, width: 1.5,
        value: (u, v) => (v == null ? "—" : v.toFixed(3)) }))],
      cursor: { drag: { x: true, y: false } },
    };
    el.replaceChildren();
    const plot = new uPlot(opts, [frameXs, ...series.map((s) => s.values)], el);
    el.dataset.points = String(frameXs.length);
    plot.over.addEventListener("click", () => {
      const idx = plot.cursor.idx;
      if (idx == null) return;
      const position = frames.indexOf(plot.data[0][idx] - 1); // the row of frame t+1 is the pair t -> t+1
      if (position >= 0) { want(position); viewer.scrollIntoView({ behavior: "smooth", block: "start" }); }
    });
    return plot;
  }

  const palette = ["#1f5fbf", "#a33b00", "#1b7a2b", "#6b3fa0", "#8a6d00", "#00707a", "#b0006e", "#444444"];
  const perFrame = { plots: null, stages: "" };

  /** The per-frame plots of ``rows`` (made once, then given new data as a running job's rows grow). */
  function drawPerFrame(rows) {
    motionByFrame = new Map(rows.map((r) => [r.frame - 1, r]));
    if (!rows.length) return;
    const xs = rows.map((r) => r.frame);
    const stages = [...new Set(rows.flatMap((r) => Object.keys(r.timings_ms || {})))].filter((s) => s !== "total");
    const specs = {
      inlier_ratio: [[{ label: "inlier ratio", colour: "#1b7a2b", values: rows.map((r) => r.inlier_ratio) }], "ratio"],
      speed: [[{ label: "|t|", colour: "#1f5fbf", values: rows.map((r) => Math.hypot(r.tx, r.ty, r.tz)) }], "m/frame"],
      yaw_rate: [[{ label: "yaw (w_y)", colour: "#a33b00", values: rows.map((r) => r.wy * 180 / Math.PI) }],
        "deg/frame"],
      timings: [stages.map((s, k) => ({ label: s, colour: palette[k % palette.length],
        values: rows.map((r) => (r.timings_ms || {})[s] ?? null) })), "ms"],
    };
    if (perFrame.plots && perFrame.stages === stages.join()) {
      Object.entries(specs).forEach(([name, [series]]) => {
        perFrame.plots[name].setData([xs, ...series.map((s) => s.values)]);
        perFrame.plots[name].root.parentElement.dataset.points = String(xs.length);
      });
      return;
    }
    if (perFrame.plots) Object.values(perFrame.plots).forEach((plot) => plot.destroy());
    perFrame.plots = Object.fromEntries(Object.entries(specs).map(([name, [series, unit]]) =>
      [name, linePlot(document.querySelector(`[data-plot="${name}"]`), xs, series, unit)]));
    perFrame.stages = stages.join();
  }

  function parsePoses(text) {
    return text.trim().split("\n").filter(Boolean).map((line) => line.trim().split(/\s+/).map(Number))
      .map((p) => [p[3], p[11]]); // camera-0 position: x right, z forward (top view)
  }

  /** Axis ranges that show the path's shape on a plot area of ``w`` x ``h`` px: equal scale (a metre as long on
   *  both axes), fitted to the path with a margin, spans of at least MIN_SPAN_M; where the path would fill less
   *  than MIN_FILL of one axis at equal scale (a straight drive), that axis is stretched, at most MAX_STRETCH
   *  times, so that its shape shows. ``stretch`` says by how much (1: equal scale). */
  function fittedRanges(points, w, h) {
    const finite = points.filter((p) => Number.isFinite(p[0]) && Number.isFinite(p[1]));
    const xs = finite.length ? finite.map((p) => p[0]) : [0], zs = finite.length ? finite.map((p) => p[1]) : [0];
    const [x0, x1, z0, z1] = [Math.min(...xs), Math.max(...xs), Math.min(...zs), Math.max(...zs)];
    const sx = x1 - x0, sz = z1 - z0, cx = (x0 + x1) / 2, cz = (z0 + z1) / 2;
    const perPixel = Math.max(sx / w, sz / h, MIN_SPAN_M / Math.min(w, h)) * 1.08; // metres per pixel, both axes
    const span = { x: perPixel * w, z: perPixel * h };
    let stretched = null, stretch = 1;
    for (const [axis, own] of [["x", sx], ["z", sz]]) {
      if (stretched || own >= span[axis] * MIN_FILL) continue;
      const fitted = Math.max(own * 1.5, MIN_SPAN_M, span[axis] / MAX_STRETCH);
      if (fitted < span[axis]) { stretch = span[axis] / fitted; span[axis] = fitted; stretched = axis; }
    }
    return { x: [cx - span.x / 2, cx + span.x / 2], z: [cz - span.z / 2, cz + span.z / 2], stretch, stretched };
  }

  const trajectory = { plot: null, est: [], gt: null, ranges: null, fitted: true };

  function plotArea(el) {
    const u = trajectory.plot;
    if (u && u.bbox.width > 0) return [u.bbox.width / devicePixelRatio, u.bbox.height / devicePixelRatio];
    return [width(el) - 80, TRAJECTORY_HEIGHT - 60]; // before the first draw: the axes' usual room
  }

  /** Refit the trajectory's axes to its points (unless the user has zoomed in) and say the scale. */
  function fitTrajectory(el) {
    const all = trajectory.gt ? trajectory.est.concat(trajectory.gt) : trajectory.est;
    const ranges = fittedRanges(all, ...plotArea(el));
    trajectory.ranges = ranges;
    el.dataset.stretch = ranges.stretch.toFixed(2);
    document.querySelector("[data-scale-note]").textContent = ranges.stretched
      ? `Not to scale: ${ranges.stretched} stretched ${ranges.stretch.toFixed(1)}× so that the path's shape shows.`
      : "Equal scale on both axes.";
    if (trajectory.plot && trajectory.fitted) resetZoom();
  }

  function resetZoom() {
    const { plot, ranges } = trajectory;
    plot.batch(() => {
      plot.setScale("x", { min: ranges.x[0], max: ranges.x[1] });
      plot.setScale("z", { min: ranges.z[0], max: ranges.z[1] });
    });
    trajectory.fitted = true;
  }

  function trajectoryData() {
    const facet = (points) => [points.map((p) => p[0]), points.map((p) => p[1])];
    return trajectory.gt ? [null, facet(trajectory.est), facet(trajectory.gt)] : [null, facet(trajectory.est)];
  }

  /** The top view of ``est`` (and ``gt``): made once, then given the new points as a running job's path grows. */
  function drawTrajectory(est, gt) {
    const el = document.querySelector('[data-plot="trajectory"]');
    trajectory.est = est;
    if (gt !== undefined) trajectory.gt = gt;
    el.dataset.points = String(est.length);
    el.dataset.gtPoints = String(trajectory.gt ? trajectory.gt.length : 0);
    if (trajectory.plot) {
      trajectory.plot.setData(trajectoryData(), false);
      fitTrajectory(el);
      trajectory.plot.redraw();
      return;
    }
    fitTrajectory(el);
    const readout = document.querySelector('[data-readout="trajectory"]');
    const facets = [{ scale: "x", auto: false }, { scale: "z", auto: false }];
    const series = [{}, { label: "estimate", stroke: "#1f5fbf", width: 2, facets }];
    if (trajectory.gt) series.push({ label: "ground truth", stroke: "#222222", width: 1.5, dash: [6, 4], facets });
    const nearest = (u) => {
      const { left, top } = u.cursor;
      if (left == null || left < 0) return null;
      let best = null;
      trajectory.est.forEach((p, i) => {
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
      mode: 2, width: width(el), height: TRAJECTORY_HEIGHT, legend: { show: true, live: false },
      scales: { x: { time: false, auto: false, range: (u, lo, hi) => (lo == null ? trajectory.ranges.x : [lo, hi]) },
                z: { auto: false, range: (u, lo, hi) => (lo == null ? trajectory.ranges.z : [lo, hi]) } },
      axes: [{ scale: "x", label: "x (m)" }, { scale: "z", label: "z (m)", size: 60 }],
      series,
      cursor: { drag: { x: true, y: true, uni: 20 }, points: { show: false } },
      hooks: {
        setScale: [(u, key) => { if (key === "x" && u.scales.x.min != null) el.dataset.xRange = `${u.scales.x.min},${u.scales.x.max}`; }],
        setSelect: [() => { trajectory.fitted = false; }], // a dragged box zooms in: updates keep that view
        setCursor: [(u) => {
          const i = nearest(u);
          marker.hidden = i == null;
          if (i == null) return;
          const { est, gt } = trajectory;
          marker.style.left = `${u.valToPos(est[i][0], "x")}px`;
          marker.style.top = `${u.valToPos(est[i][1], "z")}px`;
          const g = gt && gt[i] ? ` · ground truth x ${gt[i][0].toFixed(2)}, z ${gt[i][1].toFixed(2)} m` : "";
          readout.textContent = `frame ${i}: estimate x ${est[i][0].toFixed(2)}, z ${est[i][1].toFixed(2)} m${g}`;
        }],
      },
    }, trajectoryData(), el);
    trajectory.plot = plot;
    plot.over.append(marker);
    fitTrajectory(el); // again, on the plot area as drawn
    resetZoom();
    document.querySelector("[data-reset-zoom]").addEventListener("click", resetZoom);
    plot.over.addEventListener("dblclick", resetZoom);
  }

  /** The ground truth's top view (as /v1/jobs/{id}/ground-truth, rebased), or null where there is none. */
  async function groundTruth() {
    const answer = await api(`/ui/jobs/${id}/frames?motions=false&truth=true`);
    return answer.ok ? (await answer.json()).ground_truth : null;
  }

  /** A succeeded job's plots from its result files (/v1). */
  async function fillResults() {
    const [motion, poses, truth] = await Promise.all([
      api(`/v1/jobs/${id}/motion?format=json`), api(`/v1/jobs/${id}/poses`), groundTruth()]);
    if (!motion.ok || !poses.ok) return;
    drawPerFrame(await motion.json());
    drawTrajectory(parsePoses(await poses.text()), truth);
    if (frames.length && viewer.dataset.frame) showNumbers(Number(viewer.dataset.frame));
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

  window.addEventListener("resize", () => {
    const all = [...Object.values(perFrame.plots || {}), ...(trajectory.plot ? [trajectory.plot] : [])];
    all.forEach((plot) => plot.setSize({ width: width(plot.root.parentElement), height: plot.height }));
    if (trajectory.plot) fitTrajectory(trajectory.plot.root.parentElement);
  });

  // ---- progress so far: one snapshot of progress, frames and motions, so that they agree ---------------
  let rowsSoFar = [];
  let positionsSoFar = [];
  let truthSoFar; // undefined until asked once
  let refreshing = null;
  let refreshAgain = false;

  async function refreshOnce() {
    const ask = truthSoFar === undefined ? "&truth=true" : "";
    const answer = await (await api(`/ui/jobs/${id}/frames?since=${rowsSoFar.length}${ask}`)).json();
    if (ask) truthSoFar = answer.ground_truth;
    rowsSoFar = rowsSoFar.slice(0, answer.since).concat(answer.motion);
    positionsSoFar = positionsSoFar.slice(0, answer.since).concat(answer.positions);
    setProgress(document, answer.frames_done, answer.frames_total);
    setFrames(answer.frames);
    if (state === "succeeded") return; // its plots come from the result files
    drawPerFrame(rowsSoFar);
    if (rowsSoFar.length) drawTrajectory(positionsSoFar, truthSoFar);
    if (viewer.dataset.frame && wanted == null) showNumbers(Number(viewer.dataset.frame));
  }

  /** Ask for the snapshot; while one is on its way, ask once more after it (never two at once). */
  function refresh() {
    if (refreshing) { refreshAgain = true; return refreshing; }
    refreshing = (async () => {
      do { refreshAgain = false; await refreshOnce(); } while (refreshAgain);
    })().finally(() => { refreshing = null; });
    return refreshing;
  }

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
    await refresh();
    if (state === "succeeded") {
      const hasMetrics = Boolean(job.results && job.results.has_metrics);
      document.querySelector("[data-metrics-note]").textContent =
        hasMetrics ? "" : "No ground truth came with this sequence: no metrics.";
      await Promise.all([hasMetrics ? fillMetrics() : null, fillResults()]);
    }
  }

  if (!final.includes(state)) {
    const source = new EventSource(`/v1/jobs/${id}/events`);
    const onEvent = (message) => {
      const event = JSON.parse(message.data);
      state = event.state;
      root.dataset.state = state;
      setState(document, state);
      showActions();
      if (message.type === "done") { source.close(); onFinished(); return; }
      refresh(); // the progress line, the viewer and the plots, from one snapshot
    };
    source.addEventListener("progress", onEvent);
    source.addEventListener("done", onEvent);
    refresh();
  } else if (state === "succeeded") {
    fillResults();
  } else {
    refresh(); // a failed or cancelled job: the path it had estimated
  }
  if (frames.length) want(0);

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
