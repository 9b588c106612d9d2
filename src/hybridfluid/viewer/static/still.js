// Offline stills for `hybridfluid render`: the live viewer's FluidView (render.js) without the
// server, the panel or the pointer. Python (hybridfluid/render.py) opens render.html in
// headless Chromium, calls hfStill.setup() once with the box and the camera, then for every
// frame hfStill.draw() with the positions and the colour values, and screenshots the page.

import * as THREE from './vendor/three/three.module.js';
import { FluidView } from './render.js';

let view = null;
try {
  view = new FluidView(document.getElementById('stage'));
  view.controls.enabled = false; // the camera is set from Python, never by the mouse
} catch (err) {
  window.hfStillFailed = `WebGL is not available (${err.message})`;
}

/** base64 -> Float32Array (little-endian float32, as numpy's '<f4' writes them). */
function floats(b64) {
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Float32Array(bytes.buffer);
}

/** Resolves once the browser has composited what was drawn (the screenshot then sees it). */
const nextFrame = () => new Promise((resolve) => requestAnimationFrame(() => resolve()));

const vec = (v) => new THREE.Vector3(v[0], v[1], v[2]);

window.hfStill = {
  /**
   * The box, particle spacing, colour mode, camera, the scene's obstacles and periodic
   * axes (as the viewer's scene event carries them), and the look (FluidView.looks; null:
   * the view's default). `camera` = {eye, target, fov}: any of
   * them null keeps the viewer's default framing of the box for it (FluidView.frame, which
   * uses the fov). Returns the camera actually used: {eye, target, fov}, the renderer and the
   * look.
   */
  setup({
    lo, hi, spacing, colourMode, camera, obstacles = [], periodic = [false, false, false],
    look = null,
  }) {
    if (look != null && !view.setLook(look)) {
      throw new Error(`look ${look} is not one of ${view.looks.join(', ')} here (${view.lookReason})`);
    }
    // offline, the water's targets at full resolution even on software WebGL (finer edges;
    // measured 394 against 306 ms a frame at 20k particles, 1280x800, SwiftShader)
    view.surface?.setScale(1);
    if (camera.fov != null) view.camera.fov = camera.fov;
    view.camera.updateProjectionMatrix();
    // frames the camera on the box: the viewer's default view
    view.setBox(lo, hi, spacing, periodic);
    view.setObstacles(obstacles);
    view.setColourMode(colourMode);
    if (camera.eye != null || camera.target != null) {
      const eye = camera.eye != null ? vec(camera.eye) : view.camera.position.clone();
      const target = camera.target != null ? vec(camera.target) : view.controls.target.clone();
      // near and far planes from the box as seen from the eye: the eye may be inside it
      const centre = vec(lo).add(vec(hi)).multiplyScalar(0.5);
      const r = 0.5 * vec(hi).sub(vec(lo)).length();
      const d = eye.distanceTo(centre);
      view.camera.near = Math.max(0.5 * (d - r), 0.002 * r);
      view.camera.far = 30 * (d + r);
      view.camera.updateProjectionMatrix();
      // no distance limits: the orbit controls would clamp the eye to the default ones
      view.controls.minDistance = 0;
      view.controls.maxDistance = Infinity;
      view.camera.position.copy(eye);
      view.controls.target.copy(target);
      view.controls.update(); // looks at the target, up = +y, as in the viewer
    }
    const p = view.camera.position;
    const t = view.controls.target;
    return {
      eye: [p.x, p.y, p.z],
      target: [t.x, t.y, t.z],
      fov: view.camera.fov,
      software: view.software,
      look: view.look,
      lookReason: view.lookReason,
      obstacles: view.describeScene().obstacles.length,
      width: view.canvas.width,
      height: view.canvas.height,
    };
  },

  /** Draw one frame: n positions (3n float32) and n colour values in [0, 1] (n float32). */
  async draw(positionsB64, coloursB64) {
    const pos = floats(positionsB64);
    const col = floats(coloursB64);
    const n = col.length;
    if (pos.length !== 3 * n) throw new Error(`${pos.length} position values for ${n} colours`);
    view.ensureCapacity(n);
    view.positions.set(pos);
    view.colours.set(col);
    view.particlesUpdated(n, view.colourMode);
    view.tick(true);
    await nextFrame();
    return n;
  },
};

/** What the view draws besides the particles (FluidView.describeScene), for the tests. */
window.hfStill.sceneObjects = () => view.describeScene();
/** The view itself (the tests read its surface targets, the benchmark profiles it). */
window.hfStill.view = () => view;

if (view) window.hfStillReady = true;
