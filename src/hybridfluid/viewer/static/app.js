// hybridfluid live viewer: connects to the server's WebSocket (/ws on this page's origin),
// draws the latest particle frame, and drives the simulation from a panel built from the
// server's parameter specs. Plain ES modules, no build step; three.js and lil-gui are vendored.

import { Connection } from './connection.js';
import { cssGradient } from './colormap.js';
import { FluidView } from './render.js';
import { setCameraView } from './camera.js';
import { Panel, formatNumber } from './panel.js';
import { PointerForcing } from './pointer.js';
import { COLOUR_UNITS, decodeFrameInto, readHeader } from './protocol.js';

const $ = (id) => document.getElementById(id);

const state = {
  connected: false,
  connState: 'connecting',
  n: 0,
  frames: 0,
  lastSeq: null,
  time: 0,
  params: null,
  scene: null,
  scenes: [],
  running: false,
  status: null,
  colourBy: 'speed',
  frameColour: null, // {mode, lo, hi} of the latest frame
  blowup: null,
  recording: null, // {active, path, lines}: the session file being written, or the last one
  lastError: null,
  latencyMs: null,
  fit: null, // the latest fit event: {phase, ...}
  slowSince: null, // performance.now() since when the real-time factor has been below SLOW_RTF
  offerDismissed: false,
};

// --- messages and banners ---------------------------------------------------------------------

function showMessage(text, { level = 'warn', ms = 6000 } = {}) {
  const box = $('messages');
  const item = document.createElement('div');
  item.className = `message ${level}`;
  item.textContent = text;
  box.appendChild(item);
  while (box.children.length > 4) box.firstChild.remove();
  setTimeout(() => item.remove(), ms);
}

function showBlowup(msg) {
  state.blowup = msg;
  $('blowup-text').textContent = msg.message || 'The simulation blew up and paused itself.';
  $('blowup').hidden = false;
}

function hideBlowup() {
  state.blowup = null;
  $('blowup').hidden = true;
}

/** The recording indicator: '● REC file' while recording, 'session saved: path' after. */
function showRecording(rec, { announce = false } = {}) {
  state.recording = rec ? { active: !!rec.active, path: rec.path ?? null, lines: rec.lines ?? 0 } : null;
  const el = $('rec');
  const text = $('rec-text');
  if (!rec || (!rec.active && !rec.path)) {
    el.hidden = true;
    return;
  }
  el.hidden = false;
  el.classList.toggle('active', !!rec.active);
  el.title = rec.path ?? '';
  if (rec.active) {
    text.textContent = `● REC ${rec.path ?? ''}`;
  } else {
    text.textContent = `session saved: ${rec.path}`;
    if (announce) {
      showMessage(`Session saved: ${rec.path} — replay it with: hybridfluid replay ${rec.path}`,
        { level: 'info', ms: 15000 });
    }
  }
  panel.setRecording(!!rec.active);
}

// --- the view ------------------------------------------------------------------------------

let view;
try {
  view = new FluidView($('stage'));
} catch (err) {
  console.warn('hybridfluid: WebGL is not available:', err);
  $('fatal').textContent = `This page needs WebGL, which this browser could not start (${err.message}).`;
  $('fatal').hidden = false;
}

const conn = new Connection({
  onFrame: (buffer) => onFrame(buffer),
  onEvent: (msg) => onEvent(msg),
  onState: (s) => onConnState(s),
});

const send = (msg, opts) => conn.send(msg, opts);
const sceneRequests = new Set(); // ids of load_scene messages not yet answered

const panel = new Panel({
  setParams: (params) => send({ type: 'set_params', params }, { withId: true }),
  view: (mode) => {
    state.colourBy = mode;
    send({ type: 'view', colour_by: mode });
  },
  loadScene: (scene, particles, params) => {
    const id = send(
      { type: 'load_scene', scene, particles: particles ?? null, params: params ?? null },
      { withId: true },
    );
    if (id != null) sceneRequests.add(id);
  },
  control: (action) => control(action),
  record: (action) => send({ type: 'record', action }, { withId: true }),
  particleSize: (f) => view?.setParticleSize(f),
  camera: (name) => view && setCameraView(view, name),
  look: (mode) => {
    lookByUser = true; // the user's own choice needs no note of why
    try {
      if (view?.setLook(mode)) updateStats();
    } finally {
      lookByUser = false;
    }
  },
  looks: () => view?.looks ?? ['particles'],
  currentLook: () => view?.look ?? 'particles',
});

