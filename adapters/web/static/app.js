// gcs live view: renders the frame JSON of docs/view.md. Plain ES2020, no framework, nothing fetched but
// this server's own endpoints (and, when the operator configured view.tile_url, the map tiles).
// Read-only: nothing here sends anything that could reach a vehicle.
"use strict";

(() => {
  // ---------------------------------------------------------------- constants
  const ALARM_WINDOW_S = 60;        // an alarm first seen older than this (frame time) is not shown
  const LABEL_LIMIT = 300;          // more tracks than this in view: traffic as dots, no traffic labels
  const LEADER_S = 30;              // velocity leader: where the track will be in this many seconds
  const HISTORY_POLL_MS = 2000;
  const MAX_CONFLICT_ROWS = 300;
  const MAX_TILES = 64;
  const TILE_CACHE = 400;
  const MIN_SCALE = 1e-4, MAX_SCALE = 60; // px per metre
  const C = {
    bg: "#070a0e",
    grid: "#121a25", gridAxis: "#1c2736",
    ring: "#2b3d55", ringText: "#6f819b",
    station: "#ffd76a",
    traffic: "#c3cad4", fleet: "#35d0ff", commanded: "#39ff6a",
    warn: "#ff5a3c",
    confirmed: "#ff3b30", predicted: "#ffb020",
    plan: "#d17dff", planHot: "#f3d2ff", infeasible: "#ff6fae",
    sector: "#7f93b5",
    text: "#d7dee8", muted: "#7f8b9c", halo: "rgba(7,10,14,0.85)",
  };
  const PALETTE = ["#35d0ff", "#39ff6a", "#d17dff", "#ffd76a", "#ff8ad8", "#7dffea", "#ff9f5a", "#a0b4ff"];
  const MONO = 'ui-monospace, "DejaVu Sans Mono", "Liberation Mono", Menlo, Consolas, monospace';

  // ---------------------------------------------------------------- token and URLs
  const TOKEN = new URLSearchParams(location.search).get("token");

  /** A relative URL to this server, with ?token= when the page was opened with one. */
  function apiUrl(path, params) {
    const q = new URLSearchParams(params || {});
    if (TOKEN !== null) q.set("token", TOKEN);
    const s = q.toString();
    return s ? `${path}?${s}` : path;
  }

  // ---------------------------------------------------------------- DOM
  const $ = (id) => document.getElementById(id);
  const el = {
    plan: $("plan"), planWrap: $("plan-wrap"), dist: $("distances"),
    station: $("station"), mode: $("mode"), paused: $("paused"), time: $("time"), date: $("date"),
    nTracks: $("n-tracks"), nConflicts: $("n-conflicts"), nPlans: $("n-plans"), cycle: $("cycle"),
    conn: $("conn"), connText: $("conn-text"), alarmCount: $("alarm-count"),
    banner: $("alarm-banner"), alarmList: $("alarm-list"), dismiss: $("alarm-dismiss"),
    conflicts: $("conflicts").tBodies[0], conflictsEmpty: $("conflicts-empty"), conflictsNote: $("conflicts-note"),
    fleet: $("fleet").tBodies[0], fleetEmpty: $("fleet-empty"), distNote: $("distances-note"),
    timebar: $("timebar"), slider: $("slider"), live: $("live"), sliderTime: $("slider-time"),
    fit: $("fit"), centre: $("centre"), labels: $("labels"),
    cursor: $("cursor"), hover: $("hover"), waiting: $("waiting"),
  };

  // ---------------------------------------------------------------- state
  const gcsView = {
    frame: null,          // the frame currently rendered
    following: true,      // following the newest frame (false: showing one from the history)
    framesReceived: 0,    // frames received over the event stream
    scene: { tracks: [], highlighted: [], cpa: 0, plans: [], alarms: 0 },
    latest: null,         // the newest frame received (rendered when following)
    history: [],          // frame times of the server's history: history[k] is frame i = historyFirst + k
    historyFirst: 0,      // api/history's "first": the index (api/frame?i=) of its oldest frame
    render: null,
    fit: null,
  };
  window.gcsView = gcsView;

  const view = { cx: 0, cy: 0, scale: 0.8, autoFit: true, fitted: false, labels: true };
  const dismissed = new Set();   // alarms the operator dismissed (by alarmKey)
  const seenFresh = new Set();   // alarms this page saw within ALARM_WINDOW_S of their time
  let shown = [];               // alarms in the banner now
  let screenTracks = [];        // [{t, x, y}] of the last plan draw, for hover
  let hoverPair = null;         // "a|b" while the pointer is over a conflict row
  let cursorPx = null;          // {x, y} pointer on the plan
  let lastFrameAt = 0;          // performance.now() of the last stream frame
  let connState = "connecting";

  // ---------------------------------------------------------------- formatting
  const pad2 = (n) => String(n).padStart(2, "0");
  function utcClock(t) {
    if (typeof t !== "number" || !isFinite(t)) return "--:--:--";
    const d = new Date(t * 1000);
    return `${pad2(d.getUTCHours())}:${pad2(d.getUTCMinutes())}:${pad2(d.getUTCSeconds())}`;
  }
  function utcDate(t) {
    if (typeof t !== "number" || !isFinite(t)) return "";
    const d = new Date(t * 1000);
    return `${d.getUTCFullYear()}-${pad2(d.getUTCMonth() + 1)}-${pad2(d.getUTCDate())} UTC`;
  }
  function fmtDist(m) {
    const a = Math.abs(m);
    if (a >= 1000) {
      const km = m / 1000;
      return `${Number.isInteger(km) ? km : km.toFixed(a >= 10000 ? 0 : 1)} km`;
    }
    return `${a >= 10 || Number.isInteger(m) ? Math.round(m) : m.toFixed(1)} m`;
  }
  function fmtSecs(s) {
    if (typeof s !== "number" || !isFinite(s)) return "—";
    if (Math.abs(s) >= 600) return `${(s / 60).toFixed(0)} min`;
    return `${s.toFixed(1)} s`;
  }
  /** Time to entry, as an operator reads it: "T-4 s", "INSIDE" once at or past entry. */
  function fmtEntry(t) {
    if (typeof t !== "number" || !isFinite(t)) return "—";
    if (t <= 0) return "INSIDE";
    if (t >= 600) return `T-${Math.round(t / 60)} min`;
    return `T-${Math.max(1, Math.round(t))} s`;
  }
  const num = (v, d = 1) => (typeof v === "number" && isFinite(v) ? v.toFixed(d) : "—");
  const isNum = (v) => typeof v === "number" && isFinite(v);
  const isPt = (p) => Array.isArray(p) && p.length >= 2 && isNum(p[0]) && isNum(p[1]);
  /** The objects of a frame's list (anything else in it ignored). */
  const objs = (v) => (Array.isArray(v) ? v.filter((x) => x && typeof x === "object") : []);
  const alarmKey = (a) => `${a.time}|${a.vehicle}|${a.reason}|${a.detail}`;
  function niceStep(raw) {
    if (!(raw > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const f = raw / p;
    return (f <= 1 ? 1 : f <= 2 ? 2 : f <= 5 ? 5 : 10) * p;
  }
  function td(text, cls) {
    const c = document.createElement("td");
    c.textContent = text;
    if (cls) c.className = cls;
    return c;
  }

  // ---------------------------------------------------------------- canvas sizing
  /** Size a canvas's backing store to its CSS box at the device pixel ratio; returns its CSS size. */
  function fitCanvas(cv) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, cv.clientWidth), h = Math.max(1, cv.clientHeight);
    const bw = Math.round(w * dpr), bh = Math.round(h * dpr);
    if (cv.width !== bw || cv.height !== bh) { cv.width = bw; cv.height = bh; }
    const ctx = cv.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w, h };
  }

  // ---------------------------------------------------------------- view fitting
  function rings(f) {
    const r = f && f.view && Array.isArray(f.view.range_rings_m) ? f.view.range_rings_m.filter((x) => isNum(x) && x > 0) : [];
    return r;
  }
  /** Fit the largest range ring and every track (and the sector) into the plan. */
  function fitView(f) {
    const cv = el.plan;
    const w = Math.max(1, cv.clientWidth), h = Math.max(1, cv.clientHeight);
    const rr = rings(f);
    const r = rr.length ? Math.max(...rr) : 500;
    let e0 = -r, e1 = r, n0 = -r, n1 = r;
    const grow = (e, n) => {
      if (e < e0) e0 = e; if (e > e1) e1 = e;
      if (n < n0) n0 = n; if (n > n1) n1 = n;
    };
    if (f) {
      for (const t of objs(f.tracks)) if (isNum(t.east_m) && isNum(t.north_m)) grow(t.east_m, t.north_m);
      if (f.sector && Array.isArray(f.sector.polygon_m)) for (const p of f.sector.polygon_m) if (isPt(p)) grow(p[0], p[1]);
    }
    const margin = 36;
    const s = Math.min((w - 2 * margin) / Math.max(1, e1 - e0), (h - 2 * margin) / Math.max(1, n1 - n0));
    view.scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, s));
    view.cx = (e0 + e1) / 2;
    view.cy = (n0 + n1) / 2;
    view.fitted = true;
  }
  /** Whether any track lies outside the plan now (auto-fit refits then). */
  function anyTrackOutside(f) {
    const w = el.plan.clientWidth, h = el.plan.clientHeight;
    const he = (w / 2 - 12) / view.scale, hn = (h / 2 - 12) / view.scale;
    for (const t of objs(f.tracks)) {
      if (!isNum(t.east_m) || !isNum(t.north_m)) continue;
      if (Math.abs(t.east_m - view.cx) > he || Math.abs(t.north_m - view.cy) > hn) return true;
    }
    return false;
  }

  // ---------------------------------------------------------------- map tiles (Web Mercator, optional)
  const tiles = new Map(); // "z/x/y" -> {img, ok, failed}
  const R_A = 6378137.0, E2 = 0.00669437999014;
  function metresPerDeg(latDeg) {
    const phi = latDeg * Math.PI / 180, s = Math.sin(phi);
    const w = Math.sqrt(1 - E2 * s * s);
    const m = R_A * (1 - E2) / (w * w * w), n = R_A / w;
    return { lat: m * Math.PI / 180, lon: n * Math.cos(phi) * Math.PI / 180 };
  }
  function tileUrl(tpl, z, x, y) {
    return tpl.replace("{z}", z).replace("{x}", x).replace("{y}", y).replace("{s}", "abc"[(x + y) % 3]);
  }
  function getTile(tpl, z, x, y, load) {
    const key = `${z}/${x}/${y}`;
    let t = tiles.get(key);
    if (!t && load) {
      if (tiles.size >= TILE_CACHE) tiles.delete(tiles.keys().next().value);
      const img = new Image();
      t = { img, ok: false, failed: false };
      img.onload = () => { t.ok = true; scheduleDraw(); };
      img.onerror = () => { t.failed = true; };
      img.referrerPolicy = "no-referrer";
      img.src = tileUrl(tpl, z, x, y);
      tiles.set(key, t);
    }
    return t;
  }
  function drawTiles(ctx, w, h, f, X, Y) {
    const tpl = f.view && f.view.tile_url;
    const o = f.origin;
    if (!tpl || !o || !isNum(o.lat_deg) || !isNum(o.lon_deg)) return null;
    const k = metresPerDeg(o.lat_deg);
    const toLat = (n) => o.lat_deg + n / k.lat, toLon = (e) => o.lon_deg + e / k.lon;
    const e0 = view.cx - w / 2 / view.scale, e1 = view.cx + w / 2 / view.scale;
    const n0 = view.cy - h / 2 / view.scale, n1 = view.cy + h / 2 / view.scale;
    const latN = Math.min(85, toLat(n1)), latS = Math.max(-85, toLat(n0));
    const lonW = toLon(e0), lonE = toLon(e1);
    const mercY = (lat, z) => {
      const r = lat * Math.PI / 180;
      return (1 - Math.log(Math.tan(r) + 1 / Math.cos(r)) / Math.PI) / 2 * Math.pow(2, z);
    };
    const mercX = (lon, z) => (lon + 180) / 360 * Math.pow(2, z);
    let z = Math.round(Math.log2(156543.03392 * Math.cos(o.lat_deg * Math.PI / 180) * view.scale));
    z = Math.max(0, Math.min(19, z));
    let x0, x1, y0, y1;
    for (;;) {
      x0 = Math.floor(mercX(lonW, z)); x1 = Math.floor(mercX(lonE, z));
      y0 = Math.floor(mercY(latN, z)); y1 = Math.floor(mercY(latS, z));
      if ((x1 - x0 + 1) * (y1 - y0 + 1) <= MAX_TILES || z === 0) break;
      z -= 1;
    }
    const n = Math.pow(2, z);
    const lonOf = (x, zz) => x / Math.pow(2, zz) * 360 - 180;
    const latOf = (y, zz) => Math.atan(Math.sinh(Math.PI * (1 - 2 * y / Math.pow(2, zz)))) * 180 / Math.PI;
    const sx = (lon) => X((lon - o.lon_deg) * k.lon), sy = (lat) => Y((lat - o.lat_deg) * k.lat);
    ctx.imageSmoothingEnabled = true;
    for (let ty = Math.max(0, y0); ty <= Math.min(n - 1, y1); ty++) {
      for (let tx = x0; tx <= x1; tx++) {
        const wx = ((tx % n) + n) % n;
        const left = sx(lonOf(tx, z)), right = sx(lonOf(tx + 1, z));
        const top = sy(latOf(ty, z)), bottom = sy(latOf(ty + 1, z));
        const t = getTile(tpl, z, wx, ty, true);
        if (t.ok) {
          ctx.drawImage(t.img, left, top, right - left + 0.5, bottom - top + 0.5);
          continue;
        }
        // not loaded yet: the part of a loaded parent tile, if any
        for (let up = 1; up <= 4 && z - up >= 0; up++) {
          const d = Math.pow(2, up);
          const p = getTile(tpl, z - up, Math.floor(wx / d), Math.floor(ty / d), false);
          if (p && p.ok) {
            const size = p.img.naturalWidth / d;
            ctx.drawImage(p.img, (wx % d) * size, (ty % d) * size, size, size,
              left, top, right - left + 0.5, bottom - top + 0.5);
            break;
          }
        }
      }
    }
    // darken the map so that the picture on top stays readable
    ctx.fillStyle = "rgba(7,10,14,0.5)";
    ctx.fillRect(0, 0, w, h);
    try { return new URL(tpl.replace(/\{[a-z]\}/g, "0"), location.href).host; } catch (_e) { return "map"; }
  }

  // ---------------------------------------------------------------- plan view
  function drawGrid(ctx, w, h, X, Y) {
    const step = niceStep(70 / view.scale);
    const e0 = view.cx - w / 2 / view.scale, e1 = view.cx + w / 2 / view.scale;
    const n0 = view.cy - h / 2 / view.scale, n1 = view.cy + h / 2 / view.scale;
    ctx.lineWidth = 1;
    ctx.strokeStyle = C.grid;
    ctx.beginPath();
    for (let e = Math.ceil(e0 / step) * step; e <= e1; e += step) {
      const x = Math.round(X(e)) + 0.5; ctx.moveTo(x, 0); ctx.lineTo(x, h);
    }
    for (let n = Math.ceil(n0 / step) * step; n <= n1; n += step) {
      const y = Math.round(Y(n)) + 0.5; ctx.moveTo(0, y); ctx.lineTo(w, y);
    }
    ctx.stroke();
    ctx.strokeStyle = C.gridAxis;
    ctx.beginPath();
    const x0 = Math.round(X(0)) + 0.5, y0 = Math.round(Y(0)) + 0.5;
    ctx.moveTo(x0, 0); ctx.lineTo(x0, h); ctx.moveTo(0, y0); ctx.lineTo(w, y0);
    ctx.stroke();
  }

  function drawRings(ctx, f, X, Y) {
    const cx = X(0), cy = Y(0);
    ctx.lineWidth = 1;
    ctx.font = `11px ${MONO}`;
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    for (const r of rings(f)) {
      const rp = r * view.scale;
      if (rp < 4) continue;
      ctx.strokeStyle = C.ring;
      ctx.beginPath();
      ctx.arc(cx, cy, rp, 0, 2 * Math.PI);
      ctx.stroke();
      if (rp > 18) {
        const label = fmtDist(r);
        ctx.fillStyle = C.halo;
        const tw = ctx.measureText(label).width;
        ctx.fillRect(cx - tw / 2 - 3, cy - rp - 7, tw + 6, 13);
        ctx.fillStyle = C.ringText;
        ctx.textBaseline = "middle";
        ctx.fillText(label, cx, cy - rp);
        ctx.textBaseline = "bottom";
      }
    }
  }

  function drawStation(ctx, f, X, Y) {
    const x = X(0), y = Y(0);
    ctx.strokeStyle = C.station;
    ctx.fillStyle = "rgba(255,215,106,0.18)";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(x, y - 9); ctx.lineTo(x + 8, y + 6); ctx.lineTo(x - 8, y + 6); ctx.closePath();
    ctx.fill(); ctx.stroke();
    ctx.fillStyle = C.station;
    ctx.fillRect(x - 1.5, y - 1.5, 3, 3);
    ctx.font = `600 11px ${MONO}`;
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    ctx.fillText(f && f.station ? String(f.station) : "station", x, y + 9);
  }

  function drawSector(ctx, f, X, Y) {
    const s = f.sector;
    if (!s || !Array.isArray(s.polygon_m)) return;
    const pts = s.polygon_m.filter(isPt);
    if (pts.length < 3) return;
    ctx.beginPath();
    pts.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.closePath();
    ctx.fillStyle = "rgba(127,147,181,0.06)";
    ctx.fill();
    ctx.setLineDash([8, 5]);
    ctx.strokeStyle = C.sector;
    ctx.lineWidth = 1.5;
    ctx.stroke();
    ctx.setLineDash([]);
    let top = pts[0];
    for (const p of pts) if (p[1] > top[1] || (p[1] === top[1] && p[0] < top[0])) top = p;
    ctx.font = `11px ${MONO}`;
    ctx.fillStyle = C.sector;
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    const name = s.name || s.id || s.station;
    ctx.fillText(name ? `sector ${name}` : "sector", X(top[0]) + 4, Y(top[1]) - 3);
  }

  function roleColour(t) {
    return t.role === "commanded" ? C.commanded : t.role === "fleet" ? C.fleet : C.traffic;
  }

  const overlaps = (b, placed) => {
    for (const q of placed) if (b[0] < q[0] + q[2] && b[0] + b[2] > q[0] && b[1] < q[1] + q[3] && b[1] + b[3] > q[1]) return true;
    return false;
  };
  /** The first of the candidate boxes [x, y] (size w x h) clear of those placed (then placed), or null. */
  function findSpot(placed, cands, w, h) {
    for (const [x, y] of cands) {
      const b = [x, y, w, h];
      if (!overlaps(b, placed)) { placed.push(b); return b; }
    }
    return null;
  }
  /** A track label box beside its symbol, clear of the others if it can; null when there is no room
   * and the track may go unlabelled (``force`` false). */
  function placeLabel(placed, x, y, w, h, force) {
    const cands = [];
    for (const d of [0, 16, 34]) {
      cands.push([x + 10 + d, y - h - 6 - d], [x + 10 + d, y + 6 + d], [x - w - 10 - d, y - h - 6 - d], [x - w - 10 - d, y + 6 + d]);
    }
    const b = findSpot(placed, cands, w, h);
    if (b || !force) return b;
    const f = [cands[0][0], cands[0][1], w, h];
    placed.push(f);
    return f;
  }
  /** A box centred on (x, y) if clear, else moved up or down (then sideways) to the nearest clear place. */
  function placeNear(placed, x, y, w, h, step) {
    const cands = [[x - w / 2, y - h / 2]];
    for (let r = 1; r <= 6; r++) cands.push([x - w / 2, y - h / 2 - r * step], [x - w / 2, y - h / 2 + r * step]);
    for (const dx of [w / 2 + 14, -w / 2 - 14]) {
      for (let r = 0; r <= 3; r++) cands.push([x - w / 2 + dx, y - h / 2 - r * step], [x - w / 2 + dx, y - h / 2 + r * step]);
    }
    return findSpot(placed, cands, w, h);
  }

  function drawPlan() {
    const { ctx, w, h } = fitCanvas(el.plan);
    const f = gcsView.frame;
    const X = (e) => w / 2 + (e - view.cx) * view.scale;
    const Y = (n) => h / 2 - (n - view.cy) * view.scale;
    const scene = { tracks: [], highlighted: [], cpa: 0, plans: [], alarms: shown.length };
    ctx.fillStyle = C.bg;
    ctx.fillRect(0, 0, w, h);
    let tileHost = null;
    if (f) tileHost = drawTiles(ctx, w, h, f, X, Y);
    drawGrid(ctx, w, h, X, Y);
    if (!f) {
      drawStation(ctx, f, X, Y);
      gcsView.scene = scene;
      screenTracks = [];
      return;
    }
    drawRings(ctx, f, X, Y);
    drawSector(ctx, f, X, Y);

    // tracks on screen, by role
    const tracks = objs(f.tracks);
    const pos = new Map();
    const vis = [];
    const M = 24;
    for (const t of tracks) {
      if (!isNum(t.east_m) || !isNum(t.north_m)) continue;
      const x = X(t.east_m), y = Y(t.north_m);
      pos.set(t.id, { x, y, t });
      if (x < -M || x > w + M || y < -M || y > h + M) continue;
      vis.push({ t, x, y });
    }
    const dense = vis.length > LABEL_LIMIT;
    const important = (t) => t.role !== "traffic" || t.in_conflict;

    // trails (batched by colour)
    const trailBatches = new Map();
    for (const v of vis) {
      if (dense && !important(v.t)) continue;
      const tr = v.t.trail_m;
      if (!Array.isArray(tr) || tr.length < 2) continue;
      const col = v.t.in_conflict ? C.warn : roleColour(v.t);
      if (!trailBatches.has(col)) trailBatches.set(col, []);
      trailBatches.get(col).push(v);
    }
    ctx.lineWidth = 1.2;
    ctx.globalAlpha = 0.45;
    ctx.setLineDash([]);
    for (const [col, trs] of trailBatches) {
      ctx.strokeStyle = col;
      ctx.beginPath();
      for (const v of trs) {
        let first = true;
        for (const p of v.t.trail_m) {
          if (!isPt(p)) continue;
          if (first) { ctx.moveTo(X(p[0]), Y(p[1])); first = false; } else ctx.lineTo(X(p[0]), Y(p[1]));
        }
        if (!first) ctx.lineTo(v.x, v.y); // on to where the track is now
      }
      ctx.stroke();
    }
    ctx.globalAlpha = 1;

    // active plans
    const plans = objs(f.plans);
    const planLabels = [];
    for (const p of plans) {
      const col = p.feasible === false ? C.infeasible : C.plan;
      const cs = p.current_step;
      const drawn = [];
      let anchor = null;
      for (const u of objs(p.uavs)) {
        const path = Array.isArray(u.path_m) ? u.path_m.filter(isPt) : [];
        if (!path.length) continue;
        drawn.push(u.id);
        if (!anchor) anchor = path[0];
        ctx.strokeStyle = col;
        ctx.globalAlpha = 0.7;
        ctx.lineWidth = 1.5;
        ctx.setLineDash([]);
        ctx.beginPath();
        path.forEach((q, i) => (i ? ctx.lineTo(X(q[0]), Y(q[1])) : ctx.moveTo(X(q[0]), Y(q[1]))));
        ctx.stroke();
        ctx.globalAlpha = 1;
        ctx.fillStyle = col;
        for (const q of path) { ctx.beginPath(); ctx.arc(X(q[0]), Y(q[1]), 2.2, 0, 2 * Math.PI); ctx.fill(); }
        if (isNum(cs) && cs >= 0 && cs < (isNum(p.steps) ? p.steps : path.length - 1) && cs + 1 < path.length) {
          const a = path[cs], b = path[cs + 1];
          ctx.strokeStyle = C.planHot;
          ctx.lineWidth = 4;
          ctx.lineCap = "round";
          ctx.beginPath(); ctx.moveTo(X(a[0]), Y(a[1])); ctx.lineTo(X(b[0]), Y(b[1])); ctx.stroke();
          ctx.lineCap = "butt";
          ctx.fillStyle = C.planHot;
          ctx.beginPath(); ctx.arc(X(b[0]), Y(b[1]), 3.5, 0, 2 * Math.PI); ctx.fill();
        }
        ctx.fillStyle = col;
        ctx.font = `10px ${MONO}`;
        ctx.textAlign = "left";
        ctx.textBaseline = "middle";
        const end = path[path.length - 1];
        ctx.fillText(String(u.id), X(end[0]) + 6, Y(end[1]));
      }
      scene.plans.push({ id: p.id, uavs: drawn, current_step: cs === undefined ? null : cs });
      if (anchor) {
        let step;
        if (!isNum(cs)) step = isNum(p.start) && isNum(f.time) ? `starts in ${Math.max(0, p.start - f.time).toFixed(0)} s` : "not started";
        else if (isNum(p.steps) && cs >= p.steps) step = "done";
        else step = `step ${cs + 1}/${isNum(p.steps) ? p.steps : "?"}`;
        const text = `PLAN${p.reason ? " " + p.reason : ""} · ${step}${p.feasible === false ? " · INFEASIBLE" : ""}`;
        planLabels.push({ x: X(anchor[0]), y: Y(anchor[1]), text, col });
      }
    }

    // velocity leaders (batched by colour)
    const leaderBatches = new Map();
    for (const v of vis) {
      const t = v.t;
      if (dense && !important(t)) continue;
      if (!isNum(t.vel_east_mps) || !isNum(t.vel_north_mps)) continue;
      const col = t.in_conflict ? C.warn : roleColour(t);
      if (!leaderBatches.has(col)) leaderBatches.set(col, []);
      leaderBatches.get(col).push(v);
    }
    ctx.lineWidth = 1;
    for (const [col, vs] of leaderBatches) {
      ctx.strokeStyle = col;
      ctx.globalAlpha = 0.8;
      ctx.beginPath();
      for (const v of vs) {
        ctx.moveTo(v.x, v.y);
        ctx.lineTo(X(v.t.east_m + v.t.vel_east_mps * LEADER_S), Y(v.t.north_m + v.t.vel_north_mps * LEADER_S));
      }
      ctx.stroke();
    }
    ctx.globalAlpha = 1;

    // conflicts: pair line, CPA markers, label
    const conflicts = objs(f.conflicts);
    const conflictLabels = [];
    for (const c of conflicts) {
      const col = c.confirmed ? C.confirmed : C.predicted;
      const hot = hoverPair === `${c.a}|${c.b}`;
      const pa = pos.get(c.a), pb = pos.get(c.b);
      if (isPt(c.cpa_a_m) && isPt(c.cpa_b_m)) {
        const ax = X(c.cpa_a_m[0]), ay = Y(c.cpa_a_m[1]), bx = X(c.cpa_b_m[0]), by = Y(c.cpa_b_m[1]);
        ctx.strokeStyle = col;
        ctx.globalAlpha = 0.55;
        ctx.lineWidth = 1;
        ctx.setLineDash([2, 3]);
        ctx.beginPath();
        if (pa) { ctx.moveTo(pa.x, pa.y); ctx.lineTo(ax, ay); }
        if (pb) { ctx.moveTo(pb.x, pb.y); ctx.lineTo(bx, by); }
        ctx.stroke();
        ctx.globalAlpha = 1;
        ctx.setLineDash([4, 3]);
        ctx.lineWidth = 1.5;
        ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
        ctx.setLineDash([]);
        ctx.lineWidth = 2;
        const s = 4.5;
        ctx.beginPath();
        for (const [x, y] of [[ax, ay], [bx, by]]) {
          ctx.moveTo(x - s, y - s); ctx.lineTo(x + s, y + s); ctx.moveTo(x + s, y - s); ctx.lineTo(x - s, y + s);
        }
        ctx.stroke();
        scene.cpa += 1;
      }
      if (pa && pb) {
        ctx.strokeStyle = col;
        ctx.lineWidth = hot ? 4 : 2.5;
        ctx.setLineDash(c.confirmed ? [] : [10, 5]);
        ctx.beginPath(); ctx.moveTo(pa.x, pa.y); ctx.lineTo(pb.x, pb.y); ctx.stroke();
        ctx.setLineDash([]);
        ctx.lineWidth = hot ? 2.5 : 1.5;
        for (const p of [pa, pb]) { ctx.beginPath(); ctx.arc(p.x, p.y, hot ? 16 : 12, 0, 2 * Math.PI); ctx.stroke(); }
        scene.highlighted.push([c.a, c.b]);
      }
      let lx = null, ly = null;
      if (pa && pb) {
        // the pair line's midpoint, moved off the line on the side away from the CPA markers
        lx = (pa.x + pb.x) / 2; ly = (pa.y + pb.y) / 2;
        const len = Math.hypot(pb.x - pa.x, pb.y - pa.y);
        if (len > 1) {
          let nx = -(pb.y - pa.y) / len, ny = (pb.x - pa.x) / len;
          if (isPt(c.cpa_a_m) && isPt(c.cpa_b_m)) {
            const qx = X((c.cpa_a_m[0] + c.cpa_b_m[0]) / 2) - lx, qy = Y((c.cpa_a_m[1] + c.cpa_b_m[1]) / 2) - ly;
            if (qx * nx + qy * ny > 0) { nx = -nx; ny = -ny; }
          } else if (ny > 0) { nx = -nx; ny = -ny; }
          lx += nx * 16; ly += ny * 16;
        }
      } else if (isPt(c.cpa_a_m) && isPt(c.cpa_b_m)) { lx = X((c.cpa_a_m[0] + c.cpa_b_m[0]) / 2); ly = Y((c.cpa_a_m[1] + c.cpa_b_m[1]) / 2); }
      if (lx !== null) {
        const entry = fmtEntry(c.t_in_s);
        const pair = conflicts.length > 1 ? `${c.a}–${c.b} ` : "";
        conflictLabels.push({ x: lx, y: ly, col, confirmed: !!c.confirmed, text: `${pair}${entry} · ${num(c.d_cpa_m)} m` });
      }
    }

    // track symbols
    const order = { traffic: 0, fleet: 1, commanded: 2 };
    vis.sort((p, q) => (order[p.t.role] || 0) + (p.t.in_conflict ? 3 : 0) - (order[q.t.role] || 0) - (q.t.in_conflict ? 3 : 0));
    if (dense) {
      ctx.fillStyle = C.traffic;
      for (const v of vis) if (!important(v.t)) ctx.fillRect(v.x - 1.5, v.y - 1.5, 3, 3);
    }
    for (const v of vis) {
      const t = v.t;
      scene.tracks.push(t.id);
      if (dense && !important(t)) continue;
      const col = roleColour(t);
      const fill = t.in_conflict ? C.warn : col;
      ctx.lineWidth = 1.5;
      if (t.role === "traffic") {
        const ve = isNum(t.vel_east_mps) ? t.vel_east_mps : 0, vn = isNum(t.vel_north_mps) ? t.vel_north_mps : 0;
        const sp = Math.hypot(ve, vn);
        ctx.save();
        ctx.translate(v.x, v.y);
        if (sp > 0.3) ctx.rotate(Math.atan2(ve, vn));
        ctx.beginPath();
        ctx.moveTo(0, -7); ctx.lineTo(5, 5); ctx.lineTo(0, 2.5); ctx.lineTo(-5, 5); ctx.closePath();
        ctx.fillStyle = fill; ctx.fill();
        ctx.strokeStyle = C.bg; ctx.lineWidth = 1; ctx.stroke();
        ctx.restore();
      } else {
        ctx.beginPath();
        ctx.arc(v.x, v.y, 5, 0, 2 * Math.PI);
        ctx.fillStyle = fill; ctx.fill();
        ctx.strokeStyle = t.in_conflict ? col : C.bg; ctx.stroke();
        if (t.role === "commanded") {
          ctx.strokeStyle = C.commanded;
          ctx.lineWidth = 1.5;
          ctx.beginPath(); ctx.arc(v.x, v.y, 8.5, 0, 2 * Math.PI); ctx.stroke();
        }
      }
    }
    screenTracks = vis;

    // labels: the conflicts' (most urgent first) and plans' boxes first, moved apart when they would
    // overlap (a thin line then joins a label to its place); the track labels placed clear of them
    const placed = [];
    ctx.font = `700 11px ${MONO}`;
    for (const L of conflictLabels) {
      const tw = ctx.measureText(L.text).width;
      L.box = placeNear(placed, L.x, L.y, tw + 10, 18, 21);
    }
    ctx.font = `600 11px ${MONO}`;
    for (const L of planLabels) {
      const tw = ctx.measureText(L.text).width;
      L.box = placeNear(placed, L.x, L.y + 22, tw + 10, 16, 19);
    }
    if (view.labels) {
      ctx.font = `11px ${MONO}`;
      ctx.textAlign = "left";
      ctx.textBaseline = "top";
      let n = 0;
      const labelled = dense ? vis.filter((v) => important(v.t)) : vis;
      for (let i = labelled.length - 1; i >= 0 && n < LABEL_LIMIT; i--, n++) {
        const { t, x, y } = labelled[i];
        const l1 = t.callsign ? `${t.id} ${t.callsign}` : String(t.id);
        const sp = isNum(t.vel_east_mps) && isNum(t.vel_north_mps) ? `  ${Math.hypot(t.vel_east_mps, t.vel_north_mps).toFixed(1)} m/s` : "";
        const l2 = `${isNum(t.alt_m) ? Math.round(t.alt_m) + " m" : "— m"}${sp}`;
        const tw = Math.max(ctx.measureText(l1).width, ctx.measureText(l2).width);
        const b = placeLabel(placed, x, y, tw + 8, 29, important(t));
        if (!b) continue;
        ctx.fillStyle = C.halo;
        ctx.fillRect(b[0], b[1], b[2], b[3]);
        ctx.fillStyle = t.in_conflict ? C.warn : roleColour(t);
        ctx.fillText(l1, b[0] + 4, b[1] + 2);
        ctx.fillStyle = C.muted;
        ctx.fillText(l2, b[0] + 4, b[1] + 15);
      }
    }
    ctx.textBaseline = "middle";
    ctx.textAlign = "left";
    ctx.font = `600 11px ${MONO}`;
    ctx.lineWidth = 1;
    const tether = (L) => { // a label moved off its place: a thin line back to it
      const [bx, by, bw, bh] = L.box;
      const cx = Math.max(bx, Math.min(L.x, bx + bw)), cy = Math.max(by, Math.min(L.y, by + bh));
      if (Math.hypot(cx - L.x, cy - L.y) < 16) return;
      ctx.strokeStyle = L.col; ctx.lineWidth = 1; ctx.globalAlpha = 0.7;
      ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(L.x, L.y); ctx.stroke();
      ctx.globalAlpha = 1;
    };
    for (const L of planLabels) {
      if (!L.box) continue;
      tether(L);
      const [bx, by, bw, bh] = L.box;
      ctx.fillStyle = C.halo;
      ctx.fillRect(bx, by, bw, bh);
      ctx.strokeStyle = L.col;
      ctx.strokeRect(bx + 0.5, by + 0.5, bw - 1, bh - 1);
      ctx.fillStyle = L.col;
      ctx.fillText(L.text, bx + 5, by + bh / 2 + 0.5);
    }
    ctx.font = `700 11px ${MONO}`;
    for (const L of conflictLabels) {
      if (!L.box) continue;
      tether(L);
      const [bx, by, bw, bh] = L.box;
      ctx.fillStyle = L.col;
      ctx.fillRect(bx, by, bw, bh);
      ctx.fillStyle = L.confirmed ? "#fff" : "#111";
      ctx.fillText(L.text, bx + 5, by + bh / 2 + 0.5);
    }
    drawStation(ctx, f, X, Y);
    drawScaleBar(ctx, w, h, tileHost);
    gcsView.scene = scene;
    updateHover();
  }

  function drawScaleBar(ctx, w, h, tileHost) {
    const len = niceStep(110 / view.scale);
    const px = len * view.scale;
    const x1 = w - 16, x0 = x1 - px, y = h - 18;
    ctx.strokeStyle = C.text; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x0, y - 5); ctx.lineTo(x0, y); ctx.lineTo(x1, y); ctx.lineTo(x1, y - 5); ctx.stroke();
    ctx.font = `11px ${MONO}`; ctx.fillStyle = C.text; ctx.textAlign = "center"; ctx.textBaseline = "bottom";
    ctx.fillText(fmtDist(len), (x0 + x1) / 2, y - 3);
    // north arrow
    const nx = w - 24, ny = h - 70;
    ctx.fillStyle = C.muted;
    ctx.beginPath(); ctx.moveTo(nx, ny - 12); ctx.lineTo(nx + 6, ny + 4); ctx.lineTo(nx, ny); ctx.lineTo(nx - 6, ny + 4); ctx.closePath(); ctx.fill();
    ctx.textBaseline = "top";
    ctx.fillText("N", nx, ny + 6);
    if (tileHost) {
      ctx.textAlign = "right"; ctx.textBaseline = "bottom"; ctx.fillStyle = C.muted; ctx.font = `10px ${MONO}`;
      ctx.fillText(`map tiles: ${tileHost}`, w - 16, h - 34);
    }
  }

  // ---------------------------------------------------------------- hover and cursor read-outs
  function updateHover() {
    if (!cursorPx || !gcsView.frame) { el.hover.hidden = true; el.cursor.textContent = ""; return; }
    const { x, y } = cursorPx;
    const w = el.plan.clientWidth, h = el.plan.clientHeight;
    const e = view.cx + (x - w / 2) / view.scale, n = view.cy - (y - h / 2) / view.scale;
    const rng = Math.hypot(e, n), brg = ((Math.atan2(e, n) * 180 / Math.PI) + 360) % 360;
    el.cursor.textContent = `E ${fmtDist(e)}  N ${fmtDist(n)}   ${fmtDist(rng)} ${brg.toFixed(0).padStart(3, "0")}°`;
    let best = null, bd = 100;
    for (const v of screenTracks) {
      const d = (v.x - x) * (v.x - x) + (v.y - y) * (v.y - y);
      if (d < bd) { bd = d; best = v; }
    }
    if (!best) { el.hover.hidden = true; return; }
    const t = best.t;
    const sp = isNum(t.vel_east_mps) && isNum(t.vel_north_mps) ? Math.hypot(t.vel_east_mps, t.vel_north_mps) : null;
    const trk = sp ? ((Math.atan2(t.vel_east_mps, t.vel_north_mps) * 180 / Math.PI) + 360) % 360 : null;
    const lines = [
      `${t.id}${t.callsign ? "  " + t.callsign : ""}`,
      `role    ${t.role || "—"}${t.in_conflict ? "  IN CONFLICT" : ""}`,
      `source  ${t.source || "—"}`,
      `E/N     ${num(t.east_m)} / ${num(t.north_m)} m`,
      `alt     ${num(t.alt_m)} m`,
      `speed   ${sp === null ? "—" : sp.toFixed(1) + " m/s"}${trk === null ? "" : "  track " + trk.toFixed(0) + "°"}`,
    ];
    el.hover.textContent = lines.join("\n");
    el.hover.hidden = false;
    const hx = Math.min(best.x + 16, w - el.hover.offsetWidth - 6), hy = Math.min(best.y + 16, h - el.hover.offsetHeight - 6);
    el.hover.style.transform = `translate(${Math.max(4, hx)}px, ${Math.max(4, hy)}px)`;
  }

  // ---------------------------------------------------------------- distances chart
  function drawDistances() {
    const { ctx, w, h } = fitCanvas(el.dist);
    ctx.fillStyle = "#0d1219";
    ctx.fillRect(0, 0, w, h);
    const f = gcsView.frame;
    const d = f && f.distances;
    if (!d) {
      el.distNote.textContent = "";
      ctx.fillStyle = C.muted;
      ctx.font = `italic 13px system-ui, sans-serif`;
      ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText("no active cluster", w / 2, h / 2);
      return;
    }
    const series = objs(d.series).filter((s) => Array.isArray(s.t_s) && Array.isArray(s.d_m));
    const planned = objs(d.planned).filter((s) => Array.isArray(s.t_s) && Array.isArray(s.d_m));
    const pairKey = (s) => `${s.a}|${s.b}`;
    const colours = new Map();
    for (const s of [...series, ...planned]) if (!colours.has(pairKey(s))) colours.set(pairKey(s), PALETTE[colours.size % PALETTE.length]);
    const now = isNum(f.time) && isNum(d.t0) ? f.time - d.t0 : null;
    let tmax = now !== null ? now : 1, tmin = 0, dmax = 0, dmin = Infinity;
    for (const s of [...series, ...planned]) {
      for (const t of s.t_s) if (isNum(t)) { if (t > tmax) tmax = t; if (t < tmin) tmin = t; }
      for (const v of s.d_m) if (isNum(v)) { if (v > dmax) dmax = v; }
    }
    for (const s of series) for (const v of s.d_m) if (isNum(v) && v < dmin) dmin = v;
    const sep = isNum(d.separation_m) ? d.separation_m : null, alert = isNum(d.alert_m) ? d.alert_m : null;
    dmax = Math.max(dmax, (sep || 0) * 1.4, (alert || 0) * 1.4, 10);
    const ystep = niceStep(dmax / 5);
    dmax = Math.ceil(dmax / ystep) * ystep;
    if (tmax - tmin < 1) tmax = tmin + 1;
    const L = 46, Rm = 12, T = 10, B = 34 + Math.ceil(colours.size / 3) * 14;
    const pw = Math.max(10, w - L - Rm), ph = Math.max(10, h - T - B);
    const px = (t) => L + (t - tmin) / (tmax - tmin) * pw, py = (v) => T + ph - v / dmax * ph;
    // grid and axes
    ctx.font = `10px ${MONO}`;
    ctx.strokeStyle = "#1a2332"; ctx.lineWidth = 1;
    ctx.fillStyle = C.muted;
    ctx.textAlign = "right"; ctx.textBaseline = "middle";
    ctx.beginPath();
    for (let v = 0; v <= dmax + 1e-9; v += ystep) { const y = Math.round(py(v)) + 0.5; ctx.moveTo(L, y); ctx.lineTo(L + pw, y); ctx.fillText(String(Math.round(v)), L - 5, y); }
    const xstep = niceStep((tmax - tmin) / 6);
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    for (let t = Math.ceil(tmin / xstep) * xstep; t <= tmax + 1e-9; t += xstep) { const x = Math.round(px(t)) + 0.5; ctx.moveTo(x, T); ctx.lineTo(x, T + ph); ctx.fillText(String(+t.toFixed(1)), x, T + ph + 4); }
    ctx.stroke();
    ctx.strokeStyle = "#33425a";
    ctx.strokeRect(L + 0.5, T + 0.5, pw, ph);
    ctx.fillStyle = C.muted;
    ctx.textAlign = "right"; ctx.textBaseline = "top";
    ctx.fillText("s since t0", L + pw, T + ph + 16);
    ctx.save();
    ctx.translate(11, T + ph / 2); ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center"; ctx.textBaseline = "middle";
    ctx.fillText("distance (m)", 0, 0);
    ctx.restore();
    // clip to the plot for the lines
    ctx.save();
    ctx.beginPath(); ctx.rect(L, T, pw, ph); ctx.clip();
    const hline = (v, col) => {
      if (v === null) return;
      const y = Math.round(py(v)) + 0.5;
      ctx.strokeStyle = col; ctx.lineWidth = 1.5; ctx.setLineDash([]);
      ctx.beginPath(); ctx.moveTo(L, y); ctx.lineTo(L + pw, y); ctx.stroke();
    };
    const hlabel = (v, col, label, below, left) => { // the lower line's label under it (left), the upper's over it
      if (v === null) return;
      const y = Math.round(py(v)) + 0.5;
      if (below && y + 14 > T + ph) below = false; // no room under it: over it, on the left
      ctx.fillStyle = col; ctx.font = `10px ${MONO}`;
      ctx.textBaseline = below ? "top" : "bottom";
      ctx.textAlign = left ? "left" : "right";
      ctx.fillText(label, left ? L + 4 : L + pw - 4, below ? y + 3 : y - 2);
    };
    hline(alert, C.predicted);
    hline(sep, C.confirmed);
    const alertLow = alert !== null && (sep === null || alert <= sep);
    const sepLow = !alertLow && sep !== null && alert !== null;
    hlabel(alert, C.predicted, `alert ${num(alert)} m`, alertLow, alertLow);
    hlabel(sep, C.confirmed, `separation ${num(sep)} m`, sepLow, sepLow);
    if (now !== null) {
      ctx.strokeStyle = "#5d6b80"; ctx.setLineDash([2, 3]); ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(px(now), T); ctx.lineTo(px(now), T + ph); ctx.stroke();
      ctx.setLineDash([]);
    }
    const line = (s, dash, width) => {
      ctx.strokeStyle = colours.get(pairKey(s)); ctx.lineWidth = width; ctx.setLineDash(dash);
      ctx.beginPath();
      let first = true;
      const n = Math.min(s.t_s.length, s.d_m.length);
      for (let i = 0; i < n; i++) {
        if (!isNum(s.t_s[i]) || !isNum(s.d_m[i])) continue;
        const x = px(s.t_s[i]), y = py(s.d_m[i]);
        if (first) { ctx.moveTo(x, y); first = false; } else ctx.lineTo(x, y);
      }
      ctx.stroke();
      ctx.setLineDash([]);
    };
    // planned points may be finer than the plan's steps: the dots mark its step boundaries only
    const plan = objs(f.plans).find((p) => p.id === d.plan);
    const off = plan && isNum(plan.start) && isNum(plan.step_s) && plan.step_s > 0 ? plan.start - d.t0 : null;
    const boundary = (t) => off === null || Math.abs((t - off) / plan.step_s - Math.round((t - off) / plan.step_s)) < 1e-3;
    for (const s of planned) {
      line(s, [5, 4], 1.3);
      ctx.fillStyle = colours.get(pairKey(s));
      const n = Math.min(s.t_s.length, s.d_m.length);
      if (off === null && n > 60) continue;
      for (let i = 0; i < n; i++) {
        if (!isNum(s.t_s[i]) || !isNum(s.d_m[i]) || !boundary(s.t_s[i])) continue;
        ctx.beginPath(); ctx.arc(px(s.t_s[i]), py(s.d_m[i]), 2, 0, 2 * Math.PI); ctx.fill();
      }
    }
    for (const s of series) line(s, [], 2);
    ctx.restore();
    // legend
    ctx.font = `10px ${MONO}`; ctx.textAlign = "left"; ctx.textBaseline = "middle";
    let i = 0;
    const ly0 = T + ph + 34;
    const colW = pw / 3;
    for (const [key, col] of colours) {
      const [a, b] = key.split("|");
      const x = L + (i % 3) * colW, y = ly0 + Math.floor(i / 3) * 14;
      ctx.strokeStyle = col; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + 14, y); ctx.stroke();
      ctx.fillStyle = C.text;
      ctx.fillText(`${a}–${b}`, x + 18, y);
      i++;
    }
    ctx.fillStyle = C.muted; ctx.textAlign = "left"; ctx.textBaseline = "top";
    ctx.fillText("— measured  - - planned", L, T + ph + 16);
    const cl = Array.isArray(d.cluster) ? d.cluster.join(", ") : "";
    el.distNote.textContent = `${cl}${dmin < Infinity ? ` · min ${dmin.toFixed(1)} m` : ""}${d.active === false ? " · plan over" : ""}`;
  }

  // ---------------------------------------------------------------- header, banner, tables
  function renderHeader(f) {
    el.station.textContent = f.station != null ? String(f.station) : "—";
    const mode = typeof f.mode === "string" ? f.mode : "";
    el.mode.textContent = mode ? mode.toUpperCase() : "—";
    el.mode.dataset.mode = mode;
    el.time.textContent = utcClock(f.time);
    el.date.textContent = utcDate(f.time);
    const nt = Array.isArray(f.tracks) ? f.tracks.length : 0;
    const nc = Array.isArray(f.conflicts) ? f.conflicts.length : 0;
    el.nTracks.textContent = String(nt);
    el.nConflicts.textContent = String(nc);
    el.nConflicts.classList.toggle("hot", nc > 0);
    el.nPlans.textContent = String(Array.isArray(f.plans) ? f.plans.length : 0);
    const cy = f.health && f.health.cycle_s;
    el.cycle.textContent = isNum(cy) ? (cy < 1 ? `${(cy * 1000).toFixed(0)} ms` : `${cy.toFixed(1)} s`) : "—";
    el.paused.hidden = gcsView.following;
    el.planWrap.classList.toggle("history", !gcsView.following);
    // Every mode keeps its history on the server: a live operator can look back too.
    const showBar = mode === "replay" || mode === "remote" || mode === "live";
    if (el.timebar.hidden === showBar) {
      el.timebar.hidden = !showBar;
      if (showBar) pollHistory();
    }
    el.live.classList.toggle("on", gcsView.following);
    document.title = `${f.station || "gcs"} · ${nc} conflict${nc === 1 ? "" : "s"} — gcs`;
  }

  /** The frame's alarms the banner may show: those this page saw within ALARM_WINDOW_S of their time.
   * An alarm seen fresh stays (however old it gets) until dismissed: it never goes unseen because
   * the operator looked away; one already old when the page first saw it (a page opened late, a
   * replay's past) is not shown. */
  function liveAlarms(f) {
    const all = objs(f.alarms);
    const keys = new Set();
    for (const a of all) {
      const k = alarmKey(a);
      keys.add(k);
      if (!isNum(a.time) || !isNum(f.time) || a.time > f.time - ALARM_WINDOW_S) seenFresh.add(k);
    }
    for (const k of seenFresh) if (!keys.has(k)) seenFresh.delete(k); // gone from the frame's last 20
    return all.filter((a) => seenFresh.has(alarmKey(a)));
  }
  /** The frame whose alarms the banner shows: the newest one, even while the history is shown. */
  function alarmSource() {
    const f = gcsView.frame, l = gcsView.latest;
    if (gcsView.following || !l || !f) return f || l;
    return isNum(l.time) && isNum(f.time) && l.time < f.time ? f : l;
  }
  function renderBanner() {
    const f = alarmSource();
    if (!f) return;
    const recent = liveAlarms(f);
    shown = recent.filter((a) => !dismissed.has(alarmKey(a)));
    el.alarmCount.hidden = recent.length === 0;
    el.alarmCount.textContent = `${recent.length} alarm${recent.length === 1 ? "" : "s"}`;
    if (!shown.length) { el.banner.hidden = true; el.alarmList.replaceChildren(); return; }
    const items = [];
    for (let i = shown.length - 1; i >= 0; i--) { // newest first
      const a = shown[i];
      const li = document.createElement("li");
      const part = (cls, text) => { const s = document.createElement("span"); s.className = cls; s.textContent = text; li.appendChild(s); };
      part("a-time", utcClock(a.time));
      part("a-vehicle", a.vehicle != null ? String(a.vehicle) : "—");
      part("a-reason", a.reason != null ? String(a.reason).replace(/_/g, " ") : "alarm");
      part("a-detail", a.detail != null ? String(a.detail) : "");
      items.push(li);
    }
    el.alarmList.replaceChildren(...items);
    el.banner.hidden = false;
  }

  function renderConflicts(f) {
    const cs = objs(f.conflicts);
    const rows = [];
    for (const c of cs.slice(0, MAX_CONFLICT_ROWS)) {
      const tr = document.createElement("tr");
      tr.dataset.a = String(c.a);
      tr.dataset.b = String(c.b);
      tr.dataset.confirmed = c.confirmed ? "true" : "false";
      const t = c.t_in_s;
      tr.className = isNum(t) && t <= 0 ? "inside" : c.confirmed ? "urgent" : isNum(t) && t <= 30 ? "soon" : "later";
      tr.append(td(`${c.a} – ${c.b}`), td(c.confirmed ? "CONFIRMED" : "predicted", "state"),
        td(isNum(t) && t <= 0 ? "INSIDE" : fmtSecs(t), "num entry"), td(fmtSecs(c.t_cpa_s), "num"), td(num(c.d_cpa_m), "num"));
      rows.push(tr);
    }
    if (cs.length > MAX_CONFLICT_ROWS) {
      const tr = document.createElement("tr");
      tr.className = "more";
      const cell = td(`… ${cs.length - MAX_CONFLICT_ROWS} more`);
      cell.colSpan = 5;
      tr.append(cell);
      rows.push(tr);
    }
    el.conflicts.replaceChildren(...rows);
    el.conflictsEmpty.hidden = cs.length > 0;
    const nconf = cs.filter((c) => c.confirmed).length;
    el.conflictsNote.textContent = cs.length ? `${nconf} confirmed · ${cs.length - nconf} predicted` : "";
  }

  function renderFleet(f) {
    const fl = objs(f.fleet);
    const alarmed = new Set(shown.map((a) => a.vehicle));
    const rows = fl.map((v) => {
      const tr = document.createElement("tr");
      tr.dataset.id = String(v.id);
      if (v.commanded) tr.classList.add("commanded");
      if (alarmed.has(v.id)) tr.classList.add("alarm");
      const link = td(v.link != null ? String(v.link) : "—", "link");
      link.title = link.textContent;
      tr.append(td(String(v.id), "vid"), td(v.mode != null ? String(v.mode) : "—"),
        td(v.commanded ? "UNDER COMMAND" : "—", "cmd"), link);
      return tr;
    });
    el.fleet.replaceChildren(...rows);
    el.fleetEmpty.hidden = fl.length > 0;
  }

  // ---------------------------------------------------------------- render
  /** Render a frame now (synchronously): header, banner, tables, plan, chart; gcsView.scene after. */
  function render(f) {
    if (!f || typeof f !== "object") return;
    gcsView.frame = f;
    el.waiting.hidden = true;
    renderHeader(f);
    renderBanner();
    renderConflicts(f);
    renderFleet(f);
    if (view.autoFit && (!view.fitted || anyTrackOutside(f))) fitView(f);
    drawPlan();
    drawDistances();
    updateSliderLabel();
    document.body.dataset.time = String(f.time);
    document.body.dataset.seq = String(f.seq);
  }
  gcsView.render = render;
  /** Where the plan view draws a point (CSS pixels in the canvas): for tests and tools. */
  gcsView.toScreen = (east_m, north_m) => ({
    x: el.plan.clientWidth / 2 + (east_m - view.cx) * view.scale,
    y: el.plan.clientHeight / 2 - (north_m - view.cy) * view.scale,
  });
  gcsView.fit = () => { view.autoFit = true; fitView(gcsView.frame); drawPlan(); };

  let rafPending = false, pendingFrame = null, planDirty = false;
  function tick() {
    rafPending = false;
    if (pendingFrame) { const f = pendingFrame; pendingFrame = null; planDirty = false; render(f); }
    else if (planDirty) { planDirty = false; drawPlan(); }
  }
  function scheduleFrame(f) {
    pendingFrame = f;
    if (!rafPending) { rafPending = true; requestAnimationFrame(tick); }
  }
  function scheduleDraw() {
    planDirty = true;
    if (!rafPending) { rafPending = true; requestAnimationFrame(tick); }
  }

  // ---------------------------------------------------------------- event stream
  function setConn(state, text) {
    connState = state;
    el.conn.dataset.state = state;
    el.connText.textContent = text || state;
  }
  function onFrame(f) {
    if (!f || typeof f !== "object") return;
    gcsView.framesReceived += 1;
    gcsView.latest = f;
    lastFrameAt = performance.now();
    if (connState !== "open") setConn("open", "live");
    growHistory(f);
    if (gcsView.following) scheduleFrame(f);
    else refreshAlarms(); // the history is shown: the newest frame's alarms still show
  }
  let es = null;
  function connect() {
    es = new EventSource(apiUrl("events"));
    es.onopen = () => setConn("open", "live");
    const handler = (ev) => {
      let f;
      try { f = JSON.parse(ev.data); } catch (_e) { return; }
      onFrame(f);
    };
    es.addEventListener("frame", handler);
    es.onmessage = (ev) => { // an unnamed event: accepted if it is a frame
      let f;
      try { f = JSON.parse(ev.data); } catch (_e) { return; }
      if (f && f.kind === "frame") onFrame(f);
    };
    es.onerror = () => {
      if (es.readyState === EventSource.CLOSED) {
        setConn("closed", "disconnected");
        es.close();
        setTimeout(connect, 3000);
      } else {
        setConn("reconnecting", "reconnecting");
      }
    };
  }
  setInterval(() => {
    if (connState !== "open" && connState !== "stale") return;
    const f = gcsView.latest;
    const cyc = f && f.health && isNum(f.health.cycle_s) ? f.health.cycle_s : 1;
    const age = (performance.now() - lastFrameAt) / 1000;
    if (lastFrameAt && age > Math.max(5, 3 * cyc)) setConn("stale", `no frame for ${age.toFixed(0)} s`);
    else if (connState === "stale") setConn("open", "live");
  }, 1000);

  async function fetchJson(path, params) {
    try {
      const r = await fetch(apiUrl(path, params), { cache: "no-store" });
      if (!r.ok) return null;
      return await r.json();
    } catch (_e) {
      return null;
    }
  }

  // ---------------------------------------------------------------- history and slider
  // The slider's values are the server's history indices (api/frame?i=N): they never shift; the
  // bounded history drops its oldest frames, api/history says the index of its first ("first").
  const HISTORY_KEPT = 200000;
  function updateSliderRange() {
    const h = gcsView.history, first = gcsView.historyFirst;
    el.slider.min = String(first);
    el.slider.max = String(first + Math.max(0, h.length - 1));
    if (gcsView.following) el.slider.value = el.slider.max;
    updateSliderLabel();
  }
  function updateSliderLabel() {
    const h = gcsView.history;
    if (gcsView.following) {
      el.sliderTime.textContent = `live · ${utcClock(gcsView.frame && gcsView.frame.time)} · ${h.length} frames`;
      return;
    }
    const f = gcsView.frame;
    const newest = h.length ? h[h.length - 1] : null;
    const rel = f && isNum(f.time) && newest !== null ? ` (${(f.time - newest).toFixed(0)} s)` : "";
    const pos = Number(el.slider.value) - gcsView.historyFirst + 1;
    el.sliderTime.textContent = `${utcClock(f && f.time)}${rel} · ${pos}/${h.length}`;
  }
  /** A frame received while the history is shown grows the slider until the next poll. */
  function growHistory(f) {
    const h = gcsView.history;
    if (!isNum(f.time) || (h.length && f.time <= h[h.length - 1])) return;
    h.push(f.time);
    if (h.length > HISTORY_KEPT) { const k = h.length - HISTORY_KEPT; h.splice(0, k); gcsView.historyFirst += k; }
    updateSliderRange();
  }
  let historyBusy = false;
  async function pollHistory() {
    if (historyBusy) return;
    historyBusy = true;
    const r = await fetchJson("api/history");
    historyBusy = false;
    if (!r || !Array.isArray(r.times)) return;
    gcsView.history = r.times;
    gcsView.historyFirst = Number.isInteger(r.first) ? r.first : 0;
    updateSliderRange();
    if (!gcsView.following && gcsView.frame && isNum(gcsView.frame.time) && wantIndex === null && !fetchBusy) {
      // the rendered frame's index, found again by its time
      const t = gcsView.frame.time, h = r.times;
      let lo = 0, hi = h.length - 1;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (h[mid] < t) lo = mid + 1; else hi = mid; }
      el.slider.value = String(gcsView.historyFirst + lo);
      updateSliderLabel();
    }
  }
  setInterval(() => { if (!el.timebar.hidden) pollHistory(); }, HISTORY_POLL_MS);

  let wantIndex = null, fetchBusy = false;
  async function fetchIndex() {
    if (fetchBusy) return;
    fetchBusy = true;
    while (wantIndex !== null) {
      const i = wantIndex;
      wantIndex = null;
      const f = await fetchJson("api/frame", { i });
      if (f && !gcsView.following && wantIndex === null) render(f);
    }
    fetchBusy = false;
  }
  function goHistory(i) {
    gcsView.following = false;
    wantIndex = i;
    el.paused.hidden = false;
    el.live.classList.remove("on");
    el.planWrap.classList.add("history");
    fetchIndex();
  }
  function goLive() {
    gcsView.following = true;
    wantIndex = null;
    el.slider.value = el.slider.max;
    if (gcsView.latest) render(gcsView.latest);
    else if (gcsView.frame) render(gcsView.frame);
    el.paused.hidden = true;
    el.live.classList.add("on");
    el.planWrap.classList.remove("history");
  }
  gcsView.live = goLive;
  el.slider.addEventListener("input", () => goHistory(Number(el.slider.value)));
  el.live.addEventListener("click", goLive);

  // ---------------------------------------------------------------- interaction
  /** The banner (and what depends on it) again, without re-rendering the frame. */
  function refreshAlarms() {
    renderBanner();
    if (gcsView.frame) renderFleet(gcsView.frame);
    gcsView.scene = { ...gcsView.scene, alarms: shown.length };
  }
  el.dismiss.addEventListener("click", () => {
    for (const a of shown) dismissed.add(alarmKey(a));
    refreshAlarms();
  });
  el.alarmCount.addEventListener("click", () => {
    dismissed.clear();
    refreshAlarms();
  });
  el.fit.addEventListener("click", () => gcsView.fit());
  el.centre.addEventListener("click", () => {
    view.autoFit = false; view.cx = 0; view.cy = 0;
    const rr = rings(gcsView.frame);
    const r = rr.length ? Math.max(...rr) : 500;
    view.scale = Math.min(el.plan.clientWidth, el.plan.clientHeight) / 2 / (r * 1.08);
    drawPlan();
  });
  el.labels.addEventListener("click", () => {
    view.labels = !view.labels;
    el.labels.classList.toggle("on", view.labels);
    drawPlan();
  });

  const cv = el.plan;
  cv.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const r = cv.getBoundingClientRect();
    const mx = ev.clientX - r.left, my = ev.clientY - r.top;
    const w = cv.clientWidth, h = cv.clientHeight;
    const dy = ev.deltaMode === 1 ? ev.deltaY * 16 : ev.deltaMode === 2 ? ev.deltaY * h : ev.deltaY;
    const k = Math.exp(-Math.max(-400, Math.min(400, dy)) * 0.0015);
    const we = view.cx + (mx - w / 2) / view.scale, wn = view.cy - (my - h / 2) / view.scale;
    view.scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, view.scale * k));
    view.cx = we - (mx - w / 2) / view.scale;
    view.cy = wn + (my - h / 2) / view.scale;
    view.autoFit = false;
    scheduleDraw();
  }, { passive: false });

  let drag = null;
  cv.addEventListener("pointerdown", (ev) => {
    if (ev.button !== 0) return;
    drag = { x: ev.clientX, y: ev.clientY, cx: view.cx, cy: view.cy, moved: false };
    cv.setPointerCapture(ev.pointerId);
    cv.classList.add("dragging");
  });
  cv.addEventListener("pointermove", (ev) => {
    const r = cv.getBoundingClientRect();
    cursorPx = { x: ev.clientX - r.left, y: ev.clientY - r.top };
    if (drag) {
      const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
      if (drag.moved) {
        view.cx = drag.cx - dx / view.scale;
        view.cy = drag.cy + dy / view.scale;
        view.autoFit = false;
        scheduleDraw();
        return;
      }
    }
    updateHover();
  });
  const endDrag = (ev) => {
    if (!drag) return;
    drag = null;
    cv.classList.remove("dragging");
    try { cv.releasePointerCapture(ev.pointerId); } catch (_e) { /* already released */ }
  };
  cv.addEventListener("pointerup", endDrag);
  cv.addEventListener("pointercancel", endDrag);
  cv.addEventListener("pointerleave", () => { if (!drag) { cursorPx = null; updateHover(); } });

  // conflict rows: hover emphasises the pair, click centres on it
  const conflictRow = (ev) => {
    const tr = ev.target.closest && ev.target.closest("tr");
    return tr && tr.dataset.a !== undefined ? tr : null;
  };
  el.conflicts.addEventListener("mouseover", (ev) => {
    const tr = conflictRow(ev);
    const key = tr ? `${tr.dataset.a}|${tr.dataset.b}` : null;
    if (key !== hoverPair) { hoverPair = key; scheduleDraw(); }
  });
  el.conflicts.addEventListener("mouseleave", () => { hoverPair = null; scheduleDraw(); });
  el.conflicts.addEventListener("click", (ev) => {
    const tr = conflictRow(ev);
    const f = gcsView.frame;
    if (!tr || !f) return;
    const pts = objs(f.tracks).filter((t) => t.id === tr.dataset.a || t.id === tr.dataset.b);
    if (!pts.length) return;
    view.cx = pts.reduce((s, t) => s + t.east_m, 0) / pts.length;
    view.cy = pts.reduce((s, t) => s + t.north_m, 0) / pts.length;
    view.autoFit = false;
    scheduleDraw();
  });

  el.fleet.addEventListener("click", (ev) => {
    const tr = ev.target.closest && ev.target.closest("tr");
    const f = gcsView.frame;
    const t = tr && f && objs(f.tracks).find((x) => x.id === tr.dataset.id);
    if (!t || !isNum(t.east_m) || !isNum(t.north_m)) return;
    view.cx = t.east_m; view.cy = t.north_m; view.autoFit = false;
    scheduleDraw();
  });

  document.addEventListener("keydown", (ev) => {
    if (ev.target && (ev.target.tagName === "INPUT" && ev.target.type !== "range")) return;
    if (ev.key === "f" || ev.key === "F") gcsView.fit();
    else if (ev.key === "l" || ev.key === "L") goLive();
  });

  new ResizeObserver(() => {
    if (view.autoFit && gcsView.frame) fitView(gcsView.frame);
    scheduleDraw();
    drawDistances();
  }).observe(el.planWrap);

  // ---------------------------------------------------------------- start
  el.waiting.textContent = "waiting for the first frame…";
  drawPlan();
  drawDistances();
  connect(); // the stream starts with the latest frame: no api/frame request (a 404 before the first frame)
})();
