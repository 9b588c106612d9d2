// The 3D view: the particles, the box's 12 edges (dashed where a periodic axis leaves the box
// open), the scene's obstacles as lit grey solids, a floor grid, the pointer marker, and orbit
// controls. Two looks draw the particles (FluidView.looks): 'particles', every particle in one
// THREE.Points draw call with a sphere-impostor shader coloured by speed, density or
// pressure; 'surface', a water surface by screen-space fluid rendering (surface.js).

import * as THREE from './vendor/three/three.module.js';
import { OrbitControls } from './vendor/three/OrbitControls.js';
import { lut } from './colormap.js';
import { SurfacePipeline, surfaceSupport, PASSES } from './surface.js';

const VERTEX = /* glsl */ `
attribute float colour;
uniform float uRadius;          // particle radius, m
uniform float uViewportHeight;  // drawing buffer height, px
uniform sampler2D uLut;         // 256 x 1 colormap
flat varying vec3 vColour;  // one value per point: no interpolation
void main() {
  vec4 mv = modelViewMatrix * vec4(position, 1.0);
  gl_Position = projectionMatrix * mv;
  // diameter on screen: 2 r * (H / 2) * P[1][1] / depth
  gl_PointSize = max(uRadius * projectionMatrix[1][1] * uViewportHeight / max(-mv.z, 1e-6), 1.5);
  vColour = texture2D(uLut, vec2(clamp(colour, 0.0, 1.0) * (255.0 / 256.0) + 0.5 / 256.0, 0.5)).rgb;
}
`;

const FRAGMENT = /* glsl */ `
uniform vec3 uLightDir;  // view space, unit
uniform vec3 uHalfDir;   // halfway between the light and the viewer, unit
flat varying vec3 vColour;  // one value per point: no interpolation
void main() {
  vec2 c = gl_PointCoord * 2.0 - 1.0;
  float r2 = dot(c, c);
  if (r2 > 1.0) discard;
  vec3 n = vec3(c.x, -c.y, sqrt(1.0 - r2));   // the implied sphere's normal (view space)
  float diffuse = max(dot(n, uLightDir), 0.0);
  float s = max(dot(n, uHalfDir), 0.0);        // Blinn-Phong, exponent 32 by squaring
  s *= s; s *= s; s *= s; s *= s; s *= s;
  gl_FragColor = vec4(vColour * (0.22 + 0.78 * diffuse) + 0.4 * s, 1.0);
}
`;

/**
 * The WebGL renderer's name and whether it runs in software (SwiftShader, llvmpipe...),
 * from a throwaway context: {software, name}.
 */
function rendererInfo() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    if (!gl) return { software: false, name: 'no WebGL2' };
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    gl.getExtension('WEBGL_lose_context')?.loseContext();
    return { software: /swiftshader|llvmpipe|softpipe|software/i.test(name), name };
  } catch {
    return { software: false, name: 'unknown' };
  }
}

/** The looks, the default first where the machine allows it. */
export const LOOKS = ['surface', 'particles'];
// The surface look is the default on hardware WebGL while its frames take at most this long
// (each synchronised by a pixel read; the median of the first PROBE_FRAMES that have
// particles): 30 fps leaves the simulation and the page's other work their share of a frame.
const SURFACE_BUDGET_MS = 1000 / 30;
const PROBE_FRAMES = 8;
// The surface's spheres are larger than the beads (radius 0.5 spacing): neighbours overlap
// into one sheet before the filter smooths it.
const SURFACE_SPHERE = 1.5;

const LIGHT = new THREE.Vector3(0.45, 0.75, 0.5).normalize(); // view space: upper right, front
const BOX_COLOUR = 0x9aa7b8;
const OBSTACLE_COLOUR = 0x8a9099; // a neutral grey
const OBSTACLE_OPACITY = 0.85;

/**
 * The box's 12 edges as two lists of segments (flat xyz pairs): an edge is solid where both
 * faces it joins are walls, dashed where one of them is a periodic (open, wrapping) face.
 */
