// The control panel (lil-gui), built from the server's parameter specs (welcome.specs): no
// parameter's range or help is written here, only where it goes. Two levels:
//   basic (open): the run buttons, the scene and its particle count, the solver, the fluid
//     (a preset, presets.js), density, the solver's viscosity, gravity, the pointer's
//     strength and radius, and the view (look, colour, particle size, camera views);
//   advanced (closed): every other parameter the solver in use reads, by its group.
// A parameter is shown only where it has an effect: read by the solver in use (spec.solver)
// and not switched off by another choice (EFFECT below; a scene may also name parameters it
// ignores, scene.ignored). Every slider spans only what the server accepts now: the spec's
// live range (live_high), narrowed by the simulation's checks of combinations (liveRange
// below mirrors them), in whole steps for integers, per component for vectors.
// Changes are sent as set_params (slider drags throttled to ~10/s, the final value always
// sent). Incoming params/scene events update the controls without echoing them back.
// Reset keeps the values set since the scene loaded (it reloads the scene with them);
// "scene defaults" reloads the scene with its own values.

import GUI from './vendor/lil-gui/lil-gui.esm.min.js';
import { CAMERA_VIEWS } from './camera.js';
import { COLOUR_MODES, MAX_PARTICLES } from './protocol.js';
import { CUSTOM, FLUID_NAMES, matchPreset, presetHelp, presetValues } from './presets.js';

const SEND_INTERVAL_MS = 100;   // at most ~10 set_params a second per control while dragging
const EDIT_HOLD_MS = 600;       // a control being edited ignores echoes for this long
const PANEL_WIDTH = 360;        // px: room for the names and for numbers like 1.2346e-4

/** The parameters on the basic level, in this order (each shown where it has an effect). */
const BASIC = ['solver', 'rest_density', 'viscosity', 'xsph_c', 'artificial_alpha',
  'flip_blend', 'gravity', 'pointer_strength', 'pointer_radius'];

/** Their names there: the quantity in words (the tooltip names the parameter). */
const BASIC_LABELS = {
  rest_density: 'density',
  viscosity: 'viscosity',
  xsph_c: 'viscosity (XSPH)',
  artificial_alpha: 'viscosity (artificial α)',
  flip_blend: 'FLIP share (1 − PIC)',
  pointer_strength: 'push strength',
  pointer_radius: 'push radius',
};

/**
 * Parameters that another choice switches off (the solvers' code reads them only then):
 * name -> (values) => whether it acts. Hidden otherwise, as those of another solver are.
 */
const EFFECT = {
  // the accurate solver's artificial model has no mu (solver/accurate/solver.py)
  viscosity: (v) => v.solver !== 'accurate' || v.viscosity_model !== 'artificial',
  artificial_alpha: (v) => v.viscosity_model === 'artificial',
  // timestep.sound_speed: c0 for 'tait', sqrt(gas_constant) for 'ideal'
  gas_constant: (v) => v.eos === 'ideal',
  sound_speed: (v) => v.eos === 'tait',
  // the accurate solver's boundary particles replace the wall force
  wall_stiffness: (v) => v.solver !== 'accurate' || v.boundary === 'walls',
  wall_damping: (v) => v.solver !== 'accurate' || v.boundary === 'walls',
  flip_blend: (v) => v.flip_transfer === 'flip',
  // WCSPH's 'fixed' stepping takes time_step whatever the Courant number (PBF always reads it)
  cfl_number: (v) => v.solver === 'pbf' || v.time_stepping !== 'fixed',
};

/** Numbers for display: short, exact enough, never '1e-7' surprises in a slider box. */
export function formatNumber(x) {
  if (!Number.isFinite(x)) return String(x);
  if (x === 0) return '0';
  const a = Math.abs(x);
  if (a >= 1e5 || a < 1e-3) return x.toExponential(3).replace(/\.?0+e/, 'e');
  return String(Number(x.toPrecision(5)));
}

function unitText(unit) {
  return unit.replaceAll('^2', '²').replaceAll('^3', '³');
}

function label(spec, text = BASIC_LABELS[spec.name] ?? spec.name.replace(/_/g, ' ')) {
  return spec.unit ? `${text} (${unitText(spec.unit)})` : text;
}

// The top of the spec's range for the panel: the live range (live_high, where the spec
// declares one) is what the server's set_params accepts; a scene file may go up to `high`.
function top(spec) {
  return spec.live_high ?? spec.high;
}

function tooltip(spec, range) {
  const [lo, hi] = range ?? [spec.low, top(spec)];
  const text = spec.kind === 'choice' ? `one of ${spec.choices.join(', ')}`
    : spec.kind === 'bool' ? 'on or off'
      : `${spec.kind === 'vec3' ? 'each component ' : ''}now ${formatNumber(lo ?? -Infinity)} to `
        + `${formatNumber(hi ?? Infinity)}${spec.unit ? ' ' + unitText(spec.unit) : ''}`
        + `${spec.log ? ', log scale' : ''}`;
  return `${spec.name}: ${spec.help}\n(${text})`;
}