// the look the view chose (surface, or particles on software WebGL) and why; a change the
// view makes itself (its frame-rate check on hardware) reaches the panel and the page
let lookByUser = false;
let lookSaid = false;
/** Which look the page chose and why: once in a note, and always in the look's tooltip. */
function sayLook() {
  if (!view?.lookReason) return;
  const ctrl = panel.lookCtrl?.domElement;
  if (ctrl) ctrl.title = `How the fluid is drawn: a water surface, or the particles. ${view.lookReason}`;
  if (!lookSaid) {
    lookSaid = true;
    showMessage(view.lookReason, { level: 'info', ms: 8000 });
  }
}
if (view) {
  view.onLookChange = (look, reason) => {
    panel.setLookOptions(view.looks, look);
    if (reason && !lookByUser) showMessage(reason, { level: 'info', ms: 8000 });
    sayLook();
    updateStats();
  };
}

/** A page inside a notebook (`hybridfluid.viewer.show(sim)`: the welcome's driver 'notebook'): the notebook
 * steps the simulation, so the run controls, the scene, the count and the fit button are
 * hidden (the count and the real-time factor stay). */
function applyDriver() {
  const driven = state.driver === 'notebook';
  $('fit-button').hidden = driven;
  $('help').textContent = driven
    ? 'drag: orbit · wheel: zoom · right-drag: pan · move over the fluid: push · the notebook runs the simulation'
    : HELP_TEXT;
  panel.setDriven(driven);
}
const HELP_TEXT = $('help').textContent;

/** A run control; what it leaves running or paused is known at once (the 4 Hz status
 * says it up to 250 ms later: a Space right after Step read 'running' and paused). */
function control(action) {
  if (!conn.connected) return; // dropped: nothing changes
  send({ type: 'control', action });
  if (action === 'start' || action === 'pause' || action === 'step') {
    state.running = action === 'start';
    statusHeld = performance.now() + 600; // a status sent before the command is older
    panel.setRunning(state.running);
  }
}
let statusHeld = 0;

const pointer = view && new PointerForcing(view, {
  before: () => flushFrame(),
  radius: () => state.params?.pointer_radius ?? 4 * 2 * view.spacing,
  enabled: () => conn.connected,
  send: (push) => send({ type: 'push', ...push }),
});

// --- frames --------------------------------------------------------------------------------

// Latest wins: a frame is checked when it arrives and decoded only when it is about to be
// drawn (or hit-tested), so frames that arrive faster than the page draws cost nothing.
let pendingFrame = null; // {buffer, header}

function onFrame(buffer) {
  if (!view) return;
  let header;
  try {
    header = readHeader(buffer);
  } catch (err) {
    console.warn('hybridfluid: dropped a frame:', err.message);
    return;
  }
  pendingFrame = { buffer, header };
  state.frames += 1;
  state.lastSeq = header.seq;
  state.n = header.n;
  state.time = header.time;
}

// The colour range the page draws with, and the legend shows: each frame brings its own
// (1st..99th percentile, protocol.encode_frame), which jumps from frame to frame; the page
// follows it smoothly (a wider range in ~0.3 s, so that a splash does not saturate for long;
// a narrower one in ~3 s), or keeps it while locked. Frames are decoded onto this range.
const RANGE_GROW_S = 0.3;
const RANGE_SHRINK_S = 3;
const colourRange = { mode: null, lo: 0, hi: 1, at: 0, locked: false };

function followRange(header) {
  const r = colourRange;
  const now = performance.now();
  if (r.mode !== header.colourMode) {
    // another quantity: start from its frame's range, unlocked (a locked m/s range means
    // nothing for a density)
    Object.assign(r, { mode: header.colourMode, lo: header.cLo, hi: header.cHi, at: now });
    setLocked(false);
    return r;
  }
  if (!r.locked) {
    const dt = Math.min(5, (now - r.at) / 1000);
    const grow = 1 - Math.exp(-dt / RANGE_GROW_S);
    const shrink = 1 - Math.exp(-dt / RANGE_SHRINK_S);
    r.lo += (header.cLo - r.lo) * (header.cLo < r.lo ? grow : shrink);
    r.hi += (header.cHi - r.hi) * (header.cHi > r.hi ? grow : shrink);
    if (!(r.hi > r.lo)) r.hi = r.lo + Math.max(1e-6, Math.abs(r.lo) * 1e-6);
  }
  r.at = now;
  return r;
}

