// Camera views of the live page: "home" (the framing the page opens with) and the preset
// views front, side and top, each fitting the whole box into the part of the window the
// panel leaves free. They take the FluidView of render.js (`view.camera`, `view.controls`,
// the OrbitControls, `view.framedBox`, the box as JSON [lo, hi], `view.frame(centre, size)`)
// and move its camera; the orbit controls then go on from there.

import * as THREE from './vendor/three/three.module.js';

/** The views by name, in the panel's order, with the direction from the box to the camera. */
export const CAMERA_VIEWS = {
  home: null, // view.frame's own direction: the opening view
  front: [0, 0, 1], // looking along -z
  side: [1, 0, 0], // looking along -x
  top: [0, 1, 1e-3], // looking down (a hair off vertical: OrbitControls' up stays y)
};

/** The box the view has framed: {centre, size} (THREE.Vector3), or null before a scene. */
export function framedBox(view) {
  if (!view?.framedBox) return null;
  const [lo, hi] = JSON.parse(view.framedBox);
  return {
    centre: new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2),
    size: new THREE.Vector3(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]),
  };
}

/**
 * Put the camera on the line from the box's centre along `dir` (any length), at the nearest
 * distance that shows every corner of the box in the free part of the window (as
 * view.frame does for its own direction: FluidView.fitDistance).
 */
export function lookFrom(view, dir) {
  const box = framedBox(view);
  if (!box) return false;
  const { centre, size } = box;
  const camera = view.camera;
  const d = new THREE.Vector3(...dir).normalize();
  // beyond every corner (view.fitDistance: cz + a positive term)
  const dist = Math.max(view.fitDistance(size, d), 1e-6);
  const r = 0.5 * size.length();
  camera.position.copy(centre).addScaledVector(d, dist);
  camera.near = Math.max(dist / 200, 1e-6);
  camera.far = dist * 30 + r * 4;
  camera.updateProjectionMatrix();
  view.controls.target.copy(centre);
  view.controls.maxDistance = Math.max(view.controls.maxDistance ?? 0, 15 * dist);
  view.controls.update();
  // now, not at the next draw: a push or a hit test before it projects with this camera
  camera.updateMatrixWorld();
  view.dirty = true;
  return true;
}

/** The camera to the view `name` (a key of CAMERA_VIEWS); false when it is unknown or no
 *  scene is framed yet. */
export function setCameraView(view, name) {
  if (!(name in CAMERA_VIEWS) || !framedBox(view)) return false;
  const dir = CAMERA_VIEWS[name];
  if (dir === null) {
    const { centre, size } = framedBox(view);
    view.frame(centre, size);
    view.camera.updateMatrixWorld();
    view.dirty = true;
    return true;
  }
  return lookFrom(view, dir);
}