// --- what the server accepts ---------------------------------------------------------------
//
// Simulation.set_params checks more than each value's range: combinations that cannot give a
// working fluid are refused (simulation.py _check_combination, the solvers' check_scene).
// The sliders must not offer them, so the panel mirrors those checks here, with the
// constants of the server (the names say where each one lives), and narrows each slider to
// the values accepted with the others as they are now. The pointer's pushes and the run's
// top speed (max_speed >= 2 x the top speed now) are not known here; the rest is exact.

const H_OVER_SPACING = [1.2, 5.0];          // scenes/solver_rules.py
const LATTICE_DENSITY_RATIO = [1 / 3, 3.0]; // simulation.py
const MAX_SPEED_OVER_FREE_FALL = 10.0;      // simulation.py
const MAX_SCORR_AT_SPACING = 0.05;          // solver/pbf/solver.py
const MAX_MACH = 1.0;                       // solver/pbf/solver.py
// solver/accurate: a periodic axis must hold 2 REACH + 1 cells of h / REACH, REACH = 2
const PERIODIC_LENGTHS = 2.5 * 1.001; // in smoothing lengths, a hair over the server's
const DENSITY_KERNEL = { accurate: 'wendland' }; // the others sum poly6 (solver/*/solver.py)

const kernelSums = new Map();

/** sum_j W(|x_j|, h) over a cubic lattice of `spacing` (kernels.lattice_kernel_sum). */
export function latticeKernelSum(spacing, h, kernel = 'poly6') {
  const key = `${kernel}:${spacing}:${h}`;
  let sum = kernelSums.get(key);
  if (sum !== undefined) return sum;
  const n = Math.ceil(h / spacing);
  const c = kernel === 'wendland' ? 21 / (2 * Math.PI * h ** 3) : 315 / (64 * Math.PI * h ** 9);
  sum = 0;
  for (let i = -n; i <= n; i++) {
    for (let j = -n; j <= n; j++) {
      for (let k = -n; k <= n; k++) {
        const r = spacing * Math.sqrt(i * i + j * j + k * k);
        if (kernel === 'wendland') {
          const q = r / h;
          if (q < 1) sum += c * (1 - q) ** 4 * (1 + 4 * q);
        } else if (r < h) {
          sum += c * (h * h - r * r) ** 3;
        }
      }
    }
  }
  if (kernelSums.size > 2000) kernelSums.clear();
  kernelSums.set(key, sum);
  return sum;
}

/**
 * The name of the first check that `v` (all parameter values) fails in a scene of particle
 * spacing `ctx.spacing`, box diagonal `ctx.diagonal` and periodic axes of lengths
 * `ctx.periodicLengths`, or '' when the server would take it.
 * `specs` gives each number's live range, checked for the parameters named in `changed`
 * (all where it is not given: a scene file may hold values beyond a live range, which stand
 * until changed).
 */
export function refusal(v, ctx, specs, changed = null) {
  for (const spec of specs) {
    if (!spec.live || !['float', 'int', 'vec3'].includes(spec.kind)) continue;
    if (changed && !changed.includes(spec.name)) continue;
    const x = v[spec.name];
    const xs = spec.kind === 'vec3' ? x : [x];
    if (!Array.isArray(xs)) continue;
    const hi = top(spec);
    for (const c of xs) {
      if (typeof c !== 'number') continue;
      if (!Number.isFinite(c) || (spec.low != null && c < spec.low) || (hi != null && c > hi)) return spec.name;
      if (spec.kind === 'int' && !Number.isInteger(c)) return spec.name;
    }
  }
  const s = ctx?.spacing;
  const h = v.smoothing_length;
  if (!(s > 0) || typeof h !== 'number') return '';
  if (h / s < H_OVER_SPACING[0] || h / s > H_OVER_SPACING[1]) return 'smoothing_length';
  if (v.solver === 'accurate' && (ctx.periodicLengths ?? []).some((L) => L < PERIODIC_LENGTHS * h)) {
    return 'smoothing_length';
  }
  const kernel = DENSITY_KERNEL[v.solver] ?? 'poly6';
  if (typeof v.particle_mass === 'number' && typeof v.rest_density === 'number') {
    const packed = v.particle_mass * latticeKernelSum(s, h, kernel) / v.rest_density;
    if (packed < LATTICE_DENSITY_RATIO[0] || packed > LATTICE_DENSITY_RATIO[1]) return 'rest_density';
  }
  const g = Array.isArray(v.gravity) ? Math.hypot(...v.gravity) : 0;
  const vFall = Math.sqrt(2 * g * (ctx.diagonal ?? 0));
  if (typeof v.max_speed === 'number' && v.max_speed < MAX_SPEED_OVER_FREE_FALL * vFall) return 'max_speed';
  if (v.solver === 'pbf') {
    const wDq = (1 - v.scorr_dq ** 2) ** 3;
    const wS = Math.max(1 - (s / h) ** 2, 0) ** 3;
    if (v.scorr_k * (wS / wDq) ** v.scorr_n > MAX_SCORR_AT_SPACING) return 'scorr_k';
    // timestep.pbf_step_limits at rest: time_step, capped by sqrt(cfl h / g)
    const force = g > 0 ? Math.sqrt(v.cfl_number * h / g) : Infinity;
    const dt = Math.min(v.time_step, force);
    if (vFall / (v.pbf_iterations * h / dt) > MAX_MACH) return 'pbf_iterations';
  }
  return '';
}

