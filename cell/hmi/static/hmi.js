// Live updates and commands of the washer-cell HMI. No framework: the server renders every fragment; this
// brings #status and #live to what /events pushes and posts the forms marked data-post without a reload.
// A button with data-confirm (an irreversible physical action) first asks its question in #confirm.
"use strict";
(function () {
  const page = document.body.dataset.page;
  const flash = document.getElementById("flash");
  const dialog = document.getElementById("confirm");
  let pending = null;  // the form and button waiting for the operator's answer in #confirm

  // Make the attributes of element `el` those of `want`.
  function syncAttributes(el, want) {
    for (const a of [...el.attributes]) if (!want.hasAttribute(a.name)) el.removeAttribute(a.name);
    for (const a of [...want.attributes]) if (el.getAttribute(a.name) !== a.value) el.setAttribute(a.name, a.value);
  }

  // Make the children of `el` those of `want`, changing in place what is the same element at the same place
  // (same tag and id): a button the operator is tapping stays the same button while a push updates the page,
  // so no tap falls between an old button and its replacement.
  function morph(el, want) {
    const have = [...el.childNodes];
    const wanted = [...want.childNodes];
    wanted.forEach(function (w, i) {
      const h = have[i];
      if (h === undefined) {
        el.appendChild(w);
      } else if (h.nodeType !== w.nodeType || h.nodeName !== w.nodeName || (h.id || "") !== (w.id || "")) {
        el.replaceChild(w, h);
      } else if (h.nodeType === Node.ELEMENT_NODE) {
        syncAttributes(h, w);
        morph(h, w);
      } else if (h.nodeValue !== w.nodeValue) {
        h.nodeValue = w.nodeValue;
      }
    });
    for (const h of have.slice(wanted.length)) el.removeChild(h);
  }

  function connect() {
    const es = new EventSource("/events?page=" + encodeURIComponent(page));
    es.onmessage = function (e) {
      const parts = JSON.parse(e.data);
      for (const id in parts) {
        const el = document.getElementById(id);
        if (!el) continue;
        const want = document.createElement("template");
        want.innerHTML = parts[id];
        morph(el, want.content);
      }
      document.body.classList.remove("stale");
    };
    es.onerror = function () {
      document.body.classList.add("stale");  // shown greyed until the cell answers again
    };
  }

  // ok: true (taken), false (refused), null (sent, no answer yet)
  function say(text, ok) {
    flash.textContent = text;
    flash.className = "flash " + (ok === null ? "pending" : ok ? "ok" : "refused");
  }

  // The cell's JSON reply; a refusal a layer below the app sends as plain text (a size limit, too many requests
  // at once) is shown with its status rather than lost in a parse error. Also studio.js's (window.hmi).
  async function answer(r) {
    const text = await r.text();
    try {
      return JSON.parse(text);
    } catch (err) {
      return { ok: false, message: "refused (" + r.status + "): " + text.trim() };
    }
  }
  window.hmi = { answer: answer };

  async function post(form, submitter, confirmed) {
    const body = new URLSearchParams(new FormData(form));
    if (submitter && submitter.name) body.set(submitter.name, submitter.value);
    if (confirmed) body.set("confirmed", "yes");
    if (submitter) submitter.disabled = true;  // one click, one command; the push re-enables it
    // said at once: a tap that sent something is told from one that fell on a button a push had just disabled
    say((submitter ? submitter.textContent.trim() : "request") + ": sent, waiting for the cell", null);
    try {
      // getAttribute: form.action would be a <button name="action"> of the form, not the URL
      const r = await fetch(form.getAttribute("action"), {
        method: "POST",
        body: body,
        headers: { "X-Requested-With": "hmi" },
        credentials: "same-origin",
      });
      const reply = await answer(r);
      say(reply.message, reply.ok);
    } catch (err) {
      say("no answer from the cell: " + err, false);
    }
  }

  document.addEventListener("submit", function (e) {
    const form = e.target;
    if (!form.hasAttribute("data-post")) return;
    e.preventDefault();
    const submitter = e.submitter || null;
    if (submitter && submitter.dataset.confirm && dialog) {
      pending = { form: form, submitter: submitter };
      document.getElementById("confirm-text").textContent = submitter.dataset.confirm;
      document.getElementById("confirm-yes").textContent = "Yes: " + submitter.textContent.trim();
      dialog.showModal();
      return;
    }
    post(form, submitter, false);
  });

  if (dialog) {
    document.getElementById("confirm-yes").addEventListener("click", function () {
      const p = pending;
      pending = null;
      dialog.close();
      if (p) post(p.form, p.submitter, true);
    });
    document.getElementById("confirm-no").addEventListener("click", function () {
      pending = null;
      dialog.close();
      say("cancelled: nothing was sent to the cell", true);
    });
    dialog.addEventListener("cancel", function () {
      pending = null;  // Esc: as Cancel
    });
  }

  if (document.getElementById("status")) connect();
})();
