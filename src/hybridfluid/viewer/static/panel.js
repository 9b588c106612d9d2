// The control panel (lil-gui), built from the server's parameter specs (welcome.specs): no
// parameter is listed here by hand. Live specs get a control by kind, grouped by their group;
// changes are sent as set_params (slider drags throttled to ~10/s, the final value always
// sent). Incoming params/scene events update the controls without echoing them back.

import GUI from './vendor/lil-gui/lil-gui.esm.min.js';
import { COLOUR_MODES, MAX_PARTICLES } from './protocol.js';

const SEND_INTERVAL_MS = 100;   // at most ~10 set_params a second per control while dragging
const EDIT_HOLD_MS = 600;       // a control being edited ignores echoes for this long

/** Numbers for display: short, exact enough, never '1e-7' surprises in a slider box. */
export function formatNumber(x) {
  if (!Number.isFinite(x)) return String(x);
  if (x === 0) return '0';
  const a = Math.abs(x);
  if (a >= 1e5 || a < 1e-3) return x.toExponential(3).replace(/\.?0+e/, 'e');
  return String(Number(x.toPrecision(5)));
}

function label(spec, text = spec.name.replace(/_/g, ' ')) {
  return spec.unit ? `${text} (${spec.unit.replaceAll('^2', '²').replaceAll('^3', '³')})` : text;
}

// The top of a slider: the live range (live_high, where the spec declares one) is what the
// server's set_params accepts; a scene file may go up to `high`.
function top(spec) {
  return spec.live_high ?? spec.high;
}

function tooltip(spec) {
  const range = spec.kind === 'choice' ? `one of ${spec.choices.join(', ')}`
    : spec.kind === 'bool' ? 'on or off'
      : `${spec.kind === 'vec3' ? 'each component ' : ''}in [${spec.low ?? '-inf'}, ${top(spec) ?? 'inf'}]${spec.unit ? ' ' + spec.unit : ''}${spec.log ? ', log scale' : ''}`;
  return `${spec.name}: ${spec.help}\n(${range})`;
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
 * A number row: a slider over low..high (on a log10 scale when `log`) whose box shows and
 * accepts the real value. get()/set(v) read and write the real value.
 */
function addNumberRow(folder, name, { low, high, log, get, set }) {
  const logScale = log && low > 0 && high > low;
  const toU = (v) => (logScale ? Math.log10(Math.max(v, low)) : v);
  const toReal = (u) => (logScale ? 10 ** u : u);
  const uLow = low == null ? undefined : toU(low);
  const uHigh = high == null ? undefined : toU(high);
  const clamp = (v) => Math.min(high ?? Infinity, Math.max(low ?? -Infinity, v));
  const linearDecimals = low != null && high != null && high > low
    ? Math.max(0, Math.ceil(-Math.log10((high - low) / 1000))) : 6;
  let typed = null;
  const proxy = {
    get u() { return toU(get()); },
    set u(u) {
      if (typed !== null) {
        set(typed);
      } else {
        const v = toReal(u);
        set(clamp(logScale ? Number(v.toPrecision(3)) : Number(v.toFixed(linearDecimals))));
      }
    },
  };
  const ctrl = folder.add(proxy, 'u', uLow, uHigh).name(name);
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
    typed = clamp(v);
    try {
      ctrl.setValue(toU(typed));
    } finally {
      typed = null;
    }
  });
  ctrl.updateDisplay();
  return ctrl;
}

export class Panel {
  /**
   * actions: setParams(partial) -> id|null, view(mode), loadScene(name, particles|null, params?),
   * control(action), record(action), particleSize(factor).
   */
  constructor(actions) {
    this.actions = actions;
    this.gui = null;
    this.values = {};      // parameter values shown (the live ones), by name
    this.server = {};      // the last parameter values the server announced
    this.controllers = {}; // name -> [controllers]
    this.throttles = {};
    this.editedAt = {};
    this.pendingIds = new Map(); // set_params id -> names, to undo a refused change
    this.resetEdited = new Set(); // reset-only parameters edited since the scene came
    this.view = { particleSize: 1.0, colourBy: 'speed', scene: '', particles: 20000 };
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
    this.server = structuredClone(welcome.params || {});
    this.values = structuredClone(welcome.params || {});
    this.running = !!welcome.running;
    this.recording = !!welcome.recording?.active;

    const gui = new GUI({ title: 'hybridfluid', width: 330 });
    gui.domElement.id = 'panel';
    this.gui = gui;

    // --- simulation: run controls, scene, particle count
    const sim = gui.addFolder('simulation');
    const buttons = {
      toggle: () => this.actions.control(this.running ? 'pause' : 'start'),
      step: () => this.actions.control('step'),
      reset: () => this.reset(),
      record: () => this.actions.record(this.recording ? 'stop' : 'start'),
    };
    this.runButton = sim.add(buttons, 'toggle').name(this.running ? 'Pause' : 'Start');
    this.runButton.domElement.title = 'Start or pause the simulation';
    sim.add(buttons, 'step').name('Step').domElement.title = 'Advance one displayed frame (substeps steps)';
    sim.add(buttons, 'reset').name('Reset').domElement.title =
      'Back to the start of the scene; a changed particle count is applied here (reloads the scene)';
    this.recordButton = sim.add(buttons, 'record');
    this.recordButton.domElement.dataset.action = 'record';
    this.recordButton.domElement.title = 'Record a session file (the run since its last reset, '
      + 'then every change you make) to replay it headless, at any particle count: '
      + 'hybridfluid replay FILE --particles N --out DIR';
    this.setRecording(this.recording);
    const scenes = (welcome.scenes || []).map((s) => (typeof s === 'string' ? s : s.name));
    this.view.scene = welcome.scene?.name ?? scenes[0] ?? '';
    this.view.particles = welcome.scene?.particles ?? welcome.scene?.n ?? 20000;
    this.sceneParticles = this.view.particles;
    this.countEdited = false;
    if (scenes.length) {
      const options = scenes.includes(this.view.scene) ? scenes : [this.view.scene, ...scenes];
      this.sceneCtrl = sim.add(this.view, 'scene', options).name('scene').onChange((name) => {
        this.actions.loadScene(name, this.countEdited ? this.view.particles : null);
      });
      const described = (welcome.scenes || []).filter((s) => typeof s === 'object' && s.description);
      this.sceneCtrl.domElement.title = described.length
        ? described.map((s) => `${s.name}: ${s.description}`).join('\n') : 'Load a built-in scene';
    }
    this.countCtrl = sim.add(this.view, 'particles').step(1).name('particles (on Reset)')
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

    // --- view (this page only, except colour by, which the server colours frames by)
    const view = gui.addFolder('view');
    view.add(this.view, 'particleSize', 0.2, 3, 0.05).name('particle size (× spacing)')
      .onChange((v) => this.actions.particleSize(v))
      .domElement.title = 'Drawn sphere diameter as a multiple of the particle spacing';
    this.colourCtrl = view.add(this.view, 'colourBy', COLOUR_MODES).name('colour by')
      .onChange((mode) => this.actions.view(mode));
    this.colourCtrl.domElement.title = 'What the colours show (the legend gives the range)';

    // --- parameters, from the specs (the reset-only ones marked "on Reset": Reset applies
    // them, reloading the scene)
    const folders = {};
    for (const spec of this.specs) {
      if (!(spec.name in this.values)) continue;
      const folder = folders[spec.group] ??= gui.addFolder(spec.group);
      this.addSpec(folder, spec);
    }
    for (const [group, folder] of Object.entries(folders)) {
      if (['pointer', 'walls', 'time'].includes(group)) folder.close();
    }
    this.folders = folders;
    this.showSolver(this.values.solver);
    return gui;
  }