/**
 * The values of `spec` (component `k` of a vec3) that the server accepts with the others at
 * `values`: [lo, hi], the spec's live range narrowed by bisection where a check refuses its
 * ends (each check is monotonic in each parameter). `couple(values, name, x)` gives the
 * values the panel would send for name = x (a density change carries the mass along).
 */
export function liveRange(spec, values, ctx, specs, { k = -1, couple } = {}) {
  let lo = spec.low ?? -1e9;
  let hi = top(spec) ?? 1e9;
  const name = spec.name;
  const cur = k >= 0 ? values[name]?.[k] : values[name];
  if (typeof cur !== 'number') return [lo, hi];
  const at = (x) => {
    const value = k >= 0 ? values[name].map((c, i) => (i === k ? x : c)) : x;
    return couple ? couple(values, name, value) : { ...values, [name]: value };
  };
  const ok = (x) => {
    const v = at(x);
    const changed = Object.keys(v).filter((n) => n === name || v[n] !== values[n]);
    return !refusal(v, ctx, specs, changed);
  };
  if (!ok(cur)) return [lo, hi]; // the value in force fails a check here: no guess
  const integer = spec.kind === 'int';
  const logScale = spec.log && lo > 0;
  const edge = (bad) => {
    let good = cur;
    for (let i = 0; i < 80; i++) {
      if (integer && Math.abs(bad - good) <= 1) break;
      let mid = logScale ? Math.sqrt(good * bad) : (good + bad) / 2;
      if (integer) mid = Math.round(mid);
      if (mid === good || mid === bad) break;
      if (ok(mid)) good = mid; else bad = mid;
    }
    if (!integer && good !== cur) {
      // a hair inside: the server's arithmetic may round the last bits the other way
      const inside = good + (cur - good) * 1e-6;
      if (ok(inside)) good = inside;
    }
    return good;
  };
  if (!ok(lo)) lo = edge(lo);
  if (!ok(hi)) hi = edge(hi);
  return [lo, hi];
}

/** Calls fn(value) at most every `interval` ms, and always with the latest value last. */
class Throttle {
  constructor(fn, interval) {
    this.fn = fn;
    this.interval = interval;
    this.last = -Infinity;
    this.timer = null;
    this.pending = undefined;
    this.sent = undefined; // the value last passed to fn
  }

  call(value) {
    this.pending = value;
    const wait = this.last + this.interval - performance.now();
    if (wait <= 0) {
      this.fire();
    } else if (!this.timer) {
      this.timer = setTimeout(() => this.fire(), wait);
    }
  }

  /** The edit is over: send `value` now unless it is what was sent last. */
  flush(value) {
    if (value !== undefined) this.pending = value;
    if (this.pending !== undefined && !sameValue(this.pending, this.sent)) {
      this.fire();
    } else {
      this.cancel();
    }
  }

  fire() {
    clearTimeout(this.timer);
    this.timer = null;
    const v = this.pending;
    this.pending = undefined;
    if (v === undefined) return;
    this.last = performance.now();
    this.sent = v;
    this.fn(v);
  }

  /** Drop what is pending and forget what was sent (the server's value rules again). */
  cancel() {
    clearTimeout(this.timer);
    this.timer = null;
    this.pending = undefined;
  }

  forget() {
    this.cancel();
    this.sent = undefined;
  }
}

const sameValue = (a, b) => JSON.stringify(a) === JSON.stringify(b);

/**
 * A number row: a slider over [lo, hi] (on a log10 scale when `log`; where lo is 0 the
 * slider's left end is 0 and the scale starts at 1e-6 of hi) whose box shows and accepts the
 * real value; `integer` rounds to whole numbers. get()/set(v) read and write the real value;
 * ctrl.setRange(lo, hi) moves the ends (the slider then offers only those values).
 */
function addNumberRow(folder, name, { low, high, log, integer, get, set }) {
  let lo;
  let hi;
  let logScale;
  let zeroAt = null; // log scale from 0: the slider's left end
  let uLow;
  let decimals = 6;
  const toU = (v) => (logScale ? Math.log10(Math.max(v, zeroAt ?? lo)) : v);
  const toReal = (u) => {
    if (!logScale) return u;
    if (zeroAt !== null && u <= uLow + 1e-9) return lo;
    return 10 ** u;
  };
  const round = (v) => (integer ? Math.round(v)
    : logScale ? Number(v.toPrecision(3)) : Number(v.toFixed(decimals)));
  const clamp = (v) => Math.min(hi, Math.max(lo, v));
  let typed = null;
  const proxy = {
    get u() { return toU(get()); },
    set u(u) {
      set(typed !== null ? typed : clamp(round(toReal(u))));
    },
  };
  const ctrl = folder.add(proxy, 'u', 0, 1).name(name);
  ctrl.setRange = (a, b) => {
    lo = a;
    hi = Math.max(a, b);
    logScale = !!log && hi > 0 && (lo > 0 || lo === 0) && hi > lo;
    zeroAt = logScale && lo === 0 ? hi * 1e-6 : null;
    uLow = toU(lo);
    const uHigh = toU(hi);
    decimals = hi > lo ? Math.max(0, Math.ceil(-Math.log10((hi - lo) / 1000))) : 6;
    ctrl.min(uLow).max(uHigh > uLow ? uHigh : uLow + 1e-9);
    if (integer && !logScale) ctrl.step(1);
    ctrl.hfRange = [lo, hi];
    ctrl.updateDisplay();
    return ctrl;
  };
  const input = ctrl.$input;
  const baseUpdate = ctrl.updateDisplay.bind(ctrl);
  ctrl.updateDisplay = () => {
    baseUpdate();
    if (document.activeElement !== input) input.value = formatNumber(get());
    return ctrl;
  };
  // The box holds the real value, not the slider's coordinate: take its events before
  // lil-gui's own handlers (capture on the widget) and apply a typed value on change.
  const widget = ctrl.$widget;
  widget.addEventListener('input', (e) => { if (e.target === input) e.stopPropagation(); }, true);
  widget.addEventListener('mousedown', (e) => { if (e.target === input) e.stopPropagation(); }, true);
  widget.addEventListener('wheel', (e) => { if (e.target === input) e.stopPropagation(); }, true);
  widget.addEventListener('keydown', (e) => {
    if (e.target !== input) return;
    if (e.key === 'Enter' || e.code === 'ArrowUp' || e.code === 'ArrowDown') e.stopPropagation();
    if (e.key === 'Enter') input.blur();
  }, true);
  input.addEventListener('change', () => {
    const v = parseFloat(input.value);
    if (!Number.isFinite(v)) {
      ctrl.updateDisplay();
      return;
    }
    typed = clamp(integer ? Math.round(v) : v);
    try {
      ctrl.setValue(toU(typed));
    } finally {
      typed = null;
    }
  });
  ctrl.setRange(low ?? -1e9, high ?? 1e9);
  return ctrl;
}

