// The water surface: screen-space fluid rendering (van der Laan, Green & Sainz 2009, "Screen
// space fluid rendering with curvature flow"; the depth filter after Truong & Yuksel 2018,
// "A narrow-range filter for screen-space fluid rendering"). FluidView (render.js) draws
// through SurfacePipeline.render when its look is 'surface'. The passes, each into a render
// target:
//
//   scene      everything but the particles (floor, box lines, obstacles) with its depth,
//              at full resolution: what the water refracts, and what hides the water;
//   depth      the particles as spheres (impostors writing gl_FragDepth), the nearest
//              surface's eye distance per pixel (float), at `scale` of the resolution;
//   smoothing  a separable narrow-range filter of that depth, `iterations` times (a ping-pong
//              pair of targets): the beads' bumps go, the silhouettes and the depth jumps
//              between one sheet of water and another behind it stay;
//   thickness  the spheres' chords summed (additive blending): how much water a ray crosses;
//   composite  to the screen: normals from the smoothed depth, Fresnel reflection of a
//              procedural sky, refraction of the scene target, Beer-Lambert absorption by the
//              thickness, a specular highlight; it writes the surface's depth, so the pointer
//              marker drawn afterwards is hidden by the water in front of it;
//   spray      particles with few neighbours (flying drops, found on the CPU: markSpray) are
//              left out of the passes above and drawn as small white discs over the water.

import * as THREE from './vendor/three/three.module.js';

const FULLSCREEN_VERTEX = /* glsl */ `
varying vec2 vUv;
void main() {
  vUv = position.xy * 0.5 + 0.5;
  gl_Position = vec4(position.xy, 0.0, 1.0);
}
`;

// the particles as spheres; the point's size as in the particle look (render.js)
const SPHERE_VERTEX = /* glsl */ `
attribute float spray;          // 1: a drop drawn as spray, not part of the surface
uniform float uRadius;          // sphere radius, m
uniform float uViewportHeight;  // the target's height, px
uniform float uSpray;           // draw the spray (1) or the rest (0)
varying vec3 vCentre;           // view space
void main() {
  if ((spray > 0.5) != (uSpray > 0.5)) { // not this pass's: outside the clip volume
    gl_Position = vec4(2.0, 2.0, 2.0, 1.0);
    gl_PointSize = 1.0;
    return;
  }
  vec4 mv = modelViewMatrix * vec4(position, 1.0);
  vCentre = mv.xyz;
  gl_Position = projectionMatrix * mv;
  gl_PointSize = max(uRadius * projectionMatrix[1][1] * uViewportHeight / max(-mv.z, 1e-6), 1.0);
}
`;

const DEPTH_FRAGMENT = /* glsl */ `
uniform mat4 projectionMatrix; // three.js sets it for every program that declares it
uniform float uRadius;
varying vec3 vCentre;
void main() {
  vec2 c = gl_PointCoord * 2.0 - 1.0;
  float r2 = dot(c, c);
  if (r2 > 1.0) discard;
  // the sphere's front point under this fragment (the sprite faces the view axis)
  vec3 p = vCentre + uRadius * vec3(c.x, -c.y, sqrt(1.0 - r2));
  vec4 clip = projectionMatrix * vec4(p, 1.0);
  gl_FragDepth = 0.5 * clip.z / clip.w + 0.5; // the nearest sphere wins, not the nearest centre
  gl_FragColor = vec4(-p.z, 0.0, 0.0, 1.0);   // eye distance along the view axis, m (0: none)
}
`;

const SPRAY_FRAGMENT = /* glsl */ `
varying vec3 vCentre;
void main() {
  vec2 c = gl_PointCoord * 2.0 - 1.0;
  float r2 = dot(c, c);
  if (r2 > 1.0) discard;
  gl_FragColor = vec4(vec3(0.78, 0.85, 0.9) * (0.75 + 0.25 * sqrt(1.0 - r2)), 1.0);
  #include <colorspace_fragment>
}
`;

const THICKNESS_FRAGMENT = /* glsl */ `
uniform float uRadius;
void main() {
  vec2 c = gl_PointCoord * 2.0 - 1.0;
  float r2 = dot(c, c);
  if (r2 > 1.0) discard;
  gl_FragColor = vec4(2.0 * uRadius * sqrt(1.0 - r2), 0.0, 0.0, 1.0); // the chord, m
}
`;

