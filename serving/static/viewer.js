// PrismAD viewer: plays a sequence through this server's own /v1 API.
// Plain JavaScript, no framework, nothing loaded from elsewhere.
//
// Frames come from POST /v1/demo/frames (a synthetic scene the server renders) or from the
// user's files; each goes to POST /v1/plan as multipart (six images + meta), with the top-K,
// the expert mask and the command chosen here, and the answer is drawn: camera images, a BEV
// (map, agents and their motion, plan modes, the plan, the ground truth where the source has
// it), the motion / planning weights per expert, the timing and the FPS.
"use strict";

(() => {
  const CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT",
                   "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"];  // docs/ARCHITECTURE.md §2 order
  const EXPERTS = ["interaction", "geometry", "intent"];
  const COMMANDS = ["right", "left", "straight"];
  const HEADS = ["motion", "planning"];
  const CHUNK = 8;  // frames per /v1/demo/frames request (the server's limit)
  const MAP_COLOURS = { divider: "#f0a030", ped_crossing: "#40a0ff", boundary: "#e8e8e8" };
  const AGENT_MIN_SCORE = 0.3;
  const MAP_MIN_SCORE = 0.3;

  const $ = (id) => document.getElementById(id);
  const view = {
    source: null,      // the frame source being played
    cursor: 0,         // next frame to send
    sequence: null,    // sequence_id of the current run
    playing: false,
    busy: false,
    updates: 0,        // frames drawn since the page opened
    shownAt: [],       // performance.now() of the last frames drawn (FPS)
    model: null,
  };

  class ApiError extends Error {
    constructor(status, message) { super(message); this.status = status; }
  }

  // -- the API ---------------------------------------------------------------------------
  function authHeaders() {
    const key = $("api-key").value.trim();
    return key ? { Authorization: "Bearer " + key } : {};
  }

  async function api(path, options = {}) {
    const response = await fetch(path, {
      ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
    let body = null;
    try { body = await response.json(); } catch (_) { body = null; }
    if (!response.ok) {
      const detail = body && body.detail ? body.detail : response.statusText;
      throw new ApiError(response.status, `${path}: ${response.status} ${detail}`);
    }
    return body;
  }

  function setStatus(text, state = "idle") {
    const el = $("status");
    el.textContent = text;
    el.dataset.state = state;
  }

  function showError(err) {
    const msg = err && err.status === 401
      ? "this server needs an API key: type it in the API key field"
      : String(err && err.message ? err.message : err);
    setStatus(msg, "error");
  }

  async function loadModel() {
    try {
      const m = await api("/v1/model");
      view.model = m;
      $("model-info").textContent =
        `model ${m.id} · ${m.backend} · config ${m.config} · input ${m.image_width}x${m.image_height}`;
      $("top-k").value = String(m.default_top_k);
      setStatus("ready", "idle");
      return true;
    } catch (err) {
      if (err.status === 503) {  // still loading or warming up: ask again shortly
        $("model-info").textContent = "model: loading…";
        setStatus("waiting for the model to load");
        await new Promise((r) => setTimeout(r, 2000));
        return loadModel();
      }
      $("model-info").textContent = "model: not available";
      showError(err);
      return false;
    }
  }

  // -- frame sources -----------------------------------------------------------------------
  function base64Blob(b64, type) {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Blob([bytes], { type });
  }

  class SyntheticSource {
    constructor(split, scene, start, count) {
      this.split = split; this.scene = scene; this.start = start;
      this.length = Math.max(0, Math.min(count, 40 - start));
      this.chunks = new Map();  // chunk offset -> Promise of frames
      this.label = `synthetic ${split} scene ${scene}`;
    }

    chunk(offset) {
      if (!this.chunks.has(offset)) {
        const count = Math.min(CHUNK, this.length - offset);
        const body = JSON.stringify({ split: this.split, scene: this.scene,
                                      start: this.start + offset, count });
        const p = api("/v1/demo/frames", { method: "POST", body,
                                           headers: { "Content-Type": "application/json" } })
          .then((doc) => doc.frames.map((f) => ({
            index: f.index,
            meta: f.meta,
            groundTruth: f.ground_truth,
            blobs: Object.fromEntries(CAMERAS.map((c) => [c, base64Blob(f.images[c], "image/jpeg")])),
            urls: Object.fromEntries(CAMERAS.map((c) => [c, "data:image/jpeg;base64," + f.images[c]])),
          })));
        p.catch(() => this.chunks.delete(offset));  // a failed chunk is asked for again
        this.chunks.set(offset, p);
        for (const key of this.chunks.keys()) {  // keep the chunk before, this one and the next
          if (key < offset - CHUNK) this.chunks.delete(key);
        }
      }
      return this.chunks.get(offset);
    }

    async get(i) {
      const offset = Math.floor(i / CHUNK) * CHUNK;
      const frames = await this.chunk(offset);
      const next = offset + CHUNK;
      if (next < this.length && i >= offset + CHUNK / 2) this.chunk(next);  // prefetch
      return frames[i - offset];
    }

    close() { this.chunks.clear(); }
  }

  // The user's frames: files named with a camera name (e.g. 0003_CAM_FRONT.jpg) and, per
  // frame, an optional meta JSON (0003.json or 0003_meta.json; FrameMeta fields, plus
  // "ground_truth" as /v1/demo/frames gives it, drawn and not sent). Files without a frame
  // prefix (CAM_FRONT.jpg, meta.json) are one frame.
  class FileSource {
    constructor(files) {
      const byLength = [...CAMERAS].sort((a, b) => b.length - a.length);
      const groups = new Map();
      const group = (key) => {
        if (!groups.has(key)) groups.set(key, { key, images: {}, metaFile: null });
        return groups.get(key);
      };
      const clean = (s) => s.replace(/^[\s_.\-]+|[\s_.\-]+$/g, "");
      this.ignored = [];
      for (const file of files) {
        const base = file.name.replace(/\.[^.]+$/, "");
        if (/\.json$/i.test(file.name)) {
          group(clean(base.replace(/meta$/i, ""))).metaFile = file;
          continue;
        }
        const cam = byLength.find((c) => base.toUpperCase().includes(c));
        if (!cam) { this.ignored.push(file.name); continue; }
        const at = base.toUpperCase().indexOf(cam);
        group(clean(base.slice(0, at) + base.slice(at + cam.length))).images[cam] = file;
      }
      const all = [...groups.values()];
      const withImages = all.filter((g) => Object.keys(g.images).length);
      const lone = all.filter((g) => !Object.keys(g.images).length && g.metaFile);
      if (withImages.length === 1 && !withImages[0].metaFile && lone.length === 1) {
        withImages[0].metaFile = lone[0].metaFile;  // one frame, one meta: whatever their names
      }
      this.frames = withImages.sort((a, b) => a.key.localeCompare(b.key, undefined, { numeric: true }));
      const incomplete = this.frames.filter((g) => CAMERAS.some((c) => !g.images[c]));
      if (!this.frames.length) throw new Error("no camera images among the files (names must contain CAM_FRONT, CAM_BACK_LEFT, ...)");
      if (incomplete.length) {
        const g = incomplete[0];
        throw new Error(`frame "${g.key || "(no prefix)"}" lacks ${CAMERAS.filter((c) => !g.images[c]).join(", ")}`);
      }
      this.length = this.frames.length;
      this.urls = [];
      this.label = `${this.length} frame(s) from files`;
    }

    async get(i) {
      const g = this.frames[i];
      let meta = {};
      if (g.metaFile) {
        try { meta = JSON.parse(await g.metaFile.text()); } catch (_) {
          throw new Error(`${g.metaFile.name}: not valid JSON`);
        }
      }
      const groundTruth = meta.ground_truth || null;
      delete meta.ground_truth;
      if (meta.command === undefined) meta.command = "straight";
      if (meta.timestamp_us === undefined) meta.timestamp_us = i * 500000;
      if (!g.urls) {
        g.urls = Object.fromEntries(CAMERAS.map((c) => [c, URL.createObjectURL(g.images[c])]));
        this.urls.push(...Object.values(g.urls));
      }
      return { index: i, meta, groundTruth, blobs: g.images, urls: g.urls };
    }

    close() { for (const u of this.urls) URL.revokeObjectURL(u); }
  }

  function makeSource() {
    if ($("source").value === "files") {
      const files = $("files").files;
      if (!files || !files.length) return null;
      return new FileSource(files);
    }
    const int = (id, lo, hi) => Math.min(hi, Math.max(lo, parseInt($(id).value, 10) || 0));
    return new SyntheticSource($("split").value, int("scene", 0, 9999), int("start", 0, 39),
                               int("count", 1, 40));
  }

  // -- one frame ---------------------------------------------------------------------------
  function newSequence() {
    view.sequence = "viewer-" + Math.random().toString(36).slice(2, 10) + "-" + Date.now().toString(36);
  }

  function requestMeta(frame, i, length) {
    const meta = { ...frame.meta };
    meta.sequence_id = view.sequence;
    meta.sequence_start = i === 0;
    meta.sequence_end = i === length - 1;
    meta.top_k = parseInt($("top-k").value, 10);
    meta.experts = EXPERTS.filter((e) => $("expert-" + e).checked);
    const cmd = $("command").value;
    if (cmd !== "auto") meta.command = cmd;
    meta.include = ["agents", "map", "plan_modes"];
    return meta;
  }

  async function stepOnce() {
    if (view.busy) return false;
    view.busy = true;
    try {
      if (!view.source) {
        view.source = makeSource();
        if (!view.source) { setStatus("choose the files to play first"); return false; }
        view.cursor = 0;
      }
      const src = view.source;
      if (view.cursor >= src.length) view.cursor = 0;  // played to the end: start again
      if (view.cursor === 0) newSequence();
      const i = view.cursor;
      const frame = await src.get(i);
      const meta = requestMeta(frame, i, src.length);
      const form = new FormData();
      form.append("meta", JSON.stringify(meta));
      for (const cam of CAMERAS) form.append(cam, frame.blobs[cam], cam + ".jpg");
      const t0 = performance.now();
      const answer = await api("/v1/plan", { method: "POST", body: form });
      const rtt = performance.now() - t0;
      if (src !== view.source) return false;  // the source changed meanwhile
      view.cursor = i + 1;
      draw(frame, answer, rtt, i, src, meta);
      return true;
    } catch (err) {
      showError(err);
      pause();
      return false;
    } finally {
      view.busy = false;
    }
  }

  // -- drawing -----------------------------------------------------------------------------
  function draw(frame, answer, rtt, i, src, meta) {
    for (const cam of CAMERAS) {
      const img = $("cam-" + cam);
      img.src = frame.urls[cam];
      img.dataset.frame = String(frame.index);
    }
    drawBev(frame, answer);
    drawBars(answer);
    drawTiming(answer, rtt);
    view.updates += 1;
    const counter = $("frame-counter");
    counter.dataset.updates = String(view.updates);
    counter.dataset.position = String(i + 1);
    counter.textContent = `frame ${i + 1} / ${src.length}  (scene frame ${frame.index})`;
    const seq = answer.sequence || {};
    const gt = frame.groundTruth;
    const flags = gt ? ["must_slow", "hazard", "turning"].filter((f) => gt[f]) : [];
    $("frame-info").textContent =
      `${src.label} · command ${answer.command} · top-K ${meta.top_k}` +
      (gt && typeof gt.speed === "number" ? ` · ${gt.speed.toFixed(1)} m/s` : "") + (flags.length ? ` · ${flags.join(", ")}` : "") +
      (seq.state_reset && i > 0 ? ` · state reset (${seq.reset_reason})` : "");
    if (!view.playing) setStatus(view.cursor >= src.length ? "ended" : "paused");
  }

  function drawBars(answer) {
    const active = new Set(answer.active_experts);
    for (const head of HEADS) {
      const weights = answer.routing[head];
      for (const e of EXPERTS) {
        const bar = document.querySelector(`.bar[data-head="${head}"][data-expert="${e}"]`);
        const w = Number(weights[e] || 0);
        bar.dataset.weight = w.toFixed(4);
        bar.querySelector(".fill").style.width = (100 * w).toFixed(2) + "%";
        bar.querySelector(".value").textContent = w.toFixed(2);
        bar.classList.toggle("executed", active.has(e));
      }
    }
    $("executed").textContent = answer.active_experts.join(", ");
  }

  function drawTiming(answer, rtt) {
    const t = answer.timing_ms;
    for (const k of ["decode", "queue", "inference", "total"]) $("t-" + k).textContent = t[k].toFixed(1);
    $("t-rtt").textContent = rtt.toFixed(1);
    const now = performance.now();
    view.shownAt.push(now);
    while (view.shownAt.length > 10) view.shownAt.shift();
    const n = view.shownAt.length;
    $("fps").textContent = n > 1 ? ((n - 1) * 1000 / (now - view.shownAt[0])).toFixed(1) : "–";
  }

  // BEV: x forward drawn up, y left drawn left; 60 m x 60 m, the ego 12 m above the bottom.
  const BEV = { lateral: 30, back: 12, span: 60 };

  function drawBev(frame, answer) {
    const canvas = $("bev");
    const ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, s = W / BEV.span;
    const px = (p) => [W / 2 - p[1] * s, H - (p[0] + BEV.back) * s];
    const line = (pts, colour, width, alpha = 1, dash = []) => {
      if (!pts || pts.length < 2) return;
      ctx.save();
      ctx.globalAlpha = alpha; ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash);
      ctx.beginPath();
      pts.forEach((p, k) => { const [u, v] = px(p); if (k) ctx.lineTo(u, v); else ctx.moveTo(u, v); });
      ctx.stroke();
      ctx.restore();
    };
    const box = (b, stroke, fill, alpha = 1) => {
      const c = Math.cos(b.yaw), sn = Math.sin(b.yaw), l = b.length / 2, w = b.width / 2;
      const pts = [[l, w], [l, -w], [-l, -w], [-l, w]].map(([a, d]) =>
        [b.x + a * c - d * sn, b.y + a * sn + d * c]);
      ctx.save();
      ctx.globalAlpha = alpha;
      ctx.beginPath();
      pts.forEach((p, k) => { const [u, v] = px(p); if (k) ctx.lineTo(u, v); else ctx.moveTo(u, v); });
      ctx.closePath();
      if (fill) { ctx.fillStyle = fill; ctx.fill(); }
      if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 1; ctx.stroke(); }
      ctx.restore();
    };
    const dots = (pts, colour, r) => {
      ctx.fillStyle = colour;
      for (const p of pts) { const [u, v] = px(p); ctx.beginPath(); ctx.arc(u, v, r, 0, 2 * Math.PI); ctx.fill(); }
    };

    ctx.fillStyle = "#101216";
    ctx.fillRect(0, 0, W, H);
    ctx.strokeStyle = "#23272e"; ctx.lineWidth = 1;  // 10 m grid
    for (let m = -BEV.back + 2; m <= BEV.span; m += 10) line([[m, -BEV.lateral], [m, BEV.lateral]], "#23272e", 1);
    for (let m = -BEV.lateral; m <= BEV.lateral; m += 10) line([[-BEV.back, m], [BEV.span, m]], "#23272e", 1);

    const gt = frame.groundTruth;
    let counts = { map: 0, agents: 0, gtBoxes: 0 };
    if (gt) {
      for (const m of gt.map || []) line(m.points, MAP_COLOURS[m.class_name] || "#888", 1, 0.35, [4, 3]);
      for (const b of gt.boxes || []) { box(b, "#9aa0aa", null, 0.8); counts.gtBoxes++; }
    }
    for (const m of answer.map || []) {
      if (m.score < MAP_MIN_SCORE) continue;
      line(m.points, MAP_COLOURS[m.class_name] || "#888", 2, Math.min(1, 0.3 + m.score));
      counts.map++;
    }
    for (const a of answer.agents || []) {
      if (a.score < AGENT_MIN_SCORE) continue;
      box(a.box, "#b080ff", "rgba(176,128,255,0.25)");
      const best = a.motion.reduce((x, y) => (y.score > x.score ? y : x), a.motion[0]);
      for (const mode of a.motion) {
        if (mode !== best) line([[a.box.x, a.box.y], ...mode.trajectory], "#b080ff", 1, 0.18);
      }
      if (best) line([[a.box.x, a.box.y], ...best.trajectory], "#b080ff", 1.5, 0.85);
      counts.agents++;
    }
    box({ x: 0.5, y: 0, length: 4.084, width: 1.85, yaw: 0 }, "#ffffff", "#ff50c8");
    for (const mode of answer.plan_modes || []) line([[0, 0], ...mode], "#ff8080", 1, 0.45);
    const truth = gt && gt.ego_future && gt.ego_future.length ? gt.ego_future : null;
    if (truth) line([[0, 0], ...truth], "#30d060", 9, 0.35);  // a band under the plan
    line([[0, 0], ...answer.trajectory], "#ff4040", 3.5);
    dots(answer.trajectory, "#ff4040", 3);
    if (truth) dots(truth, "#30d060", 3.5);
    ctx.fillStyle = "#c8ccd4";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(`BEV · command ${answer.command} · agents ${counts.agents} · map ${counts.map}`, 8, 16);
    canvas.dataset.frame = String(frame.index);
    canvas.dataset.agents = String(counts.agents);
    canvas.dataset.map = String(counts.map);
    canvas.dataset.gtBoxes = String(counts.gtBoxes);
    canvas.dataset.planPoints = String(answer.trajectory.length);
  }

  // -- playback ----------------------------------------------------------------------------
  function updatePlayButton() { $("play").textContent = view.playing ? "Pause" : "Play"; }

  function pause() { view.playing = false; updatePlayButton(); }

  async function play() {
    if (view.playing) { pause(); setStatus("paused"); return; }
    if (view.source && view.cursor >= view.source.length) view.cursor = 0;
    view.playing = true;
    updatePlayButton();
    setStatus("playing");
    while (view.playing) {
      const t0 = performance.now();
      const ok = await stepOnce();
      if (!ok) break;
      if (view.cursor >= view.source.length) {
        pause();
        setStatus("ended");
        break;
      }
      const pace = parseInt($("pace").value, 10) || 0;
      const wait = pace - (performance.now() - t0);
      if (wait > 0) await new Promise((r) => setTimeout(r, wait));
    }
    updatePlayButton();
  }

  function resetSource() {
    pause();
    if (view.source) view.source.close();
    view.source = null;
    view.cursor = 0;
    try {
      view.source = makeSource();
      setStatus(view.source ? `${view.source.label}: press Play` : "choose the files to play");
    } catch (err) {
      showError(err);
    }
  }

  function buildBars() {
    for (const head of HEADS) {
      const box = $("bars-" + head);
      for (const e of EXPERTS) {
        const bar = document.createElement("div");
        bar.className = "bar";
        bar.dataset.head = head; bar.dataset.expert = e; bar.dataset.weight = "";
        bar.innerHTML = `<span class="name">${e}</span><span class="track"><span class="fill"></span></span><span class="value">–</span>`;
        box.appendChild(bar);
      }
    }
  }

  function init() {
    buildBars();
    const key = sessionStorage.getItem("prismad-api-key");
    if (key) $("api-key").value = key;
    $("api-key").addEventListener("change", () => {
      sessionStorage.setItem("prismad-api-key", $("api-key").value.trim());
      loadModel();
    });
    $("source").addEventListener("change", () => {
      const files = $("source").value === "files";
      $("file-controls").hidden = !files;
      $("synthetic-controls").hidden = files;
      resetSource();
    });
    for (const id of ["split", "scene", "start", "count", "files"]) $(id).addEventListener("change", resetSource);
    $("play").addEventListener("click", play);
    $("step").addEventListener("click", () => { pause(); stepOnce(); });
    $("restart").addEventListener("click", () => { resetSource(); });
    loadModel().then((ok) => { if (ok) resetSource(); });
    window.prismadViewer = view;  // for scripts and tests: read-only inspection
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