/** A row of buttons in `folder`: [{key, text, title, onClick}] -> {key: <button>}. */
function buttonRow(folder, buttons, className = '') {
  const row = document.createElement('div');
  row.className = `hf-buttons ${className}`.trim();
  folder.$children.appendChild(row);
  const out = {};
  for (const b of buttons) {
    const el = document.createElement('button');
    el.type = 'button';
    el.textContent = b.text;
    el.title = b.title;
    el.dataset.action = b.key;
    el.addEventListener('click', () => {
      el.blur(); // focused, it would take the Space key (start/pause) as another click
      b.onClick();
    });
    row.appendChild(el);
    out[b.key] = el;
  }
  return out;
}

/** The panel's own styles (static/panel.css), linked once. */
function linkStyles() {
  if (document.querySelector('link[data-hf-panel]')) return;
  const link = document.createElement('link');
  link.rel = 'stylesheet';
  link.href = new URL('./panel.css', import.meta.url).href;
  link.dataset.hfPanel = '';
  document.head.appendChild(link);
}

const NUMBER_KINDS = ['float', 'int', 'vec3'];

export class Panel {
  /**
   * actions: setParams(partial) -> id|null, view(mode), loadScene(name, particles|null, params?),
   * control(action), record(action), particleSize(factor); optional (called with ?.):
   * look(mode), looks() -> [modes], currentLook() -> mode, camera(name) (a CAMERA_VIEWS name).
   */
  constructor(actions) {
    this.actions = actions;
    this.gui = null;
    this.values = {};      // parameter values shown, by name
    this.server = {};      // the last parameter values the server announced
    this.sceneParams = {}; // the values the scene started with (what control reset restores)
    this.controllers = {}; // name -> [controllers]
    this.throttles = {};
    this.editedAt = {};
    this.pendingIds = new Map(); // set_params id -> names, to undo a refused change
    this.resetEdited = new Set(); // reset-only parameters edited since the scene came
    this.view = { particleSize: 1.0, colourBy: 'speed', scene: '', particles: 20000, fluid: CUSTOM,
      look: 'particles' };
    this.ctx = { spacing: 0, diagonal: 0, periodicLengths: [] }; // the scene's, for the ranges
    this.ignored = new Set(); // parameters the scene says it ignores (scene.ignored)
    this.running = false;
    this.recording = false;
  }