// One direction of the separable narrow-range filter. Around the centre's depth z_c, a sample
// far in front (z < z_c - range: another sheet of water before this one) is left out, one
// behind is clamped to z_c + range (Truong & Yuksel's clamping, which keeps the edges from
// being pulled back), empty pixels are left out; the rest is a Gaussian of the screen distance.
// The range grows with the screen distance as the depth of a surface inclined at atan(uSlope)
// to the screen does: the samples of a sloping sheet are not taken for another sheet.
// The filter's width is a fixed world length, so its size in pixels shrinks with distance.
const SMOOTH_FRAGMENT = /* glsl */ `
#define TAPS 8
uniform sampler2D tDepth;
uniform vec2 uStep;         // one texel along the filter's direction (uv)
uniform float uWorldRadius; // the filter's half-width, m
uniform float uPxPerM;      // px per m at unit distance: P[1][1] * height / 2
uniform float uMaxPx;       // the widest half-width, px
uniform float uRange;       // the narrow range, m
uniform float uSlope;       // the range grows with the distance as for a surface this steep
varying vec2 vUv;
void main() {
  float zc = texture2D(tDepth, vUv).r;
  if (zc <= 0.0) { gl_FragColor = vec4(0.0); return; }
  float radius = clamp(uWorldRadius * uPxPerM / zc, 1.0, uMaxPx);
  float stride = radius / float(TAPS);
  float inv2s2 = 2.0 / (radius * radius); // sigma = radius / 2
  float slope = uSlope * zc / uPxPerM;    // depth change per px of a surface at uSlope
  float sum = zc;
  float wsum = 1.0;
  for (int i = 1; i <= TAPS; i++) {
    float x = float(i) * stride;
    float w = exp(-x * x * inv2s2);
    float range = uRange + x * slope; // a sloping surface is one surface too
    for (int s = -1; s <= 1; s += 2) {
      float z = texture2D(tDepth, vUv + float(s) * x * uStep).r;
      if (z <= 0.0 || z < zc - range) continue;
      sum += w * min(z, zc + range);
      wsum += w;
    }
  }
  gl_FragColor = vec4(sum / wsum, 0.0, 0.0, 1.0);
}
`;

const COPY_FRAGMENT = /* glsl */ `
uniform sampler2D tSource;
varying vec2 vUv;
void main() { gl_FragColor = texture2D(tSource, vUv); }
`;