function setLocked(locked) {
  colourRange.locked = locked;
  $('legend-lock').checked = locked;
  $('legend').classList.toggle('locked', locked);
}

$('legend-lock').addEventListener('change', (e) => setLocked(e.target.checked));

/** Decode the newest frame received, if not done yet, into the particle buffers. */
function flushFrame() {
  if (!pendingFrame) return false;
  const { buffer, header } = pendingFrame;
  pendingFrame = null;
  view.ensureCapacity(header.n);
  const r = followRange(header);
  decodeFrameInto(buffer, header, view.positions, view.colours, [r.lo, r.hi]);
  view.particlesUpdated(header.n, header.colourMode);
  state.frameColour = {
    mode: header.colourMode, lo: r.lo, hi: r.hi, frameLo: header.cLo, frameHi: header.cHi,
  };
  return true;
}

// --- events --------------------------------------------------------------------------------

const AXES = ['x', 'y', 'z'];

function applyScene(scene) {
  if (!scene) return;
  state.scene = scene;
  const periodic = Array.isArray(scene.periodic) ? scene.periodic : [false, false, false];
  if (view && scene.lo && scene.hi) {
    view.setBox(scene.lo, scene.hi, scene.spacing, periodic);
    view.setObstacles(scene.obstacles || []);
  }
  // the periodic axes, said in the HUD as well as drawn (dashed faces)
  const axes = AXES.filter((_, k) => periodic[k]);
  const note = $('periodic');
  note.hidden = axes.length === 0;
  note.textContent = `periodic in ${axes.join(', ')}`;
  note.title = `The box wraps around along ${axes.join(' and ')}: no walls there `
    + '(its faces across that axis are drawn dashed); what leaves one side comes back in at the other';
}

function onEvent(msg) {
  switch (msg.type) {
    case 'welcome':
      state.params = msg.params || {};
      state.scenes = msg.scenes || [];
      state.running = !!msg.running;
      state.driver = msg.driver ?? null;
      panel.build(msg);
      panel.setColourBy(state.colourBy);
      if (view) {
        panel.setLookOptions(view.looks, view.look);
        sayLook();
      }
      applyDriver();
      // centre the picture in the part of the window the panel leaves free
      view?.setInset(panel.gui.domElement.getBoundingClientRect().width + 20);
      applyScene(msg.scene);
      hideBlowup();
      showRecording(msg.recording);
      // this client's colouring: keep the page's choice across reconnects
      send({ type: 'view', colour_by: state.colourBy });
      break;
    case 'scene':
      state.params = msg.params || state.params;
      if (msg.running !== undefined) state.running = !!msg.running;
      applyScene(msg.scene);
      panel.setScene(msg.scene, msg.params, msg.running, msg.scene_params, msg.start_params);
      state.offerDismissed = false;
      hideBlowup();
      break;
    case 'params':
      state.params = { ...(state.params || {}), ...(msg.params || {}) };
      panel.setParams(msg.params);
      break;
    case 'status':
      state.status = msg;
      if (msg.running !== undefined && performance.now() > statusHeld) {
        state.running = !!msg.running;
        panel.setRunning(state.running);
      }
      if (state.running && state.blowup) hideBlowup();
      break;
    case 'recording':
      if (msg.error) showMessage(msg.error, { level: 'warn', ms: 15000 });
      showRecording(msg, { announce: !msg.active });
      break;
    case 'fit':
      onFitEvent(msg);
      break;
    case 'warning':
      // a broken set-up, for seconds (the status carries the ones in force)
      if (msg.active) {
        healthHidden.delete(msg.problem);
        showMessage(`Warning: ${msg.message}`, { level: 'warn', ms: 15000 });
      }
      break;
    case 'compile':
      // kernel_start / kernel_done {kernel, seconds} as each one goes; ready {done: [names]}
      if (msg.phase === 'ready' && Array.isArray(msg.done)) {
        compiled.splice(0, compiled.length, ...msg.done);
      } else if (msg.phase === 'kernel_done' && msg.kernel) {
        compiled.push(msg.kernel);
      }
      break;
    case 'blowup':
      state.running = false;
      panel.setRunning(false);
      showBlowup(msg);
      break;
    case 'error':
      state.lastError = msg;
      console.warn('hybridfluid server:', msg.message);
      showMessage(msg.message || 'the server refused a message');
      if (msg.ref != null) panel.refused(msg.ref);
      if (sceneRequests.delete(msg.ref)) panel.showScene(state.scene); // the old scene stays
      break;
    case 'ack':
      panel.accepted(msg.ref);
      sceneRequests.delete(msg.ref);
      break;
    case 'pong':
      if (typeof msg.t === 'number') state.latencyMs = performance.now() - msg.t;
      break;
    default:
      // a newer server may send more; nothing to do
      break;
  }
}