  /** (Re)build everything from a welcome event. */
  build(welcome) {
    this.gui?.destroy();
    for (const t of Object.values(this.throttles)) t.cancel();
    this.throttles = {};
    this.controllers = {};
    this.editedAt = {};
    this.pendingIds.clear();
    this.resetEdited.clear();
    this.specs = welcome.specs || [];
    this.specByName = Object.fromEntries(this.specs.map((s) => [s.name, s]));
    this.server = structuredClone(welcome.params || {});
    this.values = structuredClone(welcome.params || {});
    // the scene's own start values (what Reset compares with): where the server sends
    // them; else, on a reconnect to the same scene, the ones this page had; else the values now
    const sameScene = welcome.scene?.name !== undefined && welcome.scene.name === this.loadedScene;
    if (welcome.scene_params) {
      this.sceneParams = structuredClone(welcome.scene_params);
    } else if (!sameScene || !Object.keys(this.sceneParams).length) {
      this.sceneParams = structuredClone(welcome.params || {});
    }
    this.startParams = structuredClone(welcome.start_params ?? this.sceneParams);
    this.running = !!welcome.running;
    this.recording = !!welcome.recording?.active;
    this.useScene(welcome.scene);
    linkStyles();

    const gui = new GUI({ title: 'hybridfluid', width: PANEL_WIDTH });
    gui.domElement.id = 'panel';
    this.gui = gui;
    const basic = gui.addFolder('basic');
    basic.domElement.classList.add('hf-basic');
    const advanced = gui.addFolder('advanced');
    advanced.domElement.classList.add('hf-advanced');
    advanced.close();
    this.basic = basic;
    this.advanced = advanced;

    // --- the run: buttons, scene, particle count
    const run = buttonRow(basic, [
      { key: 'toggle', text: this.running ? 'Pause' : 'Start', title: 'Start or pause the simulation (Space)',
        onClick: () => this.actions.control(this.running ? 'pause' : 'start') },
      { key: 'step', text: 'Step', title: 'Advance one displayed frame (substeps steps)',
        onClick: () => this.actions.control('step') },
      { key: 'reset', text: 'Reset', title: 'Back to the start of the scene, keeping the values you set '
        + '(and applying a changed particle count or "on Reset" value): reloads the scene with them',
        onClick: () => this.reset() },
      { key: 'defaults', text: 'scene defaults', title: "Back to the start with the scene's own "
        + 'values (reloads the scene; the particle count shown is kept)',
        onClick: () => this.sceneDefaults() },
    ], 'hf-run');
    this.runButton = run.toggle;
    this.recordButton = basic.add({ record: () => this.actions.record(this.recording ? 'stop' : 'start') }, 'record');
    this.recordButton.domElement.dataset.action = 'record';
    this.recordButton.domElement.title = 'Record a session file (the run since its last reset, '
      + 'then every change you make) to replay it headless, at any particle count: '
      + 'hybridfluid replay FILE --particles N --out DIR';
    this.setRecording(this.recording);
    const scenes = (welcome.scenes || []).map((s) => (typeof s === 'string' ? s : s.name));
    this.view.scene = welcome.scene?.name ?? scenes[0] ?? '';
    this.loadedScene = this.view.scene;
    this.view.particles = welcome.scene?.particles ?? welcome.scene?.n ?? 20000;
    this.sceneParticles = this.view.particles;
    this.countEdited = false;
    if (scenes.length) {
      const options = scenes.includes(this.view.scene) ? scenes : [this.view.scene, ...scenes];
      this.sceneCtrl = basic.add(this.view, 'scene', options).name('scene').onChange((name) => {
        this.actions.loadScene(name, this.countEdited ? this.view.particles : null);
      });
      const described = (welcome.scenes || []).filter((s) => typeof s === 'object' && s.description);
      this.sceneCtrl.domElement.title = described.length
        ? described.map((s) => `${s.name}: ${s.description}`).join('\n') : 'Load a built-in scene';
    }
    this.countCtrl = basic.add(this.view, 'particles').step(1).name('particles (on Reset)')
      .onFinishChange((v) => {
        const clean = Math.round(Math.min(MAX_PARTICLES, Math.max(100, Number(v) || 100)));
        if (clean !== v) {
          this.view.particles = clean;
          this.countCtrl.updateDisplay();
        }
        this.countEdited = true;
      });
    this.countCtrl.domElement.title =
      `Approximate number of particles, 100..${MAX_PARTICLES}; applied by Reset (reloads the scene)`;
    this.countCtrl.domElement.classList.add('hf-count');

    // --- the fluid: a preset, then the basic parameters
    const specs = this.specs.filter((s) => s.name in this.values);
    const basicSpecs = BASIC.map((n) => specs.find((s) => s.name === n)).filter(Boolean);
    const addBasic = (name) => {
      const spec = basicSpecs.find((s) => s.name === name);
      if (spec) this.addSpec(basic, spec);
    };
    addBasic('solver');
    this.view.fluid = matchPreset(this.values, this.values.solver);
    this.fluidCtrl = basic.add(this.view, 'fluid', [...FLUID_NAMES, CUSTOM]).name('fluid')
      .onChange((name) => this.applyPreset(name));
    this.fluidCtrl.domElement.dataset.control = 'fluid';
    for (const spec of basicSpecs) if (spec.name !== 'solver') this.addSpec(basic, spec);

    // --- the view (this page only, except colour by, which the server colours frames by)
    const view = basic.addFolder('view');
    this.viewFolder = view;
    const looks = this.actions.looks?.() ?? ['particles'];
    const look = this.actions.currentLook?.() ?? 'particles';
    this.view.look = looks.includes(look) ? look : looks[0];
    this.lookCtrl = view.add(this.view, 'look', looks).name('look')
      .onChange((mode) => this.actions.look?.(mode));
    this.lookCtrl.domElement.title = 'How the fluid is drawn: a water surface, or the particles as spheres';
    this.lookCtrl.domElement.dataset.control = 'look';
    this.colourCtrl = view.add(this.view, 'colourBy', COLOUR_MODES).name('colour by')
      .onChange((mode) => this.actions.view(mode));
    this.colourCtrl.domElement.title = 'What the colours show (the legend gives the range)';
    view.add(this.view, 'particleSize', 0.2, 3, 0.05).name('particle size (× spacing)')
      .onChange((v) => this.actions.particleSize(v))
      .domElement.title = 'Drawn sphere diameter as a multiple of the particle spacing';
    const cameraTitles = {
      home: 'The opening view: the whole box, from the front and above',
      front: 'Look at the box from the front (along −z)',
      side: 'Look at the box from the side (along −x)',
      top: 'Look down on the box from above',
    };
    this.cameraButtons = buttonRow(view, Object.keys(CAMERA_VIEWS).map((name) => ({
      key: `camera-${name}`, text: name, title: cameraTitles[name] ?? name,
      onClick: () => this.actions.camera?.(name),
    })), 'hf-camera');

    // --- advanced: the other parameters, from the specs, by group (the reset-only ones
    // marked "on Reset": Reset applies them, reloading the scene)
    const folders = {};
    for (const spec of specs) {
      if (BASIC.includes(spec.name)) continue;
      const folder = folders[spec.group] ??= advanced.addFolder(spec.group);
      this.addSpec(folder, spec);
    }
    this.folders = folders;
    this.solver = this.values.solver;
    this.update();
    return gui;
  }

