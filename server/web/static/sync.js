// One DICT_4X4_1000 marker at a time, random dwell, changes on requestAnimationFrame.
"use strict";
(function () {
  const cfg = window.SYNC_CONFIG;
  const canvas = document.getElementById("screen");
  const ctx = canvas.getContext("2d");
  const NO_REPEAT_MS = 60000;
  let bits = null, ids = [], recent = [], current = null, nextChangeAt = 0;

  function resize() {
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(window.innerWidth * dpr);
    canvas.height = Math.round(window.innerHeight * dpr);
    if (current !== null) draw(current);
  }

  function pick(now) {
    while (recent.length && now - recent[0][0] >= NO_REPEAT_MS) recent.shift();
    const used = new Set(recent.map((r) => r[1]));
    let id;
    do { id = ids[Math.floor(Math.random() * ids.length)]; } while (used.has(id) || id === current);
    recent.push([now, id]);
    return id;
  }

  function draw(id) {
    // 4x4 bits + black border = 6 modules, plus a white quiet zone of one module: 8 modules.
    const side = Math.min(canvas.width, canvas.height);
    const module = Math.floor(side / 8);
    const x0 = Math.floor((canvas.width - module * 6) / 2);
    const y0 = Math.floor((canvas.height - module * 6) / 2);
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#000";
    ctx.fillRect(x0, y0, module * 6, module * 6);
    ctx.fillStyle = "#fff";
    const pattern = bits[id];
    for (let r = 0; r < 4; r++) {
      for (let c = 0; c < 4; c++) {
        if (pattern[r * 4 + c] === "1") ctx.fillRect(x0 + (c + 1) * module, y0 + (r + 1) * module, module, module);
      }
    }
    document.body.dataset.markerId = String(id);
  }

  function frame(now) {
    if (now >= nextChangeAt) {
      current = pick(now);
      draw(current);
      const dwell = cfg.dwellMinMs + Math.random() * (cfg.dwellMaxMs - cfg.dwellMinMs);
      nextChangeAt = now + dwell;
    }
    window.requestAnimationFrame(frame);
  }

  document.addEventListener("click", () => {
    if (!document.fullscreenElement && document.documentElement.requestFullscreen) {
      document.documentElement.requestFullscreen().catch(() => {});
    }
  });
  document.addEventListener("fullscreenchange", () => {
    document.body.classList.toggle("fullscreen", Boolean(document.fullscreenElement));
    resize();
  });
  window.addEventListener("resize", resize);

  fetch(cfg.markersUrl).then((r) => r.json()).then((data) => {
    bits = data.bits;
    ids = Object.keys(bits).map(Number);
    resize();
    window.requestAnimationFrame(frame);
  });
})();