function onConnState(s) {
  state.connState = s;
  state.connected = s === 'connected';
  // shown from the first lost connection until a welcome, through the reconnect attempts
  $('disconnected').hidden = s === 'connected' || conn.failures === 0;
}

setInterval(() => {
  if (conn.connected) send({ type: 'ping', t: performance.now() });
}, 2000);

// --- stats ---------------------------------------------------------------------------------

const drawTimes = [];  // when each of the last second's draws happened
let drawCount = 0;
let continuousUntil = 0; // hf.benchmark(): draw every animation frame until then

function drawFps() {
  const now = performance.now();
  while (drawTimes.length && now - drawTimes[0] > 1000) drawTimes.shift();
  return drawTimes.length;
}

function fmtCount(n) {
  return Number(n).toLocaleString('en-US');
}

/** The real-time factor said plainly: '0.4× real time' (simulated seconds per second). */
function realTime(rtf) {
  if (rtf == null || !Number.isFinite(rtf)) return '–× real time';
  return `${rtf >= 10 ? Math.round(rtf) : Number(rtf.toPrecision(2))}× real time`;
}

// --- the particle count, the real-time factor, the fit to this machine ------------------------

const SLOW_RTF = 0.5; // below this for SLOW_FOR_MS, the page offers fewer particles
const SLOW_FOR_MS = 5000;
const FIT_NOTE_MS = 20000; // how long a fit's result stays in the note

function requestFit() {
  if (send({ type: 'fit' }, { withId: true }) != null) {
    state.fit = { phase: 'requested' };
    state.slowSince = null;
    updateFitBox();
  }
}

/** The particle count the fit would aim at from the measured real-time factor (the server's
 * rule, runner._fit_count: cost ~ N^(4/3), aiming at 1.3x): said on the offer's button. */
function fitGuess(n, rtf) {
  const want = Math.max(1000, n * (rtf / 1.3) ** 0.75);
  const digits = 10 ** Math.max(0, Math.floor(Math.log10(want)) - 1);
  return Math.round(want / digits) * digits;
}

let fitNoteUntil = 0;

function showFitNote(text, { level = 'info', offer = null, ms = FIT_NOTE_MS } = {}) {
  const note = $('fit-note');
  note.hidden = false;
  note.className = level === 'warn' ? 'warn' : '';
  $('fit-note-text').textContent = text;
  const button = $('fit-offer');
  button.hidden = !offer;
  if (offer) button.textContent = offer;
  fitNoteUntil = ms ? performance.now() + ms : Infinity;
}

function hideFitNote() {
  $('fit-note').hidden = true;
  fitNoteUntil = 0;
}

function onFitEvent(msg) {
  state.fit = msg;
  const n = (v) => fmtCount(v ?? 0);
  if (msg.phase === 'measuring') {
    showFitNote(`Measuring how fast ${n(msg.n)} particles run here (${msg.measure_s ?? 2} s)…`, { ms: 0 });
  } else if (msg.phase === 'verifying') {
    showFitNote(`${n(msg.n_from)} particles ran at ${realTime(msg.rtf_from)}; `
      + `trying ${n(msg.n)}…`, { ms: 0 });
  } else if (msg.phase === 'done' || msg.phase === 'stopped') {
    const text = msg.message || 'fit done';
    showFitNote(text.charAt(0).toUpperCase() + text.slice(1),
      { level: msg.ok ? 'info' : 'warn' });
  }
  updateFitBox();
}