const COMPOSITE_FRAGMENT = /* glsl */ `
uniform sampler2D tScene;       // linear colour of everything but the water
uniform sampler2D tSceneDepth;  // its window depth
uniform sampler2D tDepth;       // the smoothed eye distance (0: no water)
uniform sampler2D tThickness;   // summed chords, m
uniform vec2 uTexel;            // one texel of tDepth (uv)
uniform mat4 uProjection;
uniform mat4 uProjectionInverse;
uniform vec4 uRay;              // the view ray under ndc: (ndc + uRay.zw) / uRay.xy, z = -1
uniform mat4 uViewToWorld;
uniform vec3 uLightDir;         // view space, unit
uniform float uLength;          // the scene's length scale, m (the box's largest side)
uniform float uEdge;            // thickness over which the silhouette fades in, m
uniform vec3 uAbsorb;           // Beer-Lambert coefficients per uLength, red green blue
uniform vec3 uWater;            // the colour light scattered inside the water takes
uniform float uRefract;         // refraction: uv offset per unit normal and thickness/uLength
uniform float uShow;            // debug: 0 shaded, 1 normals, 2 depth, 3 thickness
varying vec2 vUv;

// the view-space point at eye distance d (along -z) under uv (a perspective projection,
// its view offset included: ndc.x = (P[0][0] x + P[2][0] z) / -z, and the same for y)
vec3 viewAt(vec2 uv, float d) {
  return vec3((uv * 2.0 - 1.0 + uRay.zw) / uRay.xy, -1.0) * d;
}

float depthAt(vec2 uv) { return texture2D(tDepth, uv).r; }

// a sky around the tank: a bright horizon, blue above, a dark ground below (world dir)
vec3 sky(vec3 r) {
  vec3 horizon = vec3(0.58, 0.66, 0.74);
  vec3 zenith = vec3(0.16, 0.36, 0.75);
  vec3 ground = vec3(0.012, 0.016, 0.022);
  if (r.y >= 0.0) return mix(horizon, zenith, pow(r.y, 0.55));
  return mix(horizon * 0.3, ground, pow(min(-8.0 * r.y, 1.0), 0.7));
}

void main() {
  // the scene is on the screen already: only the water's pixels are drawn
  float d = depthAt(vUv);
  if (d <= 0.0) discard;
  float sceneZ = texture2D(tSceneDepth, vUv).r;
  vec4 s = uProjectionInverse * vec4(vUv * 2.0 - 1.0, sceneZ * 2.0 - 1.0, 1.0);
  if (d > -s.z / s.w) discard; // the scene is in front of the water
  vec4 scene = texture2D(tScene, vUv);
  vec3 p = viewAt(vUv, d);
  // the normal from the smoothed depth: on each axis the neighbour nearer in depth (the
  // other may be across a silhouette)
  float dr = depthAt(vUv + vec2(uTexel.x, 0.0));
  float dl = depthAt(vUv - vec2(uTexel.x, 0.0));
  float du = depthAt(vUv + vec2(0.0, uTexel.y));
  float dd = depthAt(vUv - vec2(0.0, uTexel.y));
  vec3 ddx = viewAt(vUv + vec2(uTexel.x, 0.0), dr) - p;
  vec3 ddx2 = p - viewAt(vUv - vec2(uTexel.x, 0.0), dl);
  if (dr <= 0.0 || (dl > 0.0 && abs(dl - d) < abs(dr - d))) ddx = ddx2;
  vec3 ddy = viewAt(vUv + vec2(0.0, uTexel.y), du) - p;
  vec3 ddy2 = p - viewAt(vUv - vec2(0.0, uTexel.y), dd);
  if (du <= 0.0 || (dd > 0.0 && abs(dd - d) < abs(du - d))) ddy = ddy2;
  vec3 n = (dr <= 0.0 && dl <= 0.0) || (du <= 0.0 && dd <= 0.0)
    ? vec3(0.0, 0.0, 1.0) : normalize(cross(ddx, ddy));
  // on the silhouette the normal comes from one side only: no highlight there (sparkles)
  // (or across a jump in depth to water further back)
  float jump = max(max(abs(dr - d), abs(dl - d)), max(abs(du - d), abs(dd - d)));
  // (looked for a few texels away: the crest just below a silhouette glitters otherwise)
  float far = min(min(depthAt(vUv + vec2(4.0 * uTexel.x, 0.0)), depthAt(vUv - vec2(4.0 * uTexel.x, 0.0))),
    min(depthAt(vUv + vec2(0.0, 4.0 * uTexel.y)), depthAt(vUv - vec2(0.0, 4.0 * uTexel.y))));
  float inside = dr > 0.0 && dl > 0.0 && du > 0.0 && dd > 0.0 && far > 0.0
    ? 1.0 - smoothstep(uEdge, 3.0 * uEdge, jump) : 0.0;
  float thick = texture2D(tThickness, vUv).r;
  float t = thick / uLength;

  vec3 v = normalize(-p);                  // to the eye
  float cosv = max(dot(n, v), 0.0);
  // Schlick's Fresnel term with water's F0 = 0.02; held below 0.35 and faded where the water
  // is thin: at a silhouette the normal, from a few noisy pixels, would flash white sky
  float fresnel = min(0.02 + 0.98 * pow(1.0 - cosv, 5.0), 0.35) * smoothstep(0.0, 4.0 * uEdge, thick)
    * (0.25 + 0.75 * inside);
  vec3 reflected = sky(normalize(mat3(uViewToWorld) * reflect(-v, n)));
  // what lies behind, seen through the water: shifted along the normal, absorbed on the way
  vec2 shift = n.xy * uRefract * min(t, 0.3);
  vec3 behind = texture2D(tScene, vUv + shift).rgb;
  vec3 transmit = exp(-uAbsorb * t);
  float lit = 0.35 + 0.65 * max(dot(n, uLightDir), 0.0);
  vec3 body = uWater * lit * (1.0 - transmit); // light scattered out of the water's body
  vec3 refracted = behind * transmit + body;
  vec3 h = normalize(uLightDir + v);
  float spec = inside * smoothstep(0.0, 4.0 * uEdge, thick) * pow(max(dot(n, h), 0.0), 80.0) * 0.9;
  vec3 colour = mix(refracted, reflected, fresnel) + spec;
  // thin water (the silhouette, spray) fades into the scene
  float alpha = smoothstep(0.0, uEdge, thick);
  colour = mix(scene.rgb, colour, alpha);
  if (uShow > 0.5) {
    colour = uShow < 1.5 ? n * 0.5 + 0.5 : uShow < 2.5 ? vec3(fract(d * 20.0)) : vec3(t * 4.0);
  }
  gl_FragColor = vec4(colour, 1.0);
  vec4 clip = uProjection * vec4(p, 1.0);
  gl_FragDepth = 0.5 * clip.z / clip.w + 0.5;
  #include <colorspace_fragment>
}
`;

