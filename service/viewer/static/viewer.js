// ResWorld viewer: follows one session through WS /v1/sessions/{id}/watch and draws each
// committed frame. Plain browser JavaScript, no dependencies, no build step (docs/viewer.md).
"use strict";

(() => {
  const params = new URLSearchParams(location.search);
  const sessionId = params.get("session_id");
  const token = params.get("token");

  // the BEV panel: planning frame, metres (x right, y forward), ego at the origin
  const VIEW = { xMin: -17, xMax: 17, yMin: -30, yMax: 34, pxPerM: 10, gridM: 5 };
  const COLORS = {
    background: [16, 20, 24],
    grid: "rgba(255, 255, 255, 0.10)",
    axis: "rgba(255, 255, 255, 0.28)",
    final: [255, 90, 54],
    prior: [54, 194, 255],
    other: "rgba(138, 148, 160, 0.55)",
    history: [255, 210, 63],
    cached: "rgba(255, 210, 63, 0.35)",
    ego: "#ffffff",
  };
  const FINAL_WIDTH = 4;
  const SPARK_FRAMES = 100;
  const BACKOFF_MS = { first: 500, max: 8000 };
  const SESSIONS_POLL_MS = 3000;

  const $ = (id) => document.getElementById(id);
  const rgb = (c) => (typeof c === "string" ? c : `rgb(${c[0]}, ${c[1]}, ${c[2]})`);
  const bev = $("bev");
  const ctx = bev.getContext("2d", { willReadFrequently: true });
  const state = { frames: 0, latencies: [], last: null, socket: null, backoff: BACKOFF_MS.first, retry: null, live: false };

  function project(x, y) {
    return [(x - VIEW.xMin) * VIEW.pxPerM, (VIEW.yMax - y) * VIEW.pxPerM];
  }

  // hooks for tests and for anyone poking at the page from the console
  window.resworldViewer = { project, view: VIEW, colors: COLORS, finalWidth: FINAL_WIDTH, state };

  function setStatus(kind, text) {
    const el = $("status");
    el.dataset.state = kind;
    el.textContent = text || kind;
  }

  function authHeaders() {
    return token ? { Authorization: `Bearer ${token}` } : {};
  }

  // ------------------------------------------------------------------ heatmap colours

  // a magma-like ramp, dimmed so that the trajectories stay the brightest thing on the panel
  const RAMP = [
    [0.0, [8, 8, 20]],
    [0.3, [60, 20, 100]],
    [0.6, [140, 40, 110]],
    [0.85, [200, 90, 80]],
    [1.0, [230, 190, 130]],
  ];
  const LUT = (() => {
    const lut = new Uint8ClampedArray(256 * 3);
    for (let v = 0; v < 256; v++) {
      const t = v / 255;
      let k = 1;
      while (k < RAMP.length - 1 && RAMP[k][0] < t) k++;
      const [t0, c0] = RAMP[k - 1];
      const [t1, c1] = RAMP[k];
      const a = (t - t0) / (t1 - t0);
      for (let ch = 0; ch < 3; ch++) lut[v * 3 + ch] = c0[ch] + a * (c1[ch] - c0[ch]);
    }
    return lut;
  })();

  function heatmapCanvas(heatmap) {
    const [rows, cols] = heatmap.shape;
    const raw = atob(heatmap.data);
    const image = new ImageData(cols, rows);
    for (let i = 0; i < rows * cols; i++) {
      const v = raw.charCodeAt(i);
      image.data[i * 4] = LUT[v * 3];
      image.data[i * 4 + 1] = LUT[v * 3 + 1];
      image.data[i * 4 + 2] = LUT[v * 3 + 2];
      image.data[i * 4 + 3] = 255;
    }
    const canvas = document.createElement("canvas");
    canvas.width = cols;
    canvas.height = rows;
    canvas.getContext("2d").putImageData(image, 0, 0);
    return canvas;
  }

  // ------------------------------------------------------------------ the BEV panel

  function polyline(points, color, width, dash) {
    ctx.save();
    ctx.strokeStyle = rgb(color);
    ctx.lineWidth = width;
    ctx.lineJoin = "round";
    ctx.lineCap = "round";
    ctx.setLineDash(dash || []);
    ctx.beginPath();
    const [x0, y0] = project(0, 0);
    ctx.moveTo(x0, y0);
    for (const [x, y] of points) {
      const [px, py] = project(x, y);
      ctx.lineTo(px, py);
    }
    ctx.stroke();
    ctx.restore();
  }

  function dots(points, color, radius) {
    ctx.fillStyle = rgb(color);
    for (const [x, y] of points) {
      const [px, py] = project(x, y);
      ctx.beginPath();
      ctx.arc(px, py, radius, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function drawGrid() {
    ctx.lineWidth = 1;
    for (let x = Math.ceil(VIEW.xMin / VIEW.gridM) * VIEW.gridM; x <= VIEW.xMax; x += VIEW.gridM) {
      const [px] = project(x, 0);
      ctx.strokeStyle = x === 0 ? COLORS.axis : COLORS.grid;
      ctx.beginPath();
      ctx.moveTo(Math.round(px) + 0.5, 0);
      ctx.lineTo(Math.round(px) + 0.5, bev.height);
      ctx.stroke();
    }
    for (let y = Math.ceil(VIEW.yMin / VIEW.gridM) * VIEW.gridM; y <= VIEW.yMax; y += VIEW.gridM) {
      const [, py] = project(0, y);
      ctx.strokeStyle = y === 0 ? COLORS.axis : COLORS.grid;
      ctx.beginPath();
      ctx.moveTo(0, Math.round(py) + 0.5);
      ctx.lineTo(bev.width, Math.round(py) + 0.5);
      ctx.stroke();
    }
    ctx.fillStyle = "rgba(255, 255, 255, 0.45)";
    ctx.font = "10px sans-serif";
    for (let y = VIEW.gridM * 2; y <= VIEW.yMax; y += VIEW.gridM * 2) {
      const [px, py] = project(VIEW.xMin, y);
      ctx.fillText(`${y} m`, px + 3, py - 3);
    }
  }

  function drawEgo() {
    const [px, py] = project(0, 0);
    ctx.fillStyle = COLORS.ego;
    ctx.beginPath();
    ctx.moveTo(px, py - 9);
    ctx.lineTo(px - 5, py + 5);
    ctx.lineTo(px + 5, py + 5);
    ctx.closePath();
    ctx.fill();
  }

  function drawBev(msg) {
    ctx.fillStyle = rgb(COLORS.background);
    ctx.fillRect(0, 0, bev.width, bev.height);
    if (msg && msg.heatmap) {
      const e = msg.heatmap.extent_m;
      const [left, top] = project(e.x[0], e.y[1]);
      const [right, bottom] = project(e.x[1], e.y[0]);
      ctx.save();
      ctx.globalAlpha = 0.7;
      ctx.imageSmoothingEnabled = true;
      ctx.drawImage(heatmapCanvas(msg.heatmap), left, top, right - left, bottom - top);
      ctx.restore();
    }
    drawGrid();
    if (!msg) return;
    dots(msg.cached_ego.map((c) => c.xy), COLORS.cached, 2);
    dots(msg.ego_history.filter((h) => h.slot > 0 && !h.stand_in).map((h) => h.xy), COLORS.history, 4.5);
    for (const [name, mode] of Object.entries(msg.modes || {})) {
      if (name !== msg.command) polyline(mode.final_waypoints, COLORS.other, 2);
    }
    polyline(msg.prior_waypoints, COLORS.prior, 2, [6, 4]);
    drawEgo();
    polyline(msg.final_waypoints, COLORS.final, FINAL_WIDTH);
    dots(msg.final_waypoints, COLORS.final, 3.5);
  }

  // ------------------------------------------------------------------ the rest of the page

  function drawSparkline() {
    const canvas = $("latency");
    const c = canvas.getContext("2d");
    const values = state.latencies;
    c.clearRect(0, 0, canvas.width, canvas.height);
    if (!values.length) return;
    const max = Math.max(...values) * 1.1 || 1;
    const step = canvas.width / (SPARK_FRAMES - 1);
    c.strokeStyle = rgb(COLORS.prior);
    c.lineWidth = 1.5;
    c.beginPath();
    values.forEach((v, i) => {
      const x = i * step;
      const y = canvas.height - 4 - (v / max) * (canvas.height - 16);
      if (i === 0) c.moveTo(x, y);
      else c.lineTo(x, y);
    });
    c.stroke();
    c.fillStyle = "rgba(255, 255, 255, 0.6)";
    c.font = "10px sans-serif";
    c.fillText(`max ${Math.max(...values).toFixed(1)} ms, last ${values[values.length - 1].toFixed(1)} ms`, 4, 10);
  }

  function showCameras(thumbnails) {
    const box = $("cameras");
    thumbnails.forEach((t, i) => {
      let fig = box.children[i];
      if (!fig || fig.dataset.camera !== t.camera) {
        fig = document.createElement("figure");
        fig.dataset.camera = t.camera;
        const img = document.createElement("img");
        img.alt = t.camera;
        img.width = t.width;
        img.height = t.height;
        const cap = document.createElement("figcaption");
        cap.textContent = t.camera;
        fig.append(img, cap);
        if (box.children[i]) box.replaceChild(fig, box.children[i]);
        else box.append(fig);
      }
      fig.firstChild.src = `data:image/jpeg;base64,${t.jpeg}`;
    });
    while (box.children.length > thumbnails.length) box.lastChild.remove();
  }

  function historyText(h) {
    const slots = h.frames
      .slice(1)
      .map((s) => `${s.slot}: ${s.timestamp.toFixed(3)}${s.stand_in ? " stand-in" : ""}${s.thinned ? " thinned" : ""}`);
    const source = h.source ? `${h.source} · ` : "";
    return `${source}${slots.join(" · ")} · ${h.history_length} cached`;
  }

  function render(msg) {
    state.last = msg;
    state.frames += 1;
    state.latencies.push(msg.timing.total_ms);
    if (state.latencies.length > SPARK_FRAMES) state.latencies.shift();
    const t = msg.timing;
    $("session-id").textContent = msg.session_id;
    $("frame-timestamp").textContent = String(msg.timestamp);
    $("command").textContent = msg.command;
    $("reset-reason").textContent = msg.history.reset ? msg.history.reset_reason || "reset" : "none";
    $("history").textContent = historyText(msg.history);
    $("timing").textContent = ["decode", "queue", "image", "bev", "head"].map((k) => `${k} ${t[k + "_ms"].toFixed(2)}`).join(" · ");
    $("total-ms").textContent = t.total_ms.toFixed(2);
    $("batch-size").textContent = String(t.batch_size);
    $("dropped").textContent = String(msg.dropped_frames);
    $("final-waypoints").textContent = JSON.stringify(msg.final_waypoints);
    drawBev(msg);
    showCameras(msg.thumbnails);
    drawSparkline();
  }

  // ------------------------------------------------------------------ the watch stream

  function watchUrl() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    // the session id again as a query parameter: a router that hashes a header or a query
    // parameter, not the path (ingress-nginx, Envoy), then sends the watcher to the session's replica
    const query = new URLSearchParams({ session_id: sessionId });
    if (token) query.set("token", token);
    return `${scheme}://${location.host}/v1/sessions/${encodeURIComponent(sessionId)}/watch?${query}`;
  }

  function connect() {
    state.retry = null;
    setStatus(state.frames ? "reconnecting" : "connecting");
    const socket = new WebSocket(watchUrl());
    state.socket = socket;
    let refusal = null;
    socket.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.error) {
        refusal = msg.error;
        setStatus("error", `${msg.error.code}: ${msg.error.message}`);
      } else if (msg.type === "hello") {
        state.live = true;
        state.backoff = BACKOFF_MS.first;
        setStatus("live", `live · ${sessionId}`);
        $("model").textContent = `${msg.model.name} ${msg.model.version} (${msg.model.hash.slice(0, 12)})`;
        refreshSessions();
      } else if (msg.type === "frame") {
        render(msg);
      }
    };
    socket.onclose = (event) => {
      state.live = false;
      if (state.socket !== socket) return;
      if (event.code === 1008) {
        // a bad token or session id: retrying cannot help
        setStatus("error", refusal ? `${refusal.code}: ${refusal.message}` : `refused (${event.code})`);
        return;
      }
      const wait = state.backoff;
      state.backoff = Math.min(state.backoff * 2, BACKOFF_MS.max);
      setStatus("reconnecting", `reconnecting in ${(wait / 1000).toFixed(1)} s${refusal ? ` (${refusal.code})` : ""}`);
      state.retry = setTimeout(connect, wait);
    };
  }

  // ------------------------------------------------------------------ the session list

  async function refreshSessions() {
    let reply;
    try {
      reply = await fetch("/v1/sessions", { headers: authHeaders(), cache: "no-store" });
    } catch (err) {
      return; // the server is away; the watch stream's status says so
    }
    if (!reply.ok) return;
    const { sessions } = await reply.json();
    const list = $("sessions");
    list.replaceChildren(
      ...sessions.map((s) => {
        const li = document.createElement("li");
        const a = document.createElement("a");
        const query = new URLSearchParams({ session_id: s.session_id });
        if (token) query.set("token", token);
        a.href = `/viewer?${query}`;
        if (s.session_id === sessionId) a.className = "current";
        const name = document.createElement("span");
        name.textContent = s.session_id;
        const last = document.createElement("span");
        last.textContent = s.last_timestamp === null ? "-" : s.last_timestamp.toFixed(2);
        a.append(name, last);
        li.append(a);
        return li;
      }),
    );
  }

  drawBev(null);
  if (sessionId) {
    $("session-id").textContent = sessionId;
    connect();
  } else {
    setStatus("idle", "pick a session");
  }
  refreshSessions();
  // poll only while the server answers (live stream) or no session is followed: a server that
  // is away is retried by the watch stream alone
  setInterval(() => {
    if (state.live || !sessionId) refreshSessions();
  }, SESSIONS_POLL_MS);
})();