function fitting() {
  const phase = state.fit?.phase;
  return phase === 'requested' || phase === 'measuring' || phase === 'verifying';
}

function updateFitBox() {
  const s = state.status || {};
  const n = state.n || s.n || 0;
  $('fit-count').textContent = `${fmtCount(n)} particles`;
  const rtfEl = $('fit-rtf');
  const compiling = !!(s.compile && (s.compile.active || s.compile.warming));
  rtfEl.textContent = !state.running ? 'paused' : compiling ? 'compiling…' : realTime(s.rtf);
  const measured = state.running && !compiling && s.rtf != null && s.steps_per_s > 0;
  rtfEl.classList.toggle('slow', measured && s.rtf < 1);
  rtfEl.classList.toggle('fast', measured && s.rtf >= 1);
  $('fit-button').disabled = !state.connected || fitting();
  // slow for a while: offer fewer particles, in one click
  const now = performance.now();
  if (measured && !fitting() && s.rtf < SLOW_RTF) {
    if (state.slowSince == null) state.slowSince = now;
  } else {
    state.slowSince = null;
  }
  const slow = state.slowSince != null && now - state.slowSince >= SLOW_FOR_MS;
  const offering = !$('fit-note').hidden && !$('fit-offer').hidden;
  if (slow && !state.offerDismissed && ($('fit-note').hidden || offering)) {
    // shown, or kept up to date: the rate and the count it would take now
    showFitNote(`Running at ${realTime(s.rtf)} on this machine.`, {
      level: 'warn',
      offer: `use about ${fmtCount(fitGuess(n, s.rtf))} particles`,
      ms: 0,
    });
  } else if (offering && !slow && (fitting() || !measured)) {
    hideFitNote(); // fitting now, paused or compiling: the offer has nothing to say
  }
  if (!$('fit-note').hidden && now > fitNoteUntil) hideFitNote();
}

$('fit-button').addEventListener('click', () => requestFit());
$('fit-offer').addEventListener('click', () => requestFit());
$('fit-note-close').addEventListener('click', () => {
  if (!$('fit-offer').hidden) state.offerDismissed = true; // not offered again for this scene
  hideFitNote();
});

// Why the socket does not open: the page's own files answer 403 when the server runs with
// another token ('forbidden'), 200 when it is back ('up': a reload then logs in again with
// the cookie), nothing when it is down ('down'). Asked at most every 3 s while disconnected.
let login = null;
let loginAskedAt = 0;
function probeLogin() {
  const now = performance.now();
  if (now - loginAskedAt < 3000) return;
  loginAskedAt = now;
  fetch('/static/protocol.js', { cache: 'no-store', credentials: 'same-origin' })
    .then((r) => { login = r.status === 403 ? 'forbidden' : r.ok ? 'up' : 'down'; })
    .catch(() => { login = 'down'; });
}

$('disconnected-reload').addEventListener('click', () => location.reload());

const BUSY_NOTE_S = 2; // a batch running this long gets a note in the stats line

// the kernels compiled so far (names, in order), from the server's 'compile' events
const compiled = [];

/** The compile banner: the kernels done, by name, and the one in progress. */
function compileText(c) {
  const names = compiled.length ? compiled : (c.recent || []);
  const shown = names.slice(-5).join(', ');
  const more = names.length > 5 ? `…, ` : '';
  const count = Math.max(c.kernels ?? 0, compiled.length);
  const now = c.current
    ? ` · now ${c.current} (${Math.round(c.current_s)} s)` : ' · loading from the cache';
  const total = c.elapsed_s ? ` · ${Math.round(c.elapsed_s)} s in all` : '';
  return 'Compiling the simulation kernels (the first run only: Numba caches them) — '
    + `${count} done${count ? `: ${more}${shown}` : ''}${now}${total}`;
}

