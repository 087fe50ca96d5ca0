// The aerotouch operator panel: the browser side of docs/panel.md.
//
// The panel shows one vehicle at a time (the selector) and the whole fleet's overview.
// Reads come over the WebSocket (`/api/vehicles/NAME/ws`: that vehicle's telemetry, every
// event, the overview) and `GET /api/vehicles`, `/api/vehicles/NAME/state`, `.../params`;
// commands are `POST /api/vehicles/NAME/...` or, for every vehicle, `POST /api/fleet/...`.
// Every `/api/` request carries the token (`Authorization: Bearer`; the WebSocket's as a
// subprotocol): the command token, or an observer's read-only one. All drawing happens in
// one requestAnimationFrame callback; messages only update data and mark what needs
// drawing.

(() => {
  'use strict';

  const PLOT_WINDOW_S = 30;
  const EVENTS_SHOWN = 15;
  const EVENTS_KEPT = 50;
  const DEBUG_SAMPLES = 2000;
  const STATUS_PERIOD_MS = 200;
  const FORCE_SEND_PERIOD_MS = 120; // fewer than 10 live f_d targets per second
  const TELEMETRY_STALE_MS = 1000;
  const SNAPSHOT_POLL_MS = 2000;
  const SNAPSHOT_REFRESH_MS = 10000;
  const RECONNECT_MIN_MS = 500;
  const RECONNECT_MAX_MS = 8000;
  const TOKEN_KEY = 'aerotouch.token';
  const VEHICLE_KEY = 'aerotouch.vehicle';
  const BOOT_RETRY_MS = 2000;

  // Profile kinds, their parameters and defaults: the server's (GET /api/profiles, one
  // set for the panel, its server and the ground's command line).
  let profiles = {};

  const COLOURS = {
    force: '#4fc3f7',
    forceDesired: '#ffb74d',
    sz: '#81c784',
    szDesired: '#ce93d8',
    axis: '#8a94a3',
    grid: '#2a313c',
    current: '#37e07a',
    desired: '#ff5ee0',
  };

  const $ = (id) => document.getElementById(id);

  // ---- What the panel knows ---------------------------------------------------------

  const view = {
    vehicle: null,           // the selected vehicle
    vehicles: [],            // every vehicle of the panel, in name order
    access: null,            // 'command' or 'read' (the token's)
    identity: null,          // this station's ground identity
    fleet: [],               // the overview's rows (the server's `fleet` message)
    limits: { max_force_n: 8 },
    agentConnected: null,
    lastState: null,         // the last `state` message
    lastStateAtMs: null,     // Date.now() when it arrived
    ground: null,
    features: null,
    thumbnail: null,         // { canvas, width, height, fullWidth, fullHeight }
    events: [],              // {time_s, vehicle, text}, oldest first
  };

  const counts = { state: 0, features: 0, thumbnails: 0, thumbnailsInvalid: 0, fleet: 0 };
  const latencies = [];      // per state message: receive ms − stamp_s·1000
  const drawLatencies = [];  // per plot redraw: draw ms − newest drawn stamp_s·1000

  // The plotted columns, oldest first; x is Unix seconds.
  const series = { t: [], f: [], fd: [], sz: [], szd: [] };

  const dirty = { plots: false, features: false, events: false, header: true, fleet: true };
  let frameRequested = false;

  function pushBounded(array, value) {
    array.push(value);
    if (array.length > DEBUG_SAMPLES) array.splice(0, array.length - DEBUG_SAMPLES);
  }

  // Read-only view for the browser tests (web/tests/panel.mjs).
  window.aerotouchPanel = Object.freeze({
    get stateMessages() { return counts.state; },
    get featureMessages() { return counts.features; },
    get thumbnails() { return counts.thumbnails; },
    get lastState() { return view.lastState; },
    get vehicle() { return view.vehicle; },
    get vehicles() { return view.vehicles.slice(); },
    get access() { return view.access; },
    get fleet() { return view.fleet.map((row) => ({ ...row, link: { ...row.link } })); },
    get fleetMessages() { return counts.fleet; },
    get plotPoints() { return series.t.length; },
    get latencies() { return latencies.slice(); },
    get drawLatencies() { return drawLatencies.slice(); },
    get limits() { return { ...view.limits }; },
  });

  // ---- Formatting -------------------------------------------------------------------

  function setText(el, text) {
    if (el.textContent !== text) el.textContent = text;
  }

  function fixed(value, digits) {
    return typeof value === 'number' && Number.isFinite(value) ? value.toFixed(digits) : '—';
  }

  // Local clock time of a Unix time, to the second or the tenth.
  function clock(unixS, tenths = true) {
    const d = new Date(unixS * 1000);
    const pad = (n) => String(n).padStart(2, '0');
    const seconds = `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
    return tenths ? `${seconds}.${Math.floor(d.getMilliseconds() / 100)}` : seconds;
  }

  function yesNo(value) {
    if (value === true) return 'yes';
    if (value === false) return 'no';
    return '—';
  }

  // ---- Token ------------------------------------------------------------------------

  // The token arrives as `#token=...` (the fragment never reaches the server); keep it for
  // this tab only and take it out of the address bar.
  function takeTokenFromAddress() {
    const hash = new URLSearchParams(location.hash.slice(1));
    const token = hash.get('token');
    if (token) {
      sessionStorage.setItem(TOKEN_KEY, token);
      history.replaceState(null, '', location.pathname + location.search);
    }
  }

  function token() {
    return sessionStorage.getItem(TOKEN_KEY) || '';
  }

  // The headers of every `/api/` request.
  function authHeaders() {
    const bearer = token();
    return bearer ? { Authorization: `Bearer ${bearer}` } : {};
  }

  function apiGet(path) {
    return fetch(path, { headers: authHeaders() });
  }

  // A path under the selected vehicle.
  function vehiclePath(rest) {
    return `/api/vehicles/${encodeURIComponent(view.vehicle || '')}${rest}`;
  }

  function showToken() {
    const has = token() !== '';
    $('token-input').hidden = has;
    $('token-state').hidden = !has;
    $('token-forget').hidden = !has;
    setText($('token-state'), view.access === 'read' ? 'read-only token (observer)' : 'token set');
    // An observer's buttons would only be refused: they are off, E-STOP included.
    const readOnly = view.access === 'read';
    for (const el of document.querySelectorAll('.cmd')) el.disabled = readOnly;
    document.body.classList.toggle('read-only', readOnly);
  }

  function setupToken() {
    takeTokenFromAddress();
    $('token-input').addEventListener('change', (e) => {
      const value = e.target.value.trim();
      if (value) sessionStorage.setItem(TOKEN_KEY, value);
      e.target.value = '';
      showToken();
      boot();
    });
    $('token-forget').addEventListener('click', () => {
      sessionStorage.removeItem(TOKEN_KEY);
      view.access = null;
      showToken();
      if (socket.ws) socket.ws.close();
    });
    showToken();
  }

  // ---- Commands ---------------------------------------------------------------------

  function showStatus(text, kind) {
    const line = $('status-line');
    line.textContent = `${clock(Date.now() / 1000)}  ${text}`;
    line.dataset.kind = kind;
  }

  // POSTs one command and reports the outcome on the status line. Returns
  // `{status, answer}` (answer: the parsed JSON body or null), or null on a network error.
  async function command(label, path, body) {
    const headers = { 'Content-Type': 'application/json', ...authHeaders() };
    const bearer = token();
    showStatus(`${label}: sending…`, 'pending');
    let response;
    try {
      response = await fetch(path, { method: 'POST', headers, body: JSON.stringify(body) });
    } catch (err) {
      showStatus(`${label}: no answer from the ground station (${err.message})`, 'error');
      return null;
    }
    let answer = null;
    try {
      answer = await response.json();
    } catch {
      // Not JSON (a proxy's error page, an empty body): the status says enough.
    }
    const reason = answer && typeof answer.error === 'string' ? answer.error : response.statusText;
    if (response.ok) {
      showStatus(`${label}: ok`, 'ok');
    } else if (response.status === 401) {
      showStatus(bearer
        ? `${label}: 401 unauthorized: the token was refused (wrong token?). Paste the one the station printed.`
        : `${label}: 401 unauthorized: no token. Open the address the station printed (…/#token=…) or paste the token at the top.`,
      'error');
      if (bearer) {
        // A wrong token is no use; ask for another one.
        sessionStorage.removeItem(TOKEN_KEY);
        showToken();
      }
    } else if (response.status === 403 && view.access === 'read') {
      showStatus(`${label}: 403 refused: this is the read-only (observer) token; commands need the command token`, 'error');
    } else if (response.status === 503) {
      showStatus(`${label}: 503 the vehicle cannot be reached: ${reason}`, 'error');
    } else {
      showStatus(`${label}: refused (${response.status}): ${reason}`, 'error');
    }
    return { status: response.status, answer };
  }

  // ---- Plots ------------------------------------------------------------------------

  let plotForce = null;
  let plotSz = null;

  function makePlot(el, series0, series1, yLabel) {
    const axis = {
      stroke: COLOURS.axis,
      grid: { stroke: COLOURS.grid, width: 1 },
      ticks: { stroke: COLOURS.grid, width: 1 },
    };
    const options = {
      width: el.clientWidth || 560,
      height: 180,
      scales: {
        x: {
          time: true,
          range: (u, min, max) => (max == null ? [min, max] : [max - PLOT_WINDOW_S, max]),
        },
      },
      series: [
        { label: 'time', value: (u, v) => (v == null ? '--' : clock(v)) },
        { label: series0.label, stroke: series0.colour, width: 1 },
        { label: series1.label, stroke: series1.colour, width: 1, dash: [6, 4] },
      ],
      axes: [
        { ...axis, values: (u, splits) => splits.map((v) => clock(v, false)) },
        { ...axis, label: yLabel, size: 52 },
      ],
      legend: { live: true },
      cursor: { drag: { x: false, y: false } },
    };
    return new uPlot(options, [[], [], []], el);
  }

  function setupPlots() {
    plotForce = makePlot($('plot-force'),
      { label: 'f (N)', colour: COLOURS.force },
      { label: 'f_d (N)', colour: COLOURS.forceDesired }, 'N');
    plotSz = makePlot($('plot-sz'),
      { label: 's_z (m)', colour: COLOURS.sz },
      { label: 's_z,d (m)', colour: COLOURS.szDesired }, 'm');
    const resize = new ResizeObserver(() => {
      for (const [plot, el] of [[plotForce, $('plot-force')], [plotSz, $('plot-sz')]]) {
        if (el.clientWidth > 0 && el.clientWidth !== plot.width) {
          plot.setSize({ width: el.clientWidth, height: plot.height });
        }
      }
    });
    resize.observe($('plot-force'));
  }

  function replaceSeries(history) {
    series.t = (history.t || []).slice();
    series.f = (history.f || []).slice();
    series.fd = (history.f_d || []).slice();
    series.sz = (history.s_z || []).slice();
    series.szd = (history.s_z_d || []).slice();
    trimSeries();
    dirty.plots = true;
  }

  function appendSample(stampS, telemetry) {
    const n = series.t.length;
    // uPlot needs x ascending: a sample not newer than the last one is not plotted.
    if (n > 0 && stampS <= series.t[n - 1]) return;
    series.t.push(stampS);
    const control = telemetry.control;
    series.f.push(control.force_n);
    series.fd.push(control.f_d_n);
    series.sz.push(control.s_z);   // null: a gap
    series.szd.push(control.s_z_d);
    dirty.plots = true;
  }

  function trimSeries() {
    const n = series.t.length;
    if (n === 0) return;
    const from = series.t[n - 1] - PLOT_WINDOW_S;
    let first = 0;
    while (first < n && series.t[first] < from) first += 1;
    if (first > 0) {
      for (const key of Object.keys(series)) series[key].splice(0, first);
    }
  }

  function drawPlots() {
    trimSeries();
    plotForce.setData([series.t, series.f, series.fd]);
    plotSz.setData([series.t, series.sz, series.szd]);
    const n = series.t.length;
    if (n > 0) pushBounded(drawLatencies, Date.now() - series.t[n - 1] * 1000);
  }

  // ---- Camera thumbnail and features ------------------------------------------------

  // A binary frame: "AT1G", u16 width, height, full width, full height (LE), then the
  // grey pixels row by row. Returns null for anything else.
  function parseThumbnail(buffer) {
    if (buffer.byteLength < 12) return null;
    const bytes = new Uint8Array(buffer);
    if (String.fromCharCode(bytes[0], bytes[1], bytes[2], bytes[3]) !== 'AT1G') return null;
    const header = new DataView(buffer);
    const width = header.getUint16(4, true);
    const height = header.getUint16(6, true);
    const fullWidth = header.getUint16(8, true);
    const fullHeight = header.getUint16(10, true);
    if (width === 0 || height === 0 || fullWidth === 0 || fullHeight === 0) return null;
    if (buffer.byteLength !== 12 + width * height) return null;
    const grey = bytes.subarray(12);
    const image = new ImageData(width, height);
    for (let i = 0; i < grey.length; i += 1) {
      const o = i * 4;
      image.data[o] = grey[i];
      image.data[o + 1] = grey[i];
      image.data[o + 2] = grey[i];
      image.data[o + 3] = 255;
    }
    const canvas = document.createElement('canvas');
    canvas.width = width;
    canvas.height = height;
    canvas.getContext('2d').putImageData(image, 0, 0);
    return { canvas, width, height, fullWidth, fullHeight };
  }

  function drawQuad(ctx, points, scale, colour, dashed) {
    ctx.strokeStyle = colour;
    ctx.fillStyle = colour;
    ctx.lineWidth = 2;
    ctx.setLineDash(dashed ? [5, 4] : []);
    ctx.beginPath();
    points.forEach(([x, y], i) => {
      if (i === 0) ctx.moveTo(x * scale.k + scale.dx, y * scale.k + scale.dy);
      else ctx.lineTo(x * scale.k + scale.dx, y * scale.k + scale.dy);
    });
    ctx.closePath();
    ctx.stroke();
    ctx.setLineDash([]);
    for (const [x, y] of points) {
      ctx.beginPath();
      ctx.arc(x * scale.k + scale.dx, y * scale.k + scale.dy, 3, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function validQuad(points) {
    return Array.isArray(points) && points.length === 4 &&
      points.every((p) => Array.isArray(p) && p.length === 2 &&
        Number.isFinite(p[0]) && Number.isFinite(p[1]));
  }

  function drawFeatures() {
    const canvas = $('features');
    const ctx = canvas.getContext('2d');
    ctx.fillStyle = '#000';
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const thumb = view.thumbnail;
    const features = view.features;
    if (!thumb) {
      ctx.fillStyle = '#8a94a3';
      ctx.font = '13px sans-serif';
      ctx.fillText('no camera image yet', 12, 22);
    } else {
      // Fit the thumbnail, keeping its aspect; feature points are full-frame pixels.
      const k = Math.min(canvas.width / thumb.width, canvas.height / thumb.height);
      const dw = thumb.width * k;
      const dh = thumb.height * k;
      const dx = (canvas.width - dw) / 2;
      const dy = (canvas.height - dh) / 2;
      ctx.imageSmoothingEnabled = true;
      ctx.drawImage(thumb.canvas, dx, dy, dw, dh);
      const scale = { k: dw / thumb.fullWidth, dx, dy };
      if (features) {
        const current = validQuad(features.points_px) ? features.points_px : null;
        const desired = validQuad(features.desired_px) ? features.desired_px : null;
        if (current && desired) {
          // Each point's error: a thin line to where it should be.
          ctx.strokeStyle = 'rgba(255,255,255,0.45)';
          ctx.lineWidth = 1;
          for (let i = 0; i < 4; i += 1) {
            ctx.beginPath();
            ctx.moveTo(current[i][0] * scale.k + dx, current[i][1] * scale.k + dy);
            ctx.lineTo(desired[i][0] * scale.k + dx, desired[i][1] * scale.k + dy);
            ctx.stroke();
          }
        }
        if (desired) drawQuad(ctx, desired, scale, COLOURS.desired, true);
        if (current) drawQuad(ctx, current, scale, COLOURS.current, false);
      }
    }
    const lost = features && !validQuad(features.points_px);
    if (lost) {
      const text = `features lost: ${features.loss || 'no points'}`;
      ctx.fillStyle = 'rgba(0,0,0,0.6)';
      ctx.fillRect(0, canvas.height - 26, canvas.width, 26);
      ctx.fillStyle = '#ff6b70';
      ctx.font = 'bold 14px sans-serif';
      ctx.fillText(text, 8, canvas.height - 8);
      setText($('features-loss'), text);
    } else {
      setText($('features-loss'), '');
    }
    setText($('features-info'), thumb
      ? `${thumb.width}×${thumb.height} of ${thumb.fullWidth}×${thumb.fullHeight} · ${counts.thumbnails}`
      : '');
  }

  // ---- Status tables ----------------------------------------------------------------

  // Each table is a list of [label, cell id]; the cells are filled in updateStatus().
  const STATUS_ROWS = {
    'status-vehicle': [
      ['force f', 'st-force'], ['target f_d', 'st-fd'], ['s_z / s_z,d', 'st-sz'],
      ['tool pitch', 'st-pitch'], ['position (m)', 'st-position'], ['thrust', 'st-thrust'],
      ['in contact / detached', 'st-contact'], ['features fresh', 'st-features-fresh'],
      ['sensor fault', 'st-sensor-fault'],
    ],
    'status-link': [
      ['flight controller', 'st-age-fc'], ['ground', 'st-age-ground'],
      ['force stream', 'st-age-stream'], ['camera', 'st-age-camera'],
      ['fc armed / offboard', 'st-fc'], ['panel rate / delay', 'st-panel-rate'],
    ],
    'status-haptic': [
      ['engaged', 'hp-engaged'], ['f_d asked', 'hp-target'], ['handle', 'hp-handle'],
      ['reflected / felt', 'hp-felt'], ['energy W (min)', 'hp-energy'],
      ['dissipated', 'hp-dissipated'], ['samples (late)', 'hp-samples'],
    ],
    'status-latency': [
      ['f_d command', 'st-lat-fd'], ['frame → setpoint', 'st-lat-frame'],
      ['capture → setpoint', 'st-lat-capture'],
    ],
    'status-agent-counters': [
      ['frames', 'ct-frames'], ['frames lost', 'ct-frames_lost'],
      ['frames invalid', 'ct-frames_invalid'], ['inputs rej.', 'ct-inputs_rejected'],
      ['commands rej.', 'ct-commands_rejected'], ['messages rej.', 'ct-messages_rejected'],
    ],
    'status-ground-counters': [
      ['telemetry', 'gc-telemetry_received'], ['telemetry rej.', 'gc-telemetry_rejected'],
      ['cmds accepted', 'gc-commands_accepted'], ['cmds refused', 'gc-commands_refused'],
      ['unauthorized', 'gc-unauthorized'], ['clients', 'gc-clients'],
    ],
  };

  function setupStatus() {
    for (const [tableId, rows] of Object.entries(STATUS_ROWS)) {
      const table = $(tableId);
      for (const [label, cellId] of rows) {
        const tr = table.insertRow();
        tr.insertCell().textContent = label;
        const td = tr.insertCell();
        td.id = cellId;
        td.textContent = '—';
      }
    }
  }

  // A haptic device's loop on the station (`aerotouch-ground haptic`): shown once it
  // reports, for the vehicle it drives.
  function showHaptic(h) {
    if (!h) return;
    $('haptic-panel').hidden = false;
    const estop = h.estops > 0 ? ' · E-STOP' : '';
    setCell('hp-engaged', `${h.engaged ? 'yes' : 'no'}${estop}`, h.estops > 0 ? 'bad' : h.engaged ? '' : 'warn');
    setCell('hp-target', h.f_d_target_n === null ? '—' : `${fixed(h.f_d_target_n, 2)} N`);
    setCell('hp-handle', `${fixed(h.displacement_m * 1000, 1)} mm`);
    setCell('hp-felt', `${fixed(h.reflected_n, 2)} / ${fixed(h.rendered_n, 2)} N${h.reflecting_contact ? ' (contact)' : ''}`);
    setCell('hp-energy', `${fixed(h.observed_j * 1000, 1)} mJ (${fixed(h.min_observed_j * 1000, 1)})`);
    setCell('hp-dissipated', `${fixed(h.dissipated_j * 1000, 1)} mJ`);
    setCell('hp-samples', `${h.samples} (${h.late_samples})`);
  }

  function setCell(id, text, level) {
    const td = $(id);
    setText(td, text);
    const cls = level || '';
    if (td.className !== cls) td.className = cls;
  }

  function ageCell(id, ageS) {
    if (ageS === null || ageS === undefined) {
      setCell(id, 'never', 'warn');
      return;
    }
    const ms = ageS * 1000;
    setCell(id, `${ms.toFixed(0)} ms`, ms > 1000 ? 'bad' : ms > 250 ? 'warn' : '');
  }

  function latencyCell(id, pair) {
    if (!Array.isArray(pair)) {
      setCell(id, '—');
      return;
    }
    setCell(id, `${fixed(pair[0], 1)} / ${fixed(pair[1], 1)} ms`);
  }

  function percentile(values, p) {
    if (values.length === 0) return null;
    const sorted = values.slice().sort((a, b) => a - b);
    return sorted[Math.min(sorted.length - 1, Math.floor(p * sorted.length))];
  }

  const rate = { atMs: Date.now(), count: 0, hz: null };

  function updateStatus() {
    const now = Date.now();
    if (now - rate.atMs >= 1000) {
      rate.hz = ((counts.state - rate.count) * 1000) / (now - rate.atMs);
      rate.atMs = now;
      rate.count = counts.state;
    }
    const delay = percentile(latencies.slice(-200), 0.5);
    setCell('st-panel-rate', `${fixed(rate.hz, 0)} Hz / ${fixed(delay, 0)} ms`);

    const tel = view.lastState && view.lastState.telemetry;
    if (tel) {
      // The loop's record (docs/protocol.md, `control`), then the agent's own fields.
      const c = tel.control;
      setCell('st-force', `${fixed(c.force_n, 2)} N`);
      setCell('st-fd', `${fixed(c.f_d_n, 2)} N`);
      setCell('st-sz', `${fixed(c.s_z, 3)} / ${fixed(c.s_z_d, 3)} m`);
      setCell('st-pitch', `${fixed(c.tool_pitch_rad, 3)} rad`);
      setCell('st-position', Array.isArray(tel.position_m)
        ? tel.position_m.map((v) => fixed(v, 2)).join(', ') : '—');
      setCell('st-thrust', fixed(c.thrust, 3));
      setCell('st-contact', `${yesNo(c.in_contact)} / ${yesNo(c.detached)}`,
        c.detached ? 'warn' : '');
      setCell('st-features-fresh', yesNo(c.features_fresh), c.features_fresh ? '' : 'warn');
      setCell('st-sensor-fault', yesNo(c.sensor_fault), c.sensor_fault ? 'bad' : '');
      const link = tel.link || {};
      ageCell('st-age-fc', link.flight_controller_age_s);
      ageCell('st-age-ground', link.ground_age_s);
      ageCell('st-age-stream', link.force_stream_age_s);
      ageCell('st-age-camera', link.camera_age_s);
      setCell('st-fc', `${yesNo(link.fc_armed)} / ${yesNo(link.fc_offboard)}`);
      const lat = tel.latency || {};
      latencyCell('st-lat-fd', lat.f_d_ms);
      latencyCell('st-lat-frame', lat.frame_to_setpoint_ms);
      latencyCell('st-lat-capture', lat.capture_to_setpoint_ms);
      const counters = tel.counters || {};
      for (const [, id] of STATUS_ROWS['status-agent-counters']) {
        const value = counters[id.slice(3)];
        setCell(id, value === undefined ? '—' : String(value), value > 0 && id !== 'ct-frames' ? 'warn' : '');
      }
    }
    const ground = view.ground;
    if (ground) {
      for (const [, id] of STATUS_ROWS['status-ground-counters']) {
        const value = ground[id.slice(3)];
        setCell(id, value === undefined ? '—' : String(value));
      }
    }
  }

  // The header: connection, mode, safing, f_d source, telemetry age.
  function updateHeader() {
    setText($('vehicle'), view.vehicle || '—');
    const select = $('vehicle-select');
    if (select.value !== (view.vehicle || '')) select.value = view.vehicle || '';
    const agent = $('agent-status');
    const agentState = view.agentConnected === null ? 'unknown'
      : view.agentConnected ? 'connected' : 'disconnected';
    agent.dataset.state = agentState;
    setText(agent, agentState);

    const tel = view.lastState && view.lastState.telemetry;
    const ageMs = view.lastStateAtMs === null ? null : Date.now() - view.lastStateAtMs;
    const stale = ageMs === null || ageMs > TELEMETRY_STALE_MS;
    const mode = $('mode');
    setText(mode, tel ? tel.control.mode : '—');
    mode.classList.toggle('stale', stale);
    const safing = $('safing');
    setText(safing, tel && tel.safing ? tel.safing : 'none');
    safing.classList.toggle('active', Boolean(tel && tel.safing));
    setText($('fd-source'), tel ? tel.f_d_source : '—');
    setText($('ground-source'), view.ground ? view.ground.f_d_source : '—');
    // The command lease: this station, another ground (then it may take over), or free.
    const holder = tel && tel.lease ? tel.lease.holder : null;
    const identity = view.identity || (view.ground && view.ground.identity);
    const mine = Boolean(holder && holder === identity);
    setText($('lease-holder'), !tel ? '—' : !holder ? 'free' : mine ? 'this station' : holder);
    $('btn-take-over').hidden = !holder || mine;
    // Said only when something is wrong: no telemetry, or none for a while.
    const age = $('telemetry-age');
    setText(age, ageMs === null ? 'no telemetry yet'
      : stale ? `no telemetry for ${(ageMs / 1000).toFixed(1)} s` : '');
    age.classList.toggle('stale', stale);
  }

  // ---- Events -----------------------------------------------------------------------

  // Merges events from the vehicle's snapshot (…/state) and the WebSocket: the same event may come from both.
  function addEvents(list) {
    const key = (e) => `${e.time_s}|${e.vehicle || ''}|${e.text}`;
    const byKey = new Map(view.events.map((e) => [key(e), e]));
    for (const e of list) {
      if (typeof e.time_s === 'number' && typeof e.text === 'string') {
        const event = { time_s: e.time_s, vehicle: typeof e.vehicle === 'string' ? e.vehicle : null, text: e.text };
        byKey.set(key(event), event);
      }
    }
    view.events = [...byKey.values()].sort((a, b) => a.time_s - b.time_s).slice(-EVENTS_KEPT);
    dirty.events = true;
  }

  function drawEvents() {
    const list = $('events');
    const items = view.events.slice(-EVENTS_SHOWN).reverse(); // newest first
    list.replaceChildren(...items.map((e) => {
      const li = document.createElement('li');
      const time = document.createElement('time');
      time.textContent = clock(e.time_s);
      // With several vehicles, each event says whose it is.
      const text = e.vehicle && view.vehicles.length > 1 ? `${e.vehicle}: ${e.text}` : e.text;
      li.append(time, text);
      li.title = text;
      if (e.vehicle && e.vehicle !== view.vehicle) li.classList.add('other');
      return li;
    }));
  }

  // ---- Controls: mode, profile, live f_d --------------------------------------------

  function setupModeButtons() {
    for (const name of ['align', 'approach', 'retreat', 'hold']) {
      $(`btn-${name}`).addEventListener('click', () => {
        command(`${view.vehicle}: mode ${name}`, vehiclePath('/mode'), { command: name });
      });
    }
    for (const name of ['align', 'approach', 'hold']) {
      $(`fleet-${name}`).addEventListener('click', () => {
        command(`all vehicles: mode ${name}`, '/api/fleet/mode', { command: name });
      });
    }
    $('estop').addEventListener('click', () => command(`${view.vehicle}: E-STOP`, vehiclePath('/estop'), {}));
    $('fleet-estop').addEventListener('click', () => command('E-STOP all vehicles', '/api/fleet/estop', {}));
    $('btn-take-over').addEventListener('click', () => command(`${view.vehicle}: take over`, vehiclePath('/lease/take-over'), {}));
  }

  function showProfileParams() {
    const kind = $('profile-kind').value;
    for (const fieldset of $('profile-params').children) {
      fieldset.hidden = fieldset.dataset.kind !== kind;
    }
  }

  async function setupProfileForm() {
    try {
      const response = await apiGet('/api/profiles');
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      profiles = await response.json();
    } catch (e) {
      showStatus(`profiles: ${e.message}`, 'error');
      return false;
    }
    const select = $('profile-kind');
    select.replaceChildren(...Object.keys(profiles).map((kind) => {
      const option = document.createElement('option');
      option.value = kind;
      option.textContent = kind;
      return option;
    }));
    const box = $('profile-params');
    for (const [kind, defaults] of Object.entries(profiles)) {
      const group = document.createElement('span');
      group.className = 'row';
      group.dataset.kind = kind;
      for (const [name, value] of Object.entries(defaults)) {
        const label = document.createElement('label');
        const id = `profile-${kind}-${name}`;
        label.htmlFor = id;
        label.textContent = name;
        const input = document.createElement('input');
        input.type = 'number';
        input.id = id;
        input.name = name;
        input.step = 'any';
        input.value = String(value);
        group.append(label, input);
      }
      box.append(group);
    }
    $('profile-kind').addEventListener('change', showProfileParams);
    showProfileParams();

    // The form's profile as a command body, or null (said on the status line).
    function profileBody() {
      const kind = $('profile-kind').value;
      const body = { profile: kind };
      for (const name of Object.keys(profiles[kind] || {})) {
        const text = $(`profile-${kind}-${name}`).value.trim();
        if (text === '') continue; // left empty: the server's default
        const value = Number(text);
        if (!Number.isFinite(value)) {
          showStatus(`profile: ${name} is not a number`, 'error');
          return null;
        }
        body[name] = value;
      }
      return body;
    }
    $('profile-form').addEventListener('submit', (e) => {
      e.preventDefault();
      const body = profileBody();
      if (body) command(`${view.vehicle}: profile ${body.profile}`, vehiclePath('/profile/start'), body);
    });
    $('fleet-profile-start').addEventListener('click', () => {
      const body = profileBody();
      if (body) command(`all vehicles: profile ${body.profile}`, '/api/fleet/profile/start', body);
    });
    $('profile-stop').addEventListener('click', () => command(`${view.vehicle}: profile stop`, vehiclePath('/profile/stop'), {}));
    return true;
  }

  // The live target: sent as the slider moves, at most every FORCE_SEND_PERIOD_MS, and the
  // value it comes to rest at always.
  function setupForceSlider() {
    const slider = $('fd-slider');
    const readout = $('fd-value');
    let lastSentMs = 0;
    let pending = null;      // { vehicle, value }: the vehicle shown when the slider moved
    let timer = null;

    function send() {
      timer = null;
      if (pending === null) return;
      const { vehicle, value, holdS } = pending;
      pending = null;
      lastSentMs = Date.now();
      const body = holdS === undefined ? { f_d_n: value } : { f_d_n: value, hold_s: holdS };
      command(`${vehicle}: f_d ${value.toFixed(2)} N`,
        `/api/vehicles/${encodeURIComponent(vehicle)}/force`, body);
    }

    // Another vehicle shown: a target not yet sent is dropped (it was meant for the other),
    // and the slider starts from 0 rather than carrying the other's value over.
    forgetForceTarget = () => {
      pending = null;
      if (timer !== null) clearTimeout(timer);
      timer = null;
      slider.value = '0';
      readout.value = '0';
    };

    // `holdS`: the ground holds it only that long past the last (the gamepad's, which
    // keeps sending); none: until the next (the slider's).
    function target(value, holdS) {
      slider.value = String(value);
      readout.value = value.toFixed(2);
      pending = { vehicle: view.vehicle, value, holdS };
      const wait = FORCE_SEND_PERIOD_MS - (Date.now() - lastSentMs);
      if (wait <= 0 && timer === null) send();
      else if (timer === null) timer = setTimeout(send, Math.max(wait, 0));
    }

    forceTarget = target;

    slider.addEventListener('input', () => {
      target(Number(slider.value));
    });
    readout.addEventListener('change', () => {
      const value = Number(readout.value);
      if (!Number.isFinite(value) || value < 0 || value > view.limits.max_force_n) {
        showStatus(`f_d: ${readout.value} is not within 0..${view.limits.max_force_n} N`, 'error');
        return;
      }
      target(value);
    });
  }

  let forgetForceTarget = () => {};
  let forceTarget = () => {};

  // ---- Gamepad ------------------------------------------------------------------------

  // A pad through the browser's Gamepad API, in its standard layout
  // (https://w3c.github.io/gamepad/#remapping): RB held is the dead-man switch, RT (0…1)
  // sets f_d through the same path as the slider, B is E-STOP. The trigger's numbers are
  // the ground's (`limits.gamepad`, the handle's mapping as a trigger's): f_d = min +
  // (max − min)·clamp((RT − dead band)/(1 − dead band), 0, 1). Letting go of RB, the pad
  // gone, the box unticked or another vehicle shown while driving: a retreat for the
  // vehicle it drove (the stream would otherwise hold its last target).
  const PAD_POLL_MS = 20;
  // The ground holds each of the pad's targets this long (four of the slider path's sends):
  // if they stop (the tab closed, or hidden and its timers slowed to a second), the stream
  // stops and the agent ramps down.
  const PAD_HOLD_S = 0.5;
  const PAD_ENGAGE = 5;  // RB
  const PAD_TRIGGER = 7; // RT
  const PAD_ESTOP = 1;   // B

  function padFd(trigger) {
    const g = view.limits.gamepad;
    if (!g) return null;
    const t = Number.isFinite(trigger) ? trigger : 0;
    const share = Math.min(Math.max((t - g.dead_band) / (1 - g.dead_band), 0), 1);
    return g.min_f_d_n + (g.max_f_d_n - g.min_f_d_n) * share;
  }

  function setupGamepad() {
    const box = $('pad-drive');
    const status = $('pad-status');
    let driving = null;  // the vehicle the pad drives, while RB is held
    let estopWas = false;
    // After a release or an E-STOP, RB must be let go before the pad drives again (so
    // showing another vehicle with RB held does not start driving that one).
    let latched = false;
    const pressed = (p, i) => Boolean(p.buttons[i] && p.buttons[i].pressed);

    function firstPad() {
      if (typeof navigator.getGamepads !== 'function') return null;
      return Array.from(navigator.getGamepads() || []).find((p) => p && p.connected) || null;
    }

    function release(why) {
      if (driving === null) return;
      const vehicle = driving;
      driving = null;
      latched = true;
      // A target still waiting to be sent would follow the retreat: it goes.
      forgetForceTarget();
      command(`${vehicle}: gamepad ${why}: retreat`,
        `/api/vehicles/${encodeURIComponent(vehicle)}/mode`, { command: 'retreat' });
    }
    releasePad = release;

    setInterval(() => {
      const pad = firstPad();
      if (pad === null) {
        setText(status, 'no gamepad (plug one in and press a button)');
        release('gone');
        return;
      }
      if (pad.mapping !== 'standard') {
        // The indices below mean RB, RT and B only in the standard layout.
        setText(status, `${pad.id.slice(0, 40)}: not in the standard layout (this browser does not know the pad)`);
        release('not in the standard layout');
        return;
      }
      const trigger = pad.buttons[PAD_TRIGGER] ? Number(pad.buttons[PAD_TRIGGER].value) : NaN;
      const engage = pressed(pad, PAD_ENGAGE);
      const estop = pressed(pad, PAD_ESTOP);
      const fd = padFd(trigger);
      setText(status, `${pad.id.slice(0, 40)}: RB ${engage ? 'held' : 'up'}, RT ${fixed(trigger, 2)}` +
        (driving !== null ? `, f_d ${fixed(fd, 2)} N to ${driving}` : ''));
      if (!box.checked || view.access === 'read') {
        release('off');
        estopWas = estop;
        return;
      }
      if (!engage) latched = false;
      if (estop && !estopWas) {
        driving = null;
        latched = true;
        box.checked = false;
        forgetForceTarget();
        command(`${view.vehicle}: E-STOP (gamepad)`, vehiclePath('/estop'), {});
      } else if (engage && !estop && !latched && fd !== null) {
        driving = driving === null ? view.vehicle : driving;
        if (driving === view.vehicle) forceTarget(fd, PAD_HOLD_S);
      } else {
        release('RB let go');
      }
      estopWas = estop;
    }, PAD_POLL_MS);
  }

  let releasePad = () => {};

  function applyLimits(limits) {
    if (!limits || !Number.isFinite(limits.max_force_n)) return;
    view.limits = limits;
    for (const el of [$('fd-slider'), $('fd-value')]) el.max = String(limits.max_force_n);
    setText($('fd-max'), String(limits.max_force_n));
    if (limits.gamepad) {
      setText($('pad-min'), fixed(limits.gamepad.min_f_d_n, 1));
      setText($('pad-max'), fixed(limits.gamepad.max_f_d_n, 1));
    }
  }

  // ---- Parameters -------------------------------------------------------------------

  // Parameters are numbers (docs/protocol.md, `param_reply`): name → the value the agent
  // last reported, and name → its spec (unit, range, live, ceiling), as the agent declares
  // them. The live ones can be set (the agent checks again, and refuses all outside
  // hover); the others are shown read-only.
  let params = {};
  let specs = {};

  const settable = (name) => Boolean(specs[name] && specs[name].live);

  // A spec's range in words: `> 0 m`, `in (0, 2] s`, `> 0 N; safety limit: at most 8 over the link`.
  function describeSpec(spec) {
    if (!spec) return '';
    const lo = spec.min === null ? null : `${spec.min_exclusive ? '(' : '['}${spec.min}`;
    const hi = spec.max === null ? null : `${spec.max}${spec.max_exclusive ? ')' : ']'}`;
    let range = 'any finite value';
    if (lo !== null && hi !== null) range = `in ${lo}, ${hi}`;
    else if (lo !== null) range = `${spec.min_exclusive ? '>' : '≥'} ${spec.min}`;
    else if (hi !== null) range = `${spec.max_exclusive ? '<' : '≤'} ${spec.max}`;
    const ceiling = spec.ceiling === null ? '' : `; safety limit: at most ${spec.ceiling} over the link`;
    return `${range}${spec.unit ? ` ${spec.unit}` : ''}${ceiling}`;
  }

  // The input's text as a number, or undefined if it is not one.
  function parseParam(text) {
    const trimmed = text.trim();
    const value = trimmed === '' ? NaN : Number(trimmed);
    return Number.isFinite(value) ? value : undefined;
  }

  function filterParams() {
    const needle = $('params-filter').value.trim().toLowerCase();
    for (const row of $('params-table').tBodies[0].rows) {
      row.hidden = needle !== '' && !row.dataset.name.toLowerCase().includes(needle);
    }
  }

  function showParams() {
    const body = $('params-table').tBodies[0];
    // The ones an operator can set first, each group by name.
    const names = Object.keys(params).sort((a, b) =>
      (settable(b) - settable(a)) || (a < b ? -1 : a > b ? 1 : 0));
    body.replaceChildren(...names.map((name) => {
      const tr = document.createElement('tr');
      tr.dataset.name = name;
      const nameCell = tr.insertCell();
      nameCell.className = 'name';
      // Let long dotted names wrap after a dot rather than anywhere.
      name.split('.').forEach((part, i, parts) => {
        nameCell.append(i < parts.length - 1 ? `${part}.` : part);
        if (i < parts.length - 1) nameCell.append(document.createElement('wbr'));
      });
      const spec = specs[name];
      const valueCell = tr.insertCell();
      if (settable(name)) {
        const input = document.createElement('input');
        input.value = String(params[name]);
        input.spellcheck = false;
        input.title = describeSpec(spec);
        input.addEventListener('input', () => {
          tr.classList.toggle('changed', parseParam(input.value) !== params[name]);
        });
        valueCell.append(input);
      } else {
        valueCell.textContent = String(params[name]);
        valueCell.className = 'fixed';
        valueCell.title = `fixed at start-up: the agent does not take it over the link (${describeSpec(spec)})`;
      }
      const unitCell = tr.insertCell();
      unitCell.className = 'unit';
      unitCell.textContent = spec ? spec.unit : '';
      if (spec && spec.ceiling !== null) {
        tr.classList.add('safety');
        unitCell.title = describeSpec(spec);
      }
      tr.insertCell().className = 'why';
      return tr;
    }));
    filterParams();
    const live = Object.keys(params).filter(settable).length;
    const safety = Object.keys(params).filter((name) => specs[name] && specs[name].ceiling !== null).length;
    setText($('params-info'), `${Object.keys(params).length} parameters, ${live} settable, ${safety} safety limits`);
  }

  async function loadParams() {
    if (!view.vehicle) return;
    setText($('params-info'), 'loading…');
    const vehicle = view.vehicle;
    try {
      const response = await apiGet(vehiclePath('/params'));
      if (vehicle !== view.vehicle) return; // another vehicle was selected meanwhile
      if (!response.ok) {
        setText($('params-info'), response.status === 504
          ? 'the agent did not answer (504)' : `error ${response.status}`);
        return;
      }
      const answer = await response.json();
      params = answer.values || {};
      specs = answer.specs || {};
      showParams();
    } catch (err) {
      setText($('params-info'), `no answer: ${err.message}`);
    }
  }

  async function applyParams() {
    const values = {};
    let bad = 0;
    for (const row of $('params-table').tBodies[0].rows) {
      const name = row.dataset.name;
      const input = row.querySelector('input');
      if (!input) continue; // read-only
      const why = row.querySelector('.why');
      const value = parseParam(input.value);
      row.classList.remove('refused');
      why.textContent = '';
      if (value === undefined) {
        bad += 1;
        row.classList.add('refused');
        why.textContent = 'not a number';
      } else if (value !== params[name]) {
        values[name] = value;
      }
    }
    if (bad > 0) {
      showStatus(`params: ${bad} value(s) cannot be read; nothing sent`, 'error');
      return;
    }
    if (Object.keys(values).length === 0) {
      showStatus('params: nothing changed', 'ok');
      return;
    }
    const result = await command(`${view.vehicle}: params (${Object.keys(values).length})`, vehiclePath('/params'), { values });
    if (!result) return;
    if (result.status === 200) {
      await loadParams();
      showStatus(`params: applied ${Object.keys(values).join(', ')}`, 'ok');
    } else if (result.answer && result.answer.rejected) {
      const rejected = result.answer.rejected;
      for (const row of $('params-table').tBodies[0].rows) {
        if (row.dataset.name in rejected) {
          row.classList.add('refused');
          row.querySelector('.why').textContent = String(rejected[row.dataset.name]);
        }
      }
      const reasons = Object.entries(rejected).map(([name, why]) => `${name}: ${why}`);
      showStatus(`params: nothing applied; refused ${reasons.join('; ')}`, 'error');
    }
  }

  function setupParams() {
    $('params-filter').addEventListener('input', filterParams);
    $('params-reload').addEventListener('click', loadParams);
    $('params-apply').addEventListener('click', applyParams);
  }

  // ---- The server's snapshot and the WebSocket --------------------------------------

  async function loadSnapshot() {
    if (!view.vehicle) return;
    try {
      const response = await apiGet(vehiclePath('/state'));
      if (!response.ok) return;
      const snapshot = await response.json();
      if (snapshot.vehicle !== view.vehicle) return; // another vehicle was selected meanwhile
      view.agentConnected = snapshot.agent_connected;
      if (snapshot.ground) view.ground = snapshot.ground;
      applyLimits(snapshot.limits);
      if (snapshot.features && !view.features) {
        view.features = snapshot.features;
        dirty.features = true;
      }
      if (snapshot.telemetry && !view.lastState) {
        view.lastState = {
          type: 'state', stamp_s: snapshot.telemetry_stamp_s, agent_connected: snapshot.agent_connected,
          telemetry: snapshot.telemetry, ground: snapshot.ground,
        };
      }
      addEvents(snapshot.events || []);
      dirty.header = true;
      requestFrame();
    } catch {
      // The WebSocket's state shows the station is unreachable; nothing more to say here.
    }
  }

  function onMessage(msg) {
    switch (msg.type) {
      case 'hello':
        if (msg.vehicle !== view.vehicle) return;
        if (msg.identity) view.identity = msg.identity;
        if (msg.access) view.access = msg.access;
        if (Array.isArray(msg.vehicles)) setVehicles(msg.vehicles);
        if (msg.fleet) onFleet(msg.fleet);
        showToken();
        applyLimits(msg.limits);
        replaceSeries(msg.history || {});
        // Events are not in the hello: take the ones this panel missed from the snapshot.
        loadSnapshot();
        break;
      case 'state':
        if (msg.vehicle !== view.vehicle) return;
        counts.state += 1;
        pushBounded(latencies, Date.now() - msg.stamp_s * 1000);
        view.lastState = msg;
        view.lastStateAtMs = Date.now();
        view.agentConnected = msg.agent_connected;
        if (msg.ground) view.ground = msg.ground;
        if (msg.telemetry) appendSample(msg.stamp_s, msg.telemetry);
        dirty.header = true;
        break;
      case 'haptic':
        if (msg.vehicle !== view.vehicle) return;
        showHaptic(msg.haptic);
        break;
      case 'features':
        if (msg.vehicle !== view.vehicle) return;
        counts.features += 1;
        view.features = msg.features;
        dirty.features = true;
        break;
      case 'event':
        addEvents([msg]);
        break;
      case 'fleet':
        onFleet(msg);
        break;
      default:
        // A newer server may say more; this panel ignores what it does not know.
        break;
    }
    requestFrame();
  }

  const socket = { ws: null, retryMs: RECONNECT_MIN_MS };

  function showSocket(state, text) {
    const el = $('ws-status');
    el.dataset.state = state;
    setText(el, text);
  }

  function connect() {
    if (socket.ws || !view.vehicle) return;
    const scheme = location.protocol === 'https:' ? 'wss:' : 'ws:';
    // A browser's WebSocket cannot carry an Authorization header: the token goes as a
    // subprotocol beside the panel's own (the server answers with `aerotouch`).
    const ws = new WebSocket(`${scheme}//${location.host}${vehiclePath('/ws')}`,
      ['aerotouch', `aerotouch.token.${token()}`]);
    ws.binaryType = 'arraybuffer';
    socket.ws = ws;
    showSocket('connecting', 'connecting');
    ws.addEventListener('open', () => {
      socket.retryMs = RECONNECT_MIN_MS;
      showSocket('connected', 'connected');
    });
    ws.addEventListener('message', (e) => {
      if (ws !== socket.ws) return; // a vehicle's socket being closed for another's
      if (typeof e.data === 'string') {
        let msg;
        try {
          msg = JSON.parse(e.data);
        } catch {
          return; // not JSON: not from this protocol
        }
        onMessage(msg);
      } else {
        const thumb = parseThumbnail(e.data);
        if (thumb) {
          counts.thumbnails += 1;
          view.thumbnail = thumb;
          dirty.features = true;
          requestFrame();
        } else {
          counts.thumbnailsInvalid += 1;
        }
      }
    });
    ws.addEventListener('close', () => {
      if (ws !== socket.ws) return; // replaced on purpose (another vehicle selected)
      socket.ws = null;
      const wait = socket.retryMs;
      socket.retryMs = Math.min(socket.retryMs * 2, RECONNECT_MAX_MS);
      showSocket('disconnected', `disconnected, retry in ${(wait / 1000).toFixed(1)} s`);
      view.agentConnected = null;
      dirty.header = true;
      requestFrame();
      // Without a token there is nothing to reconnect with; `boot` starts again once
      // there is one.
      setTimeout(() => (token() ? boot() : showStatus('the panel needs a token: paste it at the top', 'error')), wait);
    });
    // An error is always followed by `close`, which reconnects.
  }

  // ---- Vehicles: the selector and the fleet overview --------------------------------

  function setVehicles(names) {
    if (names.join('\n') === view.vehicles.join('\n')) return;
    view.vehicles = names.slice();
    const select = $('vehicle-select');
    select.replaceChildren(...names.map((name) => {
      const option = document.createElement('option');
      option.value = name;
      option.textContent = name;
      return option;
    }));
    select.value = view.vehicle || '';
    select.hidden = names.length <= 1;
    $('fleet-panel').hidden = names.length <= 1;
    dirty.fleet = true;
  }

  function onFleet(msg) {
    if (!Array.isArray(msg.vehicles)) return;
    counts.fleet += 1;
    view.fleet = msg.vehicles;
    if (msg.identity) view.identity = msg.identity;
    setVehicles(msg.vehicles.map((row) => row.vehicle));
    dirty.fleet = true;
  }

  // Shows `name`: its telemetry, plots, features and parameters from now on.
  function selectVehicle(name) {
    if (!view.vehicles.includes(name) || name === view.vehicle) return;
    releasePad('switched away');
    forgetForceTarget();
    view.vehicle = name;
    sessionStorage.setItem(VEHICLE_KEY, name);
    view.lastState = null;
    view.lastStateAtMs = null;
    view.agentConnected = null;
    view.features = null;
    view.thumbnail = null;
    view.ground = null;
    $('haptic-panel').hidden = true;
    replaceSeries({});
    params = {};
    specs = {};
    showParams();
    const old = socket.ws;
    socket.ws = null;
    socket.retryMs = RECONNECT_MIN_MS;
    if (old) old.close();
    Object.assign(dirty, { header: true, features: true, events: true, fleet: true });
    connect();
    loadParams();
    requestFrame();
  }

  // One row per vehicle, kept and updated in place (a row rebuilt under the mouse would
  // lose its click); a click anywhere on a row shows that vehicle.
  function drawFleet() {
    const body = $('fleet-table').tBodies[0];
    const identity = view.identity;
    const rows = new Map([...body.rows].map((tr) => [tr.dataset.vehicle, tr]));
    view.fleet.forEach((row, i) => {
      let tr = rows.get(row.vehicle);
      if (!tr) {
        tr = document.createElement('tr');
        tr.dataset.vehicle = row.vehicle;
        tr.title = `show ${row.vehicle}`;
        for (let c = 0; c < 7; c += 1) tr.insertCell();
        tr.cells[0].className = 'name';
        tr.cells[0].textContent = row.vehicle;
      }
      rows.delete(row.vehicle);
      if (body.rows[i] !== tr) body.insertBefore(tr, body.rows[i] || null);
      tr.dataset.mode = row.mode || '';
      tr.dataset.health = row.link.health;
      tr.classList.toggle('selected', row.vehicle === view.vehicle);
      const set = (c, text, cls) => {
        const td = tr.cells[c];
        setText(td, text);
        if (td.className !== (cls || '')) td.className = cls || '';
      };
      set(1, row.mode || '—', 'fleet-mode');
      set(2, row.safing || '', row.safing ? 'bad' : '');
      set(3, `${fixed(row.force_n, 2)} / ${fixed(row.f_d_n, 2)} N`);
      const link = row.link || {};
      const ageMs = typeof link.telemetry_age_s === 'number' ? link.telemetry_age_s * 1000 : null;
      set(4, `${link.health}${ageMs === null ? '' : ` · ${ageMs.toFixed(0)} ms`} · ${fixed(link.telemetry_hz, 0)} Hz`,
        link.health === 'ok' ? 'health' : `health ${link.health === 'late' ? 'warn' : 'bad'}`);
      set(5, Array.isArray(link.f_d_ms) ? `${fixed(link.f_d_ms[0], 1)} / ${fixed(link.f_d_ms[1], 1)} ms` : '—');
      const holder = row.lease_holder;
      set(6, !holder ? 'free' : holder === identity ? 'this station' : holder);
    });
    for (const gone of rows.values()) gone.remove();
  }

  function setupFleet() {
    $('vehicle-select').addEventListener('change', (e) => selectVehicle(e.target.value));
    $('fleet-table').tBodies[0].addEventListener('click', (e) => {
      const tr = e.target.closest('tr[data-vehicle]');
      if (tr) selectVehicle(tr.dataset.vehicle);
    });
  }

  // Learns the vehicles and what the token allows, picks one and connects. Without a
  // token, or with a wrong one, says so and waits for one.
  async function boot() {
    if (socket.ws) return;
    if (!token()) {
      showSocket('disconnected', 'no token');
      showStatus('the panel needs a token: open the address the station printed (…/#token=…) or paste it at the top', 'error');
      return;
    }
    let answer;
    try {
      const response = await apiGet('/api/vehicles');
      if (response.status === 401) {
        sessionStorage.removeItem(TOKEN_KEY);
        view.access = null;
        showToken();
        showSocket('disconnected', 'token refused');
        showStatus('401: the token was refused (wrong token?). Paste the one the station printed.', 'error');
        return;
      }
      if (!response.ok) throw new Error(`HTTP ${response.status}`);
      answer = await response.json();
    } catch (err) {
      showSocket('disconnected', `no answer, retry in ${(BOOT_RETRY_MS / 1000).toFixed(0)} s`);
      setTimeout(boot, BOOT_RETRY_MS);
      return;
    }
    view.access = answer.access || null;
    showToken();
    onFleet(answer);
    const stored = sessionStorage.getItem(VEHICLE_KEY);
    const first = view.vehicles.includes(stored) ? stored : view.vehicles[0];
    if (!first) return;
    if (view.vehicle !== first) {
      view.vehicle = null;
      selectVehicle(first);
    } else {
      connect();
      loadParams();
    }
    if (!profileForm) {
      profileForm = true;
      // Built once; a failed fetch leaves it to the next boot.
      setupProfileForm().then((ok) => { if (!ok) profileForm = false; });
    }
  }

  let profileForm = false;

  // ---- The frame loop ---------------------------------------------------------------

  let lastStatusMs = 0;

  function requestFrame() {
    if (!frameRequested) {
      frameRequested = true;
      requestAnimationFrame(frame);
    }
  }

  function frame() {
    frameRequested = false;
    if (dirty.plots) {
      dirty.plots = false;
      drawPlots();
    }
    if (dirty.features) {
      dirty.features = false;
      drawFeatures();
    }
    if (dirty.events) {
      dirty.events = false;
      drawEvents();
    }
    if (dirty.fleet) {
      dirty.fleet = false;
      drawFleet();
    }
    const now = Date.now();
    if (dirty.header || now - lastStatusMs >= STATUS_PERIOD_MS) {
      dirty.header = false;
      updateHeader();
    }
    if (now - lastStatusMs >= STATUS_PERIOD_MS) {
      lastStatusMs = now;
      updateStatus();
    }
  }

  function start() {
    setupToken();
    setupStatus();
    setupPlots();
    setupModeButtons();
    setupForceSlider();
    setupGamepad();
    setupParams();
    setupFleet();
    drawFeatures();
    boot();
    // Ages and staleness change without messages: refresh the header and status anyway.
    setInterval(requestFrame, STATUS_PERIOD_MS);
    // Without telemetry the WebSocket says nothing about the agent, and a browser that
    // falls behind misses messages: ask for the snapshot now and then.
    let lastSnapshotMs = Date.now();
    setInterval(() => {
      if (socket.ws === null || socket.ws.readyState !== WebSocket.OPEN) return;
      const silent = view.lastStateAtMs === null || Date.now() - view.lastStateAtMs > SNAPSHOT_POLL_MS;
      if (silent || Date.now() - lastSnapshotMs >= SNAPSHOT_REFRESH_MS) {
        lastSnapshotMs = Date.now();
        loadSnapshot();
      }
    }, SNAPSHOT_POLL_MS);
  }

  start();
})();
