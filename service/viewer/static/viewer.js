// ResWorld viewer: follows one session through WS /v1/sessions/{id}/watch, keeps its last
// KEPT_FRAMES frames, and draws the one shown (the newest, unless paused or scrubbed back).
// With ?scene= (a drive episode: resworld drive --watch) it also follows that episode's scene
// socket and draws the scene (lanes, agents, route, reference and driven paths, scores) of the
// shown frame under the plan. Plain browser JavaScript, no dependencies, no build step (docs/viewer.md).
"use strict";

(() => {
  const params = new URLSearchParams(location.search);
  const sessionId = params.get("session_id");
  const token = params.get("token");
  const sceneParam = params.get("scene"); // ws(s):// URL or a path on this origin (WS /v1/scenes/{key})
  const SCENE_LAYERS = ["lanes", "agents", "route", "reference", "driven"];
  const layersParam = params.get("layers");

  // the BEV panel: planning frame, metres (x right, y forward), ego at the origin
  const VIEW = { xMin: -17, xMax: 17, yMin: -30, yMax: 34, pxPerM: 10, gridM: 5 };
  // told apart by shape as well as hue; the hues are from the Okabe-Ito set, which the common
  // colour-vision deficiencies keep distinct
  const COLORS = {
    background: [16, 20, 24],
    grid: "rgba(255, 255, 255, 0.10)",
    axis: "rgba(255, 255, 255, 0.28)",
    final: [255, 122, 46], // orange: solid line, square waypoints
    prior: [86, 180, 233], // sky blue: dashed line
    other: [160, 168, 178], // grey: thin line, dash pattern per mode, labelled by command
    history: [0, 200, 150], // bluish green: hollow circles
    cached: [200, 200, 200], // grey: small crosses
    ego: "#ffffff", // white triangle pointing forward
    reset: [204, 121, 167], // reddish purple: resets on the timeline and the latency chart
    // the scene of a drive episode, under the plan
    lane: [255, 255, 255], // white, faint: thin solid boundaries, dashed lane centres
    route: [0, 114, 178], // blue: a wide translucent band
    reference: [240, 228, 66], // yellow: dotted line, hollow diamond waypoints
    driven: [200, 200, 200], // light grey: dash-dot line behind the ego
    vehicle: [213, 94, 0], // vermillion: box outline, the front edge bold
    pedestrian: [204, 121, 167], // reddish purple: filled dots
    static: [120, 120, 120], // grey: filled boxes
  };
  const OTHER_DASH = { right: [2, 4], left: [10, 4], straight: [10, 4, 2, 4] };
  const FINAL_WIDTH = 4;
  const KEPT_FRAMES = 120;
  const LIVE_MIN_MS = 3000; // live: a frame within max(3 s, 2 frame intervals)
  const BACKOFF_MS = { first: 500, max: 8000 };
  const SESSIONS_POLL_MS = 3000;
  const STATUS_TICK_MS = 500;
  // service/schemas.py: SESSION_ID_MAX_LENGTH and SESSION_ID_PATTERN
  const SESSION_ID_MAX = 128;
  const SESSION_ID_RE = /^\.*[A-Za-z0-9_:-][A-Za-z0-9_.:-]*$/;
  const STEP_S = 0.5; // waypoint spacing until GET /v1/model says otherwise

  const $ = (id) => document.getElementById(id);
  const rgb = (c) => (typeof c === "string" ? c : `rgb(${c[0]}, ${c[1]}, ${c[2]})`);
  const rgba = (c, a) => `rgba(${c[0]}, ${c[1]}, ${c[2]}, ${a})`;
  // one time format: seconds, two decimals, unit
  const seconds = (t) => `${t.toFixed(2)} s`;
  // toFixed without the "-0.00" of a value that rounds to zero
  const fixed = (v, digits) => {
    const text = v.toFixed(digits);
    return /^-0(\.0*)?$/.test(text) ? text.slice(1) : text;
  };
  // a chart canvas takes its CSS width, so its text is drawn at screen pixels, not stretched
  const fitWidth = (canvas) => {
    const w = Math.round(canvas.clientWidth);
    if (w > 0 && canvas.width !== w) canvas.width = w;
  };
  const sceneLayers = new Set(layersParam === null ? SCENE_LAYERS : layersParam.split(",").filter((l) => SCENE_LAYERS.includes(l)));
  const bev = $("bev");
  const ctx = bev.getContext("2d", { willReadFrequently: true });
  const state = {
    kept: [], // the last KEPT_FRAMES frame messages, oldest first, each with .seq and .receivedMs
    received: 0,
    shown: null, // the frame message on screen
    paused: false,
    socket: null,
    socketState: "closed", // connecting | open | closed
    everOpen: false,
    known: null, // the watch hello's known: true, false (no such session yet) or null (no hello yet)
    fatal: null, // a refusal no retry can fix
    backoff: BACKOFF_MS.first,
    retry: null,
    retryAt: 0,
    waypointTimes: null,
  };
  // the scene socket (?scene=): its hello, the last KEPT_FRAMES scenes (oldest first), the episode's end
  const scene = {
    socket: null,
    socketState: "closed",
    hello: null,
    kept: [],
    end: null,
    received: 0,
    dropped: 0,
    fatal: null,
    backoff: BACKOFF_MS.first,
  };

  function project(x, y) {
    return [(x - VIEW.xMin) * VIEW.pxPerM, (VIEW.yMax - y) * VIEW.pxPerM];
  }

  // hooks for tests and for anyone poking at the page from the console
  window.resworldViewer = { project, view: VIEW, colors: COLORS, finalWidth: FINAL_WIDTH, keptFrames: KEPT_FRAMES, sessionIdMax: SESSION_ID_MAX, state, scene, sceneLayers };

  function authHeaders() {
    return token ? { Authorization: `Bearer ${token}` } : {};
  }

  // ------------------------------------------------------------------ status

  function lastFrameAgeMs() {
    const last = state.kept[state.kept.length - 1];
    return last ? performance.now() - last.receivedMs : Infinity;
  }

  // live while a frame came within max(3 s, two median intervals between received frames)
  function liveWindowMs() {
    const k = state.kept.slice(-11);
    const gaps = [];
    for (let i = 1; i < k.length; i++) gaps.push(k[i].receivedMs - k[i - 1].receivedMs);
    gaps.sort((a, b) => a - b);
    const median = gaps.length ? gaps[Math.floor(gaps.length / 2)] : 0;
    return Math.max(LIVE_MIN_MS, 2 * median);
  }

  // [data-state, text, detail]: the detail ticks (ages, countdowns), so it is shown but kept out of
  // the live region's announcements
  function status() {
    const age = ` · ${Math.floor(lastFrameAgeMs() / 1000)} s`;
    if (state.fatal) return ["error", state.fatal, ""];
    if (!sessionId) return ["idle", "pick a session", ""];
    if (state.socketState !== "open") {
      if (!state.everOpen) return state.known === false ? ["not-found", "not found · connecting", ""] : ["connecting", "connecting", ""];
      const wait = Math.max(0, (state.retryAt - performance.now()) / 1000);
      const retry = state.retry ? ` · retry in ${wait.toFixed(1)} s` : "";
      return state.received ? ["reconnecting", "reconnecting · stale", `${age}${retry}`] : ["reconnecting", "reconnecting", retry];
    }
    if (!state.received) {
      return state.known === false
        ? ["not-found", "not found · waiting for its first frame", ""]
        : ["waiting", "waiting for the first frame", ""];
    }
    if (lastFrameAgeMs() <= liveWindowMs()) return ["live", "live", ""];
    return ["stale", "stale", age];
  }

  function updateStatus() {
    const [kind, text, detail] = status();
    const el = $("status");
    if (el.dataset.state !== kind) el.dataset.state = kind;
    if (el.dataset.socket !== state.socketState) el.dataset.socket = state.socketState;
    if ($("status-text").textContent !== text) $("status-text").textContent = text;
    if ($("status-detail").textContent !== detail) $("status-detail").textContent = detail;
    const stale = state.received > 0 && kind !== "live";
    document.body.dataset.stale = String(stale);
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
  const HEAT_ALPHA = 0.7;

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

  function drawHeatScale() {
    const canvas = $("heat-scale");
    const c = canvas.getContext("2d");
    const bg = COLORS.background;
    for (let x = 0; x < canvas.width; x++) {
      const v = Math.round((x / (canvas.width - 1)) * 255);
      // as drawn on the panel: the ramp at HEAT_ALPHA over the background
      const ch = (k) => Math.round(HEAT_ALPHA * LUT[v * 3 + k] + (1 - HEAT_ALPHA) * bg[k]);
      c.fillStyle = `rgb(${ch(0)}, ${ch(1)}, ${ch(2)})`;
      c.fillRect(x, 0, 1, canvas.height);
    }
  }

  // ------------------------------------------------------------------ marks (shared by the panel and the legend)

  function strokePath(c, pts, color, width, dash) {
    c.save();
    c.strokeStyle = rgb(color);
    c.lineWidth = width;
    c.lineJoin = "round";
    c.lineCap = dash && dash.length ? "butt" : "round";
    c.setLineDash(dash || []);
    c.beginPath();
    pts.forEach(([px, py], i) => (i ? c.lineTo(px, py) : c.moveTo(px, py)));
    c.stroke();
    c.restore();
  }

  function squareMark(c, px, py, color) {
    c.fillStyle = rgb(color);
    c.fillRect(px - 3.5, py - 3.5, 7, 7);
  }

  function ringMark(c, px, py, color) {
    c.save();
    c.strokeStyle = rgb(color);
    c.lineWidth = 2;
    c.beginPath();
    c.arc(px, py, 4.5, 0, 2 * Math.PI);
    c.stroke();
    c.restore();
  }

  function crossMark(c, px, py, color) {
    c.save();
    c.strokeStyle = rgba(color, 0.6);
    c.lineWidth = 1;
    c.beginPath();
    c.moveTo(px - 2.5, py - 2.5);
    c.lineTo(px + 2.5, py + 2.5);
    c.moveTo(px + 2.5, py - 2.5);
    c.lineTo(px - 2.5, py + 2.5);
    c.stroke();
    c.restore();
  }

  function diamondMark(c, px, py, color, size, filled) {
    c.save();
    c.beginPath();
    c.moveTo(px, py - size);
    c.lineTo(px + size, py);
    c.lineTo(px, py + size);
    c.lineTo(px - size, py);
    c.closePath();
    if (filled) {
      c.fillStyle = rgb(color);
      c.fill();
    } else {
      c.strokeStyle = rgb(color);
      c.lineWidth = 1.5;
      c.stroke();
    }
    c.restore();
  }

  function dotMark(c, px, py, color) {
    c.fillStyle = rgb(color);
    c.beginPath();
    c.arc(px, py, 3, 0, 2 * Math.PI);
    c.fill();
  }

  // an agent's box from its corners (front-left, front-right, rear-right, rear-left)
  function boxMark(c, corners, kind) {
    const color = COLORS[kind];
    c.save();
    c.beginPath();
    corners.forEach(([px, py], i) => (i ? c.lineTo(px, py) : c.moveTo(px, py)));
    c.closePath();
    c.fillStyle = rgba(color, kind === "static" ? 0.55 : 0.22);
    c.fill();
    c.strokeStyle = rgb(color);
    c.lineWidth = 1;
    c.stroke();
    if (kind === "vehicle") {
      c.lineWidth = 3;
      c.beginPath();
      c.moveTo(...corners[0]);
      c.lineTo(...corners[1]);
      c.stroke();
    }
    c.restore();
  }

  function egoMark(c, px, py) {
    c.fillStyle = COLORS.ego;
    c.beginPath();
    c.moveTo(px, py - 9);
    c.lineTo(px - 5, py + 5);
    c.lineTo(px + 5, py + 5);
    c.closePath();
    c.fill();
  }

  // ------------------------------------------------------------------ the BEV panel

  const trajectory = (points) => [project(0, 0), ...points.map(([x, y]) => project(x, y))];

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

  function label(text, [px, py], color) {
    ctx.save();
    ctx.font = "11px sans-serif";
    ctx.textAlign = "center";
    ctx.lineWidth = 3;
    ctx.strokeStyle = rgba(COLORS.background, 0.9);
    const y = Math.max(12, Math.min(bev.height - 4, py - 8));
    const x = Math.max(20, Math.min(bev.width - 20, px));
    ctx.strokeText(text, x, y);
    ctx.fillStyle = rgb(color);
    ctx.fillText(text, x, y);
    ctx.restore();
  }

  const otherModes = (msg) => Object.keys(msg.modes || {}).filter((name) => name !== msg.command);

  // ------------------------------------------------------------------ the scene layer

  // the scene of the shown frame: the one of its timestamp, else the newest before it; with no
  // watched session (a baseline's episode) the newest
  function sceneFor(msg) {
    const kept = scene.kept;
    if (!kept.length) return null;
    if (!msg) return kept[kept.length - 1];
    let best = null;
    for (const s of kept) if (s.timestamp <= msg.timestamp + 1e-6) best = s;
    return best;
  }

  const projected = (points) => points.map(([x, y]) => project(x, y));

  function drawScene(s) {
    if (sceneLayers.has("route")) for (const p of s.route) strokePath(ctx, projected(p), rgba(COLORS.route, 0.45), 12);
    if (sceneLayers.has("lanes")) {
      for (const p of s.lanes.lines) strokePath(ctx, projected(p), rgba(COLORS.lane, 0.32), 1);
      for (const p of s.lanes.centres) strokePath(ctx, projected(p), rgba(COLORS.lane, 0.16), 1, [4, 6]);
    }
    if (sceneLayers.has("agents")) {
      for (const a of s.agents) {
        if (a.kind === "pedestrian") dotMark(ctx, ...project(...a.xy), COLORS.pedestrian);
        else boxMark(ctx, projected(a.corners), a.kind);
      }
    }
    if (sceneLayers.has("driven") && s.driven.length > 1) strokePath(ctx, projected(s.driven), COLORS.driven, 1.5, [6, 3, 1, 3]);
    if (sceneLayers.has("reference")) {
      strokePath(ctx, trajectory(s.reference), COLORS.reference, 2, [2, 4]);
      for (const [x, y] of s.reference) diamondMark(ctx, ...project(x, y), COLORS.reference, 4, false);
    }
  }

  function drawBev(msg) {
    ctx.fillStyle = rgb(COLORS.background);
    ctx.fillRect(0, 0, bev.width, bev.height);
    if (msg && msg.heatmap) {
      const e = msg.heatmap.extent_m;
      const [left, top] = project(e.x[0], e.y[1]);
      const [right, bottom] = project(e.x[1], e.y[0]);
      ctx.save();
      ctx.globalAlpha = HEAT_ALPHA;
      ctx.imageSmoothingEnabled = true;
      ctx.drawImage(heatmapCanvas(msg.heatmap), left, top, right - left, bottom - top);
      ctx.restore();
    }
    drawGrid();
    const shownScene = sceneFor(msg);
    if (shownScene) drawScene(shownScene);
    if (!msg) {
      if (!shownScene) return;
      // no watched session (a baseline): the scene's plan is the plan
      egoMark(ctx, ...project(0, 0));
      strokePath(ctx, trajectory(shownScene.plan), COLORS.final, FINAL_WIDTH);
      for (const [x, y] of shownScene.plan) squareMark(ctx, ...project(x, y), COLORS.final);
      return;
    }
    for (const c of msg.cached_ego) crossMark(ctx, ...project(...c.xy), COLORS.cached);
    for (const h of msg.ego_history) if (h.slot > 0 && !h.stand_in) ringMark(ctx, ...project(...h.xy), COLORS.history);
    // the other modes first, each labelled with its command at its end; the commanded mode on top
    for (const name of otherModes(msg)) {
      const pts = trajectory(msg.modes[name].final_waypoints);
      strokePath(ctx, pts, COLORS.other, 1.5, OTHER_DASH[name]);
      label(name, pts[pts.length - 1], COLORS.other);
    }
    strokePath(ctx, trajectory(msg.prior_waypoints), COLORS.prior, 2, [6, 4]);
    egoMark(ctx, ...project(0, 0));
    strokePath(ctx, trajectory(msg.final_waypoints), COLORS.final, FINAL_WIDTH);
    for (const [x, y] of msg.final_waypoints) squareMark(ctx, ...project(x, y), COLORS.final);
  }

  // each entry draws its own sample with the panel's own marks, so the legend cannot drift from the drawing
  function legendEntries(msg) {
    const line = (color, width, dash, mark) => (c) => {
      strokePath(c, [[2, 6], [26, 6]], color, width, dash);
      if (mark) mark(c);
    };
    const entries = [
      ["final (commanded mode)", line(COLORS.final, FINAL_WIDTH, null, (c) => { squareMark(c, 6, 6, COLORS.final); squareMark(c, 22, 6, COLORS.final); })],
      ["prior", line(COLORS.prior, 2, [6, 4])],
    ];
    const others = msg ? otherModes(msg) : Object.keys(OTHER_DASH);
    for (const name of others) entries.push([`other mode: ${name}`, line(COLORS.other, 1.5, OTHER_DASH[name])]);
    entries.push(
      ["history frames", (c) => { ringMark(c, 8, 6, COLORS.history); ringMark(c, 20, 6, COLORS.history); }],
      ["cached frames", (c) => { crossMark(c, 8, 6, COLORS.cached); crossMark(c, 20, 6, COLORS.cached); }],
      ["ego (forward up)", (c) => { c.save(); c.translate(14, 7); c.scale(0.55, 0.55); egoMark(c, 0, 0); c.restore(); }],
    );
    if (!sceneFor(msg)) return entries;
    // the scene's marks, only while a scene is drawn, each only with its layer on
    const has = (layer) => sceneLayers.has(layer);
    if (has("route")) entries.push(["route", line(rgba(COLORS.route, 0.45), 8)]);
    if (has("lanes")) {
      entries.push(["lane boundaries", line(rgba(COLORS.lane, 0.32), 1)], ["lane centres", line(rgba(COLORS.lane, 0.16), 1, [4, 6])]);
    }
    if (has("agents")) {
      entries.push(
        ["vehicle (front edge bold)", (c) => boxMark(c, [[22, 2], [22, 10], [6, 10], [6, 2]], "vehicle")],
        ["pedestrian", (c) => dotMark(c, 14, 6, COLORS.pedestrian)],
        ["static object", (c) => boxMark(c, [[20, 1], [20, 11], [8, 11], [8, 1]], "static")],
      );
    }
    if (has("reference")) {
      entries.push(["reference planner", line(COLORS.reference, 2, [2, 4], (c) => { diamondMark(c, 8, 6, COLORS.reference, 4, false); diamondMark(c, 20, 6, COLORS.reference, 4, false); })]);
    }
    if (has("driven")) entries.push(["driven path", line(COLORS.driven, 1.5, [6, 3, 1, 3])]);
    return entries;
  }

  function showLegend(msg) {
    const box = $("legend");
    const entries = legendEntries(msg);
    const key = entries.map(([text]) => text).join("|");
    if (box.dataset.key === key) return;
    box.dataset.key = key;
    box.replaceChildren(
      ...entries.map(([text, draw]) => {
        const li = document.createElement("li");
        const sample = document.createElement("canvas");
        sample.width = 28;
        sample.height = 12;
        sample.setAttribute("aria-hidden", "true");
        draw(sample.getContext("2d"));
        const name = document.createElement("span");
        name.textContent = text;
        li.append(sample, name);
        return li;
      }),
    );
  }

  // ------------------------------------------------------------------ the plan

  function waypointTimes(n) {
    const t = state.waypointTimes;
    return t && t.length === n ? t : Array.from({ length: n }, (_, i) => (i + 1) * STEP_S);
  }

  // per waypoint: t, x, y, and speed and heading of the step that reaches it (from the origin for the first)
  function planRows(waypoints) {
    const times = waypointTimes(waypoints.length);
    return waypoints.map(([x, y], i) => {
      const [x0, y0] = i ? waypoints[i - 1] : [0, 0];
      const t0 = i ? times[i - 1] : 0;
      const dx = x - x0;
      const dy = y - y0;
      const speed = Math.hypot(dx, dy) / (times[i] - t0);
      const heading = (Math.atan2(dx, dy) * 180) / Math.PI; // 0 = forward, + = to the right
      return [times[i], x, y, speed, heading];
    });
  }

  function showPlan(msg) {
    const rows = planRows(msg.final_waypoints);
    $("plan-caption").textContent = `plan: final waypoints of the commanded mode (${msg.command})`;
    const body = $("plan-table").tBodies[0];
    body.replaceChildren(
      ...rows.map((r) => {
        const tr = document.createElement("tr");
        const digits = [2, 2, 2, 1, 0];
        r.forEach((v, k) => {
          const td = document.createElement("td");
          td.textContent = fixed(v, digits[k]);
          tr.append(td);
        });
        return tr;
      }),
    );
    const last = msg.final_waypoints[msg.final_waypoints.length - 1];
    let text = `${msg.command}: no waypoints`;
    if (last) {
      const [x, y] = last;
      const t = rows[rows.length - 1][0];
      const along = y >= 0 ? `${y.toFixed(1)} m ahead` : `${(-y).toFixed(1)} m behind`;
      const side = Math.abs(x) < 0.05 ? "on the centre line" : `${Math.abs(x).toFixed(1)} m ${x > 0 ? "right" : "left"}`;
      text = `${msg.command}: ${along} in ${seconds(t)}, ${side}`;
    }
    $("plan-summary").textContent = text;
  }

  // ------------------------------------------------------------------ kept frames: timeline, latency chart

  // a reset, or a gap (receive() tells)
  function marks(frames) {
    return frames.map((f) => ({ reset: !!f.history.reset, reason: f.history.reset_reason, gap: f.gap }));
  }

  function shownIndex() {
    const i = state.kept.indexOf(state.shown);
    return i >= 0 ? i : 0;
  }

  function drawTimeline() {
    const canvas = $("timeline");
    fitWidth(canvas);
    const c = canvas.getContext("2d");
    const frames = state.kept;
    c.clearRect(0, 0, canvas.width, canvas.height);
    if (!frames.length) return;
    const m = marks(frames);
    const step = canvas.width / KEPT_FRAMES;
    const resets = [];
    frames.forEach((f, i) => {
      const x = i * step;
      if (m[i].reset) {
        resets.push(`${seconds(f.timestamp)} (${m[i].reason || "reset"})`);
        c.fillStyle = rgb(COLORS.reset);
        c.fillRect(x, 0, Math.max(2, step), canvas.height);
      } else {
        c.fillStyle = "rgba(255, 255, 255, 0.25)";
        c.fillRect(x, 5, Math.max(1, step - 1), canvas.height - 10);
      }
      if (m[i].gap) {
        c.fillStyle = "#ffffff";
        for (let y = 0; y < canvas.height; y += 4) c.fillRect(x, y, 1, 2);
      }
    });
    const s = shownIndex();
    c.strokeStyle = "#ffffff";
    c.lineWidth = 2;
    c.strokeRect(s * step + 1, 1, Math.max(3, step) - 2, canvas.height - 2);
    canvas.setAttribute("aria-label", `${frames.length} kept frames; resets at ${resets.length ? resets.join(", ") : "none"}`);
  }

  function percentile(values, p) {
    const sorted = [...values].sort((a, b) => a - b);
    return sorted[Math.min(sorted.length - 1, Math.floor(p * (sorted.length - 1) + 0.5))];
  }

  // a tick step of 1, 2 or 5 times a power of ten giving about `count` ticks up to `top`
  function tickStep(top, count) {
    const raw = top / count;
    const pow = 10 ** Math.floor(Math.log10(raw));
    return [1, 2, 5, 10].map((k) => k * pow).find((s) => s >= raw);
  }

  function drawLatency() {
    const canvas = $("latency");
    fitWidth(canvas);
    const c = canvas.getContext("2d");
    const frames = state.kept;
    c.clearRect(0, 0, canvas.width, canvas.height);
    if (!frames.length) return;
    const values = frames.map((f) => f.timing.total_ms);
    // the scale follows the 95th percentile: one slow frame is clipped (and marked), not the chart flattened
    const p95 = percentile(values, 0.95);
    const step = tickStep(p95 * 1.15 || 1, 3);
    const top = Math.max(step, Math.ceil((p95 * 1.15) / step) * step);
    const plot = { left: 40, right: canvas.width - 4, top: 8, bottom: canvas.height - 14 };
    const xOf = (i) => plot.left + (i / (KEPT_FRAMES - 1)) * (plot.right - plot.left);
    const yOf = (v) => plot.bottom - (Math.min(v, top) / top) * (plot.bottom - plot.top);
    c.font = "10px sans-serif";
    c.textAlign = "right";
    c.textBaseline = "middle";
    for (let v = 0; v <= top + 1e-9; v += step) {
      const y = Math.round(yOf(v)) + 0.5;
      c.strokeStyle = v === 0 ? "rgba(255, 255, 255, 0.35)" : "rgba(255, 255, 255, 0.10)";
      c.beginPath();
      c.moveTo(plot.left, y);
      c.lineTo(plot.right, y);
      c.stroke();
      c.fillStyle = "rgba(255, 255, 255, 0.6)";
      c.fillText(`${Number(v.toPrecision(3))} ms`, plot.left - 4, y);
    }
    c.textAlign = "left";
    c.textBaseline = "alphabetic";
    c.fillText(`oldest kept frame → newest (${KEPT_FRAMES} kept)`, plot.left, canvas.height - 2);
    const m = marks(frames);
    m.forEach((mark, i) => {
      const x = Math.round(xOf(i)) + 0.5;
      if (mark.reset) strokePath(c, [[x, plot.top], [x, plot.bottom]], COLORS.reset, 1.5);
      if (mark.gap) strokePath(c, [[x, plot.top], [x, plot.bottom]], [255, 255, 255], 1, [2, 2]);
    });
    // the shown frame: a faint band (the dashed lines are gaps)
    c.fillStyle = "rgba(255, 255, 255, 0.14)";
    c.fillRect(xOf(shownIndex()) - 2, plot.top, 4, plot.bottom - plot.top);
    strokePath(c, values.map((v, i) => [xOf(i), yOf(v)]), COLORS.prior, 1.5);
    let clipped = 0;
    values.forEach((v, i) => {
      if (v <= top) return;
      clipped += 1;
      const x = xOf(i);
      c.fillStyle = rgb(COLORS.final);
      c.beginPath();
      c.moveTo(x, plot.top - 6);
      c.lineTo(x - 4, plot.top + 1);
      c.lineTo(x + 4, plot.top + 1);
      c.closePath();
      c.fill();
    });
    const last = values[values.length - 1];
    const text = `last ${last.toFixed(1)} ms, p95 ${p95.toFixed(1)} ms, max ${Math.max(...values).toFixed(1)} ms${clipped ? `, ${clipped} clipped` : ""}`;
    c.textAlign = "right";
    c.fillStyle = "rgba(255, 255, 255, 0.75)";
    c.fillText(text, plot.right, plot.top + 2);
    canvas.setAttribute("aria-label", `latency chart: ${text}`);
  }

  // ------------------------------------------------------------------ the rest of the page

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
      .map((s) => `${s.slot}: ${seconds(s.timestamp)}${s.stand_in ? " stand-in" : ""}${s.thinned ? " thinned" : ""}`);
    const source = h.source ? `${h.source} · ` : "";
    return `${source}${slots.join(" · ")} · ${h.history_length} cached`;
  }

  function showPlayback() {
    const n = state.kept.length;
    const i = shownIndex();
    const scrub = $("scrub");
    scrub.max = String(Math.max(0, n - 1));
    scrub.value = String(i);
    scrub.setAttribute("aria-valuetext", state.shown ? `frame ${i + 1} of ${n}, ${seconds(state.shown.timestamp)}` : "no frames");
    const pause = $("pause");
    pause.textContent = state.paused ? "resume" : "pause";
    pause.setAttribute("aria-pressed", String(state.paused));
    const newer = n - 1 - i;
    $("frame-position").textContent = n
      ? `frame ${i + 1} of ${n} kept${state.paused ? ` · paused${newer ? ` · ${newer} newer` : ""}` : ""}`
      : "no frames kept";
    $("step-back").disabled = !n || i === 0;
    $("step-forward").disabled = !n || i >= n - 1;
  }

  function show(msg) {
    state.shown = msg;
    const t = msg.timing;
    $("session-id").textContent = msg.session_id;
    $("session-id").title = msg.session_id;
    const stamp = $("frame-timestamp");
    stamp.textContent = seconds(msg.timestamp);
    stamp.dataset.timestamp = String(msg.timestamp);
    $("command").textContent = msg.command;
    $("reset-reason").textContent = msg.history.reset ? msg.history.reset_reason || "reset" : "none";
    $("history").textContent = historyText(msg.history);
    $("timing").textContent = ["decode", "queue", "image", "bev", "head"].map((k) => `${k} ${t[k + "_ms"].toFixed(2)}`).join(" · ");
    $("total-ms").textContent = t.total_ms.toFixed(2);
    $("batch-size").textContent = String(t.batch_size);
    $("dropped").textContent = String(msg.dropped_frames);
    $("final-waypoints").textContent = JSON.stringify(msg.final_waypoints);
    $("heat-min").textContent = msg.heatmap ? msg.heatmap.min.toFixed(2) : "-";
    $("heat-max").textContent = msg.heatmap ? msg.heatmap.max.toFixed(2) : "-";
    drawBev(msg);
    showLegend(msg);
    showPlan(msg);
    showCameras(msg.thumbnails);
    showScene();
    redrawKept();
  }

  function redrawKept() {
    showPlayback();
    drawTimeline();
    drawLatency();
  }

  function receive(msg) {
    const prev = state.kept[state.kept.length - 1];
    msg.receivedMs = performance.now();
    // a gap: frames this watcher dropped, or a pause in arrival longer than the live window
    msg.gap = !!prev && (msg.dropped_frames > prev.dropped_frames || msg.receivedMs - prev.receivedMs > liveWindowMs());
    msg.seq = state.received;
    state.received += 1;
    state.kept.push(msg);
    if (state.kept.length > KEPT_FRAMES) state.kept.shift();
    if (!listed.some((s) => s.session_id === msg.session_id)) refreshSessions();
    // paused: the shown frame stays (even once it leaves the kept frames); the new one is kept
    if (state.paused) redrawKept();
    else show(msg);
    updateStatus();
  }

  function showAt(index) {
    const n = state.kept.length;
    if (!n) return;
    state.paused = true;
    show(state.kept[Math.max(0, Math.min(n - 1, index))]);
  }

  $("pause").addEventListener("click", () => {
    state.paused = !state.paused;
    const newest = state.kept[state.kept.length - 1];
    if (!state.paused && newest) show(newest);
    else showPlayback();
  });
  $("step-back").addEventListener("click", () => showAt(shownIndex() - 1));
  $("step-forward").addEventListener("click", () => showAt(shownIndex() + 1));
  $("scrub").addEventListener("input", (event) => showAt(Number(event.target.value)));

  // ------------------------------------------------------------------ the scene's text and scores

  const percent = (v) => `${(100 * v).toFixed(1)} %`;

  function sceneSummary(s) {
    const count = (kind) => s.agents.filter((a) => a.kind === kind).length;
    const ahead = s.agents
      .filter((a) => a.kind !== "static" && Math.abs(a.xy[0]) < 2 && a.xy[1] > 0)
      .map((a) => a.xy[1])
      .sort((a, b) => a - b)[0];
    const last = s.reference[s.reference.length - 1];
    const parts = [
      `${count("vehicle")} vehicles, ${count("pedestrian")} pedestrians, ${count("static")} static objects around`,
      ahead === undefined ? "none ahead in the ego's lane" : `nearest ahead ${ahead.toFixed(1)} m`,
      last ? `reference ${last[1].toFixed(1)} m ahead in ${seconds(waypointTimes(s.reference.length)[s.reference.length - 1])}` : "no reference path",
      `route completion ${percent(s.scores.route_completion)}`,
    ];
    return `scene at ${seconds(s.timestamp)}: ${parts.join("; ")}`;
  }

  function infractionText(counts) {
    const found = Object.entries(counts).filter(([, n]) => n > 0);
    return found.length ? found.map(([kind, n]) => `${kind.replace(/_/g, " ")} ${n}`).join(" · ") : "none";
  }

  function pdmText(p) {
    if (!p) return "-";
    return `PDMS ${p.pdms.toFixed(2)} · NC ${fixed(p.nc, 2)} · DAC ${fixed(p.dac, 2)} · TTC ${fixed(p.ttc, 2)} · EP ${p.ep.toFixed(2)} · C ${fixed(p.comfort, 2)}`;
  }

  // the page of another method of the same episode: its session (served methods) and its scene
  function methodHref(entry) {
    const query = new URLSearchParams();
    if (entry.session_id) query.set("session_id", entry.session_id);
    const here = sceneParam.lastIndexOf("/");
    query.set("scene", `${sceneParam.slice(0, here + 1)}${encodeURIComponent(entry.key)}`);
    if (layersParam !== null) query.set("layers", layersParam);
    if (token) query.set("token", token);
    return `${location.pathname}?${query}`;
  }

  // links to the keys of `entries`, each named by `name(entry)`, the page's own marked
  function showLinks(box, entries, name) {
    const hello = scene.hello;
    if (!hello || !entries || !entries.length) {
      box.textContent = "-";
      return;
    }
    box.replaceChildren(
      ...entries.map((entry) => {
        const a = document.createElement("a");
        a.href = methodHref(entry);
        a.textContent = name(entry);
        if (entry.key === hello.key) {
          a.className = "current";
          a.setAttribute("aria-current", "page");
        }
        return a;
      }),
    );
  }

  function showMethods() {
    const hello = scene.hello;
    showLinks($("scene-methods"), hello && hello.methods, (e) => e.method);
    showLinks($("scene-episodes"), hello && hello.episodes, (e) => e.episode_id);
  }

  function sceneStateText() {
    if (scene.fatal) return scene.fatal;
    if (scene.socketState !== "open") return scene.received ? "reconnecting" : "connecting";
    if (scene.end) return `ended: ${scene.end.end_reason}`;
    if (!scene.received) return scene.hello && !scene.hello.known ? "unknown episode · waiting" : "waiting for the first step";
    return "driving";
  }

  function showScene() {
    if (!sceneParam) return;
    const s = sceneFor(state.shown);
    const end = scene.end && scene.end.scores;
    // the newest scene shown after the end: its scores are the episode's last
    const scores = s ? (end && s === scene.kept[scene.kept.length - 1] ? end : s.scores) : null;
    const hello = scene.hello;
    $("scene-episode").textContent = hello && hello.episode_id ? `${hello.episode_id} · ${hello.method}` : (s ? `${s.episode_id} · ${s.method}` : "-");
    $("scene-state").textContent = `${sceneStateText()}${scene.dropped ? ` · ${scene.dropped} dropped` : ""}`;
    const rc = $("scene-route-completion");
    rc.textContent = scores ? `${percent(scores.route_completion)} (${scores.progress_m.toFixed(1)} of ${scores.route_length_m.toFixed(0)} m)` : "-";
    rc.dataset.value = scores ? String(scores.route_completion) : "";
    $("scene-driving-score").textContent = scores ? `${scores.driving_score.toFixed(3)} (penalty ${scores.penalty.toFixed(2)})` : "-";
    $("scene-infractions").textContent = scores ? infractionText(scores.infractions) : "-";
    $("scene-pdm").textContent = scores ? pdmText(scores.pdm) : "-";
    $("scene-latency").textContent = scores
      ? `${scores.latency_ms.toFixed(1)} ms (mean ${scores.mean_latency_ms.toFixed(1)} ms; ${scores.budget_misses} over ${scores.budget_ms.toFixed(0)} ms)`
      : "-";
    $("scene-motion").textContent = scores ? `${scores.speed_mps.toFixed(1)} m/s · ${scores.command} · step ${scores.step}` : "-";
    $("scene-summary").textContent = s ? sceneSummary(s) : "no scene yet";
    showMethods();
  }

  function showSceneLayers() {
    const box = $("scene-layers");
    box.replaceChildren(
      ...SCENE_LAYERS.map((layer) => {
        const label = document.createElement("label");
        const input = document.createElement("input");
        input.type = "checkbox";
        input.checked = sceneLayers.has(layer);
        input.dataset.layer = layer;
        input.addEventListener("change", () => {
          if (input.checked) sceneLayers.add(layer);
          else sceneLayers.delete(layer);
          redrawShown();
        });
        label.append(input, ` ${layer}`);
        return label;
      }),
    );
  }

  function redrawShown() {
    drawBev(state.shown);
    showLegend(state.shown);
    showScene();
  }

  function receiveScene(msg) {
    scene.received += 1;
    scene.dropped = msg.dropped_scenes || 0;
    const kept = scene.kept;
    // a re-sent latest scene (a reconnect's) replaces its own copy
    if (kept.length && kept[kept.length - 1].timestamp >= msg.timestamp) {
      while (kept.length && kept[kept.length - 1].timestamp >= msg.timestamp) kept.pop();
    }
    kept.push(msg);
    if (kept.length > KEPT_FRAMES) kept.shift();
    if (!state.paused) redrawShown();
    else showScene();
  }

  function sceneUrl() {
    const url = new URL(sceneParam, location.href);
    if (url.protocol === "http:") url.protocol = "ws:";
    else if (url.protocol === "https:") url.protocol = "wss:";
    if (url.protocol !== "ws:" && url.protocol !== "wss:") return null;
    return url.href;
  }

  function connectScene() {
    const url = sceneUrl();
    if (!url) {
      scene.fatal = "scene must be a ws:// or wss:// URL or a path on this server";
      showScene();
      return;
    }
    scene.socketState = "connecting";
    const socket = new WebSocket(url);
    scene.socket = socket;
    let refusal = null;
    socket.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.error) {
        refusal = msg.error;
      } else if (msg.type === "hello") {
        scene.hello = msg;
        scene.socketState = "open";
        scene.backoff = BACKOFF_MS.first;
        showScene();
      } else if (msg.type === "scene") {
        receiveScene(msg);
      } else if (msg.type === "end") {
        scene.end = msg;
        showScene();
      }
    };
    socket.onclose = (event) => {
      if (scene.socket !== socket) return;
      scene.socketState = "closed";
      if (event.code === 1008) {
        scene.fatal = refusal ? `${refusal.code}: ${refusal.message}` : `refused (${event.code})`;
        showScene();
        return;
      }
      if (scene.end) {
        showScene(); // the episode is over: the drive has moved on or stopped
        return;
      }
      const wait = scene.backoff;
      scene.backoff = Math.min(scene.backoff * 2, BACKOFF_MS.max);
      setTimeout(connectScene, wait);
      showScene();
    };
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
    state.socketState = "connecting";
    updateStatus();
    const socket = new WebSocket(watchUrl());
    state.socket = socket;
    let refusal = null;
    socket.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.error) {
        refusal = msg.error;
      } else if (msg.type === "hello") {
        state.known = msg.known; // each hello, a reconnect's too, says whether the session exists
        state.socketState = "open";
        state.everOpen = true;
        state.backoff = BACKOFF_MS.first;
        $("model").textContent = `${msg.model.name} ${msg.model.version} (${msg.model.hash.slice(0, 12)})`;
        updateStatus();
        refreshSessions();
      } else if (msg.type === "frame") {
        receive(msg);
      }
    };
    socket.onclose = (event) => {
      if (state.socket !== socket) return;
      state.socketState = "closed";
      if (event.code === 1008) {
        // a bad token or session id: retrying cannot help
        state.fatal = refusal ? `${refusal.code}: ${refusal.message}` : `refused (${event.code})`;
        updateStatus();
        return;
      }
      const wait = state.backoff;
      state.backoff = Math.min(state.backoff * 2, BACKOFF_MS.max);
      state.retryAt = performance.now() + wait;
      state.retry = setTimeout(connect, wait);
      updateStatus();
    };
  }

  // whether the service knows the session (a 404 is "not found"; the watch stays open for its first frame)
  function sessionIdProblem(id) {
    if (id.length > SESSION_ID_MAX) return `session id too long (at most ${SESSION_ID_MAX} characters)`;
    if (!SESSION_ID_RE.test(id)) return "session id may hold only A-Z a-z 0-9 _ . : - and must not be all dots";
    return null;
  }

  // ------------------------------------------------------------------ the session list

  let listed = [];

  function showSessions() {
    const filter = $("session-filter").value.trim().toLowerCase();
    const list = $("sessions");
    list.replaceChildren(
      ...listed
        .filter((s) => !filter || s.session_id.toLowerCase().includes(filter))
        .map((s) => {
          const li = document.createElement("li");
          const a = document.createElement("a");
          const query = new URLSearchParams({ session_id: s.session_id });
          if (token) query.set("token", token);
          a.href = `/viewer?${query}`;
          a.title = s.session_id;
          if (s.session_id === sessionId) {
            a.className = "current";
            a.setAttribute("aria-current", "page");
          }
          const name = document.createElement("span");
          name.className = "name";
          name.textContent = s.session_id;
          const last = document.createElement("span");
          last.className = "last";
          last.textContent = s.last_timestamp === null ? "-" : seconds(s.last_timestamp);
          a.append(name, last);
          li.append(a);
          return li;
        }),
    );
  }

  let listing = null;

  // one request at a time: a frame of a session not yet listed asks too. A baseline's episode
  // (a scene and no session) may be served by the drive alone, which has no session list.
  const sceneOnly = !!sceneParam && !sessionId;
  function refreshSessions() {
    if (sceneOnly) return Promise.resolve();
    if (!listing) listing = fetchSessions().finally(() => (listing = null));
    return listing;
  }

  async function fetchSessions() {
    let reply;
    try {
      reply = await fetch("/v1/sessions", { headers: authHeaders(), cache: "no-store" });
      if (!reply.ok) return;
      const body = await reply.json();
      listed = body.sessions;
      $("sessions-scope").textContent =
        (body.scope === "fleet" ? "Every replica's sessions (from the history store)" : "This replica's sessions") +
        (body.truncated ? ", the first " + listed.length : "") + ".";
    } catch (err) {
      return; // the server is away; the watch stream's status says so
    }
    showSessions();
  }

  async function fetchModel() {
    try {
      const reply = await fetch("/v1/model", { headers: authHeaders(), cache: "no-store" });
      if (!reply.ok) return;
      state.waypointTimes = (await reply.json()).waypoint_times_s || null;
    } catch (err) {
      return;
    }
    if (state.shown) showPlan(state.shown);
  }

  $("session-filter").addEventListener("input", showSessions);
  window.addEventListener("resize", () => state.shown && redrawKept());

  drawBev(null);
  drawHeatScale();
  showLegend(null);
  showPlayback();
  if (sceneParam) {
    for (const id of ["scene-panel", "scene-summary", "scene-layers"]) $(id).hidden = false;
    if (sceneOnly) $("sessions-scope").textContent = "A drive episode without a service session: its scene alone.";
    showSceneLayers();
    showScene();
    connectScene();
  }
  const problem = sessionId ? sessionIdProblem(sessionId) : null;
  if (sessionId) {
    $("session-id").textContent = sessionId;
    $("session-id").title = sessionId;
  }
  if (problem) {
    state.fatal = problem;
  } else if (sessionId) {
    connect();
    fetchModel();
  }
  updateStatus();
  refreshSessions();
  setInterval(updateStatus, STATUS_TICK_MS);
  // poll only while the server answers (the watch is open) or no session is followed: a server
  // that is away is retried by the watch stream alone
  setInterval(() => {
    if (state.socketState === "open" || !sessionId) refreshSessions();
  }, SESSIONS_POLL_MS);
})();