/**
 * Which float render targets this WebGL2 context can draw into: {type, why} (FloatType with
 * EXT_color_buffer_float, HalfFloatType with EXT_color_buffer_half_float), or {type: null,
 * why} when neither: the surface look is then not offered.
 */
export function surfaceSupport(renderer) {
  if (!renderer.capabilities.isWebGL2) return { type: null, why: 'WebGL2 is not available' };
  const ext = renderer.extensions;
  if (ext.has('EXT_color_buffer_float')) return { type: THREE.FloatType, why: '32-bit float targets' };
  if (ext.has('EXT_color_buffer_half_float')) {
    return { type: THREE.HalfFloatType, why: '16-bit float targets (no EXT_color_buffer_float)' };
  }
  return { type: null, why: 'this WebGL cannot draw into float textures' };
}

function target(width, height, type, { depth = false, filter = THREE.NearestFilter } = {}) {
  const rt = new THREE.WebGLRenderTarget(width, height, {
    type,
    format: THREE.RedFormat,
    minFilter: filter,
    magFilter: filter,
    depthBuffer: depth,
    stencilBuffer: false,
  });
  rt.texture.generateMipmaps = false;
  return rt;
}

const fullscreen = (() => {
  let geometry = null;
  return () => {
    if (!geometry) {
      geometry = new THREE.BufferGeometry();
      geometry.setAttribute('position', new THREE.Float32BufferAttribute([-1, -1, 0, 3, -1, 0, -1, 3, 0], 3));
    }
    return geometry;
  };
})();

/** A full-screen pass: one triangle with `material`, drawn by `run(renderer, target)`. */
class Pass {
  constructor(material) {
    this.material = material;
    this.mesh = new THREE.Mesh(fullscreen(), material);
    this.mesh.frustumCulled = false;
    this.scene = new THREE.Scene();
    this.scene.add(this.mesh);
    this.camera = new THREE.Camera();
  }

  run(renderer, rt) {
    const autoClear = renderer.autoClear;
    renderer.autoClear = false; // the triangle writes every pixel
    renderer.setRenderTarget(rt);
    renderer.render(this.scene, this.camera);
    renderer.autoClear = autoClear;
  }
}

/** The passes' names, in drawing order (profile() times each). */
export const PASSES = ['scene', 'depth', 'smoothing', 'thickness', 'composite'];