  /** The scene's spacing and box (for the live ranges) and the parameters it ignores. */
  useScene(scene) {
    if (!scene) return;
    if (scene.spacing > 0) this.ctx.spacing = scene.spacing;
    if (Array.isArray(scene.lo) && Array.isArray(scene.hi)) {
      const size = scene.hi.map((h, k) => h - scene.lo[k]);
      this.ctx.diagonal = Math.hypot(...size);
      const periodic = Array.isArray(scene.periodic) ? scene.periodic : [];
      this.ctx.periodicLengths = size.filter((_, k) => periodic[k]);
    }
    this.ignored = new Set(Array.isArray(scene.ignored) ? scene.ignored : []);
  }

  /** Whether parameter `spec` acts with the values shown (solver, other choices, scene). */
  acts(spec) {
    const v = this.values;
    const solver = v.solver;
    if (spec.solver && solver && !spec.solver.split(',').includes(solver)) return false;
    if (this.ignored.has(spec.name)) return false;
    return EFFECT[spec.name]?.(v) ?? true;
  }

  /**
   * Show the parameters that act (read by the solver in use, spec.solver, and not switched
   * off by another choice) and hide the others; a group left with nothing to show is hidden
   * whole.
   */
  showSolver(solver) {
    if (solver !== undefined) this.solver = solver;
    const shown = {};
    for (const spec of this.specs) {
      const ctrls = this.controllers[spec.name];
      if (!ctrls) continue;
      const on = this.acts(spec);
      for (const c of ctrls) c.show(on);
      shown[spec.group] = (shown[spec.group] ?? false) || on;
    }
    for (const [group, folder] of Object.entries(this.folders ?? {})) folder.show(shown[group] ?? true);
  }

  /** After any change of values: what is shown, the sliders' ranges, the fluid preset. */
  update() {
    if (!this.gui) return;
    this.showSolver(this.values.solver);
    this.updateRanges();
    this.updateSolverChoices();
    const fluid = matchPreset(this.server, this.server.solver);
    if (fluid !== this.view.fluid) {
      this.view.fluid = fluid;
      this.fluidCtrl?.updateDisplay();
    }
    if (this.fluidCtrl) this.fluidCtrl.domElement.title = presetHelp(fluid, this.server.solver);
  }

  /** The values set_params should carry for name = value: a density change carries the
   *  particle mass along (same ratio), so the fluid keeps its volume and gets heavier. */
  coupled(values, name, value) {
    const out = { ...values, [name]: value };
    if (name === 'rest_density' && typeof values.particle_mass === 'number' && values.rest_density > 0) {
      out.particle_mass = values.particle_mass * (value / values.rest_density);
    }
    return out;
  }

  /** Each live number's slider to the values the server accepts with the others as now. */
  updateRanges() {
    const couple = (values, name, value) => this.coupled(values, name, value);
    for (const spec of this.specs) {
      const ctrls = this.controllers[spec.name];
      if (!ctrls || !NUMBER_KINDS.includes(spec.kind)) continue;
      ctrls.forEach((c, k) => {
        const range = spec.live
          ? liveRange(spec, this.server, this.ctx, this.specs, { k: spec.kind === 'vec3' ? k : -1, couple })
          : [spec.low, spec.high];
        if (!c.hfRange || c.hfRange[0] !== range[0] || c.hfRange[1] !== range[1]) c.setRange(range[0], range[1]);
        c.domElement.title = (spec.live ? tooltip(spec, range)
          : `${tooltip(spec, range)}\nApplied by Reset (reloads the scene with it)`);
      });
    }
  }

  /** The solver choice offers the solvers this scene can switch to live: the accurate
   *  solver sums another kernel at another h, so it neither takes over nor hands over. */
  updateSolverChoices() {
    const ctrl = this.controllers.solver?.[0];
    const spec = this.specByName?.solver;
    if (!ctrl || !spec) return;
    const now = this.server.solver;
    const choices = now === 'accurate' ? ['accurate'] : spec.choices.filter((c) => c !== 'accurate');
    if (!choices.includes(now)) choices.push(now);
    if (!sameValue(choices, this.solverChoices)) {
      this.solverChoices = choices;
      ctrl.options(choices);
    }
  }

