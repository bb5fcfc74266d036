// The Recipes area's pages. The recipe form: each change is checked by the server (the recipe's own rules,
// nothing written) and every broken rule is shown at its field; the form posts as a plain form and the server
// checks again on save. An upload form (data-upload) sends its file as the request body, the form token in a
// header. A feeder image's page (svg[data-label]) labels the washer clicked with the chosen brush. The preview
// (figure[data-preview]) is the chosen feeder image identified by the server with the geometry and vision
// fields as typed: a GET of a PNG, asked again after each change; the inspection (figure[data-inspection]) is a
// sample close-up inspected so, its drawing and its verdict in the caption.
"use strict";
(function () {
  const flash = document.getElementById("flash");
  const answer = window.hmi.answer;  // the reply read as hmi.js reads it (loaded first)

  function say(text, ok) {
    flash.textContent = text;
    flash.className = "flash " + (ok ? "ok" : "refused");
  }

  function checkAsTyped(form) {
    const state = document.getElementById("check-state");
    let timer = null;
    let asked = 0;

    function show(errors) {
      for (const el of form.querySelectorAll(".field-error")) {
        const text = errors[el.dataset.for] || "";
        el.textContent = text;
        const label = el.closest("label");
        if (label) label.classList.toggle("bad", !!text);
        const input = label && label.querySelector("input, textarea");
        if (input) input.toggleAttribute("aria-invalid", !!text);
      }
      const n = Object.keys(errors).length;
      state.textContent = n ? n + " field(s) break a rule" : "every rule holds";
      state.className = "help " + (n ? "refused" : "ok");
    }

    async function check() {
      const mine = ++asked;
      try {
        const r = await fetch(form.dataset.check, {
          method: "POST",
          body: new URLSearchParams(new FormData(form)),
          headers: { "X-Requested-With": "hmi" },
          credentials: "same-origin",
        });
        const reply = await answer(r);
        if (mine === asked) show(reply.errors || { "": reply.message || "no answer" });
      } catch (err) {
        state.textContent = "no answer from the cell: " + err;
      }
    }

    form.addEventListener("input", function () {
      clearTimeout(timer);
      timer = setTimeout(check, 250);
    });
  }

  function mib(n) {
    return (n / (1024 * 1024)).toFixed(1);
  }

  // The file as the body (streamed by the browser, never a form of 16 KB); the other fields in the query.
  function upload(form) {
    form.addEventListener("submit", async function (e) {
      e.preventDefault();
      const input = form.querySelector("input[type=file]");
      const file = input.files[0];
      if (!file) {
        say("refused: choose a file first", false);
        return;
      }
      const max = Number(form.dataset.maxBytes || 0);
      if (max && file.size > max) {  // told here: sent, it would be cut off by the server at its limit
        say("refused: " + file.name + " is " + mib(file.size) + " MiB; an image may be at most " + mib(max) + " MiB", false);
        return;
      }
      const query = new URLSearchParams({ file: file.name });
      for (const el of form.querySelectorAll("input:not([type=file]):not([type=hidden]), select")) query.set(el.name, el.value);
      say("uploading " + file.name + " (" + Math.round(file.size / 1024) + " kB) ...", true);
      try {
        const r = await fetch(form.getAttribute("action") + "?" + query, {
          method: "POST",
          body: file,
          headers: {
            "X-Requested-With": "hmi",
            "X-CSRF-Token": form.querySelector("input[name=csrf]").value,
            "Content-Type": "application/octet-stream",
          },
          credentials: "same-origin",
        });
        const reply = await answer(r);
        if (reply.ok && reply.next) window.location.assign(reply.next);
        else say(reply.message, reply.ok);
      } catch (err) {
        say("no answer from the cell: " + err, false);
      }
    });
  }

  function labelling(svg) {
    let brush = "correct";
    for (const b of document.querySelectorAll("button[data-brush]")) {
      b.addEventListener("click", function () {
        brush = b.dataset.brush;
        for (const o of document.querySelectorAll("button[data-brush]")) {
          o.classList.toggle("chosen", o === b);
          o.setAttribute("aria-pressed", o === b ? "true" : "false");
        }
      });
    }
    const circles = [...svg.querySelectorAll("circle.washer")];
    svg.addEventListener("click", async function (e) {
      const c = e.target.closest("circle.washer");
      if (!c) return;
      const body = new URLSearchParams({
        csrf: svg.dataset.csrf, x: c.getAttribute("cx"), y: c.getAttribute("cy"), label: brush,
      });
      try {
        const r = await fetch(svg.dataset.label, {
          method: "POST", body: body, headers: { "X-Requested-With": "hmi" }, credentials: "same-origin",
        });
        const reply = await answer(r);
        if (reply.ok) {
          reply.washers.forEach(function (word, i) {
            const el = circles[i];
            if (!el) return;
            for (const k of [...el.classList]) if (k.startsWith("label-")) el.classList.remove(k);
            el.classList.add("label-" + word);
            el.querySelector("title").textContent = word;
          });
          document.getElementById("label-summary").textContent = reply.message;
        }
        say(reply.message, reply.ok);
      } catch (err) {
        say("no answer from the cell: " + err, false);
      }
    });
  }

  function previewAsTyped(figure, form) {
    const select = document.getElementById("preview-image");
    const img = document.getElementById("preview-img");
    const state = document.getElementById("preview-state");
    const idle = state.textContent;
    let timer = null;

    function ask() {
      const query = new URLSearchParams({ image: select.value });
      if (form) {
        for (const [k, v] of new FormData(form)) if (k.startsWith("geometry.") || k.startsWith("vision.")) query.set(k, v);
      }
      img.src = figure.dataset.preview + "?" + query;
    }

    img.addEventListener("load", function () { state.textContent = idle; state.className = "help"; });
    img.addEventListener("error", function () {
      state.textContent = "no preview: the form breaks a rule, or the image cannot be identified";
      state.className = "help refused";
    });
    select.addEventListener("change", ask);
    if (form) {
      form.addEventListener("input", function () {
        clearTimeout(timer);
        timer = setTimeout(ask, 400);
      });
    }
  }

  // The sample close-up inspected by the server with the recipe as typed: the drawing (inspection.png) and, in
  // the caption, the verdict and whether it agrees with the close-up's label (inspection.json).
  function inspectionAsTyped(figure, form) {
    const select = document.getElementById("inspection-image");
    const img = document.getElementById("inspection-img");
    const state = document.getElementById("inspection-state");
    let timer = null;
    let asked = 0;

    async function ask() {
      const query = new URLSearchParams({ image: select.value });
      if (form) {
        for (const [k, v] of new FormData(form)) if (k.startsWith("geometry.") || k.startsWith("vision.")) query.set(k, v);
      }
      const mine = ++asked;  // a later question's answer wins over an earlier one still on its way
      img.src = figure.dataset.inspection + ".png?" + query;
      try {
        const r = await fetch(figure.dataset.inspection + ".json?" + query, { credentials: "same-origin" });
        const reply = await answer(r);
        if (mine !== asked) return;
        state.textContent = select.value + ": " + reply.message;
        state.className = "help " + (reply.ok && reply.label_agrees ? "ok" : "refused");
      } catch (err) {
        if (mine === asked) { state.textContent = "no answer from the cell: " + err; state.className = "help refused"; }
      }
    }

    select.addEventListener("change", ask);
    if (form) {
      form.addEventListener("input", function () {
        clearTimeout(timer);
        timer = setTimeout(ask, 400);
      });
    }
    ask();
  }

  const form = document.querySelector("form[data-check]");
  if (form) checkAsTyped(form);
  const figure = document.querySelector("figure[data-preview]");
  if (figure) previewAsTyped(figure, form);
  const inspection = document.querySelector("figure[data-inspection]");
  if (inspection) inspectionAsTyped(inspection, form);
  for (const f of document.querySelectorAll("form[data-upload]")) upload(f);
  const svg = document.querySelector("svg[data-label]");
  if (svg) labelling(svg);
})();