export class SurfacePipeline {
  /**
   * renderer: the view's WebGLRenderer; type: the float type (surfaceSupport); scale: the
   * depth, smoothing and thickness targets' size as a fraction of the drawing buffer's.
   */
  constructor(renderer, { type, scale = 0.5 }) {
    this.renderer = renderer;
    this.type = type;
    this.scale = scale;
    this.iterations = 3;      // of the separable filter (0: the depth as drawn)
    this.filterRadius = 3.5;  // the filter's half-width, in sphere radii
    this.filterRange = 1.5;   // the narrow range, in sphere radii
    this.filterSlope = 2.0;   // and its growth with distance (a surface at 63 degrees)
    this.sphereRadius = 0.01; // m; set by FluidView from the spacing
    this.length = 1;          // the scene's length scale, m
    this.show = 0;            // debug picture: 0 shaded, 1 normals, 2 depth, 3 thickness
    this.width = 0;
    this.height = 0;
    this.lowWidth = 0;
    this.lowHeight = 0;
    this.profiling = false;
    this.times = null;        // ms per pass of the last profiled frame

    this.sceneTarget = new THREE.WebGLRenderTarget(1, 1, {
      // 8-bit sRGB (the GPU encodes and decodes): linear 8 bits would band the dark
      // background, and SwiftShader samples half floats several times slower
      type: THREE.UnsignedByteType,
      colorSpace: THREE.SRGBColorSpace,
      minFilter: THREE.LinearFilter,
      magFilter: THREE.LinearFilter,
      depthBuffer: true,
      depthTexture: new THREE.DepthTexture(1, 1),
    });
    this.sceneTarget.texture.generateMipmaps = false;
    this.depthTarget = target(1, 1, type, { depth: true });
    this.pingTarget = target(1, 1, type);
    this.pongTarget = target(1, 1, type);
    this.thicknessTarget = target(1, 1, type, { filter: THREE.LinearFilter });

    const sphereUniforms = (spray = 0) => ({
      uRadius: { value: 0.01 }, uViewportHeight: { value: 1 }, uSpray: { value: spray },
    });
    this.depthMaterial = new THREE.ShaderMaterial({
      vertexShader: SPHERE_VERTEX,
      fragmentShader: DEPTH_FRAGMENT,
      uniforms: sphereUniforms(),
    });
    this.thicknessMaterial = new THREE.ShaderMaterial({
      vertexShader: SPHERE_VERTEX,
      fragmentShader: THICKNESS_FRAGMENT,
      uniforms: sphereUniforms(),
      depthTest: false,
      depthWrite: false,
      blending: THREE.CustomBlending,
      blendEquation: THREE.AddEquation,
      blendSrc: THREE.OneFactor,
      blendDst: THREE.OneFactor,
    });
    this.sprayMaterial = new THREE.ShaderMaterial({
      vertexShader: SPHERE_VERTEX,
      fragmentShader: SPRAY_FRAGMENT,
      uniforms: sphereUniforms(1),
    });
    this.depthPoints = new THREE.Points(undefined, this.depthMaterial);
    this.thicknessPoints = new THREE.Points(undefined, this.thicknessMaterial);
    this.sprayPoints = new THREE.Points(undefined, this.sprayMaterial);
    this.depthScene = new THREE.Scene();
    this.depthScene.add(this.depthPoints);
    this.thicknessScene = new THREE.Scene();
    this.thicknessScene.add(this.thicknessPoints);
    this.sprayScene = new THREE.Scene();
    this.sprayScene.add(this.sprayPoints);
    for (const p of [this.depthPoints, this.thicknessPoints, this.sprayPoints]) {
      p.frustumCulled = false;
    }
    this.spray = true;          // find and draw the spray (markSpray)
    this.sprayNeighbours = 4;   // a drop has fewer neighbours than this within sprayReach
    this.sprayReach = 1.6;      // in particle spacings (a lattice has 18 within 1.6)
    this.sprayCount = 0;        // particles drawn as spray in the last frame
    this._grid = null;

    this.smooth = new Pass(new THREE.ShaderMaterial({
      vertexShader: FULLSCREEN_VERTEX,
      fragmentShader: SMOOTH_FRAGMENT,
      uniforms: {
        tDepth: { value: null },
        uStep: { value: new THREE.Vector2() },
        uWorldRadius: { value: 0.02 },
        uPxPerM: { value: 1 },
        uMaxPx: { value: 24 },
        uRange: { value: 0.01 },
        uSlope: { value: 2.0 },
      },
      depthTest: false,
      depthWrite: false,
    }));
    this.copy = new Pass(new THREE.ShaderMaterial({
      vertexShader: FULLSCREEN_VERTEX,
      fragmentShader: COPY_FRAGMENT,
      uniforms: { tSource: { value: null } },
      depthTest: false,
      depthWrite: false,
    }));
    this.composite = new Pass(new THREE.ShaderMaterial({
      vertexShader: FULLSCREEN_VERTEX,
      fragmentShader: COMPOSITE_FRAGMENT,
      uniforms: {
        tScene: { value: this.sceneTarget.texture },
        tSceneDepth: { value: this.sceneTarget.depthTexture },
        tDepth: { value: null },
        tThickness: { value: this.thicknessTarget.texture },
        uTexel: { value: new THREE.Vector2() },
        uProjection: { value: new THREE.Matrix4() },
        uProjectionInverse: { value: new THREE.Matrix4() },
        uRay: { value: new THREE.Vector4() },
        uViewToWorld: { value: new THREE.Matrix4() },
        uLightDir: { value: new THREE.Vector3(0, 0, 1) },
        uLength: { value: 1 },
        uEdge: { value: 0.01 },
        uAbsorb: { value: new THREE.Vector3(9.0, 3.2, 1.6) },
        uWater: { value: new THREE.Vector3(0.05, 0.26, 0.45) },
        uRefract: { value: 0.25 },
        uShow: { value: 0 },
      },
      depthTest: true,
      depthWrite: true,
      depthFunc: THREE.AlwaysDepth, // it writes the water's depth, or the scene's
    }));
  }

  /** The drawing buffer's size, px. */
  setSize(width, height) {
    this.width = width;
    this.height = height;
    this.lowWidth = Math.max(1, Math.round(width * this.scale));
    this.lowHeight = Math.max(1, Math.round(height * this.scale));
    this.sceneTarget.setSize(width, height);
    for (const rt of [this.depthTarget, this.pingTarget, this.pongTarget, this.thicknessTarget]) {
      rt.setSize(this.lowWidth, this.lowHeight);
    }
  }

