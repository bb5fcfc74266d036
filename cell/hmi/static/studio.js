// The Recipes area's form: each change is checked by the server (the recipe's own rules, nothing written) and
// every broken rule is shown at its field. The form posts as a plain form; the server checks again on save.
"use strict";
(function () {
  const form = document.querySelector("form[data-check]");
  if (!form) return;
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
      const reply = await r.json();
      if (mine === asked) show(reply.errors || { "": reply.message || "no answer" });
    } catch (err) {
      state.textContent = "no answer from the cell: " + err;
    }
  }

  form.addEventListener("input", function () {
    clearTimeout(timer);
    timer = setTimeout(check, 250);
  });
})();