  addSpec(folder, spec) {
    const name = spec.name;
    const value = this.values[name];
    const fits = {
      float: typeof value === 'number',
      int: typeof value === 'number',
      bool: typeof value === 'boolean',
      choice: typeof value === 'string',
      vec3: Array.isArray(value) && value.length === 3 && value.every((v) => typeof v === 'number'),
    }[spec.kind];
    if (!fits) {
      console.warn(`hybridfluid: parameter ${name} (${spec.kind}) has the value ${JSON.stringify(value)}; no control`);
      return;
    }
    const ctrls = [];
    let changed;
    let finished;
    if (spec.live) {
      const throttle = new Throttle((value) => this.send(name, value), SEND_INTERVAL_MS);
      this.throttles[name] = throttle;
      changed = () => {
        this.editedAt[name] = performance.now();
        throttle.call(structuredClone(this.values[name]));
      };
      finished = () => {
        this.editedAt[name] = performance.now();
        throttle.flush(structuredClone(this.values[name]));
      };
    } else {
      // a reset-only parameter: kept here until Reset reloads the scene with it
      changed = finished = () => {
        this.resetEdited.add(name);
        if (spec.kind === 'choice' || spec.kind === 'bool') this.showSolver();
      };
    }
    const text = spec.live ? label(spec) : `${label(spec)} (on Reset)`;
    const numberRow = (where, rowName, get, set) => addNumberRow(where, rowName, {
      low: spec.low, high: spec.live ? top(spec) : spec.high, log: spec.log,
      integer: spec.kind === 'int', get, set,
    });
    if (spec.kind === 'float' || spec.kind === 'int') {
      const c = numberRow(folder, text, () => this.values[name], (v) => { this.values[name] = v; });
      ctrls.push(c.onChange(changed).onFinishChange(finished));
    } else if (spec.kind === 'bool') {
      ctrls.push(folder.add(this.values, name).name(text).onChange(finished));
    } else if (spec.kind === 'choice') {
      ctrls.push(folder.add(this.values, name, spec.choices).name(text).onChange(finished));
    } else if (spec.kind === 'vec3') {
      const sub = folder.addFolder(text);
      sub.domElement.title = tooltip(spec);
      sub.domElement.dataset.param = name;
      ['x', 'y', 'z'].forEach((axis, i) => {
        const c = numberRow(sub, axis, () => this.values[name][i],
          (v) => { this.values[name] = this.values[name].map((old, k) => (k === i ? v : old)); });
        ctrls.push(c.onChange(changed).onFinishChange(finished));
      });
    } else {
      console.warn(`hybridfluid: parameter ${name} has a kind (${spec.kind}) the panel does not know`);
      return;
    }
    for (const c of ctrls) {
      c.domElement.title = spec.live ? tooltip(spec)
        : `${tooltip(spec)}\nApplied by Reset (reloads the scene with it)`;
      c.domElement.dataset.param = name;
    }
    this.controllers[name] = ctrls;
  }

  send(name, value) {
    if (sameValue(this.server[name], value) && !this.pendingFor(name)) return;
    const all = this.coupled(this.server, name, value);
    const partial = Object.fromEntries(Object.keys(all)
      .filter((k) => k === name || !sameValue(all[k], this.server[k])).map((k) => [k, all[k]]));
    this.sendParams(partial);
  }

  sendParams(partial) {
    const id = this.actions.setParams(partial);
    if (id != null) this.pendingIds.set(id, Object.keys(partial));
    return id;
  }

  /** The fluid choice: the preset's values for the solver in use, in one set_params. */
  applyPreset(name) {
    const values = presetValues(name, this.server.solver);
    if (!Object.keys(values).length) {
      this.update(); // 'custom', or nothing for this solver: show what is in force
      return;
    }
    let all = { ...this.server };
    for (const [k, v] of Object.entries(values)) all = this.coupled(all, k, v);
    const partial = Object.fromEntries(Object.keys(all)
      .filter((k) => k in values || !sameValue(all[k], this.server[k])).map((k) => [k, all[k]]));
    const now = performance.now();
    for (const k of Object.keys(partial)) {
      this.editedAt[k] = now;
      this.values[k] = structuredClone(partial[k]);
      this.refresh(k);
    }
    this.showSolver();
    this.sendParams(partial);
  }

  pendingFor(name) {
    for (const names of this.pendingIds.values()) if (names.includes(name)) return true;
    return false;
  }

  /** The server refused a message: put the controls it touched back to the server's values. */
  refused(ref) {
    const names = this.pendingIds.get(ref);
    if (!names) return;
    this.pendingIds.delete(ref);
    for (const name of names) {
      this.throttles[name]?.forget();
      delete this.editedAt[name];
      if (name in this.server) this.values[name] = structuredClone(this.server[name]);
      this.refresh(name);
    }
    this.update();
  }

  accepted(ref) {
    this.pendingIds.delete(ref);
  }

  refresh(name) {
    for (const c of this.controllers[name] || []) c.updateDisplay();
  }

  /** A params event (any client's change) or a scene's params: show them, send nothing. */
  setParams(params, { force = false } = {}) {
    const now = performance.now();
    for (const [name, value] of Object.entries(params || {})) {
      this.server[name] = structuredClone(value);
      // someone else's value: the next edit must be sent even if it repeats our last one
      const t = this.throttles[name];
      if (t && t.sent !== undefined && !sameValue(t.sent, value)) t.sent = undefined;
      const editing = !force && (now - (this.editedAt[name] ?? -Infinity) < EDIT_HOLD_MS
        || this.resetEdited.has(name)); // an "on Reset" value waits for Reset
      if (editing || sameValue(this.values[name], value)) continue;
      this.values[name] = structuredClone(value);
      this.refresh(name);
    }
    // a live solver switch (from this page or another) shows the new solver's parameters
    this.update();
  }

