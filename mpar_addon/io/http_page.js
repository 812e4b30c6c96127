// The http sink's projector page (mpar_addon/io/http.py serves it inside http_page.html; the
// module docstring there describes the endpoints it reads and the messages of /vector).
"use strict";
(() => {
  const P = new URLSearchParams(location.search);
  const token = P.get("token") || "";
  const holdMs = Number(P.get("hold")) || 2000;
  const q = token ? "?token=" + encodeURIComponent(token) : "";
  // This page's id on its stream: a reconnect takes over the slot its old stream held.
  const sid = Array.from(crypto.getRandomValues(new Uint8Array(12)), (b) => b.toString(16).padStart(2, "0")).join("");
  // "vector": the page draws the worker's display list itself; "mjpeg": it shows JPEG frames.
  const mode = (P.get("mode") || document.documentElement.dataset.mode || "vector") === "mjpeg" ? "mjpeg" : "vector";
  const canvas = document.getElementById("c");
  // MJPEG: "bitmaprenderer" hands the decoded bitmap to the canvas without a copy; a 2D context's
  // drawImage copies 1920x1080 pixels per frame (several ms in software rendering).
  const bmr = mode === "mjpeg" && P.get("canvas") !== "2d" ? canvas.getContext("bitmaprenderer") : null;
  const ctxOpts = { alpha: false, desynchronized: P.get("desync") === "1" };
  let ctx = bmr ? null : canvas.getContext("2d", ctxOpts);
  const msg = document.getElementById("msg");
  const S = (window.mpar = {
    mode, state: "connecting", connects: 0, received: 0, frames: 0, painted: 0, skipped: 0,
    lastSeq: -1, lastCaptureS: null, offsetMs: null, rttMs: null, blank: true, errors: 0,
    lastError: null, fullscreen: false, fullscreenRequested: false, fullscreenError: null,
    renderer: bmr ? "bitmaprenderer" : (mode === "vector" ? "vector" : "2d"), decodeMs: null,
    drawMs: null, presentLagMs: null, patches: 0, fallbackFrames: 0,
  });
  const ema = (old, v) => (old === null ? v : old + 0.05 * (v - old));
  let lastFrameAt = -1e9, reports = [], pending = null, decoding = false;
  let toDraw = null, rafPending = false, backoff = 250;
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  async function syncClock() {
    let best = null;
    for (let i = 0; i < 5; i++) {
      const t0 = performance.now();
      const r = await fetch("/clock" + q, { cache: "no-store" });
      if (!r.ok) throw new Error("clock HTTP " + r.status);
      const j = await r.json();
      const t1 = performance.now();
      if (!best || t1 - t0 < best.rtt) best = { rtt: t1 - t0, off: j.t * 1000 - (t0 + t1) / 2 };
    }
    S.offsetMs = best.off;
    S.rttMs = best.rtt;
  }

  class Buf {
    constructor() { this.a = new Uint8Array(1 << 20); this.s = 0; this.n = 0; }
    push(c) {
      if (this.n + c.length > this.a.length) {
        const live = this.n - this.s;
        if (live + c.length > this.a.length) {
          let cap = this.a.length * 2;
          while (cap < live + c.length) cap *= 2;
          const b = new Uint8Array(cap);
          b.set(this.a.subarray(this.s, this.n));
          this.a = b;
        } else {
          this.a.copyWithin(0, this.s, this.n);
        }
        this.n = live; this.s = 0;
      }
      this.a.set(c, this.n); this.n += c.length;
    }
    headerEnd() {
      const a = this.a;
      for (let i = this.s; i + 3 < this.n; i++) {
        if (a[i] === 13 && a[i + 1] === 10 && a[i + 2] === 13 && a[i + 3] === 10) return i;
      }
      return -1;
    }
  }

  function parseHeaders(text) {
    const h = {};
    for (const line of text.split("\r\n")) {
      const k = line.indexOf(":");
      if (k > 0 && !line.startsWith("--")) h[line.slice(0, k).trim().toLowerCase()] = line.slice(k + 1).trim();
    }
    return h;
  }

  async function openStream(path) {
    const r = await fetch(path + (q ? q + "&" : "?") + "sid=" + sid, { cache: "no-store" });
    if (!r.ok) throw new Error(path + " HTTP " + r.status);
    S.state = "streaming"; S.connects++; backoff = 250;
    return r.body.getReader();
  }

  // ---- MJPEG ---------------------------------------------------------------------------------
  async function readMjpeg() {
    const rd = await openStream("/stream");
    const B = new Buf();
    let need = null, hdr = null;
    for (;;) {
      const { value, done } = await rd.read();
      if (done) throw new Error("stream ended");
      B.push(value);
      for (;;) {
        if (need === null) {
          const e = B.headerEnd();
          if (e < 0) break;
          hdr = parseHeaders(new TextDecoder().decode(B.a.subarray(B.s, e)));
          B.s = e + 4;
          need = parseInt(hdr["content-length"], 10);
          if (!(need >= 0)) throw new Error("part without Content-Length");
        }
        if (B.n - B.s < need) break;
        const jpeg = B.a.slice(B.s, B.s + need);
        B.s += need; need = null;
        S.received++;
        pending = { seq: Number(hdr["x-frame-seq"]), cap: Number(hdr["x-capture-timestamp"]), jpeg };
        if (!decoding) decodeNext();
      }
    }
  }

  const decodeJpeg = (bytes) => createImageBitmap(new Blob([bytes], { type: "image/jpeg" }), {
    colorSpaceConversion: "none", premultiplyAlpha: "none", imageOrientation: "none",
  });

  async function decodeNext() {
    decoding = true;
    while (pending) {
      const f = pending; pending = null;
      try {
        const t0 = performance.now();
        const bmp = await decodeJpeg(f.jpeg);
        S.decodeMs = ema(S.decodeMs, performance.now() - t0);
        if (toDraw) { if (toDraw.bmp) toDraw.bmp.close(); S.skipped++; }
        toDraw = { bmp, f };
        if (!rafPending) { rafPending = true; requestAnimationFrame(drawNow); }
      } catch (e) { S.errors++; S.lastError = String(e); }
    }
    decoding = false;
  }

  // ---- vector --------------------------------------------------------------------------------
  // Messages: u32 length (little endian), then "MPP1" u32 id PNG (a raster patch, sent before the
  // first frame that uses it) or "MPF1" u32 jsonLen u32 nCounts u32 nFloats, the JSON header,
  // padding to 4, Int32 point counts, Float32 x,y canvas coordinates, an optional full-frame JPEG.
  let patches = new Map();  // id -> Promise<ImageBitmap>; mirrors what the server thinks we hold
  const tiles = new Map();  // "id/cell/quiet" -> canvas with the marker and its quiet zone
  let chain = Promise.resolve();

  async function readVector() {
    const rd = await openStream("/vector");
    patches = new Map();
    const B = new Buf();
    for (;;) {
      const { value, done } = await rd.read();
      if (done) throw new Error("stream ended");
      B.push(value);
      for (;;) {
        if (B.n - B.s < 4) break;
        const a = B.a, s = B.s;
        const len = (a[s] | (a[s + 1] << 8) | (a[s + 2] << 16) | (a[s + 3] << 24)) >>> 0;
        if (len < 8 || len > 256 * 1024 * 1024) throw new Error("bad message length " + len);
        if (B.n - s - 4 < len) break;
        const m = a.slice(s + 4, s + 4 + len);  // its own buffer: typed views start aligned
        B.s = s + 4 + len;
        onVectorMessage(m);
      }
    }
  }

  function onVectorMessage(m) {
    const dv = new DataView(m.buffer);
    const magic = String.fromCharCode(m[0], m[1], m[2], m[3]);
    if (magic === "MPP1") {
      const id = dv.getUint32(4, true);
      patches.set(id, createImageBitmap(new Blob([m.subarray(8)], { type: "image/png" })));
      S.patches++;
      return;
    }
    if (magic !== "MPF1") throw new Error("unknown message " + magic);
    const jl = dv.getUint32(4, true), nc = dv.getUint32(8, true), nf = dv.getUint32(12, true);
    const hdr = JSON.parse(new TextDecoder().decode(m.subarray(16, 16 + jl)));
    let off = (16 + jl + 3) & ~3;
    const counts = new Int32Array(m.buffer, off, nc); off += 4 * nc;
    const xy = new Float32Array(m.buffer, off, nf); off += 4 * nf;
    S.received++;
    const used = new Map(), waits = [];
    for (const op of hdr.ops) {
      if (op[0] !== "R") continue;
      const p = patches.get(op[1]);
      if (!p) throw new Error("raster patch " + op[1] + " never received");
      used.set(op[1], p);
      waits.push(p);
    }
    patches = used;  // the server re-sends a patch the previous frame did not use
    if (hdr.jpeg) { waits.push(decodeJpeg(m.subarray(off, off + hdr.jpeg))); S.fallbackFrames++; }
    const f = { seq: hdr.seq, cap: hdr.cap, hdr, counts, xy };
    const ready = Promise.all(waits);
    chain = chain.then(() => ready).then((imgs) => {
      f.imgs = imgs;
      if (toDraw) S.skipped++;
      toDraw = { f };
      if (!rafPending) { rafPending = true; requestAnimationFrame(drawNow); }
    }).catch((e) => { S.errors++; S.lastError = String(e); });
  }

  function tileCanvas(t, quiet) {
    const key = t[0] + "/" + t[3] + "/" + quiet;
    let c = tiles.get(key);
    if (c) return c;
    const cell = t[3], hex = t[4], n = 8 * cell + 2 * quiet;
    c = document.createElement("canvas");
    c.width = n; c.height = n;
    const g = c.getContext("2d");
    g.fillStyle = "#fff"; g.fillRect(0, 0, n, n);
    g.fillStyle = "#000";
    for (let k = 0; k < 64; k++) {
      const bit = (parseInt(hex[k >> 2], 16) >> (3 - (k & 3))) & 1;  // 1 = white cell
      if (!bit) g.fillRect(quiet + (k & 7) * cell, quiet + (k >> 3) * cell, cell, cell);
    }
    if (tiles.size > 256) tiles.clear();
    tiles.set(key, c);
    return c;
  }

  function drawVector(f) {
    const h = f.hdr, xy = f.xy, counts = f.counts;
    if (canvas.width !== h.w || canvas.height !== h.h) {
      canvas.width = h.w; canvas.height = h.h;
      ctx = canvas.getContext("2d", ctxOpts);
    }
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.globalAlpha = 1;
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, h.w, h.h);
    let ci = 0, pi = 0, ri = 0;
    const imgs = f.imgs;
    if (h.jpeg) ctx.drawImage(imgs[imgs.length - 1], 0, 0);
    const path = () => {
      const n = counts[ci++];
      ctx.moveTo(xy[pi], xy[pi + 1]);
      for (let k = 1; k < n; k++) ctx.lineTo(xy[pi + 2 * k], xy[pi + 2 * k + 1]);
      pi += 2 * n;
    };
    ctx.lineJoin = "round"; ctx.lineCap = "round";
    for (const op of h.ops) {
      switch (op[0]) {
        case "L":  // ["L", colour, width, closed, pieces]
          ctx.beginPath();
          for (let k = 0; k < op[4]; k++) { path(); if (op[3]) ctx.closePath(); }
          ctx.strokeStyle = op[1]; ctx.lineWidth = op[2]; ctx.stroke();
          break;
        case "G":  // ["G", colour, outline colour or null, outline width]
          ctx.beginPath(); path(); ctx.closePath();
          ctx.fillStyle = op[1]; ctx.fill();
          if (op[2]) { ctx.strokeStyle = op[2]; ctx.lineWidth = op[3]; ctx.stroke(); }
          break;
        case "T": {  // ["T", colour, text, x, y (baseline left), cap height, width, stroke]
          ctx.save();
          ctx.font = (op[5] / 0.73).toFixed(2) + "px sans-serif";
          ctx.textBaseline = "alphabetic";
          const w = ctx.measureText(op[2]).width;
          ctx.translate(op[3], op[4]);
          if (w > 0 && op[6] > 0) ctx.scale(op[6] / w, 1);
          ctx.fillStyle = op[1]; ctx.fillText(op[2], 0, 0);
          ctx.restore();
          break;
        }
        case "R":  // ["R", patch id, x0, y0]
          ctx.drawImage(imgs[ri++], op[2], op[3]);
          break;
      }
    }
    ctx.fillStyle = "#000";
    for (let k = 0; k < h.nd; k++) { ctx.beginPath(); path(); ctx.closePath(); ctx.fill(); }
    for (const t of h.tiles) ctx.drawImage(tileCanvas(t, h.q), t[1] - h.q, t[2] - h.q);
  }

  // ---- common --------------------------------------------------------------------------------
  function drawNow() {
    rafPending = false;
    const d = toDraw; toDraw = null;
    if (!d) return;
    const t0 = performance.now();
    if (d.bmp) {
      if (canvas.width !== d.bmp.width || canvas.height !== d.bmp.height) {
        canvas.width = d.bmp.width; canvas.height = d.bmp.height;
      }
      if (bmr) {
        bmr.transferFromImageBitmap(d.bmp);  // the canvas now owns the bitmap
      } else {
        ctx.drawImage(d.bmp, 0, 0);
        d.bmp.close();
      }
    } else {
      try { drawVector(d.f); } catch (e) { S.errors++; S.lastError = String(e); return; }
    }
    S.drawMs = ema(S.drawMs, performance.now() - t0);
    S.frames++; S.lastSeq = d.f.seq; S.lastCaptureS = d.f.cap; S.blank = false;
    lastFrameAt = performance.now();
    // A task queued from an animation-frame callback runs once that frame's rendering (style,
    // layout, paint, commit to the compositor) is done: that is the paint time reported.  The
    // next animation frame (the frame after, when the compositor has presented this one) is
    // kept as presentLagMs, for benchmarks that want the more conservative figure.
    setTimeout(() => {
      const tPaint = performance.now();
      S.painted++;
      if (S.offsetMs !== null && reports.length < 1000) reports.push([d.f.seq, (tPaint + S.offsetMs) / 1000]);
      requestAnimationFrame(() => { S.presentLagMs = ema(S.presentLagMs, performance.now() - tPaint); });
    }, 0);
  }

  function blank() {
    if (bmr) {
      bmr.transferFromImageBitmap(null);  // transparent: the black page shows through
    } else {
      ctx.setTransform(1, 0, 0, 1, 0, 0);
      ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    }
    S.blank = true;
  }

  setInterval(() => {
    if (!reports.length) return;
    const body = JSON.stringify({ reports }); reports = [];
    fetch("/paint" + q, { method: "POST", body, headers: { "Content-Type": "application/json" }, cache: "no-store" })
      .catch(() => {});
  }, 500);

  setInterval(() => {
    if (!S.blank && performance.now() - lastFrameAt > holdMs) {
      blank();
    }
    msg.textContent = S.state === "streaming" ? "" : "MPAR: " + S.state;
  }, 100);

  setInterval(() => { if (S.state === "streaming") syncClock().catch(() => {}); }, 10000);

  function goFullscreen() {
    S.fullscreenRequested = true;
    const el = document.documentElement;
    if (document.fullscreenElement || !el.requestFullscreen) return;
    el.requestFullscreen({ navigationUI: "hide" }).then(() => { S.fullscreenError = null; })
      .catch((e) => { S.fullscreenError = String(e); });
  }
  document.addEventListener("fullscreenchange", () => { S.fullscreen = !!document.fullscreenElement; });
  for (const ev of ["click", "keydown", "touchend"]) addEventListener(ev, goFullscreen);
  goFullscreen();
  if (navigator.wakeLock) navigator.wakeLock.request("screen").catch(() => {});

  (async () => {
    for (;;) {
      try { await syncClock(); await (mode === "vector" ? readVector() : readMjpeg()); }
      catch (e) { S.lastError = String(e); }
      S.state = "reconnecting";
      await sleep(backoff);
      backoff = Math.min(backoff * 2, 2000);
    }
  })();
})();
