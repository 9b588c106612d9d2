// The 3D view: every particle in one THREE.Points draw call with a sphere-impostor shader,
// the box's 12 edges (dashed where a periodic axis leaves the box open), the scene's
// obstacles as lit grey solids, a floor grid, the pointer marker, and orbit controls.

import * as THREE from './vendor/three/three.module.js';
import { OrbitControls } from './vendor/three/OrbitControls.js';
import { lut } from './colormap.js';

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

/** Whether WebGL runs in software here (SwiftShader, llvmpipe...), from a throwaway context. */
function isSoftwareRenderer() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    if (!gl) return false;
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    gl.getExtension('WEBGL_lose_context')?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(name);
  } catch {
    return false;
  }
}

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
    this.software = isSoftwareRenderer();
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
    this.marker = this.makeMarker();
    this.scene.add(this.marker);

    window.addEventListener('resize', () => this.resize());
    this.resize();
  }

  // --- particles ---------------------------------------------------------------------------

  /** Preallocated arrays the frame decoder writes into; reallocated only when n grows. */
  ensureCapacity(n) {
    if (n <= this.capacity) return;
    const capacity = Math.max(n, 1024);
    const geometry = new THREE.BufferGeometry();
    this.positions = new Float32Array(3 * capacity);
    this.colours = new Float32Array(capacity);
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
    const vfov = THREE.MathUtils.degToRad(this.camera.fov);
    const freeAspect = (window.innerWidth - this.viewInset) / window.innerHeight;
    const margin = 0.9; // of the half-angles
    const tv = Math.tan(vfov / 2) * margin;
    const th = Math.tan(vfov / 2) * freeAspect * margin;
    const dir = new THREE.Vector3(0.3, 0.45, 1.0).normalize(); // centre -> camera
    const right = new THREE.Vector3().crossVectors(new THREE.Vector3(0, 1, 0), dir).normalize();
    const up = new THREE.Vector3().crossVectors(dir, right);
    // the nearest distance at which every corner is inside the frustum
    let dist = 0;
    for (let i = 0; i < 8; i++) {
      const v = new THREE.Vector3(
        (i & 1 ? 0.5 : -0.5) * size.x, (i & 2 ? 0.5 : -0.5) * size.y, (i & 4 ? 0.5 : -0.5) * size.z);
      const cz = v.dot(dir);
      dist = Math.max(dist, cz + Math.abs(v.dot(right)) / th, cz + Math.abs(v.dot(up)) / tv);
    }
    const r = 0.5 * size.length();
    dist = Math.max(dist, 1.2 * r);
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
  tick(force = false) {
    if (this.controls.update()) this.dirty = true;
    if (!this.dirty && !force) return false;
    this.renderer.render(this.scene, this.camera);
    this.dirty = false;
    return true;
  }
}