  /**
   * Show the parameters the solver in use reads (spec.solver '' or a list naming `solver`) and
   * hide the others; a group left with nothing to show is hidden whole.
   */
  showSolver(solver) {
    this.solver = solver;
    const shown = {};
    for (const spec of this.specs) {
      const ctrls = this.controllers[spec.name];
      if (!ctrls) continue;
      const on = !spec.solver || !solver || spec.solver.split(',').includes(solver);
      for (const c of ctrls) c.show(on);
      shown[spec.group] = (shown[spec.group] ?? false) || on;
    }
    for (const [group, folder] of Object.entries(this.folders ?? {})) folder.show(shown[group] ?? true);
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
      changed = finished = () => { this.resetEdited.add(name); };
    }
    const text = spec.live ? label(spec) : `${label(spec)} (on Reset)`;
    if (spec.kind === 'float') {
      const c = addNumberRow(folder, text, {
        low: spec.low, high: top(spec), log: spec.log,
        get: () => this.values[name], set: (v) => { this.values[name] = v; },
      });
      ctrls.push(c.onChange(changed).onFinishChange(finished));
    } else if (spec.kind === 'int') {
      const c = folder.add(this.values, name, spec.low ?? undefined, top(spec) ?? undefined, 1)
        .name(text);
      ctrls.push(c.onChange(changed).onFinishChange(finished));
    } else if (spec.kind === 'bool') {
      ctrls.push(folder.add(this.values, name).name(text).onChange(finished));
    } else if (spec.kind === 'choice') {
      ctrls.push(folder.add(this.values, name, spec.choices).name(text).onChange(finished));
    } else if (spec.kind === 'vec3') {
      const sub = folder.addFolder(text);
      sub.domElement.title = tooltip(spec);
      ['x', 'y', 'z'].forEach((axis, i) => {
        const c = addNumberRow(sub, axis, {
          low: spec.low, high: top(spec), log: spec.log,
          get: () => this.values[name][i],
          set: (v) => { this.values[name] = this.values[name].map((old, k) => (k === i ? v : old)); },
        });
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
    const id = this.actions.setParams({ [name]: value });
    if (id != null) this.pendingIds.set(id, [name]);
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
    // a live solver switch (from this page or another): show the new solver's parameters
    const solver = this.server.solver;
    if (this.folders && solver !== undefined && solver !== this.solver) this.showSolver(solver);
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

  /** A scene event: new scene, its parameters, the run state. */
  setScene(scene, params, running) {
    this.showScene(scene);
    for (const t of Object.values(this.throttles)) t.forget();
    this.editedAt = {};
    this.setParams(params, { force: true }); // showScene has dropped the "on Reset" edits
    if (params && 'solver' in params && params.solver !== this.solver) this.showSolver(params.solver);
    if (running !== undefined) this.setRunning(running);
  }

  setRunning(running) {
    this.running = !!running;
    this.runButton?.name(this.running ? 'Pause' : 'Start');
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
   * Reset: a changed particle count or "on Reset" parameter reloads the scene with them (and
   * with the solver in use, which a live switch may have changed: an "on Reset" value is for
   * it); otherwise control reset.
   */
  reset() {
    const count = this.view.particles;
    const countChanged = this.countEdited && count !== this.sceneParticles;
    const params = {};
    for (const name of this.resetEdited) {
      if (!sameValue(this.values[name], this.server[name])) params[name] = structuredClone(this.values[name]);
    }
    if (Object.keys(params).length) {
      if (this.server.solver !== undefined) params.solver = this.server.solver;
      this.actions.loadScene(this.view.scene, countChanged ? count : null, params);
    } else if (countChanged) {
      this.actions.loadScene(this.view.scene, count);
    } else {
      this.actions.control('reset');
    }
  }
}