  /**
   * Show `scene` (its name and particle count) in the scene controls, and the server's values
   * of the "on Reset" parameters (a refused reload keeps the old scene and its values).
   */
  showScene(scene) {
    for (const name of this.resetEdited) {
      if (name in this.server) this.values[name] = structuredClone(this.server[name]);
      this.refresh(name);
    }
    this.resetEdited.clear();
    if (!scene) return;
    this.view.scene = scene.name;
    this.view.particles = scene.particles ?? scene.n ?? this.view.particles;
    this.sceneParticles = this.view.particles;
    this.countEdited = false;
    this.sceneCtrl?.updateDisplay();
    this.countCtrl?.updateDisplay();
  }

  /** A scene event: new scene (or the same one reset), its parameters, the run state, the
   *  scene's own start values (scene_params) and those a plain reset restores (start_params:
   *  the scene as loaded, with the values a Reset kept; the parameters where not sent). */
  setScene(scene, params, running, sceneParams, startParams) {
    this.showScene(scene);
    this.useScene(scene);
    if (scene) this.loadedScene = scene.name;
    for (const t of Object.values(this.throttles)) t.forget();
    this.editedAt = {};
    if (sceneParams ?? params) this.sceneParams = structuredClone(sceneParams ?? params);
    if (startParams ?? params) this.startParams = structuredClone(startParams ?? params);
    this.setParams(params, { force: true }); // showScene has dropped the "on Reset" edits
    if (running !== undefined) this.setRunning(running);
  }

  setRunning(running) {
    this.running = !!running;
    if (this.runButton) this.runButton.textContent = this.running ? 'Pause' : 'Start';
  }

  setRecording(active) {
    this.recording = !!active;
    this.recordButton?.name(this.recording ? '■ Stop recording' : '● Record');
    this.recordButton?.domElement.classList.toggle('recording', this.recording);
  }

  setColourBy(mode) {
    if (this.view.colourBy === mode) return;
    this.view.colourBy = mode;
    this.colourCtrl?.updateDisplay();
  }

  /**
   * A page whose simulation another program steps (a notebook's `hybridfluid.viewer.show(sim)`): the run
   * buttons, Record, the scene and the particle count are that program's, so they are hidden;
   * the parameters and the view stay.
   */
  setDriven(driven) {
    this.driven = !!driven;
    const row = this.runButton?.parentElement;
    if (row) row.style.display = this.driven ? 'none' : '';
    for (const ctrl of [this.recordButton, this.sceneCtrl, this.countCtrl]) ctrl?.show(!this.driven);
  }

  /** The look shown in the look choice (the page's current one), without sending it. */
  setLook(mode) {
    if (this.view.look === mode) return;
    this.view.look = mode;
    this.lookCtrl?.updateDisplay();
  }

  /** New look options (e.g. once the page knows whether the surface can be drawn), and the
   *  look in use; nothing is sent. */
  setLookOptions(looks, current = this.view.look) {
    if (!this.lookCtrl || !Array.isArray(looks) || !looks.length) return;
    this.view.look = looks.includes(current) ? current : looks[0];
    this.lookCtrl.options(looks);
  }

  /**
   * The values to keep across a Reset: the live parameters the server has now that differ
   * from the scene's start, and the "on Reset" values edited here.
   */
  keptValues() {
    const params = {};
    for (const spec of this.specs) {
      const name = spec.name;
      if (spec.live && name in this.server && !sameValue(this.server[name], this.sceneParams[name])) {
        params[name] = structuredClone(this.server[name]);
      }
    }
    for (const name of this.resetEdited) {
      if (!sameValue(this.values[name], this.server[name])) params[name] = structuredClone(this.values[name]);
    }
    return params;
  }

  /**
   * Reset: back to the start of the scene, keeping what was set since it loaded. Values
   * changed since (live or "on Reset") or a changed particle count reload the scene with them
   * (and with the solver in use, which a live switch may have changed: an "on Reset" value is
   * for it); otherwise control reset, which restores the values the scene started with.
   */
  reset() {
    const count = this.view.particles;
    const countChanged = this.countEdited && count !== this.sceneParticles;
    const params = this.keptValues();
    // a plain reset restores the scene as loaded (start_params): a reload only when a value
    // differs from that, and then with every value that differs from the scene's own
    const start = this.startParams ?? this.sceneParams;
    const changed = [...this.resetEdited].some((n) => !sameValue(this.values[n], this.server[n]))
      || this.specs.some((s) => s.live && s.name in this.server
        && !sameValue(this.server[s.name], start[s.name]));
    if (changed || countChanged) {
      const kept = Object.keys(params).length > 0;
      if (kept && this.server.solver !== undefined) params.solver = this.server.solver;
      this.actions.loadScene(this.view.scene, count, kept ? params : null);
    } else {
      this.actions.control('reset');
    }
  }

  /** "scene defaults": reload the scene with its own values (the particle count shown). */
  sceneDefaults() {
    this.resetEdited.clear();
    this.actions.loadScene(this.view.scene, this.view.particles, null);
  }
}
