// One DICT_4X4_1000 marker at a time, random dwell, changes on requestAnimationFrame.
// Beside it (layout of shared/sync_markers.py, in marker modules: the marker's black square
// is [0,6]x[0,6], the screen 13x8 modules from (-3.5,-1)): the timing field, white in the
// one refresh in which the marker changes and black otherwise, and the reference ramp, cells
// of 4x4 ordered dither at 0, 1/4, 1/2, 3/4 and all of white.
"use strict";
(function () {
  const cfg = window.SYNC_CONFIG;
  const canvas = document.getElementById("screen");
  const ctx = canvas.getContext("2d");
  const NO_REPEAT_MS = 60000;
  const FIELD_BOX = [-3.0, -0.75, -1.5, 6.75];
  const RAMP_X = [7.5, 9.0];
  const RAMP_LEVELS = [0, 0.25, 0.5, 0.75, 1];
  const BAYER4 = [0, 8, 2, 10, 12, 4, 14, 6, 3, 11, 1, 9, 15, 7, 13, 5];
  let bits = null, ids = [], recent = [], current = null, nextChangeAt = 0, pulse = false;
  const patterns = RAMP_LEVELS.map((level) => {
    const tile = document.createElement("canvas");
    tile.width = tile.height = 4;
    const t = tile.getContext("2d");
    t.fillStyle = "#000";
    t.fillRect(0, 0, 4, 4);
    t.fillStyle = "#fff";
    BAYER4.forEach((v, k) => { if (v < Math.round(level * 16)) t.fillRect(k % 4, Math.floor(k / 4), 1, 1); });
    return ctx.createPattern(tile, "repeat");
  });

  function layout() {
    const module = Math.floor(Math.min(canvas.height / 8, canvas.width / 13));
    const x0 = Math.floor((canvas.width - module * 6) / 2);
    const y0 = Math.floor((canvas.height - module * 6) / 2);
    return { module, x0, y0 };
  }

  function fillBox(box, style) {  // box in marker modules
    const { module, x0, y0 } = layout();
    const xa = x0 + Math.round(box[0] * module), xb = x0 + Math.round(box[2] * module);
    const ya = y0 + Math.round(box[1] * module), yb = y0 + Math.round(box[3] * module);
    ctx.fillStyle = style;
    ctx.fillRect(xa, ya, xb - xa, yb - ya);
  }

  function drawField(on) {
    fillBox(FIELD_BOX, on ? "#fff" : "#000");
    pulse = on;
    document.body.dataset.pulse = on ? "1" : "0";
  }

  function resize() {
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(window.innerWidth * dpr);
    canvas.height = Math.round(window.innerHeight * dpr);
    if (current !== null) draw(current, false);
  }

  function pick(now) {
    while (recent.length && now - recent[0][0] >= NO_REPEAT_MS) recent.shift();
    const used = new Set(recent.map((r) => r[1]));
    let id;
    do { id = ids[Math.floor(Math.random() * ids.length)]; } while (used.has(id) || id === current);
    recent.push([now, id]);
    return id;
  }

  function draw(id, on) {
    // 4x4 bits + black border = 6 modules, plus a white quiet zone of one module: 8 modules.
    const { module, x0, y0 } = layout();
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
    const n = RAMP_LEVELS.length;
    RAMP_LEVELS.forEach((_, k) => fillBox([RAMP_X[0], 6 * k / n, RAMP_X[1], 6 * (k + 1) / n], patterns[k]));
    drawField(on);
    document.body.dataset.markerId = String(id);
  }

  // A GoPro at 59.94 fps locks to a ~60 Hz screen (every change at one phase of its frames)
  // and aligns worse; at 50, 75, 120 or 144 Hz it does not (docs/benchmarks.md, Alignment).
  const REFRESH_SAMPLES = 120;
  const refreshGaps = [];
  let lastFrameAt = null;

  function refreshAdvice(hz) {
    if (hz < 59.5 || hz > 60.5) return "";
    return `This screen refreshes at ${hz.toFixed(2)} Hz, a GoPro's 60 fps rate: the ` +
      "alignment is several times tighter on a 50, 75, 120 or 144 Hz mode, if the screen has one.";
  }
  window.syncRefreshAdvice = refreshAdvice;

  function measureRefresh(now) {
    if (lastFrameAt !== null) refreshGaps.push(now - lastFrameAt);
    lastFrameAt = now;
    if (refreshGaps.length !== REFRESH_SAMPLES) return;
    const sorted = refreshGaps.slice().sort((a, b) => a - b);
    const hz = Number((1000 / sorted[REFRESH_SAMPLES / 2]).toFixed(3));
    document.body.dataset.refreshHz = String(hz);
    const advice = refreshAdvice(hz);
    if (advice) document.getElementById("refresh-advice").textContent = advice;
  }

  function frame(now) {
    measureRefresh(now);
    if (now >= nextChangeAt) {
      current = pick(now);
      draw(current, true);  // the field is white in this refresh only
      const dwell = cfg.dwellMinMs + Math.random() * (cfg.dwellMaxMs - cfg.dwellMinMs);
      nextChangeAt = now + dwell;
    } else if (pulse) {
      drawField(false);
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
