// Jobs list: live progress of every unfinished job on the page through one server-sent events stream.
"use strict";
(function () {
  const { api, fixed, setState, setProgress, final } = window.egomotion;
  const rows = new Map();
  document.querySelectorAll("tr[data-job-id]").forEach((row) => {
    if (!final.includes(row.dataset.state)) rows.set(row.dataset.jobId, row);
  });
  if (!rows.size) return;

  function fps(row, done) {
    const started = Date.parse(row.dataset.started || "");
    if (!started || !done) return;
    const seconds = (Date.now() - started) / 1000;
    if (seconds > 0) row.querySelector('[data-field="fps"]').textContent = (done / seconds).toFixed(1);
  }

  async function finished(row, id) {
    const job = await (await api(`/v1/jobs/${id}`)).json();
    const speed = job.timings && job.timings.frames_per_second;
    row.querySelector('[data-field="fps"]').textContent = speed ? speed.toFixed(1) : "—";
    if (job.results && job.results.has_metrics) {
      const metrics = await (await api(`/v1/jobs/${id}/metrics`)).json();
      row.querySelector('[data-field="t_rel"]').textContent = fixed(metrics.t_rel_percent, 3);
    }
  }

  const source = new EventSource(`/ui/jobs/events?ids=${[...rows.keys()].join(",")}`);
  function onEvent(message) {
    const event = JSON.parse(message.data);
    const row = rows.get(event.id);
    if (!row) return;
    if (row.dataset.state !== "running" && event.state === "running" && !row.dataset.started) {
      row.dataset.started = new Date().toISOString();
    }
    row.dataset.state = event.state;
    setState(row, event.state);
    setProgress(row, event.frames_done, event.frames_total);
    if (event.state === "running") fps(row, event.frames_done);
    if (message.type === "done") {
      rows.delete(event.id);
      finished(row, event.id);
      if (!rows.size) source.close();
    }
  }
  source.addEventListener("progress", onEvent);
  source.addEventListener("done", onEvent);
})();