  setScale(scale) {
    this.scale = scale;
    this.setSize(this.width, this.height);
  }

  /** Wait until the GPU has done all that was asked (a one-pixel read of the screen). */
  sync() {
    const renderer = this.renderer;
    const previous = renderer.getRenderTarget();
    renderer.setRenderTarget(null);
    const gl = renderer.getContext();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, this._pixel ??= new Uint8Array(4));
    renderer.setRenderTarget(previous);
  }

  _mark(name) {
    if (!this.profiling) return;
    this.sync();
    const now = performance.now();
    this.times[name] = (this.times[name] ?? 0) + now - this._last;
    this._last = now;
  }

  /**
   * Draw one frame to the screen: `scene` without its particles (hidden by the caller),
   * `geometry` (the particles' positions, its draw range set), seen by `camera`; `light`:
   * the view-space light direction. The screen keeps the water's depth for what is drawn
   * after (the marker).
   */
  /**
   * The rectangle of the drawing buffer the water can cover: the particles' bounding box
   * (grown by a sphere radius) projected, {x, y, w, h} px from the bottom left; null when
   * there are no particles; the whole buffer when the box reaches behind the camera.
   */
  screenRect(geometry, camera) {
    const n = geometry.drawRange.count;
    const count = Math.min(n, geometry.getAttribute('position').count);
    if (!(count > 0)) return null;
    const x = geometry.getAttribute('position').array;
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < 3 * count; i += 3) {
      for (let k = 0; k < 3; k++) {
        const v = x[i + k];
        if (v < lo[k]) lo[k] = v;
        if (v > hi[k]) hi[k] = v;
      }
    }
    const r = this.sphereRadius;
    const full = { x: 0, y: 0, w: this.width, h: this.height };
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const v = this._corner ??= new THREE.Vector3();
    const view = camera.matrixWorldInverse;
    for (let c = 0; c < 8; c++) {
      v.set(c & 1 ? hi[0] + r : lo[0] - r, c & 2 ? hi[1] + r : lo[1] - r, c & 4 ? hi[2] + r : lo[2] - r);
      v.applyMatrix4(view);
      if (!(v.z < -camera.near)) return full; // behind the near plane: no bound from the corners
      v.applyMatrix4(camera.projectionMatrix);
      x0 = Math.min(x0, v.x); x1 = Math.max(x1, v.x);
      y0 = Math.min(y0, v.y); y1 = Math.max(y1, v.y);
    }
    // ndc -> px, a few px of margin for the filter's and the normals' neighbours
    const m = 4 / this.scale;
    const px0 = Math.max(0, Math.floor((x0 + 1) / 2 * this.width - m));
    const py0 = Math.max(0, Math.floor((y0 + 1) / 2 * this.height - m));
    const px1 = Math.min(this.width, Math.ceil((x1 + 1) / 2 * this.width + m));
    const py1 = Math.min(this.height, Math.ceil((y1 + 1) / 2 * this.height + m));
    if (px1 <= px0 || py1 <= py0) return null;
    return { x: px0, y: py0, w: px1 - px0, h: py1 - py0 };
  }

  /**
   * Flag the particles with fewer than sprayNeighbours others within sprayReach spacings as
   * spray: `flags` (n float32, the geometry's 'spray' attribute) get 1 there, 0 elsewhere
   * (all 0 when this.spray is off). A uniform grid of that cell size, counting-sorted, over
   * the box `lo`..`hi` (positions outside are clamped into it). Returns the spray count.
   */
  markSpray(positions, n, flags, { lo, hi, spacing }) {
    flags.fill(0, 0, n);
    if (!this.spray || n === 0) return (this.sprayCount = 0);
    const reach = this.sprayReach * spacing;
    const r2 = reach * reach;
    const dims = [0, 1, 2].map((k) => Math.max(1, Math.ceil((hi[k] - lo[k]) / reach)));
    const cells = dims[0] * dims[1] * dims[2];
    if (cells > 8e6) return (this.sprayCount = 0); // a huge box for its spacing: no spray
    const g = this._grid;
    if (!g || g.start.length < cells + 1 || g.order.length < n) {
      this._grid = {
        start: new Int32Array(cells + 1),
        cell: new Int32Array(Math.max(n, g?.order.length ?? 0)),
        order: new Int32Array(Math.max(n, g?.order.length ?? 0)),
      };
    }
    const { start, cell, order } = this._grid;
    start.fill(0, 0, cells + 1);
    const cellOf = (v, k) => Math.min(dims[k] - 1, Math.max(0, Math.floor((v - lo[k]) / reach)));
    for (let i = 0; i < n; i++) {
      const c = (cellOf(positions[3 * i + 2], 2) * dims[1] + cellOf(positions[3 * i + 1], 1)) * dims[0]
        + cellOf(positions[3 * i], 0);
      cell[i] = c;
      start[c + 1]++;
    }
    for (let c = 0; c < cells; c++) start[c + 1] += start[c];
    const fill = start.slice(0, cells); // (a copy: the next free slot of each cell)
    for (let i = 0; i < n; i++) order[fill[cell[i]]++] = i;
    let count = 0;
    const need = this.sprayNeighbours;
    for (let i = 0; i < n; i++) {
      const x = positions[3 * i], y = positions[3 * i + 1], z = positions[3 * i + 2];
      const cx = cellOf(x, 0), cy = cellOf(y, 1), cz = cellOf(z, 2);
      let found = 0;
      for (let dz = -1; dz <= 1 && found < need; dz++) {
        const kz = cz + dz;
        if (kz < 0 || kz >= dims[2]) continue;
        for (let dy = -1; dy <= 1 && found < need; dy++) {
          const ky = cy + dy;
          if (ky < 0 || ky >= dims[1]) continue;
          for (let dx = -1; dx <= 1 && found < need; dx++) {
            const kx = cx + dx;
            if (kx < 0 || kx >= dims[0]) continue;
            const c = (kz * dims[1] + ky) * dims[0] + kx;
            for (let s = start[c]; s < start[c + 1]; s++) {
              const j = order[s];
              if (j === i) continue;
              const ex = positions[3 * j] - x, ey = positions[3 * j + 1] - y, ez = positions[3 * j + 2] - z;
              if (ex * ex + ey * ey + ez * ez < r2 && ++found >= need) break;
            }
          }
        }
      }
      if (found < need) {
        flags[i] = 1;
        count++;
      }
    }
    return (this.sprayCount = count);
  }

  render({ scene, camera, geometry, light }) {
    const renderer = this.renderer;
    const previousTarget = renderer.getRenderTarget();
    const clear = renderer.getClearColor(new THREE.Color());
    const clearAlpha = renderer.getClearAlpha();
    // (the targets that particles or the scene are drawn into are cleared by render(), which
    // converts the clear colour for the target: linear for these, sRGB for the screen)
    if (this.profiling) {
      this.sync();
      this.times = {};
      this._last = performance.now();
    }
    // 1. the scene behind (and in front of) the water: to its target, and to the screen
    renderer.setRenderTarget(this.sceneTarget);
    renderer.render(scene, camera);
    renderer.setRenderTarget(previousTarget);
    renderer.render(scene, camera);
    this._mark('scene');
    // the water's passes draw only in the rectangle it can cover
    const rect = this.screenRect(geometry, camera);
    if (!rect) {
      for (const p of PASSES.slice(1)) this._mark(p);
      return;
    }
    const low = this._lowRect ??= new THREE.Vector4();
    low.set(Math.floor(rect.x * this.scale), Math.floor(rect.y * this.scale),
      Math.ceil(rect.w * this.scale) + 1, Math.ceil(rect.h * this.scale) + 1);
    for (const rt of [this.depthTarget, this.pingTarget, this.pongTarget, this.thicknessTarget]) {
      rt.scissor.copy(low);
      rt.scissorTest = true;
    }

    // 2. the spheres' depth
    const r = this.sphereRadius;
    for (const m of [this.depthMaterial, this.thicknessMaterial]) {
      m.uniforms.uRadius.value = r;
      m.uniforms.uViewportHeight.value = this.lowHeight;
    }
    this.depthPoints.geometry = geometry;
    this.thicknessPoints.geometry = geometry;
    this.sprayPoints.geometry = geometry;
    renderer.setClearColor(0x000000, 0);
    // the filter reads a little outside the rectangle: the targets are cleared whole
    for (const rt of [this.depthTarget, this.pingTarget, this.pongTarget, this.thicknessTarget]) {
      rt.scissorTest = false;
      renderer.setRenderTarget(rt);
      renderer.clear(true, rt.depthBuffer, false);
      rt.scissorTest = true;
    }
    const autoClear = renderer.autoClear;
    renderer.autoClear = false;
    renderer.setRenderTarget(this.depthTarget);
    renderer.render(this.depthScene, camera);
    this._mark('depth');

    // 3. the narrow-range filter, horizontal then vertical, `iterations` times
    let depth = this.depthTarget;
    const su = this.smooth.material.uniforms;
    su.uWorldRadius.value = this.filterRadius * r;
    su.uRange.value = this.filterRange * r;
    su.uSlope.value = this.filterSlope;
    su.uPxPerM.value = camera.projectionMatrix.elements[5] * this.lowHeight / 2;
    su.uMaxPx.value = Math.max(4, 40 * this.scale);
    for (let i = 0; i < this.iterations; i++) {
      su.tDepth.value = depth.texture;
      su.uStep.value.set(1 / this.lowWidth, 0);
      this.smooth.run(renderer, this.pingTarget);
      su.tDepth.value = this.pingTarget.texture;
      su.uStep.value.set(0, 1 / this.lowHeight);
      this.smooth.run(renderer, this.pongTarget);
      depth = this.pongTarget;
    }
    this.smoothed = depth;
    this._mark('smoothing');

    // 4. the thickness
    renderer.setRenderTarget(this.thicknessTarget);
    renderer.render(this.thicknessScene, camera);
    renderer.autoClear = autoClear;
    this._mark('thickness');

    // 5. the shading, to the screen
    renderer.setClearColor(clear, clearAlpha);
    const cu = this.composite.material.uniforms;
    cu.tDepth.value = depth.texture;
    cu.uTexel.value.set(1 / this.lowWidth, 1 / this.lowHeight);
    cu.uProjection.value.copy(camera.projectionMatrix);
    cu.uProjectionInverse.value.copy(camera.projectionMatrixInverse);
    const e = camera.projectionMatrix.elements;
    cu.uRay.value.set(e[0], e[5], e[8], e[9]);
    cu.uViewToWorld.value.copy(camera.matrixWorld);
    cu.uLightDir.value.copy(light);
    cu.uLength.value = this.length;
    cu.uEdge.value = 2.5 * r; // one sphere alone (a chord of 2 r at most) stays see-through
    cu.uShow.value = this.show;
    const scissor = renderer.getScissorTest();
    const pixelRatio = previousTarget ? 1 : renderer.getPixelRatio();
    renderer.setRenderTarget(previousTarget);
    renderer.setScissor(rect.x / pixelRatio, rect.y / pixelRatio, rect.w / pixelRatio, rect.h / pixelRatio);
    renderer.setScissorTest(true);
    this.composite.run(renderer, previousTarget);
    renderer.setScissorTest(scissor);
    if (this.sprayCount > 0) { // over the water, hidden by what is in front of them
      this.sprayMaterial.uniforms.uRadius.value = 0.3 * r; // drops, smaller than the beads
      this.sprayMaterial.uniforms.uViewportHeight.value = this.height;
      const autoClear = renderer.autoClear;
      renderer.autoClear = false;
      renderer.render(this.sprayScene, camera);
      renderer.autoClear = autoClear;
    }
    this._mark('composite');
  }

  /**
   * A target read back (for the tests and the benchmark): 'depth' (as drawn), 'smoothed',
   * 'thickness'. Returns {width, height, data}: the red channel, row 0 at the bottom.
   */
  read(name) {
    const source = { depth: this.depthTarget, smoothed: this.smoothed ?? this.depthTarget,
      thickness: this.thicknessTarget }[name];
    if (!source) throw new Error(`no surface target named ${name}`);
    const w = this.lowWidth;
    const h = this.lowHeight;
    // RGBA float: the one read-back format every WebGL2 guarantees for float targets
    const rt = new THREE.WebGLRenderTarget(w, h, { type: THREE.FloatType, depthBuffer: false });
    this.copy.material.uniforms.tSource.value = source.texture;
    const previous = this.renderer.getRenderTarget();
    this.copy.run(this.renderer, rt);
    const rgba = new Float32Array(4 * w * h);
    this.renderer.readRenderTargetPixels(rt, 0, 0, w, h, rgba);
    this.renderer.setRenderTarget(previous);
    rt.dispose();
    const data = new Float32Array(w * h);
    for (let i = 0; i < w * h; i++) data[i] = rgba[4 * i];
    return { width: w, height: h, data };
  }

  dispose() {
    for (const rt of [this.sceneTarget, this.depthTarget, this.pingTarget, this.pongTarget,
      this.thicknessTarget]) rt.dispose();
    for (const m of [this.depthMaterial, this.thicknessMaterial, this.sprayMaterial,
      this.smooth.material, this.copy.material, this.composite.material]) m.dispose();
  }
}
