// Live updates and commands of the washer-cell HMI. No framework: the server renders every fragment; this
// replaces #status and #live with what /events pushes and posts the forms marked data-post without a reload.
"use strict";
(function () {
  const page = document.body.dataset.page;
  const flash = document.getElementById("flash");

  function connect() {
    const es = new EventSource("/events?page=" + encodeURIComponent(page));
    es.onmessage = function (e) {
      const parts = JSON.parse(e.data);
      for (const id in parts) {
        const el = document.getElementById(id);
        if (el) el.innerHTML = parts[id];
      }
      document.body.classList.remove("stale");
    };
    es.onerror = function () {
      document.body.classList.add("stale");  // shown greyed until the cell answers again
    };
  }

  document.addEventListener("submit", async function (e) {
    const form = e.target;
    if (!form.hasAttribute("data-post")) return;
    e.preventDefault();
    const body = new URLSearchParams(new FormData(form));
    if (e.submitter && e.submitter.name) body.set(e.submitter.name, e.submitter.value);
    if (e.submitter) e.submitter.disabled = true;  // one click, one command; the push re-enables it
    try {
      const r = await fetch(form.action, {
        method: "POST",
        body: body,
        headers: { "X-Requested-With": "hmi" },
        credentials: "same-origin",
      });
      const reply = await r.json();
      flash.textContent = reply.message;
      flash.className = "flash " + (reply.ok ? "ok" : "refused");
    } catch (err) {
      flash.textContent = "no answer from the cell: " + err;
      flash.className = "flash refused";
    }
  });

  if (document.getElementById("status")) connect();
})();
