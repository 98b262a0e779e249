// Shared by every dashboard page: calls to /v1 with the session cookie and the page's CSRF token.
"use strict";
window.egomotion = (function () {
  const meta = document.querySelector('meta[name="csrf-token"]');
  const csrf = meta ? meta.content : "";

  /** fetch() to the API; state-changing calls carry the session's CSRF token. Resolves to the Response. */
  function api(path, options = {}) {
    const method = (options.method || "GET").toUpperCase();
    const headers = Object.assign({}, options.headers || {});
    if (!["GET", "HEAD", "OPTIONS"].includes(method)) headers["X-CSRF-Token"] = csrf;
    return fetch(path, Object.assign({}, options, { method, headers, credentials: "same-origin" }));
  }

  /** The problem document of a failed response (RFC 9457), or a plain one made from its status. */
  async function problem(response) {
    try {
      return await response.json();
    } catch (e) {
      return { status: response.status, title: response.statusText, detail: `HTTP ${response.status}` };
    }
  }

  /** The printed form of a metric value: the server prints with the same rule. */
  function fixed(value, decimals) {
    return typeof value === "number" && isFinite(value) ? value.toFixed(decimals) : "n/a";
  }

  function setText(root, field, text) {
    root.querySelectorAll(`[data-field="${field}"]`).forEach((el) => { el.textContent = text; });
  }

  function setState(root, state) {
    root.querySelectorAll('[data-field="state"]').forEach((el) => {
      el.textContent = state;
      el.className = `badge state-${state}`;
    });
  }

  function setProgress(root, done, total) {
    root.querySelectorAll('[data-field="progress"]').forEach((el) => {
      el.max = total || 1;
      el.value = done;
    });
    const frames = root.querySelector('[data-field="frames"]');
    if (frames) frames.textContent = `${done} / ${total == null ? "?" : total}` + (frames.textContent.includes("frames") ? " frames" : "");
  }

  return { api, problem, fixed, setText, setState, setProgress, final: ["succeeded", "failed", "cancelled"] };
})();