function updateStats() {
  const s = state.status || {};
  const parts = [];
  parts.push(`${fmtCount(state.n || s.n || 0)} particles`);
  parts.push(`sim ${s.steps_per_s != null ? Math.round(s.steps_per_s) : '–'} steps/s`);
  const fps = drawFps();
  // the page draws only when something changed: nothing to draw reads 'idle', not 0 fps
  parts.push(fps ? `draw ${fps} fps` : 'draw idle');
  // the newest frame's time, not the 4 Hz status event's: right after a Reset the status
  // still carries the old time for up to 250 ms
  const t = state.frames > 0 ? state.time : s.time;
  parts.push(`t = ${t != null ? t.toFixed(3) : '–'} s`);
  // density_error: the mean compression error as a fraction (0.01 = 1 %)
  const err = Array.isArray(s.density_error) ? s.density_error[0] : s.density_error;
  const errMax = Array.isArray(s.density_error) ? s.density_error[1] : s.density_error_max;
  parts.push(`ρ err ${err != null ? (100 * err).toFixed(2) : '–'} %`
    + (errMax != null ? ` (max ${(100 * errMax).toFixed(1)} %)` : ''));
  if (s.warnings?.length) parts.push(`⚠ ${s.warnings.map((w) => w.problem).join(', ')}`);
  const compilingNow = !!(s.compile && (s.compile.active || s.compile.warming));
  parts.push(!state.running ? 'paused' : compilingNow ? 'compiling kernels' : realTime(s.rtf));
  // the kernels being compiled (what is done, by name), or a batch running for seconds
  const c = s.compile;
  const compiling = state.connected && c && (c.active || c.warming);
  const busy = compiling || (state.connected && s.batch_s > BUSY_NOTE_S);
  $('busy').hidden = !busy;
  if (compiling) {
    $('busy').textContent = compileText(c);
  } else if (busy) {
    $('busy').textContent = `Stepping: this frame's ${state.params?.substeps ?? ''} substeps `
      + `have taken ${Math.round(s.batch_s)} s so far`;
  }
  let conn_ = state.connState;
  if (conn_ === 'connected' && state.latencyMs != null) conn_ += ` (${Math.round(state.latencyMs)} ms)`;
  if (!state.connected && conn.failures > 0) {
    const wait = Math.max(0, (conn.retryAt ?? 0) - performance.now()) / 1000;
    if (conn.failures >= 2) probeLogin();
    // a viewer restarted with the same (kept) token takes this page back by itself; one
    // with another token answers 403: only its URL (with the new token) logs in again
    let hint = '';
    if (login === 'forbidden') {
      hint = ' — the viewer was restarted with another token: open the URL it printed '
        + '(hybridfluid view keeps one token per user unless --new-token is given)';
    } else if (conn.failures >= 4) {
      hint = ' — the viewer is not answering (stopped?); this page reconnects when it is back';
    }
    $('disconnected-text').textContent =
      `disconnected — reconnecting${wait > 0.05 ? ` in ${wait.toFixed(1)} s` : '…'}${hint}`;
    $('disconnected-reload').hidden = login !== 'up';
  } else {
    login = null;
  }
  const el = $('stats');
  el.textContent = parts.join(' · ');
  const dot = $('conn');
  dot.textContent = conn_;
  dot.className = `conn ${state.connState}`;

  const fc = state.frameColour;
  const legend = $('legend');
  // the surface look draws water, not colours: no legend then
  if (fc && fc.mode !== 'plain' && view?.look !== 'surface') {
    legend.hidden = false;
    $('legend-bar').style.background = cssGradient(fc.mode);
    $('legend-title').textContent = `${fc.mode} (${COLOUR_UNITS[fc.mode]})`;
    $('legend-lo').textContent = formatNumber(fc.lo);
    $('legend-hi').textContent = formatNumber(fc.hi);
  } else {
    legend.hidden = true;
  }
  // broken set-ups: the warnings in force, each saying which parameter to change
  const warnings = (s.warnings || []).filter((w) => !healthHidden.has(w.problem));
  $('health').hidden = !(state.connected && warnings.length);
  if (warnings.length) {
    $('health-text').textContent = 'This set-up is not running right: '
      + `${warnings.map((w) => w.message).join('; ')}.`;
  }
  // pushes while paused wait for Start or Step: say so, where the pointer is
  const waiting = !state.running && s.pushes_waiting > 0;
  $('push-note').hidden = !waiting;
  if (waiting) {
    $('push-note').textContent = `paused: ${s.pushes_waiting} push${s.pushes_waiting === 1 ? '' : 'es'}`
      + ' wait for Start or Step (Space)';
  }
  updateFitBox();
}
setInterval(updateStats, 250);

// --- the animation loop --------------------------------------------------------------------