function boxEdges(lo, hi, periodic) {
  const solid = [];
  const dashed = [];
  for (let axis = 0; axis < 3; axis++) {
    const [i, j] = [(axis + 1) % 3, (axis + 2) % 3]; // the two axes the edge sits at a face of
    for (const a of [lo[i], hi[i]]) {
      for (const b of [lo[j], hi[j]]) {
        const p = [0, 0, 0];
        const q = [0, 0, 0];
        p[axis] = lo[axis]; q[axis] = hi[axis];
        p[i] = q[i] = a;
        p[j] = q[j] = b;
        (periodic[i] || periodic[j] ? dashed : solid).push(...p, ...q);
      }
    }
  }
  return { solid, dashed };
}

export class FluidView {
  constructor(container) {
    this.container = container;
    // MSAA smooths the box's lines on a GPU; a software renderer (SwiftShader, as in the
    // headless tests) pays for it on every fragment, so it is left off there
    const info = rendererInfo();
    this.software = info.software;
    this.rendererName = info.name;
    this.renderer = new THREE.WebGLRenderer({
      antialias: !this.software,
      powerPreference: 'high-performance',
    });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setSize(window.innerWidth, window.innerHeight);
    this.renderer.setClearColor(0x0d1117, 1);
    this.canvas = this.renderer.domElement;
    this.canvas.id = 'view';
    container.appendChild(this.canvas);

    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(40, window.innerWidth / window.innerHeight, 0.01, 100);
    this.camera.position.set(0, 1, 3);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.enableDamping = true;
    this.controls.dampingFactor = 0.15;
    this.controls.addEventListener('change', () => { this.dirty = true; });

    this.spacing = 0.02;
    this.sizeFactor = 1.0;
    this.capacity = 0;
    this.n = 0;
    this.colourMode = null;
    this.luts = {};
    this.framedBox = null;
    this.dirty = true;
    this.requestedInset = 0;
    this.viewInset = 0;

    this.material = new THREE.ShaderMaterial({
      vertexShader: VERTEX,
      fragmentShader: FRAGMENT,
      uniforms: {
        uRadius: { value: 0.01 },
        uViewportHeight: { value: this.canvas.height },
        uLut: { value: null },
        uLightDir: { value: LIGHT.clone() },
        uHalfDir: { value: LIGHT.clone().add(new THREE.Vector3(0, 0, 1)).normalize() },
      },
    });
    this.setColourMode('plain');
    this.geometry = null;
    this.points = null;
    this.ensureCapacity(1024);

    this.boxLines = null;
    this.periodic = [false, false, false];
    // the obstacles (setObstacles): meshes in one group, lit by a light that moves with the
    // camera, from the same view-space direction as the particles' shading
    this.obstacles = new THREE.Group();
    this.obstacles.name = 'obstacles';
    this.scene.add(this.obstacles);
    this.obstacleList = [];
    this.renderer.localClippingEnabled = true; // obstacles are cut to the box
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.35));
    const sun = new THREE.DirectionalLight(0xffffff, 2.6);
    sun.position.copy(LIGHT);
    this.camera.add(sun, sun.target); // camera space: the target at the camera's origin
    this.scene.add(this.camera);
    this.floor = new THREE.Group();
    this.scene.add(this.floor);
    // the marker is drawn after the particles or the water, over their depth
    this.overlay = new THREE.Scene();
    this.marker = this.makeMarker();
    this.overlay.add(this.marker);

    this.surface = null;
    // called with (look, reason) whenever the look changes after the start (setLook, or the
    // hardware default's probe falling back to particles): for the panel's look control
    this.onLookChange = null;
    this.setupLooks();
    // the newest view, for the pages' test hooks and the benchmark: import('./render.js')
    FluidView.current = this;
    window.addEventListener('resize', () => this.resize());
    this.resize();
  }

  // --- looks --------------------------------------------------------------------------------

  /**
   * The looks this browser can draw (this.looks), the one to start with (this.look) and why
   * (this.lookReason): `?look=NAME` in the page's address if it names one; else the surface
   * on hardware WebGL (checked on its first frames: see tick), particles on software WebGL.
   */
  setupLooks() {
    const support = surfaceSupport(this.renderer);
    if (support.type) {
      this.surface = new SurfacePipeline(this.renderer, {
        type: support.type,
        // a software renderer pays per fragment: a quarter of the pixels for the water's passes
        scale: this.software ? 0.5 : 1.0,
      });
    }
    this.looks = this.surface ? LOOKS.slice() : ['particles'];
    this.probe = null; // {times: [ms...]} while the default surface look is being measured
    let asked = null;
    try {
      asked = new URLSearchParams(window.location.search).get('look');
    } catch {
      asked = null;
    }
    const where = `WebGL: ${this.rendererName}`;
    if (asked && this.looks.includes(asked)) {
      this.look = asked;
      this.lookReason = `${asked}: asked for by the page's address (?look=${asked}; ${where})`;
    } else if (!this.surface) {
      this.look = 'particles';
      this.lookReason = `particles: the water surface cannot be drawn here (${support.why}; ${where})`;
    } else if (this.software) {
      this.look = 'particles';
      this.lookReason = `particles: WebGL runs in software here (${this.rendererName}), where the `
        + 'water surface is too slow for live play; choose the surface look to see it anyway';
    } else {
      this.look = 'surface';
      this.lookReason = `surface: hardware WebGL (${this.rendererName}); measuring its frames`;
      this.startProbe();
    }
    this.defaultReason = this.lookReason;
    this.chosen = false;
    if (asked && !this.looks.includes(asked)) {
      console.warn(`hybridfluid: ?look=${asked} is not one of ${this.looks.join(', ')};`, this.lookReason);
    }
    this.dirty = true;
  }

  /**
   * Switch to the look `name` (one of this.looks); returns whether it is now the look. An
   * unknown name changes nothing and returns false. The reason says it was chosen.
   */
  setLook(name) {
    if (!this.looks.includes(name)) return false;
    this.probe = null; // a chosen look is kept
    if (name !== this.look || !this.chosen) {
      this.lookReason = `${name}: chosen (the default: ${this.defaultReason})`;
    }
    this.chosen = true;
    this.look = name;
    this.applyLook();
    return true;
  }

  applyLook() {
    this.dirty = true; // tick() draws the look that is set
    this.onLookChange?.(this.look, this.lookReason);
  }

  /**
   * Switch to the surface and time its next PROBE_FRAMES frames that have particles (the
   * default look on hardware WebGL starts so): it stays if their median fits
   * SURFACE_BUDGET_MS, else the look becomes particles; lookReason says which, and the time.
   */
  startProbe() {
    if (!this.surface) return;
    this.look = 'surface';
    this.probe = { times: [] };
    this.applyLook();
  }

  probeFrame(ms) {
    if (this.n === 0) return;
    this.probe.times.push(ms);
    if (this.probe.times.length < PROBE_FRAMES) return;
    const sorted = this.probe.times.slice().sort((a, b) => a - b);
    const median = sorted[sorted.length >> 1];
    const what = `${median.toFixed(1)} ms a frame at ${this.n} particles`;
    this.probe = null;
    if (median <= SURFACE_BUDGET_MS) {
      this.lookReason = `surface: WebGL (${this.rendererName}) draws the water in ${what}`;
    } else {
      this.look = 'particles';
      this.lookReason = `particles: the water surface took ${what} on ${this.rendererName}, `
        + `over the ${SURFACE_BUDGET_MS.toFixed(0)} ms budget; choose the surface look to see it anyway`;
    }
    this.defaultReason = this.lookReason;
    this.applyLook();
  }

  /**
   * Time `frames` forced draws of the current look, each finished (sync) before the next:
   * {look, frames, ms (median of whole frames), passes: {name: median ms}} (passes for the
   * surface only). For the benchmark (benchmarks/bench_look.py).
   */
  profile(frames = 10) {
    const whole = [];
    const passes = Object.fromEntries(PASSES.map((p) => [p, []]));
    const median = (xs) => xs.slice().sort((a, b) => a - b)[xs.length >> 1];
    if (this.surface) this.surface.profiling = this.look === 'surface';
    try {
      for (let i = 0; i < frames; i++) {
        this.sync();
        const start = performance.now();
        this.tick(true);
        this.sync();
        whole.push(performance.now() - start);
        if (this.look === 'surface') for (const p of PASSES) passes[p].push(this.surface.times[p]);
      }
    } finally {
      if (this.surface) this.surface.profiling = false;
    }
    const result = { look: this.look, frames, ms: median(whole) };
    if (this.look === 'surface') {
      result.passes = Object.fromEntries(PASSES.map((p) => [p, median(passes[p])]));
    }
    return result;
  }

  // --- particles ---------------------------------------------------------------------------

  /** Preallocated arrays the frame decoder writes into; reallocated only when n grows. */
  ensureCapacity(n) {
    if (n <= this.capacity) return;
    const capacity = Math.max(n, 1024);
    const geometry = new THREE.BufferGeometry();
    this.positions = new Float32Array(3 * capacity);
    this.colours = new Float32Array(capacity);
    this.sprayFlags = new Float32Array(capacity); // the surface look's drops (markSpray)
    const spray = new THREE.BufferAttribute(this.sprayFlags, 1).setUsage(THREE.DynamicDrawUsage);
    geometry.setAttribute('spray', spray);
    this.sprayStale = true;
    const pos = new THREE.BufferAttribute(this.positions, 3).setUsage(THREE.DynamicDrawUsage);
    const col = new THREE.BufferAttribute(this.colours, 1).setUsage(THREE.DynamicDrawUsage);
    geometry.setAttribute('position', pos);
    geometry.setAttribute('colour', col);
    geometry.setDrawRange(0, 0);
    if (this.points) {
      this.scene.remove(this.points);
      this.geometry.dispose();
    }
    this.geometry = geometry;
    this.points = new THREE.Points(geometry, this.material);
    this.points.frustumCulled = false; // positions change every frame
    this.scene.add(this.points);
    this.capacity = capacity;
  }

  /** After the decoder filled positions/colours with n particles. */
  particlesUpdated(n, colourMode) {
    this.n = n;
    const pos = this.geometry.getAttribute('position');
    const col = this.geometry.getAttribute('colour');
    pos.clearUpdateRanges();
    pos.addUpdateRange(0, 3 * n);
    pos.needsUpdate = true;
    col.clearUpdateRanges();
    col.addUpdateRange(0, n);
    col.needsUpdate = true;
    this.geometry.setDrawRange(0, n);
    this.sprayStale = true; // found again before the surface look draws these positions
    this.setColourMode(colourMode);
    this.dirty = true;
  }

  setColourMode(mode) {
    if (mode === this.colourMode) return;
    if (!this.luts[mode]) {
      const tex = new THREE.DataTexture(lut(mode), 256, 1, THREE.RGBAFormat);
      tex.magFilter = THREE.LinearFilter;
      tex.minFilter = THREE.LinearFilter;
      tex.needsUpdate = true;
      this.luts[mode] = tex;
    }
    this.material.uniforms.uLut.value = this.luts[mode];
    this.colourMode = mode;
    this.dirty = true;
  }

  setParticleSize(factor) {
    this.sizeFactor = factor;
    this.updateRadius();
  }

  updateRadius() {
    this.material.uniforms.uRadius.value = 0.5 * this.spacing * this.sizeFactor;
    if (this.surface) this.surface.sphereRadius = 0.5 * SURFACE_SPHERE * this.spacing * this.sizeFactor;
    this.dirty = true;
  }

  // --- the box, floor and camera -----------------------------------------------------------

  /**
   * A scene (welcome.scene / scene event): the box {lo, hi}, the particle spacing, and the
   * periodic axes [x, y, z] (booleans: the faces across those axes are drawn dashed).
   */
  setBox(lo, hi, spacing, periodic = [false, false, false]) {
    if (spacing > 0) this.spacing = spacing;
    this.updateRadius();
    this.periodic = [0, 1, 2].map((k) => !!periodic?.[k]);
    const key = JSON.stringify([lo, hi]);
    const size = new THREE.Vector3(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    if (this.boxLines) {
      this.scene.remove(this.boxLines);
      for (const child of this.boxLines.children) {
        child.geometry.dispose();
        child.material.dispose();
      }
    }
    this.boxLines = new THREE.Group();
    this.boxLines.name = 'box';
    const { solid, dashed } = boxEdges(lo, hi, this.periodic);
    if (solid.length) {
      const geometry = new THREE.BufferGeometry();
      geometry.setAttribute('position', new THREE.Float32BufferAttribute(solid, 3));
      const lines = new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: BOX_COLOUR }));
      lines.name = 'walls';
      this.boxLines.add(lines);
    }
    if (dashed.length) {
      const geometry = new THREE.BufferGeometry();
      geometry.setAttribute('position', new THREE.Float32BufferAttribute(dashed, 3));
      const dash = Math.max(size.x, size.y, size.z) / 60;
      const lines = new THREE.LineSegments(geometry, new THREE.LineDashedMaterial({
        color: 0x6fb7d6, dashSize: dash, gapSize: 0.8 * dash,
      }));
      lines.computeLineDistances();
      lines.name = 'periodic';
      this.boxLines.add(lines);
    }
    this.scene.add(this.boxLines);
    if (this.surface) this.surface.length = Math.max(size.x, size.y, size.z);
    this.box = { lo: lo.slice(), hi: hi.slice(), spacing: this.spacing };
    this.sprayStale = true;
    // the obstacles are cut where they leave the box (they are solid inside it only)
    this.clipPlanes = [0, 1, 2].flatMap((k) => {
      const n = [0, 0, 0];
      n[k] = 1;
      const m = [0, 0, 0];
      m[k] = -1;
      return [
        new THREE.Plane(new THREE.Vector3(...n), -lo[k]), // keeps x_k >= lo_k
        new THREE.Plane(new THREE.Vector3(...m), hi[k]), //  keeps x_k <= hi_k
      ];
    });
    for (const mesh of this.obstacles.children) mesh.material.clippingPlanes = this.clipPlanes;

    for (const child of this.floor.children) {
      child.geometry?.dispose();
      child.material?.dispose();
    }
    this.floor.clear();
    const extent = 3 * Math.max(size.x, size.z, size.y);
    const divisions = 30;
    const grid = new THREE.GridHelper(extent, divisions, 0x3a4658, 0x232b36);
    grid.position.set(centre.x, lo[1] - 1e-4 * extent, centre.z);
    this.floor.add(grid);
    // the box's own footprint, a little lighter
    const foot = new THREE.Mesh(
      new THREE.PlaneGeometry(size.x, size.z),
      new THREE.MeshBasicMaterial({ color: 0x1e2631 }),
    );
    foot.rotation.x = -Math.PI / 2;
    foot.position.set(centre.x, lo[1] - 1e-3 * extent, centre.z);
    this.floor.add(foot);
    // (no full-screen ground plane: in software WebGL its fill costs as much as the fluid)

    if (this.framedBox !== key) {
      this.frame(centre, size);
      this.framedBox = key;
    }
    this.dirty = true;
  }

  /**
   * The scene's obstacles (welcome.scene.obstacles / scene event): [{shape: 'box', lo, hi} |
   * {shape: 'sphere', center, radius}], m. Replaces the ones drawn before; each is one lit,
   * slightly transparent grey mesh (BoxGeometry / SphereGeometry), cut to the box.
   */
  setObstacles(obstacles) {
    for (const mesh of this.obstacles.children) {
      mesh.geometry.dispose();
      mesh.material.dispose();
    }
    this.obstacles.clear();
    this.obstacleList = [];
    for (const ob of obstacles || []) {
      let geometry;
      let centre;
      if (ob.shape === 'box') {
        geometry = new THREE.BoxGeometry(ob.hi[0] - ob.lo[0], ob.hi[1] - ob.lo[1], ob.hi[2] - ob.lo[2]);
        centre = [0, 1, 2].map((k) => (ob.lo[k] + ob.hi[k]) / 2);
      } else if (ob.shape === 'sphere') {
        geometry = new THREE.SphereGeometry(ob.radius, 48, 32);
        centre = ob.center;
      } else {
        console.warn('hybridfluid: an obstacle of unknown shape is not drawn:', ob.shape);
        continue;
      }
      const material = new THREE.MeshLambertMaterial({
        color: OBSTACLE_COLOUR,
        transparent: true,
        opacity: OBSTACLE_OPACITY,
        clippingPlanes: this.clipPlanes ?? null,
      });
      const mesh = new THREE.Mesh(geometry, material);
      mesh.position.set(centre[0], centre[1], centre[2]);
      mesh.name = `obstacle ${this.obstacleList.length} (${ob.shape})`;
      mesh.userData.obstacle = ob;
      this.obstacles.add(mesh);
      this.obstacleList.push(ob);
    }
    this.dirty = true;
  }

  /** What the view draws of the scene besides the particles (for the pages' test hooks). */
  describeScene() {
    const meshes = this.obstacles.children.map((mesh) => {
      const p = mesh.geometry.parameters;
      const box = new THREE.Box3().setFromObject(mesh);
      return {
        name: mesh.name,
        geometry: mesh.geometry.type,
        parameters: mesh.geometry.type === 'SphereGeometry'
          ? { radius: p.radius } : { width: p.width, height: p.height, depth: p.depth },
        position: mesh.position.toArray(),
        bounds: { min: box.min.toArray(), max: box.max.toArray() },
        colour: mesh.material.color.getHex(),
        opacity: mesh.material.opacity,
        lit: !!mesh.material.isMeshLambertMaterial,
        visible: mesh.visible && this.obstacles.visible,
        inScene: this.scene.getObjectById(mesh.id) === mesh,
      };
    });
    const lines = (this.boxLines?.children ?? []).map((l) => ({
      name: l.name,
      dashed: !!l.material.isLineDashedMaterial,
      segments: l.geometry.getAttribute('position').count / 2,
    }));
    return { obstacles: meshes, box: lines, periodic: this.periodic.slice() };
  }

  /** Put the camera where the whole box fits the free part of the view, seen from the front. */
  frame(centre, size) {
    const dir = new THREE.Vector3(0.3, 0.45, 1.0).normalize(); // centre -> camera
    const r = 0.5 * size.length();
    const dist = Math.max(this.fitDistance(size, dir), 1.2 * r);
    this.camera.position.copy(centre).addScaledVector(dir, dist);
    this.camera.near = dist / 200;
    this.camera.far = dist * 30;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.minDistance = 0.05 * r;
    this.controls.maxDistance = 15 * dist;
    this.controls.update();
  }

  /**
   * The nearest distance from a box's centre along the unit vector `dir` (centre -> camera)
   * at which every corner of a box of `size` lies inside the frustum's free part (the window
   * less the panel's inset), with a margin of 0.9 of the half-angles. The view's own framing
   * and camera.js's preset views both place the camera so.
   */
  fitDistance(size, dir) {
    const vfov = THREE.MathUtils.degToRad(this.camera.fov);
    const freeAspect = (window.innerWidth - (this.viewInset ?? 0)) / window.innerHeight;
    const margin = 0.9; // of the half-angles
    const tv = Math.tan(vfov / 2) * margin;
    const th = Math.tan(vfov / 2) * freeAspect * margin;
    // a view from (nearly) straight above keeps -z as the screen's up
    const worldUp = Math.abs(dir.y) > 0.99
      ? new THREE.Vector3(0, 0, -1) : new THREE.Vector3(0, 1, 0);
    const right = new THREE.Vector3().crossVectors(worldUp, dir).normalize();
    const up = new THREE.Vector3().crossVectors(dir, right);
    let dist = 0;
    for (let i = 0; i < 8; i++) {
      const v = new THREE.Vector3(
        (i & 1 ? 0.5 : -0.5) * size.x, (i & 2 ? 0.5 : -0.5) * size.y, (i & 4 ? 0.5 : -0.5) * size.z);
      const cz = v.dot(dir);
      dist = Math.max(dist, cz + Math.abs(v.dot(right)) / th, cz + Math.abs(v.dot(up)) / tv);
    }
    return dist;
  }

  /**
   * Keep the picture's centre in the part of the window the panel leaves free: `inset` px
   * on the right are covered (the projection is shifted with a view offset, which the
   * ray casting and unprojection take into account through the projection matrix).
   */
  setInset(inset) {
    this.requestedInset = inset;
    this.resize();
  }

  resize() {
    const w = window.innerWidth;
    const h = window.innerHeight;
    this.renderer.setSize(w, h);
    // shift only where the window is wide enough for the panel to leave a real view
    const inset = w > 2.2 * (this.requestedInset || 0) ? this.requestedInset || 0 : 0;
    this.viewInset = inset;
    if (inset > 0) {
      this.camera.aspect = (w + inset) / h;
      this.camera.setViewOffset(w + inset, h, inset, 0, w, h);
    } else {
      this.camera.aspect = w / h;
      this.camera.clearViewOffset();
    }
    this.camera.updateProjectionMatrix();
    this.material.uniforms.uViewportHeight.value = this.canvas.height;
    this.surface?.setSize(this.canvas.width, this.canvas.height);
    this.dirty = true;
  }

  // --- pointer ------------------------------------------------------------------------------

  makeMarker() {
    const group = new THREE.Group();
    const core = new THREE.Mesh(
      new THREE.SphereGeometry(1, 16, 12),
      new THREE.MeshBasicMaterial({ color: 0xffa030, depthTest: false, transparent: true, opacity: 0.95 }),
    );
    core.renderOrder = 10;
    const halo = new THREE.Mesh(
      new THREE.SphereGeometry(1, 24, 16),
      new THREE.MeshBasicMaterial({ color: 0xffb050, transparent: true, opacity: 0.18, depthWrite: false }),
    );
    halo.renderOrder = 9;
    group.add(core, halo);
    group.userData = { core, halo };
    group.visible = false;
    return group;
  }

  /** Show the marker at `point` (Vector3) with the pointer radius `radius`; null hides it. */
  showMarker(point, radius) {
    if (!point) {
      if (this.marker.visible) this.dirty = true;
      this.marker.visible = false;
      return;
    }
    const { core, halo } = this.marker.userData;
    core.scale.setScalar(Math.max(0.6 * this.spacing, 0.15 * radius));
    halo.scale.setScalar(radius);
    this.marker.position.copy(point);
    this.marker.visible = true;
    this.dirty = true;
  }

  /** The camera ray through client coordinates: {origin, direction} (Vector3s, unit). */
  rayAt(clientX, clientY) {
    const rect = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(
      ((clientX - rect.left) / rect.width) * 2 - 1,
      -((clientY - rect.top) / rect.height) * 2 + 1,
    );
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, this.camera);
    return { origin: ray.ray.origin.clone(), direction: ray.ray.direction.clone().normalize(), ndc };
  }

  /**
   * The first particle along the ray within `radius` of it (the server's pointer_hit rule):
   * the point on the ray at that particle's ray parameter, or null.
   */
  hitTest(origin, direction, radius) {
    const p = this.positions;
    const ox = origin.x, oy = origin.y, oz = origin.z;
    const dx = direction.x, dy = direction.y, dz = direction.z;
    const r2 = radius * radius;
    let best = Infinity;
    for (let i = 0, j = 0; i < this.n; i++, j += 3) {
      const wx = p[j] - ox, wy = p[j + 1] - oy, wz = p[j + 2] - oz;
      const t = wx * dx + wy * dy + wz * dz;
      if (t < 0 || t >= best) continue;
      if (wx * wx + wy * wy + wz * wz - t * t < r2) best = t;
    }
    if (best === Infinity) return null;
    return origin.clone().addScaledVector(direction, best);
  }

  /** World point -> client coordinates {x, y} (and NDC depth z). */
  toClient(x, y, z) {
    const v = new THREE.Vector3(x, y, z).project(this.camera);
    const rect = this.canvas.getBoundingClientRect();
    return {
      x: rect.left + ((v.x + 1) / 2) * rect.width,
      y: rect.top + ((1 - v.y) / 2) * rect.height,
      z: v.z,
    };
  }

  /** Client coordinates at NDC depth `ndcZ` -> world point (Vector3). */
  unprojectClient(clientX, clientY, ndcZ) {
    const rect = this.canvas.getBoundingClientRect();
    return new THREE.Vector3(
      ((clientX - rect.left) / rect.width) * 2 - 1,
      -((clientY - rect.top) / rect.height) * 2 + 1,
      ndcZ,
    ).unproject(this.camera);
  }

  // --- drawing ------------------------------------------------------------------------------

  /** Called every animation frame; draws only when something changed. Returns whether it drew. */
  /**
   * Wait until the GPU has drawn all that was asked (a one-pixel read of the screen: Chromium's
   * gl.finish() does not wait for its GPU process).
   */
  sync() {
    const gl = this.renderer.getContext();
    this.renderer.setRenderTarget(null);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, this.syncPixel ??= new Uint8Array(4));
  }

  tick(force = false) {
    if (this.controls.update()) this.dirty = true;
    if (!this.dirty && !force) return false;
    const renderer = this.renderer;
    const probing = this.probe && this.look === 'surface';
    let start = 0;
    if (probing) {
      this.sync();
      start = performance.now();
    }
    if (this.look === 'surface') {
      if (this.sprayStale && this.box) {
        this.surface.markSpray(this.positions, this.n, this.sprayFlags, this.box);
        const attr = this.geometry.getAttribute('spray');
        attr.clearUpdateRanges();
        attr.addUpdateRange(0, this.n);
        attr.needsUpdate = true;
        this.sprayStale = false;
      }
      this.points.visible = false;
      this.surface.render({
        scene: this.scene,
        camera: this.camera,
        geometry: this.geometry,
        light: this.material.uniforms.uLightDir.value,
      });
      this.points.visible = true;
    } else {
      renderer.render(this.scene, this.camera);
    }
    if (this.marker.visible) {
      const autoClear = renderer.autoClear;
      renderer.autoClear = false; // over the picture and its depth
      renderer.render(this.overlay, this.camera);
      renderer.autoClear = autoClear;
    }
    if (probing) {
      this.sync();
      this.probeFrame(performance.now() - start);
    }
    this.dirty = false;
    return true;
  }

  /**
   * The surface look's targets read back (tests): name 'depth' (the spheres' depth as drawn)
   * or 'smoothed' (after the filter) or 'thickness', at the targets' resolution: {width,
   * height, data: Float32Array} (eye distance in m, 0 where there is no water; row 0 at the
   * bottom).
   */
  readSurface(name) {
    if (!this.surface) throw new Error('the surface look is not available here');
    return this.surface.read(name);
  }
}
