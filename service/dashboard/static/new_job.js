// New job: submit to POST /v1/jobs (upload or server path) and show the API's validation errors by their field.
"use strict";
(function () {
  const { api, problem } = window.egomotion;
  const form = document.querySelector("[data-new-job]");
  const status = form.querySelector("[data-status]");
  const button = form.querySelector("[data-submit]");

  function source() {
    const checked = form.querySelector('input[name="source"]:checked');
    return checked ? checked.value : "upload";
  }
  function showSource() {
    form.querySelectorAll("[data-source]").forEach((el) => { el.hidden = el.dataset.source !== source(); });
  }
  form.querySelectorAll('input[name="source"]').forEach((el) => el.addEventListener("change", showSource));
  showSource();

  function clearErrors() {
    form.querySelectorAll("[data-error-for]").forEach((el) => { el.hidden = true; el.textContent = ""; });
    form.querySelectorAll("[aria-invalid]").forEach((el) => el.removeAttribute("aria-invalid"));
  }
  /** A readable message for one of the API's errors: the field's name and what it expects (the input's
   *  data-expect) for a validation error of the model (those carry a pydantic type and say it as a pattern),
   *  else the API's own message, which says it already. */
  function readable(error) {
    const field = error.field || "";
    const name = field.split(".").pop();
    const input = name ? form.querySelector(`[name="${CSS.escape(name)}"][data-expect]`) : null;
    if (input && error.type) {
      const given = input.value.trim();
      return `${name}: ${input.dataset.expect}` + (given ? ` (not "${given}")` : "");
    }
    const message = error.message || "invalid value";
    return name && !message.startsWith(name) ? `${name}: ${message}` : message;
  }

  function showError(field, message) {
    // a field the form has a place for, else the box at the top ("options" as a whole goes there too)
    if (source() === "path" && (field === "sequence" || field === "path")) field = "path";
    const slot = form.querySelector(`[data-error-for="${CSS.escape(field || "*")}"]`) || form.querySelector('[data-error-for="*"]');
    slot.textContent = slot.textContent ? `${slot.textContent}; ${message}` : message;
    slot.hidden = false;
    const input = slot.id ? form.querySelector(`[aria-describedby~="${slot.id}"]`) : null;
    if (input) input.setAttribute("aria-invalid", "true");
  }

  function options() {
    const value = (name) => form.elements[name].value.trim();
    const chosen = { frontend: value("frontend"), size: value("size"), motion_prior: form.elements.motion_prior.checked };
    if (value("checkpoint")) chosen.checkpoint = value("checkpoint");
    if (value("task") !== "estimate") {
      chosen.task = value("task");
      if (value("adapt_minutes")) {
        const minutes = Number(value("adapt_minutes"));
        chosen.adapt_minutes = Number.isFinite(minutes) ? minutes : value("adapt_minutes"); // the API says what is wrong
      }
      if (value("task") === "adapt" && value("model_name")) chosen.model_name = value("model_name");
    }
    if (value("max_frames")) {
      const n = Number(value("max_frames"));
      chosen.max_frames = Number.isInteger(n) ? n : value("max_frames"); // the API says what is wrong with it
    }
    return chosen;
  }

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    clearErrors();
    let request;
    if (source() === "upload") {
      const file = form.elements.archive.files[0];
      if (!file) { showError("archive", "choose an archive to upload"); return; }
      const body = new FormData();
      body.append("archive", file);
      if (form.elements.sequence.value.trim()) body.append("sequence", form.elements.sequence.value.trim());
      body.append("options", JSON.stringify(options()));
      request = { method: "POST", body };
    } else {
      const choice = form.elements.server_sequence.value;  // "path|sequence", or "path|" for a bag or EuRoC folder
      const path = choice.slice(0, choice.lastIndexOf("|")), sequence = choice.slice(choice.lastIndexOf("|") + 1);
      const job = sequence ? { path, sequence, options: options() } : { path, options: options() };
      request = { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(job) };
    }
    button.disabled = true;
    status.textContent = "Submitting…";
    try {
      const response = await api("/v1/jobs", request);
      if (response.status === 202) {
        const job = await response.json();
        status.textContent = "Queued.";
        window.location.assign(`/ui/jobs/${job.id}`);
        return;
      }
      const p = await problem(response);
      const errors = p.errors && p.errors.length ? p.errors : [{ field: p.field, message: p.detail || p.title }];
      errors.forEach((e) => showError(e.field, readable(e)));
      const fields = new Set(errors.map((e) => e.field).filter(Boolean)).size;
      const which = fields === 1 ? "the field" : `the ${fields} fields`;
      status.textContent = fields ? `Not submitted: correct ${which} marked above.` : "Not submitted: see the message at the top.";
    } catch (e) {
      showError("*", `the server could not be reached: ${e}`);
      status.textContent = "";
    } finally {
      button.disabled = false;
    }
  });
})();