function loop() {
  requestAnimationFrame(loop);
  if (!view) return;
  if (flushFrame()) pointer?.refresh();
  const now = performance.now();
  if (view.tick(now < continuousUntil)) {
    drawCount += 1;
    drawTimes.push(now);
  }
}
requestAnimationFrame(loop);

// --- blow-up banner, keys --------------------------------------------------------------------

$('blowup-reset').addEventListener('click', () => {
  send({ type: 'control', action: 'reset' });
  hideBlowup();
});
$('blowup-close').addEventListener('click', () => { $('blowup').hidden = true; });
const healthHidden = new Set(); // warnings the user hid (until they come back)
$('health-close').addEventListener('click', () => {
  for (const w of state.status?.warnings || []) healthHidden.add(w.problem);
  $('health').hidden = true;
});

window.addEventListener('keydown', (e) => {
  const t = e.target;
  if (t instanceof HTMLInputElement || t instanceof HTMLSelectElement || t instanceof HTMLTextAreaElement) return;
  if (e.code === 'Space') {
    e.preventDefault();
    // a focused button (Step, just clicked) would also take the Space as its own click on
    // keyup, after this start: Step pauses again, and Space seemed to step once
    if (t instanceof HTMLButtonElement) t.blur();
    if (e.repeat) return;
    control(state.running ? 'pause' : 'start');
  }
});

// --- the test hook -----------------------------------------------------------------------------

window.hf = {
  state: () => ({
    driver: state.driver ?? null,
    look: view?.look ?? null,
    lookReason: view?.lookReason ?? null,
    connected: state.connected,
    connState: state.connState,
    n: state.n,
    frames: state.frames,
    lastSeq: state.lastSeq,
    time: state.time,
    params: state.params,
    scene: state.scene,
    scenes: state.scenes,
    running: state.running,
    status: state.status,
    colourBy: state.colourBy,
    frameColourMode: state.frameColour?.mode ?? null,
    frameColour: state.frameColour,
    legendLocked: colourRange.locked,
    legend: $('legend').hidden ? null
      : `${$('legend-lo').textContent} ${$('legend-hi').textContent}`,
    blowup: state.blowup,
    recording: state.recording,
    lastError: state.lastError,
    fit: state.fit,
    fitNote: $('fit-note').hidden ? null : $('fit-note-text').textContent,
    fitOffer: $('fit-offer').hidden ? null : $('fit-offer').textContent,
    fitBox: `${$('fit-count').textContent} ${$('fit-rtf').textContent}`,
    busy: $('busy').hidden ? null : $('busy').textContent,
    pushNote: $('push-note').hidden ? null : $('push-note').textContent,
    health: $('health').hidden ? null : $('health-text').textContent,
    disconnected: $('disconnected').hidden ? null : $('disconnected-text').textContent,
    connects: conn.connects,
    drawFps: drawFps(),
    pushes: pointer?.pushes ?? 0,
    lastPush: pointer?.lastPush ?? null,
    particleSize: view?.sizeFactor ?? null,
  }),
  /** The hit point {x, y, z} of the pointer ray at client coordinates, or null. */
  hitAt(clientX, clientY) {
    const hit = pointer?.hitAt(clientX, clientY).hit;
    return hit ? { x: hit.x, y: hit.y, z: hit.z } : null;
  },
  /** What the view draws besides the particles: {obstacles: [mesh...], box, periodic}. */
  sceneObjects() {
    return view ? view.describeScene() : null;
  },
  /** World point -> client coordinates {x, y}. */
  toScreen(x, y, z) {
    const p = view.toClient(x, y, z);
    return { x: p.x, y: p.y };
  },
  /** The mean position of the particles of the latest frame, or null. */
  centroid() {
    if (!view || !state.n) return null;
    flushFrame();
    const c = [0, 0, 0];
    for (let i = 0; i < state.n; i++) for (let k = 0; k < 3; k++) c[k] += view.positions[3 * i + k];
    return c.map((v) => v / state.n);
  },
  /** Draw continuously for `ms` and resolve to the frames drawn per second. */
  benchmark(ms = 3000) {
    continuousUntil = performance.now() + ms;
    const start = performance.now();
    const before = drawCount;
    return new Promise((resolve) => setTimeout(() => {
      resolve((drawCount - before) / ((performance.now() - start) / 1000));
    }, ms));
  },
};

conn.start();
