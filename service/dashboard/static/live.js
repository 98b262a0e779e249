// Live vehicles: poll the server's view of the zenoh results every second; each vehicle's trail on a canvas.
"use strict";
(function () {
  const { api, fixed } = window.egomotion;
  const box = document.querySelector("[data-live-vehicles]");
  const empty = document.querySelector("[data-live-empty]");
  const cards = new Map();

  function card(vehicle) {
    let el = cards.get(vehicle);
    if (el) return el;
    el = document.createElement("article");
    el.className = "card vehicle";
    el.dataset.vehicle = vehicle;
    el.innerHTML = `<h2></h2><canvas width="300" height="220" role="img"></canvas><dl></dl>`;
    el.querySelector("h2").textContent = vehicle;
    el.querySelector("canvas").setAttribute("aria-label", `trail of vehicle ${vehicle}, top view`);
    box.append(el);
    cards.set(vehicle, el);
    return el;
  }

  function drawTrail(canvas, trail) {
    const ctx = canvas.getContext("2d");
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!trail.length) return;
    const xs = trail.map((p) => p[0]), zs = trail.map((p) => p[1]);
    const [x0, x1, z0, z1] = [Math.min(...xs), Math.max(...xs), Math.min(...zs), Math.max(...zs)];
    const span = Math.max(x1 - x0, z1 - z0, 1) * 1.1;
    const scale = Math.min(canvas.width, canvas.height) / span;
    const cx = (x0 + x1) / 2, cz = (z0 + z1) / 2;
    const px = (p) => [canvas.width / 2 + (p[0] - cx) * scale, canvas.height / 2 - (p[1] - cz) * scale]; // z up
    ctx.strokeStyle = "#1f5fbf";
    ctx.lineWidth = 2;
    ctx.beginPath();
    trail.forEach((p, i) => { const [u, v] = px(p); if (i) ctx.lineTo(u, v); else ctx.moveTo(u, v); });
    ctx.stroke();
    const [u, v] = px(trail[trail.length - 1]);
    ctx.fillStyle = "#a30000";
    ctx.beginPath(); ctx.arc(u, v, 4, 0, 2 * Math.PI); ctx.fill();
    canvas.dataset.points = String(trail.length);
  }

  function update(vehicle) {
    const el = card(vehicle.vehicle_id);
    drawTrail(el.querySelector("canvas"), vehicle.trail);
    const dl = el.querySelector("dl");
    dl.replaceChildren();
    const add = (term, value, hook) => {
      const dt = document.createElement("dt"); dt.textContent = term;
      const dd = document.createElement("dd"); dd.textContent = value;
      if (hook) dd.dataset.field = hook;
      dl.append(dt, dd);
    };
    add("last inlier ratio", fixed(vehicle.inlier_ratio, 3), "inlier_ratio");
    add("latency (worker)", vehicle.latency_ms == null ? "n/a" : `${vehicle.latency_ms.toFixed(1)} ms`, "latency");
    add("last frame", vehicle.seq == null ? "n/a" : `${vehicle.seq} (${vehicle.status})`, "seq");
    add("results", String(vehicle.results), "results");
    add("last result", vehicle.age_s == null ? "n/a" : `${vehicle.age_s.toFixed(1)} s ago`);
    add("worker", vehicle.worker_id || "n/a");
  }

  async function poll() {
    try {
      const answer = await (await api("/ui/live/vehicles")).json();
      const seen = new Set(answer.vehicles.map((v) => v.vehicle_id));
      answer.vehicles.forEach(update);
      for (const [vehicle, el] of cards) if (!seen.has(vehicle)) { el.remove(); cards.delete(vehicle); }
      empty.hidden = cards.size > 0;
    } finally {
      setTimeout(poll, 1000);
    }
  }
  poll();
})();
